"""A point payload is where the plant puts it and where the controller thinks it is: one definition.

``payload.offset_frame = "heading"``: offset from the robot's CoM, turned by the heading (the root
link's yaw), whichever link carries it.  ``"link"``: a point fixed in the carrying link's URDF
frame.  Checked at random whole-body configurations, with a gripper whose URDF frame is turned
~170 deg about z from the pelvis (where the old "yaw of the carrying link" rule put the load on
the wrong side) and whose inertial frame is 9 cm from its URDF frame.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

pytest.importorskip("pybullet")

from acmpc.config import load_scenario  # noqa: E402
from acmpc.model import rot_z  # noqa: E402
from acmpc_sims.pybullet_loop import _payload_point, build_pybullet  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _random_state(run, rng) -> tuple[np.ndarray, np.ndarray]:
    q = np.array(run.env.q0, float)
    model = run.env.model
    q[7:] = np.clip(q[7:] + rng.normal(scale=0.3, size=model.nq - 7), model.lowerPositionLimit[7:], model.upperPositionLimit[7:])
    yaw = rng.uniform(-math.pi, math.pi)
    q[3:7] = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
    q[0:2] = rng.normal(scale=0.5, size=2)
    return q, np.zeros(model.nv)


@pytest.mark.parametrize("frame,link,offset", [
    ("link", "arm_right_7_link", [0.02, -0.01, -0.09]),
    ("link", "base_link", [0.1, 0.05, 0.0]),
    ("heading", "arm_right_7_link", [0.35, 0.0, 0.0]),
    ("heading", "base_link", [0.35, 0.1, -0.05]),
])
def test_plant_and_controller_put_the_load_at_the_same_point(frame: str, link: str, offset: list[float]) -> None:
    sc = load_scenario(ROOT / "configs/pybullet/stand.toml", [
        'payload.kind="point"', "payload.mass=8", f'payload.link="{link}"', f'payload.offset_frame="{frame}"',
        f"payload.offset={offset}", "output.video=false",
    ])
    run = build_pybullet(sc)
    try:
        env, wbc = run.env, run.wbc
        handle = next(iter(env._forces))
        rng = np.random.default_rng(3)
        for _ in range(5):
            q, v = _random_state(run, rng)
            env.reset_state(q, v)
            qm, _ = env.state()
            # the kinematics of the sensed state, where the loop's sensing puts them (the environment's data)
            com = np.asarray(pin.centerOfMass(env.model, env.data, qm), float)
            pin.framesForwardKinematics(env.model, env.data, qm)
            env.set_com_estimate(com)
            plant = env.external_force_point(handle) if frame == "link" else env._force_point(env._forces[handle], com)
            controller = _payload_point(run, sc, com)
            np.testing.assert_allclose(controller, plant, atol=1e-9)
            if frame == "heading":  # CoM + offset turned by the pelvis yaw, not by the gripper's
                R = env.data.oMf[wbc.base_id].rotation
                np.testing.assert_allclose(plant, com + rot_z(math.atan2(R[1, 0], R[0, 0])) @ np.asarray(offset), atol=1e-9)
            else:
                np.testing.assert_allclose(plant, env.data.oMf[wbc.model.getFrameId(link)].act(np.asarray(offset)), atol=1e-9)
    finally:
        env.close()


def test_a_gripper_load_in_the_centroidal_simulator_sits_where_the_gripper_is() -> None:
    """offset_frame = "link" without kinematics: the point at the reference configuration, heading frame."""
    from acmpc.centroidal_sim import build_setup

    sc = load_scenario(ROOT / "configs/walk.toml", ['payload.kind="point"', 'payload.link="arm_right_7_link"', 'payload.offset_frame="link"',
                                                   "payload.offset=[0, 0, 0]", "payload.mass=8"])
    setup = build_setup(sc)
    off = setup.controller.payload_offset
    assert off[1] < -0.25 and abs(off[0]) < 0.3, off  # the right hand, beside the CoM


def test_an_unknown_payload_link_names_the_key() -> None:
    from acmpc.centroidal_sim import build_setup
    from acmpc.exceptions import ConfigError

    sc = load_scenario(ROOT / "configs/walk.toml", ['payload.link="no_such_link"', 'payload.offset_frame="link"', "payload.mass=8"])
    with pytest.raises(ConfigError, match="payload.link"):
        build_setup(sc)


def test_an_unknown_push_link_names_the_key() -> None:
    from acmpc.exceptions import ConfigError

    sc = load_scenario(ROOT / "configs/pybullet/walk.toml", ['push.link="no_such_link"', "push.force=[0,50,0]", "push.duration_s=0.1"])
    with pytest.raises(ConfigError, match=r"^push\.link: no link 'no_such_link'"):
        build_pybullet(sc)


def test_the_push_lands_in_the_same_gait_phase_for_placo_and_the_mpc() -> None:
    """placo's walk starts later (long double supports at both ends): with push.walk_phase each
    controller is pushed at the same fraction of its stepping phase, in the same support state."""
    pytest.importorskip("placo")
    from acmpc.centroidal_sim import build_setup
    from acmpc.robot import load_robot, robot_preset
    from acmpc_sims.placo_baseline import PlacoWalker
    from acmpc_sims.pybullet_env import HumanoidEnv

    params = load_robot(robot_preset("talos"))
    for phase in (0.3, 0.5, 0.62):
        sc = load_scenario(ROOT / "configs/pybullet/walk.toml", ["walk.n_steps=6", "push.duration_s=0.2", "push.force=[0, 50, 0]",
                                                                  f"push.walk_phase={phase}"])
        setup = build_setup(sc)
        plan = setup.controller.plan
        t_mpc = setup.push_start_s
        with HumanoidEnv(params.spec, params=params) as env:
            walker = PlacoWalker(sc, env, params)
            t_placo = walker.push_start_s()
            both_placo = bool(walker.traj.support_is_both(walker.traj_time(t_placo)))
            stepping_placo = walker.stepping_interval()
        both_mpc = all(st is not None for st in plan.stance(t_mpc))
        t0, t1 = plan.stepping_interval()
        assert t_placo > t_mpc + 0.5  # placo's walk really starts later
        assert (t_mpc - t0) / (t1 - t0) == pytest.approx(phase)
        assert (t_placo - stepping_placo[0]) / (stepping_placo[1] - stepping_placo[0]) == pytest.approx(phase)
        assert both_placo == both_mpc, (phase, t_mpc, t_placo)


def test_placo_frames_follow_the_robots_soles_and_torso(tmp_path: Path) -> None:
    """placo's HumanoidRobot needs frames named left_foot, right_foot and trunk.  The baseline hung them on Talos's link
    names, so on G1 its URDF did not parse ("parent link [left_sole_link] ... not found").  They now hang on the robot's
    sole frames (plus the sole offset) and its torso link; Talos's are the same as before."""
    from acmpc.exceptions import ConfigError
    from acmpc.robot import load_pinocchio_model, resolve_robot_path, robot_preset, torso_link
    from acmpc_sims.placo_baseline import placo_frames, placo_urdf_text

    talos, g1 = robot_preset("talos"), robot_preset("g1")
    assert placo_frames(talos, "torso_2_link") == {"left_foot": ("left_sole_link", (0.0, 0.0, 0.0)),
                                                   "right_foot": ("right_sole_link", (0.0, 0.0, 0.0)),
                                                   "trunk": ("torso_2_link", (0.0, 0.0, 0.0))}
    text = placo_urdf_text(resolve_robot_path(talos.urdf), placo_frames(talos, "torso_2_link"))
    assert '<parent link="left_sole_link"/><child link="left_foot"/><origin xyz="0 0 0" rpy="0 0 0"/>' in text
    g1_torso = torso_link(load_pinocchio_model(g1), g1)
    text = placo_urdf_text(resolve_robot_path(g1.urdf), placo_frames(g1, g1_torso))
    assert '<parent link="left_ankle_roll_link"/><child link="left_foot"/><origin xyz="0.035 0 -0.035" rpy="0 0 0"/>' in text
    assert f'<parent link="{g1_torso}"/><child link="trunk"/>' in text
    with pytest.raises(ConfigError, match="does not have"):
        placo_urdf_text(resolve_robot_path(g1.urdf), {"left_foot": ("no_such_link", (0.0, 0.0, 0.0))})
