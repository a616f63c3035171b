"""Footstep and centre-of-mass reference planning for walking.

Frames: everything is expressed in the world frame (z up, ground at z = 0).
The *heading frame* is the world frame rotated by the robot's yaw about z:
x forward, y to the left.

`plan_walk` turns a `WalkCommand` (velocities, step timing) and the robot's
`FeetGeometry` into

- a `ContactPlan`: the footsteps (sole centres, yaws, contact intervals) and
  the swing-foot trajectories between them, and
- a `ComReference`: a linear-inverted-pendulum (LIPM) CoM trajectory at
  constant height, obtained offline from Kajita's ZMP preview control.

Timeline (``T = single_support_s + double_support_s``, ``n = n_steps``)::

    [0, t_i)                      initial stand (double support), t_i = initial_stand_s
    step k = 1..n:  lift-off      t_i + (k-1) T
                    touchdown     t_i + (k-1) T + single_support_s
                    then double support for double_support_s (except after the last step)
    [last touchdown, duration]    final stand, duration = last touchdown + final_stand_s

All times are computed as exact (rational) sums of the given durations and
rounded once, so they land on the nominal values without accumulated drift.

Footstep placement: a virtual "body pose" (x, y, yaw) advances at every step
by ``(forward_speed T, dy_k, yaw_rate T)`` in the heading frame at mid-step
yaw, and the swing foot lands at that pose offset by ``+-foot_spacing / 2``
along the pose's lateral axis.  For lateral motion the body's lateral
increment is taken only on the steps of the foot leading in the direction of
motion (``dy_k = 2 lateral_speed T``, 0 on the trailing foot's steps): the
stance then widens and closes back to ``foot_spacing``, it never narrows (the
feet cannot collide), and the average lateral velocity is still
``lateral_speed``.  The last step brings the swing foot next to the stance
foot (side by side, same yaw, ``foot_spacing`` apart).

ZMP reference (piecewise linear in time, continuous):

- initial stand: at the CoM's initial ground projection (feet midpoint plus
  ``com_offset`` rotated by the start yaw); during the last
  ``min(double_support_s, initial_stand_s)`` before the first lift-off it
  moves linearly to the centre of the first stance foot;
- single support: at the centre of the stance sole;
- double support between steps: moves linearly from the previous stance
  foot's centre to the new one (the foot that just landed);
- final stand: moves linearly, over ``double_support_s`` from the last
  touchdown, from the last stance foot's centre to the final feet midpoint,
  then stays there.  With ``n_steps = 0`` it stays at the initial CoM
  projection (a pure stand: the CoM does not move).

The initial ZMP shift needs time: with ``initial_stand_s`` much shorter than
about 1 s (a few ``sqrt(com_height / g)``) the CoM cannot reach the first
stance foot in time and the LIPM ZMP of the reference leaves the sole.

CoM reference: cart-table model per horizontal axis (state c, c_dot, c_ddot,
jerk input, ZMP output ``c - com_height / g * c_ddot``), infinite-horizon LQ
tracking with a ``preview_s`` (1.6 s) preview of the ZMP reference
(Kajita et al., ICRA 2003), gains from ``scipy.linalg.solve_discrete_are``
with weights ``Q_ZMP = 1`` on the ZMP error and ``R_JERK = 1e-8`` on the jerk;
the gains beyond the window are lumped on its last sample (exact for a
reference that stays constant, so the CoM settles exactly on the final
ZMP).  The reference is padded with its final value; the samples cover
``[0, duration + preview_s]``.  z is the constant ``com_height``.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache

import numpy as np
from scipy.linalg import solve_discrete_are

from acmpc.exceptions import ConfigError

GRAVITY_ACC = 9.81  # [m/s^2] magnitude of gravity (world -z)
LEFT = 0
RIGHT = 1

# Limits used by validation.
MAX_FORWARD_SPEED = 1.0  # [m/s]
MAX_LATERAL_SPEED = 0.5  # [m/s]
MAX_YAW_RATE = 1.0  # [rad/s]
MAX_DT = 0.05  # [s]
MAX_PLAN_S = 3600.0  # [s] the longest walk plan (stands + steps): its samples are held in memory
# a quadruped's gaits: the groups of feet (front-left 0, front-right 1, rear-left 2, rear-right 3) that swing
# together, in the order they swing; every other foot stands while a group swings
QUADRUPED_GAITS: dict[str, tuple[tuple[int, ...], ...]] = {
    "trot": ((0, 3), (1, 2)),  # the diagonals: FL+RR, then FR+RL
    "pace": ((0, 2), (1, 3)),  # the sides: FL+RL, then FR+RR
    "bound": ((0, 1), (2, 3)),  # the front pair, then the rear pair
    "crawl": ((2,), (0,), (3,), (1,)),  # one foot at a time, lateral sequence RL, FL, RR, FR (three feet stand)
}

# Preview-control defaults (cart-table model, jerk input).
PREVIEW_S = 1.6  # [s] preview window
Q_ZMP = 1.0  # weight on the squared ZMP tracking error [1/m^2]
R_JERK = 1e-8  # weight on the squared CoM jerk [s^6/m^2] (tuned: ZMP error < 4 mm while walking)


# --------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------


def _real(field: str, value: object) -> float:
    """``value`` as a finite float, else ConfigError."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(field, f"got {value!r}; expected a real number")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(field, f"got {value!r}; expected a finite number")
    return v


def _positive(field: str, value: object) -> float:
    v = _real(field, value)
    if v <= 0.0:
        raise ConfigError(field, f"got {value!r}; expected a number > 0")
    return v


def _non_negative(field: str, value: object) -> float:
    v = _real(field, value)
    if v < 0.0:
        raise ConfigError(field, f"got {value!r}; expected a number >= 0")
    return v


def _bounded(field: str, value: object, bound: float, unit: str) -> float:
    v = _real(field, value)
    if abs(v) > bound:
        raise ConfigError(field, f"got {value!r}; expected |value| <= {bound} {unit}")
    return v


def _vec2(field: str, value: object) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(field, f"got {value!r}; expected 2 finite numbers") from None
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ConfigError(field, f"got {value!r}; expected 2 finite numbers")
    return arr


def _rot(yaw: float) -> np.ndarray:
    """2-D rotation matrix of angle ``yaw`` [rad] about world z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


# --------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class WalkCommand:
    """A walking command: constant velocities in the heading frame and step timing.

    forward_speed [m/s] along the current heading (|.| <= 1.0), lateral_speed
    [m/s] (+ = left, |.| <= 0.5), yaw_rate [rad/s] (|.| <= 1.0), n_steps: number
    of swing steps (0 = stand), single/double support durations [s] (> 0),
    initial/final stand durations [s] (>= 0), first_foot: "left" | "right".
    The last step brings the feet side by side.  gait: a quadruped's footfall
    pattern, one of `QUADRUPED_GAITS` (``"trot"``, ``"pace"``, ``"bound"``,
    ``"crawl"``); a two-foot robot walks and needs the default, ``"trot"``.
    """

    forward_speed: float = 0.2
    lateral_speed: float = 0.0
    yaw_rate: float = 0.0
    n_steps: int = 10
    single_support_s: float = 0.6
    double_support_s: float = 0.2
    initial_stand_s: float = 1.0
    final_stand_s: float = 2.0
    first_foot: str = "right"
    gait: str = "trot"

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError (field ``walk.<name>``) on an invalid value."""
        n = self.n_steps
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise ConfigError("walk.n_steps", f"got {n!r}; expected an integer >= 0")
        if n < 0:
            raise ConfigError("walk.n_steps", f"got {n!r}; expected an integer >= 0")
        _bounded("walk.forward_speed", self.forward_speed, MAX_FORWARD_SPEED, "m/s")
        _bounded("walk.lateral_speed", self.lateral_speed, MAX_LATERAL_SPEED, "m/s")
        _bounded("walk.yaw_rate", self.yaw_rate, MAX_YAW_RATE, "rad/s")
        _positive("walk.single_support_s", self.single_support_s)
        _positive("walk.double_support_s", self.double_support_s)
        _non_negative("walk.initial_stand_s", self.initial_stand_s)
        _non_negative("walk.final_stand_s", self.final_stand_s)
        if self.first_foot not in ("left", "right"):
            raise ConfigError(
                "walk.first_foot", f"got {self.first_foot!r}; expected 'left' or 'right'"
            )
        if self.gait not in QUADRUPED_GAITS:
            raise ConfigError("walk.gait", f"got {self.gait!r}; allowed: {', '.join(QUADRUPED_GAITS)}")
        parts = {  # [s] what each field adds to the plan's length
            "walk.n_steps": n * self.step_period,
            "walk.initial_stand_s": float(self.initial_stand_s),
            "walk.final_stand_s": float(self.final_stand_s),
        }
        if sum(parts.values()) > MAX_PLAN_S:
            worst = max(parts, key=parts.get)
            if worst == "walk.n_steps" and self.step_period > MAX_PLAN_S:  # one step is too long
                worst = "walk.single_support_s" if self.single_support_s >= self.double_support_s else "walk.double_support_s"
            raise ConfigError(worst, f"the walk would last {sum(parts.values()):.4g} s (initial stand + n_steps x "
                                     f"(single + double support) + final stand); at most {MAX_PLAN_S:g} s per plan "
                                     "(a longer run: a [[schedule]] of commands)")

    @property
    def step_period(self) -> float:
        """Single + double support duration [s]."""
        return float(Fraction(self.single_support_s) + Fraction(self.double_support_s))


@dataclass(frozen=True)
class FeetGeometry:
    """What the planner needs of the robot.

    foot_spacing [m]: lateral distance between the sole centres when standing;
    sole_half_extents (x, y) [m]: half length / half width of the rectangular
    sole about its centre (sole frame: x forward); com_height [m]: constant CoM
    height above the ground (LIPM); com_offset (x, y) [m]: CoM horizontal
    offset from the feet midpoint at t = 0, heading frame (must lie inside the
    double-support rectangle).
    """

    foot_spacing: float
    sole_half_extents: tuple[float, float]
    com_height: float
    com_offset: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError (field ``feet.<name>``) on an invalid value."""
        spacing = _positive("feet.foot_spacing", self.foot_spacing)
        half = _vec2("feet.sole_half_extents", self.sole_half_extents)
        if np.any(half <= 0.0):
            raise ConfigError(
                "feet.sole_half_extents",
                f"got {self.sole_half_extents!r}; expected two numbers > 0 [m]",
            )
        if spacing < 2.0 * half[1]:
            raise ConfigError(
                "feet.foot_spacing",
                f"got {self.foot_spacing!r}; expected >= 2 * sole half width "
                f"= {float(2.0 * half[1]):g} m (soles must not overlap)",
            )
        _positive("feet.com_height", self.com_height)
        off = _vec2("feet.com_offset", self.com_offset)
        if abs(off[0]) >= half[0] or abs(off[1]) >= spacing / 2.0 + half[1]:
            raise ConfigError(
                "feet.com_offset",
                f"got {self.com_offset!r}; expected inside the double-support "
                f"rectangle |x| < {half[0]!r}, |y| < {spacing / 2.0 + half[1]!r} m",
            )


# --------------------------------------------------------------------------
# contact plan
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Footstep:
    """One contact of one foot.

    foot: 0 = left, 1 = right; position (3,) [m]: sole centre, world, z = 0;
    yaw [rad] about world z; contact on [t_start, t_end) [s] (t_start = 0 for
    the initial stance, t_end = inf for the last one of each foot); index in
    ContactPlan.footsteps.
    """

    foot: int
    position: np.ndarray
    yaw: float
    t_start: float
    t_end: float
    index: int

    def corners(self, half_extents: tuple[float, float]) -> np.ndarray:
        """(4, 2) [m] world xy of the sole rectangle's corners (counter-clockwise)."""
        hx, hy = half_extents
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        return self.position[:2] + local @ _rot(self.yaw).T


def _min_jerk(s: float) -> tuple[float, float, float]:
    """Quintic 10s^3 - 15s^4 + 6s^5 and its first two derivatives in s."""
    s2 = s * s
    return (
        s2 * s * (10.0 - 15.0 * s + 6.0 * s2),
        30.0 * s2 * (1.0 - s) ** 2,
        60.0 * s * (1.0 - s) * (1.0 - 2.0 * s),
    )


def _bump(s: float) -> tuple[float, float, float]:
    """64 s^3 (1-s)^3 (peak 1 at s = 1/2, zero value/slope/curvature at 0 and 1) and derivatives."""
    u = s * (1.0 - s)
    du = 1.0 - 2.0 * s
    return (
        64.0 * u**3,
        192.0 * u * u * du,
        192.0 * (2.0 * u * du * du - 2.0 * u * u),
    )


class ContactPlan:
    """The footsteps of a walk and the swing trajectories between them.

    footsteps: all footsteps (including the two initial stance footsteps,
    t_start = 0) sorted by t_start then foot; duration [s]: end of the final
    stand.  ``anchors``: swings retimed while in progress (`retime_walk`),
    landing footstep index -> (t_r [s], s_r): from t_r on that swing's phase
    runs linearly from s_r to 1 at its (new) touchdown, so the swing foot's
    path stays continuous.
    """

    def __init__(self, footsteps: tuple[Footstep, ...], duration: float, n_feet: int | None = None,
                 anchors: dict[int, tuple[float, float]] | None = None):
        self.footsteps: tuple[Footstep, ...] = tuple(footsteps)
        self.duration: float = float(duration)
        self.anchors: dict[int, tuple[float, float]] = dict(anchors or {})
        self.n_feet: int = int(n_feet) if n_feet is not None else 1 + max(f.foot for f in self.footsteps)
        self._per_foot: tuple[list[Footstep], ...] = tuple(
            [f for f in self.footsteps if f.foot == foot] for foot in range(self.n_feet)
        )
        if any(not fs for fs in self._per_foot):
            raise ConfigError("plan", "every foot needs an initial footstep")
        self._starts = tuple([f.t_start for f in fs] for fs in self._per_foot)
        # per foot: (t_start (n,), yaw (n,), t_end (n,)) arrays for the vectorised lookups
        self._arrays = tuple(
            (np.array(st, float), np.array([f.yaw for f in fs], float), np.array([f.t_end for f in fs], float))
            for st, fs in zip(self._starts, self._per_foot)
        )
        # per foot: its yaw if every footstep of that foot has the same one (a straight walk), else None
        self._yaw_constant = tuple(float(a[1][0]) if np.all(a[1] == a[1][0]) else None for a in self._arrays)
        # per foot: (t_r (n,), s_r (n,)) of each footstep's landing swing (t_r = inf: not retimed)
        self._anchor_arrays = tuple(
            (np.array([self.anchors.get(f.index, (math.inf, 0.0))[0] for f in fs], float),
             np.array([self.anchors.get(f.index, (math.inf, 0.0))[1] for f in fs], float))
            for fs in self._per_foot
        )

    def _check_foot(self, foot: int) -> int:
        if isinstance(foot, bool) or not isinstance(foot, (int, np.integer)) or not 0 <= foot < self.n_feet:
            raise ConfigError("foot", f"got {foot!r}; expected 0..{self.n_feet - 1} (biped: 0 left, 1 right)")
        return int(foot)

    def footsteps_of(self, foot: int) -> list[Footstep]:
        """The footsteps of ``foot`` (0 = left, 1 = right) in time order."""
        return list(self._per_foot[self._check_foot(foot)])

    def _last_started(self, foot: int, t: float) -> int:
        """Index (in the foot's list) of the last footstep with t_start <= t (0 before t = 0)."""
        return max(bisect.bisect_right(self._starts[foot], t) - 1, 0)

    def contact(self, foot: int, t: float) -> Footstep | None:
        """Footstep of ``foot`` in contact at time t [s] (None while it swings).

        Before t = 0 the initial stance is returned.
        """
        foot = self._check_foot(foot)
        fs = self._per_foot[foot][self._last_started(foot, t)]
        if t < fs.t_end or t < 0.0:
            return fs
        return None

    def contacts_at(self, foot: int, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised `contact` of ``foot`` at ``times`` [s]: (index into `footsteps_of(foot)` (n,) int,
        in contact (n,) bool); the index is the last footstep started (0 before t = 0)."""
        foot = self._check_foot(foot)
        starts, _, ends = self._arrays[foot]
        tt = np.asarray(times, dtype=float)
        i = np.maximum(np.searchsorted(starts, tt, side="right") - 1, 0)
        return i, (tt < ends[i]) | (tt < 0.0)

    def stance(self, t: float) -> tuple[Footstep | None, ...]:
        """Per foot (biped: left, right): the footstep in contact at time t [s], None while that foot swings.

        Contact holds on [t_start, t_end).
        """
        return tuple(self.contact(foot, t) for foot in range(self.n_feet))

    def next_footstep(self, foot: int, t: float) -> Footstep | None:
        """First footstep of ``foot`` with t_start > t [s] (None if there is none)."""
        foot = self._check_foot(foot)
        i = bisect.bisect_right(self._starts[foot], t)
        fs = self._per_foot[foot]
        return fs[i] if i < len(fs) else None

    def stepping_interval(self) -> tuple[float, float]:
        """(first lift-off, last touchdown) [s]: the part of the walk where feet move ((0, 0) for a stand)."""
        lifts = [f.t_end for f in self.footsteps if np.isfinite(f.t_end) and f.t_end < self.duration]
        lands = [f.t_start for f in self.footsteps if f.t_start > 0.0]
        if not lifts or not lands:
            return 0.0, 0.0
        return float(min(lifts)), float(max(lands))

    def footsteps_between(self, t0: float, t1: float) -> list[Footstep]:
        """Footsteps whose t_start lies in (t0, t1] [s], in index order."""
        return [f for f in self.footsteps if t0 < f.t_start <= t1]

    def _phase(self, prev: Footstep, nxt: Footstep, t: float) -> tuple[float, float]:
        """(s in [0, 1], span [s]) of the swing from ``prev`` to ``nxt`` at time t: s = (t - lift-off) / span,
        or after a retime at t_r (``anchors``) s = s_r + (t - t_r) / span with span = (touchdown - t_r) / (1 - s_r)."""
        anchor = self.anchors.get(nxt.index)
        if anchor is None or t < anchor[0]:
            if anchor is None:
                span = nxt.t_start - prev.t_end
            else:  # before the retime: the swing's old duration
                span = (anchor[0] - prev.t_end) / anchor[1] if anchor[1] > 0 else nxt.t_start - prev.t_end
            return min(max((t - prev.t_end) / span, 0.0), 1.0), span
        t_r, s_r = anchor
        span = (nxt.t_start - t_r) / (1.0 - s_r)
        return min(max(s_r + (t - t_r) / span, 0.0), 1.0), span

    def _swing(self, foot: int, t: float) -> tuple[Footstep, Footstep] | None:
        """(lift-off footstep, landing footstep) of ``foot``'s swing at time t [s]; None in contact."""
        foot = self._check_foot(foot)
        fs = self._per_foot[foot]
        i = self._last_started(foot, t)
        prev = fs[i]
        if t < prev.t_end or t < 0.0 or i + 1 >= len(fs):
            return None
        return prev, fs[i + 1]

    def swing_phase(self, foot: int, t: float) -> tuple[float, float] | None:
        """(phase s in [0, 1], span [s], so ds/dt = 1 / span) of ``foot``'s swing at time t; None in contact."""
        swing = self._swing(foot, t)
        return None if swing is None else self._phase(*swing, t)

    def swing_trajectory(
        self, foot: int, t: float, height: float = 0.05
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
        """Sole-centre (position (3,) [m], velocity (3,) [m/s], acceleration (3,) [m/s^2], yaw [rad]), world.

        Valid while ``foot`` swings at time t [s], from its lift-off footstep to
        the next one: minimum-jerk (quintic) in x, y and yaw with zero end
        velocities and accelerations; z = height * 64 s^3 (1-s)^3 with s the
        swing phase in [0, 1] (peak ``height`` [m] mid-swing, zero velocity and
        acceleration at both ends).  None if the foot is in contact at t.
        """
        swing = self._swing(foot, t)
        if swing is None:
            return None
        prev, nxt = swing
        s, span = self._phase(prev, nxt, t)  # span [s]: the swing's duration (1 / phase rate)
        m, dm, ddm = _min_jerk(s)
        b, db, ddb = _bump(s)
        dxy = nxt.position[:2] - prev.position[:2]
        pos = np.empty(3)
        vel = np.empty(3)
        acc = np.empty(3)
        pos[:2] = prev.position[:2] + m * dxy
        vel[:2] = dm / span * dxy
        acc[:2] = ddm / span**2 * dxy
        pos[2] = height * b
        vel[2] = height * db / span
        acc[2] = height * ddb / span**2
        yaw = prev.yaw + m * (nxt.yaw - prev.yaw)
        return pos, vel, acc, yaw

    def _foot_yaw_at(self, foot: int, t: float) -> float:
        """`foot_yaw` of a checked ``foot`` at one time t [s]: plain floats."""
        constant = self._yaw_constant[foot]
        if constant is not None:  # every footstep of the foot has this yaw: so has every swing
            return constant
        fs = self._per_foot[foot]
        i = self._last_started(foot, t)
        prev = fs[i]
        if t < prev.t_end or i + 1 >= len(fs):
            return float(prev.yaw)
        nxt = fs[i + 1]
        s = self._phase(prev, nxt, t)[0]
        return float(prev.yaw + s**3 * (10.0 - 15.0 * s + 6.0 * s * s) * (nxt.yaw - prev.yaw))

    def foot_yaw(self, foot: int, t: np.ndarray | float) -> np.ndarray | float:
        """Yaw [rad] of ``foot`` at times t [s]: stance yaw, or the minimum-jerk swing yaw."""
        foot = self._check_foot(foot)
        if np.ndim(t) == 0:  # scalar: no arrays
            return self._foot_yaw_at(foot, float(t))
        fs = self._per_foot[foot]
        constant = self._yaw_constant[foot]
        if constant is not None:  # every footstep of the foot has this yaw: so has every swing
            return np.full(np.shape(t), constant)
        tt = np.asarray(t, dtype=float).reshape(-1)
        starts, yaws, ends = self._arrays[foot]
        i = np.clip(np.searchsorted(starts, tt, side="right") - 1, 0, len(fs) - 1)
        out = yaws[i].copy()
        swing = (tt >= ends[i]) & (i + 1 < len(fs))
        if np.any(swing):
            j = i[swing]
            span = starts[j + 1] - ends[j]
            s = np.clip((tt[swing] - ends[j]) / span, 0.0, 1.0)
            if self.anchors:  # retimed swings (`_phase`)
                t_r, s_r = self._anchor_arrays[foot][0][j + 1], self._anchor_arrays[foot][1][j + 1]
                tsw = tt[swing]
                before = np.isfinite(t_r) & (tsw < t_r) & (s_r > 0)
                after = np.isfinite(t_r) & (tsw >= t_r)
                with np.errstate(divide="ignore", invalid="ignore"):
                    s = np.where(before, np.clip((tsw - ends[j]) * s_r / (t_r - ends[j]), 0.0, 1.0), s)
                    s = np.where(after, np.clip(s_r + (tsw - t_r) * (1.0 - s_r) / (starts[j + 1] - t_r), 0.0, 1.0), s)
            m = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
            out[swing] = yaws[j] + m * (yaws[j + 1] - yaws[j])
        return out.reshape(np.shape(t))


# --------------------------------------------------------------------------
# CoM reference
# --------------------------------------------------------------------------


class ComReference:
    """LIPM CoM reference sampled every ``dt`` [s] (world frame, constant height).

    times (K,) [s]; position, velocity, acceleration (K, 3) [m, m/s, m/s^2];
    the planned ZMP reference is the piecewise-linear curve through
    (zmp_knot_times [s], zmp_knots (., 2) [m]).
    """

    def __init__(
        self,
        times: np.ndarray,
        position: np.ndarray,
        velocity: np.ndarray,
        acceleration: np.ndarray,
        zmp_knot_times: np.ndarray,
        zmp_knots: np.ndarray,
        com_height: float,
        plan: ContactPlan,
    ):
        self.times = np.asarray(times, dtype=float)
        self.position = np.asarray(position, dtype=float)
        self.velocity = np.asarray(velocity, dtype=float)
        self.acceleration = np.asarray(acceleration, dtype=float)
        self.zmp_knot_times = np.asarray(zmp_knot_times, dtype=float)
        self.zmp_knots = np.asarray(zmp_knots, dtype=float)
        self.com_height = float(com_height)
        self._plan = plan
        self._pva = np.hstack([self.position, self.velocity, self.acceleration])  # (K, 9): one gather per `sample`
        for a in (self.times, self.position, self.velocity, self.acceleration, self._pva):
            a.setflags(write=False)

    @property
    def dt(self) -> float:
        """Sampling period [s]."""
        return float(self.times[1] - self.times[0]) if len(self.times) > 1 else 0.0

    @property
    def t_end(self) -> float:
        """Time of the last sample [s] (>= plan duration)."""
        return float(self.times[-1])

    def sample(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CoM position [m], velocity [m/s], acceleration [m/s^2] at times t [s], world.

        Shapes (n, 3) for an array t, (3,) for a scalar.  Linear interpolation
        between samples; before 0 the first sample is held, after the last
        sample its position is held with zero velocity and acceleration.
        """
        ts = self.times
        if np.ndim(t) == 0 and len(ts) > 1:  # scalar: the same arithmetic without index arrays
            tf = float(t)
            u = min(max((tf - ts[0]) / (ts[1] - ts[0]), 0.0), len(ts) - 1.0)
            i = min(int(u), len(ts) - 2)
            w = u - i
            row = (1.0 - w) * self._pva[i] + w * self._pva[i + 1]
            if tf > ts[-1]:
                row[3:] = 0.0
            return row[0:3], row[3:6], row[6:9]
        scalar = np.ndim(t) == 0
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        if len(ts) == 1:
            idx = np.zeros(tt.shape, dtype=int)
            w = np.zeros(tt.shape)
        else:
            u = np.clip((tt - ts[0]) / (ts[1] - ts[0]), 0.0, len(ts) - 1.0)
            idx = np.minimum(u.astype(int), len(ts) - 2)  # u >= 0: truncation is the floor
            w = u - idx
        j = np.minimum(idx + 1, len(ts) - 1)
        w = w[:, None]
        pva = self._pva
        out = (1.0 - w) * pva[idx] + w * pva[j]  # (n, 9): position, velocity, acceleration
        after = tt > ts[-1]
        if after.any():
            out[after, 3:] = 0.0
        if scalar:
            out = out[0]
        return out[..., 0:3], out[..., 3:6], out[..., 6:9]

    def zmp(self, t: np.ndarray | float) -> np.ndarray:
        """Planned ZMP/CoP reference [m] (world xy) at times t [s]: (n, 2) or (2,)."""
        tt = np.asarray(t, dtype=float)
        out = np.stack(
            [np.interp(tt, self.zmp_knot_times, self.zmp_knots[:, k]) for k in (0, 1)],
            axis=-1,
        )
        return out

    def lipm_zmp(self, t: np.ndarray | float) -> np.ndarray:
        """ZMP of the CoM reference itself, c_xy - c_ddot_xy * com_height / g [m]: (n, 2) or (2,)."""
        c, _, a = self.sample(t)
        return c[..., :2] - a[..., :2] * self.com_height / GRAVITY_ACC

    def heading(self, t: np.ndarray | float) -> np.ndarray:
        """Planned base yaw [rad] at times t [s]: mean of the feet's yaws.

        A swinging foot's yaw follows its minimum-jerk swing yaw, so the
        heading is smooth; yaws are not wrapped.
        """
        plan = self._plan
        n = plan.n_feet
        if isinstance(t, float):  # one time (the plants' per-step calls): plain floats, the same sum
            total = 0.0
            for foot in range(n):
                total += plan._foot_yaw_at(foot, t)
            return total / n
        return sum(np.asarray(plan.foot_yaw(foot, t)) for foot in range(n)) / n


# --------------------------------------------------------------------------
# preview control
# --------------------------------------------------------------------------


@lru_cache(maxsize=32)
def _preview_gains(
    dt: float, com_height: float, n_preview: int, q: float, r: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cart-table model (A, B, C) and preview-control gains (K, f).

    State x = (c, c_dot, c_ddot) along one axis, input the jerk [m/s^3],
    output the ZMP p = c - com_height / g c_ddot.  Minimises
    sum q (p_k - p_ref_k)^2 + r u_k^2; the optimal law is
    u_k = -K x_k + sum_{i=1..N} f_i p_ref_{k+i} (Kajita et al., 2003; the
    feedforward form of Kajita's "Introduction to Humanoid Robotics", ch. 4).
    """
    A = np.array([[1.0, dt, dt * dt / 2.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    B = np.array([[dt**3 / 6.0], [dt * dt / 2.0], [dt]])
    C = np.array([[1.0, 0.0, -com_height / GRAVITY_ACC]])
    P = solve_discrete_are(A, B, q * C.T @ C, np.array([[r]]))
    denom = float(r + (B.T @ P @ B)[0, 0])
    K = (B.T @ P @ A) / denom  # (1, 3)
    Acl_T = (A - B @ K).T
    f = np.empty(n_preview)
    X = q * C.T  # (3, 1): ((A - B K)^T)^(i-1) C^T q
    for i in range(n_preview):
        f[i] = (B.T @ X)[0, 0] / denom
        X = Acl_T @ X
    # Tail: the gains beyond the window, applied to the last previewed value
    # (the optimal law for a reference that stays constant after the window).
    # Without it the truncated sum of f misses K[0] by ~1 % and the CoM would
    # settle off the final ZMP.
    tail = (B.T @ np.linalg.solve(np.eye(3) - Acl_T, X))[0, 0] / denom
    f[-1] += tail
    for a in (A, B, C, K, f):
        a.setflags(write=False)
    return A, B, C, K, f


def _preview_control(
    zmp_ref: np.ndarray,
    x0: np.ndarray,
    n_samples: int,
    dt: float,
    com_height: float,
    preview_s: float,
    q: float,
    r: float,
) -> np.ndarray:
    """Run the preview controller offline on both axes.

    zmp_ref (n_samples + N, 2) [m] padded reference; x0 (3, 2) initial
    (c, c_dot, c_ddot) per axis.  Returns the states, shape (n_samples, 3, 2).
    """
    n_prev = int(math.ceil(preview_s / dt - 1e-9))
    A, B, _, K, f = _preview_gains(dt, com_height, n_prev, q, r)
    # feed-forward term for each k: sum_i f_i p_ref[k + i], i = 1..N
    windows = np.lib.stride_tricks.sliding_window_view(zmp_ref[1:], n_prev, axis=0)
    ff = windows[:n_samples] @ f  # (n_samples, 2)
    Acl = A - B @ K
    states = np.empty((n_samples, 3, 2))
    x = np.array(x0, dtype=float)
    b = B[:, 0]
    for k in range(n_samples):
        states[k] = x
        x = Acl @ x + np.outer(b, ff[k])
    return states


# --------------------------------------------------------------------------
# plan_walk
# --------------------------------------------------------------------------


def validate_two_foot_command(cmd: WalkCommand) -> None:
    """`WalkCommand.validate`, and refuse a quadruped gait: the two-foot planners alternate the feet."""
    cmd.validate()
    if cmd.gait != WalkCommand.gait:
        raise ConfigError("walk.gait", f"a two-foot robot walks (its feet alternate); got {cmd.gait!r}: the gaits "
                          f"{', '.join(QUADRUPED_GAITS)} are for quadrupeds, leave walk.gait at {WalkCommand.gait!r}")


def plan_walk(
    cmd: WalkCommand,
    feet: FeetGeometry,
    start_xy: tuple[float, float] | np.ndarray = (0.0, 0.0),
    start_yaw: float = 0.0,
    dt: float = 0.005,
    preview_s: float = PREVIEW_S,
) -> tuple[ContactPlan, ComReference]:
    """Footsteps and LIPM CoM reference for ``cmd``.

    start_xy [m]: world xy of the initial feet midpoint; start_yaw [rad]:
    initial heading (the left foot at +foot_spacing/2 on its left); dt [s]:
    CoM sampling period (0 < dt <= min(0.05, double_support_s)); preview_s
    [s]: preview window (>= 1.6).  See the module docstring for the footstep
    and ZMP-reference schemes.  The CoM samples cover [0, duration +
    preview_s] so that the CoM has settled at the last sample.
    """
    if not isinstance(cmd, WalkCommand):
        raise ConfigError("walk", f"got {type(cmd).__name__}; expected a WalkCommand")
    if not isinstance(feet, FeetGeometry):
        raise ConfigError("feet", f"got {type(feet).__name__}; expected a FeetGeometry")
    validate_two_foot_command(cmd)
    feet.validate()
    start = _vec2("plan.start_xy", start_xy)
    yaw0 = _real("plan.start_yaw", start_yaw)
    dt = _positive("plan.dt", dt)
    if dt > MAX_DT:
        raise ConfigError("plan.dt", f"got {dt!r}; expected 0 < dt <= {MAX_DT!r} s")
    if dt > float(cmd.double_support_s):
        raise ConfigError("walk.double_support_s", f"must be at least the plan's sampling step {dt!r} s, got {cmd.double_support_s!r}")
    preview_s = _real("plan.preview_s", preview_s)
    if preview_s < PREVIEW_S:
        raise ConfigError("plan.preview_s", f"got {preview_s!r}; expected >= {PREVIEW_S} s")

    footsteps, duration, zmp_t, zmp_xy = _footsteps_and_zmp(cmd, feet, start, yaw0)
    plan = ContactPlan(footsteps, duration)

    # ---- CoM by preview control ------------------------------------------
    t_last = duration + preview_s
    n_samples = int(math.ceil(t_last / dt - 1e-9)) + 1
    times = np.arange(n_samples) * dt
    n_prev = int(math.ceil(preview_s / dt - 1e-9))
    t_ref = np.arange(n_samples + n_prev) * dt  # padded: np.interp holds the last knot
    ref = np.stack([np.interp(t_ref, zmp_t, zmp_xy[:, k]) for k in (0, 1)], axis=-1)
    c0 = start + _rot(yaw0) @ np.asarray(feet.com_offset, dtype=float)
    # Work relative to c0 (exactly at rest for a pure stand, better conditioned).
    states = _preview_control(
        ref - c0, np.zeros((3, 2)), n_samples, dt, float(feet.com_height), preview_s,
        Q_ZMP, R_JERK,
    )
    states[:, 0, :] += c0
    pos = np.empty((n_samples, 3))
    vel = np.zeros((n_samples, 3))
    acc = np.zeros((n_samples, 3))
    pos[:, :2] = states[:, 0, :]
    pos[:, 2] = feet.com_height
    vel[:, :2] = states[:, 1, :]
    acc[:, :2] = states[:, 2, :]
    com = ComReference(times, pos, vel, acc, zmp_t, zmp_xy, feet.com_height, plan)
    return plan, com


def _kept_placements(kept: list[Footstep], footholds: Mapping[int, tuple[np.ndarray, float]] | None) -> list:
    """(foot, centre xy [m], yaw [rad], t_start [s] as a Fraction) of the footsteps a replan keeps, at
    the footholds where they touched down when known (``footholds``: index -> (centre, yaw)), else as planned."""
    footholds = {} if footholds is None else footholds

    def where(f: Footstep) -> tuple[np.ndarray, float]:
        if f.index in footholds:
            centre, yaw = footholds[f.index]
            return np.asarray(centre, float)[:2].copy(), float(yaw)
        return np.asarray(f.position[:2], float), float(f.yaw)

    return [(f.foot, *where(f), Fraction(f.t_start).limit_denominator(10**6)) for f in kept]


def replan_walk(
    plan: ContactPlan,
    reference: ComReference,
    t: float,
    cmd: WalkCommand,
    feet: FeetGeometry,
    com_state: tuple[np.ndarray, np.ndarray] | None = None,
    step_offset: np.ndarray | None = None,
    first_foot: int | None = None,
    preview_s: float = PREVIEW_S,
    footholds: Mapping[int, tuple[np.ndarray, float]] | None = None,
) -> tuple[ContactPlan, ComReference]:
    """Continue a walk from time t [s] with a new command (online replanning).

    What has started by t stays: footsteps in contact or landed, and a swing in
    progress (it lands where and when it was planned); their indices are kept,
    so the new plan's footsteps begin with the old ones.  Then ``cmd.n_steps``
    new steps follow the command from the current feet (the virtual body pose
    starts at the most recent footstep's, as if it had been placed by this
    command: a constant command replans to the same footsteps), the first lift-off
    ``double_support_s`` after the swing in progress lands, or
    ``cmd.initial_stand_s`` after t if both feet are down (time to move the
    ZMP onto the stance foot).  ``first_foot`` (0 left, 1 right) picks the
    first swing foot when both are down (default: the one that moved least
    recently).  ``step_offset`` [m] (world xy) shifts the new footsteps (a
    recovery step towards the capture point).  The ZMP reference follows
    the module's scheme from t on; the CoM reference is re-run by preview
    control from the old reference's state at t, or from ``com_state`` =
    (position, velocity) [m, m/s] world (the measured CoM), and is unchanged
    before t.  The final stand lasts ``cmd.final_stand_s``.  ``footholds`` maps a kept footstep's index
    to where it actually touched down (centre [m] world, yaw [rad]; `acmpc.controller.Footholds`):
    the new steps and the ZMP reference start from there, not from its plan (a footstep the MPC
    moved far to catch a push re-anchors the rest of the walk); the kept footsteps keep their plan.
    """
    validate_two_foot_command(cmd)
    feet.validate()
    eps = 1e-9
    kept = [f for f in plan.footsteps if f.t_start <= t + eps]
    for foot in (LEFT, RIGHT):  # a swing in progress is committed
        if plan.contact(foot, t + eps) is None:
            nxt = plan.next_footstep(foot, t + eps)
            if nxt is not None:
                kept.append(nxt)
    kept.sort(key=lambda f: f.index)
    if [f.index for f in kept] != list(range(len(kept))):  # pragma: no cover - footsteps are sorted by start time
        raise RuntimeError("the footsteps started by t are not a prefix of the plan")
    latest = {foot: max((f for f in kept if f.foot == foot), key=lambda f: f.t_start) for foot in (LEFT, RIGHT)}
    ds = Fraction(cmd.double_support_s)
    tq = Fraction(t).limit_denominator(10**6)
    swinging = [foot for foot in (LEFT, RIGHT) if latest[foot].t_start > t + eps]
    if swinging:
        t_land = Fraction(latest[swinging[0]].t_start).limit_denominator(10**6)
        first_lift = t_land + ds
        swing = 1 - swinging[0]
    else:
        t_land = None
        first_lift = tq + Fraction(cmd.initial_stand_s)
        swing = first_foot if first_foot in (LEFT, RIGHT) else min((LEFT, RIGHT), key=lambda f: (latest[f].t_start, f))
    # the virtual body pose of the most recent footstep (the one it was placed from: the module's scheme)
    placed = _kept_placements(kept, footholds)
    last = max(latest.values(), key=lambda f: (f.t_start, f.index))
    half = feet.foot_spacing / 2.0
    _, last_xy, body_yaw, _ = placed[last.index]
    body = last_xy - _rot(body_yaw) @ np.array([0.0, half if last.foot == LEFT else -half])
    n_old = len(placed)
    lift_offs = _advance_steps(cmd, feet, body, body_yaw, swing, placed, first_lift, step_offset)

    # contact ends: a kept footstep keeps its own, except the latest of each foot, which ends at that foot's next lift-off
    ends: list[float] = [f.t_end for f in kept] + [math.inf] * (len(placed) - n_old)
    for foot in (LEFT, RIGHT):
        ends[latest[foot].index] = math.inf
    last_of_foot = {foot: latest[foot].index for foot in (LEFT, RIGHT)}
    for j, lift in zip(range(n_old, len(placed)), lift_offs):
        foot = placed[j][0]
        ends[last_of_foot[foot]] = float(lift)
        last_of_foot[foot] = j
    footsteps = tuple(
        (kept[j] if ends[j] == kept[j].t_end else dataclasses.replace(kept[j], t_end=ends[j])) if j < n_old else
        Footstep(foot=f, position=_frozen3(xy), yaw=float(yaw), t_start=float(ts), t_end=ends[j], index=j)
        for j, (f, xy, yaw, ts) in enumerate(placed)
    )
    n_new = len(placed) - n_old
    if n_new:
        t_last_touch = placed[-1][3]
    else:
        t_last_touch = t_land if t_land is not None else tq
    duration = t_last_touch + Fraction(cmd.final_stand_s)
    new_plan = ContactPlan(footsteps, float(duration), anchors={k: a for k, a in plan.anchors.items() if k < n_old})

    # ZMP knots from t
    def centre(fs_entry) -> np.ndarray:
        return np.asarray(fs_entry[1], float)

    p_now = np.asarray(reference.zmp(t), float)
    knots: list[tuple[Fraction, np.ndarray]] = []
    if swinging:
        stance = placed[latest[1 - swinging[0]].index]
        knots.append((tq, centre(stance)))
        landed = placed[latest[swinging[0]].index]
        knots.append((t_land, centre(stance)))
        if n_new:
            knots.append((t_land + ds, centre(landed)))
        stance = landed
    else:
        stance = placed[latest[1 - swing].index]
        knots.append((tq, p_now))
        if n_new:
            shift = min(ds, first_lift - tq)
            if first_lift - shift > tq:
                knots.append((first_lift - shift, p_now))
            knots.append((first_lift, centre(stance)))
    for j in range(n_old, len(placed)):
        landed = placed[j]
        knots.append((landed[3], centre(stance)))
        if j < len(placed) - 1:
            knots.append((landed[3] + ds, centre(landed)))
            stance = landed
    mid = 0.5 * (centre(placed[last_of_foot[LEFT]]) + centre(placed[last_of_foot[RIGHT]]))
    knots.append((t_last_touch + ds, mid))
    new_t = np.array([float(k[0]) for k in knots])
    new_xy = np.array([k[1] for k in knots], dtype=float)
    return new_plan, _continue_reference(reference, t, new_t, new_xy, float(duration), float(feet.com_height), new_plan,
                                         com_state, preview_s)


def _continue_reference(
    reference: ComReference, t: float, new_t: np.ndarray, new_xy: np.ndarray, duration: float, com_height: float,
    plan: ContactPlan, com_state: tuple[np.ndarray, np.ndarray] | None, preview_s: float,
) -> ComReference:
    """The CoM reference of a changed walk: ``reference``'s samples before t [s], then preview control (same
    grid) from its state at t (or ``com_state`` = (position, velocity) [m, m/s] world) on the ZMP knots
    (new_t [s], new_xy (., 2) [m]) that replace the old ones from new_t[0] on; samples to duration + preview_s."""
    dt = reference.dt
    k0 = int(math.ceil((t - reference.times[0]) / dt - 1e-9))
    t0 = reference.times[0] + k0 * dt
    if com_state is None:
        c, v, a = reference.sample(t0)
        x0 = np.stack([c[:2], v[:2], a[:2]])
    else:
        x0 = np.stack([np.asarray(com_state[0], float)[:2], np.asarray(com_state[1], float)[:2], np.zeros(2)])
    t_last = duration + preview_s
    n_samples = max(int(math.ceil((t_last - t0) / dt - 1e-9)) + 1, 2)
    n_prev = int(math.ceil(preview_s / dt - 1e-9))
    t_ref = t0 + np.arange(n_samples + n_prev) * dt
    ref = np.stack([np.interp(t_ref, new_t, new_xy[:, i]) for i in (0, 1)], axis=-1)
    origin = x0[0].copy()
    x0[0] -= origin
    states = _preview_control(ref - origin, x0, n_samples, dt, com_height, preview_s, Q_ZMP, R_JERK)
    states[:, 0, :] += origin
    # the samples before t0, on the same uniform grid (`ComReference.sample` indexes it by (t - t_0) / dt): a
    # replan after the old reference ended (a stop, then a wait longer than its preview) holds its last
    # position with zero velocity and acceleration up to t0, as `sample` reads it past its end
    n_old = len(reference.times)
    keep = min(k0, n_old)
    hold = k0 - keep
    times = np.concatenate([reference.times[:keep], reference.times[0] + (keep + np.arange(hold)) * dt, t0 + np.arange(n_samples) * dt])
    pos = np.concatenate([reference.position[:keep], np.repeat(reference.position[n_old - 1 : n_old], hold, axis=0),
                          np.column_stack([states[:, 0, :], np.full(n_samples, com_height)])])
    vel = np.concatenate([reference.velocity[:keep], np.zeros((hold, 3)), np.column_stack([states[:, 1, :], np.zeros(n_samples)])])
    acc = np.concatenate([reference.acceleration[:keep], np.zeros((hold, 3)), np.column_stack([states[:, 2, :], np.zeros(n_samples)])])
    before = reference.zmp_knot_times < new_t[0] - 1e-12
    zmp_t = np.concatenate([reference.zmp_knot_times[before], new_t])
    zmp_xy = np.concatenate([reference.zmp_knots[before], new_xy])
    return ComReference(times, pos, vel, acc, zmp_t, zmp_xy, com_height, plan)


def retime_walk(
    plan: ContactPlan,
    reference: ComReference,
    t: float,
    moves: list[tuple[float, float]],
    preview_s: float = PREVIEW_S,
) -> tuple[ContactPlan, ComReference]:
    """Step-timing adaptation at time t [s]: the plan's contact events (lift-offs, touchdowns) at the times
    ``moves[i][0]`` [s] move to ``moves[i][1]`` [s] (both increasing, all later than t); every later event moves
    with the last one, so the rest of the walk keeps its timing.  Footstep positions and yaws do not change.

    A swing in progress whose touchdown moves keeps a continuous path (`ContactPlan.anchors`).  The ZMP knots
    after t move with the events (the piecewise-linear time warp through (t, t) and ``moves``), and the CoM
    reference is re-run by preview control from the old reference's state at t (`replan_walk`'s scheme), so
    the reference stays continuous."""
    eps = 1e-9
    if not moves:
        raise ConfigError("moves", "expected at least one (old, new) event time")
    old_t = np.array([t] + [float(m[0]) for m in moves])
    new_ev = np.array([t] + [float(m[1]) for m in moves])
    if not (np.all(np.isfinite(old_t)) and np.all(np.isfinite(new_ev)) and np.all(np.diff(old_t) > 0) and np.all(np.diff(new_ev) > 0)):
        raise ConfigError("moves", f"event times must be finite, later than t = {t!r} s and increasing, got {moves!r}")
    shift = new_ev[-1] - old_t[-1]

    def warp(tau: float) -> float:
        if not math.isfinite(tau) or tau <= t + eps:
            return tau
        if tau >= old_t[-1]:
            return tau + shift
        return float(np.interp(tau, old_t, new_ev))

    anchors = dict(plan.anchors)
    for foot in range(plan.n_feet):
        if plan.contact(foot, t + eps) is None:  # a swing in progress
            land = plan.next_footstep(foot, t + eps)
            if land is not None and warp(land.t_start) != land.t_start:
                # the phase where the swing was tested: a lift-off within eps after t is in contact at t itself
                phase = plan.swing_phase(foot, t + eps)
                anchors[land.index] = (float(t), 0.0 if phase is None else float(phase[0]))
    footsteps = tuple(
        f if f.t_start <= t + eps and not (math.isfinite(f.t_end) and f.t_end > t + eps) else
        Footstep(foot=f.foot, position=f.position, yaw=f.yaw, t_start=warp(f.t_start), t_end=warp(f.t_end), index=f.index)
        for f in plan.footsteps
    )
    new_plan = ContactPlan(footsteps, warp(plan.duration), plan.n_feet, anchors)
    later = reference.zmp_knot_times > t + eps
    new_t = np.concatenate([[t], [warp(float(k)) for k in reference.zmp_knot_times[later]]])
    new_xy = np.concatenate([reference.zmp(t)[None, :], reference.zmp_knots[later]])
    return new_plan, _continue_reference(reference, t, new_t, new_xy, new_plan.duration, reference.com_height, new_plan,
                                         None, preview_s)


def _timing_plan(cmd: WalkCommand) -> ContactPlan:
    """The footsteps of ``cmd`` for a generic robot: their timing and yaws do not depend on the geometry."""
    cmd.validate()
    feet = FeetGeometry(foot_spacing=0.2, sole_half_extents=(0.1, 0.05), com_height=1.0)
    footsteps, duration, _, _ = _footsteps_and_zmp(cmd, feet, np.zeros(2), 0.0)
    return ContactPlan(footsteps, duration)


def stepping_interval(cmd: WalkCommand) -> tuple[float, float]:
    """(first lift-off, last touchdown) [s] of the walk ``cmd`` plans (timing only: no robot needed)."""
    return _timing_plan(cmd).stepping_interval()


def planned_heading(cmd: WalkCommand, t: float) -> float:
    """The planned heading [rad] of the walk ``cmd`` at time t [s] (mean of the feet's yaws; no robot needed)."""
    plan = _timing_plan(cmd)
    return 0.5 * float(plan.foot_yaw(LEFT, t) + plan.foot_yaw(RIGHT, t))


def _footsteps_and_zmp(
    cmd: WalkCommand, feet: FeetGeometry, start: np.ndarray, yaw0: float
) -> tuple[tuple[Footstep, ...], float, np.ndarray, np.ndarray]:
    """Footsteps, duration [s] and the ZMP reference knots (times [s], xy [m])."""
    n = int(cmd.n_steps)
    ss = Fraction(cmd.single_support_s)
    ds = Fraction(cmd.double_support_s)
    t_init = Fraction(cmd.initial_stand_s)
    period = ss + ds
    half = feet.foot_spacing / 2.0

    # ---- footstep poses ----------------------------------------------------
    # (foot, xy, yaw, t_start) of each placed footstep, initial stance first
    placed: list[tuple[int, np.ndarray, float, Fraction]] = [
        (LEFT, start + _rot(yaw0) @ np.array([0.0, half]), yaw0, Fraction(0)),
        (RIGHT, start + _rot(yaw0) @ np.array([0.0, -half]), yaw0, Fraction(0)),
    ]
    swing = LEFT if cmd.first_foot == "left" else RIGHT
    lift_offs = _advance_steps(cmd, feet, start.copy(), yaw0, swing, placed, t_init)

    if n > 0:
        t_last_touch = t_init + (n - 1) * period + ss
        duration = t_last_touch + Fraction(cmd.final_stand_s)
    else:
        t_last_touch = None
        duration = t_init + Fraction(cmd.final_stand_s)

    # lift-off of each placed footstep: the lift-off of the next one of that foot
    ends: list[Fraction | None] = [None] * len(placed)
    last_of_foot = {LEFT: 0, RIGHT: 1}
    lift_iter = iter(lift_offs)
    for j in range(2, len(placed)):
        foot = placed[j][0]
        ends[last_of_foot[foot]] = next(lift_iter)
        last_of_foot[foot] = j
    footsteps = tuple(
        Footstep(
            foot=f,
            position=_frozen3(xy),
            yaw=float(yaw),
            t_start=float(ts),
            t_end=math.inf if ends[j] is None else float(ends[j]),
            index=j,
        )
        for j, (f, xy, yaw, ts) in enumerate(placed)
    )

    # ---- ZMP reference knots -------------------------------------------------
    c0 = start + _rot(yaw0) @ np.asarray(feet.com_offset, dtype=float)
    knots: list[tuple[Fraction, np.ndarray]] = [(Fraction(0), c0)]
    if n > 0:
        # stance foot during step k = the foot not swinging; its current footstep
        first_swing = placed[2][0]
        stance_fs = placed[1 - first_swing]  # initial stance footstep of the other foot
        shift = min(ds, t_init)
        if t_init - shift > 0:
            knots.append((t_init - shift, c0))
        if t_init > 0:
            knots.append((t_init, stance_fs[1]))
        else:
            knots[0] = (Fraction(0), stance_fs[1])
        for k in range(1, n + 1):
            landed = placed[k + 1]
            t_touch = landed[3]
            knots.append((t_touch, stance_fs[1]))  # end of single support
            if k < n:
                knots.append((t_touch + ds, landed[1]))  # end of double support
                stance_fs = landed
        mid = 0.5 * (footsteps[-1].position[:2] + footsteps[-2].position[:2])
        knots.append((t_last_touch + ds, mid))
    zmp_t = np.array([float(t) for t, _ in knots])
    zmp_xy = np.array([xy for _, xy in knots], dtype=float)
    return footsteps, float(duration), zmp_t, zmp_xy


def _advance_steps(
    cmd: WalkCommand, feet: FeetGeometry, body: np.ndarray, body_yaw: float, swing: int,
    placed: list, t_first_lift: Fraction, offset: np.ndarray | None = None,
) -> list[Fraction]:
    """Append ``cmd.n_steps`` footsteps (foot, xy, yaw, t_start) to ``placed``; return their lift-off times.

    The virtual body pose (``body`` [m] world xy, ``body_yaw`` [rad]) advances by the command at
    every step (module docstring); ``swing`` is the first foot to move, lifting off at
    ``t_first_lift`` [s]; ``offset`` [m] (world xy) shifts every new footstep (a recovery step).
    """
    ss = Fraction(cmd.single_support_s)
    period = ss + Fraction(cmd.double_support_s)
    Tf = float(period)
    half = feet.foot_spacing / 2.0
    side = (half, -half)  # lateral offset of the left / right sole in the body frame
    leading = LEFT if cmd.lateral_speed > 0 else RIGHT
    shift = np.zeros(2) if offset is None else np.asarray(offset, float)
    lift_offs: list[Fraction] = []
    n = int(cmd.n_steps)
    for k in range(1, n + 1):
        t_lift = t_first_lift + (k - 1) * period
        lift_offs.append(t_lift)
        t_touch = t_lift + ss
        if k < n:
            dyaw = cmd.yaw_rate * Tf
            dy = 2.0 * cmd.lateral_speed * Tf if swing == leading else 0.0
            step = np.array([cmd.forward_speed * Tf, dy])
            body = body + _rot(body_yaw + 0.5 * dyaw) @ step
            body_yaw = body_yaw + dyaw
            xy = body + _rot(body_yaw) @ np.array([0.0, side[swing]]) + shift
            yaw = body_yaw
        else:  # last step: next to the stance foot, side by side
            stance = next(p for p in reversed(placed) if p[0] != swing)
            yaw = stance[2]
            xy = stance[1] + _rot(yaw) @ np.array([0.0, side[swing] - side[1 - swing]])
            if k == 1:
                xy = xy + shift
        placed.append((swing, xy, yaw, t_touch))
        swing = 1 - swing
    return lift_offs


def _frozen3(xy: np.ndarray) -> np.ndarray:
    p = np.array([xy[0], xy[1], 0.0])
    p.setflags(write=False)
    return p


# --------------------------------------------------------------------------
# trot (point-foot quadrupeds)
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TrotGeometry:
    """What the trot planner needs of a quadruped: ``feet_offsets`` (4, 2) [m] the nominal feet about
    the CoM (front-left, front-right, rear-left, rear-right; heading frame), ``com_height`` [m]."""

    feet_offsets: np.ndarray
    com_height: float

    def __post_init__(self) -> None:
        off = np.array(self.feet_offsets, dtype=float)
        if off.shape != (4, 2) or not np.all(np.isfinite(off)):
            raise ConfigError("robot.feet", f"expected (4, 2) foot offsets, got shape {off.shape}")
        off.setflags(write=False)
        object.__setattr__(self, "feet_offsets", off)
        object.__setattr__(self, "com_height", _positive("robot.com_height", self.com_height))


def _standing(group: tuple[int, ...]) -> tuple[int, ...]:
    """The feet of a quadruped that stand while ``group`` swings."""
    return tuple(f for f in range(4) if f not in group)


def _trot_steps(
    cmd: WalkCommand, off: np.ndarray, body: np.ndarray, body_yaw: float, first_group: int,
    placed: list, t_first_lift: Fraction,
) -> list[tuple[int, Fraction]]:
    """Append the footsteps (foot, xy, yaw, t_start) of ``cmd.n_steps`` steps of ``cmd.gait`` to ``placed``;
    return (foot, lift-off time [s]) of every new footstep.

    The virtual body pose (``body`` [m] world xy, ``body_yaw`` [rad]) advances by the command per step;
    group ``first_group`` (index into the gait's groups, `QUADRUPED_GAITS`) lifts first, at ``t_first_lift``;
    a group lands at the body pose plus its nominal offsets ``off`` (4, 2) plus half the body's motion
    while it stands ((G - 1) steps of a G-group gait: Raibert), the last G steps (one per group) at the
    nominal offsets about one final body pose (`plan_trot`)."""
    groups = QUADRUPED_GAITS[cmd.gait]
    n_groups = len(groups)
    ss = Fraction(cmd.single_support_s)
    period = ss + Fraction(cmd.double_support_s)
    Tf = float(period)
    n = int(cmd.n_steps)
    lift_offs: list[tuple[int, Fraction]] = []
    for k in range(1, n + 1):
        t_lift = t_first_lift + (k - 1) * period
        t_touch = t_lift + ss
        group = groups[(first_group + k - 1) % n_groups]
        dyaw = cmd.yaw_rate * Tf
        step = np.array([cmd.forward_speed * Tf, cmd.lateral_speed * Tf])
        if k <= n - n_groups + 1:
            body = body + _rot(body_yaw + 0.5 * dyaw) @ step
            body_yaw = body_yaw + dyaw
        # Raibert: ahead by half the motion during the stance; the last G steps (one per group)
        # land at the nominal offsets, so the walk ends in the nominal stance
        ahead = 0.5 * (n_groups - 1) * (_rot(body_yaw) @ step) if k <= n - n_groups else np.zeros(2)
        for f in group:
            placed.append((f, body + _rot(body_yaw) @ off[f] + ahead, body_yaw, t_touch))
            lift_offs.append((f, t_lift))
    return lift_offs


def plan_trot(
    cmd: WalkCommand,
    feet_offsets: np.ndarray,
    com_height: float,
    start_xy: tuple[float, float] | np.ndarray = (0.0, 0.0),
    start_yaw: float = 0.0,
    dt: float = 0.005,
    preview_s: float = PREVIEW_S,
) -> tuple[ContactPlan, ComReference]:
    """Footholds and CoM reference of a quadruped gait (``cmd.gait``, a trot by default) for point feet.

    feet_offsets (4, 2) [m]: the nominal feet (front-left, front-right, rear-left, rear-right)
    about the CoM, heading frame.  Timing as `plan_walk` with ``n_steps`` steps: in each, one
    group of the gait (`QUADRUPED_GAITS`; a trot: one diagonal pair, FL+RR first, then FR+RL;
    a crawl: one foot) swings for ``single_support_s`` while the other feet stand, then all four
    stand for ``double_support_s``.  The virtual body pose advances by the command per step; a
    swinging group lands at the new body pose plus its nominal offsets plus half the commanded
    motion during its stance (Raibert's heuristic: the feet land ahead of the hips by half the
    distance the body covers while they stand; a G-group gait stands G - 1 steps); the last G
    steps bring every foot to its nominal offset about the final body pose.  ZMP reference: the
    centre of the standing feet (a trot's diagonal midpoint, a crawl's support-triangle
    centroid), moving linearly during the four-foot stances; CoM by the same preview control as
    `plan_walk`, at ``com_height``.
    """
    cmd.validate()
    off = np.asarray(feet_offsets, float)
    if off.shape != (4, 2) or not np.all(np.isfinite(off)):
        raise ConfigError("robot.feet", f"expected (4, 2) foot offsets, got shape {off.shape}")
    start = _vec2("plan.start_xy", start_xy)
    yaw0 = _real("plan.start_yaw", start_yaw)
    com_height = _positive("robot.com_height", com_height)
    n = int(cmd.n_steps)
    ss, ds = Fraction(cmd.single_support_s), Fraction(cmd.double_support_s)
    t_init = Fraction(cmd.initial_stand_s)
    period = ss + ds
    Tf = float(period)
    # (foot, xy, yaw, t_start) per footstep; the initial stance first
    placed: list[tuple[int, np.ndarray, float, Fraction]] = [
        (f, start + _rot(yaw0) @ off[f], yaw0, Fraction(0)) for f in range(4)
    ]
    lift_offs = _trot_steps(cmd, off, start.copy(), yaw0, 0, placed, t_init)
    if n > 0:
        t_last = t_init + (n - 1) * period + ss
        duration = t_last + Fraction(cmd.final_stand_s)
    else:
        t_last = None
        duration = t_init + Fraction(cmd.final_stand_s)
    # contact ends: each lift-off ends the latest footstep of that foot
    ends: list[Fraction | None] = [None] * len(placed)
    last_of = {f: f for f in range(4)}
    lifts = iter(lift_offs)
    for j in range(4, len(placed)):
        foot, t_lift = next(lifts)
        ends[last_of[foot]] = t_lift
        last_of[foot] = j
    order = sorted(range(len(placed)), key=lambda j: (placed[j][3], placed[j][0]))
    index_of = {j: i for i, j in enumerate(order)}
    footsteps = tuple(
        Footstep(foot=placed[j][0], position=_frozen3(placed[j][1]), yaw=float(placed[j][2]), t_start=float(placed[j][3]),
                 t_end=math.inf if ends[j] is None else float(ends[j]), index=index_of[j])
        for j in order
    )
    plan = ContactPlan(footsteps, float(duration), n_feet=4)

    # ZMP knots: the standing feet's centre in each step, linear across the four-foot stances
    groups = QUADRUPED_GAITS[cmd.gait]
    latest = {f: placed[f][1] for f in range(4)}
    centre = lambda feet: np.mean([latest[f] for f in feet], axis=0)  # noqa: E731
    c0 = start.copy()
    knots: list[tuple[Fraction, np.ndarray]] = [(Fraction(0), c0)]
    j = 4
    for k in range(1, n + 1):
        group = groups[(k - 1) % len(groups)]
        stance = _standing(group)
        t_lift = t_init + (k - 1) * period
        shift = min(ds, t_lift) if k == 1 else ds
        if k == 1 and t_lift - shift > 0:
            knots.append((t_lift - shift, c0))
        knots.append((t_lift, centre(stance)))
        knots.append((t_lift + ss, centre(stance)))
        for f in group:
            latest[f] = placed[j][1]
            j += 1
    if n > 0:
        knots.append((t_last + ds, centre(range(4))))
    zmp_t = np.array([float(t) for t, _ in knots])
    zmp_xy = np.array([xy for _, xy in knots], dtype=float)
    t_end = float(duration) + preview_s
    n_samples = int(math.ceil(t_end / dt - 1e-9)) + 1
    n_prev = int(math.ceil(preview_s / dt - 1e-9))
    t_ref = np.arange(n_samples + n_prev) * dt
    ref = np.stack([np.interp(t_ref, zmp_t, zmp_xy[:, i]) for i in (0, 1)], axis=-1)
    states = _preview_control(ref - c0, np.zeros((3, 2)), n_samples, dt, com_height, preview_s, Q_ZMP, R_JERK)
    states[:, 0, :] += c0
    pos = np.column_stack([states[:, 0, :], np.full(n_samples, com_height)])
    vel = np.column_stack([states[:, 1, :], np.zeros(n_samples)])
    acc = np.column_stack([states[:, 2, :], np.zeros(n_samples)])
    return plan, ComReference(np.arange(n_samples) * dt, pos, vel, acc, zmp_t, zmp_xy, com_height, plan)


def replan_trot(
    plan: ContactPlan,
    reference: ComReference,
    t: float,
    cmd: WalkCommand,
    geometry: TrotGeometry,
    com_state: tuple[np.ndarray, np.ndarray] | None = None,
    preview_s: float = PREVIEW_S,
    footholds: Mapping[int, tuple[np.ndarray, float]] | None = None,
    restart: bool = False,
) -> tuple[ContactPlan, ComReference]:
    """Continue a quadruped gait from time t [s] with a new command (online replanning; the trot's `replan_walk`).

    What has started by t stays: footsteps in contact or landed, and feet in the air (they land
    where and when they were planned); their indices are kept.  Then ``cmd.n_steps`` new steps of
    ``cmd.gait`` (`plan_trot`'s scheme; the gait may differ from the old plan's) from the virtual body
    pose of the four latest footholds: the mean of each foothold minus its nominal offset turned by
    the latest footstep's yaw, heading that yaw (for a straight walk, exactly the body pose at that
    touchdown once every foot has stepped, so an unchanged command replans to the same footholds;
    before that the pose is behind by part of a step).  The first new lift-off is
    ``double_support_s`` after the feet in the air land, with the gait's group whose feet touched
    down least recently (for an unchanged gait, the group after the one in the air); with all four
    feet down, it is the next lift-off of the old plan (with the new gait's group of that foot), or,
    when the old plan has none (the walk had ended), ``cmd.initial_stand_s`` after t with the group
    that moved least recently; with ``restart``, ``cmd.initial_stand_s`` after t with the group of the
    old plan's next lift-off (the same gait, later).  ZMP and CoM reference as `replan_walk`: from the old reference's state
    at t, or from ``com_state`` = (position, velocity) [m, m/s] world; unchanged before t.
    ``footholds`` maps a kept footstep's index to where it touched down (centre [m] world, yaw [rad]):
    the new steps start from there.
    """
    cmd.validate()
    if plan.n_feet != 4:
        raise ConfigError("plan", f"replan_trot needs a four-foot plan, got {plan.n_feet} feet (two-foot walks: replan_walk)")
    off = geometry.feet_offsets
    eps = 1e-9
    kept = [f for f in plan.footsteps if f.t_start <= t + eps]
    groups = QUADRUPED_GAITS[cmd.gait]
    group_of = {f: i for i, pr in enumerate(groups) for f in pr}  # the new gait's group of each foot
    next_lift: Fraction | None = None  # with all four feet down: the old plan's next lift-off, and its group
    next_group = 0
    for foot in range(4):
        nxt = plan.next_footstep(foot, t + eps)
        standing = plan.contact(foot, t + eps)
        if standing is None:
            if nxt is not None:  # in the air: committed
                kept.append(nxt)
        elif nxt is not None and math.isfinite(standing.t_end):
            lift = Fraction(standing.t_end).limit_denominator(10**6)
            if next_lift is None or lift < next_lift:
                next_lift, next_group = lift, group_of[foot]
    kept.sort(key=lambda f: f.index)
    if [f.index for f in kept] != list(range(len(kept))):  # pragma: no cover - footsteps are sorted by start time
        raise RuntimeError("the footsteps started by t are not a prefix of the plan")
    latest = {foot: max((f for f in kept if f.foot == foot), key=lambda f: f.t_start) for foot in range(4)}
    ds = Fraction(cmd.double_support_s)
    tq = Fraction(t).limit_denominator(10**6)
    flying = [foot for foot in range(4) if latest[foot].t_start > t + eps]
    # the group whose feet touched down least recently (for an unchanged gait: the one after the group in the air)
    least_recent = min(range(len(groups)), key=lambda i: (max(latest[f].t_start for f in groups[i]), i))
    if flying:
        t_land = Fraction(max(latest[f].t_start for f in flying)).limit_denominator(10**6)
        first_lift = t_land + ds
        first_group = least_recent
    elif next_lift is not None and next_lift > tq and not restart:
        t_land = None
        first_lift, first_group = next_lift, next_group
    else:
        t_land = None
        first_lift = tq + Fraction(cmd.initial_stand_s)
        first_group = next_group if restart and next_lift is not None else least_recent
    placed = _kept_placements(kept, footholds)
    last = max(latest.values(), key=lambda f: (f.t_start, f.index))
    body_yaw = placed[last.index][2]
    body = np.mean([placed[latest[f].index][1] - _rot(body_yaw) @ off[f] for f in range(4)], axis=0)
    n_old = len(placed)
    lift_offs = _trot_steps(cmd, off, body, body_yaw, first_group, placed, first_lift)

    # contact ends: a kept footstep keeps its own, except the latest of each foot, which ends at that foot's next lift-off
    ends: list[float] = [f.t_end for f in kept] + [math.inf] * (len(placed) - n_old)
    last_of = {foot: latest[foot].index for foot in range(4)}
    for foot in range(4):
        ends[last_of[foot]] = math.inf
    for j, (foot, lift) in zip(range(n_old, len(placed)), lift_offs):
        ends[last_of[foot]] = float(lift)
        last_of[foot] = j
    order = sorted(range(n_old, len(placed)), key=lambda j: (placed[j][3], placed[j][0]))
    index_of = {j: n_old + i for i, j in enumerate(order)}
    index_of.update({j: j for j in range(n_old)})
    new_steps = [
        (kept[j] if ends[j] == kept[j].t_end else dataclasses.replace(kept[j], t_end=ends[j])) if j < n_old else
        Footstep(foot=placed[j][0], position=_frozen3(placed[j][1]), yaw=float(placed[j][2]), t_start=float(placed[j][3]),
                 t_end=ends[j], index=index_of[j])
        for j in range(len(placed))
    ]
    footsteps = tuple(sorted(new_steps, key=lambda f: f.index))
    n_new = len(placed) - n_old
    t_last_touch = placed[-1][3] if n_new else (t_land if t_land is not None else tq)
    duration = t_last_touch + Fraction(cmd.final_stand_s)
    new_plan = ContactPlan(footsteps, float(duration), n_feet=4, anchors={k: a for k, a in plan.anchors.items() if k < n_old})

    # ZMP knots from t: the standing feet's centre in each step, linear across the four-foot stances
    cur = {f: placed[latest[f].index][1] for f in range(4)}
    centre = lambda feet: np.mean([cur[f] for f in feet], axis=0)  # noqa: E731
    knots: list[tuple[Fraction, np.ndarray]] = []
    if flying:
        stance = _standing(tuple(flying))
        knots += [(tq, centre(stance)), (t_land, centre(stance))]
    else:
        knots.append((tq, np.asarray(reference.zmp(t), float)))
    ss = Fraction(cmd.single_support_s)
    j = n_old
    for k in range(1, int(cmd.n_steps) + 1):
        group = groups[(first_group + k - 1) % len(groups)]
        stance = _standing(group)
        t_lift = first_lift + (k - 1) * (ss + ds)
        if k == 1 and not flying and t_lift - ds > tq:
            knots.append((t_lift - ds, knots[0][1]))
        knots.append((t_lift, centre(stance)))
        knots.append((t_lift + ss, centre(stance)))
        for f in group:
            cur[f] = placed[j][1]
            j += 1
    knots.append((t_last_touch + ds, centre(range(4))))
    new_t = np.array([float(k[0]) for k in knots])
    new_xy = np.array([k[1] for k in knots], dtype=float)
    return new_plan, _continue_reference(reference, t, new_t, new_xy, float(duration), float(geometry.com_height), new_plan,
                                         com_state, preview_s)
