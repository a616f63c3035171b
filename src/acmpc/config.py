"""Scenario configuration: TOML files read into frozen, validated dataclasses.

A file may build on another (``base = "other.toml"``: its tables first, this
file's keys over them).  Every field can be overridden with ``--set
section.key=value`` (the value is parsed as TOML, bare words as strings).  An unknown key or a bad value raises
`ConfigError` naming the dotted key and what is allowed.
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .adaptation import AdaptiveGains
from .attitude import AttitudeGains
from .exceptions import ConfigError
from .mpc import MpcSettings
from .planning import QUADRUPED_GAITS, WalkCommand
from .qp.types import KKT_SOLVERS
from .validation import is_number, vector
from .wbc import WbcSettings

SIM_KINDS = ("centroidal", "pybullet")
PYBULLET_STEP_HZ = 1000.0  # PyBullet's physics step (1 ms): the pybullet sim's plant rate
TERRAIN_BLOCK_MIN_M = 0.01  # [m] the smallest cell of the block terrain
PAYLOAD_KINDS = ("point", "box")
OFFSET_FRAMES = ("heading", "link")
DEFICIT_SOURCES = ("wbc", "measured", "measured_vertical")


@dataclass(frozen=True)
class PlantConfig:
    """The simulated plant: integration rate [Hz]; when the centroidal plant calls a fall.

    A fall (the centroidal plant; PyBullet's robot falls for itself): the CoM drops below ``fall_height_ratio`` of
    its nominal height, or rises above ``2 - fall_height_ratio`` of it (no leg lifts the body that far), or, checked
    at every MPC tick, lies horizontally further than ``fall_reach_ratio`` times its nominal height from every contact
    point in use (no leg reaches that far: the plant, a point mass with inertia, would go on without legs)."""

    rate_hz: float = 1000.0
    fall_height_ratio: float = 0.7
    fall_reach_ratio: float = 1.5

    def __post_init__(self) -> None:
        _positive("rate_hz", self.rate_hz)
        if not is_number(self.fall_height_ratio) or not 0.0 < self.fall_height_ratio < 1.0:
            raise ConfigError("fall_height_ratio", f"must be a number in (0, 1), got {self.fall_height_ratio!r}")
        if not is_number(self.fall_reach_ratio) or self.fall_reach_ratio <= 0:
            raise ConfigError("fall_reach_ratio", f"must be a number > 0 (times the nominal CoM height), got {self.fall_reach_ratio!r}")


@dataclass(frozen=True)
class RobotConfig:
    """The robot: a preset by ``name`` (see `acmpc.robot.robot_preset`), each field below overriding it.

    A humanoid that is not a preset needs ``urdf``, both sole frames and both hand frames (any
    ``name`` that is not a preset).  Paths are relative to example-robot-data's ``robots/``
    directory, or absolute.  Empty strings / lists keep the preset's value.
    """

    name: str = "talos"
    urdf: str = ""
    srdf: str = ""
    reference_configuration: str = ""  # an SRDF group state (e.g. "half_sitting"); "" = the preset's, or neutral
    joint_overrides: dict = field(default_factory=dict)  # {joint name = angle [rad]} applied after the reference
    left_sole_frame: str = ""
    right_sole_frame: str = ""
    sole_offset: tuple[float, float, float] | None = None  # [m] sole frame -> sole plane centre, sole frame
    sole_half_extents: tuple[float, float] | None = None  # (half length, half width) [m]; None: the preset's, or from the URDF
    left_hand_frame: str = ""
    right_hand_frame: str = ""
    # a point-foot robot of your own (or a quadruped preset changed): its four foot frames (front-left,
    # front-right, rear-left, rear-right), the foot sphere's radius [m] (None: the preset's, or the foot's
    # collision sphere in the URDF), the link a trunk payload sits on ("": the preset's, or the URDF's root link)
    foot_frames: tuple[str, ...] = ()
    foot_radius: float | None = None
    foot_sphere_centre: tuple[float, float, float] | None = None  # [m] in the foot frame (None: the URDF's sphere, or 0 with foot_radius)
    trunk_frame: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.foot_frames, (list, tuple)) or not all(isinstance(f, str) and f for f in self.foot_frames) \
                or len(self.foot_frames) not in (0, 4):
            raise ConfigError("robot.foot_frames", f"expected 4 frame names (front-left, front-right, rear-left, rear-right), got {self.foot_frames!r}")
        if self.foot_radius is not None and (not is_number(self.foot_radius) or not self.foot_radius >= 0):
            raise ConfigError("robot.foot_radius", f"must be a number >= 0 [m], got {self.foot_radius!r}")
        if self.foot_sphere_centre is not None and self.foot_radius is None:
            raise ConfigError("robot.foot_sphere_centre", "given without robot.foot_radius: give both (the sphere's radius [m] and "
                                                          "its centre in the foot frame [m]), or neither (both from the URDF)")
        for name, n in (("sole_offset", 3), ("sole_half_extents", 2), ("foot_sphere_centre", 3)):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, (list, tuple)) or len(v) != n or not all(is_number(x) for x in v)):
                raise ConfigError(f"robot.{name}", f"expected a list of {n} numbers, got {v!r}")
        if self.sole_half_extents is not None and min(self.sole_half_extents) <= 0:
            raise ConfigError("robot.sole_half_extents", f"must be > 0 [m], got {self.sole_half_extents!r}")


@dataclass(frozen=True)
class PayloadConfig:
    """The unknown disturbance: a payload of ``mass`` [kg] whose weight acts at a point, plus an
    explicit constant ``force`` [N] (world) at the same point, from ``start_s`` [s] on.

    The point (kind = "point"): with ``offset_frame = "heading"``, ``offset`` [m] from the robot's
    CoM in the heading frame (x forward, y left, z up; the heading is the yaw of the root link,
    e.g. Talos' pelvis), whatever ``link`` carries it; with ``offset_frame = "link"``, ``offset``
    [m] from the origin of ``link``'s URDF frame, in that frame (the point moves rigidly with the
    link: a load in a gripper).  Plant and controller use the same definition.

    How much of it acts over time: from ``start_s`` on, growing linearly over ``ramp_s`` (picked up),
    or ``profile``, a piecewise-linear schedule ``[[t_s, fraction], ...]`` (times [s] non-decreasing,
    fractions in [0, 1], held before the first and after the last point; two points at one time make a
    step): e.g. ``[[2, 0], [3, 1], [7, 1], [8, 0]]`` picks the load up at 2 s and puts it down at 7 s."""

    mass: float = 0.0
    offset: tuple[float, float, float] = (0.35, 0.0, 0.0)
    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_s: float = 0.0
    ramp_s: float = 0.0  # [s] the disturbance grows linearly from 0 over this time (a load being picked up)
    kind: str = "point"  # PyBullet: "point" (a force at CoM + offset on `link`) or "box" (a rigid box held between the hands)
    link: str = ""  # PyBullet, kind = "point": the link the force is applied to ("": the URDF's root link)
    offset_frame: str = "heading"  # "heading": offset from the CoM, heading frame; "link": in link's URDF frame
    box_size: tuple[float, float, float] = (0.2, 0.3, 0.2)  # [m] PyBullet box payload
    # [[t_s, fraction], ...]: the payload's share over time, in place of start_s / ramp_s (empty: those)
    profile: tuple[tuple[float, float], ...] = field(default=(), metadata={"kind": "pairs"})

    def fraction_at(self, t: float) -> float:
        """How much of the payload acts at time t [s]: ``profile`` interpolated linearly (at a step, the
        later value), else 0 before ``start_s``, then growing linearly to 1 over ``ramp_s``."""
        if self.profile:
            pts = self.profile
            if t < pts[0][0]:
                return pts[0][1]
            for (t0, f0), (t1, f1) in zip(pts, pts[1:]):
                if t < t1:
                    return f0 + (f1 - f0) * (t - t0) / (t1 - t0)  # t0 <= t < t1, so t1 > t0
            return pts[-1][1]
        if t < self.start_s:
            return 0.0
        return 1.0 if self.ramp_s <= 0 else min((t - self.start_s) / self.ramp_s, 1.0)

    def __post_init__(self) -> None:
        if self.kind not in PAYLOAD_KINDS:
            raise ConfigError("kind", f"got {self.kind!r}, allowed: {', '.join(PAYLOAD_KINDS)}")
        if self.offset_frame not in OFFSET_FRAMES:
            raise ConfigError("offset_frame", f"got {self.offset_frame!r}, allowed: {', '.join(OFFSET_FRAMES)}")
        if not is_number(self.mass) or self.mass < 0:
            raise ConfigError("mass", f"must be a number >= 0 [kg], got {self.mass!r}")
        if not is_number(self.ramp_s) or self.ramp_s < 0:
            raise ConfigError("ramp_s", f"must be a number >= 0 [s], got {self.ramp_s!r}")
        if not is_number(self.start_s) or self.start_s < 0:
            raise ConfigError("start_s", f"must be a number >= 0 [s], got {self.start_s!r}")
        _three("offset", self.offset, "[m]")
        _three("force", self.force, "[N] (world)")
        if not isinstance(self.box_size, (tuple, list)) or len(self.box_size) != 3 or not all(is_number(v) and v > 0 for v in self.box_size):
            raise ConfigError("box_size", f"must be 3 numbers > 0 [m] (the box's edges), got {self.box_size!r}")
        if not isinstance(self.profile, (tuple, list)) or not all(
                isinstance(p, (tuple, list)) and len(p) == 2 and all(is_number(v) for v in p) for p in self.profile):
            raise ConfigError("profile", f"expected [[t_s, fraction], ...] (pairs of numbers), got {self.profile!r}")
        if self.profile:
            if self.start_s != 0 or self.ramp_s != 0:
                raise ConfigError("profile", "give either profile or start_s / ramp_s, not both "
                                  f"(got start_s = {self.start_s}, ramp_s = {self.ramp_s})")
            times = [t for t, _ in self.profile]
            if any(t < 0 for t in times) or any(b < a for a, b in zip(times, times[1:])):
                raise ConfigError("profile", f"times must be >= 0 [s] and non-decreasing, got {times}")
            fractions = [f for _, f in self.profile]
            if any(not 0.0 <= f <= 1.0 for f in fractions):
                raise ConfigError("profile", f"fractions must be in [0, 1] (of payload.mass and payload.force), got {fractions}")


def _pairs(key: str, value: Any) -> tuple[tuple[float, float], ...]:
    """A list of [number, number] pairs (``payload.profile``) as a tuple of float pairs."""
    ok = isinstance(value, (list, tuple)) and all(
        isinstance(v, (list, tuple)) and len(v) == 2 and all(is_number(x) for x in v) for v in value)
    if not ok:
        raise ConfigError(key, f"expected a list of [t_s, fraction] pairs, e.g. [[2, 0], [3, 1]], got {value!r}")
    return tuple((float(a), float(b)) for a, b in value)


@dataclass(frozen=True)
class ControllerConfig:
    """``adaptive``: estimate theta (off: theta_hat = 0, the nominal MPC);
    ``stability_constraints``: the Lyapunov and angular-momentum constraints;
    ``com_shift``: shift the CoM reference by the estimated payload's moment
    (see `acmpc.controller.payload_com_shift`); ``recovery``: replan the walk
    from the measured CoM when a push moves the capture point more than
    ``recovery_threshold_m`` [m] off the plan's, with at least
    ``recovery_min_steps`` steps (`acmpc.controller.RecoverySettings`);
    ``step_timing``: land the swing in progress earlier (and shorten the next double
    and single support) when a two-step capture model says the planned timing
    cannot catch the measured capture point, with the ``step_timing_*`` limits
    (`acmpc.step_timing.StepTimingSettings`); ``step_timing_groups``: in a gait of more feet, land the
    swinging group earlier when the error from the plan (``step_timing_group_error``) runs off the standing
    feet (`acmpc.step_timing.choose_group_touchdown`)."""

    adaptive: bool = True
    stability_constraints: bool = True
    com_shift: bool = True  # move the CoM reference so the estimated payload's moment is balanced
    recovery: bool = True
    recovery_threshold_m: float = 0.05
    recovery_min_steps: int = 2
    step_timing: bool = True
    step_timing_margin_m: float = 0.05  # [m] capture deficit that triggers a change (smaller ones: the MPC's step adjustment and CoP)
    step_timing_min_remaining_s: float = 0.12  # [s] earliest touchdown from now
    step_timing_min_swing_s: float = 0.3  # [s] shortest whole swing
    step_timing_min_double_support_s: float = 0.05  # [s]
    step_timing_min_single_support_s: float = 0.4  # [s] the stance foot's shortest next swing
    step_timing_lateral_only: bool = True  # only a sideways capture deficit counts
    step_timing_angular_momentum: bool = False  # the capture point counts the angular momentum to take out
    # gaits of more than two feet (a quadruped's trot, pace, bound, crawl): on (with step_timing), the error it
    # follows ("velocity" or "dcm", `acmpc.step_timing.StepTimingSettings`), the swinging group's earliest touchdown
    step_timing_groups: bool = True
    step_timing_group_error: str = "velocity"
    step_timing_group_min_remaining_s: float = 0.03  # [s] from now
    step_timing_group_min_swing_ratio: float = 0.5  # after its lift-off, as a fraction of its planned swing
    reanchor: bool = True
    reanchor_threshold_m: float = 0.08  # [m] sideways offset of a landed footstep that re-anchors the walk
    # start the walk once the payload estimate has settled (`acmpc.controller.StartSettings`; off: the plan's start)
    start_when_settled: bool = False
    settle_window_s: float = 0.4  # [s] theta_hat must stay within the tolerance over this long
    settle_tol_weight: float = 0.02  # that tolerance, a fraction of the robot's weight (each world component, max - min)
    settle_lead_s: float = 0.3  # [s] the first lift-off is kept at least this far ahead while unsettled
    settle_chunk_s: float = 0.2  # [s] each postponement adds this much beyond the lead
    settle_max_wait_s: float = 3.0  # [s] longest postponement; then the walk starts anyway
    # [m] trunk frame: where the controller assumes a quadruped's trunk payload (payload.kind = "box") acts:
    # the mount it knows; the load's mass and where on the mount it sits (payload.offset) stay unknown
    payload_mount: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        from .controller import ReanchorSettings, RecoverySettings

        vector(self.payload_mount, 3, "controller.payload_mount")

        RecoverySettings(self.recovery, self.recovery_threshold_m, self.recovery_min_steps)  # validates
        ReanchorSettings(self.reanchor, self.reanchor_threshold_m)  # validates
        self.start_settings()  # validates
        self.step_timing_settings()  # validates

    def start_settings(self):
        """The `acmpc.controller.StartSettings` these fields describe."""
        from .controller import StartSettings

        return StartSettings(enabled=self.start_when_settled, window_s=self.settle_window_s, tol_weight=self.settle_tol_weight,
                             lead_s=self.settle_lead_s, chunk_s=self.settle_chunk_s, max_wait_s=self.settle_max_wait_s)

    def step_timing_settings(self):
        """The `acmpc.step_timing.StepTimingSettings` these fields describe."""
        from .step_timing import StepTimingSettings

        return StepTimingSettings(
            enabled=self.step_timing, margin_m=self.step_timing_margin_m, min_remaining_s=self.step_timing_min_remaining_s,
            min_swing_s=self.step_timing_min_swing_s, min_double_support_s=self.step_timing_min_double_support_s,
            min_single_support_s=self.step_timing_min_single_support_s, lateral_only=self.step_timing_lateral_only,
            angular_momentum=self.step_timing_angular_momentum, groups=self.step_timing_groups,
            group_error=self.step_timing_group_error, group_min_remaining_s=self.step_timing_group_min_remaining_s,
            group_min_swing_ratio=self.step_timing_group_min_swing_ratio,
        )


@dataclass(frozen=True)
class SolverConfig:
    """QP backend by name (any that `acmpc.qp.available_backends` lists) and its tolerance."""

    name: str = "piqp"
    eps_abs: float = 1e-6
    warm_start: bool = True
    dense: bool = False
    # piqp's KKT solver; the MPC's QP comes stage by stage, which "sparse_multistage" exploits
    kkt_solver: str = "sparse_multistage"
    # solver objects kept, one per sparsity pattern (the contact schedules of a walk recur every step)
    pattern_pool: int = 16
    # before the loop starts, set up a solver for every contact schedule the plan visits (piqp; the
    # ticks where a schedule first appears then skip the set-up): `AdaptiveMpcController.prepare_patterns`
    prepare: bool = True
    # the MPC solver's iteration limit (0: the backend's own); a bound for the backends that take no time limit
    # (proxqp, piqp: `mpc.time_budget_ms` reaches osqp, clarabel, daqp and highs as one): a solve that runs out
    # is a failed tick, which applies the shifted previous plan
    max_iter: int = 0

    def __post_init__(self) -> None:
        _positive("eps_abs", self.eps_abs)
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 0:
            raise ConfigError("solver.max_iter", f"must be an integer >= 0 (0: the backend's own limit), got {self.max_iter!r}")
        if not isinstance(self.prepare, bool):
            raise ConfigError("solver.prepare", f"must be true or false, got {self.prepare!r}")
        if isinstance(self.pattern_pool, bool) or not isinstance(self.pattern_pool, int) or self.pattern_pool < 1:
            raise ConfigError("solver.pattern_pool", f"must be an integer >= 1, got {self.pattern_pool!r}")
        if self.kkt_solver not in KKT_SOLVERS:
            raise ConfigError("solver.kkt_solver", f"got {self.kkt_solver!r}, allowed: {', '.join(KKT_SOLVERS)}")


@dataclass(frozen=True)
class OutputConfig:
    plots: bool = True
    progress: bool = True
    video: bool = True  # PyBullet: a GIF rendered headless with the TinyRenderer
    video_period_s: float = 0.05  # [s] simulated time between frames
    video_size: tuple[float, float] = (320.0, 240.0)  # [px]

    def __post_init__(self) -> None:
        _positive("video_period_s", self.video_period_s)
        if not all(is_number(v) and 1 <= v <= 4096 for v in self.video_size):
            raise ConfigError("video_size", f"must be 2 numbers in [1, 4096] [px] (width, height), got {list(self.video_size)!r}")


@dataclass(frozen=True)
class PybulletConfig:
    """PyBullet closed loop: ground friction, GUI, WBC rate [Hz] (torques held between WBC ticks),
    and when the adaptation is held (actuation saturated)."""

    friction: float = 1.0
    gui: bool = False
    wbc_rate_hz: float = 500.0
    terrain: str = "flat"  # "flat" or "blocks": seeded random blocks the controller does not know (flat-ground assumption)
    terrain_height_m: float = 0.04  # [m] blocks: heights U(0, this)
    terrain_block_m: float = 0.2  # [m] blocks: cell width
    terrain_seed: int = 0
    swing_height_m: float = 0.05  # [m] swing-foot clearance at mid-swing
    leg_collisions: bool = True  # humanoids: the two lower legs collide with each other (false: they pass through, as before 2026-12-17)
    # the robot starts with its feet on the plan's first footholds (the soles' midpoint, or a point-foot
    # robot's CoM, at the origin); false: its floating base at the origin as the URDF's reference pose puts
    # it, which leaves the feet off the plan (Talos by 8.8 mm, G1 36 mm), as in every PyBullet figure before 2026-12-23
    start_on_plan: bool = True
    touchdown_force_N: float = 30.0  # [N] a foot's measured normal force that counts as a touchdown
    # [m] a foot past its planned touchdown whose frame is this close to its standing height is down
    # (0: force only); light point feet can stand on the ground below touchdown_force_N
    touchdown_height_m: float = 0.0
    # anti wind-up: the estimator adapts on z2 minus the response to the whole-body QP's net-force
    # deficit (its forces - the MPC's, when its limits made it deviate; acmpc.adaptation.DeficitFilter)
    adaptation_deficit: bool = True
    # what the deficit compares with the MPC's net force: "wbc" the whole-body QP's forces, "measured"
    # the ground's net force on the robot as PyBullet reports it (also torque clipping, contact compliance),
    # "measured_vertical" the whole-body QP's horizontal forces and the ground's measured vertical force
    adaptation_deficit_source: str = "wbc"
    # [s] with a measured source: the gap between the ground's measured force and the whole-body QP's plan
    # (on the axes the source measures), low-passed over this time constant, is the whole-body model's
    # steady error (where the feet touch, unmodelled masses) and is taken off the forces the whole-body QP
    # is asked for, so the ground gives the MPC's forces while theta_hat estimates the payload alone
    # (0: off; then a measured source leaves that error as a CoM offset).  At most
    # wbc_force_bias_max_ratio of the robot's weight
    wbc_force_bias_s: float = 0.0
    wbc_force_bias_max_ratio: float = 0.1
    # theta_hat is held on an MPC tick when, since the previous one, the whole-body QP failed (the
    # commanded forces were not realised at all), or (optional) some joint torque reached this
    # fraction of its URDF limit (> 1: never; the shipped rule before the deficit filter was 0.999)
    hold_adaptation_torque_ratio: float = 2.0
    hold_adaptation_axes: str = "xyz"  # which world components of theta_hat are held then
    # point feet: cap each foot's normal force in the MPC at this fraction of what its leg's joint torque
    # limits allow in the current configuration (0: off, the MPC's f_max only).  0.9 stays below the
    # whole-body QP's 0.98 torque margin: room for the tangential forces and the leg's own dynamics
    force_cap_ratio: float = 0.9
    # every stance limb: its joint torques, linear in its contact forces through the limb's Jacobian (plus
    # the limb's own gravity and Coriolis terms), stay within this fraction of the URDF torque limits in
    # the MPC's first `mpc.limb_torque_knots` knots (0: off).  The whole-body QP cannot realise forces
    # the joints cannot push; without these rows the MPC plans them anyway (300-470 N sideways on one
    # Talos sole after a push, of which the whole-body QP realised 0-126 N).  Off: on the campaign cells
    # it measured worse (sims/CAMPAIGN.md, what the whole-body QP realises after a sideways push)
    limb_torque_ratio: float = 0.0

    def __post_init__(self) -> None:
        _positive("friction", self.friction)
        _positive("wbc_rate_hz", self.wbc_rate_hz)
        _positive("touchdown_force_N", self.touchdown_force_N)
        _positive("swing_height_m", self.swing_height_m)
        if self.terrain not in ("flat", "blocks"):
            raise ConfigError("terrain", f"got {self.terrain!r}, allowed: flat, blocks")
        _positive("terrain_height_m", self.terrain_height_m)
        if not is_number(self.terrain_block_m) or self.terrain_block_m < TERRAIN_BLOCK_MIN_M:
            raise ConfigError("terrain_block_m", f"must be a number >= {TERRAIN_BLOCK_MIN_M:g} [m] (the blocks' cell width; "
                                                 f"smaller cells are finer than a foot resolves), got {self.terrain_block_m!r}")
        if not is_number(self.touchdown_height_m) or self.touchdown_height_m < 0:
            raise ConfigError("touchdown_height_m", f"must be a number >= 0 [m] (0: off), got {self.touchdown_height_m!r}")
        _positive("hold_adaptation_torque_ratio", self.hold_adaptation_torque_ratio)
        if not is_number(self.force_cap_ratio) or not 0.0 <= self.force_cap_ratio <= 1.0:
            raise ConfigError("force_cap_ratio", f"must be a number in [0, 1] (0: off), got {self.force_cap_ratio!r}")
        if not is_number(self.limb_torque_ratio) or not 0.0 <= self.limb_torque_ratio <= 1.0:
            raise ConfigError("limb_torque_ratio", f"must be a number in [0, 1] (0: off), got {self.limb_torque_ratio!r}")
        if not is_number(self.wbc_force_bias_s) or self.wbc_force_bias_s < 0:
            raise ConfigError("wbc_force_bias_s", f"must be a number >= 0 [s] (0: off), got {self.wbc_force_bias_s!r}")
        if not is_number(self.wbc_force_bias_max_ratio) or not 0.0 <= self.wbc_force_bias_max_ratio <= 1.0:
            raise ConfigError("wbc_force_bias_max_ratio", f"must be a number in [0, 1] (a fraction of the robot's weight), got {self.wbc_force_bias_max_ratio!r}")
        if self.adaptation_deficit_source not in DEFICIT_SOURCES:
            raise ConfigError("adaptation_deficit_source", f"got {self.adaptation_deficit_source!r}, allowed: {', '.join(DEFICIT_SOURCES)}")
        if not self.hold_adaptation_axes or set(self.hold_adaptation_axes) - set("xyz"):
            raise ConfigError("hold_adaptation_axes", f"got {self.hold_adaptation_axes!r}, allowed: a non-empty subset of 'xyz', e.g. \"xy\"")


@dataclass(frozen=True)
class PushConfig:
    """A timed push: ``force`` [N] (world) for ``duration_s`` from ``start_s`` [s].

    With ``walk_phase`` >= 0 the push starts instead at that fraction of the walk's
    stepping part (first lift-off to last touchdown) on the controller's own clock, so
    controllers whose walks start at other times are pushed in the same gait phase.
    PyBullet applies it at the origin of ``link``; the centroidal simulator at the CoM
    (no moment).  It is part of the true disturbance, not of the payload the controller
    is told about."""

    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_s: float = 0.0
    duration_s: float = 0.0
    link: str = ""  # "": the torso the whole-body QP holds upright (`acmpc.robot.torso_link`: Talos torso_2_link, a trunk, else the root link)
    walk_phase: float = -1.0  # < 0: use start_s; in [0, 1]: fraction of the stepping part of the walk

    def __post_init__(self) -> None:
        _three("force", self.force, "[N] (world)")
        if not is_number(self.start_s) or self.start_s < 0:
            raise ConfigError("start_s", f"must be a number >= 0 [s], got {self.start_s!r}")
        if not is_number(self.duration_s) or self.duration_s < 0:
            raise ConfigError("duration_s", f"must be a number >= 0 [s], got {self.duration_s!r}")
        if self.duration_s == 0 and any(is_number(f) and f != 0 for f in self.force):
            raise ConfigError("duration_s", f"a push of force {list(self.force)!r} N needs duration_s > 0 [s] "
                                            "(0 means no push)")
        if not is_number(self.walk_phase) or self.walk_phase > 1:
            raise ConfigError("walk_phase", f"must be a number in [0, 1] (or < 0: use start_s), got {self.walk_phase!r}")

    def start_time(self, stepping: tuple[float, float]) -> float:
        """When the push starts [s] on a clock whose walk steps during ``stepping`` = (t0, t1) [s]."""
        if self.walk_phase < 0:
            return float(self.start_s)
        t0, t1 = stepping
        return float(t0 + self.walk_phase * (t1 - t0))

    def force_at(self, t: float, start_s: float | None = None) -> np.ndarray:
        """The push force [N] (world) at time t [s] (zero outside the window starting at ``start_s``,
        default the configured ``start_s``)."""
        t0 = self.start_s if start_s is None else start_s
        on = self.duration_s > 0 and t0 <= t < t0 + self.duration_s
        return np.asarray(self.force, float) if on else np.zeros(3)


@dataclass(frozen=True)
class PlacoConfig:
    """The placo LIPM baseline (`sims/placo_baseline.py`): its DynamicsSolver's joint-limit options.

    placo 0.10.2 enables none of them by default; ``joint_limits`` turns on its position limits
    (braking with ``qdd_safe`` [rad/s^2]) and velocity limits, as acmpc's whole-body QP has."""

    joint_limits: bool = False
    qdd_safe: float = 10.0  # placo's own default, 1, made its QP infeasible on Talos 2.6 s into a plain walk

    def __post_init__(self) -> None:
        _positive("qdd_safe", self.qdd_safe)


@dataclass(frozen=True)
class CommandChange:
    """One ``[[schedule]]`` entry: from time ``t`` [s] on, walk ``n_steps`` more steps at these
    velocities (heading frame [m/s], [rad/s]); ``n_steps = 0`` stops (the swing in progress lands).
    ``gait``: a quadruped's new gait (`acmpc.planning.QUADRUPED_GAITS`; "" keeps the current one);
    ``single_support_s``, ``double_support_s`` [s]: the new steps' timing (0 keeps the current one).
    The walk replans online (`AdaptiveMpcController.replan`): started footsteps stay."""

    t: float = 0.0
    forward_speed: float = 0.0
    lateral_speed: float = 0.0
    yaw_rate: float = 0.0
    n_steps: int = 0
    gait: str = ""
    single_support_s: float = 0.0
    double_support_s: float = 0.0

    def __post_init__(self) -> None:
        if not is_number(self.t) or self.t < 0:
            raise ConfigError("t", f"must be a time >= 0 [s], got {self.t!r}")
        if isinstance(self.n_steps, bool) or not isinstance(self.n_steps, int) or self.n_steps < 0:
            raise ConfigError("n_steps", f"must be an integer >= 0, got {self.n_steps!r}")
        for name in ("single_support_s", "double_support_s"):
            v = getattr(self, name)
            if not is_number(v) or v < 0:
                raise ConfigError(name, f"must be a duration > 0 [s] (or 0: keep the current one), got {v!r}")
        if self.gait and self.gait not in QUADRUPED_GAITS:
            raise ConfigError("gait", f"got {self.gait!r}; allowed: {', '.join(QUADRUPED_GAITS)} (or \"\" to keep the current gait)")

    def applied_to(self, command: WalkCommand) -> WalkCommand:
        """``command`` changed by this entry: its velocities and steps; gait and timing where given."""
        return dataclasses.replace(
            command, forward_speed=self.forward_speed, lateral_speed=self.lateral_speed, yaw_rate=self.yaw_rate,
            n_steps=self.n_steps, gait=self.gait or command.gait,
            single_support_s=self.single_support_s or command.single_support_s,
            double_support_s=self.double_support_s or command.double_support_s)


@dataclass(frozen=True)
class Scenario:
    """A whole closed-loop run."""

    sim: str = "centroidal"
    duration_s: float = 0.0  # [s]; 0 = the walk plan's duration
    plant: PlantConfig = field(default_factory=PlantConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    walk: WalkCommand = field(default_factory=WalkCommand)
    payload: PayloadConfig = field(default_factory=PayloadConfig)
    push: PushConfig = field(default_factory=PushConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    adaptation: AdaptiveGains = field(default_factory=AdaptiveGains)
    attitude: AttitudeGains = field(default_factory=AttitudeGains)
    mpc: MpcSettings = field(default_factory=MpcSettings)
    solver: SolverConfig = field(default_factory=SolverConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    pybullet: PybulletConfig = field(default_factory=PybulletConfig)
    wbc: WbcSettings = field(default_factory=WbcSettings)
    placo: PlacoConfig = field(default_factory=PlacoConfig)
    schedule: tuple[CommandChange, ...] = ()  # [[schedule]]: walking commands that change while it walks

    def __post_init__(self) -> None:
        times = [c.t for c in self.schedule]
        if times != sorted(times):
            raise ConfigError("schedule", f"entries must be in time order, got t = {times}")
        if self.schedule and not self.duration_s > 0:
            raise ConfigError("duration_s", "a [[schedule]] changes the plan while it runs: give the run length duration_s > 0 [s]")
        if self.sim not in SIM_KINDS:
            raise ConfigError("sim", f"got {self.sim!r}, allowed: {', '.join(SIM_KINDS)}")
        if not is_number(self.duration_s) or self.duration_s < 0:
            raise ConfigError("duration_s", f"must be a number >= 0 [s], got {self.duration_s!r}")
        self._check_rates()

    def _check_rates(self) -> None:
        """The MPC (and in PyBullet the whole-body QP) runs every k-th plant step, k a whole number: a rate that
        does not divide the plant's would be rounded to one that does, while the adaptive law integrates with
        the configured period."""

        def whole(ratio: float) -> bool:
            return ratio >= 1.0 - 1e-9 and abs(ratio - round(ratio)) <= 1e-9 * max(ratio, 1.0)

        def divides(name: str, rate: float, plant_hz: float, what: str) -> None:
            if not whole(plant_hz / rate):
                raise ConfigError(name, f"must divide {what} (a tick every whole number of plant steps) and not exceed it, got {rate:g} Hz")

        if self.sim != "pybullet":
            divides("mpc.rate_hz", self.mpc.rate_hz, self.plant.rate_hz, f"plant.rate_hz = {self.plant.rate_hz:g} Hz")
            return
        if self.plant.rate_hz != PYBULLET_STEP_HZ:
            raise ConfigError("plant.rate_hz", f"PyBullet steps at {PYBULLET_STEP_HZ:g} Hz; leave plant.rate_hz at that, got {self.plant.rate_hz!r}")
        step = f"PyBullet's {PYBULLET_STEP_HZ:g} Hz step"
        divides("mpc.rate_hz", self.mpc.rate_hz, PYBULLET_STEP_HZ, step)
        divides("pybullet.wbc_rate_hz", self.pybullet.wbc_rate_hz, PYBULLET_STEP_HZ, step)
        if not whole(self.pybullet.wbc_rate_hz / self.mpc.rate_hz):
            raise ConfigError("pybullet.wbc_rate_hz", f"must be a whole multiple of mpc.rate_hz = {self.mpc.rate_hz:g} Hz (each MPC "
                                                      f"tick holds for a whole number of whole-body ticks), got {self.pybullet.wbc_rate_hz:g} Hz")

    def effective_mpc(self) -> MpcSettings:
        """MPC settings with the stability constraints switched off when the controller says so."""
        if self.controller.stability_constraints:
            return self.mpc
        return dataclasses.replace(self.mpc, lyapunov="off", eta="off")

    def effective_gains(self) -> AdaptiveGains:
        return dataclasses.replace(self.adaptation, enabled=self.controller.adaptive)




def _three(name: str, v: Any, unit: str) -> None:
    """ConfigError naming ``name`` unless v is 3 finite numbers (a dataclass built in Python skips `_coerce`)."""
    if not isinstance(v, (tuple, list, np.ndarray)) or len(v) != 3 or not all(
            isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and np.isfinite(x) for x in v):
        raise ConfigError(name, f"expected 3 finite numbers {unit}, got {v!r}")


def _positive(name: str, v: Any) -> None:
    if not is_number(v) or v <= 0:
        raise ConfigError(name, f"must be a number > 0, got {v!r}")


def _type_name(default: Any) -> str:
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float):
        return "a number"
    if isinstance(default, str):
        return "a string"
    if isinstance(default, tuple):
        return f"a list of {len(default)} numbers"
    return "a value"


def _coerce(key: str, value: Any, default: Any) -> Any:
    """Check ``value`` against the type of the field's default; convert lists to tuples."""
    if isinstance(default, dict):  # a table of numbers (robot.joint_overrides)
        if not isinstance(value, dict) or not all(isinstance(k, str) and is_number(v) for k, v in value.items()):
            raise ConfigError(key, f"expected a table of name = number, got {value!r}")
        return {k: float(v) for k, v in value.items()}
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if not is_number(value):
            raise ConfigError(key, f"expected a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    if isinstance(default, tuple) and len(default) == 0:  # a list of names (robot.foot_frames)
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ConfigError(key, f"expected a list of names, got {value!r}")
        return tuple(value)
    if isinstance(default, tuple) or default is None:
        if is_number(value) and isinstance(default, tuple):
            return tuple(float(value) for _ in default)
        if isinstance(value, (list, tuple)) and all(is_number(v) for v in value):
            if isinstance(default, tuple) and len(value) != len(default):
                raise ConfigError(key, f"expected {len(default)} numbers, got {len(value)}: {value!r}")
            return tuple(float(v) for v in value)
        if default is None and is_number(value):
            return float(value)
        raise ConfigError(key, f"expected {_type_name(default)}, got {value!r}")
    return value


#: Fields that exist on the dataclasses but are not configuration keys: each is set from another key.
INTERNAL_FIELDS = {"adaptation.enabled": "the adaptation is switched by controller.adaptive"}


def _public_fields(cls: type, prefix: str) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls) if (f"{prefix}.{f.name}" if prefix else f.name) not in INTERNAL_FIELDS}


def config_keys() -> list[str]:
    """Every key a scenario accepts, dotted (``section.key``), in declaration order."""
    keys: list[str] = []

    def walk(cls: type, prefix: str) -> None:
        for name, f in _public_fields(cls, prefix).items():
            dotted = f"{prefix}.{name}" if prefix else name
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            if dataclasses.is_dataclass(default):
                walk(type(default), dotted)
            elif cls is Scenario and name == "schedule":  # [[schedule]] entries
                walk(CommandChange, dotted)
            else:
                keys.append(dotted)

    walk(Scenario, "")
    return keys


def _build(cls: type, data: dict, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(prefix or "<root>", f"expected a table, got {data!r}")
    fields = _public_fields(cls, prefix)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if cls is Scenario and key == "schedule":  # an array of tables
            if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
                raise ConfigError("schedule", f"expected an array of tables ([[schedule]] entries), got {value!r}")
            kwargs[key] = tuple(_build(CommandChange, v, f"schedule[{i}]") for i, v in enumerate(value))
            continue
        if dotted in INTERNAL_FIELDS:
            raise ConfigError(dotted, f"not a configuration key: {INTERNAL_FIELDS[dotted]}")
        if key not in fields:
            raise ConfigError(dotted, f"unknown key; allowed: {', '.join(sorted(fields))}")
        f = fields[key]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if dataclasses.is_dataclass(default):
            kwargs[key] = _build(type(default), value, dotted)
        elif f.metadata.get("kind") == "pairs":
            kwargs[key] = _pairs(dotted, value)
        else:
            kwargs[key] = _coerce(dotted, value, default)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        if prefix and not exc.field.startswith(prefix + "."):
            raise ConfigError(f"{prefix}.{exc.field}", str(exc).split(": ", 1)[-1]) from None
        raise


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b=value`` -> (["a", "b"], value parsed as TOML, or the bare string)."""
    if "=" not in text:
        raise ConfigError(text, "an override must look like section.key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(text, "an override must look like section.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError as exc:
        value = raw.strip()
        if value[:1] in "[{\"'":  # meant as a TOML list, table or string: a bare string would hide the error
            raise ConfigError(key, f"the value {value!r} is not valid TOML ({exc}); strings inside lists and tables "
                                   f"need quotes, e.g. [{{t = 1, gait = \"pace\"}}]") from None
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``--set`` overrides to a raw TOML dict (a new dict is returned)."""
    out = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        if path == ["base"]:
            raise ConfigError("base", 'is read from the file (base = "other.toml" at its top), not from --set')
        node = out
        for part in path[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(".".join(path), f"{part} is not a table")
            node = nxt
        node[path[-1]] = value
    return out


def scenario_from_dict(data: dict) -> Scenario:
    """Validate a raw dict (as read from TOML) into a `Scenario`."""
    return _build(Scenario, data, "")


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Read a TOML scenario file (and the files it names as ``base``) and apply ``--set`` overrides."""
    return scenario_from_dict(apply_overrides(read_scenario_toml(path), overrides or []))


def read_scenario_toml(path: str | Path) -> dict:
    """The raw dict of a scenario file with its ``base`` resolved.

    A file may start with ``base = "other.toml"`` (a path relative to the file): the base file's tables are
    read first (its own ``base`` too) and this file's keys replace theirs, table by table and key by key
    (`merge_tables`; a list, ``[[schedule]]`` included, is replaced whole).  ``base`` itself does not reach
    the scenario."""
    return _read_with_base(Path(path), ())


def _read_with_base(p: Path, chain: tuple[Path, ...]) -> dict:
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError("base" if chain else "config", f"{p} is not a UTF-8 text (TOML) file") from None
    except OSError as exc:
        where = f" (base of {chain[-1]})" if chain else ""
        raise ConfigError("base" if chain else "config", f"cannot read {p}{where}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("config", f"{p} is not valid TOML: {exc}") from None
    if "base" not in data:
        return data
    base = data.pop("base")
    if not isinstance(base, str) or not base.strip():
        raise ConfigError("base", f"in {p}: expected a TOML file's path (a string, relative to {p.parent}), got {base!r}")
    base_path = (p.parent / base).resolve()
    seen = (*chain, p.resolve())
    if base_path in seen:
        loop = " -> ".join(str(q) for q in (*seen, base_path))
        raise ConfigError("base", f"the files name each other as base: {loop}")
    return merge_tables(_read_with_base(base_path, seen), data)


def merge_tables(base: dict, top: dict) -> dict:
    """``top`` laid over ``base`` (new dict): tables merge key by key, any other value of ``top`` replaces."""
    out = copy.deepcopy(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_tables(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def scenario_to_dict(sc: Scenario) -> dict:
    """Plain dict of a scenario (for the run directory's record)."""
    return dataclasses.asdict(sc)
