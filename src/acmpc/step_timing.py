"""Step-timing adaptation for two-foot walks: when to land the swing in progress after a push.

The MPC moves footsteps within bounds (19) but not in time.  A push that drives the
capture point (divergent component of motion, DCM) xi = c + c_dot / omega past the
stance foot's outer edge cannot be caught by the swing foot, which lands on the other
side: only the stance foot's own next step can, and the fixed timing lifts it a whole
swing and double support later.  This module scores the plan's timing with a
two-step LIPM capture model and picks, from a grid, an earlier touchdown, a shorter
double support and a shorter next swing when they leave the DCM closer to the
feet's reach (`acmpc.planning.retime_swing` applies the choice).

Model (world xy, omega = sqrt(g / com_height)); a *region* is a rectangle in a
footstep's frame (centre, yaw, local lower / upper corners):

1. single support on the stance sole B0 with the CoP at the point of B0 nearest the
   DCM: xi1 = p0 + (xi - p0) e^(omega T1) at the touchdown, T1 from now;
2. the swing foot lands, centre within its reach R1 (planned footstep + the MPC's
   step bounds); the step alone captures if xi1 lies in the convex hull of B0 and
   R1 + sole (deficit d1 = distance to that hull);
3. else double support and the next single support (T2 = ds + ss) on the landed
   sole, its centre the point of R1 nearest xi1 and the CoP the point of that sole
   nearest xi1: xi2 = p1 + (xi1 - p1) e^(omega T2); the stance foot's next step
   captures if xi2 lies in the hull of that sole and its own reach + sole (d2).

deficit = min(d1, d2) [m], 0 when the plan catches the DCM (by default only its sideways part
counts: `StepTimingSettings.lateral_only`).  The timing is changed
only when the planned timing's deficit exceeds ``margin_m`` and a candidate lowers
it by at least ``margin_m`` (the smallest deficit; ties to the later, longer
timing), so an undisturbed walk keeps its plan exactly.

Gaits of more feet (a quadruped's trot, pace, bound or crawl; `choose_group_touchdown`): the plan's own
DCM leaves a trot's standing diagonal every step and is caught by the next pair, so the model follows an
error from the plan: by default the CoM velocity's error over omega (`StepTimingSettings.group_error =
"velocity"`), what a push changes first; ``"dcm"``, the whole DCM error, also reads a heavy robot's lag
behind its plan as a push and landed early at every step on Laikago's Table I cells (sims/CAMPAIGN.md).
While a group swings, the CoP that would hold the error is the standing feet's centre (the plan's ZMP)
plus the error; the standing feet's hull (for a trot's pair, their segment: the robot tips about that
line) gives the point of it nearest that, and what it cannot give grows as e^(omega T).  The deficit is
the distance from the plan's DCM plus that error at the group's touchdown to the hull of the standing feet
and the group's planned footholds: how far the MPC's footstep adjustment (19) would have to carry the
feet.  The group lands earlier when that beats the planned touchdown by ``margin_m``, no sooner than
``group_min_remaining_s`` from now and ``group_min_swing_ratio`` of its planned swing after its lift-off;
the next lift-off stays where it was planned, so the feet stand together for longer and the rest of the
walk keeps its clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .exceptions import ConfigError
from .planning import GRAVITY_ACC
from .validation import is_number


GROUP_ERRORS = ("velocity", "dcm")  # what error a gait of more feet follows (`StepTimingSettings.group_error`)


@dataclass(frozen=True)
class StepTimingSettings:
    """``enabled``: adapt the timing of two-foot walks; ``margin_m`` [m]: deficit that triggers (and the
    least improvement that justifies) a change; ``min_remaining_s`` [s]: the earliest touchdown from now;
    ``min_swing_s`` [s]: the shortest whole swing (lift-off to touchdown); ``min_double_support_s`` [s]:
    the shortest double support after the touchdown; ``min_single_support_s`` [s]: the stance foot's
    shortest next swing; ``candidates``: touchdown times tried between the earliest and the planned one;
    ``lateral_only``: count only the deficit across the feet (sideways pushes; forwards and backwards
    the long soles, the step bounds and the MPC's angular momentum catch pushes the LIPM model calls lost);
    ``angular_momentum``: the DCM includes the centroidal angular momentum the contacts must take out
    (`acmpc.controller.AdaptiveMpcController.capture_point`); gaits of more than two feet
    (`choose_group_touchdown`): ``groups`` turns it on (with ``enabled``); ``group_error``: the error it
    follows, ``"velocity"`` (the CoM velocity's error from the plan over omega: what a push changes first) or
    ``"dcm"`` (the whole DCM error, a lag behind the plan included); ``group_min_remaining_s`` [s] the earliest
    touchdown from now, ``group_min_swing_ratio`` the shortest swing as a fraction of the planned one."""

    enabled: bool = False
    margin_m: float = 0.05
    min_remaining_s: float = 0.12
    min_swing_s: float = 0.3
    min_double_support_s: float = 0.05
    min_single_support_s: float = 0.4
    candidates: int = 8
    lateral_only: bool = True
    angular_momentum: bool = False
    groups: bool = True
    group_error: str = "velocity"
    group_min_remaining_s: float = 0.03
    group_min_swing_ratio: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError("step_timing", f"must be true or false, got {self.enabled!r}")
        for name in ("margin_m", "min_remaining_s", "min_swing_s", "min_double_support_s", "min_single_support_s", "group_min_remaining_s"):
            v = getattr(self, name)
            if not is_number(v) or v <= 0:
                raise ConfigError(f"step_timing_{name}", f"must be a number > 0, got {v!r}")
        if not isinstance(self.groups, bool):
            raise ConfigError("step_timing_groups", f"must be true or false, got {self.groups!r}")
        if self.group_error not in GROUP_ERRORS:
            raise ConfigError("step_timing_group_error", f"got {self.group_error!r}; allowed: {', '.join(GROUP_ERRORS)}")
        r = self.group_min_swing_ratio
        if not is_number(r) or not 0.0 < r <= 1.0:
            raise ConfigError("step_timing_group_min_swing_ratio", f"must be a number in (0, 1] (a fraction of the planned swing), got {r!r}")
        if not isinstance(self.angular_momentum, bool):
            raise ConfigError("step_timing_angular_momentum", f"must be true or false, got {self.angular_momentum!r}")
        if not isinstance(self.lateral_only, bool):
            raise ConfigError("step_timing_lateral_only", f"must be true or false, got {self.lateral_only!r}")
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or self.candidates < 2:
            raise ConfigError("step_timing_candidates", f"must be an integer >= 2, got {self.candidates!r}")


@dataclass(frozen=True)
class Region:
    """A rectangle in a footstep's frame: world centre (2,) [m], yaw [rad], local corners lo, hi (2,) [m]."""

    centre: np.ndarray
    yaw: float
    lo: np.ndarray
    hi: np.ndarray

    # The model runs every MPC tick on a handful of 2-vectors: the methods work on plain floats (``*_xy``).

    def _frame_xy(self) -> tuple[float, float, float, float, float, float, float, float]:
        """(cos yaw, sin yaw, centre x, centre y, lo x, lo y, hi x, hi y) as plain floats."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        ce, lo, hi = self.centre, self.lo, self.hi
        return c, s, float(ce[0]), float(ce[1]), float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def clamp_xy(self, px: float, py: float) -> tuple[float, float]:
        """The point of the region nearest (px, py) [m] world."""
        c, s, cx, cy, lx, ly, hx, hy = self._frame_xy()
        dx, dy = px - cx, py - cy
        u = min(max(c * dx + s * dy, lx), hx)
        v = min(max(-s * dx + c * dy, ly), hy)
        return cx + c * u - s * v, cy + s * u + c * v

    def clamp(self, p: np.ndarray) -> np.ndarray:
        """The point of the region nearest p (2,) [m] world."""
        return np.array(self.clamp_xy(float(p[0]), float(p[1])))

    def contains_xy(self, px: float, py: float) -> bool:
        """Whether (px, py) [m] world lies in the region (edges included)."""
        c, s, cx, cy, lx, ly, hx, hy = self._frame_xy()
        dx, dy = px - cx, py - cy
        u, v = c * dx + s * dy, -s * dx + c * dy
        return lx <= u <= hx and ly <= v <= hy

    def contains(self, p: np.ndarray) -> bool:
        """Whether p (2,) [m] world lies in the region (edges included)."""
        return self.contains_xy(float(p[0]), float(p[1]))

    def corners_xy(self) -> list[tuple[float, float]]:
        """The 4 world corners [m] as (x, y) pairs: lo, (hi x, lo y), hi, (lo x, hi y)."""
        c, s, cx, cy, lx, ly, hx, hy = self._frame_xy()
        return [(cx + c * u - s * v, cy + s * u + c * v) for u, v in ((lx, ly), (hx, ly), (hx, hy), (lx, hy))]

    def corners(self) -> np.ndarray:
        """(4, 2) [m] world corners."""
        return np.array(self.corners_xy())

    def grown(self, lo: np.ndarray, hi: np.ndarray) -> "Region":
        """Minkowski sum with the local box [lo, hi] (a reach plus a sole)."""
        return Region(self.centre, self.yaw, self.lo + np.asarray(lo, float), self.hi + np.asarray(hi, float))


def _hull(points) -> list[tuple[float, float]]:
    """Convex hull (counter-clockwise, k (x, y) pairs of plain floats) of 2-D points (Andrew's monotone chain):
    a (k, 2) array or a list of (x, y) pairs of floats."""
    pts = sorted(points if isinstance(points, list) else map(tuple, np.asarray(points, float).tolist()))

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and (out[-1][0] - out[-2][0]) * (p[1] - out[-2][1]) - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0]) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return lower[:-1] + upper[:-1]


def hull_distance(p: np.ndarray, points: np.ndarray, axis: np.ndarray | None = None) -> float:
    """Distance [m] from p (2,) to the convex hull of ``points`` (k, 2); 0 inside.  With a unit
    ``axis`` (2,): only the offset's component along it (e.g. sideways)."""
    ax = None if axis is None else (float(axis[0]), float(axis[1]))
    return _hull_distance_xy(float(p[0]), float(p[1]), points, ax)


def _hull_distance_xy(px: float, py: float, points, axis: tuple[float, float] | None) -> float:
    """`hull_distance` on plain floats (``points`` as `_hull` takes them)."""
    qx, qy = _hull_nearest_xy(px, py, points)
    dx, dy = px - qx, py - qy
    return abs(dx * axis[0] + dy * axis[1]) if axis is not None else math.hypot(dx, dy)


def capture_deficit(
    xi: np.ndarray, omega: float, stance: Region, landing_reach: Region, sole_lo: np.ndarray, sole_hi: np.ndarray,
    next_reach: Region | None, t1: float, t2: float, lateral_only: bool = False,
) -> float:
    """The two-step model's deficit [m] (module docstring): stance sole ``stance``, the swing foot's centre
    reach ``landing_reach``, the sole's local box (sole_lo, sole_hi) about its centre, the stance foot's next
    centre reach ``next_reach`` (None: the walk ends with this step), touchdown in t1 [s], then t2 [s] of double
    and single support; ``lateral_only``: count only the deficit across the stance foot (its local y)."""
    axis = (-math.sin(stance.yaw), math.cos(stance.yaw)) if lateral_only else None
    x, y = float(xi[0]), float(xi[1])
    p0x, p0y = stance.clamp_xy(x, y)
    e1 = math.exp(omega * t1)
    x1, y1 = p0x + (x - p0x) * e1, p0y + (y - p0y) * e1
    reach1 = landing_reach.grown(sole_lo, sole_hi)
    if reach1.contains_xy(x1, y1) or stance.contains_xy(x1, y1):  # inside the hull (no hull to build)
        return 0.0
    d1 = _hull_distance_xy(x1, y1, stance.corners_xy() + reach1.corners_xy(), axis)
    if d1 == 0.0 or next_reach is None:
        return d1
    landed = Region(np.array(landing_reach.clamp_xy(x1, y1)), landing_reach.yaw, np.asarray(sole_lo, float), np.asarray(sole_hi, float))
    p1x, p1y = landed.clamp_xy(x1, y1)
    e2 = math.exp(omega * t2)
    x2, y2 = p1x + (x1 - p1x) * e2, p1y + (y1 - p1y) * e2
    d2 = _hull_distance_xy(x2, y2, landed.corners_xy() + next_reach.grown(sole_lo, sole_hi).corners_xy(), axis)
    return min(d1, d2)


def hull_nearest(p: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The point of the convex hull of ``points`` (k, 2) nearest p (2,) [m] (p itself inside)."""
    return np.array(_hull_nearest_xy(float(p[0]), float(p[1]), points))


def _hull_nearest_xy(px: float, py: float, points) -> tuple[float, float]:
    """`hull_nearest` on plain floats (``points`` as `_hull` takes them)."""
    hull = _hull(points)  # plain floats: a handful of 2-vectors per call, every MPC tick
    if not hull:  # all points on one spot (e.g. one point foot): the hull is that point
        first = points[0] if isinstance(points, list) else np.asarray(points, float).reshape(-1, 2)[0]
        return float(first[0]), float(first[1])
    n = len(hull)
    inside = n >= 3  # a segment (two standing point feet) or a point has no inside: the nearest edge point counts
    best, arg = math.inf, None
    for i in range(n):
        (ax, ay), (bx, by) = hull[i], hull[(i + 1) % n]
        ex, ey = bx - ax, by - ay
        if ex * (py - ay) - ey * (px - ax) < 0:
            inside = False
        ee = ex * ex + ey * ey
        u = 0.0 if ee == 0 else min(max(((px - ax) * ex + (py - ay) * ey) / ee, 0.0), 1.0)
        qx, qy = ax + u * ex, ay + u * ey
        d = math.hypot(px - qx, py - qy)
        if d < best:
            best, arg = d, (qx, qy)
    return (px, py) if inside or arg is None else arg


@dataclass(frozen=True)
class TimingChoice:
    """A retime: the next event (touchdown in single support, lift-off in double support) [s], absolute;
    the durations after it [s] (single support: double support, next swing; double support: the swing);
    deficits [m] of the planned and the chosen timing."""

    event_s: float
    durations_s: tuple[float, ...]
    deficit_planned_m: float
    deficit_m: float


def _best(candidates, deficit, d_plan: float, margin: float) -> tuple[float, tuple] | None:
    """The candidate (first = latest, longest) with the smallest deficit, if it beats the plan by ``margin``."""
    best = None
    for cand in candidates:
        d = deficit(*cand)
        if best is None or d < best[0] - 1e-4:
            best = (d, cand)
    if best is None or best[0] > d_plan - margin:
        return None
    return best


def choose_single_support(
    settings: StepTimingSettings, t: float, xi: np.ndarray, com_height: float, stance: Region, landing_reach: Region,
    sole_lo: np.ndarray, sole_hi: np.ndarray, next_reach: Region | None,
    lift_off_s: float, touchdown_s: float, double_support_s: float, single_support_s: float,
) -> TimingChoice | None:
    """In single support at time t [s]: the timing to switch to (None: keep the plan).

    xi (2,) [m]: the measured DCM (world); lift_off_s / touchdown_s [s]: the swing in progress's planned
    times; double_support_s / single_support_s [s]: the planned double support after it and the stance
    foot's next swing (ignored without ``next_reach``)."""
    omega = math.sqrt(GRAVITY_ACC / com_height)
    xi = np.asarray(xi, float)
    t1_plan = touchdown_s - t

    def deficit(t1: float, ds: float, ss: float) -> float:
        return capture_deficit(xi, omega, stance, landing_reach, sole_lo, sole_hi, next_reach, t1, ds + ss, settings.lateral_only)

    d_plan = deficit(t1_plan, double_support_s, single_support_s)
    if d_plan <= settings.margin_m:
        return None
    t1_min = max(settings.min_remaining_s, lift_off_s + settings.min_swing_s - t)
    t1s = np.linspace(t1_plan, t1_min, settings.candidates) if t1_min < t1_plan - 1e-3 else np.array([t1_plan])
    dss = (double_support_s, min(settings.min_double_support_s, double_support_s)) if next_reach is not None else (double_support_s,)
    sss = (single_support_s, min(settings.min_single_support_s, single_support_s)) if next_reach is not None else (single_support_s,)
    best = _best([(float(t1), ds, ss) for t1 in t1s for ds in dss for ss in sss], deficit, d_plan, settings.margin_m)
    if best is None:
        return None
    d, (t1, ds, ss) = best
    return TimingChoice(t + t1, (ds, ss), d_plan, d)


def choose_double_support(
    settings: StepTimingSettings, t: float, xi: np.ndarray, com_height: float, lifting: Region, stance: Region,
    landing_reach: Region, sole_lo: np.ndarray, sole_hi: np.ndarray, next_reach: Region | None,
    double_support_start_s: float, lift_off_s: float, single_support_s: float, next_double_support_s: float,
    next_single_support_s: float,
) -> TimingChoice | None:
    """In double support at time t [s]: when the next foot should lift and how long it should swing (None:
    keep the plan).

    ``lifting``: the sole that lifts next (at lift_off_s [s], planned swing single_support_s [s], landing
    within ``landing_reach``); ``stance``: the sole that stays; until the lift-off the CoP is the point of the
    two soles' hull nearest the DCM; then the single-support model (`capture_deficit`) with the stance foot's
    next step (``next_reach``, after next_double_support_s + next_single_support_s [s])."""
    omega = math.sqrt(GRAVITY_ACC / com_height)
    xi = np.asarray(xi, float)
    p = np.array(_hull_nearest_xy(float(xi[0]), float(xi[1]), lifting.corners_xy() + stance.corners_xy()))

    def deficit(t_lift: float, ss: float) -> float:
        xi_l = p + (xi - p) * math.exp(omega * t_lift)
        return capture_deficit(xi_l, omega, stance, landing_reach, sole_lo, sole_hi, next_reach, ss,
                               next_double_support_s + next_single_support_s, settings.lateral_only)

    tl_plan = lift_off_s - t
    d_plan = deficit(tl_plan, single_support_s)
    if d_plan <= settings.margin_m:
        return None
    tl_min = max(0.0, double_support_start_s + settings.min_double_support_s - t)
    tls = np.linspace(tl_plan, tl_min, settings.candidates) if tl_min < tl_plan - 1e-3 else np.array([tl_plan])
    sss = (single_support_s, min(max(settings.min_single_support_s, settings.min_swing_s), single_support_s))
    best = _best([(float(tl), ss) for tl in tls for ss in sss], deficit, d_plan, settings.margin_m)
    if best is None:
        return None
    d, (tl, ss) = best
    return TimingChoice(t + max(tl, 1e-3), (ss,), d_plan, d)


def choose_group_touchdown(
    settings: StepTimingSettings, t: float, xi_err: np.ndarray, xi_ref, com_height: float,
    standing: np.ndarray, landing: np.ndarray, lift_off_s: float, touchdown_s: float,
) -> TimingChoice | None:
    """A gait of more than two feet, while a group swings at time t [s]: when the group should land (None:
    keep the plan).

    ``xi_err`` (2,) [m]: the error from the plan now (world): the measured DCM minus the plan's, or its velocity
    part, the CoM velocity's error over omega (`StepTimingSettings.group_error`); ``xi_ref``: the plan's DCM (2,) [m] at a
    time [s]; ``standing`` (k, 2) [m]: where the standing feet's contacts are; ``landing`` (g, 2) [m]: the
    swinging group's planned footholds; lift_off_s / touchdown_s [s]: the group's planned swing.  The plan's
    CoP is the standing feet's centre z (`acmpc.planning.plan_trot`; taken where the feet stand, which the MPC's
    footstep adjustment moves); the CoP that would hold the error is z + xi_err, the standing feet give the
    point p of their hull nearest it (for a pair, the error along their segment), and the error grows as
    e(T) = (p - z) + (xi_err - (p - z)) e^(omega T) (LIPM: d e / dt = omega (e - (p - z))).  The deficit is the
    distance from xi_ref(t + T) + e(T) to the hull of all the feet (module docstring)."""
    omega = math.sqrt(GRAVITY_ACC / com_height)
    err = np.asarray(xi_err, float)
    standing = np.asarray(standing, float).reshape(-1, 2)
    z = standing.mean(axis=0)
    feet = np.vstack([standing, np.asarray(landing, float).reshape(-1, 2)])
    p = hull_nearest(z + err, standing)  # one standing foot: that point
    held = p - z
    rest = err - held

    def deficit(t1: float) -> float:
        return hull_distance(np.asarray(xi_ref(t + t1), float) + held + rest * math.exp(omega * t1), feet)

    t1_plan = touchdown_s - t
    d_plan = deficit(t1_plan)
    if d_plan <= settings.margin_m:
        return None
    t1_min = max(settings.group_min_remaining_s, lift_off_s + settings.group_min_swing_ratio * (touchdown_s - lift_off_s) - t)
    if t1_min >= t1_plan - 1e-3:
        return None
    best = _best([(float(t1),) for t1 in np.linspace(t1_plan, t1_min, settings.candidates)], deficit, d_plan, settings.margin_m)
    if best is None:
        return None
    d, (t1,) = best
    return TimingChoice(t + t1, (), d_plan, d)
