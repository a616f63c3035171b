"""Step-timing adaptation: the capture model's geometry, the timing choice, the plan retime and the controller hook."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from acmpc.centroidal_sim import build_setup
from acmpc.config import load_scenario
from acmpc.exceptions import ConfigError
from acmpc.planning import FeetGeometry, WalkCommand, plan_walk, retime_walk
from acmpc.step_timing import (
    Region,
    StepTimingSettings,
    capture_deficit,
    choose_double_support,
    choose_group_touchdown,
    choose_single_support,
    hull_distance,
    hull_nearest,
)

ROOT = Path(__file__).resolve().parents[1]
SOLE_LO, SOLE_HI = np.array([-0.1, -0.05]), np.array([0.1, 0.05])
OMEGA = math.sqrt(9.81 / 0.87)
ON = StepTimingSettings(enabled=True)


def _sole(x: float, y: float) -> Region:
    return Region(np.array([x, y]), 0.0, SOLE_LO, SOLE_HI)


def _reach_left(x: float, y: float) -> Region:
    return Region(np.array([x, y]), 0.0, np.array([-0.1, -0.05]), np.array([0.1, 0.1]))


def _reach_right(x: float, y: float) -> Region:
    return Region(np.array([x, y]), 0.0, np.array([-0.1, -0.1]), np.array([0.1, 0.05]))


def test_hull_distance_and_nearest_point() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5]])
    assert hull_distance(np.array([0.3, 0.7]), square) == 0.0
    assert hull_distance(np.array([2.0, 0.5]), square) == pytest.approx(1.0)
    assert hull_distance(np.array([2.0, 2.0]), square) == pytest.approx(math.sqrt(2.0))
    np.testing.assert_allclose(hull_nearest(np.array([0.5, -3.0]), square), [0.5, 0.0])
    # degenerate hulls: a segment (two point feet), beyond its end on its own line; one point, given twice
    segment = np.array([[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(hull_nearest(np.array([2.0, 0.0]), segment), [1.0, 0.0])
    np.testing.assert_allclose(hull_nearest(np.array([0.5, 0.0]), segment), [0.5, 0.0])
    assert hull_distance(np.array([0.0, 0.3]), np.array([[0.0, 0.1], [0.0, 0.1]])) == pytest.approx(0.2)


def test_region_clamp_and_corners_follow_the_yaw() -> None:
    r = Region(np.array([1.0, 2.0]), 0.5 * math.pi, np.array([-0.1, -0.05]), np.array([0.1, 0.05]))
    # the local x axis points along world +y
    np.testing.assert_allclose(r.clamp(np.array([1.0, 5.0])), [1.0, 2.1], atol=1e-12)
    np.testing.assert_allclose(r.clamp(np.array([3.0, 2.0])), [1.05, 2.0], atol=1e-12)  # local y = world -x
    assert r.corners().shape == (4, 2)


def test_deficit_zero_for_an_undisturbed_step_and_growing_with_a_push_towards_the_stance_foot() -> None:
    # single support on the left foot (y = +0.1), the right foot lands 0.2 m ahead at y = -0.1
    stance, land, nxt = _sole(0.0, 0.1), _reach_right(0.2, -0.1), _reach_left(0.4, 0.1)
    calm = capture_deficit(np.array([0.05, 0.04]), OMEGA, stance, land, SOLE_LO, SOLE_HI, nxt, 0.3, 0.8)
    assert calm == 0.0
    pushed = np.array([0.05, 0.17])  # the DCM past the left sole's outer edge (y = 0.15)
    d_late = capture_deficit(pushed, OMEGA, stance, land, SOLE_LO, SOLE_HI, nxt, 0.4, 0.8)
    d_early = capture_deficit(pushed, OMEGA, stance, land, SOLE_LO, SOLE_HI, nxt, 0.15, 0.45)
    assert d_late > 0.05
    assert 0.0 <= d_early < d_late


def test_choose_single_support_keeps_the_plan_unless_it_cannot_catch_the_dcm() -> None:
    stance, land, nxt = _sole(0.0, 0.1), _reach_right(0.2, -0.1), _reach_left(0.4, 0.1)
    args = (SOLE_LO, SOLE_HI, nxt, 1.0, 1.6, 0.2, 0.6)  # lift-off 1.0 s, touchdown 1.6 s, ds 0.2, next swing 0.6
    assert choose_single_support(ON, 1.2, np.array([0.05, 0.04]), 0.87, stance, land, *args) is None
    choice = choose_single_support(ON, 1.2, np.array([0.05, 0.22]), 0.87, stance, land, *args)
    assert choice is not None
    assert 1.2 + ON.min_remaining_s - 1e-9 <= choice.event_s < 1.6
    assert choice.deficit_m <= choice.deficit_planned_m - ON.margin_m
    ds, ss = choice.durations_s
    assert ON.min_double_support_s <= ds <= 0.2 and ON.min_single_support_s <= ss <= 0.6


def test_choose_double_support_lifts_earlier_when_the_dcm_runs_towards_the_swing_side() -> None:
    # both feet down (left lifts next at 2.0 s); the DCM already beyond the right foot, towards the left's landing
    lifting, stance = _sole(0.0, 0.1), _sole(0.0, -0.1)
    land, nxt = _reach_left(0.2, 0.1), _reach_right(0.4, -0.1)
    # undisturbed: before the lift-off the DCM has moved onto the stance foot's inner side
    calm = choose_double_support(ON, 1.9, np.array([0.05, -0.04]), 0.87, lifting, stance, land, SOLE_LO, SOLE_HI, nxt,
                                 1.8, 2.0, 0.6, 0.2, 0.6)
    assert calm is None
    choice = choose_double_support(ON, 1.9, np.array([0.05, 0.2]), 0.87, lifting, stance, land, SOLE_LO, SOLE_HI, nxt,
                                   1.8, 2.0, 0.6, 0.2, 0.6)
    assert choice is not None and choice.event_s < 2.0 and choice.deficit_m < choice.deficit_planned_m


def test_settings_name_the_bad_field() -> None:
    with pytest.raises(ConfigError, match="step_timing_min_swing_s"):
        StepTimingSettings(min_swing_s=-1.0)
    with pytest.raises(ConfigError, match="step_timing_candidates"):
        StepTimingSettings(candidates=1)
    with pytest.raises(ConfigError, match="step_timing_margin_m"):
        load_scenario(ROOT / "configs" / "walk.toml", ["controller.step_timing_margin_m=0"])


def _walk():
    feet = FeetGeometry(foot_spacing=0.2, sole_half_extents=(0.1, 0.05), com_height=0.87)
    return plan_walk(WalkCommand(forward_speed=0.2, yaw_rate=0.1, n_steps=6), feet)


def test_retime_moves_the_events_and_keeps_the_swing_and_the_reference_continuous() -> None:
    plan, ref = _walk()
    lift = sorted(f.t_end for f in plan.footsteps if math.isfinite(f.t_end))[0]
    t = lift + 0.25
    foot = next(f for f in range(2) if plan.contact(f, t) is None)
    land = plan.next_footstep(foot, t)
    stance = plan.contact(1 - foot, t)
    nxt = plan.next_footstep(1 - foot, t)
    new_td = land.t_start - 0.2
    moves = [(land.t_start, new_td), (stance.t_end, new_td + 0.05), (nxt.t_start, new_td + 0.05 + 0.4)]
    new_plan, new_ref = retime_walk(plan, ref, t, moves)
    shift = moves[-1][1] - moves[-1][0]
    by_index = {f.index: f for f in new_plan.footsteps}
    assert by_index[land.index].t_start == pytest.approx(new_td)
    assert by_index[stance.index].t_end == pytest.approx(new_td + 0.05)
    for f in plan.footsteps:  # positions kept; later events shifted by the last move
        g = by_index[f.index]
        np.testing.assert_array_equal(g.position, f.position)
        assert g.yaw == f.yaw
        if f.t_start > nxt.t_start + 1e-9:
            assert g.t_start == pytest.approx(f.t_start + shift)
        if f.t_start <= t:
            assert g.t_start == f.t_start
    assert new_plan.duration == pytest.approx(plan.duration + shift)
    # the swing foot's path is continuous at t and lands at the new touchdown
    before = plan.swing_trajectory(foot, t)
    after = new_plan.swing_trajectory(foot, t)
    np.testing.assert_allclose(after[0], before[0], atol=1e-12)
    assert new_plan.swing_trajectory(foot, new_td - 1e-6)[0][2] == pytest.approx(0.0, abs=1e-6)
    assert new_plan.contact(foot, new_td + 1e-6) is by_index[land.index]
    assert new_plan.swing_phase(foot, t)[0] == pytest.approx(plan.swing_phase(foot, t)[0])
    # the yaw's vector and scalar paths agree on the retimed swing
    ts = np.linspace(t - 0.1, new_td, 7)
    np.testing.assert_allclose(new_plan.foot_yaw(foot, ts), [new_plan.foot_yaw(foot, float(x)) for x in ts], atol=1e-12)
    # the CoM reference is unchanged before t and continuous after it
    c0, v0, _ = ref.sample(t)
    c1, v1, _ = new_ref.sample(t)
    np.testing.assert_allclose(c1, c0, atol=1e-9)
    np.testing.assert_allclose(v1, v0, atol=1e-9)
    assert np.all(np.diff(new_ref.zmp_knot_times) >= 0)


def test_retime_just_before_a_lift_off() -> None:
    """A retime at a time t whose lift-off follows within the planner's 1e-9 s tolerance: the foot counts as
    swinging, its touchdown moves, and the swing starts from phase 0 (this raised a TypeError in a PyBullet
    run with a 200 N sideways push, `sims/push_limits.py`)."""
    plan, ref = _walk()
    lift = sorted(f.t_end for f in plan.footsteps if math.isfinite(f.t_end))[0]
    t = lift - 5e-10
    foot = next(f for f in range(2) if plan.contact(f, t + 1e-9) is None)
    assert plan.contact(foot, t) is not None  # in contact at t itself
    land = plan.next_footstep(foot, t + 1e-9)
    new_plan, _ = retime_walk(plan, ref, t, [(land.t_start, land.t_start - 0.1)])
    assert new_plan.anchors[land.index][0] == t and new_plan.anchors[land.index][1] == pytest.approx(0.0, abs=1e-8)
    by_index = {f.index: f for f in new_plan.footsteps}
    assert by_index[land.index].t_start == pytest.approx(land.t_start - 0.1)


def test_retime_rejects_bad_moves() -> None:
    plan, ref = _walk()
    with pytest.raises(ConfigError, match="moves"):
        retime_walk(plan, ref, 2.0, [(2.5, 1.5)])
    with pytest.raises(ConfigError, match="moves"):
        retime_walk(plan, ref, 2.0, [])


def test_controller_retimes_a_pushed_swing_and_leaves_an_undisturbed_one() -> None:
    sc = load_scenario(ROOT / "configs" / "walk.toml", ["controller.step_timing=true", "output.progress=false"])
    ctrl = build_setup(sc).controller
    plan = ctrl.plan
    lift = sorted(f.t_end for f in plan.footsteps if math.isfinite(f.t_end))[0]
    t = lift + 0.2
    c, v, _ = ctrl.reference.sample(t)
    x = np.concatenate([c, ctrl.mass * v, np.zeros(3)])
    ctrl._adapt_step_timing(t, x)
    assert ctrl.retimes == [] and ctrl.plan is plan
    foot = next(f for f in range(2) if plan.contact(f, t) is None)
    stance = plan.contact(1 - foot, t)
    side = ctrl._foot_side[stance.foot]
    # 0.4 m/s sideways towards the stance foot's outside: the DCM leaves the stance sole
    pushed = x.copy()
    pushed[4] += side * 0.4 * ctrl.mass
    ctrl._adapt_step_timing(t, pushed)
    assert len(ctrl.retimes) == 1
    r = ctrl.retimes[0]
    assert r["phase"] == "single_support" and r["foot"] == foot
    assert r["events_s"][0][1] < r["events_s"][0][0]
    assert ctrl.plan.next_footstep(foot, t).t_start == pytest.approx(r["events_s"][0][1])


def test_capture_point_counts_the_angular_momentum_of_a_push_high_on_the_trunk() -> None:
    """An impulse J [N s] along +y at h [m] above the CoM gives c_dot = J / m and h_w = (-h J, 0, 0): the
    angular capture point lies h J / (m z omega) further along the push than the linear one."""
    sc = load_scenario(ROOT / "configs" / "walk.toml", ["output.progress=false"])
    ctrl = build_setup(sc).controller
    m, z = ctrl.mass, ctrl.reference.com_height
    omega = math.sqrt(9.81 / z)
    J, h = 30.0, 0.4
    x = np.zeros(9)
    x[0:3] = (0.1, -0.02, z)
    x[4] = J
    x[6] = -h * J
    linear = ctrl.capture_point(x)
    np.testing.assert_allclose(linear, [0.1, -0.02 + J / m / omega], atol=1e-12)
    angular = ctrl.capture_point(x, angular=True)
    np.testing.assert_allclose(angular - linear, [0.0, h * J / (m * z * omega)], atol=1e-12)
    x[6], x[7] = 0.0, 2.0  # pitch momentum tips the robot forwards (+x)
    np.testing.assert_allclose(ctrl.capture_point(x, angular=True) - ctrl.capture_point(x), [2.0 / (m * z * omega), 0.0], atol=1e-12)
    with pytest.raises(ConfigError, match="step_timing_angular_momentum"):
        StepTimingSettings(angular_momentum=1)


def test_a_payloads_com_shift_is_not_a_push() -> None:
    """A load held to one side balances with the CoM off the feet's centre by the shift its weight
    causes (`payload_com_shift`, ``weight_shift``): that offset is where the robot should be, so it must not retime the walk;
    the same CoM offset without a payload is a capture deficit and does (before the first lift-off and
    in single support)."""
    sc = load_scenario(ROOT / "configs" / "walk.toml", ["output.progress=false"])
    lift = sorted(f.t_end for f in build_setup(sc).controller.plan.footsteps if math.isfinite(f.t_end))[0]
    shift = np.array([0.0, 0.15, 0.0])
    for t in (lift - 0.1, lift + 0.2):
        for loaded, retimes in ((True, 0), (False, 1)):
            ctrl = build_setup(sc).controller
            c, v, _ = ctrl.reference.sample(t)
            x = np.concatenate([c + shift, ctrl.mass * v, np.zeros(3)])
            if loaded:
                ctrl.com_shift = ctrl.weight_shift = shift.copy()
            ctrl._adapt_step_timing(t, x)
            assert len(ctrl.retimes) == retimes, (t, loaded, ctrl.retimes)


def test_the_weight_shift_counts_only_the_vertical_estimate() -> None:
    """``weight_shift`` is the CoM shift of theta_hat's vertical part only (a payload's weight), while the
    MPC's ``com_shift`` uses all of theta_hat (a push's horizontal force is in it while it lasts)."""
    from acmpc.controller import payload_com_shift

    sc = load_scenario(ROOT / "configs" / "stand.toml", ["output.progress=false", "payload.kind=\"box\""])
    ctrl = build_setup(sc).controller
    theta = np.array([40.0, -25.0, -120.0])
    ctrl.estimator.theta_hat = theta.copy()
    c, v, _ = ctrl.reference.sample(0.0)
    ctrl.step(0.0, np.concatenate([c, ctrl.mass * v, np.zeros(3)]))
    arm = ctrl.payload_arm(0.0, c, None)[0]
    th = ctrl.estimator.theta_hat
    np.testing.assert_allclose(ctrl.com_shift, payload_com_shift(th, arm, ctrl.mass), atol=1e-12)
    np.testing.assert_allclose(ctrl.weight_shift, payload_com_shift(np.array([0.0, 0.0, th[2]]), arm, ctrl.mass), atol=1e-12)
    assert np.linalg.norm(ctrl.weight_shift[:2]) > 1e-3 and not np.allclose(ctrl.weight_shift, ctrl.com_shift)


# a trot's diagonal: FR and RL stand, FL and RR swing (point feet, 0.38 x 0.3 m, the plan's DCM at the origin)
TROT_STANDING = np.array([[0.19, -0.15], [-0.19, 0.15]])
TROT_LANDING = np.array([[0.19, 0.15], [-0.19, -0.15]])
OMEGA_Q = math.sqrt(9.81 / 0.3)


def _at_origin(t: float) -> np.ndarray:  # noqa: ARG001 - the plan's DCM, standing still
    return np.zeros(2)


def test_group_touchdown_keeps_an_undisturbed_trot_and_lands_early_after_a_push() -> None:
    # lift-off at 1.0 s, touchdown planned at 1.3 s; now 1.1 s.  On the plan: no change
    args = (0.3, TROT_STANDING, TROT_LANDING, 1.0, 1.3)
    assert choose_group_touchdown(ON, 1.1, np.zeros(2), _at_origin, *args) is None
    # an error along the standing diagonal: the CoP moves along it and holds it
    assert choose_group_touchdown(ON, 1.1, np.array([0.076, -0.06]), _at_origin, *args) is None
    # 9 cm off the diagonal towards FL: in the 0.2 s left it grows by e^(omega 0.2) = 3.1, 7 cm beyond the feet
    err = np.array([0.056, 0.071])
    choice = choose_group_touchdown(ON, 1.1, err, _at_origin, *args)
    assert choice is not None
    assert choice.deficit_planned_m > ON.margin_m and choice.deficit_m <= choice.deficit_planned_m - ON.margin_m
    # never sooner than half the planned swing after the lift-off, nor 0.03 s from now
    assert 1.15 - 1e-9 <= choice.event_s < 1.3 and choice.durations_s == ()
    # the deficit: the plan's DCM plus the grown error at the touchdown, against the hull of all four feet
    held = hull_nearest(err, TROT_STANDING)  # the standing feet's centre is the origin
    at = held + (err - held) * math.exp(OMEGA_Q * (choice.event_s - 1.1))
    assert choice.deficit_m == pytest.approx(hull_distance(at, np.vstack([TROT_STANDING, TROT_LANDING])))
    # the plan's own DCM counts: the same error with the plan's DCM 5 cm the other way is caught
    assert choose_group_touchdown(ON, 1.1, err, lambda t: np.array([-0.03, -0.04]), *args) is None
    # late in the swing the earliest touchdown is 0.03 s away: nothing left to gain
    assert choose_group_touchdown(ON, 1.28, err, _at_origin, *args) is None


def test_group_touchdown_with_one_standing_foot_and_a_crawl() -> None:
    # a crawl: three feet stand; an error their triangle holds: no change; one it cannot: land the foot early
    standing = np.array([[0.19, -0.15], [-0.19, 0.15], [-0.19, -0.15]])
    landing = np.array([[0.19, 0.15]])
    assert choose_group_touchdown(ON, 1.1, np.array([0.05, -0.02]), _at_origin, 0.3, standing, landing, 1.0, 1.3) is None
    assert choose_group_touchdown(ON, 1.1, np.array([0.15, 0.12]), _at_origin, 0.3, standing, landing, 1.0, 1.3) is not None
    # one standing foot: the CoP is that foot
    one = np.array([[0.0, 0.0]])
    choice = choose_group_touchdown(ON, 1.1, np.array([0.1, 0.0]), _at_origin, 0.3, one, np.array([[0.0, 0.1], [0.0, -0.1]]), 1.0, 1.3)
    assert choice is not None and choice.event_s < 1.3


def test_group_settings_name_the_bad_field() -> None:
    with pytest.raises(ConfigError, match="step_timing_group_min_swing_ratio"):
        StepTimingSettings(group_min_swing_ratio=0.0)
    with pytest.raises(ConfigError, match="step_timing_group_min_remaining_s"):
        StepTimingSettings(group_min_remaining_s=-0.1)
    with pytest.raises(ConfigError, match="step_timing_group_min_swing_ratio"):
        load_scenario(ROOT / "configs" / "laikago_trot_payload.toml", ["controller.step_timing_group_min_swing_ratio=1.5"])


def _trot_controller(*overrides: str):
    sc = load_scenario(ROOT / "configs" / "laikago_trot_payload.toml", ["output.progress=false", *overrides])
    return build_setup(sc).controller


def test_controller_lands_a_pushed_trot_pair_early_and_leaves_an_undisturbed_one() -> None:
    ctrl = _trot_controller("controller.step_timing_groups=true")
    plan = ctrl.plan
    lift = sorted(f.t_end for f in plan.footsteps if math.isfinite(f.t_end))[0]
    t = lift + 0.1
    swinging = [f for f in range(4) if plan.contact(f, t) is None]
    assert len(swinging) == 2
    c, v, _ = ctrl.reference.sample(t)
    x = np.concatenate([c, ctrl.mass * v, np.zeros(3)])
    ctrl._adapt_step_timing(t, x)
    assert ctrl.retimes == [] and ctrl.plan is plan
    # 0.6 m/s sideways: the DCM runs 10 cm off the standing diagonal
    pushed = x.copy()
    pushed[4] += 0.6 * ctrl.mass
    ctrl._adapt_step_timing(t, pushed)
    assert len(ctrl.retimes) == 1
    r = ctrl.retimes[0]
    assert r["phase"] == "group_swing"
    old, new = r["events_s"][0]
    assert new < old - 0.02
    swing = old - lift
    assert new >= lift + 0.5 * swing - 1e-9
    for f in swinging:  # both feet of the pair land at the new time, where they were planned
        land = ctrl.plan.next_footstep(f, t)
        assert land.t_start == pytest.approx(new)
        assert np.array_equal(land.position, plan.next_footstep(f, t).position)
    # the next lift-off and the rest of the walk keep their times: the four feet stand together for longer
    assert r["events_s"][1][0] == r["events_s"][1][1] > old
    assert ctrl.plan.duration == pytest.approx(plan.duration)
    later = [f for f in plan.footsteps if f.t_start > old + 1e-9]
    by_index = {f.index: f for f in ctrl.plan.footsteps}
    assert later and all(by_index[f.index].t_start == pytest.approx(f.t_start) for f in later)


def test_group_timing_has_its_switch_and_its_velocity_error_ignores_a_lag_behind_the_plan() -> None:
    def swinging_state(ctrl):
        plan = ctrl.plan
        t = sorted(f.t_end for f in plan.footsteps if math.isfinite(f.t_end))[0] + 0.1
        c, v, _ = ctrl.reference.sample(t)
        return t, np.concatenate([c, ctrl.mass * v, np.zeros(3)])

    # on by default; off (`controller.step_timing_groups = false`): a push changes nothing
    assert _trot_controller().step_timing.groups
    ctrl = _trot_controller("controller.step_timing_groups=false")
    t, x = swinging_state(ctrl)
    pushed = x.copy()
    pushed[4] += 0.6 * ctrl.mass
    ctrl._adapt_step_timing(t, pushed)
    assert ctrl.retimes == []
    # 12 cm behind the plan and as fast as it: the "velocity" error (the default) sees no push, the "dcm" one lands early
    for error, retimed in (("velocity", False), ("dcm", True)):
        ctrl = _trot_controller("controller.step_timing_groups=true", f'controller.step_timing_group_error="{error}"')
        t, x = swinging_state(ctrl)
        lag = x.copy()
        lag[0:2] -= 0.12 * np.array([math.cos(0.6), math.sin(0.6)])
        ctrl._adapt_step_timing(t, lag)
        assert bool(ctrl.retimes) is retimed, error
