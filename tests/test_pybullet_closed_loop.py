"""PyBullet closed loop (short): stand with a payload, two steps, forces realised, CLI with video."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from acmpc.config import load_scenario  # noqa: E402
from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
G = 9.81


@pytest.fixture(scope="module")
def box_two_steps(tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("pb")
    sc = load_scenario(
        ROOT / "configs" / "pybullet" / "walk_payload.toml",
        ["walk.n_steps=2", "walk.initial_stand_s=2.0", "walk.final_stand_s=1.0", "output.plots=false"],
    )
    return run_pybullet(build_pybullet(sc), out, video=False), out


def test_stand_then_two_steps_with_a_box(box_two_steps) -> None:
    s, _ = box_two_steps
    assert s["sim"] == "pybullet"
    assert not s["fell"], s
    assert s["qp_failures"] == 0 and s["wbc_failures"] == 0
    assert s["touchdowns"] == [1, 1]
    assert s["distance_m"] > 0.1
    assert s["theta_rel_err"] <= 0.1, s["theta_rel_err"]  # the box's weight, estimated through the arms
    assert s["com_height_err_final_m"] <= 0.005
    split = s["wall_s_per_sim_s"]  # physics, whole-body QP, MPC, the rest: they add up to the wall time
    assert set(split) == {"mpc", "pybullet_step", "wbc", "rest", "total"}, split
    assert min(split["mpc"], split["pybullet_step"], split["wbc"]) > 0
    assert split["mpc"] + split["pybullet_step"] + split["wbc"] + split["rest"] == pytest.approx(split["total"])


def test_box_in_both_hands_closes_the_loop_on_request(tmp_path: Path) -> None:
    """``wbc.hand_loop`` (off by default): the whole-body QP knows the hands hold one rigid box."""
    sets = ["walk.n_steps=2", "walk.initial_stand_s=2.0", "walk.final_stand_s=1.0", "output.plots=false"]
    cfg = ROOT / "configs" / "pybullet" / "walk_payload.toml"
    free = build_pybullet(load_scenario(cfg, sets))
    assert free.wbc.loop is None
    free.env.close()
    run = build_pybullet(load_scenario(cfg, [*sets, "wbc.hand_loop=true"]))
    assert run.wbc.loop is not None
    arms = np.array([n.startswith("arm_") for n in run.env.joint_names])
    assert np.all(run.wbc.posture_weights[arms] == run.wbc.settings.w_posture_arms_loop)
    s = run_pybullet(run, tmp_path, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0, s
    assert s["theta_rel_err"] <= 0.1 and s["com_height_err_final_m"] <= 0.005, s


def test_held_adaptation_is_logged_and_counted(tmp_path: Path) -> None:
    """With the optional torque rule on at a low ratio, theta_hat is held on many ticks: each is logged and keeps it."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / "walk_payload.toml", [
        "duration_s=1.0", "pybullet.hold_adaptation_torque_ratio=0.3", "output.plots=false"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    out = tmp_path
    log = np.load(out / "log.npz")
    assert 5 <= s["adaptation_held_ticks"] < len(log["t"])
    assert s["adaptation_held_ticks"] == int(np.sum(log["adapted"] == 0.0))
    # held ticks keep theta_hat exactly
    held = np.flatnonzero(log["adapted"][1:] == 0.0) + 1
    assert np.array_equal(log["theta_hat"][held], log["theta_hat"][held - 1])


def _campaign_trial(kind: str, fraction: float, trial: int, seed: int = 1, extra: tuple[str, ...] = ()):
    """The scenario of one PyBullet campaign trial (walk.n_steps = 6, as in sims/CAMPAIGN.md); for a push
    kind (``push_lateral``, ...) ``fraction`` is the push magnitude [N]."""
    from acmpc.campaign import PUSH_KINDS, CampaignSpec, trial_overrides, trial_specs

    cells = dict(push_levels=(fraction,)) if kind in PUSH_KINDS else dict(fractions=(fraction,))
    spec = next(
        s for s in trial_specs(CampaignSpec(config=str(ROOT / "configs/pybullet/walk.toml"), trials=trial + 1, sim="pybullet", seed=seed,
                                            kinds=(kind,), controllers=("adaptive",), overrides=("walk.n_steps=6",),
                                            body_mass_kg=90.27, **cells))
        if s["trial"] == trial
    )
    return load_scenario(spec["config"], [*trial_overrides(spec), *extra])


@pytest.mark.slow
def test_push_in_single_support_with_front_load_setup(tmp_path: Path) -> None:
    """Campaign seed 1 trial 8 (front-load set-up, 0 kg, a 70 N push at 5.2 s in single support).
    With gamma_over_mass = 16 on every axis and without anti wind-up, theta_hat integrates the tracking error the arms' saturated torques cause
    (the whole-body QP's forces leave the MPC's by up to 100 N) and winds up to (-61, 108, -100) N:
    the robot falls.  With the deficit filter (the estimator adapts on z2 minus the response to the
    whole-body QP's force deficit) it walks on and theta_hat stays near zero (no payload)."""
    sc = _campaign_trial("front", 0.0, 8)
    assert abs(np.linalg.norm(sc.push.force) - 69.7) < 0.1
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"], s
    assert np.linalg.norm(s["theta_hat_final"]) < 10.0, s["theta_hat_final"]
    log = np.load(tmp_path / "log.npz")
    assert np.abs(log["z2_deficit"]).max() > 0.05  # the filter did act
    # the mechanism, with the horizontal adaptation as fast as the vertical one (the gains before
    # gamma_over_mass became (8, 8, 64)): without the filter it winds up and falls, with it, it does not
    fast = ("adaptation.gamma_over_mass=[16, 16, 16]",)
    bare = run_pybullet(build_pybullet(_campaign_trial("front", 0.0, 8, extra=(*fast, "pybullet.adaptation_deficit=false"))), None, video=False)
    assert bare["fell"], "without the deficit filter this trial winds up and falls"
    filtered = run_pybullet(build_pybullet(_campaign_trial("front", 0.0, 8, extra=fast)), None, video=False)
    assert not filtered["fell"]


@pytest.mark.slow
def test_sideways_push_is_caught_by_step_timing() -> None:
    """Push-sweep seed 1 trial 6: 150 N for 0.2 s to the right at 2.0 s, the left foot 39 % into its
    swing (the push drives the capture point towards the stance foot).  With fixed step timing and
    10 cm outward footstep bounds the robot falls; with step-timing adaptation (the swing lands
    earlier, the next lift-off and swing come sooner) and 20 cm outwards it walks on."""
    sc = _campaign_trial("push_lateral", 150.0, 6)
    assert abs(np.linalg.norm(sc.push.force) - 150.0) < 0.1 and sc.controller.step_timing
    s = run_pybullet(build_pybullet(sc), None, video=False)
    assert not s["fell"], s
    assert s["step_retimes"], "the push should have changed the step timing"
    fixed = _campaign_trial("push_lateral", 150.0, 6, extra=("controller.step_timing=false", "mpc.step_upper=[0.1, 0.1]"))
    assert run_pybullet(build_pybullet(fixed), None, video=False)["fell"], "with fixed timing this push topples the robot"


@pytest.mark.slow
def test_sideways_push_caught_far_out_is_followed_by_a_side_step() -> None:
    """Push-sweep seed 1 trial 17: 175 N for 0.2 s to the left (a 10 kg box, a turning walk).  The catch
    lands far out; with the later footsteps left on the old path the other foot may come only 5 cm
    inwards, the stance stays as wide as the push moved the robot, and it falls when the catching foot
    lifts again.  With re-anchoring (and the 30 cm outward bound) the walk goes on from where the feet
    landed; without either it falls.  Pinned with the step-timing capture point that counts the
    angular momentum (`controller.step_timing_angular_momentum = true`, the default until 2026-12-17):
    with the LIPM capture point (now the default) or with the box as a closed loop (`wbc.hand_loop`),
    this catch does not land far enough out to need re-anchoring.  Pinned with the defaults it was found
    with until 2026-12-17: no leg collisions (`pybullet.leg_collisions = false`) and the 5 cm inward footstep
    bound; with leg collisions this catch fails, the lower legs meet (sims/CAMPAIGN.md, where the sideways
    falls come from)."""
    angular = ("controller.step_timing_angular_momentum=true", "pybullet.leg_collisions=false", "mpc.step_lower=[-0.1, -0.05]")
    sc = _campaign_trial("push_lateral", 175.0, 17, extra=angular)
    assert abs(np.linalg.norm(sc.push.force) - 175.0) < 0.1 and sc.controller.reanchor
    s = run_pybullet(build_pybullet(sc), None, video=False)
    assert not s["fell"], s
    assert any(r["reason"] == "reanchor" for r in s["replans"]), s["replans"]
    for off in ("controller.reanchor=false", "mpc.step_upper=[0.1, 0.2]"):
        other = _campaign_trial("push_lateral", 175.0, 17, extra=(*angular, off))
        assert run_pybullet(build_pybullet(other), None, video=False)["fell"], f"with {off} this push topples the robot"


@pytest.mark.slow
def test_heavy_front_load_on_a_turning_walk() -> None:
    """Campaign seed 1 trial 0, front load 22.57 kg, turning at 0.18 rad/s with a 37 N push: it fell
    (arms and pelvis driven into their joint stops, the MPC pulling the yaw momentum of the turn to
    zero).  With position limits in the whole-body QP and the turn's angular-momentum reference it
    walks on and ends within 5 mm of the height reference."""
    sc = _campaign_trial("front", 0.25, 0)
    assert abs(sc.walk.yaw_rate - 0.18) < 0.01
    s = run_pybullet(build_pybullet(sc), None, video=False)
    assert not s["fell"], s
    assert s["com_height_err_final_m"] <= 0.005, s["com_height_err_final_m"]
    assert s["wbc_failures"] == 0


@pytest.mark.slow
def test_one_hand_load_is_estimated() -> None:
    """8 kg at the right wrist (a point fixed in arm_right_7_link): the shoulder reaches its torque limit
    under the load itself, which must not stop the estimate (the hold looks at whether the commanded
    contact forces were realised, not at joint torques)."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / "walk.toml", [
        'payload.kind="point"', "payload.mass=8", 'payload.link="arm_right_7_link"', 'payload.offset_frame="link"',
        "payload.offset=[0, 0, 0]", "walk.n_steps=6", "output.plots=false",
    ])
    s = run_pybullet(build_pybullet(sc), None, video=False)
    assert not s["fell"], s
    assert s["theta_rel_err"] <= 0.05, s["theta_rel_err"]
    assert s["com_height_err_final_m"] <= 0.005, s["com_height_err_final_m"]


@pytest.mark.slow
def test_low_friction_turning_walk_keeps_its_height() -> None:
    """Ground friction 0.4, a 10 kg box, turning at 0.2 rad/s: under the old hold rule (any joint at its
    torque limit held theta_hat) the estimate was held for 416 ticks and the walk ended 21.5 mm low.
    The deficit filter adapts through it (measured 2026-12-17: theta_rel_err 0.0066, 0.24 mm)."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / "walk_payload.toml", [
        "pybullet.friction=0.4", "walk.yaw_rate=0.2", "output.plots=false",
    ])
    s = run_pybullet(build_pybullet(sc), None, video=False)
    assert not s["fell"], s
    assert s["qp_failures"] == 0 and s["wbc_failures"] == 0
    assert s["friction_violation_max_N"] <= 1e-6, s["friction_violation_max_N"]
    assert s["theta_rel_err"] <= 0.05, s["theta_rel_err"]
    assert s["com_height_err_final_m"] <= 0.005, s["com_height_err_final_m"]


def test_stance_contact_forces_match_the_mpc(box_two_steps) -> None:
    """In double support the ground forces PyBullet reports sum to the MPC's within 3 % of the weight carried."""
    s, out = box_two_steps
    log = np.load(out / "log.npz")
    t = log["t"]
    both = (log["active"][:, :4].any(1)) & (log["active"][:, 4:].any(1)) & (t >= 0.5)
    measured = log["foot_force_left"][both] + log["foot_force_right"][both]
    asked = log["mpc_force_left"][both] + log["mpc_force_right"][both]
    weight = (s["mass_kg"] + s["payload_mass_kg"]) * G
    err = np.linalg.norm(measured - asked, axis=1)
    assert np.median(err) <= 0.03 * weight, (np.median(err), weight)
    assert np.percentile(err, 90) <= 0.08 * weight, (np.percentile(err, 90), weight)


def test_cli_pybullet_writes_video(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "acmpc.cli", "run", str(ROOT / "configs" / "pybullet" / "stand.toml"), "--set", "duration_s=0.5", "--out", str(tmp_path), "--no-plots"],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "video.gif").stat().st_size > 1000
    assert (tmp_path / "summary.json").exists()


@pytest.mark.parametrize("robot", ["talos", "g1", "laikago"])
def test_the_robot_starts_on_the_plans_footholds(robot: str) -> None:
    """The plan puts the soles' midpoint (point feet: the CoM) at the origin; the URDF's reference pose puts
    the floating base there.  The world moves the robot onto the plan: every foot's sole centre (point foot:
    its frame) on its first footstep (`pybullet.start_on_plan`; off, Talos stands 8.8 mm behind its plan)."""
    from acmpc_sims.pybullet_loop import plan_start_offset

    cfg = ROOT / "configs" / "pybullet" / ("laikago_trot.toml" if robot == "laikago" else "walk.toml")
    sets = [] if robot == "laikago" else [f"robot.name={robot}"]
    for on in (True, False):
        run = build_pybullet(load_scenario(cfg, [*sets, f"pybullet.start_on_plan={str(on).lower()}"]))
        try:
            off = plan_start_offset(run.env, run.setup.controller.plan, run.wbc, run.setup.robot)
            if on:
                assert np.abs(off).max() < 1e-9, off
            elif robot == "talos":
                assert off == pytest.approx([0.0088, 0.0], abs=2e-4)
            elif robot == "g1":
                assert off == pytest.approx([-0.0364, 0.0], abs=2e-4)
        finally:
            run.env.close()


def test_g1_stands_and_walks_on_its_sole_centres(tmp_path: Path) -> None:
    """G1's sole centres are 35 mm ahead of its sole frames (`robot.sole_offset`): the swing targets move
    the frames, the landed footholds are the centres.  Measured before both were handled: the CoM stood
    34 mm off its reference (RMS) and walked 38 mm off; now 0.05 mm and 5 mm (10 steps)."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / "walk.toml",
                       ["robot.name=g1", "walk.n_steps=4", "walk.final_stand_s=1.0", "output.plots=false"])
    run = build_pybullet(sc)
    s = run_pybullet(run, tmp_path, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0, s
    assert s["touchdowns"] == [2, 2]
    assert s["com_err_rms_m"] < 0.012, s["com_err_rms_m"]
    ctrl = run.setup.controller
    for step in ctrl.plan.footsteps:  # each landed sole centre near its planned footstep
        if step.index in ctrl.footholds.landed:
            centre, _ = ctrl.footholds.landed[step.index]
            assert np.linalg.norm(centre[:2] - np.asarray(step.position[:2]) - ctrl.step_adjustments.get(step.index, 0.0)) < 0.015


@pytest.mark.slow
@pytest.mark.parametrize("config", ["g1_walk_payload.toml", "romeo_walk_payload.toml"])
def test_other_humanoids_carry_an_unknown_load_in_pybullet(config: str, tmp_path: Path) -> None:
    """G1 (the preset, 33 kg) with a 5 kg box in its hands, its config's 10 steps, and Romeo (a robot of the
    user's own, 40.5 kg) with 4 kg on its root link, four steps: both URDFs have links without an inertial
    tag (made massless in the world, as in Pinocchio) and sole frames off their soles' centres.  Measured:
    G1 theta_rel_err 0.028, final height error 0.24 mm; Romeo (10 steps) 0.0009, 0.07 mm.  G1 runs the
    whole walk since its config takes the vertical deficit from the ground (2026-12-24): after 4 steps its
    estimate's sideways part is mid-sway (-2.4 N, theta_rel_err 0.0504; 0.0085 with the plan's deficit)."""
    steps = 10 if config.startswith("g1") else 4
    sc = load_scenario(ROOT / "configs" / "pybullet" / config, [f"walk.n_steps={steps}", "output.plots=false"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0, s
    assert s["theta_rel_err"] < 0.05, s["theta_rel_err"]
    assert s["com_height_err_final_m"] < 0.005


@pytest.mark.parametrize("config", ["laikago_trot.toml", "laikago_trot_uneven.toml", "go2_trot_payload.toml", "go1_trot_payload.toml",
                                    "a1_trot_payload.toml"])
def test_quadruped_trots_in_pybullet(config: str, tmp_path: Path) -> None:
    """Point feet, four trot steps in PyBullet through the same loop, whole-body QP and log: Laikago
    on flat ground and, with its unknown 18 kg box, over random blocks up to 4 cm the controller does
    not know; Go2 with an unknown 7.7 kg box; Go1 and A1, robots of the user's own (not presets), with 6 kg
    (A1's root link has no inertial tag)."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / config, ["walk.n_steps=4", "output.plots=false", "output.video=false"])
    run = build_pybullet(sc)
    assert run.env.foot_names == ("FL", "FR", "RL", "RR") and run.wbc.contacts.n_points == 4
    s = run_pybullet(run, tmp_path, video=False)
    assert not s["fell"], s
    assert s["touchdowns"] == [2, 2, 2, 2]
    assert s["distance_m"] > 0.1 and s["com_height_err_final_m"] < 0.005
    assert s["wbc_failures"] == 0 and s["qp_failures"] == 0
    log = np.load(tmp_path / "log.npz")
    assert log["forces"].shape[1:] == (4, 3) and "foot_force_fl" in log.files


def _stand_with_a_load(config: str, out: Path, *overrides: str):
    """(scenario, summary, log, the ground's vertical force [N] per tick, the robot's weight [N]) of a stand
    (no steps, a 2 s final stand) with a scheduled load; it must not fall or fail a solve."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / config,
                       ["walk.n_steps=0", "walk.final_stand_s=2.0", *overrides, "output.plots=false", "output.video=false"])
    s = run_pybullet(build_pybullet(sc), out, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0
    log = np.load(out / "log.npz")
    ground = sum(log[k][:, 2] for k in log.files if k.startswith("foot_force_"))
    return sc, s, log, ground, s["mass_kg"] * G


@pytest.mark.parametrize("config", ["walk_payload.toml", "laikago_trot_payload.toml"])
def test_a_box_picked_up_later_weighs_from_then_on(config: str, tmp_path: Path) -> None:
    """``payload.start_s`` / ``ramp_s`` with a box: it is in the hands (on the trunk) from t = 0 and its
    weight grows from start_s over ramp_s (a load picked up), as theta_true says.  The box used to weigh
    its full mass from t = 0 while the log's theta_true said 0 until start_s."""
    sc, s, log, ground, weight = _stand_with_a_load(config, tmp_path, "walk.initial_stand_s=2.0", "payload.start_s=1.0",
                                                    "payload.ramp_s=0.5")
    before = (log["t"] > 0.6) & (log["t"] < 1.0)
    after = log["t"] > 3.5
    assert np.abs(ground[before] / weight - 1.0).max() < 0.02  # the box weighs (almost) nothing yet
    assert np.abs(log["theta_hat"][before, 2]).max() < 5.0
    np.testing.assert_allclose(log["theta_true"][before], 0.0)
    assert np.abs(ground[after] / (weight + sc.payload.mass * G) - 1.0).max() < 0.02
    assert s["theta_rel_err"] < 0.05


@pytest.mark.parametrize("config,kind", [("walk_payload.toml", "box"), ("laikago_trot_payload.toml", "box"),
                                         ("walk_payload.toml", "point")])
def test_a_load_put_down_stops_weighing_and_the_estimate_follows(config: str, kind: str, tmp_path: Path) -> None:
    """``payload.profile`` picks the load up (0 to 0.5 s) and puts it down (2.5 to 3 s).  The ground
    then carries the robot's weight alone (a box's mass goes to 1 g in the hands; a point load's force to
    0), theta_true says so, and theta_hat returns to zero; before, both carried the load.  (The estimate
    rings for about 1.5 s after each change: Talos's box, standing, overshoots by 26 % and is within 3 %
    1.7 s after the ramp.)"""
    sc, s, log, ground, weight = _stand_with_a_load(config, tmp_path, "walk.initial_stand_s=3.0", f"payload.kind=\"{kind}\"",
                                                    "payload.ramp_s=0", "payload.profile=[[0, 0], [0.5, 1], [2.5, 1], [3, 0]]")
    load = sc.payload.mass * G
    carried = (log["t"] > 2.2) & (log["t"] < 2.5)
    after = log["t"] > 4.7
    assert np.abs(ground[carried] / (weight + load) - 1.0).max() < 0.02
    assert np.abs(log["theta_hat"][carried, 2] + load).max() < 0.05 * load
    assert np.abs(ground[after] / weight - 1.0).max() < 0.02  # the load is gone
    np.testing.assert_allclose(log["theta_true"][after], 0.0)
    assert np.abs(log["theta_hat"][after, 2]).max() < 0.05 * load, np.abs(log["theta_hat"][after, 2]).max()
    assert s["theta_rel_err"] is None and s["theta_err_N"] < 0.02 * load, s["theta_err_N"]


def test_anymal_stands_on_its_sphere_bottoms(tmp_path: Path) -> None:
    """ANYmal C's foot spheres are centred 22.5 mm up the shank from its foot frames: the contact is 7 mm
    beside the frame.  With the contact put below the frame (the earlier point-foot model) the whole-body
    QP's torques made the ground push 8 N more than the MPC asked for, and the estimator took those 8 N
    for an upward payload (theta_hat_z = +8.1 N while standing unloaded); with the sphere's bottom the
    realised and the commanded forces agree."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / "anymal_c_trot_payload.toml",
                       ["payload.mass=0", "walk.n_steps=0", "walk.initial_stand_s=1.0", "walk.final_stand_s=0.5",
                        "output.plots=false", "output.video=false"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0
    log = np.load(tmp_path / "log.npz")
    feet = ("lf", "rf", "lh", "rh")
    late = log["t"] > 1.0
    measured = sum(log[f"foot_force_{f}"][late, 2] for f in feet)
    commanded = sum(log[f"mpc_force_{f}"][late, 2] for f in feet)
    assert np.abs(measured - commanded).max() < 1.0, np.abs(measured - commanded).max()
    assert abs(log["theta_hat"][-1, 2]) < 1.0, log["theta_hat"][-1]


@pytest.mark.slow
def test_anymal_carries_an_unknown_load_that_the_nominal_mpc_falls_with(tmp_path: Path) -> None:
    """ANYmal C, a robot of the user's own (URDF, SRDF standing configuration, foot spheres from the
    URDF), trots 8 steps with an unknown 20 kg (38 %) box on its trunk; the nominal MPC falls within 1.1 s."""
    base = ["walk.n_steps=8", "output.plots=false", "output.video=false"]
    cfg = ROOT / "configs" / "pybullet" / "anymal_c_trot_payload.toml"
    s = run_pybullet(build_pybullet(load_scenario(cfg, base)), tmp_path / "a", video=False)
    assert not s["fell"], s
    assert s["theta_rel_err"] < 0.05 and s["com_height_err_final_m"] < 0.005, s
    nominal = load_scenario(cfg, [*base, "controller.adaptive=false", "controller.stability_constraints=false"])
    assert run_pybullet(build_pybullet(nominal), tmp_path / "n", video=False)["fell"]


def test_a_damped_light_arm_stands_still_when_the_whole_body_qp_knows_its_damping(tmp_path: Path) -> None:
    """B1 with a Z1 arm: the URDF damps the arm's joints (1-2 N m s/rad on links of 0.3-1.2 kg) and PyBullet
    applies it.  With the damping in the whole-body QP's dynamics the unloaded robot stands with the ground
    giving the commanded forces and no estimated payload; without it (the old QP) the wrist and gripper
    shook at PyBullet's 100 rad/s cap, the ground force missed the command by ~10 N and the estimator took
    that for a 25 N payload."""
    cfg = ROOT / "configs" / "pybullet" / "b1_z1_trot_payload.toml"
    base = ["payload.mass=0", "walk.n_steps=0", "walk.initial_stand_s=1.5", "walk.final_stand_s=0.5",
            "output.plots=false", "output.video=false"]
    feet = ("fl", "fr", "rl", "rr")
    out = {}
    for damping in (True, False):
        d = tmp_path / str(damping)
        s = run_pybullet(build_pybullet(load_scenario(cfg, [*base, f"wbc.joint_damping={str(damping).lower()}"])), d, video=False)
        assert not s["fell"], s
        log = np.load(d / "log.npz")
        late = log["t"] > 1.0
        err = np.abs(sum(log[f"foot_force_{f}"][late] - log[f"mpc_force_{f}"][late] for f in feet)).max()
        out[damping] = (err, np.linalg.norm(log["theta_hat"][-1]))
    assert out[True][0] < 0.5 and out[True][1] < 0.1, out
    assert out[False][1] > 5.0, out


@pytest.mark.slow
def test_solo12_trots_when_its_small_forces_outweigh_the_trunk_task(tmp_path: Path) -> None:
    """Solo12 (2.5 kg, mesh feet): with the whole-body QP's default force weight (1 per N^2, sized for
    forces of hundreds of N) the QP traded the MPC's few-N lateral forces for its trunk-orientation task,
    the CoM drifted sideways and the unloaded trot fell at 5.1 s (it used to be listed as unsolved).  With
    the config's weight (5000) it trots the whole run, and it carries an unknown 1 kg (40 %) box that
    the nominal MPC falls with."""
    cfg = ROOT / "configs" / "pybullet" / "solo12_trot_payload.toml"
    quiet = ["output.plots=false", "output.video=false"]
    default = run_pybullet(build_pybullet(load_scenario(cfg, [*quiet, "payload.mass=0", "wbc.w_force=1.0"])), tmp_path / "d", video=False)
    assert default["fell"] and default["duration_s"] < 8.0, default
    s = run_pybullet(build_pybullet(load_scenario(cfg, [*quiet, "payload.mass=0"])), tmp_path / "u", video=False)
    assert not s["fell"] and s["com_err_rms_m"] < 0.01, s
    base = [*quiet, "walk.n_steps=8"]
    s = run_pybullet(build_pybullet(load_scenario(cfg, base)), tmp_path / "a", video=False)
    assert not s["fell"] and s["qp_failures"] == 0 and s["wbc_failures"] == 0, s
    assert s["theta_rel_err"] < 0.05 and s["com_height_err_final_m"] < 0.005, s
    nominal = load_scenario(cfg, [*base, "controller.adaptive=false", "controller.stability_constraints=false"])
    assert run_pybullet(build_pybullet(nominal), tmp_path / "n", video=False)["fell"]


@pytest.mark.slow
def test_unknown_lateral_offset_of_a_quadruped_payload_is_estimated_as_a_moment(tmp_path: Path) -> None:
    """Laikago, 18 kg box on the trunk 3 cm to the left of where the controller puts theta: the
    unknown moment (-18 * 9.81 * 0.03 = -5.3 N m about x) rolled the trunk past 20 deg and it fell
    within 1.4 s without `acmpc.attitude`; with it the moment is estimated and the trunk levels."""
    base = ["payload.offset=[0.0, 0.03, 0.1]", "walk.n_steps=6", "output.plots=false", "output.video=false"]
    sc = load_scenario(ROOT / "configs" / "pybullet" / "laikago_trot_payload.toml", base)
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"], s
    log = np.load(tmp_path / "log.npz")
    true_roll_moment = -sc.payload.mass * G * 0.03
    assert abs(log["moment_hat"][-1, 0] - true_roll_moment) <= 0.2 * abs(true_roll_moment), log["moment_hat"][-1]
    assert abs(np.degrees(log["base_rpy"][-1, 0])) < 1.0
    assert s["com_height_err_final_m"] <= 0.005
    # without the attitude terms it falls (pinned without the step timing of four-foot gaits, as it was measured: with
    # `controller.step_timing_groups` following the whole DCM error the swinging pair lands early as the trunk rolls
    # and that run stands, measured 2026-12-25)
    off = load_scenario(ROOT / "configs" / "pybullet" / "laikago_trot_payload.toml",
                        [*base, "attitude.kp=[0, 0, 0]", "attitude.gamma=[0, 0, 0]", "controller.step_timing_groups=false"])
    assert run_pybullet(build_pybullet(off), None, video=False)["fell"]


@pytest.mark.slow
def test_measured_force_deficit_keeps_a_loaded_sideways_trot(tmp_path: Path) -> None:
    """Laikago with its unknown 18 kg box trotting sideways at -0.1 m/s: with the estimator's deficit
    taken from PyBullet's measured ground force (`pybullet.adaptation_deficit_source = "measured"`)
    it trots the whole run.  With the whole-body QP's forces (the default) a slow lateral oscillation
    of theta_hat_y and the CoM grew until it fell at 10.1 s, before theta was put at the box's mount
    (`controller.payload_mount`); now the default trots it too (2.2 cm rms, README known issues)."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / "laikago_trot_payload.toml",
                       ["walk.forward_speed=0.0", "walk.lateral_speed=-0.1", 'pybullet.adaptation_deficit_source="measured"',
                        "output.plots=false", "output.video=false"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"], s
    log = np.load(tmp_path / "log.npz")
    err_y = (log["com"] - log["com_ref"])[log["t"] > 1.0, 1]
    assert float(np.sqrt(np.mean(err_y**2))) < 0.03 and s["com_height_err_final_m"] < 0.005
    assert np.abs(log["wbc_force_deficit"]).max() > 1.0  # the measured deficit reaches the estimator


@pytest.mark.slow
def test_go2_turns_in_place_with_its_box(tmp_path: Path) -> None:
    """Go2 with its unknown 7.7 kg box, trotting in place while turning at 0.2 rad/s: the box's pitch
    moment is estimated in the heading frame (it turns with the trunk) and the whole-body QP follows the
    MPC's forces (`wbc.w_force = 100`).  With the moment estimate in world axes the estimate went stale as
    the robot turned, and with w_force = 1 the CoM drifted 5-15 cm ahead: both fell (3.7 and 4.9 s)."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / "go2_trot_payload.toml",
                       ["walk.forward_speed=0.0", "walk.yaw_rate=0.2", "output.plots=false", "output.video=false"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"], s
    log = np.load(tmp_path / "log.npz")
    err = (log["com"] - log["com_ref"])[log["t"] > 1.0, :2]
    assert float(np.sqrt(np.mean(err**2))) < 0.03 and s["com_height_err_final_m"] < 0.005
    heading = float(np.degrees(log["base_rpy"][-1, 2]))
    assert heading > 90.0  # 26 steps of 0.35 s at 0.2 rad/s: 25 yawed steps, 100 deg
    # the pitch moment of the box 5 cm ahead (7.7 kg g 0.05 m = 3.8 N m), in the heading frame
    assert log["moment_hat"][-1] @ np.array([-np.sin(np.radians(heading)), np.cos(np.radians(heading)), 0.0]) > 2.0


@pytest.mark.slow
def test_go2_box_height_is_known_through_its_mount(tmp_path: Path) -> None:
    """Go2, its 7.7 kg box 10 cm above the trunk origin and 2.7 cm to the side (a campaign draw,
    turning at 0.18 rad/s).  With theta put at the trunk origin the box's height goes unmodelled: the
    light trunk rolled +-25-40 deg and fell at 2.7 s.  With the mount the configs give
    (`controller.payload_mount`, 8 cm: 2 cm below the box's true height) the trunk levels; the lateral
    offset is still unknown and estimated as a moment."""
    # the legs' force cap (on by default since) is off: this pins the mount's effect (with the cap the
    # run stands too: |roll| 1.3 deg, |pitch| 3.2 deg after 6 s)
    base = ["payload.offset=[-0.02135, 0.026919, 0.1]", "walk.forward_speed=0.2", "walk.yaw_rate=0.18",
            "pybullet.force_cap_ratio=0", "output.plots=false", "output.video=false"]
    sc = load_scenario(ROOT / "configs" / "pybullet" / "go2_trot_payload.toml", base)
    assert sc.controller.payload_mount == (0.0, 0.0, 0.08)
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"], s
    log = np.load(tmp_path / "log.npz")
    # the load applied at t = 0 rolls the trunk 17 deg while theta_hat and tau_hat converge; it then levels
    # (measured: max |roll| 8.2 deg in 2-3 s, 1.9 deg in 4-6 s, 0.9 deg and |pitch| 2.6 deg after 6 s; on
    # 2026-12-17, an AMD machine with the solvers' AVX2 builds, |roll| 1.4 and |pitch| 3.05 deg after 6 s)
    late = np.degrees(log["base_rpy"][log["t"] > 6.0, :2])
    assert np.abs(late).max() < 4.0, np.abs(late).max(axis=0)
    assert s["com_height_err_final_m"] < 0.005
    # without the mount, with the 5 cm footstep bounds of its config until 2026-12-25 and no step timing of four-foot
    # gaits (with today's 15 cm, or with `controller.step_timing_groups` following the whole DCM error, the feet catch
    # the roll), the trunk does not level: measured, it fell at 3.2 s with quadprog in the whole-body QP, and with
    # daqp (the default since 2026-12-25; the same torques to 8e-11 N m per call) it stands rolling 26-42 deg to the
    # end (theta_rel_err 0.11, CoM rms 79 mm, against 0.055 and 15 mm with the mount)
    off = load_scenario(ROOT / "configs" / "pybullet" / "go2_trot_payload.toml",
                        [*base, "controller.payload_mount=[0, 0, 0]", "mpc.step_lower=[-0.05, -0.05]", "mpc.step_upper=[0.05, 0.05]",
                         "controller.step_timing_groups=false"])
    s_off = run_pybullet(build_pybullet(off), tmp_path / "off", video=False)
    if not s_off["fell"]:
        log_off = np.load(tmp_path / "off" / "log.npz")
        assert np.degrees(np.abs(log_off["base_rpy"][log_off["t"] > 6.0, 0])).max() > 10.0


@pytest.mark.slow
def test_go1_catches_a_sideways_push_with_its_15cm_footstep_bounds() -> None:
    """Go1 with its 6 kg box, a 50 N sideways push of 0.2 s at 3.1 s (10 N s on 19 kg: the capture point moves
    about 9 cm).  The footstep bounds alone (no step timing of four-foot gaits, `controller.step_timing_groups`,
    as they were measured): with the config's 15 cm either way the feet land under it; with the 5 cm the
    Unitree configs had until 2026-12-25 it falls (measured: at 4.03 s).  With the step timing too it stands
    (measured: 3 retimes, final height error 3.1 mm)."""
    base = ["push.force=[0, 50, 0]", "push.start_s=3.1", "push.duration_s=0.2", "walk.n_steps=12",
            "output.plots=false", "output.video=false"]
    narrow = ["mpc.step_lower=[-0.05, -0.05]", "mpc.step_upper=[0.05, 0.05]"]
    cfg = ROOT / "configs" / "pybullet" / "go1_trot_payload.toml"
    sc = load_scenario(cfg, [*base, "controller.step_timing_groups=false"])
    assert sc.mpc.step_upper == (0.15, 0.15)
    s = run_pybullet(build_pybullet(sc), None, video=False)
    assert not s["fell"], s
    assert s["com_height_err_final_m"] < 0.005
    assert run_pybullet(build_pybullet(load_scenario(cfg, [*base, *narrow, "controller.step_timing_groups=false"])), None, video=False)["fell"]
    timed = run_pybullet(build_pybullet(load_scenario(cfg, [*base, "controller.step_timing_groups=true"])), None, video=False)
    assert not timed["fell"] and any(r["phase"] == "group_swing" for r in timed["step_retimes"])
    assert timed["com_height_err_final_m"] < 0.005


@pytest.mark.slow
def test_go2_lands_its_swinging_pair_early_after_a_push_of_half_its_weight() -> None:
    """Go2 with 4.8 kg on its trunk (seed-11 trial 10 of the push campaign, `sims/CAMPAIGN.md`, "step timing for
    quadrupeds"): a 79 N push of 0.2 s, mostly sideways, early in a swing.  With the step timing of gaits of
    more feet (`controller.step_timing_groups`, `acmpc.step_timing.choose_group_touchdown`) the swinging pair
    lands early (measured: 86 ms) and the trot goes on; without it the robot tips about its standing diagonal
    and falls (measured: at 3.44 s)."""
    base = ["walk.n_steps=10", "payload.mass=4.83", "walk.forward_speed=0.18373", "walk.yaw_rate=0.060565",
            "payload.offset=[-0.015229, -0.003184, 0.1]", "pybullet.friction=0.88942", "push.force=[23.2305, 75.1655, 0.0]",
            "push.start_s=2.4959", "push.duration_s=0.2", "output.plots=false", "output.video=false"]
    cfg = ROOT / "configs" / "pybullet" / "go2_trot_payload.toml"
    s = run_pybullet(build_pybullet(load_scenario(cfg, [*base, "controller.step_timing_groups=true"])), None, video=False)
    assert not s["fell"], s
    first = s["step_retimes"][0]
    assert first["phase"] == "group_swing" and 2.5 < first["t"] < 2.8
    (old, new), (lift, lift_kept) = first["events_s"]
    assert new < old - 0.05 and lift == lift_kept  # lands early, the next pair lifts when planned
    assert s["com_height_err_final_m"] < 0.005
    off = run_pybullet(build_pybullet(load_scenario(cfg, [*base, "controller.step_timing_groups=false"])), None, video=False)
    assert off["fell"] and not off.get("step_retimes")


def test_force_cap_is_where_a_leg_joint_reaches_its_torque_limit() -> None:
    """`pybullet.force_cap_ratio`: each point foot's cap f is the normal force at which the first joint of
    its leg reaches ratio x its URDF torque limit (|J' f e_z| <= ratio tau_max, one joint at equality);
    off (0) and for humanoids the MPC gets no cap."""
    import pinocchio as pin

    from acmpc_sims.pybullet_loop import PybulletPlant

    sc = load_scenario(ROOT / "configs" / "pybullet" / "laikago_stand.toml", ["pybullet.force_cap_ratio=0.9", "output.video=false"])
    plant = PybulletPlant(build_pybullet(sc), video=False)
    plant.sense(0)
    caps = plant.mpc_inputs(0.0).force_cap
    env = plant.run.env
    assert caps is not None and caps.shape == (4,)
    for cap, fid in zip(caps, plant.run.wbc.sole_ids):
        tau = pin.computeFrameJacobian(env.model, env.data, plant.q, fid, pin.LOCAL_WORLD_ALIGNED)[:3, 6:].T @ np.array([0.0, 0.0, cap])
        ratio = np.abs(tau) / env.model.effortLimit[6:]
        assert ratio.max() == pytest.approx(0.9, rel=1e-9)  # one joint at 90 % of its limit, none above
        assert 100.0 < cap < 2000.0
    off = PybulletPlant(build_pybullet(load_scenario(ROOT / "configs" / "pybullet" / "laikago_stand.toml",
                                                     ["pybullet.force_cap_ratio=0", "output.video=false"])), video=False)
    off.sense(0)
    assert off.mpc_inputs(0.0).force_cap is None
    biped = PybulletPlant(build_pybullet(load_scenario(ROOT / "configs" / "pybullet" / "walk.toml",
                                                       ["pybullet.force_cap_ratio=0.9", "output.video=false"])), video=False)
    biped.sense(0)
    assert biped.mpc_inputs(0.0).force_cap is None


@pytest.mark.slow
def test_laikago_on_blocks_keeps_its_load_within_what_its_legs_can_push(tmp_path: Path) -> None:
    """Laikago, 18 kg (71 %) box over unknown 4 cm blocks, a campaign draw (seed 1, trial 20: 0.22 m/s,
    -0.11 rad/s, friction 0.65).  Without the force cap the MPC put 450-630 N on one foot of the
    diagonal, its knee sat at its 55 N m limit, the realised forces fell short, the CoM ran 33 cm
    sideways and it fell at 5.2 s.  With each foot's normal force capped at 90 % of what its leg's
    torque limits allow (`pybullet.force_cap_ratio`) it trots the 10 s.  That fall came with the robot
    started 4.9 mm off its plan (as before `pybullet.start_on_plan`, 2026-12-23); started on the plan the
    uncapped MPC asks at most 379 N and this trial stands without the cap too, so the counterfactual is
    pinned in the old start.  The footstep bounds are the 10 cm it was measured with: with the 15 cm of the
    config since 2026-12-25 it stands too, but the MPC, still within each foot's cap, asks up to 436 N (measured)."""
    base = ["mpc.step_lower=[-0.1, -0.1]", "mpc.step_upper=[0.1, 0.1]", 'payload.kind="box"', 'pybullet.terrain="blocks"', "pybullet.swing_height_m=0.08", "payload.mass=18.06",
            "walk.forward_speed=0.21720635771473845", "walk.yaw_rate=-0.11062524860883238",
            "payload.offset=[0.016317, 0.027458, 0.100000]", "pybullet.terrain_seed=1020",
            "pybullet.friction=0.6452525066609401", "push.force=[6.1532, 16.9101, 0.0]", "push.start_s=5.0414",
            "push.walk_phase=0.501811", "push.duration_s=0.2", "output.plots=false", "output.video=false"]
    sc = load_scenario(ROOT / "configs" / "pybullet" / "laikago_trot_payload.toml", [*base, "pybullet.force_cap_ratio=0.9"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"], s
    assert s["com_height_err_final_m"] < 0.005
    log = np.load(tmp_path / "log.npz")
    mpc_fz = np.stack([log[f"mpc_force_{k}"][:, 2] for k in ("fl", "fr", "rl", "rr")], axis=1)
    assert mpc_fz.max() < 400.0  # measured: 332-374 N at most (633 N without the cap)
    assert np.all(mpc_fz <= log["force_cap"] + 1e-6)  # each foot within what its leg can push, every tick
    off = load_scenario(ROOT / "configs" / "pybullet" / "laikago_trot_payload.toml",
                        [*base, "pybullet.force_cap_ratio=0", "pybullet.start_on_plan=false"])
    assert run_pybullet(build_pybullet(off), None, video=False)["fell"]


def test_lower_leg_clearance_is_measured_and_reported(tmp_path: Path) -> None:
    """PyBullet loads the robot without self-collision, so nothing stops the legs passing through each other:
    the loop measures the closest distance between the lower legs (knee down) every MPC tick.  A plain walk keeps
    them apart; legs crossed by hand (hip roll inwards) give a negative distance; quadrupeds report None."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / "walk.toml", ["walk.n_steps=2", "output.plots=false", "output.video=false"])
    run = build_pybullet(sc)
    env = run.env
    assert set(env.lower_legs) == {"left", "right"} and all(len(v) >= 2 for v in env.lower_legs.values())
    q, _ = env.state()
    apart = env.leg_clearance()
    assert 0.01 < apart <= 0.05
    crossed = q.copy()
    for name, angle in (("leg_left_2_joint", -0.35), ("leg_right_2_joint", 0.35)):  # both hips rolled inwards
        crossed[env.model.joints[env.model.getJointId(name)].idx_q] = angle
    env.reset_state(crossed)
    assert env.leg_clearance() < 0.0
    env.reset_state(q)
    s = run_pybullet(run, tmp_path, video=False)
    assert not s["fell"]
    assert s["leg_penetration_ticks"] == 0 and s["leg_clearance_min_m"] > 0.01
    log = np.load(tmp_path / "log.npz")
    assert log["leg_clearance"].shape == (s["mpc_ticks"],)
    quad = build_pybullet(load_scenario(ROOT / "configs" / "pybullet" / "go2_stand.toml", ["output.video=false"]))
    assert quad.env.leg_clearance() is None


def test_leg_collisions_make_the_lower_legs_collide() -> None:
    """`pybullet.leg_collisions`: the lower legs (knee down) collide with each other and nothing else of the
    robot does: legs crossed by hand give leg-leg contacts, the standing robot none; point feet ignore it."""
    import pybullet as p

    run = build_pybullet(load_scenario(ROOT / "configs" / "pybullet" / "walk.toml", ["output.video=false", "pybullet.leg_collisions=true"]))
    env = run.env
    q, _ = env.state()
    p.performCollisionDetection(physicsClientId=env.client)
    assert not p.getContactPoints(env.robot, env.robot, physicsClientId=env.client)
    for _ in range(5):
        p.stepSimulation(physicsClientId=env.client)
    assert len(p.getContactPoints(env.robot, env.plane, physicsClientId=env.client)) >= 8  # both soles on the ground
    crossed = q.copy()
    for name, angle in (("leg_left_2_joint", -0.35), ("leg_right_2_joint", 0.35)):
        crossed[env.model.joints[env.model.getJointId(name)].idx_q] = angle
    env.reset_state(crossed)
    p.performCollisionDetection(physicsClientId=env.client)
    pairs = {(c[3], c[4]) for c in p.getContactPoints(env.robot, env.robot, physicsClientId=env.client)}
    left, right = set(env.lower_legs["left"]), set(env.lower_legs["right"])
    assert pairs and all((a in left and b in right) or (a in right and b in left) for a, b in pairs), pairs
    quad = build_pybullet(load_scenario(ROOT / "configs" / "pybullet" / "go2_stand.toml", ["output.video=false", "pybullet.leg_collisions=true"]))
    assert quad.env.lower_legs == {}
    off = build_pybullet(load_scenario(ROOT / "configs" / "pybullet" / "walk.toml", ["output.video=false", "pybullet.leg_collisions=false"]))
    off.env.reset_state(crossed)
    p.performCollisionDetection(physicsClientId=off.env.client)
    assert not p.getContactPoints(off.env.robot, off.env.robot, physicsClientId=off.env.client)  # they pass through


@pytest.mark.slow
def test_a_crawl_carries_a_box_the_trot_cannot(tmp_path: Path) -> None:
    """Laikago with an unknown 30 kg (118 %) box on its trunk: crawling (one foot at a time,
    `configs/pybullet/laikago_crawl_payload.toml`, eight steps: every foot twice) it stands on three feet
    during every swing, estimates the box and ends level; trotting with the same box (each bent knee of the
    standing diagonal pushing half the load) it falls in its first steps (measured: at 1.7 s)."""
    sc = load_scenario(ROOT / "configs" / "pybullet" / "laikago_crawl_payload.toml",
                       ["walk.n_steps=8", "output.plots=false", "output.video=false"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0, s
    assert s["touchdowns"] == [2, 2, 2, 2]
    assert s["theta_rel_err"] < 0.05 and s["com_height_err_final_m"] < 0.005
    log = np.load(tmp_path / "log.npz")
    walking = (log["t"] > 0.6) & (log["t"] < s["duration_s"] - 1.0)
    assert log["active"][walking].sum(axis=1).min() == 3  # three feet planned down in every swing
    trot = load_scenario(ROOT / "configs" / "pybullet" / "laikago_trot_payload.toml",
                         ["payload.mass=30.0", "walk.n_steps=8", "output.plots=false", "output.video=false"])
    assert run_pybullet(build_pybullet(trot), None, video=False)["fell"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, slower_swing_s, height_err_max_m",
    [("laikago_pace", 0.3, 0.01), ("laikago_bound", 0.2, 0.03)],
)
def test_pace_and_bound_walk_at_their_own_swing_time(tmp_path: Path, name: str, slower_swing_s: float,
                                                     height_err_max_m: float) -> None:
    """Laikago paces (the side pairs, 0.25 s swing, an unknown 5 kg box) and bounds (front pair, rear pair,
    0.15 s swing, 10 kg): two feet stand in every swing, the box is estimated, the walk ends near its height;
    with a longer swing the pendulum about the standing pair's line outgrows the catch and the same config
    falls (measured: pace at 0.3 s falls at 3.2 s, bound at 0.2 s at 1.4 s; sims/CAMPAIGN.md)."""
    cfg = ROOT / "configs" / "pybullet" / f"{name}.toml"
    sc = load_scenario(cfg, ["walk.n_steps=10", "output.plots=false", "output.video=false"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0, s
    assert s["touchdowns"] == [5, 5, 5, 5]
    assert s["theta_rel_err"] < 0.05 and s["com_height_err_final_m"] < height_err_max_m
    log = np.load(tmp_path / "log.npz")
    walking = (log["t"] > 0.6) & (log["t"] < s["duration_s"] - 1.0)
    assert log["active"][walking].sum(axis=1).min() == 2  # two feet planned down in every swing
    slower = load_scenario(cfg, [f"walk.single_support_s={slower_swing_s}", "walk.n_steps=10",
                                 "output.plots=false", "output.video=false"])
    assert run_pybullet(build_pybullet(slower), None, video=False)["fell"]


@pytest.mark.slow
def test_g1_front_load_runaway_stops_with_the_ground_s_vertical_force() -> None:
    """G1, an unknown 3.33 kg point load 0.35 m ahead of the pelvis (seed-5 campaign trial 2, front 10 %):
    with the default deficit (the whole-body QP's planned forces) theta_hat_z runs away from -33 N to below
    -150 N once the walk has stopped and G1 falls; with the vertical deficit from PyBullet's measured ground
    force (`pybullet.adaptation_deficit_source = "measured_vertical"`) it stands with the load estimated
    (sims/results/campaign_other_robots/deficit_measured_vertical/NOTE.md)."""
    from acmpc import campaign as camp

    config = str(ROOT / "configs" / "pybullet" / "g1_walk_payload.toml")
    spec = camp.CampaignSpec(config=config, trials=3, sim="pybullet", seed=5, kinds=("front",), fractions=(0.1,),
                             controllers=("adaptive",), overrides=("walk.n_steps=6",))
    trial = [s for s in camp.trial_specs(spec) if s["trial"] == 2][0]
    runs = {}
    for source in ("wbc", "measured_vertical"):
        sc = load_scenario(config, [*camp.trial_overrides(trial), f'pybullet.adaptation_deficit_source="{source}"'])
        runs[source] = run_pybullet(build_pybullet(sc), None, video=False)
    assert runs["wbc"]["theta_rel_err"] > 1.0, runs["wbc"]  # the run-away (on this machine it then falls, at 7.2 s)
    s = runs["measured_vertical"]
    assert not s["fell"] and s["theta_rel_err"] < 0.05 and s["com_height_err_final_m"] < 0.005, s


@pytest.mark.slow
def test_force_bias_keeps_the_payload_estimate_and_the_height(tmp_path: Path) -> None:
    """Go2 standing with its unknown 7.7 kg box (5 s).  Its feet touch 4.1 mm from the modelled point, so the
    ground gives 2.6 N more than the whole-body QP plans.  With the vertical deficit from the ground
    (`pybullet.adaptation_deficit_source = "measured_vertical"`) theta_hat_z is the box's weight, but that
    gap is nowhere taken up and the CoM stands about 6 mm high; with `pybullet.wbc_force_bias_s = 1` the
    gap is taken off the forces asked of the whole-body QP: the same estimate and the height within 1 mm.
    (The default, `"wbc"`, takes the gap into theta_hat_z: 2.6 N light, height right.)"""
    runs = {}
    for bias_s in (0.0, 1.0):
        sc = load_scenario(ROOT / "configs" / "pybullet" / "go2_stand.toml",
                           ['pybullet.adaptation_deficit_source="measured_vertical"', f"pybullet.wbc_force_bias_s={bias_s}",
                            "output.plots=false", "output.video=false"])
        out = tmp_path / f"bias_{bias_s:g}"
        runs[bias_s] = (run_pybullet(build_pybullet(sc), out, video=False), np.load(out / "log.npz"))
    for bias_s, (s, log) in runs.items():
        weight = s["theta_true"][2]
        assert not s["fell"] and abs(s["theta_hat_final"][2] - weight) <= 0.01 * abs(weight), (bias_s, s)
    (s0, log0), (s1, log1) = runs[0.0], runs[1.0]
    assert s0["com_height_err_final_m"] > 0.003, s0  # the model's gap left as a height offset
    assert s1["com_height_err_final_m"] < 0.001, s1
    assert np.all(log0["wbc_force_bias"] == 0.0)
    assert 1.0 < log1["wbc_force_bias"][-1, 2] < 5.0 and np.all(log1["wbc_force_bias"][:, :2] == 0.0)  # [N], vertical only


def test_a_force_with_a_massless_box_does_not_anchor_the_robot(tmp_path: Path) -> None:
    """`go2_trot.toml` carries a box of 0 kg; with `payload.force` set, the box is made (the force acts at its
    holder) and PyBullet makes a body of mass 0 static.  Welded to the trunk it held the robot in place: measured
    before the fix, 3 s of trot with a 5 N sideways force went 0.03 m instead of 0.50 m and theta_hat wound up to its
    -300 N bound.  The box now weighs at least 1 g (`BOX_MIN_KG`), as a box not picked up yet always did."""
    from acmpc_sims.pybullet_env import BOX_MIN_KG

    sc = load_scenario(ROOT / "configs" / "pybullet" / "go2_trot.toml",
                       ["payload.force=[0, 5, 0]", "duration_s=3", "output.plots=false", "output.video=false"])
    assert sc.payload.kind == "box" and sc.payload.mass == 0.0
    run = build_pybullet(sc)
    assert [pl.mass for pl in run.env.payloads] == [BOX_MIN_KG]
    s = run_pybullet(run, None, video=False)
    assert not s["fell"], s
    assert s["distance_m"] > 0.3  # the plan's 0.2 m/s from 0.5 s on: about 0.5 m
    assert abs(s["theta_hat_final"][1] - 5.0) < 3.0 and max(abs(x) for x in s["theta_hat_final"]) < 20.0


def test_a_robot_held_in_place_is_warned_about(monkeypatch: pytest.MonkeyPatch) -> None:
    """A run that does not fall but does not go where its plan goes says so: the static 0 kg box of the test above
    (restored by letting boxes weigh 0) anchors Go2, and the summary warns that the CoM ended further from its
    reference than its own height.  The same run with the 1 g box walks and has no such warning."""
    import acmpc_sims.pybullet_env as pe

    ov = ["payload.force=[0, 5, 0]", "duration_s=3", "output.plots=false", "output.video=false"]
    cfg = ROOT / "configs" / "pybullet" / "go2_trot.toml"
    ok = run_pybullet(build_pybullet(load_scenario(cfg, ov)), None, video=False)
    assert ok["com_err_final_xy_m"] < 0.1 and not any(w.startswith("com_err_final_xy_m") for w in ok["warnings"])
    monkeypatch.setattr(pe, "BOX_MIN_KG", 0.0)
    held = run_pybullet(build_pybullet(load_scenario(cfg, ov)), None, video=False)
    assert not held["fell"] and held["distance_m"] < 0.1
    assert held["com_err_final_xy_m"] > 0.3
    assert any(w.startswith("com_err_final_xy_m: the CoM ended") for w in held["warnings"]), held["warnings"]


def test_a_hand_loop_without_a_box_in_both_hands_is_warned_about() -> None:
    """`wbc.hand_loop` closes the loop of a box held in both hands; on a quadruped (its box is on the trunk) or with
    a point load there is none, and the summary says so instead of ignoring the setting."""
    ov = ["wbc.hand_loop=true", "duration_s=0.3", "output.plots=false", "output.video=false"]
    for cfg, extra in (("laikago_trot_payload.toml", []), ("walk_payload.toml", ["payload.kind=\"point\""])):
        run = build_pybullet(load_scenario(ROOT / "configs" / "pybullet" / cfg, [*ov, *extra]))
        assert any(w.startswith("wbc.hand_loop: no box") for w in run.setup.warnings), (cfg, run.setup.warnings)
        run.env.close()
    run = build_pybullet(load_scenario(ROOT / "configs" / "pybullet" / "walk_payload.toml", ov))  # the box in Talos's hands
    assert not any(w.startswith("wbc.hand_loop") for w in run.setup.warnings)
    run.env.close()
