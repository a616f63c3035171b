"""PyBullet <-> Pinocchio: state conversion, mass, momentum, contacts, payloads (Talos).

The pure conversions (`acmpc.pybullet_bridge`) are checked without a
simulator (round trips, finite differences of the pose); the rest runs
PyBullet (`acmpc_sims.pybullet_env.HumanoidEnv`, p.DIRECT) and compares its own
readings (link states, masses, inertias, contact forces) with Pinocchio.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from acmpc.exceptions import ConfigError
from acmpc.pybullet_bridge import (
    JointMap,
    base_from_inertial,
    inertial_from_base,
    matrix_to_quat,
    quat_to_matrix,
)
from acmpc.robot import centroidal_state, load_pinocchio_model, load_robot, robot_preset

pb = pytest.importorskip("pybullet")
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
from acmpc_sims.pybullet_env import HumanoidEnv, VideoRecorder, links_without_inertial  # noqa: E402

G = 9.81


# ---------------------------------------------------------------------------
# fixtures and helpers
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def talos_params():
    return load_robot(robot_preset("talos"))


@pytest.fixture(scope="module")
def env(talos_params):
    e = HumanoidEnv(robot_preset("talos"), params=talos_params)
    yield e
    e.close()


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _random_state(model: pin.Model, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random q within the joint limits (distinct angles), random base pose, random v."""
    q = np.empty(model.nq)
    q[0:3] = rng.uniform(-1.0, 1.0, 3) + np.array([0.0, 0.0, 1.5])
    q[3:7] = _random_quat(rng)
    lo, hi = model.lowerPositionLimit[7:], model.upperPositionLimit[7:]
    q[7:] = lo + (hi - lo) * rng.uniform(0.05, 0.95, model.nq - 7)
    v = rng.normal(size=model.nv)
    return q, v


def _same_quat(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between two unit quaternions up to sign."""
    return float(min(np.abs(a - b).max(), np.abs(a + b).max()))


def _contact_gravity(env: HumanoidEnv, q: np.ndarray, ext: list | None = None) -> np.ndarray:
    """Contact-consistent gravity torques: with b = g - sum J_p' F over the known external
    forces ``ext`` [(F world, point world, link)], tau = b_j - J_j' f where J_b' f = b_b
    (least norm, both soles, 6-D wrenches)."""
    m, d = env.model, env.data
    b = pin.computeGeneralizedGravity(m, d, q).copy()
    pin.computeJointJacobians(m, d, q)
    pin.updateFramePlacements(m, d)
    for F, point, link in ext or []:
        fid = m.getFrameId(link)
        J6 = pin.getFrameJacobian(m, d, fid, pin.LOCAL_WORLD_ALIGNED)
        r = np.asarray(point) - d.oMf[fid].translation
        Jp = J6[:3] - pin.skew(r) @ J6[3:]
        b -= Jp.T @ np.asarray(F)
    J = np.vstack(
        [pin.getFrameJacobian(m, d, env._sole_fid[s], pin.LOCAL_WORLD_ALIGNED) for s in ("left", "right")]
    )
    f = np.linalg.lstsq(J[:, :6].T, b[:6], rcond=None)[0]
    return b[6:] - J[:, 6:].T @ f


def _stand(env: HumanoidEnv, duration: float, wn: float = 40.0, zeta: float = 1.0,
           kp_leg: float = 3000.0, kd_leg: float = 30.0, ext: list | None = None) -> None:
    """Joint PD about q0 plus the contact-consistent gravity torques g_c (``ext``: the external
    forces, known to this controller, as [(F, handle, link)]):
    tau = g_c + M_jj (wn^2 e - 2 zeta wn v_j) + (kp_leg e - kd_leg v_j on the legs).

    The PD is shaped by the base-fixed joint inertia block M_jj (a diagonal PD
    with gains ~ diag(M_jj) excites the light wrist joints, whose apparent
    inertia is 10x below their diagonal entry); that block sees only a foot's
    inertia at the ankles, so the legs get an extra stiff diagonal PD (the
    stance legs carry the whole robot)."""
    q_ref = env.q0[7:]
    legs = np.array(["leg" in n for n in env.joint_names])
    for _ in range(int(round(duration / env.dt))):
        q, v = env.state()
        Mjj = pin.crba(env.model, env.data, q)[6:, 6:]
        e, vj = q_ref - q[7:], v[6:]
        known = [(F, env.external_force_point(h), link) for F, h, link in ext or []]
        tau = _contact_gravity(env, q, known) + Mjj @ (wn**2 * e - 2.0 * zeta * wn * vj)
        tau += np.where(legs, kp_leg * e - kd_leg * vj, 0.0)
        env.set_torques(tau)
        env.step()


# ---------------------------------------------------------------------------
# pure conversions (no simulator)
# ---------------------------------------------------------------------------


def test_base_conversion_roundtrip_and_finite_differences():
    rng = np.random.default_rng(0)
    model = load_pinocchio_model(robot_preset("talos"))
    for _ in range(20):
        q, v = _random_state(model, rng)
        r_loc, q_loc = rng.normal(scale=0.1, size=3), _random_quat(rng)
        pI, qI, vI, wI = inertial_from_base(q[:7], v[:6], r_loc, q_loc)
        qb, vb = base_from_inertial(pI, qI, vI, wI, r_loc, q_loc)
        assert np.abs(qb[:3] - q[:3]).max() < 1e-12
        assert _same_quat(qb[3:7], q[3:7]) < 1e-12
        assert np.abs(vb - v[:6]).max() < 1e-12
        # PyBullet's convention: world velocity of the inertial origin, world angular velocity
        h = 1e-7
        q2 = pin.integrate(model, q, v * h)
        pI2, qI2, _, _ = inertial_from_base(q2[:7], v[:6], r_loc, q_loc)
        assert np.abs((pI2 - pI) / h - vI).max() < 1e-5
        R1, R2 = quat_to_matrix(qI), quat_to_matrix(qI2)
        w_fd = pin.log3(R2 @ R1.T) / h
        assert np.abs(w_fd - wI).max() < 1e-5
        # and Pinocchio's: base-frame linear velocity of the base origin
        assert np.abs(
            (q2[:3] - q[:3]) / h - quat_to_matrix(q[3:7]) @ v[:3]
        ).max() < 1e-5


def test_joint_map_permutation():
    model = load_pinocchio_model(robot_preset("talos"))
    names = [model.names[j] for j in range(2, model.njoints)][::-1]  # any order
    jm = JointMap(names, model)
    x_pin = np.arange(jm.n, dtype=float)
    x_pb = jm.to_pybullet(x_pin)
    assert [jm.pin_names[int(i)] for i in x_pb] == names
    assert np.array_equal(jm.to_pinocchio(x_pb), x_pin)
    with pytest.raises(ValueError, match="differ"):
        JointMap(names[:-1], model)
    assert np.allclose(matrix_to_quat(np.eye(3)), [0, 0, 0, 1])


# ---------------------------------------------------------------------------
# PyBullet: conversion and the robot's mass properties
# ---------------------------------------------------------------------------


def test_mass_matches_pinocchio(env):
    assert abs(env.mass - env.pinocchio_mass) < 1e-3
    assert env.pinocchio_mass == pytest.approx(90.27, abs=0.01)


def test_links_without_inertial_are_massless_as_in_the_urdf_spec(tmp_path: Path) -> None:
    """PyBullet would give a link without <inertial> 1 kg (G1 read 37.34 kg, Pinocchio 33.34): the world
    makes such fixed links (and a root) massless, as the URDF spec and Pinocchio read them."""
    urdf = tmp_path / "r.urdf"
    urdf.write_text(
        '<robot name="r"><link name="base"/><link name="body"><inertial><mass value="2"/>'
        '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>'
        '<link name="imu"/><joint name="a" type="fixed"><parent link="base"/><child link="body"/></joint>'
        '<joint name="b" type="fixed"><parent link="body"/><child link="imu"/></joint></robot>'
    )
    assert links_without_inertial(urdf) == ("base", "imu")
    g1 = HumanoidEnv(robot_preset("g1"))
    try:
        assert set(g1.massless_links) == {"imu_in_torso", "imu_in_pelvis", "d435_link", "mid360_link"}
        assert g1.pinocchio_mass == pytest.approx(33.341, abs=1e-3)
        assert abs(g1.mass - g1.pinocchio_mass) < 1e-4
    finally:
        g1.close()


def test_initial_state_and_lift(env, talos_params):
    assert env.lift == pytest.approx(0.003, abs=1e-6)  # sole box 3 mm below the sole frame
    assert np.array_equal(env.q0[7:], talos_params.q_ref[7:])
    assert env.q0[2] == pytest.approx(talos_params.q_ref[2] + env.lift, abs=1e-15)
    env.reset_state(env.q0)
    q, v = env.state()
    assert np.abs(q - env.q0).max() < 1e-12 and np.abs(v).max() < 1e-12
    assert not env.fallen()
    tilted = env.q0.copy()
    tilted[3:7] = [np.sin(0.5 * np.deg2rad(50.0)), 0.0, 0.0, np.cos(0.5 * np.deg2rad(50.0))]
    env.reset_state(tilted)
    assert env.fallen() and env.base_tilt() == pytest.approx(np.deg2rad(50.0))
    low = env.q0.copy()
    low[2] = 0.5 * env.q0[2]
    env.reset_state(low)
    assert env.fallen()
    env.reset_state(env.q0)
    # PyBullet and Pinocchio joint orders differ (URDF order vs depth-first)
    assert env.jmap.names[0] == "torso_1_joint" and env.joint_names[0] == "leg_left_1_joint"


def test_joint_order_and_link_frames(env):
    """Distinct random angles set in PyBullet read back as the Pinocchio q; every link frame agrees."""
    rng = np.random.default_rng(1)
    model, data = env.model, env.data
    q, v = _random_state(model, rng)
    # set the joints directly in PyBullet, by name, not through the map
    env.reset_state(q, v)
    for name, j in zip(env.jmap.names, env.joint_indices):
        jid = model.getJointId(name)
        pb.resetJointState(
            env.robot, int(j), q[model.joints[jid].idx_q], v[model.joints[jid].idx_v], physicsClientId=env.client
        )
    q_read, v_read = env.state()
    assert np.abs(q_read[7:] - q[7:]).max() < 1e-12
    assert np.abs(v_read[6:] - v[6:]).max() < 1e-12
    # every PyBullet link frame (URDF frame) vs the Pinocchio frame of the same name
    # (getLinkState(s) returns float32-rounded values: tolerances 1e-6)
    pin.forwardKinematics(model, data, q, v)
    pin.updateFramePlacements(model, data)
    states = pb.getLinkStates(
        env.robot, list(range(env.num_links)), computeLinkVelocity=1, computeForwardKinematics=1,
        physicsClientId=env.client,
    )
    n_checked = 0
    for j, s in enumerate(states):
        name = env.link_name(j)
        if not model.existFrame(name):
            continue
        fid = model.getFrameId(name)
        M = data.oMf[fid]
        assert np.abs(np.array(s[4]) - M.translation).max() < 1e-6, name
        assert np.abs(quat_to_matrix(s[5]) - M.rotation).max() < 1e-6, name
        # velocity of the inertial (CoM) frame origin: getLinkState reports the CoM velocity
        com_local = M.actInv(np.array(s[0]))
        vf = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        v_com = vf.linear + np.cross(vf.angular, M.rotation @ com_local)
        assert np.abs(np.array(s[6]) - v_com).max() < 1e-5, name
        assert np.abs(np.array(s[7]) - vf.angular).max() < 1e-5, name
        n_checked += 1
    assert n_checked > 40


def test_base_state_roundtrip(env):
    rng = np.random.default_rng(2)
    errs = []
    for _ in range(10):
        q, v = _random_state(env.model, rng)
        env.reset_state(q, v)
        q2, v2 = env.state()
        errs.append(max(np.abs(q2[:3] - q[:3]).max(), _same_quat(q2[3:7], q[3:7]), np.abs(q2[7:] - q[7:]).max(),
                        np.abs(v2 - v).max()))
    assert max(errs) < 1e-9, errs
    env.reset_state(env.q0)


def test_com_and_momentum_match_pinocchio(env):
    """PyBullet's own link states give Pinocchio's total mass, CoM and centroidal momentum."""
    rng = np.random.default_rng(3)
    c_id = env.client
    for _ in range(5):
        q, v = _random_state(env.model, rng)
        env.reset_state(q, v)
        pos, orn = pb.getBasePositionAndOrientation(env.robot, physicsClientId=c_id)
        lin, ang = pb.getBaseVelocity(env.robot, physicsClientId=c_id)
        rows = [(np.array(pos), np.array(orn), np.array(lin), np.array(ang))]
        for s in pb.getLinkStates(
            env.robot, list(range(env.num_links)), computeLinkVelocity=1, computeForwardKinematics=1,
            physicsClientId=c_id,
        ):
            rows.append((np.array(s[0]), np.array(s[1]), np.array(s[6]), np.array(s[7])))
        dyn = [pb.getDynamicsInfo(env.robot, j, physicsClientId=c_id) for j in range(-1, env.num_links)]
        m = np.array([d[0] for d in dyn])
        M = m.sum()
        r = np.array([row[0] for row in rows])
        vel = np.array([row[2] for row in rows])
        c = (m[:, None] * r).sum(axis=0) / M
        h_lin = (m[:, None] * vel).sum(axis=0)
        h_ang = np.zeros(3)
        for mi, (ri, oi, vi, wi), d in zip(m, rows, dyn):
            R = quat_to_matrix(oi)
            h_ang += np.cross(ri - c, mi * vi) + R @ (np.array(d[2]) * (R.T @ wi))
        x = centroidal_state(env.model, env.data, q, v)
        assert M == pytest.approx(pin.computeTotalMass(env.model), rel=1e-12)
        assert np.linalg.norm(c - x[0:3]) < 1e-9
        assert np.linalg.norm(h_lin - x[3:6]) <= 1e-9 * max(1.0, np.linalg.norm(x[3:6]))
        assert np.linalg.norm(h_ang - x[6:9]) <= 1e-6 * max(1.0, np.linalg.norm(x[6:9]))
    env.reset_state(env.q0)


# ---------------------------------------------------------------------------
# PyBullet: standing, contacts, external forces, payload box
# ---------------------------------------------------------------------------


def test_standing_contact_forces_and_external_force_conventions(talos_params):
    with HumanoidEnv(robot_preset("talos"), params=talos_params) as env:
        _stand(env, 1.0)
        assert not env.fallen()
        q, _ = env.state()
        assert np.abs(q[:3] - env.q0[:3]).max() < 0.005
        total = env.total_contact_force()
        mg = env.mass * G
        assert total[2] == pytest.approx(mg, rel=0.05)
        feet = env.foot_contacts()
        wrenches = env.foot_wrenches()
        assert np.allclose(wrenches["left"][:3], feet["left"].total)
        assert set(env.ground_contact_links()) == {"leg_left_6_link", "leg_right_6_link"}
        assert np.allclose(feet["left"].total + feet["right"].total, total)
        for side in ("left", "right"):
            assert feet[side].total[2] == pytest.approx(0.5 * mg, rel=0.15)
            assert np.all(feet[side].normal_forces >= 0.0)

        # a horizontal force ahead of the CoM: friction opposes it, moments balance
        F = np.array([40.0, -25.0, -60.0])
        h = env.add_external_force(F, "base_link", com_offset_world=[0.10, 0.0, 0.0])
        _stand(env, 0.5, ext=[(F, h, "base_link")])
        assert env.time == pytest.approx(1.5)
        assert not env.fallen()
        total = env.total_contact_force()
        assert np.abs(total[:2] + F[:2]).max() < 0.05 * np.linalg.norm(F[:2])  # force on the robot
        assert total[2] == pytest.approx(mg - F[2], rel=0.02)
        # static moment balance about the world origin: contacts + F at its point + gravity at the CoM
        moment = sum(c.moment_about(np.zeros(3)) for c in env.foot_contacts().values())
        moment = moment + np.cross(env.external_force_point(h), F)
        moment = moment + np.cross(env.com(), np.array([0.0, 0.0, -mg]))
        assert np.linalg.norm(moment) < 0.02 * mg * 0.1, moment
        env.remove_external_force(h)

        # a timed push is applied only during its window
        env.push([0.0, 300.0, 0.0], "base_link", t_start=env.time + 0.01, duration=0.02)
        v0 = env.state()[1][:3]
        _stand(env, 0.005)
        assert np.linalg.norm(env.external_force_total()) == 0.0
        _stand(env, 0.01)
        assert env.external_force_total()[1] == 300.0
        _stand(env, 0.03)
        assert np.linalg.norm(env.external_force_total()) == 0.0
        q, v = env.state()
        R = quat_to_matrix(q[3:7])
        assert (R @ v[:3])[1] - (quat_to_matrix(q[3:7]) @ v0)[1] > 0.01  # pushed towards +y


def test_friction_and_force_points(env):
    # PyBullet multiplies the two bodies' coefficients: robot links are 1.0, the plane carries mu
    assert pb.getDynamicsInfo(env.plane, -1, physicsClientId=env.client)[1] == env.lateral_friction == 1.0
    for j in env.foot_links["left"] + env.foot_links["right"]:
        assert pb.getDynamicsInfo(env.robot, j, physicsClientId=env.client)[1] == 1.0
    env.reset_state(env.q0)
    point = np.array([0.35, 0.1, 0.9])
    h = env.add_external_force([0.0, 0.0, -50.0], "torso_2_link", point_world=point)
    assert np.abs(env.external_force_point(h) - point).max() < 1e-12
    env.remove_external_force(h)


def test_front_load_point_turns_with_the_robot(env):
    """A load 0.35 m ahead of the CoM (heading frame) is 0.35 m to the +y side of it when the robot faces +y;
    a world-frame offset stays along +x."""
    q = np.array(env.q0, dtype=float)
    q[3:7] = [0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]  # yaw +90 deg (x, y, z, w)
    env.reset_state(q)
    ahead = env.add_external_force([0.0, 0.0, -50.0], "base_link", com_offset_world=[0.35, 0.0, 0.0], offset_in_heading=True)
    fixed = env.add_external_force([0.0, 0.0, -50.0], "base_link", com_offset_world=[0.35, 0.0, 0.0])
    com = env.com()
    # the heading is the yaw of the root link's URDF frame (not of its inertial frame, 2 deg off on Talos)
    assert np.allclose(env.external_force_point(ahead) - com, [0.0, 0.35, 0.0], atol=1e-9)
    assert np.allclose(env.external_force_point(fixed) - com, [0.35, 0.0, 0.0], atol=1e-12)
    env.remove_external_force(ahead)
    env.remove_external_force(fixed)
    env.reset_state(env.q0)


def test_torque_clipping(env):
    env.reset_state(env.q0)
    tau = np.zeros(env.jmap.n)
    k = env.joint_names.index("arm_left_4_joint")
    tau[k] = 100.0
    clipped = env.set_torques(tau)
    assert clipped[k] and clipped.sum() == 1 and env.clipped_joints() == ["arm_left_4_joint"]
    assert env.tau[k] == pytest.approx(17.86)
    env.set_torques(np.zeros(env.jmap.n))


def test_box_payload_weight_through_the_arms(talos_params):
    with HumanoidEnv(robot_preset("talos"), params=talos_params) as env:
        box = env.add_box_payload(10.0)
        p0, o0 = env.payload_pose(box)
        _stand(env, 0.5, wn=60.0)
        assert not env.fallen()
        total = env.total_contact_force()
        assert total[2] == pytest.approx((env.mass + 10.0) * G, rel=0.05)
        p1, _ = env.payload_pose(box)
        assert np.linalg.norm(p1 - p0) < 0.15  # held, not dropped
        assert env.payload_mass == 10.0
        env.remove_payload(box)
        assert env.payloads == []


def test_a_massless_box_is_not_static(talos_params):
    """PyBullet makes a body of mass 0 static: a 0 kg box welded to the hands anchored Talos in place (measured: a
    walk with `payload.mass=0 payload.force=[0,0,-50]` went 0.15 m in 4 s, theta_hat at its -600 N bound; now
    1.43 m and -49.7 N).  Boxes weigh at least `BOX_MIN_KG`."""
    import pybullet as p

    from acmpc_sims.pybullet_env import BOX_MIN_KG

    with HumanoidEnv(robot_preset("talos"), params=talos_params) as env:
        box = env.add_box_payload(0.0)
        assert box.mass == BOX_MIN_KG
        assert p.getDynamicsInfo(box.body, -1, physicsClientId=env.client)[0] == pytest.approx(BOX_MIN_KG)


def test_render_and_video(env, tmp_path):
    img = env.render_frame(64, 48)
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 1.0
    rec = VideoRecorder(env, period=0.01, width=32, height=24)
    env.set_torques(np.zeros(env.jmap.n))
    env.step(25)
    assert rec.times == pytest.approx([0.0, 0.010, 0.020])
    out = rec.save(tmp_path / "clip.gif")
    assert out.stat().st_size > 0
    rec.detach()
    env.step()
    assert len(rec.frames) == 3
    env.reset_state(env.q0)


def test_a_copied_robot_loads_with_its_package_meshes(tmp_path: Path) -> None:
    """A copy of an example-robot-data robot outside its install (a robot of your own, started from a preset) names its
    meshes package://example-robot-data/...; PyBullet does not find them ("Cannot load URDF file") and the run ended
    in a pybullet.error.  They are now looked up (an ancestor named after the package, <ancestor>/<package>, the
    install), the copy loads and walks as the original (measured: a 2 s Go1 trot, every logged CoM equal); a mesh found
    nowhere is a ConfigError naming it."""
    import shutil

    from acmpc.config import load_scenario
    from acmpc.robot import quadruped_spec, resolve_robot_path
    from acmpc_sims.pybullet_env import resolve_mesh_uri

    src = Path(resolve_robot_path("go1_description/urdf/go1.urdf")).parents[1]
    shutil.copytree(src, tmp_path / "go1_description")
    urdf = tmp_path / "go1_description" / "urdf" / "go1.urdf"
    cfg = Path(__file__).resolve().parents[1] / "configs" / "pybullet" / "go1_trot_payload.toml"
    spec = quadruped_spec(load_scenario(cfg, [f'robot.urdf="{urdf}"']).robot)
    with HumanoidEnv(spec) as env:
        assert env.num_links > 0
    # the ROS layout: package://<pkg>/... under an ancestor folder named <pkg>
    ros = tmp_path / "ws" / "my_go1"
    shutil.copytree(src, ros)
    assert resolve_mesh_uri("package://my_go1/meshes/trunk.dae", ros / "urdf" / "go1.urdf") == ros / "meshes" / "trunk.dae"
    # Pinocchio's collision meshes are looked up in the same folders: Talos in a package of its own, package://my_talos/
    # (measured before: "Mesh package://my_talos/meshes/torso/base_link_collision.STL could not be found")
    from acmpc.robot import _load_collision_model, load_pinocchio_model

    talos_src = Path(resolve_robot_path("talos_data/robots/talos_reduced_box.urdf")).parents[1]
    shutil.copytree(talos_src, tmp_path / "ws" / "my_talos")
    mine = tmp_path / "ws" / "my_talos" / "robots" / "talos_reduced_box.urdf"
    mine.write_text(mine.read_text().replace("package://example-robot-data/robots/talos_data/", "package://my_talos/"))
    talos = dataclasses.replace(robot_preset("talos"), urdf=str(mine))
    assert _load_collision_model(talos.urdf, load_pinocchio_model(talos)).ngeoms > 0
    text = urdf.read_text().replace("package://example-robot-data/robots/go1_description/meshes/trunk.dae", "package://nowhere/trunk.dae")
    urdf.write_text(text)
    with pytest.raises(ConfigError, match=r"robot.urdf: .*1 mesh file\(s\) not found, e.g. 'package://nowhere/trunk.dae'"):
        HumanoidEnv(spec)
