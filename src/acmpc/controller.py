"""The control tick: plan -> adaptation -> QP build -> backend solve -> corner forces.

`AdaptiveMpcController.step` never raises on a failed or infeasible solve:
it falls back to the previous plan shifted to the current time (counted in
`TickInfo.fallback`), or, with no previous plan, to the adaptive law's force
spread over the active corners and clipped into their friction pyramids.
"""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from .adaptation import AdaptiveGains, DeficitFilter, ThetaEstimator, lyapunov_rate, tracking_errors, tracking_force
from .attitude import AttitudeGains, MomentEstimator, attitude_error, attitude_momentum
from .contacts import ContactSet
from .exceptions import ConfigError
from .model import GRAVITY, cross, rot_z
from .mpc import HorizonContacts, LimbTorque, Linearization, MpcQP, MpcSettings, QPSolutionView, TickInput, force_cap_bound
from .planning import (GRAVITY_ACC, ComReference, ContactPlan, FeetGeometry, Footstep, TrotGeometry, WalkCommand, replan_trot,
                       replan_walk, retime_walk)
from .qp import QPBackend, QPStatus
from .step_timing import Region, StepTimingSettings, choose_double_support, choose_group_touchdown, choose_single_support
from .validation import is_number

_ALL_AXES = np.ones(3, bool)  # the adaptation mask of a tick where every world axis adapts
_ALL_AXES.setflags(write=False)
TIME_PAST_PLAN_MAX_S = 3600.0  # [s] how far past the plan's end a tick or a replan may be (the plan holds its last stance)


def _array_arg(name: str, value, n: int, what: str, finite: bool = False) -> np.ndarray:
    """``value`` as an (n,) float array, or ValueError naming the argument ``name`` (``what``: its units and frame)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (n,) or (finite and not np.isfinite(arr).all()):
        raise ValueError(f"{name}: expected {n} {'finite ' if finite else ''}numbers {what}, got {value!r}")
    return arr


def _check_time(name: str, t) -> None:
    """ValueError naming ``name`` unless t is a finite time >= 0 [s]."""
    try:
        tf = float(t)
    except (TypeError, ValueError):
        tf = math.nan
    if isinstance(t, bool) or not math.isfinite(tf) or tf < 0:
        raise ValueError(f"{name}: expected a finite time >= 0 [s], got {t!r}")


@dataclass
class Footholds:
    """Where footsteps actually landed: global footstep index -> (centre [m] world, yaw [rad])."""

    landed: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)

    def place(self, step: Footstep) -> tuple[np.ndarray, float]:
        """Actual placement of ``step``, or its plan if it has not landed (yet)."""
        return self.landed.get(step.index, (np.asarray(step.position, float), float(step.yaw)))


@dataclass
class TickInfo:
    """What one tick did, for the log (world frame)."""

    t: float
    status: str
    fallback: bool
    solve_ms: float
    tick_ms: float
    build_ms: float
    theta_hat: np.ndarray
    u_t: np.ndarray
    u_s: np.ndarray
    z1: np.ndarray
    z2: np.ndarray
    lyapunov_rate: float  # V_dot with the applied u_s (should be <= 0)
    lyapunov_slack: float
    eta_slack: float
    eta_margin: float  # max(|eta0|, alpha_bar) - |eta_pred(1)| (>= 0 satisfied), eta = h_w - hw_ref
    eta_form: str
    sqp_iterations: int
    com_ref: np.ndarray  # [m] the CoM reference this tick tracked (plan + payload shift)
    adapted: bool = True  # False: theta_hat was held this tick (``step(adapt=False)``, or an invalid state)
    z2_deficit: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [m/s] part of z2 due to the actuation deficit
    hw_ref: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [kg m^2/s] angular-momentum reference now
    moment_hat: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [N m] estimated external moment (`acmpc.attitude`)
    parts_ms: dict = field(default_factory=dict)  # [ms] where the tick went (`acmpc.runlog.TICK_PARTS`)
    attitude_err: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [rad] e_R = log(R Rz(heading)^T) (zero when no rotation is given or attitude.kp is zero)


@dataclass
class TickOutput:
    forces: np.ndarray  # (P, 3) [N] world, zero on inactive contact points
    active: np.ndarray  # (P,) bool
    points: np.ndarray  # (P, 3) [m] world contact-point positions at this tick
    info: TickInfo
    yaw: np.ndarray | None = None  # (P,) [rad] yaw of each point's contact surface at this tick (None: not computed)


@dataclass(frozen=True)
class RecoverySettings:
    """Capture-point recovery: steps are added when a push comes with too few left to catch it.

    When the measured capture point c + c_dot / omega (omega = sqrt(g / com_height)) is more than
    ``threshold_m`` [m] from the reference's and fewer than ``min_steps`` steps are left (a push
    near or after the end of the walk), the walk is replanned (`AdaptiveMpcController.replan`)
    with ``min_steps`` steps in place, the first lift-off one double support later, the foot on
    the side the capture point went to first (unless a foot has just landed: feet alternate);
    the MPC's footstep adjustment (19) places them.  With steps left the MPC adjusts those.  At
    most one replan until the first new step has landed."""

    enabled: bool = True
    threshold_m: float = 0.05
    min_steps: int = 2

    def __post_init__(self) -> None:
        if not isinstance(self.threshold_m, (int, float)) or isinstance(self.threshold_m, bool) or not self.threshold_m > 0:
            raise ConfigError("recovery_threshold_m", f"must be a number > 0 [m], got {self.threshold_m!r}")
        if isinstance(self.min_steps, bool) or not isinstance(self.min_steps, int) or self.min_steps < 1:
            raise ConfigError("recovery_min_steps", f"must be an integer >= 1, got {self.min_steps!r}")


@dataclass(frozen=True)
class ReanchorSettings:
    """Re-anchoring after a catching step: when a footstep of a two-foot walk lands more than
    ``threshold_m`` [m] sideways (across its own heading) off its plan, and steps are left, the rest
    of the walk is replanned from where the feet now stand at the next double support, with the same
    command and number of steps (`AdaptiveMpcController.replan`, reason "reanchor").  Without it
    the later footsteps stay on the old path, and the MPC's step bounds (19), a few cm inwards,
    leave the robot on a stance as wide as the push moved it."""

    enabled: bool = True
    threshold_m: float = 0.08

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError("reanchor", f"must be true or false, got {self.enabled!r}")
        if not isinstance(self.threshold_m, (int, float)) or isinstance(self.threshold_m, bool) or not self.threshold_m > 0:
            raise ConfigError("reanchor_threshold_m", f"must be a number > 0 [m], got {self.threshold_m!r}")


@dataclass(frozen=True)
class StartSettings:
    """Start the walk once the payload estimate has settled (an unknown load is on at the start).

    While theta_hat has moved by more than ``tol_weight`` times the robot's weight (any world
    component, max - min) over the last ``window_s`` [s] of MPC ticks, the first lift-off is kept at
    least ``lead_s`` [s] ahead: the walk is replanned in place, unchanged, its first lift-off
    ``lead_s + chunk_s`` from now (`AdaptiveMpcController.replan`, reason "settle").  After
    ``max_wait_s`` [s] of such delay the walk goes ahead as planned.  The run lasts that much longer
    when its length is the plan's (``duration_s = 0``)."""

    enabled: bool = False
    window_s: float = 0.4
    tol_weight: float = 0.02
    lead_s: float = 0.3
    chunk_s: float = 0.2
    max_wait_s: float = 3.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError("start_when_settled", f"must be true or false, got {self.enabled!r}")
        for name, key, strict in (("window_s", "settle_window_s", True), ("tol_weight", "settle_tol_weight", True),
                                  ("lead_s", "settle_lead_s", True), ("chunk_s", "settle_chunk_s", True),
                                  ("max_wait_s", "settle_max_wait_s", False)):
            v = getattr(self, name)
            if not is_number(v) or not (v > 0 if strict else v >= 0):
                raise ConfigError(key, f"must be a number {'>' if strict else '>='} 0, got {v!r}")


def payload_com_shift(theta_hat: np.ndarray, arm: np.ndarray, mass: float) -> np.ndarray:
    """Horizontal CoM reference shift [m] that keeps the CoP of the plan under the estimated payload.

    The estimate's moment about the CoM, tau = arm x theta_hat, is balanced
    by the contacts when the CoM moves by (-tau_y, tau_x) / F_z, with F_z =
    m g - theta_hat_z the expected normal force (a load ahead of the CoM moves
    the CoM back).  Zero when theta_hat is zero (the nominal controller).
    """
    tau = cross(arm, theta_hat)
    fz = max(mass * 9.81 - float(theta_hat[2]), 0.2 * mass * 9.81)
    return np.array([-tau[1] / fz, tau[0] / fz, 0.0])


class AdaptiveMpcController:
    """Adaptive stable centroidal MPC (or the nominal one with adaptation and stability constraints off)."""

    def __init__(
        self,
        mass: float,
        contacts: ContactSet,
        plan: ContactPlan,
        reference: ComReference,
        settings: MpcSettings,
        gains: AdaptiveGains,
        backend: QPBackend,
        payload_offset: np.ndarray | None = None,
        shift_com: bool = True,
        warm_start: bool = True,
        yaw_inertia: float = 0.0,
        feet: FeetGeometry | None = None,
        command: WalkCommand | None = None,
        recovery: RecoverySettings | None = None,
        inertia: np.ndarray | None = None,
        attitude: AttitudeGains | None = None,
        step_timing: StepTimingSettings | None = None,
        reanchor: ReanchorSettings | None = None,
        trot: TrotGeometry | None = None,
        start: StartSettings | None = None,
    ):
        self.mass = float(mass)
        self.contacts = contacts  # surface i is the plan's foot i
        # which side of the robot each foot is on (+1 left, -1 right), from the initial stance
        first = [next(f for f in plan.footsteps if f.foot == ft) for ft in range(plan.n_feet)]
        mid = np.mean([f.position[:2] for f in first], axis=0)
        self._foot_side = np.array([
            1.0 if float(np.dot(f.position[:2] - mid, (-math.sin(f.yaw), math.cos(f.yaw)))) >= 0 else -1.0 for f in first
        ])
        self.plan = plan
        self.reference = reference
        self.settings = settings
        self.gains = gains
        self.backend = backend
        self._pattern_kw: tuple[object, bool] | None = None  # (backend, whether its solve takes a pattern token)
        self.qp = MpcQP(settings, gains, mass, contacts.groups)
        self.estimator = ThetaEstimator.from_gains(gains, mass)
        self.deficit = DeficitFilter(gains.k2_vec, self.mass)
        self.footholds = Footholds()
        self._corner_cache: dict[tuple[int, bool], tuple[np.ndarray, float]] = {}
        self._footholds_version = 0  # bumped by `land`: the cached horizon contacts depend on the landed feet
        self._hc_plan: ContactPlan | None = None  # the plan, footsteps per foot, key and value of the last
        self._hc_steps: list[list[Footstep]] = []  # `horizon_contacts` (recomputed when the key changes)
        self._hc_key: tuple | None = None
        self._hc_value: HorizonContacts | None = None
        self.payload_offset = None if payload_offset is None else np.asarray(payload_offset, float)
        self.step_adjustments: dict[int, np.ndarray] = {}  # footstep index -> latest delta (2,) [m]
        self._sole_boxes: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # foot -> its contact points' local box
        self._cc_cache: tuple | None = None  # current_contacts: ((plan, footholds version, stance), active, points)
        self._next_touchdown: tuple | None = None  # commit_touchdowns: (plan, footholds version, earliest pending touchdown [s])
        self._prev: QPSolutionView | None = None
        self._prev_t: float | None = None
        self._warm: np.ndarray | None = None
        self._eta_planes = np.zeros((0, 3))  # the last `eta_memory` ticks' planned eta(1) directions, newest last
        self._f_applied = np.zeros((contacts.n_points, 3))
        self.period = 1.0 / settings.rate_hz
        self.failures = 0
        self.limb_rows_dropped = 0  # ticks whose joint-torque rows were dropped (the QP was infeasible with them)
        self.shift_com = shift_com
        self.warm_start = warm_start  # hand the backend the shifted previous solution as its initial guess
        self.recorder = None  # optional callable(t, tick, lin, problem, x, status, solve_ms), e.g. acmpc.record.QPRecorder
        self.com_shift = np.zeros(3)  # [m] world, added to the CoM reference
        # [m] world: the part of com_shift that theta_hat's vertical component (a payload's weight) causes
        self.weight_shift = np.zeros(3)
        self.yaw_inertia = float(yaw_inertia)  # [kg m^2] centroidal I_zz: the turn's angular-momentum reference
        # [kg m^2] centroidal, world axes at heading 0 (turned with the planned heading where used)
        self.inertia = np.diag([0.0, 0.0, self.yaw_inertia]) if inertia is None else np.asarray(inertia, float)
        self.attitude = attitude if attitude is not None else AttitudeGains()
        self.moments = MomentEstimator(self.attitude)
        self.feet = feet  # what the planner needs of a two-foot robot (replanning)
        self.trot = trot  # what the planner needs of a quadruped (replanning the trot)
        self.command = command  # the walking command the plan follows
        self.recovery = recovery if recovery is not None else RecoverySettings(enabled=False)
        self._recovering_until = -math.inf  # [s] no new recovery before the first recovery step has landed
        self.replans: list[dict] = []  # what each replan did (time, reason, command, first new footstep)
        self.step_timing = step_timing if step_timing is not None else StepTimingSettings()
        self.retimes: list[dict] = []  # each step-timing change (time, foot, old / new touchdown, deficits)
        self.reanchor = reanchor if reanchor is not None else ReanchorSettings(enabled=False)
        self._anchor_seen = 0  # entries of footholds.landed (it only grows) already compared with their plan
        self._anchor_pending = False  # a catching step landed: re-anchor at the next double support
        self.start = start if start is not None else StartSettings()
        self.start_delay_s = 0.0  # [s] how much later the walk starts than planned (`StartSettings`)
        self.start_settled_s: float | None = None  # [s] when the estimate was found settled (None: not yet / not asked)
        self._start_open = self.start.enabled  # still deciding whether the walk may start
        self._theta_window: list[tuple[float, np.ndarray]] = []  # (t, theta_hat) of the last window_s

    # ----------------------------------------------------------- contacts
    def use_limb_torque(self, joints: int) -> None:
        """Bound each stance limb's joint torques in the QP (``joints`` rows per limb, its joint count; the
        plant passes `LimbTorque` to `step`); rebuilds the QP builder before the first tick."""
        self.settings = dataclasses.replace(self.settings, limb_torque_joints=int(joints))
        self.qp = MpcQP(self.settings, self.gains, self.mass, self.contacts.groups)

    def horizon_contacts(self, t: float) -> HorizonContacts:
        """Contact schedule and geometry at the knots t + k dt, k = 0..N-1.

        The result depends on t only through which footstep each foot stands on at each knot and which of
        them are still to land; it is cached on that (and on the plan and the landed footholds), so its
        arrays are shared between ticks and read-only."""
        s = self.settings
        N, S = s.horizon, s.step_slots
        plan = self.plan
        tk = t + s.dt * np.arange(N) + 1e-9
        lookups = [plan.contacts_at(foot, tk) for foot in range(plan.n_feet)]
        steps = [plan.footsteps_of(foot) for foot in range(plan.n_feet)] if self._hc_plan is not plan else self._hc_steps
        used = {steps[foot][i] for foot, (idx, on) in enumerate(lookups) for i in set(idx[on].tolist())}
        adjustable = frozenset(st.index for st in used if st.t_start > t + 1e-9 and st.index not in self.footholds.landed)
        key = (self._footholds_version, adjustable, b"".join(idx.tobytes() + on.tobytes() for idx, on in lookups))
        if self._hc_plan is plan and self._hc_key == key:
            return self._hc_value
        P = self.contacts.n_points
        active = np.zeros((N, P), bool)
        points = np.zeros((N, P, 3))
        yaw = np.zeros((N, P))
        slot = np.full((N, P), -1, int)
        slot_of: dict[int, int] = {}
        slot_yaw = np.zeros(S)
        slot_footstep = np.full(S, -1, int)
        slot_side = np.ones(S)
        for k in range(N):
            for foot, (idx, on) in enumerate(lookups):
                if not on[k]:
                    continue
                step = steps[foot][int(idx[k])]
                cols = self.contacts.slice(foot)
                if step.index in adjustable:
                    if step.index not in slot_of and len(slot_of) < S:
                        sidx = len(slot_of)
                        slot_of[step.index] = sidx
                        slot_yaw[sidx] = float(step.yaw)
                        slot_footstep[sidx] = step.index
                        slot_side[sidx] = self._foot_side[step.foot]
                    slot[k, cols] = slot_of.get(step.index, -1)
                active[k, cols] = True
                points[k, cols], yaw[k, cols] = self._corner_points(step, planned=step.index in adjustable)
        value = HorizonContacts(
            active=active,
            points=points,
            yaw=yaw,
            slot=slot,
            slot_yaw=slot_yaw,
            slot_used=slot_footstep >= 0,
            slot_footstep=slot_footstep,
            slot_side=slot_side,
        )
        for a in (active, points, yaw, slot, slot_yaw, value.slot_used, slot_footstep, slot_side):
            a.setflags(write=False)
        self._hc_plan, self._hc_steps, self._hc_key, self._hc_value = plan, steps, key, value
        return value

    def _corner_points(self, step: Footstep, planned: bool) -> tuple[np.ndarray, float]:
        """World contact points (k, 3) [m] and yaw [rad] of a footstep, planned or as landed (cached)."""
        landed = not planned and step.index in self.footholds.landed
        key = (step.index, landed)
        hit = self._corner_cache.get(key)
        if hit is None:
            centre, fyaw = self.footholds.place(step) if landed else (np.asarray(step.position, float), float(step.yaw))
            hit = (centre + self.contacts.surfaces[step.foot].points @ rot_z(fyaw).T, fyaw)
            self._corner_cache[key] = hit
        return hit

    def current_contacts(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(active (P,), contact points (P, 3) [m]) at time t from the plan and the footholds.

        Read-only arrays, shared between calls while the stance and the footholds stay the same."""
        stance = self.plan.stance(t + 1e-9)
        key = (self.plan, self._footholds_version, tuple(None if st is None else st.index for st in stance))
        hit = self._cc_cache
        if hit is not None and hit[0][0] is key[0] and hit[0][1:] == key[1:]:
            return hit[1], hit[2]
        active = np.zeros(self.contacts.n_points, bool)
        points = np.zeros((self.contacts.n_points, 3))
        for foot, step in enumerate(stance):
            if step is None:
                continue
            cols = self.contacts.slice(foot)
            active[cols] = True
            points[cols] = self._corner_points(step, planned=False)[0]
        active.setflags(write=False)
        points.setflags(write=False)
        self._cc_cache = (key, active, points)
        return active, points

    def commit_touchdowns(self, t: float) -> None:
        """Land every footstep whose touchdown time has come at its adjusted location (centroidal sim)."""
        nxt = self._next_touchdown
        if nxt is not None and nxt[0] is self.plan and nxt[1] == self._footholds_version and t + 1e-9 < nxt[2]:
            return  # no footstep of this plan still to land has its touchdown by t
        self._commit_touchdowns(t)
        pending = [f.t_start for f in self.plan.footsteps if f.index not in self.footholds.landed]
        self._next_touchdown = (self.plan, self._footholds_version, min(pending, default=math.inf))

    def _commit_touchdowns(self, t: float) -> None:
        for step in self.plan.footsteps:
            if step.t_start <= t + 1e-9 and step.index not in self.footholds.landed:
                delta = self.step_adjustments.get(step.index, np.zeros(2))
                centre = np.asarray(step.position, float) + rot_z(step.yaw)[:, :2] @ delta
                self.land(step, centre, float(step.yaw))

    def land(self, step: Footstep, centre: np.ndarray, yaw: float) -> None:
        """Record where ``step`` touched down (centre [m] world, yaw [rad])."""
        self.footholds.landed[step.index] = (np.asarray(centre, float).copy(), float(yaw))
        self._corner_cache.pop((step.index, True), None)
        self._footholds_version += 1

    # ----------------------------------------------------------- replanning
    def replan(
        self,
        t: float,
        command: WalkCommand,
        com_state: tuple[np.ndarray, np.ndarray] | None = None,
        first_foot: int | None = None,
        reason: str = "command",
        restart: bool = False,
    ) -> int:
        """Continue the walk from time t [s] with ``command`` (`acmpc.planning.replan_walk`; a quadruped's
        gait: `acmpc.planning.replan_trot`, ``command.gait`` may change, ``first_foot`` unused); returns the
        index of the first new footstep.  With every foot down the first lift-off is
        ``command.initial_stand_s`` after t; a quadruped keeps the old plan's next lift-off instead
        unless ``restart``.

        Footsteps that have started (and a swing in progress) stay; their measured footholds
        stay; the adjustments of footsteps that are replaced are dropped.  ``com_state`` =
        (position, velocity) [m, m/s] world restarts the CoM reference from there (the payload
        shift of the reference is taken out), else it continues from the old reference.
        """
        if not self.can_replan():
            raise RuntimeError("replanning needs the controller's FeetGeometry (two feet: feet=...) or TrotGeometry (trot=...)")
        _check_time("t", t)
        self._check_near_plan("t", t)
        if not isinstance(command, WalkCommand):
            raise ValueError(f"command: expected a WalkCommand (e.g. dataclasses.replace(controller.command, ...)), got {command!r}")
        if first_foot is not None and (isinstance(first_foot, bool) or first_foot not in range(self.plan.n_feet)):
            raise ValueError(f"first_foot: expected None or a foot index 0..{self.plan.n_feet - 1}, got {first_foot!r}")
        if com_state is not None:
            if not isinstance(com_state, (tuple, list)) or len(com_state) != 2:
                raise ValueError(f"com_state: expected (position [m], velocity [m/s]) (world), got {com_state!r}")
            pos = _array_arg("com_state", com_state[0], 3, "(the position [m], world)", finite=True)
            vel = _array_arg("com_state", com_state[1], 3, "(the velocity [m/s], world)", finite=True)
            com_state = (pos - self.com_shift, vel)
        # what replan_walk keeps: the footsteps started by t and a swing in progress (a prefix of the plan)
        n_kept = sum(1 for f in self.plan.footsteps if f.t_start <= t + 1e-9) + \
            sum(1 for ft in range(self.plan.n_feet) if self.plan.contact(ft, t + 1e-9) is None and self.plan.next_footstep(ft, t + 1e-9) is not None)
        if self.plan.n_feet == 4:
            self.plan, self.reference = replan_trot(self.plan, self.reference, t, command, self.trot,
                                                    com_state=com_state, footholds=self.footholds.landed,
                                                    restart=restart)
        else:
            self.plan, self.reference = replan_walk(self.plan, self.reference, t, command, self.feet,
                                                    com_state=com_state, first_foot=first_foot, footholds=self.footholds.landed)
        for idx in [i for i in self.step_adjustments if i >= n_kept]:
            del self.step_adjustments[idx]
        self._corner_cache = {k: v for k, v in self._corner_cache.items() if k[0] < n_kept}
        self._prev = None  # the previous solution belongs to the old schedule
        self.command = command
        nxt = [f for f in self.plan.footsteps if f.t_start > t + 1e-9]
        self.replans.append(dict(t=float(t), reason=reason, n_steps=int(command.n_steps), gait=command.gait,
                                 forward_speed=float(command.forward_speed), lateral_speed=float(command.lateral_speed),
                                 yaw_rate=float(command.yaw_rate),
                                 next_footsteps=[(int(f.index), int(f.foot), float(f.t_start), f.position[:2].tolist()) for f in nxt[:4]]))
        return n_kept

    def can_replan(self) -> bool:
        """Whether `replan` has what the planner needs: the FeetGeometry of a two-foot plan or the
        TrotGeometry of a quadruped's."""
        return (self.trot if self.plan.n_feet == 4 else self.feet) is not None

    def remaining_steps(self, t: float) -> int:
        """Footsteps of the plan that start after t [s], the swings in progress not counted."""
        swinging = sum(1 for ft in range(self.plan.n_feet) if self.plan.contact(ft, t + 1e-9) is None)
        return sum(1 for f in self.plan.footsteps if f.t_start > t + 1e-9) - swinging

    def _omega(self) -> float:
        """The LIPM's natural frequency sqrt(g / com_height) [1/s] of the current reference."""
        return math.sqrt(GRAVITY_ACC / self.reference.com_height)

    def capture_point(self, x: np.ndarray, angular: bool = False) -> np.ndarray:
        """The measured capture point (DCM) c + c_dot / omega [m], world xy, omega = sqrt(g / z), z = com_height.

        ``angular``: of the momentum about the ground below the CoM, c_dot + (h_wy, -h_wx) / (m z): the angular
        momentum the contacts must take out (a push high on the trunk tips the robot too) moves the capture
        point as the linear momentum it has to be traded against would."""
        z = self.reference.com_height
        omega = self._omega()
        v = x[3:5] / self.mass
        if angular:
            v = v + np.array([x[7], -x[6]]) / (self.mass * z)
        return x[0:2] + v / omega

    def _hold_start_until_settled(self, t: float) -> None:
        """`StartSettings`: postpone the first lift-off while the payload estimate is still moving."""
        if not self._start_open:
            return
        st = self.start
        first_lift, last_touchdown = self.plan.stepping_interval()
        if last_touchdown <= 0.0 or self.command is None or not self.can_replan():
            self._start_open = False  # nothing to start (a stand), or a plan the controller cannot replan
            return
        if t >= first_lift - 1e-9:
            self._start_open = False  # the walk has started
            return
        self._theta_window.append((t, self.estimator.theta_hat.copy()))
        while self._theta_window and self._theta_window[0][0] < t - st.window_s - 1e-9:
            self._theta_window.pop(0)
        full = self._theta_window[0][0] <= t - st.window_s + 0.5 * self.period
        spread = np.ptp(np.array([th for _, th in self._theta_window]), axis=0).max()
        if full and spread <= st.tol_weight * self.mass * GRAVITY_ACC:
            self.start_settled_s = float(t)
            self._start_open = False
            return
        if first_lift - t >= st.lead_s - 1e-9 or self.start_delay_s >= st.max_wait_s - 1e-9:
            return
        wait = min(st.lead_s + st.chunk_s, first_lift - t + st.max_wait_s - self.start_delay_s)
        cmd = self.command
        stance = self.plan.stance(t + 1e-9)
        first_foot = min((ft for ft in range(self.plan.n_feet) if stance[ft] is not None), key=lambda ft: stance[ft].t_end)
        self.replan(t, dataclasses.replace(cmd, initial_stand_s=float(wait)), first_foot=first_foot, reason="settle", restart=True)
        self.command = cmd  # later replans keep the command's own initial stand
        self.start_delay_s += float(t + wait - first_lift)

    def _recover_if_pushed(self, t: float, x: np.ndarray) -> None:
        """Capture-point recovery (`RecoverySettings`): add steps when the capture point left the plan's near the walk's end."""
        r = self.recovery
        if not r.enabled or self.feet is None or self.command is None or t < self._recovering_until:
            return
        err = self.capture_point(x) - self._plan_capture_point(t)
        if float(np.hypot(*err)) <= r.threshold_m:
            return
        cmd = self.command
        if self.remaining_steps(t) >= r.min_steps:
            return  # the MPC adjusts the footsteps still to come (19)
        new = dataclasses.replace(cmd, n_steps=r.min_steps, forward_speed=0.0, lateral_speed=0.0, yaw_rate=0.0,
                                  initial_stand_s=float(cmd.double_support_s))  # in place: the MPC places them
        # feet down: the foot furthest towards where the capture point went moves first, unless a foot
        # has just landed (then another one: feet alternate)
        started = [f for f in self.plan.footsteps if f.t_start <= t + 1e-9]
        latest = max(started, key=lambda f: (f.t_start, f.index))
        just_landed = latest.t_start > 0.0 and t - latest.t_start < cmd.step_period
        feet = [ft for ft in range(self.plan.n_feet) if not (just_landed and ft == latest.foot)]
        last_of = {ft: max((f for f in started if f.foot == ft), key=lambda f: f.t_start) for ft in feet}
        first_foot = max(feet, key=lambda ft: float(np.dot(np.asarray(last_of[ft].position[:2]) - x[0:2], err)))
        first_new = self.replan(t, new, first_foot=first_foot, reason="recovery")
        first = next((f for f in self.plan.footsteps if f.index >= first_new), None)
        self._recovering_until = first.t_start if first is not None else t

    def _reanchor_after_catch(self, t: float) -> None:
        """`ReanchorSettings`: replan the rest of the walk from where the feet stand when a footstep
        landed far sideways off its plan (a catching step)."""
        r = self.reanchor
        if not r.enabled or self.feet is None or self.command is None or self.plan.n_feet != 2:
            return
        fresh = list(itertools.islice(self.footholds.landed, self._anchor_seen, None))
        if fresh:
            self._anchor_seen += len(fresh)
            by_index = {f.index: f for f in self.plan.footsteps}
            for i in fresh:
                step = by_index.get(i)
                if step is None:
                    continue
                centre, _ = self.footholds.landed[i]
                off = np.asarray(centre[:2], float) - np.asarray(step.position[:2], float)
                across = -math.sin(step.yaw) * off[0] + math.cos(step.yaw) * off[1]
                self._anchor_pending |= abs(across) > r.threshold_m
        # act once both feet are down in the plan (a touchdown measured early waits for the planned one)
        if not self._anchor_pending or any(st is None for st in self.plan.stance(t + 1e-9)):
            return
        self._anchor_pending = False
        n_left = self.remaining_steps(t)
        if n_left < 1:
            return
        stand = self.command.initial_stand_s
        cmd = dataclasses.replace(self.command, n_steps=n_left, initial_stand_s=float(self.command.double_support_s))
        # the CoM reference continues from its own state (restarting it at the measured CoM and velocity
        # lets the push's momentum carry it out; sims/CAMPAIGN.md)
        self.replan(t, cmd, reason="reanchor")
        self.command = dataclasses.replace(cmd, initial_stand_s=stand)

    def _sole_box(self, foot: int) -> tuple[np.ndarray, np.ndarray]:
        """Local (x, y) lower and upper corners [m] of ``foot``'s contact points about its centre (read-only)."""
        hit = self._sole_boxes.get(foot)
        if hit is None:
            pts = self.contacts.surfaces[foot].points[:, :2]
            hit = (pts.min(axis=0), pts.max(axis=0))
            for a in hit:
                a.setflags(write=False)
            self._sole_boxes[foot] = hit
        return hit

    def _reach(self, step: Footstep) -> Region:
        """Where the MPC may put ``step``'s centre: its plan plus the step bounds (19), mirrored for a right foot."""
        s = self.settings
        lo = np.array(s.step_lower, float)
        hi = np.array(s.step_upper, float)
        if self._foot_side[step.foot] < 0:
            lo[1], hi[1] = -s.step_upper[1], -s.step_lower[1]
        return Region(np.asarray(step.position[:2], float), float(step.yaw), lo, hi)

    def _sole(self, step: Footstep) -> Region:
        """The contact region of ``step`` where it stands (landed, else planned)."""
        centre, yaw = self.footholds.place(step)
        lo, hi = self._sole_box(step.foot)
        return Region(np.asarray(centre[:2], float), float(yaw), lo, hi)

    def _after_landing(self, t: float, stance: Footstep, land: Footstep) -> tuple[Footstep | None, float, float]:
        """After ``land`` touches down: the stance foot's next footstep (None: the walk ends with this step),
        the double support [s] before it lifts and its swing [s] (1.0 placeholders, unused, without one)."""
        nxt = self.plan.next_footstep(stance.foot, t + 1e-9)
        if nxt is None or not math.isfinite(stance.t_end):
            return None, 1.0, 1.0
        return nxt, stance.t_end - land.t_start, nxt.t_start - stance.t_end

    def _adapt_step_timing(self, t: float, x: np.ndarray) -> None:
        """Step-timing adaptation (`acmpc.step_timing`): after a push, land the swing in progress earlier,
        or in double support lift the next foot earlier; shorter double supports and swings after it."""
        if not self.step_timing.enabled:
            return
        eps = 1e-9
        plan = self.plan
        now = plan.stance(t + eps)
        if plan.n_feet != 2:
            if self.step_timing.groups:
                self._adapt_group_timing(t, x, now)
            return
        # the DCM the feet must catch: a payload's weight holds the balanced CoM off the feet's centre
        # (`payload_com_shift`), and that offset is not a push; theta_hat's horizontal part is not taken
        # out (during a push it is the push)
        xi = self.capture_point(x, angular=self.step_timing.angular_momentum) - self.weight_shift[:2]
        lo, hi = self._sole_box(0)
        swinging = [f for f, st in enumerate(now) if st is None]
        if len(swinging) == 1:
            foot = swinging[0]
            land = plan.next_footstep(foot, t + eps)
            stance = now[1 - foot]
            if land is None or land.index in self.footholds.landed:
                return  # landed early (measured contact): nothing to retime
            lift = max(f.t_end for f in plan.footsteps_of(foot) if f.t_end <= t + eps)
            nxt, ds, ss = self._after_landing(t, stance, land)
            choice = choose_single_support(
                self.step_timing, t, xi, self.reference.com_height, self._sole(stance), self._reach(land), lo, hi,
                self._reach(nxt) if nxt is not None else None, lift, land.t_start, ds, ss)
            if choice is None:
                return
            moves = [(land.t_start, choice.event_s)]
            if nxt is not None:
                lift2 = choice.event_s + choice.durations_s[0]
                moves += [(stance.t_end, lift2), (nxt.t_start, lift2 + choice.durations_s[1])]
            phase, first = "single_support", land
        elif not swinging:
            ends = [(st.t_end, f) for f, st in enumerate(now) if math.isfinite(st.t_end)]
            if not ends:
                return  # standing: nothing planned to retime
            lift, foot = min(ends)
            land = plan.next_footstep(foot, t + eps)
            if land is None:
                return
            stance = now[1 - foot]
            ds_start = max(st.t_start for st in now)
            nxt, ds2, ss2 = self._after_landing(t, stance, land)
            choice = choose_double_support(
                self.step_timing, t, xi, self.reference.com_height, self._sole(now[foot]), self._sole(stance),
                self._reach(land), lo, hi, self._reach(nxt) if nxt is not None else None, ds_start, lift,
                land.t_start - lift, ds2, ss2)
            if choice is None:
                return
            moves = [(lift, choice.event_s), (land.t_start, choice.event_s + choice.durations_s[0])]
            phase, first = "double_support", land
        else:
            return
        self._retime(t, moves, phase, foot, first, choice)

    def _retime(self, t: float, moves: list[tuple[float, float]], phase: str, foot: int, first: Footstep, choice) -> None:
        """Apply a step-timing choice (`retime_walk` of the plan's events ``moves``, (old, new) [s]) and log it in
        ``retimes``, unless no event moves at least 0.02 s earlier (not worth a change)."""
        if all(new > old - 0.02 for old, new in moves):
            return
        self.plan, self.reference = retime_walk(self.plan, self.reference, t, moves)
        self.retimes.append(dict(t=float(t), phase=phase, foot=int(foot), footstep=int(first.index),
                                 events_s=[(float(a), float(b)) for a, b in moves],
                                 deficit_m=(float(choice.deficit_planned_m), float(choice.deficit_m))))

    def _plan_capture_point(self, t: float) -> np.ndarray:
        """The plan's DCM [m] world xy at time t [s]: the reference CoM (with this tick's payload shift) plus its
        velocity over omega, as `capture_point` of the measurement."""
        c, v, _ = self.reference.sample(t)
        return (c + self.com_shift)[:2] + v[:2] / self._omega()

    def _adapt_group_timing(self, t: float, x: np.ndarray, now: tuple[Footstep | None, ...]) -> None:
        """Step timing of a gait of more than two feet (`acmpc.step_timing.choose_group_touchdown`): land the
        swinging group earlier when the error from the plan (``step_timing.group_error``) would carry the DCM off
        the feet."""
        eps = 1e-9
        plan = self.plan
        swinging = [f for f, st in enumerate(now) if st is None]
        if not swinging or len(swinging) == plan.n_feet:
            return
        lands = [plan.next_footstep(f, t + eps) for f in swinging]
        if any(land is None or land.index in self.footholds.landed for land in lands):
            return  # the walk ends in the air, or a foot of the group landed early (measured contact)
        t_land = lands[0].t_start
        if any(abs(land.t_start - t_land) > 1e-6 for land in lands):
            return  # not one group's touchdown
        lift = max(f.t_end for f in plan.footsteps_of(swinging[0]) if f.t_end <= t + eps)
        standing = np.array([self.footholds.place(st)[0][:2] for st in now if st is not None], float)
        landing = np.array([self.footholds.place(land)[0][:2] for land in lands], float)
        if self.step_timing.group_error == "velocity":  # a push's part: the velocity's error over omega
            err = (x[3:5] / self.mass - self.reference.sample(t)[1][:2]) / self._omega()
        else:  # the whole DCM error, a lag behind the plan included
            err = self.capture_point(x, angular=self.step_timing.angular_momentum) - self._plan_capture_point(t)
        choice = choose_group_touchdown(self.step_timing, t, err, self._plan_capture_point, self.reference.com_height,
                                        standing, landing, lift, t_land)
        if choice is None:
            return
        # the next lift-off stays where it was planned: the feet stand together for longer, and the rest of the
        # walk keeps its clock (landing early and lifting the next group as much earlier leaves the four-foot
        # stance as short as planned)
        lifts = [f.t_end for f in plan.footsteps if t_land + eps < f.t_end < math.inf]
        moves = [(t_land, choice.event_s)] + ([(min(lifts), min(lifts))] if lifts else [])
        self._retime(t, moves, "group_swing", swinging[0], lands[0], choice)

    # ----------------------------------------------------------- tick
    def _headings(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(planned heading [rad], its rate [rad/s]) at ``times`` [s], from one lookup of the plan.

        The rate is the central difference over +-1 ms (smooth: minimum-jerk swing yaws)."""
        eps = 1e-3
        n = len(times)
        h = np.atleast_1d(self.reference.heading(np.concatenate([times, times + eps, times - eps])))
        return h[:n], (h[n : 2 * n] - h[2 * n :]) / (2 * eps)

    def angular_momentum_reference(self, times: np.ndarray, heading_rate: np.ndarray | None = None) -> np.ndarray | None:
        """hw_ref (len(times), 3) [kg m^2/s] world: (0, 0, I_zz d heading/dt), the momentum of the planned turn.

        None with ``mpc.eta_reference = "zero"`` (the seed's eta = h_w) or no yaw inertia.
        ``heading_rate`` [rad/s] at ``times``: already looked up (`_headings`), else computed here.
        """
        if self.settings.eta_reference != "turn" or self.yaw_inertia <= 0.0:
            return None
        rate = self._headings(times)[1] if heading_rate is None else heading_rate
        out = np.zeros((len(times), 3))
        out[:, 2] = self.yaw_inertia * rate
        return out

    def _attitude_reference(
        self, t: float, times: np.ndarray, rotation: np.ndarray | None, headings: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray | None, np.ndarray]:
        """(hw_ref (N+1, 3) or None, e_R (3,)): the turn's momentum minus I kp e_R, decaying as exp(-kp (t_k - t)).

        ``headings``: `_headings(times)` if already looked up."""
        heading, rate = self._headings(times) if headings is None else headings
        hw_ref = self.angular_momentum_reference(times, rate)
        kp = self.attitude.kp_vec
        if hw_ref is None and (self.moments.enabled or (rotation is not None and (kp > 0).any())):
            hw_ref = np.zeros((len(times), 3))  # the moment estimate and the attitude feedback need a reference
        if rotation is None or not (kp > 0).any():
            return hw_ref, np.zeros(3)
        err = attitude_error(rotation, float(heading[0]))
        return hw_ref - attitude_momentum(err, kp, times - t, self.inertia, heading), err

    def payload_arm(self, t: float, com: np.ndarray, payload_point: np.ndarray | None, heading: np.ndarray | None = None) -> np.ndarray:
        """p_theta - c at the knots [m] world: measured now, rotated with the planned heading.

        ``heading`` [rad] at the knots t + k dt, k = 0..N-1 (at least N values), if already looked up."""
        N, dt = self.settings.horizon, self.settings.dt
        if heading is None:
            heading = np.atleast_1d(self.reference.heading(t + dt * np.arange(N)))
        heading = heading[:N]
        if payload_point is not None:
            arm0 = np.asarray(payload_point, float) - com
        elif self.payload_offset is not None:
            arm0 = rot_z(float(heading[0])) @ self.payload_offset
        else:
            return np.zeros((N, 3))
        dpsi = heading - heading[0]
        c, s = np.cos(dpsi), np.sin(dpsi)
        return np.column_stack([c * arm0[0] - s * arm0[1], s * arm0[0] + c * arm0[1], np.full(N, arm0[2])])

    def step(
        self,
        t: float,
        x: np.ndarray,
        payload_point: np.ndarray | None = None,
        adapt: bool | np.ndarray = True,
        force_deficit: np.ndarray | None = None,
        rotation: np.ndarray | None = None,
        force_cap: np.ndarray | None = None,
        limb_torque: LimbTorque | None = None,
    ) -> TickOutput:
        """One MPC tick at time t [s] on the measured state x = (c, h_l, h_w) (world).

        ``adapt=False`` holds theta_hat this tick (conditional integration: the caller
        knows the last commanded forces were not realised at all, e.g. the whole-body
        QP failed); a (3,) bool mask holds only the world axes where it is False.
        ``force_deficit`` [N] (world): how much the net contact force the robot was
        commanded since the last tick differed from this controller's (mean); the
        estimator then adapts on z2 minus the response to it (`DeficitFilter`).
        ``rotation`` (3, 3): the floating base's orientation (world), for the attitude
        feedback of `acmpc.attitude` (ignored with zero ``attitude.kp``).  ``force_cap``
        (contact points,) [N]: the most normal force each point's limb can push now (e.g.
        from its joint torque limits), an upper bound on its f_z over the horizon (None: f_max).
        ``limb_torque``: the stance limbs' joint-torque bounds on their forces (`acmpc.mpc.LimbTorque`,
        used when ``mpc.limb_torque_joints`` > 0); a QP they make infeasible is solved again without
        them (counted in ``limb_rows_dropped``)."""
        x, payload_point, force_deficit = self._checked_tick_inputs(t, x, payload_point, adapt, force_deficit)
        cap = None
        if force_cap is not None:
            cap = np.asarray(force_cap, dtype=float)
            if cap.shape != (self.contacts.n_points,) or np.any(np.isnan(cap)) or np.any(cap < 0):
                raise ValueError(f"force_cap: expected {self.contacts.n_points} numbers >= 0 [N] (inf: no cap), got {force_cap!r}")
        t_tick = time.perf_counter()
        x_finite = bool(np.isfinite(x).all())
        if x_finite:
            self._hold_start_until_settled(t)
            self._reanchor_after_catch(t)
            self._adapt_step_timing(t, x)
            self._recover_if_pushed(t, x)
        s = self.settings
        N, dt = s.horizon, s.dt
        m = self.mass
        qp = self.qp
        k1, k2, beta = qp.k1, qp.k2, qp.beta  # the QP's own gain vectors (read once from self.gains)
        times = t + dt * np.arange(N + 1)
        clock = time.perf_counter
        t_part = clock()
        com_ref, vel_ref, acc_ref = self.reference.sample(times)
        ref_s = clock() - t_part
        if not x_finite or (payload_point is not None and not np.isfinite(payload_point).all()):
            return self._invalid_state(t, t_tick, com_ref[0])
        t_part = clock()
        headings = self._headings(times)
        arm = self.payload_arm(t, x[0:3], payload_point, headings[0])
        com_ref = com_ref + self.com_shift  # shift chosen last tick (theta_hat changes slowly)
        ref_s += clock() - t_part
        t_part = clock()
        z1, z2 = tracking_errors(x[0:3], x[3:6], m, com_ref[0], vel_ref[0], k1)
        adapt_all = adapt is True  # the usual tick: every axis adapts (np.where with an all-true mask is the identity)
        mask = _ALL_AXES if adapt_all else np.broadcast_to(np.asarray(adapt, dtype=bool), (3,))
        if force_deficit is not None:
            self.deficit.update(np.asarray(force_deficit, float) if adapt_all else np.where(mask, force_deficit, 0.0), self.period)
        z2_def = self.deficit.state.copy()
        theta_hat = self.estimator.update(z2 - z2_def if adapt_all else np.where(mask, z2 - z2_def, 0.0), self.period).copy()
        if self.shift_com:
            self.com_shift = payload_com_shift(theta_hat, arm[0], m)
            self.weight_shift = payload_com_shift(np.array([0.0, 0.0, theta_hat[2]]), arm[0], m)
        u_t = tracking_force(z1, z2, acc_ref[0], theta_hat, m, k1, k2)
        adapt_s = clock() - t_part
        t_part = clock()
        hw_ref, att_err = self._attitude_reference(t, times, rotation, headings)
        tau_hat = self.moments.tau_hat.copy()
        if self.moments.enabled and self.estimator.enabled and hw_ref is not None:
            tau_hat = self.moments.update(x[6:9] - hw_ref[0] if adapt_all else np.where(mask, x[6:9] - hw_ref[0], 0.0),
                                          self.period, float(headings[0][0]))
        adapt_s += clock() - t_part
        t_part = clock()
        contacts = self.horizon_contacts(t)
        contacts_s = clock() - t_part
        tick = TickInput(
            x0=np.asarray(x, float).copy(),
            com_ref=com_ref,
            vel_ref=vel_ref,
            acc_ref=acc_ref,
            theta_hat=theta_hat,
            payload_arm=arm,
            contacts=contacts,
            f_prev=self._f_applied,
            hw_ref=hw_ref,
            moment_hat=tau_hat,
            force_cap=cap,
            limb_torque=limb_torque if self.qp.limb_rows else None,
        )
        self._warm = None
        t_part = clock()
        lin = self._shifted_linearization(t, tick)
        linearise_s = clock() - t_part
        backend_s = unpack_s = setup_s = inner_s = 0.0
        solve_ms = 0.0
        build_ms = 0.0
        status = "solved"
        view: QPSolutionView | None = None
        iterations = 0
        initvals = self._warm if self._wants_initvals() else None
        z_good: np.ndarray | None = None
        for _ in range(s.sqp_iterations):
            for attempt in range(2):  # again without the joint-torque rows if they made the first QP infeasible
                tb = time.perf_counter()
                reduced = self.qp.build(tick, lin, validate=False)  # inputs made here, shapes known
                build_ms += 1e3 * (time.perf_counter() - tb)
                x_init = None if initvals is None else reduced.restrict(initvals)
                t_part = clock()
                result = self._solve(reduced, x_init)
                backend_s += clock() - t_part
                setup_s += result.setup_time_s
                inner_s += result.solve_time_s
                solve_ms += 1e3 * (result.solve_time_s + result.setup_time_s)
                if self.recorder is not None and iterations == 0 and attempt == 0:
                    self.recorder(t, tick, lin, reduced.problem, result.x, result.status.value, solve_ms)
                solved = result.status is QPStatus.SOLVED and result.x is not None
                if solved or tick.limb_torque is None or z_good is not None:
                    break
                self.limb_rows_dropped += 1
                tick = dataclasses.replace(tick, limb_torque=None)
            iterations += 1
            if not solved:
                status = result.status.value if hasattr(result.status, "value") else str(result.status)
                break  # keep the last good SQP iterate, if any
            t_part = clock()
            z_good = reduced.expand(result.x)
            view = self.qp.unpack(z_good, tick.x0)
            if iterations < s.sqp_iterations:  # the next SQP iteration re-linearises at this solution
                lin = dataclasses.replace(Linearization.at(view), eta_planes=lin.eta_planes)
            unpack_s += clock() - t_part
            initvals = z_good
        if view is not None and s.time_budget_ms > 0 and build_ms + solve_ms > s.time_budget_ms:
            status = "over_budget"  # a real-time loop would not have had this solution in time
            view = None
        active0 = contacts.active[0]
        fallback = view is None
        if fallback:
            self.failures += 1
            forces = self._fallback_forces(t, u_t, active0, cap)
        else:
            forces = view.forces[0] * active0[:, None]
            self._prev, self._prev_t = view, t
            for sidx, idx in enumerate(contacts.slot_footstep):
                if idx >= 0:
                    self.step_adjustments[int(idx)] = view.delta[sidx].copy()
        self._f_applied = forces.copy()
        u_s = forces.sum(axis=0) - u_t
        href = tick.eta_ref()
        eta0 = x[6:9] - href[0]
        if view is not None:
            eta1 = view.states[1, 6:9] - href[1]  # the plan's eta(1)
            n1 = float(np.linalg.norm(eta1))
            if s.eta_memory and n1 > 1e-9:
                self._eta_planes = np.vstack([self._eta_planes, eta1 / n1])[-s.eta_memory :]
            eta_margin = max(float(np.linalg.norm(eta0)), s.alpha_bar) - n1
            ls = float(view.slack_lyapunov.max()) if view.slack_lyapunov.size else 0.0
            es = float(view.slack_eta.max()) if view.slack_eta.size else 0.0
        else:
            eta_margin, ls, es = float("nan"), 0.0, 0.0
        eta_form = "off" if s.eta == "off" else ("contraction" if np.linalg.norm(eta0) > s.alpha_bar else "alpha_bar")
        tick_s = time.perf_counter() - t_tick
        parts_ms = {k: 1e3 * v for k, v in dict(reference=ref_s, adaptation=adapt_s, contacts=contacts_s, linearise=linearise_s,
                                                build=1e-3 * build_ms, solver_setup=setup_s, solve=inner_s,
                                                backend=backend_s - setup_s - inner_s, unpack=unpack_s).items()}
        parts_ms["rest"] = 1e3 * tick_s - sum(parts_ms.values())
        info = TickInfo(
            t=t,
            status=status,
            fallback=fallback,
            solve_ms=solve_ms,
            build_ms=build_ms,
            tick_ms=1e3 * tick_s,
            parts_ms=parts_ms,
            theta_hat=theta_hat,
            u_t=u_t,
            u_s=u_s,
            z1=z1,
            z2=z2,
            lyapunov_rate=lyapunov_rate(z1, z2, u_s, m, k1, k2, beta),
            lyapunov_slack=ls,
            eta_slack=es,
            eta_margin=eta_margin,
            eta_form=eta_form,
            sqp_iterations=iterations,
            com_ref=com_ref[0].copy(),
            adapted=bool(mask.all() and self.estimator.enabled),
            z2_deficit=z2_def,
            hw_ref=href[0].copy(),
            moment_hat=tau_hat,
            attitude_err=att_err,
        )
        return TickOutput(forces=forces, active=active0.copy(), points=contacts.points[0].copy(), info=info, yaw=contacts.yaw[0].copy())

    def _check_near_plan(self, name: str, t: float) -> None:
        """ValueError unless t [s] is at most `TIME_PAST_PLAN_MAX_S` past the plan's end."""
        if t > self.plan.duration + TIME_PAST_PLAN_MAX_S:
            raise ValueError(f"{name}: {t!r} s is more than {TIME_PAST_PLAN_MAX_S:g} s past the plan's end ({self.plan.duration:g} s); "
                             "replan (from a time inside it) to walk on")

    def _checked_tick_inputs(self, t: float, x, payload_point, adapt, force_deficit):
        """``step``'s inputs checked (ValueError naming the argument): t a finite time [s], not before the last
        solved tick and at most `TIME_PAST_PLAN_MAX_S` past the plan's end; x 9 numbers; payload_point 3 numbers;
        adapt a bool or 3 bools; force_deficit 3 finite numbers [N].  Non-finite x or payload_point are allowed
        (the tick then applies the shifted previous plan).  -> (x, payload_point, force_deficit) as arrays."""
        _check_time("t", t)
        if self._prev_t is not None and t < self._prev_t - 1e-9:
            raise ValueError(f"t: the ticks must go forwards in time; got t = {t!r} s after a tick at {self._prev_t!r} s "
                             "(a new run needs a new controller)")
        self._check_near_plan("t", t)
        x = _array_arg("x", x, 9, "(c [m], h_l [kg m/s], h_w [kg m^2/s], world)")
        if payload_point is not None:
            payload_point = _array_arg("payload_point", payload_point, 3, "[m] (world) or None")
        if not (adapt is True or adapt is False):
            a = np.asarray(adapt)
            if a.dtype != bool or a.shape not in ((), (3,)):
                raise ValueError(f"adapt: expected true / false or 3 booleans (one per world axis), got {adapt!r}")
        if force_deficit is not None:
            force_deficit = _array_arg("force_deficit", force_deficit, 3, "[N] (world) or None", finite=True)
        return x, payload_point, force_deficit

    def prepare_patterns(self, t0: float = 0.0, t1: float | None = None) -> int:
        """Set the backend's solvers up ahead, for every contact schedule the plan visits on the MPC ticks in
        [t0, t1] [s] (default: to the plan's end), so that the ticks where a schedule first appears (a walk's
        first steps, its final stop) do not pay the solver's set-up and the QP builder's first reduction.

        One QP per new schedule is built around the reference (its values do not matter, only which rows and
        columns it keeps); with joint-torque rows (`use_limb_torque`) each limb in the plan's stance has its
        rows, as the plant's `LimbTorque` gives them.  Changes nothing the ticks compute: the first solve of a
        prepared schedule writes all of its values (`acmpc.qp.QPBackend.prepare`).  A replan, a step retime
        or a measured early / late touchdown makes schedules the plan did not have; they are set up on their
        first use, as without this.  Returns the number of solvers set up (0 for a backend that does not
        prepare)."""
        _check_time("t0", t0)
        if t1 is not None:
            _check_time("t1", t1)
            self._check_near_plan("t1", t1)
        if not getattr(self.backend, "prepares", False):
            return 0
        s = self.settings
        N, dt = s.horizon, s.dt
        t1 = self.plan.duration if t1 is None else float(t1)
        n_ticks = int(math.floor((t1 - t0) * s.rate_hz + 1e-9)) + 1
        theta = self.estimator.theta_hat.copy()
        prev, prev_t = self._prev, self._prev_t
        self._prev, self._prev_t = None, None  # build around the reference, not a previous solution
        seen: set[bytes] = set()
        made = 0
        last = None
        try:
            for i in range(n_ticks):
                t = t0 + i * self.period
                contacts = self.horizon_contacts(t)
                if contacts is last:  # the same schedule as the tick before (`horizon_contacts` caches it)
                    continue
                last = contacts
                lt = None
                if self.qp.limb_rows:
                    n_g, R = len(self.contacts.groups), self.qp.limb_rows
                    valid = np.array([contacts.active[0, g[0]] for g in self.contacts.groups], bool)
                    lt = LimbTorque(jac=np.zeros((n_g, R, self.qp.group_size, 3)), lo=np.full((n_g, R), -1.0),
                                    hi=np.full((n_g, R), 1.0), valid=valid)
                pattern = self.qp.pattern(contacts, lt)
                if pattern in seen:
                    continue
                seen.add(pattern)
                times = t + dt * np.arange(N + 1)
                com_ref, vel_ref, acc_ref = self.reference.sample(times)
                x0 = np.concatenate([com_ref[0], self.mass * vel_ref[0], np.zeros(3)])
                tick = TickInput(x0=x0, com_ref=com_ref, vel_ref=vel_ref, acc_ref=acc_ref, theta_hat=theta,
                                 payload_arm=np.zeros((N, 3)), contacts=contacts, f_prev=self._f_applied,
                                 limb_torque=lt)
                try:
                    reduced = self.qp.build(tick, self._shifted_linearization(t, tick), validate=False)
                except (ValueError, FloatingPointError, np.linalg.LinAlgError):
                    continue  # preparing is an optimisation: this schedule is set up at its first tick
                made += int(self.backend.prepare(reduced.problem, pattern=reduced.pattern))
        finally:
            self._prev, self._prev_t = prev, prev_t
        return made

    def _wants_initvals(self) -> bool:
        """Whether the backend is handed the shifted previous solution: ``warm_start`` and a backend that uses an
        initial guess (``QPBackend.uses_initvals``; an interior point such as piqp does not)."""
        return self.warm_start and getattr(self.backend, "uses_initvals", True)

    def _solve(self, reduced, x_init: np.ndarray | None):
        """The backend's solve of the tick's QP, with its pattern token where the backend takes one (those of
        `acmpc.qp` do; one of the caller's own may not)."""
        backend = self.backend
        if self._pattern_kw is None or self._pattern_kw[0] is not backend:
            self._pattern_kw = (backend, "pattern" in inspect.signature(backend.solve).parameters)
        if self._pattern_kw[1]:
            return backend.solve(reduced.problem, x_init, pattern=reduced.pattern)
        return backend.solve(reduced.problem, x_init)

    def _invalid_state(self, t: float, t_tick: float, com_ref: np.ndarray) -> TickOutput:
        """A non-finite measurement: no estimate update, no QP; the shifted previous plan is applied."""
        self.failures += 1
        active, points = (a.copy() for a in self.current_contacts(t))
        held = self._f_applied.sum(axis=0)  # stands in for u_t: keep pushing what was pushed
        forces = self._fallback_forces(t, held, active)
        self._f_applied = forces.copy()
        nan3 = np.full(3, np.nan)
        info = TickInfo(
            t=t, status="invalid_state", fallback=True, solve_ms=0.0, build_ms=0.0,
            tick_ms=1e3 * (time.perf_counter() - t_tick), theta_hat=self.estimator.theta_hat.copy(),
            u_t=nan3, u_s=nan3, z1=nan3, z2=nan3, lyapunov_rate=float("nan"), lyapunov_slack=0.0,
            eta_slack=0.0, eta_margin=float("nan"), eta_form="off", sqp_iterations=0, com_ref=np.asarray(com_ref, float).copy(),
            adapted=False,
        )
        return TickOutput(forces=forces, active=active, points=points, info=info)

    # ----------------------------------------------------------- linearisation
    def _nominal_forces(self, tick: TickInput) -> np.ndarray:
        """Weight (plus estimate) spread evenly over the active corners at each knot."""
        act = tick.contacts.active
        n_act = np.maximum(act.sum(axis=1), 1)
        fz = (self.mass * 9.81 - tick.theta_hat[2]) / n_act
        out = np.zeros(act.shape + (3,))
        out[..., 2] = fz[:, None] * act
        return out

    def _momentum_forces(self, forces: np.ndarray, act: np.ndarray, h_lin: np.ndarray, tick: TickInput) -> np.ndarray:
        """``forces`` (N, P, 3) [N] with each knot's sum over the active corners set to what the linear momentum
        ``h_lin`` (N + 1, 3) [kg m/s] of the shifted plan needs, sum f = dh/dt - m g - theta (theta_hat if the MPC
        predicts with it); the difference is spread over the active corners as their normal forces are.

        The bilinear torque's linearisation couples the CoM to the forces' sum and each footstep's adjustment to
        its own forces' sum.  A contact that enters a knot (the schedule moves with the horizon) gets the weight
        spread evenly while the other foot keeps its share (`_nominal_forces`), so that knot's sum was up to half
        the weight too large (`mpc.force_linearization`)."""
        s = self.settings
        theta = tick.theta_hat if s.predict_with_theta_hat else np.zeros(3)
        need = (h_lin[1:] - h_lin[:-1]) / s.dt - self.mass * GRAVITY - theta  # (N, 3)
        need[-1] = need[-2]  # the shift holds the plan's last state: the last knot keeps the one before's rate
        f = forces * act[:, :, None]
        w = np.where(act, np.maximum(f[..., 2], 1e-9), 0.0)
        total = w.sum(axis=1, keepdims=True)
        w = np.divide(w, total, out=np.zeros_like(w), where=total > 0)
        return f + w[:, :, None] * (need - f.sum(axis=1))[:, None, :]

    def _shifted_linearization(self, t: float, tick: TickInput) -> Linearization:
        """The previous solution shifted to the knots of this tick (the reference on the first tick)."""
        s = self.settings
        N, S, dt = s.horizon, s.step_slots, s.dt
        nominal = self._nominal_forces(tick)
        prev = self._prev
        if prev is None:
            com = tick.com_ref[:N].copy()
            com[0] = tick.x0[0:3]
            h_lin = self.mass * tick.vel_ref[:N]
            h_ang = np.zeros((N + 1, 3))
            forces = nominal
            u_s = np.zeros((N, 3))
            delta = np.zeros((S, 2))
        else:
            tau = (t - self._prev_t) / dt  # knots elapsed since the previous solution
            grid = np.arange(N + 1)
            q = np.clip(grid + tau, 0, N)
            # linear interpolation of the knots at q (np.interp's arithmetic, all 9 components at once)
            i0 = np.minimum(q.astype(int), N - 1)
            w = (q - i0)[:, None]
            a, b = prev.states[i0], prev.states[i0 + 1]
            states = np.where(q[:, None] >= N, prev.states[N], (b - a) * w + a)
            com = states[:N, 0:3]
            com[0] = tick.x0[0:3]
            h_lin = states[:N, 3:6]
            h_ang = states[:, 6:9]
            h_ang[0] = tick.x0[6:9]
            idx = np.minimum(np.floor(np.arange(N) + tau + 1e-9).astype(int), N - 1)
            if s.force_linearization == "interpolated":  # the previous forces over this tick's knot intervals
                nxt = np.minimum(idx + 1, N - 1)
                frac = np.clip(np.arange(N) + tau - idx, 0.0, 1.0)[:, None, None]
                forces = (1.0 - frac) * prev.forces[idx] + frac * prev.forces[nxt]
            else:
                forces = prev.forces[idx].copy()
            act = tick.contacts.active
            missing = act & (forces[..., 2] <= 1e-6)
            forces[missing] = nominal[missing]
            u_s = prev.u_s[idx].copy()
            delta = np.zeros((S, 2))
            for sidx, fidx in enumerate(tick.contacts.slot_footstep):
                if fidx >= 0 and int(fidx) in self.step_adjustments:
                    delta[sidx] = self.step_adjustments[int(fidx)]
            states[0] = tick.x0
            if s.force_linearization != "shifted":
                forces = self._momentum_forces(forces, act, states[:, 3:6], tick)
            if self._wants_initvals():
                self._warm = self.qp.pack(
                    QPSolutionView(
                        states=states,
                        forces=forces * act[:, :, None],
                        u_s=u_s,
                        delta=delta,
                        slack_lyapunov=np.zeros(self.qp.layout.n_lyap),
                        slack_eta=np.zeros(self.qp.layout.n_eta_slack),
                    )
                )
        return Linearization(com=com, forces=forces, delta=delta, h_ang=h_ang, h_lin=h_lin, u_s=u_s, eta_planes=self._eta_planes)

    def _fallback_forces(self, t: float, u_t: np.ndarray, active: np.ndarray, cap: np.ndarray | None = None) -> np.ndarray:
        """Forces when the QP gave nothing usable (world, (P, 3) [N]).

        The previous plan shifted to time t while it still covers t and carries
        the weight on the corners active now; otherwise u_t spread evenly over
        the active corners.  Either way clipped into the friction pyramids and
        to ``cap`` (per point, [N] on f_z; the tick's force cap) with the QP's bound.
        """
        s = self.settings
        forces = np.zeros((self.contacts.n_points, 3))
        if self._prev is not None and t - self._prev_t < s.horizon * s.dt:
            k = int(min(math.floor((t - self._prev_t) / s.dt + 1e-9), s.horizon - 1))
            forces = self._prev.forces[k] * active[:, None]
        if forces[:, 2].sum() < 0.5 * max(u_t[2], 0.0) and np.any(active):
            forces = np.zeros((self.contacts.n_points, 3))
            forces[active] = u_t / active.sum()
        fz = np.clip(forces[:, 2], s.f_min, s.f_max)
        if cap is not None:
            fz = np.minimum(fz, force_cap_bound(cap, s.f_min))
        forces[:, 2] = fz
        tang = np.linalg.norm(forces[:, 0:2], axis=1)
        limit = s.mu_bar * fz  # the disc |f_t| <= mu_bar f_z lies inside the pyramid for any yaw
        scale = np.where(tang > limit, limit / np.maximum(tang, 1e-12), 1.0)
        forces[:, 0:2] *= scale[:, None]
        return forces * active[:, None]
