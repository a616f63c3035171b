"""Whole-body inverse dynamics: the MPC's corner forces and the plan's motion into joint torques.

Pinocchio + qpsolvers (through `acmpc.qp`), not placo: the QP tracks the
MPC's *corner* forces with the same corner parametrisation and friction
pyramids as the MPC, which placo's contact models do not expose.

Decision variables ``x = (v_dot, f)``: the generalised acceleration (nv) and
3-D world forces at the contact points of each stance surface
(`acmpc.contacts`: the 4 corners of a sole, the one point of a point foot).
Torques are eliminated, ``tau = M_a v_dot + h_a - J_a' f`` (actuated rows), so::

    min  w_f |f - f_mpc|^2 + sum_tasks w_i |J_i v_dot + Jdot_i v - a_i*|^2 + reg
    s.t. M_b v_dot + h_b = J_b' f              (floating-base rows: Newton-Euler)
         J_foot v_dot + Jdot_foot v = -Kd v_foot   (each stance surface: no slip;
                                                    6 rows for a sole, 3 for a point foot)
         friction pyramids, f_z >= f_min per corner
         tau_min <= M_a v_dot + h_a - J_a' f <= tau_max
         a_lo(q, v) <= v_dot_j <= a_hi(q, v)      (each joint: position and velocity limits)

Joint limits.  PyBullet enforces the URDF position limits with constraint
forces this model does not know, so the QP keeps every joint inside them:
with look-ahead ``h`` (``limit_horizon_s``) and margin ``limit_margin_rad``,
``q + v h + a h^2 / 2 <= q_max - margin`` (and the mirror image below), i.e.
``a <= 2 (q_max - margin - q - v h) / h^2``; velocity limits as
``|v + a h_v| <= v_max`` (``velocity_horizon_s``).  A joint already past its
margin is driven back.  If the limits make the QP infeasible (they can
conflict with the torque limits and the contacts), it is solved again
without them and the tick is counted (`WbcOutput.limits_relaxed`).  If the
torque limits themselves conflict with the contacts and the dynamics (four
feet in no-slip contact while the body's momentum asks more than the
joints give), the tick is solved with the dynamics, no-slip and friction
rows alone; the plant clips the torques (`WbcOutput.torque_limits_dropped`).
Holding the last torques instead, as the controller did before, swung an
ANYmal knee 3 rad in 0.04 s at 0.7 m/s.  Only a QP infeasible even
then holds the last torques.

Closed loop (`WholeBodyController.close_loop`, ``hand_loop``): an object held rigidly by two
links (the box in both hands) adds 6 rows ``J_rel v_dot = -Jdot_rel v - kd_loop J_rel v`` (the two
links' relative motion at the second frame) and 6 variables, the internal wrench lambda between
them, to ``x``; it enters the dynamics as ``J_rel' lambda``, which has no floating-base part.

Tasks: CoM (PD to the reference), swing feet (PD on position, and on
orientation for a sole), torso and pelvis orientation (upright, planned heading; the
torso leans back against the payload moment), posture (PD to the reference
configuration).  All vectors world frame (Pinocchio LOCAL_WORLD_ALIGNED);
corner offsets in the sole frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import math
import time

import numpy as np
import pinocchio as pin
import qpsolvers

try:  # the dense inverse-dynamics QP is small: a dense active-set solver called directly is the fastest here
    import quadprog as _quadprog
except ImportError:  # pragma: no cover - then the backend layer's solver is used
    _quadprog = None
try:
    import daqp as _daqp
except ImportError:  # pragma: no cover - then the backend layer's solver is used
    _daqp = None

#: the whole-body QP's solvers called directly on its dense arrays (any other name goes through `acmpc.qp`)
DIRECT_SOLVERS = ("quadprog", "daqp")
_DAQP_INF = 1e30  # daqp's "no bound"

from .contacts import ContactSet
from .exceptions import ConfigError
from .model import cross, rot_z
from .mpc import skew
from .qp import QPBackend, QPSettings, QPStatus, available_backends, make_backend
from .robot import frame_id
from .validation import is_number


@dataclass(frozen=True)
class WbcSettings:
    """Weights (dimensionless, on [N] or [m/s^2]/[rad/s^2] errors) and PD gains [1/s^2], [1/s]."""

    w_force: float = 1.0
    w_com: float = 10.0
    w_swing: float = 1.0e3
    w_torso: float = 10.0
    # pelvis (base link) orientation: planned heading, upright (0: no task).  Where the torso task's body is the
    # root link's (a quadruped's trunk, G1) both tasks act on one body and their weights add (20 by default)
    w_pelvis: float = 10.0
    w_posture: float = 1.0e-1
    w_posture_arms: float = 1.0e-1  # the posture weight of the arm joints (`WholeBodyController` ``arm_frames``)
    w_reg: float = 1.0e-5
    kp_com: float = 50.0
    kd_com: float = 14.0
    kp_swing: float = 600.0
    kd_swing: float = 50.0
    kp_torso: float = 200.0
    kd_torso: float = 28.0
    kp_posture: float = 50.0
    kd_posture: float = 14.0
    kd_stance: float = 20.0
    mu: float = 0.7
    f_min: float = 0.0
    torque_margin: float = 0.98  # fraction of the URDF effort limit the QP may use
    torque_rows_above: float = 0.5  # torque-limit rows enter the QP for joints above this fraction of their limit (all if violated)
    torso_lean_per_Nm: float = 0.0025  # [rad/(N m)] backward torso lean per N m of estimated payload pitch moment
    torso_lean_max: float = 0.3  # [rad]
    joint_limits: bool = True  # position and velocity limits of every joint as acceleration bounds
    limit_horizon_s: float = 0.1  # [s] look-ahead of the position-limit bounds
    limit_margin_rad: float = 0.0175  # [rad] (1 deg) kept from each position limit
    velocity_horizon_s: float = 0.02  # [s] look-ahead of the velocity-limit bounds
    limit_rows_below: float = 50.0  # [rad/s^2] a joint's bound rows enter the QP when a bound is within this of 0 (all if violated)
    hand_loop: bool = False  # an object held rigidly by two links (the box in both hands) closes a loop: see `close_loop`
    w_loop: float = 1.0e-4  # [1/N^2] weight on the loop's internal wrench (forces [N], moments [N m])
    w_posture_arms_loop: float = 1.0  # the arm joints' posture weight while a loop is closed (they hold the object)
    kd_loop: float = 20.0  # [1/s] damping of the two links' relative velocity in the loop rows
    # the joints' viscous damping from the URDF (``<dynamics damping>``, Pinocchio's ``model.damping``) in the
    # dynamics, ``M v_dot + h + D v = S tau + J' f`` (PyBullet applies it).  Off by default: the torques then
    # leave the damping in place, which Talos's heavy-box walks rely on (sims/CAMPAIGN.md, "joint damping");
    # on for light damped links that PyBullet's damping shakes (B1-Z1's wrist and gripper)
    joint_damping: bool = False
    # the trunk-orientation tasks (torso and pelvis) add the angular acceleration the commanded forces' moment
    # about the CoM (with the payload estimate's) gives the robot's composite inertia, legs locked: the tasks then
    # let the body take the moment the MPC plans instead of fighting its forces (off: they hold the trunk still)
    torso_feedforward: bool = False
    # the QP's solver: "daqp" (dual active set) or "quadprog" (Goldfarb-Idnani) called directly on the dense arrays,
    # or any backend of `acmpc.qp`; if the direct one fails, clarabel (bounded) tries.  daqp since 2026-12-25: the
    # same torques to 8e-11 N m and 0.4-0.6x quadprog's solve (solvers/README.md, seventh round)
    solver: str = "daqp"

    def __post_init__(self) -> None:
        if not isinstance(self.solver, str) or not self.solver.strip():
            raise ConfigError("wbc.solver", f"expected a solver name ({', '.join(DIRECT_SOLVERS)}, or a QP backend's), got {self.solver!r}")
        known = set(DIRECT_SOLVERS) | set(available_backends())
        key = self.solver.strip().lower()  # spelled as `make_backend` reads it, so `_solve` sees the same name
        generic = key.startswith("qpsolvers:")  # `make_backend`'s generic (rebuild every call) form of a backend
        if (key.split(":", 1)[1] not in available_backends()) if generic else (key not in known):
            raise ConfigError("wbc.solver", f"unknown or not installed: {self.solver!r}; allowed: {', '.join(sorted(known))} "
                                            "(or qpsolvers:<backend>)")
        object.__setattr__(self, "solver", key)
        for name in ("limit_horizon_s", "velocity_horizon_s", "limit_rows_below", "mu"):
            v = getattr(self, name)
            if not is_number(v) or v <= 0:
                raise ConfigError(f"wbc.{name}", f"must be a number > 0, got {v!r}")
        if not isinstance(self.limit_margin_rad, (int, float)) or self.limit_margin_rad < 0:
            raise ConfigError("wbc.limit_margin_rad", f"must be a number >= 0 [rad], got {self.limit_margin_rad!r}")
        for name in ("w_force", "w_com", "w_swing", "w_torso", "w_pelvis", "w_posture", "w_posture_arms", "w_reg", "w_loop", "kd_loop",
                     "w_posture_arms_loop", "kp_com", "kd_com", "kp_swing", "kd_swing", "kp_torso", "kd_torso", "kp_posture",
                     "kd_posture", "kd_stance", "f_min", "torso_lean_per_Nm", "torso_lean_max"):
            v = getattr(self, name)
            if not is_number(v) or v < 0:
                raise ConfigError(f"wbc.{name}", f"must be a number >= 0, got {v!r}")
        for name, lo_open in (("torque_margin", True), ("torque_rows_above", False)):
            v = getattr(self, name)
            if not is_number(v) or not (0 < v <= 1 if lo_open else 0 <= v <= 1):
                allowed = "(0, 1]" if lo_open else "[0, 1]"
                raise ConfigError(f"wbc.{name}", f"must be a number in {allowed} (a fraction of the URDF torque limits), got {v!r}")


@dataclass
class SwingTarget:
    """Desired sole pose and its derivatives for a swinging foot (world)."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    yaw: float
    yaw_rate: float = 0.0


@dataclass
class WbcCommand:
    """What the WBC tracks at one instant (world frame)."""

    stance: tuple[bool, ...]  # per contact surface (biped: left, right): in contact
    forces: np.ndarray  # (P, 3) [N] desired contact-point forces, the surfaces' points in order
    com: np.ndarray  # (3,) [m]
    com_vel: np.ndarray
    com_acc: np.ndarray
    heading: float  # [rad] torso yaw
    swing: tuple[SwingTarget | None, ...]  # per surface
    external: tuple[tuple[str, np.ndarray, np.ndarray], ...] = ()
    """Estimated external forces: (frame, world offset of the point from the frame [m], force [N] world)."""
    external_moments: tuple[tuple[str, np.ndarray], ...] = ()
    """Estimated external pure moments: (frame, moment [N m] world), e.g. `acmpc.attitude`'s tau_hat on the trunk."""
    payload_moment: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """[N m] the estimated payload's moment about the CoM (world): the torso leans back against it."""


@dataclass
class WbcOutput:
    tau: np.ndarray  # (nv - 6,) [N m] actuated joints, Pinocchio order
    forces: np.ndarray  # (P, 3) contact-point forces the QP settled on (zero in swing)
    v_dot: np.ndarray
    status: str
    solve_ms: float
    limits_relaxed: bool = False  # the joint-limit bounds made the QP infeasible and were dropped this tick
    torque_limits_dropped: bool = False  # infeasible even without the joint limits: solved without the torque limits too (tau may exceed them; the plant clips)
    at_limit: np.ndarray | None = None  # (nv - 6,) bool: joints whose position-limit bound is active (within 1e-6)


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _require_frame(model: "pin.Model", name: str) -> None:
    """A ConfigError naming ``robot.hand_frames`` if the model has no frame ``name``."""
    if not model.existFrame(name):
        raise ConfigError("robot.hand_frames", f"no frame {name!r} in the model")


def arm_joints(model: "pin.Model", hand_frames: tuple[str, ...]) -> np.ndarray:
    """(nv - 6,) bool: the actuated velocities of the joints that support exactly one of ``hand_frames``
    (each arm's chain from where it leaves the shared trunk to its hand)."""
    count = np.zeros(model.njoints, int)
    for name in hand_frames:
        _require_frame(model, name)
        for j in model.supports[model.frames[frame_id(model, name)].parentJoint]:
            count[j] += 1
    arm = np.zeros(model.nv - 6, dtype=bool)
    for j in range(2, model.njoints):  # 0: universe, 1: the free flyer
        jt = model.joints[j]
        if count[j] == 1 and jt.nv:
            arm[jt.idx_v - 6 : jt.idx_v - 6 + jt.nv] = True
    return arm


class WholeBodyController:
    """Inverse-dynamics QP for a free-flyer legged robot: any set of contact surfaces (soles, point feet).

    ``contacts``: one surface per foot, named by its Pinocchio frame, its points given in that
    frame [m] (a sole's corners); a point foot's single point is its sphere's centre in that frame
    and its contact is the sphere's bottom, ``radius`` below the centre along world z whatever the
    leg's angle (`acmpc.contacts.sphere_foot`).
    """

    def __init__(
        self,
        model: "pin.Model",
        contacts: ContactSet,
        torso_frame: str,
        q_posture: np.ndarray,
        settings: WbcSettings = WbcSettings(),
        backend: QPBackend | None = None,
        arm_frames: tuple[str, ...] = (),
    ):
        """``arm_frames``: the hand (gripper) frames; a joint between the base and exactly one of them is an
        arm joint (`arm_joints`: shared joints, a torso or waist, are not), weighted ``w_posture_arms``."""
        self.model = model
        self.data = model.createData()
        self.settings = settings
        self.contacts = contacts
        for surf in contacts.surfaces:
            if not model.existFrame(surf.name):
                raise ConfigError("robot.contacts", f"no frame {surf.name!r} in the model")
        self.sole_ids = tuple(frame_id(model, surf.name) for surf in contacts.surfaces)
        self.torso_id = frame_id(model, torso_frame)
        self.corners = tuple(surf.points for surf in contacts.surfaces)  # (k, 3) frame offsets per surface
        self.radii = tuple(float(surf.radius) for surf in contacts.surfaces)  # [m] a point foot's sphere, 0 for a sole
        self.q_posture = np.asarray(q_posture, float).copy()
        self.nv = model.nv
        arm = arm_joints(model, arm_frames)
        self._arm = arm
        self.posture_weights = np.where(arm, settings.w_posture_arms, settings.w_posture)
        self.tau_max = settings.torque_margin * np.asarray(model.effortLimit[6:], float)
        damping = np.asarray(model.damping[6:], float)  # [N m s/rad] per actuated velocity; None: not in the dynamics
        self.damping = damping if settings.joint_damping and np.any(damping) else None
        fallback = "clarabel" if settings.solver in DIRECT_SOLVERS else settings.solver  # bounded IPM (proxqp stalled here)
        # bounded: a whole-body solve that does not converge must not stall the 500 Hz loop (campaign: a hung fallback)
        self.backend = backend or make_backend(fallback, QPSettings(eps_abs=1e-8, dense=True, max_iter=1000, time_limit_s=0.01))
        self.mu_bar = settings.mu / np.sqrt(2.0)
        self._a0 = np.zeros(self.nv)
        self.last_tau = np.zeros(self.nv - 6)
        self.base_id = model.getFrameId(model.frames[2].name) if model.nframes > 2 else 0
        for fr in range(model.nframes):  # the frame of the free flyer's body (the pelvis)
            if model.frames[fr].parentJoint == 1 and model.frames[fr].type == pin.FrameType.BODY:
                self.base_id = fr
                break
        # joint limits of the 1-dof joints (q index, v index, bounds); unbounded entries are +-inf
        iq, iv = [], []
        for j in range(2, model.njoints):
            jt = model.joints[j]
            if jt.nq == 1 and jt.nv == 1:
                iq.append(jt.idx_q)
                iv.append(jt.idx_v)
        self._lim_q = np.array(iq, int)
        self._lim_v = np.array(iv, int)
        lo = np.asarray(model.lowerPositionLimit, float)[self._lim_q]
        hi = np.asarray(model.upperPositionLimit, float)[self._lim_q]
        bounded = np.isfinite(lo) & np.isfinite(hi) & (hi > lo) & (np.abs(hi) < 1e10) & (np.abs(lo) < 1e10)
        self.q_min = np.where(bounded, lo, -np.inf)
        self.q_max = np.where(bounded, hi, np.inf)
        vmax = np.asarray(model.velocityLimit, float)[self._lim_v]
        self.v_max = np.where(vmax > 0, vmax, np.inf)
        self._upper = np.triu(np.ones((self.nv, self.nv), dtype=bool))  # the mass matrix's stored triangle
        self._frame_ids: dict[str, int] = {}
        self._layouts: dict[tuple[bool, ...], _Layout] = {}
        self.loop: tuple[int, int] | None = None  # `close_loop`: the frame ids of the two holding links
        self._heading: tuple[float, np.ndarray] = (math.nan, np.eye(3))  # the last heading [rad] and its rot_z

    def close_loop(self, frame_a: str, frame_b: str) -> None:
        """Both frames hold one rigid object (the box in both hands): a closed kinematic loop.

        The QP then keeps the two frames' relative velocity at zero (6 equality rows, damped by
        ``kd_loop``) and gets the loop's internal wrench lambda (6 variables, weight ``w_loop``),
        acting as +lambda on ``frame_b``'s link and -lambda on ``frame_a``'s, both at ``frame_b``'s
        origin (world axes): self-equilibrating, so it moves no momentum.  The arm joints' posture
        weight becomes ``w_posture_arms_loop`` (the ``arm_frames`` joints, as ``w_posture_arms``).
        Without the loop the two arms are driven as if they were free, and the simulator's loop
        constraint answers any mismatch with squeeze forces the QP never sees; with it, the torques
        of the two arms may share the object's load (e.g. when one arm is at its torque limit).  The
        object's weight and inertia stay unknown (they are in ``WbcCommand.external``, the estimate).
        """
        for name in (frame_a, frame_b):
            _require_frame(self.model, name)
        if frame_a == frame_b:
            raise ConfigError("robot.hand_frames", f"a loop needs two different frames, got {frame_a!r} twice")
        self.loop = (self.frame_id(frame_a), self.frame_id(frame_b))
        self._layouts = {}
        # the arms now carry the object as one body: their posture is its pose, held stiffer
        self.posture_weights = np.where(self._arm, self.settings.w_posture_arms_loop, self.settings.w_posture)

    def _loop_rows(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J_rel 6xnv, rhs 6): the loop's relative acceleration rows J_rel v_dot = rhs (world axes,
        at frame b's origin): frame b's motion minus that of frame a's link point at frame b."""
        Ja, da, va, Ma = self._frame(self.loop[0], v)
        Jb, db, vb, Mb = self._frame(self.loop[1], v)
        r = Mb.translation - Ma.translation
        w = va[3:]
        J_rel = Jb.copy()
        J_rel[:3] -= Ja[:3] - skew(r) @ Ja[3:]
        J_rel[3:] -= Ja[3:]
        drift = db.copy()
        drift[:3] -= da[:3] + cross(da[3:], r) + cross(w, cross(w, r))
        drift[3:] -= da[3:]
        return J_rel, -drift - self.settings.kd_loop * (J_rel @ v)

    def contact_offsets(self, surface: int, rotation: np.ndarray) -> np.ndarray:
        """(k, 3) [m] world: surface ``surface``'s frame origin -> each of its contact points, for the
        frame's world ``rotation`` (a sole's corners turned with it; a point foot's sphere bottom)."""
        r = self.corners[surface] @ np.asarray(rotation, float).T
        r[:, 2] -= self.radii[surface]
        return r

    def frame_id(self, name: str) -> int:
        """Pinocchio frame id of ``name`` (looked up once)."""
        fid = self._frame_ids.get(name)
        if fid is None:
            fid = self._frame_ids[name] = frame_id(self.model, name)
        return fid

    def _layout(self, stance: tuple[bool, ...]) -> "_Layout":
        """The index arrays of one stance pattern (built on its first use)."""
        try:
            lay = self._layouts.get(stance)  # a tuple of bools (numpy's hash and compare as Python's)
        except TypeError:  # a list
            lay = None
        if lay is None:
            stance = tuple(bool(x) for x in stance)
            lay = self._layouts.get(stance)
            if lay is None:
                lay = self._layouts[stance] = _Layout.build(self, stance)
        return lay

    def _kinematics(self, q: np.ndarray, v: np.ndarray) -> None:
        m, d = self.model, self.data
        pin.crba(m, d, q)  # M (upper triangle)
        pin.nonLinearEffects(m, d, q, v)
        pin.computeJointJacobians(m, d, q)
        pin.jacobianCenterOfMass(m, d, q, False)
        pin.forwardKinematics(m, d, q, v, self._a0)  # drift accelerations (v_dot = 0)
        pin.updateFramePlacements(m, d)
        pin.centerOfMass(m, d, pin.KinematicLevel.ACCELERATION, False)  # com, vcom, acom from the pass above

    def _frame(self, fid: int, v: np.ndarray):
        """(J 6xnv, drift acceleration 6, velocity 6, placement) of a frame, LOCAL_WORLD_ALIGNED."""
        m, d = self.model, self.data
        J = pin.getFrameJacobian(m, d, fid, pin.LOCAL_WORLD_ALIGNED)
        acc = pin.getFrameClassicalAcceleration(m, d, fid, pin.LOCAL_WORLD_ALIGNED)
        return J, acc.vector, J @ v, d.oMf[fid]

    def acceleration_bounds(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(v indices, a_lo, a_hi) [rad/s^2]: joint accelerations that keep position and velocity limits.

        Position: q + v h + a h^2/2 stays inside [q_min + margin, q_max - margin]
        over the look-ahead h; velocity: |v + a h_v| <= v_max.  Where the two
        disagree (a joint moving fast towards a stop), the position bound wins.
        """
        s = self.settings
        h, hv, mg = s.limit_horizon_s, s.velocity_horizon_s, s.limit_margin_rad
        h2 = h**2
        vj = v[self._lim_v]
        qn = q[self._lim_q] + vj * h  # finite q, v: no inf - inf below
        a_hi_p = 2.0 * (self.q_max - mg - qn) / h2  # q_max, q_min, v_max, tau_max: read each call (may be changed)
        a_lo_p = 2.0 * (self.q_min + mg - qn) / h2
        a_hi = np.minimum(a_hi_p, (self.v_max - vj) / hv)
        a_lo = np.maximum(a_lo_p, (-self.v_max - vj) / hv)
        clash = a_lo > a_hi
        if clash.any():
            a_hi = np.where(clash, a_hi_p, a_hi)
            a_lo = np.where(clash, np.minimum(a_lo_p, a_hi_p), a_lo)
        return self._lim_v, a_lo, a_hi

    def compute(self, q: np.ndarray, v: np.ndarray, cmd: WbcCommand) -> WbcOutput:
        """Joint torques for the command at state (q, v) (Pinocchio convention).

        The QP goes to its solver (``wbc.solver``) as ``min 1/2 x'Hx + g'x  s.t.  C x >= c`` (the first ``n_eq`` rows
        equalities): the rows are assembled once per tick in one array, from which each attempt
        (pruned torque and joint-limit rows, all rows, no joint-limit rows) takes its rows.
        """
        s = self.settings
        nv = self.nv
        na = nv - 6
        self._kinematics(q, v)
        d = self.data
        M = d.M
        M = np.where(self._upper, M, M.T)  # the stored upper triangle, mirrored
        h = d.nle
        if self.damping is not None:  # the joints' viscous damping torques, as the plant applies them
            h = h.copy()
            h[6:] += self.damping * v[6:]
        lay = self._layout(cmd.stance)
        groups = self.contacts.groups
        nf, n, ne = lay.nf, lay.n, lay.n_eq
        nfv = nv + nf  # first loop column (the loop's internal wrench, if any, after the forces)
        # kinematics of every surface with a stance or swing row
        frames = {}
        for foot in range(self.contacts.n_surfaces):
            if cmd.stance[foot] or cmd.swing[foot] is not None:
                frames[foot] = self._frame(self.sole_ids[foot], v)
        # joint-limit bounds on v_dot (position and velocity limits)
        if s.joint_limits:
            lim_v, a_lo, a_hi = self.acceleration_bounds(q, v)
            fin_hi, fin_lo = np.isfinite(a_hi), np.isfinite(a_lo)
        else:
            lim_v, a_lo, a_hi = self._lim_v[:0], np.zeros(0), np.zeros(0)
            fin_hi = fin_lo = np.zeros(0, bool)
        v_hi, v_lo = lim_v[fin_hi], lim_v[fin_lo]
        b_hi, b_lo = a_hi[fin_hi], a_lo[fin_lo]
        n_hi, n_lo = len(v_hi), len(v_lo)
        # the constraint rows of every attempt, C x >= c: equalities, pyramids, torque limits (upper,
        # lower), joint limits (upper, lower)
        e0 = lay.n_fixed + 2 * na  # first joint-limit row
        C = np.zeros((e0 + n_hi + n_lo, n))
        c = np.empty(e0 + n_hi + n_lo)
        c[6:ne] = 0.0
        if nf:
            J_st = np.concatenate([frames[f][0] for f in lay.stance_feet])  # (6 S, nv)
            R_st = np.array([frames[f][3].rotation for f in lay.stance_feet])  # (S, 3, 3)
            r = np.einsum("pij,pj->pi", R_st[lay.slot_of_point], lay.corners)  # turned with the foot
            r[:, 2] -= lay.drop  # a point foot's contact: its sphere's bottom, below the centre in world z
            # corners' world linear Jacobians J_lin - [r]x J_ang: one product with the (3 P, 6 S) map
            A = lay.A0.copy()
            A[lay.skew_rows, lay.skew_cols] = r.ravel()[lay.skew_src] * lay.skew_sign  # (P, 3, 3) blocks -[r]x
            JcT = (A @ J_st).T
            f_des = cmd.forces[lay.points].ravel()
        else:
            R_st = np.zeros((0, 3, 3))
            JcT = np.zeros((nv, 0))
            f_des = np.zeros(0)
        # floating-base dynamics rows: M_b v_dot + h_b = J_b' f + tau_ext_b
        C[:6, :nv] = M[:6]
        C[:6, nv:nfv] = -JcT[:6]
        if lay.n_loop:  # the closed loop: relative acceleration rows, internal wrench columns
            J_rel, c_rel = self._loop_rows(v)
            l0 = lay.loop_start
            C[l0 : l0 + 6, :nv] = J_rel
            c[l0 : l0 + 6] = c_rel
            C[:6, nfv:] = -J_rel[:, :6].T
        # no slip: J_foot v_dot = -Jdot_foot v - kd v_foot (6 rows for a sole, 3 for a point foot)
        for slot, foot in enumerate(lay.stance_feet):
            J, drift, vel, _ = frames[foot]
            r0, rows = lay.eq_start[slot], lay.eq_rows[slot]
            C[r0 : r0 + rows, :nv] = J[:rows]
            c[r0 : r0 + rows] = -drift[:rows] - s.kd_stance * vel[:rows]
        # tasks: one stack of weighted rows (sqrt(w) J, sqrt(w) r), H = Jw'Jw, g = -Jw'rw
        task_J: list[np.ndarray] = []
        task_r: list[np.ndarray] = []
        task_s: list[float] = []  # sqrt(w) per row

        def task(J: np.ndarray, r: np.ndarray, w: float) -> None:
            task_J.append(J)
            task_r.append(r)
            task_s.extend([math.sqrt(w)] * len(r))

        for foot in range(self.contacts.n_surfaces):  # swing feet
            tgt = cmd.swing[foot]
            if cmd.stance[foot] or tgt is None:
                continue
            J, drift, vel, oMf = frames[foot]
            e_pos = tgt.position - oMf.translation
            a_lin = tgt.acceleration + s.kp_swing * e_pos + s.kd_swing * (tgt.velocity - vel[:3])
            if len(groups[foot]) == 1:  # a point foot: position only
                task(J[:3], a_lin - drift[:3], s.w_swing)
                continue
            R_des = rot_z(tgt.yaw)
            e_rot = R_des @ pin.log3(R_des.T @ oMf.rotation) * -1.0
            a_ang = s.kp_swing * e_rot + s.kd_swing * (np.array([0.0, 0.0, tgt.yaw_rate]) - vel[3:])
            task(J, np.concatenate([a_lin, a_ang]) - drift, s.w_swing)
        # the commanded forces' moment about the CoM as an angular acceleration of the whole body, legs locked
        # (world; `WbcSettings.torso_feedforward`)
        w_ff = self._moment_acceleration(M, frames, lay, r, cmd) if s.torso_feedforward and nf else 0.0
        # CoM
        com, vcom = d.com[0], d.vcom[0]
        a_com = cmd.com_acc + s.kp_com * (cmd.com - com) + s.kd_com * (cmd.com_vel - vcom)
        task(d.Jcom, a_com - d.acom[0], s.w_com)
        # torso orientation: lean back against a forward payload moment (about the heading's lateral axis)
        J, drift, vel, oMf = self._frame(self.torso_id, v)
        ch, sh = math.cos(cmd.heading), math.sin(cmd.heading)
        pitch_moment = float(-sh * cmd.payload_moment[0] + ch * cmd.payload_moment[1])
        lean = min(max(s.torso_lean_per_Nm * pitch_moment, 0.0), s.torso_lean_max)
        if cmd.heading != self._heading[0]:  # the planned heading changes at the MPC's rate
            self._heading = (cmd.heading, rot_z(cmd.heading))
        R_head = self._heading[1]
        R_des = R_head @ _rot_y(-lean) if lean > 0.0 else R_head
        e_rot = -(R_des @ pin.log3(R_des.T @ oMf.rotation))
        task(J[3:], s.kp_torso * e_rot - s.kd_torso * vel[3:] - drift[3:] + w_ff, s.w_torso)
        if s.w_pelvis > 0:  # pelvis: upright, planned heading (without it the pelvis yaws off the feet in turns)
            J, drift, vel, oMf = self._frame(self.base_id, v)
            e_rot = -(R_head @ pin.log3(R_head.T @ oMf.rotation))
            task(J[3:], s.kp_torso * e_rot - s.kd_torso * vel[3:] - drift[3:] + w_ff, s.w_pelvis)
        sw = np.array(task_s)
        Jw = np.concatenate(task_J)
        Jw *= sw[:, None]
        rw = np.concatenate(task_r)
        rw *= sw
        H = np.zeros((n, n))
        g = np.empty(n)
        H[:nv, :nv] = Jw.T @ Jw  # symmetric (one syrk)
        g[:nv] = -(Jw.T @ rw)
        # posture (joints only), forces and regularisation: diagonal
        wp = self.posture_weights
        dq = pin.difference(self.model, q, self.q_posture)[6:]
        g[6:nv] -= wp * (s.kp_posture * dq - s.kd_posture * v[6:])
        g[nv:nfv] = -s.w_force * f_des
        g[nfv:] = 0.0
        diag = lay.diag.copy()  # w_reg, + w_force on the forces, + w_loop on the loop's wrench
        diag[6:nv] += wp
        H.flat[:: n + 1] += diag
        # estimated external forces (the payload estimate) enter as generalised forces
        # (a force F at offset o from a frame: the wrench (F, o x F) about the frame, tau = J' wrench)
        tau_ext = np.zeros(nv)
        for frame, offset, force in cmd.external:
            J = pin.getFrameJacobian(self.model, d, self.frame_id(frame), pin.LOCAL_WORLD_ALIGNED)
            f = np.asarray(force, float)
            tau_ext += J.T @ np.concatenate([f, cross(offset, f)])
        for frame, moment in cmd.external_moments:
            J = pin.getFrameJacobian(self.model, d, self.frame_id(frame), pin.LOCAL_WORLD_ALIGNED)
            tau_ext += J[3:].T @ np.asarray(moment, float)
        c[:6] = tau_ext[:6] - h[:6]
        # pyramids (a sole: its frame's axes; a point foot: the ground normal z, yawed with the foot's x
        # axis), -D f >= -(0, 0, 0, 0, -f_min) per point
        if nf:
            if lay.point_foot_slots.size:
                pf = lay.point_foot_slots
                R_st[pf] = rot_z(np.arctan2(R_st[pf, 1, 0], R_st[pf, 0, 0]))
            tx, ty, nz = R_st[:, :, 0], R_st[:, :, 1], R_st[:, :, 2]
            mnz = self.mu_bar * nz
            D = np.empty((len(lay.stance_feet), 5, 3))
            D[:, 0], D[:, 1], D[:, 2], D[:, 3], D[:, 4] = tx - mnz, -tx - mnz, ty - mnz, -ty - mnz, -nz
            C[lay.pyr_rows, lay.pyr_cols] = -D[lay.slot_of_point].ravel()
            c[ne : lay.n_fixed] = lay.c_pyr
        # torque limits: tau = T x + ha, T = (M_a, -J_a'); rows -T x >= ha - tau_max, T x >= -tau_max - ha
        Ma = M[6:]
        ha = h[6:] - tau_ext[6:]
        T = C[lay.n_fixed + na : e0]
        T[:, :nv] = Ma
        T[:, nv:nfv] = -JcT[6:]
        if lay.n_loop:
            T[:, nfv:] = -J_rel[:, 6:].T
        np.negative(T, out=C[lay.n_fixed : lay.n_fixed + na])
        c[lay.n_fixed : lay.n_fixed + na] = ha - self.tau_max
        c[lay.n_fixed + na : e0] = -self.tau_max - ha
        # joint-limit rows: -v_dot_j >= -a_hi, v_dot_j >= a_lo
        C[e0 + np.arange(n_hi), v_hi] = -1.0
        C[e0 + n_hi + np.arange(n_lo), v_lo] = 1.0
        c[e0 : e0 + n_hi] = -b_hi
        c[e0 + n_hi :] = b_lo
        # torque limits: first only the joints near their limit at the last tick (the others are
        # far from it), and the joint-limit rows of the joints near a bound; if the solution breaks
        # any limit, solve again with every row.  If the joint limits make it infeasible, drop them (then the torque limits).
        near = np.flatnonzero(np.abs(self.last_tau) >= s.torque_rows_above * self.tau_max)
        pruned = np.concatenate([
            lay.fixed_rows, lay.n_fixed + near, lay.n_fixed + na + near,
            e0 + np.flatnonzero(b_hi <= s.limit_rows_below), e0 + n_hi + np.flatnonzero(b_lo >= -s.limit_rows_below),
        ])
        # the attempts: the pruned rows; every row; every row but the joint limits; last, if the torque limits
        # themselves conflict with the no-slip rows and the dynamics, those rows and friction alone (the plant
        # clips the torques; `WbcOutput.torque_limits_dropped`)
        plan = ["pruned", "all"] + (["no_joint_limits"] if n_hi + n_lo else []) + ["no_torque_limits"]
        relaxed = torques_dropped = False
        x = None
        for kind in plan:
            if kind == "all" and x is None and not n_hi + n_lo:
                continue  # every row holds the pruned ones, which were infeasible: on to dropping rows
            if kind == "pruned":
                Cs, cs = C[pruned], c[pruned]
            elif kind == "all":
                Cs, cs = C, c
            else:  # without the joint limits, then without the torque limits too
                relaxed = True
                torques_dropped = kind == "no_torque_limits"
                last = lay.n_fixed if torques_dropped else e0
                Cs, cs = C[:last], c[:last]
            x, status, solve_ms = self._solve(H, g, Cs, cs, ne)
            if x is None:
                continue
            if kind != "pruned" or len(near) == na:
                break
            tau_try = T @ x + ha
            acc = x[lim_v]
            ok = (bool((np.abs(tau_try) <= self.tau_max * (1.0 + 1e-9)).all()) and bool((acc[fin_hi] <= b_hi + 1e-6).all())
                  and bool((acc[fin_lo] >= b_lo - 1e-6).all()))
            if ok:
                break
        forces = np.zeros((self.contacts.n_points, 3))
        if x is not None:
            v_dot = x[:nv]
            f = x[nv:nfv]
            tau = Ma @ v_dot + ha - JcT[6:] @ f
            if lay.n_loop:
                tau = tau - J_rel[:, 6:].T @ x[nfv:]
            forces[lay.points] = f.reshape(-1, 3)
            self.last_tau = tau
        else:
            v_dot = np.zeros(nv)
            tau = self.last_tau  # hold the last torques: never take the loop down
        at_limit = np.zeros(na, bool)
        if s.joint_limits and x is not None and not relaxed:
            acc = v_dot[lim_v]
            tight = (fin_hi & (acc >= a_hi - 1e-6)) | (fin_lo & (acc <= a_lo + 1e-6))
            at_limit[lim_v[tight] - 6] = True
        return WbcOutput(tau=tau, forces=forces, v_dot=v_dot, status=status, solve_ms=solve_ms,
                         limits_relaxed=relaxed and x is not None, at_limit=at_limit,
                         torque_limits_dropped=torques_dropped and x is not None)

    def _moment_acceleration(self, M: np.ndarray, frames: dict, lay: "_Layout", r: np.ndarray, cmd: WbcCommand) -> np.ndarray:
        """[rad/s^2] (world): the moment about the CoM of the commanded forces at the stance points (and of the
        payload estimate, ``cmd.payload_moment``) over the robot's composite rotational inertia about its CoM
        (`composite_inertia`)."""
        d = self.data
        points = np.stack([frames[f][3].translation for f in lay.stance_feet])[lay.slot_of_point] + r
        moment = np.cross(points - d.com[0], cmd.forces[lay.points]).sum(0) + np.asarray(cmd.payload_moment, float)
        return np.linalg.solve(composite_inertia(M, d.oMi[1].rotation), moment)

    def _solve(self, H: np.ndarray, g: np.ndarray, C: np.ndarray, c: np.ndarray, n_eq: int) -> tuple[np.ndarray | None, str, float]:
        """``min 1/2 x'Hx + g'x  s.t.  C[:n_eq] x = c[:n_eq], C[n_eq:] x >= c[n_eq:]``: daqp or quadprog called
        directly on the dense arrays (the small dense case they are fastest at; ``wbc.solver``), else, and when
        that solver fails, the backend layer."""
        t0 = time.perf_counter()
        if self.settings.solver == "daqp" and _daqp is not None:
            m = C.shape[0]
            upper = np.full(m, _DAQP_INF)
            upper[:n_eq] = c[:n_eq]
            sense = np.zeros(m, dtype=np.int32)
            sense[:n_eq] = 5  # daqp: active and immutable, i.e. an equality (lower = upper)
            x, _, flag, _ = _daqp.solve(np.ascontiguousarray(H), g, np.ascontiguousarray(C), upper, c, sense)
            if flag == 1 and np.all(np.isfinite(x)):
                return np.asarray(x, float), "solved", 1e3 * (time.perf_counter() - t0)
        elif self.settings.solver == "quadprog" and _quadprog is not None:
            try:
                x = _quadprog.solve_qp(H, -g, C.T, c, n_eq)[0]
                if np.all(np.isfinite(x)):
                    return x, "solved", 1e3 * (time.perf_counter() - t0)
            except ValueError:  # quadprog: "constraints are inconsistent" or "matrix G is not positive definite"
                pass
        result = self.backend.solve(qpsolvers.Problem(H, g, -C[n_eq:], -c[n_eq:], C[:n_eq], c[:n_eq]))
        ms = 1e3 * (time.perf_counter() - t0)
        if result.status is QPStatus.SOLVED and result.x is not None:
            return result.x, "solved", ms
        return None, result.status.value, ms


def composite_inertia(M: np.ndarray, R_base: np.ndarray) -> np.ndarray:
    """[kg m^2] (world): the whole robot's rotational inertia about its CoM with the joints locked (Pinocchio's
    ``data.Ig`` of ``ccrba``), from the free-flyer block of the joint-space inertia ``M`` (``crba``, base frame:
    the mass m, ``-m [c]x`` and the inertia about the base origin), shifted to the CoM and turned by the base's
    world rotation ``R_base``."""
    m = M[0, 0]
    cx = -M[0:3, 3:6] / m  # [c]x, the CoM in the base frame
    I_com = M[3:6, 3:6] + m * (cx @ cx)  # I_o - m [c]x' [c]x
    return R_base @ I_com @ R_base.T


@dataclass(frozen=True, eq=False)
class _Layout:
    """Where each stance pattern's quantities sit in the QP (index arrays, built once per pattern).

    Force columns: ``nv + 3 k`` for the k-th stance point (surfaces in order), then the closed
    loop's 6 internal-wrench columns if there is one (`WholeBodyController.close_loop`).  Constraint
    rows: 6 floating-base rows, the no-slip rows of each stance surface (from ``eq_start``), the 6 loop
    rows (from ``loop_start``), then 5 pyramid rows per stance point (``n_eq`` to ``n_fixed``).
    """

    stance_feet: tuple[int, ...]
    nf: int  # force variables
    n: int  # nv + nf + n_loop
    points: np.ndarray  # (P,) indices of the stance points in the robot's point list
    slot_of_point: np.ndarray  # (P,) which stance surface (position in stance_feet) each point is on
    corners: np.ndarray  # (P, 3) [m] the points in their foot frames (a sole's corners, a point foot's sphere centre)
    drop: np.ndarray  # (P,) [m] how far below its point (world z) each point's contact is: a point foot's sphere radius, else 0
    point_foot_slots: np.ndarray  # which stance surfaces (positions in stance_feet) are point feet
    eq_start: tuple[int, ...]  # first no-slip row of each stance surface
    eq_rows: tuple[int, ...]  # 6 (sole) or 3 (point foot)
    n_eq: int
    n_fixed: int  # equality + pyramid rows
    A0: np.ndarray  # (3 P, 6 S): the corner map (I3, -[r]x) per point with r = 0
    skew_rows: np.ndarray  # (6 P,) where each point's -[r]x block's off-diagonal entries go in it
    skew_cols: np.ndarray
    skew_src: np.ndarray  # (6 P,) which entry of the points' offsets r.ravel() each is, and its sign
    skew_sign: np.ndarray
    diag: np.ndarray  # (n,) the Hessian's diagonal weights but the posture's: w_reg, + w_force, + w_loop
    fixed_rows: np.ndarray  # arange(n_fixed)
    pyr_rows: np.ndarray  # (15 P,) row and column of each pyramid entry (a (5, 3) block per point)
    pyr_cols: np.ndarray
    c_pyr: np.ndarray  # (5 P,) right-hand side of the pyramid rows
    n_loop: int = 0  # 6 with a closed loop, else 0
    loop_start: int = 0  # its first row

    @staticmethod
    def build(wbc: "WholeBodyController", stance: tuple[bool, ...]) -> "_Layout":
        groups = wbc.contacts.groups
        feet = tuple(i for i in range(wbc.contacts.n_surfaces) if stance[i])
        points = np.array([p for f in feet for p in groups[f]], int)
        slot = np.array([k for k, f in enumerate(feet) for _ in groups[f]], int)
        corners = np.array([c for f in feet for c in wbc.corners[f]], float).reshape(-1, 3)
        pf_slot = np.array([len(groups[f]) == 1 for f in feet], bool)
        rows = tuple(3 if len(groups[f]) == 1 else 6 for f in feet)  # a point foot may roll about its contact
        starts = tuple(int(x) for x in 6 + np.cumsum((0,) + rows)[:-1])
        n_loop = 6 if wbc.loop is not None else 0
        loop_start = 6 + sum(rows)
        n_eq = loop_start + n_loop
        P = len(points)
        k, i, j = np.meshgrid(np.arange(P), np.arange(5), np.arange(3), indexing="ij")
        A0 = np.zeros((3 * P, 6 * len(feet)))
        for pt in range(P):
            A0[3 * pt : 3 * pt + 3, 6 * slot[pt] : 6 * slot[pt] + 3] = np.eye(3)
        # -[r]x = [[0, r2, -r1], [-r2, 0, r0], [r1, -r0, 0]]: (row, column, component of r, sign)
        sk = ((0, 1, 2, 1.0), (0, 2, 1, -1.0), (1, 0, 2, -1.0), (1, 2, 0, 1.0), (2, 0, 1, 1.0), (2, 1, 0, -1.0))
        n = wbc.nv + 3 * P + n_loop
        diag = np.full(n, wbc.settings.w_reg)
        diag[wbc.nv : wbc.nv + 3 * P] += wbc.settings.w_force
        diag[wbc.nv + 3 * P :] += wbc.settings.w_loop
        return _Layout(
            stance_feet=feet, nf=3 * P, n=n, points=points, slot_of_point=slot, corners=corners,
            point_foot_slots=np.flatnonzero(pf_slot),
            drop=np.array([wbc.radii[f] for f in feet for _ in groups[f]], float),
            eq_start=starts, eq_rows=rows, n_eq=n_eq, n_fixed=n_eq + 5 * P, A0=A0,
            skew_rows=np.array([3 * pt + e[0] for pt in range(P) for e in sk], int),
            skew_cols=np.array([6 * slot[pt] + 3 + e[1] for pt in range(P) for e in sk], int),
            skew_src=np.array([3 * pt + e[2] for pt in range(P) for e in sk], int),
            skew_sign=np.array([e[3] for _ in range(P) for e in sk]), diag=diag,
            fixed_rows=np.arange(n_eq + 5 * P),
            pyr_rows=(n_eq + 5 * k + i).ravel(), pyr_cols=(wbc.nv + 3 * k + j).ravel(),
            c_pyr=np.tile(np.array([0.0, 0.0, 0.0, 0.0, wbc.settings.f_min]), P),
            n_loop=n_loop, loop_start=loop_start,
        )
