"""Tests of acmpc.planning: footstep timing, CoM reference, ZMP feasibility, swing, validation."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from acmpc.exceptions import ConfigError
from acmpc.planning import (
    ComReference,
    ContactPlan,
    FeetGeometry,
    WalkCommand,
    plan_walk,
    TrotGeometry,
    plan_trot,
    replan_trot,
    replan_walk,
)

G = 9.81
FEET = FeetGeometry(foot_spacing=0.2, sole_half_extents=(0.1, 0.05), com_height=0.87)
COMMANDS = {
    "default": WalkCommand(),
    "fwd0.3_lat0.1_yaw0.2": WalkCommand(forward_speed=0.3, lateral_speed=0.1, yaw_rate=0.2),
}


@pytest.fixture(scope="module")
def plans() -> dict[str, tuple[ContactPlan, ComReference]]:
    return {k: plan_walk(c, FEET, start_xy=(0.5, -0.3), start_yaw=0.4) for k, c in COMMANDS.items()}


def _nominal(cmd: WalkCommand, k: int) -> tuple[float, float]:
    """(lift-off, touchdown) of step k = 1..n as correctly rounded exact sums."""
    parts = [cmd.initial_stand_s] + [cmd.single_support_s, cmd.double_support_s] * (k - 1)
    return math.fsum(parts), math.fsum(parts + [cmd.single_support_s])


def _support_margin(plan: ContactPlan, t: float, p: np.ndarray) -> float:
    """Signed distance [m] of p inside the convex hull of the active soles (> 0 inside)."""
    pts = np.vstack([f.corners(FEET.sole_half_extents) for f in plan.stance(t) if f is not None])
    eq = ConvexHull(pts).equations  # unit outward normals: n.x + d <= 0 inside
    return float(-np.max(eq[:, :2] @ p + eq[:, 2]))


# ---------------------------------------------------------------- timings


@pytest.mark.parametrize("first", ["left", "right"])
def test_contact_schedule_alternates_with_exact_times(first: str) -> None:
    cmd = WalkCommand(n_steps=7, first_foot=first)
    plan, _ = plan_walk(cmd, FEET)
    fs = plan.footsteps
    assert len(fs) == 2 + cmd.n_steps
    assert [f.index for f in fs] == list(range(len(fs)))
    assert [f.t_start for f in fs] == sorted(f.t_start for f in fs)
    assert (fs[0].foot, fs[1].foot, fs[0].t_start, fs[1].t_start) == (0, 1, 0.0, 0.0)
    swing = 0 if first == "left" else 1
    for k in range(1, cmd.n_steps + 1):
        t_lift, t_touch = _nominal(cmd, k)
        landed = fs[k + 1]
        assert landed.foot == swing
        assert landed.t_start == t_touch  # exact, no drift
        lifted = [f for f in fs if f.foot == swing and f.t_end == t_lift]
        assert len(lifted) == 1 and lifted[0].index < landed.index
        assert landed.t_start - lifted[0].t_end == pytest.approx(cmd.single_support_s, abs=1e-12)
        # single support on [t_lift, t_touch): only the stance foot in contact
        for t in np.linspace(t_lift, t_touch, 13)[:-1]:
            st = plan.stance(float(t))
            assert st[swing] is None and st[1 - swing] is not None
        # double support after touchdown (or the final stand after the last step)
        t_ds_end = t_touch + cmd.double_support_s if k < cmd.n_steps else plan.duration
        for t in np.linspace(t_touch, t_ds_end, 7)[:-1]:
            st = plan.stance(float(t))
            assert st[0] is not None and st[1] is not None
            assert st[swing] is landed
        swing = 1 - swing
    # the initial stand is double support
    for t in np.linspace(-0.5, cmd.initial_stand_s, 9)[:-1]:
        assert plan.stance(float(t)) == (fs[0], fs[1])
    assert plan.duration == math.fsum(
        [cmd.initial_stand_s]
        + [cmd.single_support_s, cmd.double_support_s] * (cmd.n_steps - 1)
        + [cmd.single_support_s, cmd.final_stand_s]
    )
    # last footstep of each foot lasts forever, every other one ends at a lift-off
    assert sorted(f.t_end for f in fs)[-2:] == [math.inf, math.inf]


@pytest.mark.parametrize("speed", [0.25, -0.2])
def test_distance_travelled(speed: float) -> None:
    cmd = WalkCommand(forward_speed=speed, n_steps=9)
    plan, _ = plan_walk(cmd, FEET, start_xy=(1.0, 2.0), start_yaw=-0.5)
    period = cmd.single_support_s + cmd.double_support_s
    t_walk = (cmd.n_steps - 1) * period + cmd.single_support_s  # first lift-off -> last touchdown
    left, right = plan.stance(plan.duration)
    disp = 0.5 * (left.position + right.position)[:2] - np.array([1.0, 2.0])
    heading = np.array([math.cos(-0.5), math.sin(-0.5)])
    assert abs(disp @ heading - speed * t_walk) <= abs(speed) * period  # within a step length
    assert heading[0] * disp[1] - heading[1] * disp[0] == pytest.approx(0.0, abs=1e-12)


def test_heading_and_final_stance() -> None:
    cmd = WalkCommand(forward_speed=0.25, yaw_rate=0.15, n_steps=9)
    plan, com = plan_walk(cmd, FEET, start_xy=(1.0, 2.0), start_yaw=-0.5)
    period = cmd.single_support_s + cmd.double_support_s
    left, right = plan.stance(plan.duration)
    # feet end side by side: same yaw, foot_spacing apart along the lateral axis
    assert left.yaw == right.yaw
    lat = np.array([-math.sin(left.yaw), math.cos(left.yaw)])
    assert (left.position - right.position)[:2] @ lat == pytest.approx(FEET.foot_spacing, abs=1e-12)
    assert np.linalg.norm((left.position - right.position)[:2]) == pytest.approx(FEET.foot_spacing)
    assert left.yaw - (-0.5) == pytest.approx(cmd.yaw_rate * period * (cmd.n_steps - 1))
    assert com.heading(plan.duration) == pytest.approx(left.yaw)
    assert com.heading(0.0) == pytest.approx(-0.5)
    assert np.all(np.diff(com.heading(com.times)) >= -1e-12)  # turning left monotonically
    assert all(f.position[2] == 0.0 for f in plan.footsteps)
    # one time (the plants' per-step path, plain floats) is the feet's mean yaw, and the array path's value
    for t in np.linspace(-0.1, plan.duration + 0.1, 97).tolist():
        h = com.heading(t)
        assert isinstance(h, float)
        assert h == (plan.foot_yaw(0, t) + plan.foot_yaw(1, t)) / 2
        assert h == pytest.approx(float(com.heading(np.array([t]))[0]), abs=1e-12)


def test_lateral_walk_never_narrows_stance() -> None:
    for vy, first in [(0.1, "right"), (0.1, "left"), (-0.15, "right")]:
        cmd = WalkCommand(forward_speed=0.0, lateral_speed=vy, n_steps=8, first_foot=first)
        plan, _ = plan_walk(cmd, FEET)
        t_touch = [f.t_start for f in plan.footsteps[2:]]
        widths = []
        for t in t_touch:
            left, right = plan.stance(t)
            widths.append(left.position[1] - right.position[1])
        assert min(widths) == pytest.approx(FEET.foot_spacing)
        assert max(widths) == pytest.approx(FEET.foot_spacing + 2 * abs(vy) * 0.8)
        left, right = plan.stance(plan.duration)
        mid_y = 0.5 * (left.position[1] + right.position[1])
        assert abs(mid_y - vy * 7 * 0.8) <= abs(vy) * 0.8 + 1e-12


def test_pure_stand() -> None:
    feet = FeetGeometry(0.2, (0.1, 0.05), 0.87, com_offset=(0.02, -0.01))
    cmd = WalkCommand(n_steps=0)
    plan, com = plan_walk(cmd, feet, start_xy=(1.0, -1.0), start_yaw=0.7)
    assert len(plan.footsteps) == 2
    assert plan.duration == cmd.initial_stand_s + cmd.final_stand_s
    for t in np.linspace(-1.0, plan.duration + 1.0, 50):
        assert plan.stance(float(t)) == plan.footsteps
        assert plan.swing_trajectory(0, float(t)) is None
        assert plan.swing_trajectory(1, float(t)) is None
    assert np.ptp(com.position, axis=0).max() == 0.0
    assert np.abs(com.velocity).max() == 0.0 and np.abs(com.acceleration).max() == 0.0
    c = np.array([1.0, -1.0]) + np.array(
        [[math.cos(0.7), -math.sin(0.7)], [math.sin(0.7), math.cos(0.7)]]
    ) @ np.array([0.02, -0.01])
    np.testing.assert_allclose(com.position[0], [c[0], c[1], 0.87], atol=1e-15)
    assert plan.next_footstep(0, 0.0) is None


def test_queries() -> None:
    cmd = WalkCommand(n_steps=4)
    plan, _ = plan_walk(cmd, FEET)
    fs = plan.footsteps
    # first_foot = right: step 1 right lands at 1.6, step 2 left at 2.4, ...
    assert plan.next_footstep(1, 0.0) is fs[2] and fs[2].foot == 1
    assert plan.next_footstep(1, fs[2].t_start) is fs[4]
    assert plan.next_footstep(0, 0.0) is fs[3]
    assert plan.next_footstep(0, 100.0) is None
    assert plan.footsteps_between(0.0, fs[3].t_start) == [fs[2], fs[3]]
    assert plan.footsteps_between(fs[2].t_start, fs[3].t_start) == [fs[3]]
    assert plan.footsteps_between(-1.0, 0.0) == [fs[0], fs[1]]
    assert plan.footsteps_between(5.0, 1.0) == []


# ---------------------------------------------------------------- CoM reference


@pytest.mark.parametrize("name", list(COMMANDS))
def test_com_reference_is_consistent(plans, name: str) -> None:
    plan, com = plans[name]
    dt = com.dt
    assert dt == pytest.approx(0.005)
    np.testing.assert_array_equal(com.position[:, 2], FEET.com_height)
    assert np.abs(com.velocity[:, 2]).max() == 0.0 and np.abs(com.acceleration[:, 2]).max() == 0.0
    # jerk is constant over each sample: dv/dt equals the mean acceleration exactly
    # (up to rounding, tol 1e-8 m/s^2) and dc/dt the mean velocity up to
    # dt^2/12 * |jerk| (tol 1e-4 m/s for |jerk| < 48 m/s^3)
    dv = np.diff(com.velocity, axis=0) / dt
    np.testing.assert_allclose(dv, 0.5 * (com.acceleration[1:] + com.acceleration[:-1]), atol=1e-8)
    dc = np.diff(com.position, axis=0) / dt
    np.testing.assert_allclose(dc, 0.5 * (com.velocity[1:] + com.velocity[:-1]), atol=1e-4)
    # sample: shapes, linear interpolation, clamping
    p, v, a = com.sample(1.2345)
    assert p.shape == v.shape == a.shape == (3,)
    k = int(1.2345 // dt)
    w = (1.2345 - com.times[k]) / dt
    np.testing.assert_allclose(p, (1 - w) * com.position[k] + w * com.position[k + 1], atol=1e-12)
    P, V, A = com.sample(np.array([-1.0, 0.0, com.t_end, com.t_end + 5.0]))
    assert P.shape == V.shape == A.shape == (4, 3)
    np.testing.assert_allclose(P[0], com.position[0])
    np.testing.assert_allclose(P[3], com.position[-1])
    assert np.all(V[0] == 0.0) and np.all(A[0] == 0.0)
    assert np.all(V[3] == 0.0) and np.all(A[3] == 0.0)
    assert com.t_end >= plan.duration
    assert com.zmp(np.array([0.1, 0.2])).shape == (2, 2) and com.zmp(0.1).shape == (2,)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_lipm_zmp_inside_support_polygon(plans, name: str) -> None:
    plan, com = plans[name]
    p = com.position[:, :2] - com.acceleration[:, :2] * FEET.com_height / G
    margins = np.array([_support_margin(plan, float(t), p[k]) for k, t in enumerate(com.times)])
    print(f"\n[{name}] min ZMP margin {margins.min() * 1e3:.1f} mm at t = "
          f"{com.times[margins.argmin()]:.3f} s")
    assert margins.min() >= 0.01
    # the CoM settles over the final feet midpoint
    left, right = plan.stance(plan.duration)
    mid = 0.5 * (left.position[:2] + right.position[:2])
    c, v, _ = com.sample(plan.duration)
    assert np.linalg.norm(c[:2] - mid) < 0.005
    assert np.linalg.norm(v[:2]) < 0.005


def test_zmp_reference_scheme(plans) -> None:
    plan, com = plans["default"]
    fs = plan.footsteps
    # initial stand: at the initial CoM ground projection (feet midpoint, no offset here)
    np.testing.assert_allclose(com.zmp(0.3), 0.5 * (fs[0].position[:2] + fs[1].position[:2]))
    np.testing.assert_allclose(com.zmp(0.0), com.position[0, :2], atol=1e-15)
    # single support: at the stance sole centre
    for f in fs[2:]:
        t_mid = f.t_start - 0.5 * WalkCommand().single_support_s  # mid-swing of f's foot
        stance = plan.stance(t_mid)[1 - f.foot]
        assert plan.stance(t_mid)[f.foot] is None
        np.testing.assert_allclose(com.zmp(t_mid), stance.position[:2], atol=1e-12)
    # mid double support: halfway between the two feet
    t = fs[3].t_start + 0.1
    np.testing.assert_allclose(com.zmp(t), 0.5 * (fs[2].position[:2] + fs[3].position[:2]))
    # final: the final feet midpoint
    np.testing.assert_allclose(
        com.zmp(plan.duration), 0.5 * (fs[-1].position[:2] + fs[-2].position[:2]), atol=1e-12
    )


# ---------------------------------------------------------------- swing


def test_swing_trajectories() -> None:
    cmd = WalkCommand(forward_speed=0.3, lateral_speed=0.05, yaw_rate=0.3, n_steps=5)
    plan, _ = plan_walk(cmd, FEET, start_yaw=0.2)
    h = 0.07
    n_swings = 0
    for foot in (0, 1):
        steps = [f for f in plan.footsteps if f.foot == foot]
        for prev, nxt in zip(steps[:-1], steps[1:]):
            n_swings += 1
            t0, t1 = prev.t_end, nxt.t_start
            assert plan.swing_trajectory(foot, t0 - 1e-9, h) is None  # still in contact
            assert plan.swing_trajectory(foot, t1, h) is None  # touched down
            p, v, a, yaw = plan.swing_trajectory(foot, t0, h)
            np.testing.assert_allclose(p, prev.position, atol=1e-12)
            np.testing.assert_allclose(v, 0.0, atol=1e-12)
            np.testing.assert_allclose(a, 0.0, atol=1e-12)
            assert yaw == pytest.approx(prev.yaw)
            p, v, a, yaw = plan.swing_trajectory(foot, t1 - 1e-9, h)
            np.testing.assert_allclose(p, nxt.position, atol=1e-8)
            np.testing.assert_allclose(v, 0.0, atol=1e-6)
            assert yaw == pytest.approx(nxt.yaw, abs=1e-8)
            p, _, _, _ = plan.swing_trajectory(foot, 0.5 * (t0 + t1), h)
            assert p[2] == pytest.approx(h)
            # velocity / acceleration are the derivatives (central differences, eps = 1e-5 s)
            eps = 1e-5
            for t in np.linspace(t0 + 0.01, t1 - 0.01, 7):
                pm, vm, _, _ = plan.swing_trajectory(foot, t - eps, h)
                pp, vp, _, _ = plan.swing_trajectory(foot, t + eps, h)
                _, v, a, _ = plan.swing_trajectory(foot, t, h)
                np.testing.assert_allclose((pp - pm) / (2 * eps), v, atol=1e-6)
                np.testing.assert_allclose((vp - vm) / (2 * eps), a, atol=1e-4)
    assert n_swings == cmd.n_steps


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n_steps": -1}, "walk.n_steps"),
        ({"n_steps": 2.0}, "walk.n_steps"),
        ({"n_steps": True}, "walk.n_steps"),
        ({"single_support_s": 0.0}, "walk.single_support_s"),
        ({"double_support_s": 0.0}, "walk.double_support_s"),
        ({"double_support_s": math.nan}, "walk.double_support_s"),
        ({"initial_stand_s": -0.1}, "walk.initial_stand_s"),
        ({"final_stand_s": -1.0}, "walk.final_stand_s"),
        ({"forward_speed": 1.5}, "walk.forward_speed"),
        ({"forward_speed": "fast"}, "walk.forward_speed"),
        ({"lateral_speed": -0.6}, "walk.lateral_speed"),
        ({"yaw_rate": 1.2}, "walk.yaw_rate"),
        ({"first_foot": "both"}, "walk.first_foot"),
    ],
)
def test_bad_walk_command(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        WalkCommand(**kwargs)
    assert err.value.field == field
    assert repr(next(iter(kwargs.values())))[:4] in str(err.value)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"foot_spacing": 0.0}, "feet.foot_spacing"),
        ({"foot_spacing": 0.05}, "feet.foot_spacing"),  # soles would overlap
        ({"sole_half_extents": (0.1, -0.05)}, "feet.sole_half_extents"),
        ({"sole_half_extents": (0.1,)}, "feet.sole_half_extents"),
        ({"com_height": -0.8}, "feet.com_height"),
        ({"com_offset": (0.5, 0.0)}, "feet.com_offset"),
    ],
)
def test_bad_feet_geometry(kwargs: dict, field: str) -> None:
    base = {"foot_spacing": 0.2, "sole_half_extents": (0.1, 0.05), "com_height": 0.87}
    with pytest.raises(ConfigError) as err:
        FeetGeometry(**{**base, **kwargs})
    assert err.value.field == field


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"dt": 0.0}, "plan.dt"),
        ({"dt": 0.3}, "plan.dt"),
        ({"start_xy": (0.0, math.inf)}, "plan.start_xy"),
        ({"start_xy": (0.0, 1.0, 2.0)}, "plan.start_xy"),
        ({"start_yaw": math.nan}, "plan.start_yaw"),
    ],
)
def test_bad_plan_arguments(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        plan_walk(WalkCommand(n_steps=2), FEET, **kwargs)
    assert err.value.field == field


def test_bad_foot_index() -> None:
    plan, _ = plan_walk(WalkCommand(n_steps=2), FEET)
    with pytest.raises(ConfigError) as err:
        plan.swing_trajectory(2, 1.2)
    assert err.value.field == "foot"


# ---------------------------------------------------------------- speed


def test_plan_walk_is_fast() -> None:
    plan_walk(WalkCommand(), FEET)  # warm the gain cache for a fair comparison
    t0 = time.perf_counter()
    plan_walk(WalkCommand(n_steps=10), FEET, dt=0.005 + 1e-12)  # new dt: gains recomputed
    elapsed = time.perf_counter() - t0
    print(f"\nplan_walk(10 steps, cold gains): {elapsed * 1e3:.1f} ms")
    assert elapsed < 0.5


# ---------------------------------------------------------------- online replanning


@pytest.mark.parametrize("t", [1.3, 2.1, 2.5, 4.45])
def test_replanning_with_the_same_command_changes_nothing(t: float) -> None:
    """Mid-walk, the rest of the same command replans to the same footsteps and CoM reference."""
    cmd = WalkCommand(n_steps=7, forward_speed=0.25, lateral_speed=0.05, yaw_rate=0.15)
    plan, ref = plan_walk(cmd, FEET, start_xy=(0.5, -0.3), start_yaw=0.4)
    swinging = any(plan.contact(f, t) is None for f in (0, 1))
    rest = sum(1 for f in plan.footsteps if f.t_start > t) - int(swinging)
    # both feet down: the first lift-off comes initial_stand_s after t
    wait = 1.0 if swinging else min(f.t_end for f in plan.footsteps if f.t_end > t) - t
    p2, r2 = replan_walk(plan, ref, t, WalkCommand(n_steps=rest, forward_speed=0.25, lateral_speed=0.05, yaw_rate=0.15,
                                                   initial_stand_s=wait), FEET)
    assert len(p2.footsteps) == len(plan.footsteps) and p2.duration == pytest.approx(plan.duration)
    for a, b in zip(plan.footsteps, p2.footsteps):
        assert (a.index, a.foot) == (b.index, b.foot)
        assert a.t_start == pytest.approx(b.t_start) and a.t_end == pytest.approx(b.t_end) and a.yaw == pytest.approx(b.yaw)
        np.testing.assert_allclose(a.position, b.position, atol=1e-12)
    ts = np.linspace(0.0, plan.duration + 1.0, 400)
    for x, y in zip(ref.sample(ts), r2.sample(ts)):
        np.testing.assert_allclose(x, y, atol=1e-9)


def test_a_command_change_mid_walk_keeps_the_past_and_the_swing() -> None:
    """Walking forward, at t = 2.8 (a swing in progress) the command becomes a turn: what has started
    is kept (footsteps, indices, the swing's target), the CoM reference is unchanged before t and
    continuous at t, the new footsteps turn, and the new ZMP reference stays inside the soles."""
    plan, ref = plan_walk(WalkCommand(n_steps=8), FEET)
    t = 2.8
    assert plan.contact(1, t) is None or plan.contact(0, t) is None
    new_cmd = WalkCommand(n_steps=5, forward_speed=0.1, yaw_rate=0.4)
    p2, r2 = replan_walk(plan, ref, t, new_cmd, FEET)
    started = [f for f in plan.footsteps if f.t_start <= t]
    swing_target = next(plan.next_footstep(f, t) for f in (0, 1) if plan.contact(f, t) is None)
    for f in [*started, swing_target]:
        g = p2.footsteps[f.index]
        assert (g.foot, g.t_start) == (f.foot, f.t_start)
        np.testing.assert_array_equal(g.position, f.position)
    new = p2.footsteps[swing_target.index + 1:]
    assert len(new) == 5
    assert new[0].t_start == pytest.approx(swing_target.t_start + new_cmd.double_support_s + new_cmd.single_support_s)
    assert new[-2].yaw - swing_target.yaw == pytest.approx(4 * 0.4 * new_cmd.step_period)  # the last step closes, same yaw
    before = np.linspace(0.0, t - 0.01, 100)
    for x, y in zip(ref.sample(before), r2.sample(before)):
        np.testing.assert_allclose(x, y, atol=1e-12)
    for k in (0, 1):  # position and velocity continuous across t
        np.testing.assert_allclose(ref.sample(t - 0.005)[k], r2.sample(t - 0.005)[k], atol=1e-9)
        np.testing.assert_allclose(r2.sample(t - 0.005)[k], r2.sample(t + 0.005)[k], atol=0.02)
    for tt in np.arange(t + 0.3, p2.duration, 0.05):  # the LIPM ZMP of the new reference inside the support
        assert _support_margin(p2, tt, r2.lipm_zmp(tt)) > -0.01, tt


def test_replanning_after_the_walk_adds_steps_in_place() -> None:
    """Standing after the walk, two steps in place (a recovery): the chosen foot first, the feet end side by side."""
    plan, ref = plan_walk(WalkCommand(n_steps=4), FEET)
    t = plan.duration - 1.0
    p2, r2 = replan_walk(plan, ref, t, WalkCommand(n_steps=2, forward_speed=0.0, initial_stand_s=0.2), FEET, first_foot=0)
    new = p2.footsteps[len(plan.footsteps):]
    assert [f.foot for f in new] == [0, 1]
    assert new[0].t_start == pytest.approx(t + 0.2 + 0.6)
    last_l, last_r = new
    np.testing.assert_allclose(np.linalg.norm(last_l.position - last_r.position), FEET.foot_spacing, atol=1e-12)
    c_end = r2.sample(p2.duration + 1.0)[0][:2]
    np.testing.assert_allclose(c_end, 0.5 * (last_l.position[:2] + last_r.position[:2]), atol=1e-3)


def test_a_replan_after_the_reference_ended_keeps_its_time_grid() -> None:
    """A walk resumed after its reference ended (a stop, then a wait longer than its preview): the samples
    stay on one uniform grid, so `ComReference.sample` reads each time where it is.  The kept part used to
    end at the old reference's last sample and the new part to start at t, and sample, which indexes the
    grid by (t - t_0) / dt, read the new walk that gap (0.3 s in `configs/pybullet/walk_carry.toml`) early."""
    cmd = WalkCommand(n_steps=4)
    plan, ref = plan_walk(cmd, FEET)
    t = ref.times[-1] + 0.3  # after the old reference's last sample
    p2, r2 = replan_walk(plan, ref, t, dataclasses.replace(cmd, forward_speed=-0.15, n_steps=4), FEET)
    np.testing.assert_allclose(np.diff(r2.times), ref.dt, atol=1e-9)
    tt = np.linspace(0.0, r2.times[-1], 4001)
    for k in range(3):
        np.testing.assert_allclose(r2.sample(tt)[0][:, k], np.interp(tt, r2.times, r2.position[:, k]), atol=1e-12)
    np.testing.assert_allclose(r2.sample(t - 0.2)[0], ref.sample(ref.times[-1])[0], atol=1e-12)  # held while standing
    # the new walk sways onto its stance foot as a fresh walk does: the same lateral path from the first lift-off
    first = p2.footsteps[len(plan.footsteps)]
    lift = first.t_start - cmd.single_support_s
    fresh_plan, fresh_ref = plan_walk(dataclasses.replace(cmd, forward_speed=-0.15), FEET)
    fresh_lift = fresh_plan.footsteps[2].t_start - cmd.single_support_s
    du = np.linspace(-0.3, 1.2, 31)
    y_new = r2.sample(lift + du)[0][:, 1] - r2.sample(lift - 1.0)[0][1]
    y_fresh = fresh_ref.sample(fresh_lift + du)[0][:, 1] - fresh_ref.sample(fresh_lift - 1.0)[0][1]
    np.testing.assert_allclose(y_new, y_fresh, atol=2e-3)


def test_replanning_starts_from_where_the_feet_landed() -> None:
    """A footstep that landed 15 cm outwards of its plan (the MPC caught a push with it): the steps a replan adds
    start from the landed foot, the kept footsteps keep their plan, and the walk ends centred on the moved feet."""
    plan, ref = plan_walk(WalkCommand(n_steps=4), FEET)
    t = plan.duration - 1.0  # standing after the walk
    last = max(plan.footsteps, key=lambda f: (f.t_start, f.index))
    moved = np.asarray(last.position, float) + np.array([0.03, 0.15 if last.foot == 0 else -0.15, 0.0])
    cmd = WalkCommand(n_steps=2, forward_speed=0.0, initial_stand_s=0.2)
    plain, _ = replan_walk(plan, ref, t, cmd, FEET, first_foot=1 - last.foot)
    p2, r2 = replan_walk(plan, ref, t, cmd, FEET, first_foot=1 - last.foot, footholds={last.index: (moved, last.yaw)})
    for f in plan.footsteps:  # the kept footsteps keep their plan
        np.testing.assert_array_equal(p2.footsteps[f.index].position, f.position)
    new, new_plain = p2.footsteps[len(plan.footsteps):], plain.footsteps[len(plan.footsteps):]
    shift = moved[:2] - np.asarray(last.position[:2])
    for a, b in zip(new, new_plain):
        np.testing.assert_allclose(a.position[:2], b.position[:2] + shift, atol=1e-12)
    c_end = r2.sample(p2.duration + 1.0)[0][:2]
    np.testing.assert_allclose(c_end, 0.5 * (new[0].position[:2] + new[1].position[:2]), atol=1e-3)
    assert abs(c_end[1] - r2.sample(t)[0][1]) > 0.05  # the CoM reference goes to the moved feet


# ---------------------------------------------------------------- trot


QUAD_FEET = np.array([[0.22, 0.125], [0.22, -0.125], [-0.22, 0.125], [-0.22, -0.125]])  # FL, FR, RL, RR about the CoM


def test_trot_alternates_the_diagonals_and_ends_in_the_nominal_stance() -> None:
    cmd = WalkCommand(n_steps=6, forward_speed=0.3, yaw_rate=0.2, single_support_s=0.3, double_support_s=0.05,
                      initial_stand_s=0.5, final_stand_s=1.0)
    plan, ref = plan_trot(cmd, QUAD_FEET, 0.42, start_xy=(0.3, -0.1), start_yaw=0.3)
    assert plan.n_feet == 4 and len(plan.footsteps) == 4 + 2 * cmd.n_steps
    assert [f.index for f in plan.footsteps] == list(range(len(plan.footsteps)))
    for k in range(1, cmd.n_steps + 1):
        t_lift = 0.5 + (k - 1) * 0.35
        mid = t_lift + 0.15
        swinging = {f for f in range(4) if plan.contact(f, mid) is None}
        assert swinging == ({0, 3} if k % 2 else {1, 2}), (k, swinging)  # FL+RR, then FR+RL
        assert all(plan.contact(f, t_lift + 0.32) is not None for f in range(4))  # the four-foot stance
    # the final stance: every foot at its nominal offset about the final body pose, the CoM over their centre
    last = [max((f for f in plan.footsteps if f.foot == ft), key=lambda f: f.t_start) for ft in range(4)]
    yaw = last[0].yaw
    centre = np.mean([f.position[:2] for f in last], axis=0)
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    np.testing.assert_allclose([R.T @ (f.position[:2] - centre) for f in last], QUAD_FEET - QUAD_FEET.mean(0), atol=1e-12)
    assert yaw - 0.3 == pytest.approx(0.2 * 0.35 * (cmd.n_steps - 1))
    np.testing.assert_allclose(ref.sample(plan.duration + 1.5)[0][:2], centre, atol=1e-3)


def test_trot_raibert_footholds_and_a_reference_over_the_support() -> None:
    """Mid-walk a pair lands ahead of its nominal offset by half a step (the body's motion during its
    stance), and the reference's LIPM ZMP stays close to the standing diagonal."""
    cmd = WalkCommand(n_steps=10, forward_speed=0.4, single_support_s=0.3, double_support_s=0.05, initial_stand_s=0.5)
    plan, ref = plan_trot(cmd, QUAD_FEET, 0.42)
    step = 0.4 * 0.35
    fs = [f for f in plan.footsteps if f.foot == 0]
    np.testing.assert_allclose(fs[2].position[0] - fs[1].position[0], 2 * step, atol=1e-12)  # FL every other step
    body_at_touch = 0.0 + step * 3  # the body pose after step 3 (the FL foot's second swing)
    assert fs[2].position[0] == pytest.approx(body_at_touch + QUAD_FEET[0, 0] + 0.5 * step)
    for t in np.arange(1.2, 3.6, 0.05):  # in full steps, away from the start and the stop
        stance = [f for f in plan.stance(t) if f is not None]
        if len(stance) != 2:
            continue
        a, b = (f.position[:2] for f in stance)
        z = ref.lipm_zmp(t)
        u, w = b - a, z - a
        d = (u[0] * w[1] - u[1] * w[0]) / np.linalg.norm(u)  # signed distance to the diagonal
        assert abs(d) < 0.03, (t, d)


TROT_CMD = WalkCommand(n_steps=12, forward_speed=0.2, single_support_s=0.3, double_support_s=0.05, initial_stand_s=0.5,
                       final_stand_s=1.0)


def _steps_left(plan: ContactPlan, t: float) -> int:
    """Steps of a quadruped ``plan`` that start after t [s] (the group in the air not counted)."""
    touchdowns = {f.t_start for f in plan.footsteps if f.t_start > t + 1e-9}
    return len(touchdowns) - (1 if any(plan.contact(f, t + 1e-9) is None for f in range(4)) else 0)


def test_a_new_trot_command_keeps_what_started_and_turns_from_there() -> None:
    """Mid-flight: the started footsteps and the pair in the air stay as planned; the standing pair lifts
    one double support after that landing; the new steps turn by the new yaw rate; the CoM reference
    is unchanged before t and continuous at t; stopping (0 steps) ends in a four-foot stance."""
    plan, ref = plan_trot(TROT_CMD, QUAD_FEET, 0.42)
    t = 1.7  # pair FR+RL in the air (step 4: lift-off 1.55, touchdown 1.85)
    air = [f for f in range(4) if plan.contact(f, t) is None]
    assert air == [1, 2]
    cmd = dataclasses.replace(TROT_CMD, n_steps=6, forward_speed=0.1, yaw_rate=0.3)
    p2, r2 = replan_trot(plan, ref, t, cmd, TrotGeometry(QUAD_FEET, 0.42))
    n_kept = sum(1 for f in plan.footsteps if f.t_start <= 1.85 + 1e-9)
    for a, b in zip(p2.footsteps[:n_kept], plan.footsteps[:n_kept]):
        np.testing.assert_array_equal(a.position, b.position)
        assert a.t_start == b.t_start
    new = p2.footsteps[n_kept:]
    assert len(new) == 2 * cmd.n_steps and [f.index for f in p2.footsteps] == list(range(len(p2.footsteps)))
    assert {f.foot for f in new[:2]} == {0, 3} and new[0].t_start == pytest.approx(1.85 + 0.05 + 0.3)
    assert p2.contact(0, 1.89) is not None and p2.contact(0, 1.95) is None  # FL lifts at 1.90
    assert new[-1].yaw == pytest.approx(0.3 * 0.35 * (cmd.n_steps - 1))
    before = np.arange(0.0, t - 0.01, 0.01)
    np.testing.assert_array_equal(r2.sample(before)[0], ref.sample(before)[0])
    np.testing.assert_allclose(r2.sample(t + 0.005)[0], ref.sample(t + 0.005)[0], atol=2e-4)
    p3, r3 = replan_trot(p2, r2, 2.6, dataclasses.replace(cmd, n_steps=0), TrotGeometry(QUAD_FEET, 0.42))
    assert all(np.isinf(st.t_end) for st in p3.stance(p3.duration))
    last = [st for st in p3.stance(p3.duration)]
    np.testing.assert_allclose(r3.sample(p3.duration + 1.0)[0][:2], np.mean([f.position[:2] for f in last], axis=0), atol=2e-3)


def test_replan_trot_refuses_a_two_foot_plan() -> None:
    plan, ref = plan_walk(WalkCommand(), FEET)
    with pytest.raises(ConfigError, match="^plan: replan_trot needs a four-foot plan"):
        replan_trot(plan, ref, 1.0, WalkCommand(), TrotGeometry(QUAD_FEET, 0.42))
    with pytest.raises(ConfigError, match=r"^robot\.feet"):
        TrotGeometry(QUAD_FEET[:3], 0.42)


# ---------------------------------------------------------------- other gaits

GAIT_CMD = WalkCommand(n_steps=12, forward_speed=0.1, yaw_rate=0.1, single_support_s=0.4, double_support_s=0.2,
                       initial_stand_s=0.5, final_stand_s=1.0)


@pytest.mark.parametrize("gait,groups", [("trot", [{0, 3}, {1, 2}]), ("pace", [{0, 2}, {1, 3}]), ("bound", [{0, 1}, {2, 3}]),
                                         ("crawl", [{2}, {0}, {3}, {1}])])
def test_each_gait_swings_its_feet_in_order_and_ends_in_the_nominal_stance(gait: str, groups: list) -> None:
    """Step k swings the gait's group k (mod G) while the others stand; the ZMP reference is the standing
    feet's centre in every swing; the last G steps bring every foot to its nominal offset about the final body
    pose, and the CoM reference ends over the feet."""
    cmd = dataclasses.replace(GAIT_CMD, gait=gait)
    plan, ref = plan_trot(cmd, QUAD_FEET, 0.42, start_xy=(0.3, -0.1), start_yaw=0.3)
    n_per_step = len(groups[0])
    assert len(plan.footsteps) == 4 + n_per_step * cmd.n_steps
    for k in range(1, cmd.n_steps + 1):
        mid = 0.5 + (k - 1) * 0.6 + 0.2
        swinging = {f for f in range(4) if plan.contact(f, mid) is None}
        assert swinging == groups[(k - 1) % len(groups)], (k, swinging)
        standing = [plan.contact(f, mid) for f in range(4) if f not in swinging]
        np.testing.assert_allclose(ref.zmp(mid), np.mean([s.position[:2] for s in standing], axis=0), atol=1e-12)
        assert all(plan.contact(f, mid + 0.3) is not None for f in range(4))  # the four-foot stance
    last = [max((f for f in plan.footsteps if f.foot == ft), key=lambda f: f.t_start) for ft in range(4)]
    yaw = last[0].yaw
    assert all(f.yaw == yaw for f in last)
    centre = np.mean([f.position[:2] for f in last], axis=0)
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    np.testing.assert_allclose([R.T @ (f.position[:2] - centre) for f in last], QUAD_FEET - QUAD_FEET.mean(0), atol=1e-12)
    np.testing.assert_allclose(ref.sample(plan.duration + 1.5)[0][:2], centre, atol=1e-3)


def _inside_margin(p: np.ndarray, polygon: list[np.ndarray]) -> float:
    """Signed distance [m] of p inside a convex polygon (its vertices in any order): > 0 inside."""
    c = np.mean(polygon, axis=0)
    pts = sorted(polygon, key=lambda v: math.atan2(v[1] - c[1], v[0] - c[0]))
    d = math.inf
    for a, b in zip(pts, pts[1:] + pts[:1]):
        u, w = b - a, p - a
        d = min(d, (u[0] * w[1] - u[1] * w[0]) / np.linalg.norm(u))
    return d


def test_a_crawl_keeps_the_reference_zmp_inside_the_support_triangle() -> None:
    """One foot at a time: the CoM reference's LIPM ZMP stays inside the triangle of the three standing feet
    through every swing (statically stable, unlike a trot's line contact), with a margin of centimetres."""
    cmd = dataclasses.replace(GAIT_CMD, gait="crawl", yaw_rate=0.0, n_steps=16)
    plan, ref = plan_trot(cmd, QUAD_FEET, 0.42)
    margins = []
    for t in np.arange(0.5, 0.5 + 16 * 0.6, 0.01):
        stance = [f for f in plan.stance(t) if f is not None]
        if len(stance) == 3:
            margins.append(_inside_margin(ref.lipm_zmp(t), [f.position[:2] for f in stance]))
    assert len(margins) > 500 and min(margins) > 0.02, min(margins)


@pytest.mark.parametrize("gait,t", [("trot", 0.3), ("trot", 1.0), ("trot", 1.17), ("trot", 2.0), ("trot", 3.9),  # standing,
                                    ("crawl", 0.3), ("crawl", 3.1), ("crawl", 3.4), ("crawl", 4.3)])  # in the air, four feet
def test_replanning_a_gait_with_its_own_command_keeps_it(gait: str, t: float) -> None:
    """Before the first step, and once every foot has stepped (or is in the air), an unchanged command replans
    to the same footholds, timing and CoM reference: for a crawl, the foot that lifts next is the one that landed
    least recently.  Straight walks (`replan_trot`: exact for them)."""
    cmd = TROT_CMD if gait == "trot" else dataclasses.replace(GAIT_CMD, gait="crawl", n_steps=14, yaw_rate=0.0)
    plan, ref = plan_trot(cmd, QUAD_FEET, 0.42, start_xy=(0.3, -0.1), start_yaw=0.3)
    p2, r2 = replan_trot(plan, ref, t, dataclasses.replace(cmd, n_steps=_steps_left(plan, t)), TrotGeometry(QUAD_FEET, 0.42))
    assert len(p2.footsteps) == len(plan.footsteps) and p2.duration == pytest.approx(plan.duration)
    for a, b in zip(p2.footsteps, plan.footsteps):
        assert (a.foot, a.index) == (b.foot, b.index)
        np.testing.assert_allclose(a.position, b.position, atol=1e-12)
        assert a.t_start == pytest.approx(b.t_start, abs=1e-12)
        assert a.t_end == pytest.approx(b.t_end, abs=1e-12) or a.t_end == b.t_end == math.inf
    times = np.arange(t, plan.duration + 1.0, 0.01)
    np.testing.assert_allclose(r2.sample(times)[0], ref.sample(times)[0], atol=1e-9)


def test_a_trot_switches_to_a_crawl_while_walking() -> None:
    """A new gait in the command: the pair in the air lands as planned, then one foot lifts at a time, the
    least recently landed first, in the crawl's order; the walk ends in the nominal stance."""
    plan, ref = plan_trot(TROT_CMD, QUAD_FEET, 0.42)
    t = 1.7  # FR+RL in the air (lift-off 1.55, touchdown 1.85); FL+RR landed at 1.5
    cmd = dataclasses.replace(GAIT_CMD, gait="crawl", n_steps=8, yaw_rate=0.0)
    p2, r2 = replan_trot(plan, ref, t, cmd, TrotGeometry(QUAD_FEET, 0.42))
    new = [f for f in p2.footsteps if f.t_start > 1.85 + 1e-9]
    assert len(new) == 8
    order = [f.foot for f in new]
    assert order[0] in (0, 3)  # FL or RR: the pair that landed first
    crawl = [2, 0, 3, 1]
    i0 = crawl.index(order[0])
    assert order == [crawl[(i0 + k) % 4] for k in range(8)]
    assert new[0].t_start == pytest.approx(1.85 + 0.2 + 0.4)  # one double support after the landing, then a swing
    for k in range(len(new) - 1):
        assert new[k + 1].t_start - new[k].t_start == pytest.approx(0.6)
    np.testing.assert_allclose(r2.sample(t + 0.005)[0], ref.sample(t + 0.005)[0], atol=2e-4)
    last = [max((f for f in p2.footsteps if f.foot == ft), key=lambda f: f.t_start) for ft in range(4)]
    centre = np.mean([f.position[:2] for f in last], axis=0)
    np.testing.assert_allclose([f.position[:2] - centre for f in last], QUAD_FEET - QUAD_FEET.mean(0), atol=1e-12)


def test_an_unknown_gait_is_refused_with_the_allowed_names() -> None:
    with pytest.raises(ConfigError, match=r"^walk\.gait: got 'gallop'; allowed: trot, pace, bound, crawl"):
        WalkCommand(gait="gallop")
