"""The adaptive stable centroidal MPC as one convex QP per tick (docs/method.md section 3).

Decision vector (fixed layout for a run, world frame unless stated):

- ``x(k) = (c, h_l, h_w)`` for k = 1..N (x(0) is the measurement),
- ``f(k, j)`` [N], the P contact points (`acmpc.contacts`: e.g. the 4 corners of
  each of two soles, or one point per foot of a quadruped), k = 0..N-1,
- ``u_s(k)`` [N], the MPC's correction to the adaptive law, k = 0..N-1,
- ``delta(s)`` [m], adjustment of the s-th upcoming footstep in its own
  (yawed) frame, s = 0..S-1,
- slacks of the Lyapunov and angular-momentum constraints (>= 0).

The prediction is forward Euler with step ``dt``; the torque
``(p_j - c) x f_j`` is bilinear and is linearised around a point
(``Linearization``), normally the previous solution shifted by one tick.
Inactive corners keep their columns (the pattern is fixed) with zero
coefficients in the dynamics, so the regulariser drives them to zero and the
controller never applies them.

The builder (`MpcQP.build`) returns a `qpsolvers.Problem`; it imports no
solver.  `nonlinear_residuals` evaluates the exact (un-linearised)
constraints, used by the tests to check every linearisation against finite
differences and by the controller to report true margins.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field

import numpy as np
import qpsolvers

from .adaptation import AdaptiveGains
from .exceptions import ConfigError
from .model import GRAVITY, cross
from .sparse import SparsePattern
from .validation import is_number, vector

ETA_REFERENCES = ("turn", "zero")
MU_MAX = 10.0  # the largest friction coefficient a config may give (real ground-foot pairs: about 0.3-1.2)
ETA_TANGENTS = ("predicted", "measured")
FORCE_LINEARIZATIONS = ("shifted", "momentum", "interpolated")  # `MpcSettings.force_linearization`
INF = np.inf


# friction-pyramid rows of one corner as cos(yaw) * _PYR_COS + sin(yaw) * _PYR_SIN - mu_bar * _PYR_NORMAL
_PYR_COS = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
_PYR_SIN = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
_PYR_NORMAL = np.array([[0.0, 0.0, 1.0]] * 4)


class ConstraintScope(enum.Enum):
    """Where the Lyapunov / angular-momentum constraints are imposed."""

    OFF = "off"
    FIRST = "first"  # at k = 0 only (exact at the measured state)
    HORIZON = "horizon"  # every knot (linearised)


class EtaForm(enum.Enum):
    """Form of the angular-momentum contraction ||eta(k+1)|| <= max(||eta(k)||, alpha_bar)."""

    LINEARIZED = "linearized"  # tangent half-space of the ball at the linearisation point
    POLYHEDRAL = "polyhedral"  # inscribed box |eta_i| <= r / sqrt(3) (conservative)


def _enum(cls, value, name: str):
    if isinstance(value, cls):
        return value
    try:
        return cls(value)
    except ValueError:
        allowed = ", ".join(m.value for m in cls)
        raise ConfigError(name, f"got {value!r}, allowed: {allowed}") from None


def _pos_vec(value, n: int, name: str, allow_zero: bool = True) -> np.ndarray:
    return vector(value, n, name, lo=0.0, allow_lo=allow_zero)


@dataclass(frozen=True)
class MpcSettings:
    """MPC horizon, weights and constraint options.

    Units: dt [s]; weights are on [m] (z1, delta), [kg m^2/s] (eta), [N] (u_s,
    forces, force rate per knot); f_min/f_max [N] per corner; alpha_bar
    [kg m^2/s]; step bounds [m] in the footstep frame.
    """

    horizon: int = 10
    dt: float = 0.1
    rate_hz: float = 50.0
    mu: float = 0.7
    f_min: float = 0.0
    f_max: float = 1500.0
    w_z1: tuple[float, float, float] = (1.0e3, 1.0e3, 1.0e3)
    w_eta: tuple[float, float, float] = (10.0, 10.0, 10.0)
    w_step: tuple[float, float] = (1.0e4, 1.0e4)
    w_symmetry: tuple[float, float, float] = (1.0e-3, 1.0e-3, 1.0e-3)
    w_us: tuple[float, float, float] = (1.0, 1.0, 1.0)
    w_force_rate: float = 1.0e-3
    w_slack_lyapunov: float = 1.0e3
    w_slack_eta: float = 1.0e3
    hessian_floor: float = 1.0e-6
    lyapunov: str = "first"
    eta: str = "first"
    eta_form: str = "linearized"
    # where the linearised form's tangent plane of ||eta(1)|| <= r touches the ball: along the previous
    # solution's eta(1) ("predicted", the real-time iteration's point) or along the measured eta(0) ("measured")
    eta_tangent: str = "predicted"
    # extra tangent planes of the same ball along the directions of the last ``eta_memory`` ticks' planned eta(1)
    # (`Linearization.eta_planes`): each is an outer bound of the ball as valid as the first, and together they keep
    # eta(1) from turning across the single plane (0: the single plane; the linearised form only)
    eta_memory: int = 0
    # the forces the bilinear torque is linearised at: the previous solution's, shifted to this tick's knots, with the
    # weight spread evenly over a corner it had no force on ("shifted"); or those with each knot's sum set to the
    # shifted plan's linear-momentum rate ("momentum": a contact that enters a knot does not add to the weight); or
    # the previous forces averaged over this tick's knot intervals, then with those sums ("interpolated")
    force_linearization: str = "shifted"
    alpha_bar: float = 0.3
    eta_reference: str = "turn"  # "turn": eta = h_w - (0, 0, I_zz heading_rate) (the commanded turn); "zero": eta = h_w
    # (x, y) [m]: y for the left foot (- = inwards), mirrored for the right; no inward adjustment by default: a foot
    # moved 5 cm inwards brought Talos' ankles together under heavy boxes (sims/CAMPAIGN.md, the legs)
    step_lower: tuple[float, float] = (-0.1, 0.0)
    step_upper: tuple[float, float] = (0.1, 0.3)  # 30 cm outwards: a sideways push needs the wide catching step (sims/CAMPAIGN.md)
    predict_with_theta_hat: bool = True
    sqp_iterations: int = 1
    step_slots: int = 3
    time_budget_ms: float = 0.0  # [ms] a tick whose build + solve takes longer falls back (0: no budget)
    # joint-torque rows (`LimbTorque`): at the first ``limb_torque_knots`` knots each stance limb's joint
    # torques, linear in its points' forces, stay within the bounds the plant gives (`TickInput.limb_torque`);
    # ``limb_torque_joints`` rows per limb (its joint count; 0: no rows; set by the plant's setup)
    limb_torque_knots: int = 1
    limb_torque_joints: int = 0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if isinstance(f.default, bool) and not isinstance(getattr(self, f.name), bool):
                raise ConfigError(f.name, f"expected true or false, got {getattr(self, f.name)!r}")
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool) or self.horizon < 2:
            raise ConfigError("horizon", f"must be an integer >= 2, got {self.horizon!r}")
        for name in ("dt", "rate_hz", "mu", "f_max", "hessian_floor", "w_slack_lyapunov", "w_slack_eta"):
            v = getattr(self, name)
            if not is_number(v) or v <= 0:
                raise ConfigError(name, f"must be a number > 0, got {v!r}")
        if self.mu > MU_MAX:
            raise ConfigError("mu", f"must be in (0, {MU_MAX:g}] (a friction coefficient), got {self.mu!r}")
        if not is_number(self.f_min) or not 0.0 <= self.f_min < self.f_max:
            raise ConfigError("f_min", f"must be a number with 0 <= f_min < f_max = {self.f_max!r} [N], got {self.f_min!r}")
        if not is_number(self.time_budget_ms) or self.time_budget_ms < 0:
            raise ConfigError("time_budget_ms", f"must be a number >= 0 [ms] (0: no budget), got {self.time_budget_ms!r}")
        if not is_number(self.alpha_bar) or self.alpha_bar < 0:
            raise ConfigError("alpha_bar", f"must be a number >= 0 [kg m^2/s], got {self.alpha_bar!r}")
        if not is_number(self.w_force_rate) or self.w_force_rate < 0:
            raise ConfigError("w_force_rate", f"must be a number >= 0, got {self.w_force_rate!r}")
        _pos_vec(self.w_z1, 3, "w_z1")
        _pos_vec(self.w_eta, 3, "w_eta")
        _pos_vec(self.w_step, 2, "w_step")
        _pos_vec(self.w_symmetry, 3, "w_symmetry")
        _pos_vec(self.w_us, 3, "w_us")
        try:
            lo = np.asarray(self.step_lower, float)
            hi = np.asarray(self.step_upper, float)
        except (TypeError, ValueError):
            lo = hi = np.full(1, np.nan)
        if lo.shape != (2,) or hi.shape != (2,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()) or np.any(lo > 0) or np.any(hi < 0):
            raise ConfigError("step_lower", f"need step_lower <= 0 <= step_upper (2 values each), got {self.step_lower!r}, {self.step_upper!r}")
        _enum(ConstraintScope, self.lyapunov, "lyapunov")
        _enum(ConstraintScope, self.eta, "eta")
        _enum(EtaForm, self.eta_form, "eta_form")
        if self.eta_reference not in ETA_REFERENCES:
            raise ConfigError("eta_reference", f"got {self.eta_reference!r}, allowed: {', '.join(ETA_REFERENCES)}")
        if self.eta_tangent not in ETA_TANGENTS:
            raise ConfigError("eta_tangent", f"got {self.eta_tangent!r}, allowed: {', '.join(ETA_TANGENTS)}")
        if self.force_linearization not in FORCE_LINEARIZATIONS:
            raise ConfigError("force_linearization", f"got {self.force_linearization!r}, allowed: {', '.join(FORCE_LINEARIZATIONS)}")
        if isinstance(self.eta_memory, bool) or not isinstance(self.eta_memory, int) or not 0 <= self.eta_memory <= 32:
            raise ConfigError("eta_memory", f"must be an integer in 0..32 (tangent planes kept from past ticks), got {self.eta_memory!r}")
        if isinstance(self.sqp_iterations, bool) or not isinstance(self.sqp_iterations, int) or self.sqp_iterations < 1:
            raise ConfigError("sqp_iterations", f"must be an integer >= 1, got {self.sqp_iterations!r}")
        for name in ("limb_torque_knots", "limb_torque_joints"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0 or (name == "limb_torque_knots" and not 1 <= v <= self.horizon):
                allowed = f"1..{self.horizon} (the horizon)" if name == "limb_torque_knots" else ">= 0"
                raise ConfigError(name, f"must be an integer in {allowed}, got {v!r}")
        if isinstance(self.step_slots, bool) or not isinstance(self.step_slots, int) or self.step_slots < 1:
            raise ConfigError("step_slots", f"must be an integer >= 1, got {self.step_slots!r}")
        if 1.0 / self.rate_hz > self.dt + 1e-12:
            raise ConfigError("rate_hz", f"the MPC period 1/rate_hz must not exceed the knot step dt={self.dt}, got rate {self.rate_hz}")

    @property
    def mu_bar(self) -> float:
        """Friction coefficient of the pyramid inscribed in the cone, mu / sqrt(2)."""
        return self.mu / np.sqrt(2.0)

    @property
    def lyapunov_scope(self) -> ConstraintScope:
        return ConstraintScope(self.lyapunov)

    @property
    def eta_scope(self) -> ConstraintScope:
        return ConstraintScope(self.eta)

    @property
    def eta_form_enum(self) -> EtaForm:
        return EtaForm(self.eta_form)


@dataclass
class HorizonContacts:
    """Contact data over the horizon, world frame.

    active (N, P) bool; nominal contact-point positions ``points`` (N, P, 3) [m] with
    every adjustable footstep at its desired location; ``yaw`` (N, P) [rad] of
    each point's surface; ``slot`` (N, P) int, the adjustable-footstep slot of the
    corner's footstep (-1: the foot is fixed on the ground or swinging);
    ``slot_yaw`` (S,) [rad]; ``slot_used`` (S,) bool; ``slot_footstep`` (S,)
    global footstep index (-1 if unused); ``slot_side`` (S,) +1 for a foot on the
    robot's left, -1 on its right (None: all left): the side the footstep-adjustment
    bounds open outwards.
    """

    active: np.ndarray
    points: np.ndarray
    yaw: np.ndarray
    slot: np.ndarray
    slot_yaw: np.ndarray
    slot_used: np.ndarray
    slot_footstep: np.ndarray
    slot_side: np.ndarray | None = None


@dataclass
class TickInput:
    """Everything the QP needs at one tick (world frame).

    x0 (9,) measured state; com_ref/vel_ref/acc_ref (N+1, 3) the reference at
    the knots; theta_hat (3,) [N]; payload_arm (N, 3) [m], p_theta - c at each
    knot; f_prev (P, 3) [N] the forces applied at the previous tick;
    hw_ref (N+1, 3) [kg m^2/s] the angular-momentum reference at the knots
    (eta = h_w - hw_ref; None: zero, the seed's eta = h_w); moment_hat (3,)
    [N m] an estimated external moment (`acmpc.attitude`; None: zero).
    """

    x0: np.ndarray
    com_ref: np.ndarray
    vel_ref: np.ndarray
    acc_ref: np.ndarray
    theta_hat: np.ndarray
    payload_arm: np.ndarray
    contacts: HorizonContacts
    f_prev: np.ndarray
    hw_ref: np.ndarray | None = None
    moment_hat: np.ndarray | None = None  # (3,) [N m] estimated external moment about the CoM, constant over the horizon
    force_cap: np.ndarray | None = None  # (P,) [N] per contact point: most normal force its limb can push (None: f_max)
    limb_torque: "LimbTorque | None" = None  # joint-torque bounds of the stance limbs (None: no such rows)

    def eta_ref(self) -> np.ndarray:
        """hw_ref as an (N+1, 3) array (zeros when not given)."""
        if self.hw_ref is None:
            return np.zeros_like(self.com_ref)
        return np.asarray(self.hw_ref, float)


@dataclass(frozen=True)
class LimbTorque:
    """Each contact surface's limb joint torques, linear in its points' forces (world frame).

    tau = tau_bias + B f with B f = sum_i jac[g, :, i] @ f_i over surface g's points i (in `MpcQP.groups`
    order); the plant gives ``lo`` = tau_min - tau_bias and ``hi`` = tau_max - tau_bias and the QP keeps
    lo <= B f <= hi.  ``jac`` (G, R, n, 3) [m] (rows of limbs with fewer than R joints are zero), ``lo``,
    ``hi`` (G, R) [N m]; ``valid`` (G,) bool: rows given for this surface (a limb in stance now; its rows
    hold while it stays on that footstep).  Quasi-static: the limb's own acceleration is not in it
    (keep a margin)."""

    jac: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    valid: np.ndarray


@dataclass
class Linearization:
    """Point around which the bilinear terms are linearised.

    com (N, 3) [m] (com[0] must be the measured CoM), forces (N, P, 3) [N],
    delta (S, 2) [m], h_ang (N+1, 3), h_lin (N, 3) and u_s (N, 3) (for the
    whole-horizon Lyapunov constraint).
    """

    com: np.ndarray
    forces: np.ndarray
    delta: np.ndarray
    h_ang: np.ndarray
    h_lin: np.ndarray
    u_s: np.ndarray
    # (M, 3) unit directions, newest last, of further tangent planes d' eta(1) <= r of the eta ball
    # (`MpcSettings.eta_memory`): the directions of past ticks' planned eta(1); any unit direction bounds the ball
    eta_planes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @classmethod
    def at(cls, view: "QPSolutionView") -> "Linearization":
        """The linearisation at a solution (what an SQP iteration re-linearises around)."""
        N = view.forces.shape[0]
        return cls(
            com=view.states[:N, 0:3].copy(),
            forces=view.forces.copy(),
            delta=view.delta.copy(),
            h_ang=view.states[:, 6:9].copy(),
            h_lin=view.states[:N, 3:6].copy(),
            u_s=view.u_s.copy(),
        )


def skew(v: np.ndarray) -> np.ndarray:
    """S(v) with S(v) y = v x y; v (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v)
    out = np.zeros(v.shape[:-1] + (3, 3))
    _write_skew(out, v)
    return out


def _write_skew(out: np.ndarray, v: np.ndarray) -> None:
    """out[...] = S(v) off the diagonal (out (..., 3, 3), v (..., 3)); the diagonal is left as it is."""
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]


def yaw_planar(yaw: np.ndarray) -> np.ndarray:
    """R(yaw) E: the world displacement of a footstep frame (dx, dy) shift, (..., 3, 2)."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(np.shape(yaw) + (3, 2))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    return out


@dataclass(frozen=True)
class Layout:
    """Index layout of the decision vector and of the constraint rows."""

    N: int
    S: int
    n_lyap: int
    n_eta_slack: int
    n_eta_rows: int
    P: int  # contact points
    n_limb_rows: int = 0  # joint-torque rows (knots x surfaces x 2 x joints per limb)

    @property
    def off_f(self) -> int:
        return 9 * self.N

    @property
    def off_u(self) -> int:
        return self.off_f + 3 * self.P * self.N

    @property
    def off_d(self) -> int:
        return self.off_u + 3 * self.N

    @property
    def off_sv(self) -> int:
        return self.off_d + 2 * self.S

    @property
    def off_se(self) -> int:
        return self.off_sv + self.n_lyap

    @property
    def n(self) -> int:
        return self.off_se + self.n_eta_slack

    def x(self, k, i) -> np.ndarray:
        """Column of state component i (0..8) at knot k (1..N)."""
        return 9 * (np.asarray(k) - 1) + np.asarray(i)

    def f(self, k, j, a) -> np.ndarray:
        return self.off_f + (np.asarray(k) * self.P + np.asarray(j)) * 3 + np.asarray(a)

    def u(self, k, a) -> np.ndarray:
        return self.off_u + 3 * np.asarray(k) + np.asarray(a)

    def d(self, s, b) -> np.ndarray:
        return self.off_d + 2 * np.asarray(s) + np.asarray(b)

    # equality rows: dynamics 9N, then u_s definitions 3N
    @property
    def n_eq(self) -> int:
        return 12 * self.N

    def dyn_row(self, k, i) -> np.ndarray:
        return 9 * np.asarray(k) + np.asarray(i)

    def us_row(self, k, a) -> np.ndarray:
        return 9 * self.N + 3 * np.asarray(k) + np.asarray(a)

    # inequality rows: pyramids 4PN, Lyapunov n_lyap, eta n_eta_rows
    @property
    def off_lyap_row(self) -> int:
        return 4 * self.P * self.N

    @property
    def off_eta_row(self) -> int:
        return self.off_lyap_row + self.n_lyap

    @property
    def off_limb_row(self) -> int:
        return self.off_eta_row + self.n_eta_rows

    @property
    def n_in(self) -> int:
        return self.off_limb_row + self.n_limb_rows


@dataclass
class ReducedQP:
    """The problem handed to the solver, and which layout columns it keeps.

    ``cols`` lists the kept full-layout columns in the solver's order (stage
    by stage: f(k), u_s(k), x(k+1) for k = 0..N-1, then the footstep
    adjustments and slacks), so variable i of the problem is layout column
    ``cols[i]``.
    """

    problem: qpsolvers.Problem
    cols: np.ndarray  # (n_reduced,) int, full-layout column of each problem variable
    n_full: int
    pattern: bytes | None = None  # equal only for equal sparsity patterns (the schedule): `QPBackend.solve`'s token

    @property
    def keep(self) -> np.ndarray:
        """(n_full,) bool: the layout columns the problem keeps."""
        mask = np.zeros(self.n_full, bool)
        mask[self.cols] = True
        return mask

    def expand(self, x: np.ndarray) -> np.ndarray:
        """Full-layout decision vector (dropped entries zero)."""
        z = np.zeros(self.n_full)
        z[self.cols] = x
        return z

    def restrict(self, z: np.ndarray) -> np.ndarray:
        """Full-layout vector -> this problem's variables (for warm starts)."""
        return z[self.cols]


@dataclass
class QPSolutionView:
    """A QP solution unpacked into named arrays (world frame)."""

    states: np.ndarray  # (N+1, 9), states[0] = x0
    forces: np.ndarray  # (N, P, 3)
    u_s: np.ndarray  # (N, 3)
    delta: np.ndarray  # (S, 2)
    slack_lyapunov: np.ndarray
    slack_eta: np.ndarray


_OPTIONAL_INPUTS = frozenset({"tick.hw_ref", "tick.moment_hat", "tick.force_cap", "tick.contacts.slot_side"})  # None allowed


class MpcQP:
    """Builds the tick's QP with a fixed sparsity pattern (no solver inside)."""

    def __init__(self, settings: MpcSettings, gains: AdaptiveGains, mass: float, groups: tuple[tuple[int, ...], ...]):
        """``groups``: the contact-point indices of each surface (`acmpc.contacts.ContactSet.groups`),
        numbered 0..P-1 surface after surface; the corner-symmetry cost acts within a surface."""
        self.settings = settings
        self.gains = gains
        self.mass = float(mass)
        self.groups = tuple(tuple(int(j) for j in g) for g in groups)
        P = sum(len(g) for g in self.groups)
        if sorted(j for g in self.groups for j in g) != list(range(P)) or not P:
            raise ConfigError("contacts", f"groups must number the points 0..P-1 once each, got {groups!r}")
        self.n_points = P
        N, S = settings.horizon, settings.step_slots
        ly = settings.lyapunov_scope
        et = settings.eta_scope
        n_lyap = {ConstraintScope.OFF: 0, ConstraintScope.FIRST: 1, ConstraintScope.HORIZON: N}[ly]
        n_eta = {ConstraintScope.OFF: 0, ConstraintScope.FIRST: 1, ConstraintScope.HORIZON: N}[et]
        eta_rows_first = self._eta_first_rows(settings)
        n_eta_rows = 0 if n_eta == 0 else eta_rows_first + (N - 1 if et is ConstraintScope.HORIZON else 0)
        self.limb_rows = R = settings.limb_torque_joints
        self.limb_knots = settings.limb_torque_knots if R else 0
        sizes = {len(g) for g in self.groups}
        if R and len(sizes) != 1:
            raise ConfigError("limb_torque_joints", f"joint-torque rows need surfaces of equal point counts, got {sorted(sizes)}")
        self.group_size = sizes.pop()
        n_limb = 2 * R * len(self.groups) * self.limb_knots
        self.layout = L = Layout(N=N, S=S, n_lyap=n_lyap, n_eta_slack=n_eta, n_eta_rows=n_eta_rows, P=P, n_limb_rows=n_limb)
        self.k1 = gains.k1_vec
        self.k2 = gains.k2_vec
        self.beta = gains.beta_vec
        self._build_patterns()
        self._hessian_pattern()
        # stage order of the columns: f(k), u_s(k), x(k+1) for k = 0..N-1, then delta and slacks
        key = np.full(L.n, N + 1.0)
        kk = np.arange(N)
        key[L.x(kk[:, None] + 1, np.arange(9))] = kk[:, None] + 0.7
        key[L.f(kk[:, None, None], np.arange(P)[None, :, None], np.arange(3))] = kk[:, None, None] + 0.1
        key[L.u(kk[:, None], np.arange(3))] = kk[:, None] + 0.3
        self._col_order = np.argsort(key, kind="stable")
        self._a_row_order = self._A.row_order(key)
        self._g_row_order = self._G.row_order(key)
        diag = np.eye(3, dtype=bool)
        self._skew_diag_mask = np.broadcast_to(diag, (N, P, 3, 3)).copy()  # structural zeros of S(a)
        self._all_eq_rows = np.ones(L.n_eq, bool)
        self._ix_com = L.x(np.arange(1, N + 1)[:, None], np.arange(3))  # (N, 3) columns of c(1..N)
        self._ix_f0 = L.f(0, np.arange(P)[:, None], np.arange(3))  # (P, 3) columns of f(0)
        self._w_z1 = np.asarray(settings.w_z1, float)
        self._ix_hw = L.x(np.arange(1, N + 1)[:, None], 6 + np.arange(3))  # (N, 3) columns of h_w(1..N)
        self._w_eta = np.asarray(settings.w_eta, float)
        self._q_const = np.zeros(L.n)
        self._q_const[L.off_sv : L.off_sv + L.n_lyap] = settings.w_slack_lyapunov
        self._q_const[L.off_se : L.off_se + L.n_eta_slack] = settings.w_slack_eta
        self._reduction_cache: dict[bytes, tuple] = {}
        # what, besides the schedule key, fixes the reduced matrices' patterns (the backend's pattern token)
        self._pattern_prefix = repr((L, self.groups)).encode() + b"|"
        self._hessian_active: bytes | None = None  # the schedule P's values were last written for
        self._p_reduced: tuple | None = None  # ((reduction key, P's schedule), reduced P) of the last build
        self._w_rate0 = np.zeros(P)
        self._mu_bar = settings.mu_bar
        self._schedule_key: bytes | None = None  # `_schedule_terms`: the schedule G's pyramids were written for
        self._a_schedule_key: bytes | None = None  # `_fill`: the active corners A's force-sum blocks were written for
        self._schedule_value: tuple[np.ndarray, ...] = ()
        self._polyhedral = settings.eta_form_enum is EtaForm.POLYHEDRAL
        self._tangent_measured = settings.eta_tangent == "measured"

    # ------------------------------------------------------------------ pattern
    def _build_patterns(self) -> None:
        L = self.layout
        N, S = L.N, L.S
        A = SparsePattern((L.n_eq, L.n))
        k_all = np.arange(N)
        k_pos = np.arange(1, N)
        i9 = np.arange(9)
        a3 = np.arange(3)
        j8 = np.arange(L.P)
        # x(k+1) - x(k) - ...
        A.add("x_next", L.dyn_row(k_all[:, None], i9), L.x(k_all[:, None] + 1, i9))
        A.add("x_prev", L.dyn_row(k_pos[:, None], i9), L.x(k_pos[:, None], i9))
        A.add("c_hl", L.dyn_row(k_pos[:, None], a3), L.x(k_pos[:, None], 3 + a3))
        A.add("hl_f", L.dyn_row(k_all[:, None, None], 3 + a3[None, None, :]), L.f(k_all[:, None, None], j8[None, :, None], a3))
        A.add(
            "hw_f",
            L.dyn_row(k_all[:, None, None, None], 6 + a3[None, None, :, None]),
            L.f(k_all[:, None, None, None], j8[None, :, None, None], a3[None, None, None, :]),
        )
        A.add("hw_c", L.dyn_row(k_pos[:, None, None], 6 + a3[None, :, None]), L.x(k_pos[:, None, None], a3[None, None, :]))
        s_all = np.arange(S)
        b2 = np.arange(2)
        A.add(
            "hw_d",
            L.dyn_row(k_all[:, None, None, None], 6 + a3[None, None, :, None]),
            L.d(s_all[None, :, None, None], b2[None, None, None, :]),
        )
        A.add("us_self", L.us_row(k_all[:, None], a3), L.u(k_all[:, None], a3))
        A.add("us_f", L.us_row(k_all[:, None, None], a3[None, None, :]), L.f(k_all[:, None, None], j8[None, :, None], a3))
        A.add("us_c", L.us_row(k_pos[:, None], a3), L.x(k_pos[:, None], a3))
        A.add("us_hl", L.us_row(k_pos[:, None], a3), L.x(k_pos[:, None], 3 + a3))
        A.finalize()
        A.set("x_next", 1.0)
        A.set("x_prev", -1.0)
        A.set("c_hl", -self.settings.dt / self.mass)
        A.set("us_self", 1.0)
        A.set("us_c", np.broadcast_to(-self.mass * self.k1 * self.k2, (N - 1, 3)))
        A.set("us_hl", np.broadcast_to(-(self.k1 + self.k2), (N - 1, 3)))
        self._A = A

        G = SparsePattern((L.n_in, L.n))
        r4 = np.arange(4)
        G.add(
            "pyramid",
            (4 * (k_all[:, None, None, None] * L.P + j8[None, :, None, None]) + r4[None, None, :, None]),
            L.f(k_all[:, None, None, None], j8[None, :, None, None], a3[None, None, None, :]),
        )
        if L.n_lyap:
            G.add("lyap_u0", L.off_lyap_row, L.u(0, a3))
            G.add("lyap_slack", L.off_lyap_row + np.arange(L.n_lyap), L.off_sv + np.arange(L.n_lyap))
            if L.n_lyap > 1:
                rows = L.off_lyap_row + k_pos[:, None]
                G.add("lyap_c", rows, L.x(k_pos[:, None], a3))
                G.add("lyap_hl", rows, L.x(k_pos[:, None], 3 + a3))
                G.add("lyap_u", rows, L.u(k_pos[:, None], a3))
        if L.n_eta_rows:
            first_rows = self._eta_first_rows(self.settings)
            r_first = L.off_eta_row + np.arange(first_rows)
            G.add("eta_first", r_first[:, None], L.x(1, 6 + a3)[None, :])
            G.add("eta_first_slack", r_first, L.off_se)
            if L.n_eta_slack > 1:
                rows = L.off_eta_row + first_rows + np.arange(N - 1)
                G.add("eta_next", rows[:, None], L.x(k_pos[:, None] + 1, 6 + a3))
                G.add("eta_prev", rows[:, None], L.x(k_pos[:, None], 6 + a3))
                G.add("eta_slack", rows, L.off_se + k_pos)
        if L.n_limb_rows:  # rows (k, g, +-, joint) on the forces f(k) of surface g's points
            R, K, n_g = self.limb_rows, self.limb_knots, self.group_size
            grp = np.array(self.groups)  # (G, n_g)
            rows = L.off_limb_row + np.arange(L.n_limb_rows).reshape(K, len(self.groups), 2 * R)
            G.add("limb", rows[:, :, :, None, None],
                  L.f(np.arange(K)[:, None, None, None, None], grp[None, :, None, :, None], np.arange(3)))
        G.finalize()
        if L.n_lyap:
            G.set("lyap_slack", -1.0)
        if L.n_eta_rows:
            G.set("eta_first_slack", -1.0)
            if L.n_eta_slack > 1:
                G.set("eta_slack", -1.0)
        self._G = G

    @staticmethod
    def _eta_first_rows(settings: MpcSettings) -> int:
        """Rows of the first knot's eta constraint: the inscribed box's 6, or the tangent plane and its remembered ones."""
        return 6 if settings.eta_form_enum is EtaForm.POLYHEDRAL else 1 + settings.eta_memory

    def _hessian_pattern(self) -> None:
        """P of 1/2 z'Pz: weights, corner symmetry and the force-rate coupling.

        Everything but the force-rate term is constant over a run; the rate
        term couples f(k, j) and f(k-1, j) only when the corner is active at
        both knots, so its values (not its pattern) change with the schedule.
        """
        s = self.settings
        L = self.layout
        N, S = L.N, L.S
        P = SparsePattern((L.n, L.n))
        diag = np.full(L.n, s.hessian_floor)
        k1n = np.arange(1, N + 1)
        a3 = np.arange(3)
        diag[L.x(k1n[:, None], a3)] += 2.0 * np.asarray(s.w_z1, float)
        diag[L.x(k1n[:, None], 6 + a3)] += 2.0 * np.asarray(s.w_eta, float)
        diag[L.u(np.arange(N)[:, None], a3)] += 2.0 * np.asarray(s.w_us, float)
        diag[L.d(np.arange(S)[:, None], np.arange(2))] += 2.0 * np.asarray(s.w_step, float)
        kk = np.arange(N)
        j8 = np.arange(L.P)
        self._fidx = fidx = L.f(kk[:, None, None], j8[None, :, None], a3[None, None, :])  # (N, P, 3)
        # corner symmetry: |1/g sum f - f_v|^2 per surface of g points -> 2 Q (I - 11'/g) per component
        wsym = np.asarray(s.w_symmetry, float)
        size = np.zeros(L.P)
        for g in self.groups:
            size[list(g)] = len(g)
        diag[fidx] += 2.0 * wsym * (1.0 - 1.0 / size)[None, :, None]
        self._diag_const = diag
        P.add("diag", np.arange(L.n), np.arange(L.n))
        if N > 1:
            lo = fidx[1:].ravel()
            hi = fidx[:-1].ravel()
            P.add("rate_lo", lo, hi)
            P.add("rate_hi", hi, lo)
        pairs = [(p, q, len(g)) for g in self.groups for p in g for q in g if p != q]  # within a surface
        if pairs:
            pp = np.array([p for p, _, _ in pairs])
            qq = np.array([q for _, q, _ in pairs])
            rows = L.f(kk[:, None, None], pp[None, :, None], a3)
            cols = L.f(kk[:, None, None], qq[None, :, None], a3)
            P.add("sym", rows, cols)
        P.finalize()
        if pairs:
            gsize = np.array([g for _, _, g in pairs], float)
            P.set("sym", np.broadcast_to(-2.0 * wsym[None, None, :] / gsize[None, :, None], (N, len(pairs), 3)))
        self._Ppat = P

    def _hessian(self, active: np.ndarray) -> np.ndarray:
        """Write P's values for this tick's schedule; return the rate weight of knot 0 per corner (for q).

        P depends only on which corners are active: written again only when that changed."""
        key = active.tobytes()
        if key == self._hessian_active:
            return self._w_rate0
        self._hessian_active = key
        wr = self.settings.w_force_rate
        N = self.layout.N
        act = active.astype(float)
        w = np.empty((N, self.layout.P))
        w[0] = wr * act[0]
        w[1:] = wr * act[1:] * act[:-1]  # only between knots where the corner is active at both
        diag = self._diag_const.copy()
        rate_diag = 2.0 * w.copy()
        rate_diag[:-1] += 2.0 * w[1:]
        diag[self._fidx] += rate_diag[:, :, None]
        P = self._Ppat
        P.set("diag", diag)
        if N > 1:
            off = np.broadcast_to((-2.0 * w[1:])[:, :, None], (N - 1, self.layout.P, 3))
            P.set("rate_lo", off)
            P.set("rate_hi", off)
        self._w_rate0 = w[0].copy()
        return self._w_rate0

    # ------------------------------------------------------------------ build
    def check_inputs(self, tick: TickInput, lin: Linearization) -> None:
        """Raise ValueError naming the first field of ``tick`` or ``lin`` whose shape is not this QP's
        (N knots, P contact points, S footstep slots; see `TickInput`, `HorizonContacts`, `Linearization`)."""
        L = self.layout
        N, P, S = L.N, L.P, L.S
        con = tick.contacts
        fields = (
            ("tick.x0", tick.x0, (9,)), ("tick.com_ref", tick.com_ref, (N + 1, 3)), ("tick.vel_ref", tick.vel_ref, (N + 1, 3)),
            ("tick.acc_ref", tick.acc_ref, (N + 1, 3)), ("tick.theta_hat", tick.theta_hat, (3,)),
            ("tick.payload_arm", tick.payload_arm, (N, 3)), ("tick.f_prev", tick.f_prev, (P, 3)),
            ("tick.hw_ref", tick.hw_ref, (N + 1, 3)), ("tick.moment_hat", tick.moment_hat, (3,)),
            ("tick.force_cap", tick.force_cap, (P,)),
            ("tick.contacts.active", con.active, (N, P)), ("tick.contacts.points", con.points, (N, P, 3)),
            ("tick.contacts.yaw", con.yaw, (N, P)), ("tick.contacts.slot", con.slot, (N, P)),
            ("tick.contacts.slot_yaw", con.slot_yaw, (S,)), ("tick.contacts.slot_used", con.slot_used, (S,)),
            ("tick.contacts.slot_footstep", con.slot_footstep, (S,)), ("tick.contacts.slot_side", con.slot_side, (S,)),
            ("lin.com", lin.com, (N, 3)), ("lin.forces", lin.forces, (N, P, 3)), ("lin.delta", lin.delta, (S, 2)),
            ("lin.h_ang", lin.h_ang, (N + 1, 3)), ("lin.h_lin", lin.h_lin, (N, 3)), ("lin.u_s", lin.u_s, (N, 3)),
        )
        for name, value, shape in fields:
            if value is None:
                if name in _OPTIONAL_INPUTS:
                    continue  # None: its default
                raise ValueError(f"{name}: expected an array of shape {shape}, got None")
            got = getattr(value, "shape", None)
            if got is None:
                got = np.shape(value)
            if tuple(got) != shape:
                raise ValueError(f"{name}: expected shape {shape} (N = {N} knots, P = {P} contact points, S = {S} footstep "
                                 f"slots), got {tuple(got)}")
        planes = getattr(lin.eta_planes, "shape", None) or np.shape(lin.eta_planes)
        if len(planes) != 2 or planes[1] != 3:
            raise ValueError(f"lin.eta_planes: expected shape (M, 3) (unit directions), got {tuple(planes)}")

    def build(self, tick: TickInput, lin: Linearization, validate: bool = True) -> "ReducedQP":
        """The tick's QP with the inactive corners' forces (and unused footstep slots) removed.

        Solvers factor what they are given, explicit zeros included: the
        reduced problem is 2-3x faster to solve than the fixed-layout one.
        The reduced matrices are assembled straight from the value blocks;
        which rows and columns they keep depends only on the contact schedule
        and is cached on it.  Inputs of the wrong shape raise ValueError naming the field (`check_inputs`,
        about 5 us; ``validate=False`` skips it for a caller that makes its inputs itself, as the controller does).
        """
        if validate:
            self.check_inputs(tick, lin)
        q, h, b, lb, ub = self._fill(tick, lin)
        key, cols, g_rows, a_rows, drop = self._reduction(tick.contacts, self._limb_keep(tick))
        if self._p_reduced is None or self._p_reduced[0] != (key, self._hessian_active):
            # P's values change only with the schedule (`_hessian`): the reduced P is reused until then
            self._p_reduced = ((key, self._hessian_active), self._Ppat.submatrix(cols, cols, key=key))
        problem = qpsolvers.Problem(
            self._p_reduced[1],
            q[cols],
            self._G.submatrix(g_rows, cols, key=key),
            h[g_rows],
            self._A.submatrix(a_rows, cols, drop, key=key),
            b[a_rows],
            lb[cols],
            ub[cols],
        )
        return ReducedQP(problem=problem, cols=cols, n_full=self.layout.n, pattern=self._pattern_prefix + key)

    def pattern(self, contacts: HorizonContacts, limb_torque: "LimbTorque | None" = None) -> bytes:
        """The token `build` gives the problem of a tick with these contacts and joint-torque bounds
        (`ReducedQP.pattern`), without building it."""
        return self._pattern_prefix + self._reduction(contacts, self._limb_keep_of(contacts, limb_torque))[0]

    def _limb_keep(self, tick: TickInput) -> np.ndarray | None:
        """`_limb_keep_of` for this tick's contacts and joint-torque bounds."""
        return self._limb_keep_of(tick.contacts, tick.limb_torque)

    def _limb_keep_of(self, con: HorizonContacts, lt: "LimbTorque | None") -> np.ndarray | None:
        """(K, G) bool: the joint-torque rows this tick keeps (a surface with rows, in contact on the footstep
        it stands on now); None without rows."""
        if not self.layout.n_limb_rows:
            return None
        keep = np.zeros((self.limb_knots, len(self.groups)), bool)
        if lt is not None:
            first = np.array([g[0] for g in self.groups])
            K = self.limb_knots
            keep[:] = np.asarray(lt.valid, bool)[None, :] & con.active[:K, first] & (con.slot[:K, first] < 0)
        return keep

    def _reduction(self, con: HorizonContacts, limb_keep: np.ndarray | None = None) -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """(key, kept columns, kept inequality rows, equality rows, structural zeros of A) for a schedule (cached)."""
        key = con.active.tobytes() + con.slot.astype(np.int64).tobytes() + np.asarray(con.slot_used, bool).tobytes()
        if limb_keep is not None:
            key += b"L" + limb_keep.tobytes()
        hit = self._reduction_cache.get(key)
        if hit is not None:
            return hit
        L = self.layout
        keep = np.ones(L.n, bool)
        keep[self._fidx] = con.active[:, :, None]
        keep[L.d(np.arange(L.S)[:, None], np.arange(2))] = np.asarray(con.slot_used, bool)[:, None]
        rows = np.ones(L.n_in, bool)
        rows[: 4 * L.P * L.N] = np.repeat(con.active.ravel(), 4)
        if L.n_limb_rows:
            keep_rows = np.zeros(1, bool) if limb_keep is None else limb_keep
            rows[L.off_limb_row :] = np.repeat(np.broadcast_to(keep_rows, (self.limb_knots, len(self.groups))).ravel(), 2 * self.limb_rows)
        cols = self._col_order[keep[self._col_order]]
        g_rows = self._g_row_order[rows[self._g_row_order]]
        on_slot = np.zeros((L.N, L.S), bool)
        kk, jj = np.nonzero(con.slot >= 0)
        on_slot[kk, con.slot[kk, jj]] = True
        drop = {
            "hw_f": self._skew_diag_mask,
            "hw_c": self._skew_diag_mask[0, 0][None].repeat(L.N - 1, 0),
            "hw_d": np.broadcast_to(~on_slot[:, :, None, None], (L.N, L.S, 3, 2)),
        }
        hit = (key, cols, g_rows, self._a_row_order, drop)
        if len(self._reduction_cache) > 1024:
            self._reduction_cache.clear()
        self._reduction_cache[key] = hit
        return hit

    def build_full(self, tick: TickInput, lin: Linearization) -> qpsolvers.Problem:
        """The QP on the fixed layout: ``min 1/2 z'Pz + q'z  s.t.  Gz <= h, Az = b, lb <= z <= ub``."""
        self.check_inputs(tick, lin)
        q, h, b, lb, ub = self._fill(tick, lin)
        return qpsolvers.Problem(self._Ppat.matrix(), q, self._G.matrix(), h, self._A.matrix(), b, lb, ub)

    def _fill(self, tick: TickInput, lin: Linearization) -> tuple[np.ndarray, ...]:
        """Write this tick's values into the patterns of P, A, G; return (q, h, b, lb, ub)."""
        s = self.settings
        L = self.layout
        N, S, P = L.N, L.S, L.P
        m, dt = self.mass, s.dt
        k1, k2 = self.k1, self.k2
        con = tick.contacts
        act = con.active.astype(float)  # (N, P)
        theta_p = tick.theta_hat if s.predict_with_theta_hat else np.zeros(3)
        x0 = tick.x0
        c0, hl0, hw0 = x0[0:3], x0[3:6], x0[6:9]

        # linearisation of (p_j - c) x f_j
        dslot = con.slot
        has_slot = dslot >= 0
        any_slot = bool(has_slot.any())
        shift_bar = np.zeros((N, P, 3))  # R E delta_bar at slotted corners, else 0
        if any_slot:
            planar = yaw_planar(con.slot_yaw)  # (S, 3, 2)
            shift = np.einsum("sab,sb->sa", planar, lin.delta)  # (S, 3)
            shift_bar[has_slot] = shift[dslot[has_slot]]
        p_bar = con.points + shift_bar
        a_bar = p_bar - lin.com[:, None, :]  # (N, P, 3)
        f_bar = lin.forces * act[:, :, None]

        A = self._A
        act_key = con.active.tobytes()
        if act_key != self._a_schedule_key:  # blocks that depend only on which corners are active
            A.set("hl_f", np.broadcast_to((-dt * act)[:, :, None], (N, P, 3)))
            A.set("us_f", np.broadcast_to(-act[:, :, None], (N, P, 3)))
            self._a_schedule_key = act_key
        _write_skew(A.block("hw_f").reshape(N, P, 3, 3), (-dt * act)[:, :, None] * a_bar)  # -dt act S(a_bar)
        f_sum = f_bar.sum(axis=1)  # (N, 3) (inactive already zero)
        _write_skew(A.block("hw_c").reshape(N - 1, 3, 3), -dt * f_sum[1:])  # -dt sum_j S(f_bar)
        # delta coupling: + dt * sum_{j on slot s} S(f_bar_j) R_s E = dt [F_s x (R_s e_x), F_s x (R_s e_y)]
        hw_d = A.block("hw_d").reshape(N, S, 3, 2)
        if any_slot:
            onehot = (dslot[:, :, None] == np.arange(S)).astype(float)  # (N, P, S), zero where no slot
            f_slot = dt * np.einsum("kjs,kja->ksa", onehot, f_bar)  # (N, S, 3)
            hw_d[..., 0] = cross(f_slot, planar[None, :, :, 0])
            hw_d[..., 1] = cross(f_slot, planar[None, :, :, 1])
        else:
            hw_d[:] = 0.0

        b = np.zeros(L.n_eq)
        dyn = b[: 9 * N].reshape(N, 9)
        dyn[:, 3:6] = dt * (m * GRAVITY + theta_p)
        # torque of the estimated payload (p_theta - c) x theta, arm held constant per knot
        dyn[:, 6:9] = dt * cross(tick.payload_arm, theta_p)
        if tick.moment_hat is not None:
            dyn[:, 6:9] += dt * np.asarray(tick.moment_hat, float)
        # constant of the bilinear linearisation: dt * sum_j S(f_bar) (R E delta_bar - c_bar)
        dyn[:, 6:9] += dt * cross(f_bar, shift_bar - lin.com[:, None, :]).sum(axis=1)
        # knot 0: the measured state and c(0) are constants
        dyn[0, 0:3] += c0 + dt * hl0 / m
        dyn[0, 3:6] += hl0
        dyn[0, 6:9] += hw0 + dt * cross(f_sum[0], c0)
        # u_s definitions: u_s - F - m k1 k2 c - (k1+k2) h_l = -u0
        u0 = (
            m * k1 * k2 * tick.com_ref[:N]
            + (k1 + k2) * m * tick.vel_ref[:N]
            + m * (tick.acc_ref[:N] - GRAVITY)
            - tick.theta_hat
        )
        us_b = b[9 * N :].reshape(N, 3)
        us_b[:] = -u0
        us_b[0] += m * k1 * k2 * c0 + (k1 + k2) * hl0

        # inequalities
        G = self._G
        h_pyr, lb, ub = self._schedule_terms(con)
        if tick.force_cap is not None:  # what each limb's actuators can push (e.g. from its joint torque limits)
            fu_z = ub[L.off_f : L.off_u].reshape(N, P, 3)[..., 2]
            cap = force_cap_bound(tick.force_cap, s.f_min)
            fu_z[:] = np.where(con.active, np.minimum(fu_z, cap[None, :]), fu_z)
        h = np.zeros(L.n_in)
        h[: 4 * L.P * N] = h_pyr
        if L.n_limb_rows:
            self._fill_limb_rows(tick.limb_torque, h)
        z1_0 = c0 - tick.com_ref[0]
        z2_0 = k1 * z1_0 + hl0 / m - tick.vel_ref[0]
        if L.n_lyap:
            G.set("lyap_u0", self.beta * z2_0 / m)
            h[L.off_lyap_row] = (k1 * z1_0**2).sum() - (z1_0 * z2_0).sum() + (self.beta * k2 * z2_0**2).sum()
            if L.n_lyap > 1:
                gc, ghl, gu, const = self._lyapunov_linear(tick, lin)
                G.set("lyap_c", gc)
                G.set("lyap_hl", ghl)
                G.set("lyap_u", gu)
                h[L.off_lyap_row + 1 : L.off_lyap_row + N] = const
        href = tick.eta_ref()
        if L.n_eta_rows:
            eta0 = hw0 - href[0]
            eta_lin = lin.h_ang - href  # (N+1, 3) eta at the linearisation point
            r0 = max(float(np.linalg.norm(eta0)), s.alpha_bar)
            if self._polyhedral:
                rows = np.vstack([np.eye(3), -np.eye(3)])
                G.set("eta_first", rows)
                h[L.off_eta_row : L.off_eta_row + 6] = r0 / np.sqrt(3.0) + rows @ href[1]
                first_rows = 6
            else:
                d1 = _direction(eta0, eta_lin[1]) if self._tangent_measured else _direction(eta_lin[1], eta0)
                first_rows = 1 + s.eta_memory
                planes = d1
                if first_rows > 1:  # the remembered directions, newest last; the plane along d1 fills the rows not yet remembered
                    planes = np.repeat(d1[None, :], first_rows, axis=0)
                    kept = lin.eta_planes[-s.eta_memory :]
                    if len(kept):
                        planes[first_rows - len(kept) :] = kept
                G.set("eta_first", planes)
                h[L.off_eta_row : L.off_eta_row + first_rows] = r0 + planes @ href[1]
            if L.n_eta_slack > 1:
                nxt = np.array([_direction(eta_lin[k + 1], eta_lin[k]) for k in range(1, N)])
                norms = np.linalg.norm(eta_lin[1:N], axis=1)
                outside = norms > s.alpha_bar
                prev = np.array([_direction(eta_lin[k], eta_lin[k]) for k in range(1, N)]) * outside[:, None]
                G.set("eta_next", nxt)
                G.set("eta_prev", -prev)
                rhs = np.where(outside, 0.0, s.alpha_bar) + (nxt * href[2 : N + 1]).sum(1) - (prev * href[1:N]).sum(1)
                h[L.off_eta_row + first_rows : L.off_eta_row + first_rows + N - 1] = rhs

        # linear cost
        q = self._q_const.copy()
        q[self._ix_com] = -2.0 * self._w_z1 * tick.com_ref[1 : N + 1]
        q[self._ix_hw] = -2.0 * self._w_eta * href[1 : N + 1]
        w_rate0 = self._hessian(con.active)
        q[self._ix_f0] += -2.0 * w_rate0[:, None] * tick.f_prev

        return q, h, b, lb, ub

    def _fill_limb_rows(self, lt: "LimbTorque | None", h: np.ndarray) -> None:
        """Write the joint-torque rows [B; -B] f <= [hi; -lo] (held over the first knots); zero rows
        (dropped by the reduction) for surfaces without data."""
        R, K, n_g, n_s = self.limb_rows, self.limb_knots, self.group_size, len(self.groups)
        block = self._G.block("limb").reshape(K, n_s, 2 * R, n_g, 3)
        hl = h[self.layout.off_limb_row :].reshape(K, n_s, 2 * R)
        if lt is None:
            block[:] = 0.0
            hl[:] = 1.0
            return
        jac = np.asarray(lt.jac, float)
        lo, hi = np.asarray(lt.lo, float), np.asarray(lt.hi, float)
        if jac.shape != (n_s, R, n_g, 3) or lo.shape != (n_s, R) or hi.shape != (n_s, R) or np.asarray(lt.valid).shape != (n_s,):
            raise ValueError(f"limb_torque: expected jac {(n_s, R, n_g, 3)}, lo/hi {(n_s, R)}, valid {(n_s,)}; "
                             f"got {jac.shape}, {lo.shape}, {hi.shape}, {np.asarray(lt.valid).shape}")
        if np.any(lo > hi):
            raise ValueError("limb_torque: lo > hi for some joint (expected lo <= hi [N m])")
        block[:, :, :R] = jac[None]
        block[:, :, R:] = -jac[None]
        hl[:, :, :R] = hi[None]
        hl[:, :, R:] = -lo[None]

    def _schedule_terms(self, con: HorizonContacts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Write the friction pyramids' values into G; return (their h, lb, ub) (copies).

        These depend only on the schedule (active corners, their yaws, the slots' sides): when that is the
        one of the last call, G already holds them and the cached vectors are returned."""
        key = con.active.tobytes() + np.asarray(con.yaw, float).tobytes() + (
            b"" if con.slot_side is None else np.asarray(con.slot_side, float).tobytes())
        if key != self._schedule_key:
            s = self.settings
            L = self.layout
            N, S = L.N, L.S
            mu_bar = self._mu_bar
            act = con.active.astype(float)
            # rows (+-(c f_x + s f_y), +-(-s f_x + c f_y)) - mu_bar f_z <= 0: the pyramid in the yawed sole frame
            cy, sy = np.cos(con.yaw)[:, :, None, None], np.sin(con.yaw)[:, :, None, None]
            pyr = cy * _PYR_COS + sy * _PYR_SIN - mu_bar * _PYR_NORMAL
            pyr *= act[:, :, None, None]  # inactive corner: row 0 z <= 1, never binding
            self._G.set("pyramid", pyr)
            h_pyr = np.repeat((1.0 - act).ravel(), 4)
            # bounds
            lb = np.full(L.n, -INF)
            ub = np.full(L.n, INF)
            fmax = s.f_max
            fl = lb[L.off_f : L.off_u].reshape(N, L.P, 3)
            fu = ub[L.off_f : L.off_u].reshape(N, L.P, 3)
            # inactive corners are decoupled (zero dynamics coefficients, no pyramid):
            # a wide box keeps them away from any degenerate vertex
            fl[..., 0:2] = -mu_bar * fmax
            fu[..., 0:2] = mu_bar * fmax
            fl[..., 2] = np.where(con.active, s.f_min, -fmax)
            fu[..., 2] = fmax
            dl = lb[L.off_d : L.off_sv].reshape(S, 2)
            du = ub[L.off_d : L.off_sv].reshape(S, 2)
            dl[:] = np.asarray(s.step_lower, float)
            du[:] = np.asarray(s.step_upper, float)
            if con.slot_side is not None:  # the bounds are a left foot's: mirrored laterally for a right foot
                right = np.asarray(con.slot_side) < 0
                dl[right, 1] = -s.step_upper[1]
                du[right, 1] = -s.step_lower[1]
            lb[L.off_sv :] = 0.0
            self._schedule_key, self._schedule_value = key, (h_pyr, lb, ub)
        h_pyr, lb, ub = self._schedule_value
        return h_pyr, lb.copy(), ub.copy()

    def _lyapunov_linear(self, tick: TickInput, lin: Linearization):
        """Gradient rows and right-hand side of the linearised Lyapunov decrease at k = 1..N-1."""
        m = self.mass
        k1, k2, beta = self.k1, self.k2, self.beta
        N = self.layout.N
        c = lin.com[1:N]
        hl = lin.h_lin[1:N]
        us = lin.u_s[1:N]
        z1 = c - tick.com_ref[1:N]
        z2 = k1 * z1 + hl / m - tick.vel_ref[1:N]
        g = -(k1 * z1 * z1).sum(1) + (z1 * z2).sum(1) - (beta * k2 * z2 * z2).sum(1) + (beta * z2 * us).sum(1) / m
        dg_dz1 = -2.0 * k1 * z1 + z2
        dg_dz2 = z1 - 2.0 * beta * k2 * z2 + beta * us / m
        gc = dg_dz1 + k1 * dg_dz2
        ghl = dg_dz2 / m
        gu = beta * z2 / m
        const = (gc * c).sum(1) + (ghl * hl).sum(1) + (gu * us).sum(1) - g
        return gc, ghl, gu, const

    # ------------------------------------------------------------------ helpers
    def unpack(self, z: np.ndarray, x0: np.ndarray) -> QPSolutionView:
        """Named arrays of a decision vector."""
        L = self.layout
        N, S = L.N, L.S
        states = np.vstack([x0[None, :], z[: 9 * N].reshape(N, 9)])
        return QPSolutionView(
            states=states,
            forces=z[L.off_f : L.off_u].reshape(N, L.P, 3).copy(),
            u_s=z[L.off_u : L.off_d].reshape(N, 3).copy(),
            delta=z[L.off_d : L.off_sv].reshape(S, 2).copy(),
            slack_lyapunov=z[L.off_sv : L.off_se].copy(),
            slack_eta=z[L.off_se : L.n].copy(),
        )

    def pack(self, view: QPSolutionView) -> np.ndarray:
        """Inverse of `unpack` (used for warm starts and tests)."""
        L = self.layout
        z = np.zeros(L.n)
        z[: 9 * L.N] = view.states[1:].ravel()
        z[L.off_f : L.off_u] = view.forces.ravel()
        z[L.off_u : L.off_d] = view.u_s.ravel()
        z[L.off_d : L.off_sv] = view.delta.ravel()
        z[L.off_sv : L.off_se] = view.slack_lyapunov
        z[L.off_se : L.n] = view.slack_eta
        return z

    def nonlinear_residuals(self, z: np.ndarray, tick: TickInput) -> dict[str, np.ndarray]:
        """Exact (un-linearised) constraint functions at z.

        ``dynamics`` (9N,) and ``u_s`` (3N,): residuals of the Euler prediction
        and of the u_s definition (= 0 when satisfied); ``lyapunov`` (n_lyap,)
        and ``eta`` (N or 1,): values of the constraint functions before
        slacks (<= 0 when satisfied; eta = h_w - hw_ref, exact norm).
        """
        s = self.settings
        L = self.layout
        N = L.N
        m, dt = self.mass, s.dt
        view = self.unpack(z, tick.x0)
        con = tick.contacts
        act = con.active.astype(float)
        theta_p = tick.theta_hat if s.predict_with_theta_hat else np.zeros(3)
        pts = con.points.copy()
        has_slot = con.slot >= 0
        if np.any(has_slot):
            shift = np.einsum("sab,sb->sa", yaw_planar(con.slot_yaw), view.delta)
            pts[has_slot] += shift[con.slot[has_slot]]
        X = view.states
        F = view.forces * act[:, :, None]
        res = np.zeros((N, 9))
        for k in range(N):
            c, hl, hw = X[k, 0:3], X[k, 3:6], X[k, 6:9]
            torque = cross(pts[k] - c, F[k]).sum(0) + cross(tick.payload_arm[k], theta_p)
            if tick.moment_hat is not None:
                torque = torque + tick.moment_hat
            nxt = np.concatenate([c + dt * hl / m, hl + dt * (F[k].sum(0) + m * GRAVITY + theta_p), hw + dt * torque])
            res[k] = X[k + 1] - nxt
        k1, k2, beta = self.k1, self.k2, self.beta
        z1 = X[:N, 0:3] - tick.com_ref[:N]
        z2 = k1 * z1 + X[:N, 3:6] / m - tick.vel_ref[:N]
        u_t = m * (-(k1 + k2) * z2 + k1 * k1 * z1 - GRAVITY + tick.acc_ref[:N]) - tick.theta_hat
        us_res = view.u_s - (F.sum(1) - u_t)
        g = -np.sum(k1 * z1 * z1, 1) + np.sum(z1 * z2, 1) - np.sum(beta * k2 * z2 * z2, 1) + np.sum(beta * z2 * view.u_s, 1) / m
        hw_norm = np.linalg.norm(X[:, 6:9] - tick.eta_ref(), axis=1)
        eta = hw_norm[1:] - np.maximum(hw_norm[:-1], s.alpha_bar)
        return {
            "dynamics": res.ravel(),
            "u_s": us_res.ravel(),
            "lyapunov": g[: L.n_lyap] if L.n_lyap else g[:0],
            "eta": eta[: L.n_eta_slack] if L.n_eta_slack else eta[:0],
            "lyapunov_all": g,
            "eta_all": eta,
        }


def force_cap_bound(cap: np.ndarray, f_min: float) -> np.ndarray:
    """The f_z upper bound [N] a force cap gives each point: the cap, kept 1 N above f_min so that a
    cap at or below f_min leaves the bounds consistent (lb < ub)."""
    return np.maximum(np.asarray(cap, float), f_min + 1.0)


def _direction(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Unit vector along v, else along fallback, else e_x."""
    for cand in (v, fallback):
        n = float(np.linalg.norm(cand))
        if n > 1e-9:
            return cand / n
    return np.array([1.0, 0.0, 0.0])
