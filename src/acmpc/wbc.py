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
without them and the tick is counted (`WbcOutput.limits_relaxed`).

Tasks: CoM (PD to the reference), swing feet (PD on position, and on
orientation for a sole), torso and pelvis orientation (upright, planned heading; the
torso leans back against the payload moment), posture (PD to the reference
configuration).  All vectors world frame (Pinocchio LOCAL_WORLD_ALIGNED);
corner offsets in the sole frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import time

import numpy as np
import pinocchio as pin
import qpsolvers

try:  # the dense inverse-dynamics QP is small: quadprog's Goldfarb-Idnani is the fastest here
    import quadprog as _quadprog
except ImportError:  # pragma: no cover - then the backend layer's solver is used
    _quadprog = None

from .contacts import ContactSet
from .exceptions import ConfigError
from .model import rot_z
from .qp import QPBackend, QPSettings, QPStatus, make_backend


@dataclass(frozen=True)
class WbcSettings:
    """Weights (dimensionless, on [N] or [m/s^2]/[rad/s^2] errors) and PD gains [1/s^2], [1/s]."""

    w_force: float = 1.0
    w_com: float = 10.0
    w_swing: float = 1.0e3
    w_torso: float = 10.0
    w_pelvis: float = 10.0  # pelvis (base link) orientation: planned heading, upright (0: no task)
    w_posture: float = 1.0e-1
    w_posture_arms: float = 1.0e-1  # the posture weight of the arm joints (names starting with "arm_")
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
    solver: str = "quadprog"

    def __post_init__(self) -> None:
        for name in ("limit_horizon_s", "velocity_horizon_s", "limit_rows_below"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v <= 0:
                raise ConfigError(f"wbc.{name}", f"must be a number > 0, got {v!r}")
        if not isinstance(self.limit_margin_rad, (int, float)) or self.limit_margin_rad < 0:
            raise ConfigError("wbc.limit_margin_rad", f"must be a number >= 0 [rad], got {self.limit_margin_rad!r}")
        for name in ("w_force", "w_com", "w_swing", "w_torso", "w_pelvis", "w_posture", "w_posture_arms", "w_reg"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v < 0:
                raise ConfigError(f"wbc.{name}", f"must be a number >= 0, got {v!r}")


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
    at_limit: np.ndarray | None = None  # (nv - 6,) bool: joints whose position-limit bound is active (within 1e-6)


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class WholeBodyController:
    """Inverse-dynamics QP for a free-flyer legged robot: any set of contact surfaces (soles, point feet).

    ``contacts``: one surface per foot, named by its Pinocchio frame, its points given in that
    frame [m] (a sole's corners); a point foot's single point is a *world* offset from its frame
    (the bottom of the foot sphere, (0, 0, -radius), whatever the leg's angle).
    """

    def __init__(
        self,
        model: "pin.Model",
        contacts: ContactSet,
        torso_frame: str,
        q_posture: np.ndarray,
        settings: WbcSettings = WbcSettings(),
        backend: QPBackend | None = None,
    ):
        self.model = model
        self.data = model.createData()
        self.settings = settings
        self.contacts = contacts
        for surf in contacts.surfaces:
            if not model.existFrame(surf.name):
                raise ConfigError("robot.contacts", f"no frame {surf.name!r} in the model")
        self.sole_ids = tuple(model.getFrameId(surf.name) for surf in contacts.surfaces)
        self.torso_id = model.getFrameId(torso_frame)
        self.corners = tuple(surf.points for surf in contacts.surfaces)  # (k, 3) frame offsets per surface
        self.q_posture = np.asarray(q_posture, float).copy()
        self.nv = model.nv
        arm = np.zeros(model.nv - 6, dtype=bool)
        for j in range(2, model.njoints):  # 0: universe, 1: the free flyer
            jt = model.joints[j]
            if model.names[j].startswith("arm_") and jt.nv:
                arm[jt.idx_v - 6 : jt.idx_v - 6 + jt.nv] = True
        self.posture_weights = np.where(arm, settings.w_posture_arms, settings.w_posture)
        self.tau_max = settings.torque_margin * np.asarray(model.effortLimit[6:], float)
        fallback = "clarabel" if settings.solver == "quadprog" else settings.solver  # bounded IPM (proxqp stalled here)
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

    def _kinematics(self, q: np.ndarray, v: np.ndarray) -> None:
        m, d = self.model, self.data
        pin.computeAllTerms(m, d, q, v)
        pin.forwardKinematics(m, d, q, v, self._a0)
        pin.updateFramePlacements(m, d)
        pin.centerOfMass(m, d, q, v, self._a0)

    def _frame(self, fid: int, v: np.ndarray):
        """(J 6xnv, drift acceleration 6, velocity 6, placement) of a frame, LOCAL_WORLD_ALIGNED."""
        m, d = self.model, self.data
        J = pin.getFrameJacobian(m, d, fid, pin.LOCAL_WORLD_ALIGNED)
        acc = pin.getFrameClassicalAcceleration(m, d, fid, pin.LOCAL_WORLD_ALIGNED)
        return J, np.concatenate([acc.linear, acc.angular]), J @ v, d.oMf[fid]

    def acceleration_bounds(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(v indices, a_lo, a_hi) [rad/s^2]: joint accelerations that keep position and velocity limits.

        Position: q + v h + a h^2/2 stays inside [q_min + margin, q_max - margin]
        over the look-ahead h; velocity: |v + a h_v| <= v_max.  Where the two
        disagree (a joint moving fast towards a stop), the position bound wins.
        """
        s = self.settings
        h, hv, mg = s.limit_horizon_s, s.velocity_horizon_s, s.limit_margin_rad
        qj = q[self._lim_q]
        vj = v[self._lim_v]
        with np.errstate(invalid="ignore"):
            a_hi_p = 2.0 * (self.q_max - mg - qj - vj * h) / h**2
            a_lo_p = 2.0 * (self.q_min + mg - qj - vj * h) / h**2
        a_hi_v = (self.v_max - vj) / hv
        a_lo_v = (-self.v_max - vj) / hv
        a_hi = np.minimum(a_hi_p, a_hi_v)
        a_lo = np.maximum(a_lo_p, a_lo_v)
        clash = a_lo > a_hi
        a_hi = np.where(clash, a_hi_p, a_hi)
        a_lo = np.where(clash, np.minimum(a_lo_p, a_hi_p), a_lo)
        return self._lim_v, a_lo, a_hi

    def compute(self, q: np.ndarray, v: np.ndarray, cmd: WbcCommand) -> WbcOutput:
        """Joint torques for the command at state (q, v) (Pinocchio convention)."""
        s = self.settings
        nv = self.nv
        self._kinematics(q, v)
        d = self.data
        M = d.M.copy()
        M = np.triu(M) + np.triu(M, 1).T
        h = d.nle.copy()
        groups = self.contacts.groups
        stance_feet = [i for i in range(self.contacts.n_surfaces) if cmd.stance[i]]
        offs = np.cumsum([0] + [3 * len(groups[i]) for i in stance_feet])  # force columns of each stance surface
        nf = int(offs[-1])
        n = nv + nf
        # contact Jacobians of the corners (world-aligned linear), stacked (nf x nv)
        Jc = np.zeros((nf, nv))
        eq_rows: list[np.ndarray] = []
        eq_rhs: list[np.ndarray] = []
        H = np.zeros((n, n))
        g = np.zeros(n)

        def task(J: np.ndarray, r: np.ndarray, w: float) -> None:
            H[:nv, :nv] += w * J.T @ J
            g[:nv] -= w * J.T @ r

        f_des = np.zeros(nf)
        for slot, foot in enumerate(stance_feet):
            J, drift, vel, oMf = self._frame(self.sole_ids[foot], v)
            R = oMf.rotation
            o = offs[slot]
            point_foot = len(groups[foot]) == 1
            for c, point in enumerate(self.corners[foot]):
                r = point if point_foot else R @ point  # a point foot's contact: a world offset (its sphere's bottom)
                Jc[o + 3 * c : o + 3 * c + 3] = J[:3] - pin.skew(r) @ J[3:]
            f_des[o : offs[slot + 1]] = cmd.forces[list(groups[foot])].ravel()
            rows = 6 if len(groups[foot]) > 1 else 3  # a point foot may roll about its contact
            row = np.zeros((rows, n))
            row[:, :nv] = J[:rows]
            eq_rows.append(row)
            eq_rhs.append(-drift[:rows] - s.kd_stance * vel[:rows])
        # swing feet
        for foot in range(self.contacts.n_surfaces):
            tgt = cmd.swing[foot]
            if cmd.stance[foot] or tgt is None:
                continue
            J, drift, vel, oMf = self._frame(self.sole_ids[foot], v)
            e_pos = tgt.position - oMf.translation
            a_lin = tgt.acceleration + s.kp_swing * e_pos + s.kd_swing * (tgt.velocity - vel[:3])
            if len(groups[foot]) == 1:  # a point foot: position only
                task(J[:3], a_lin - drift[:3], s.w_swing)
                continue
            R_des = rot_z(tgt.yaw)
            e_rot = R_des @ pin.log3(R_des.T @ oMf.rotation) * -1.0
            a_ang = s.kp_swing * e_rot + s.kd_swing * (np.array([0.0, 0.0, tgt.yaw_rate]) - vel[3:])
            task(J, np.concatenate([a_lin, a_ang]) - drift, s.w_swing)
        # CoM
        Jcom = d.Jcom
        com, vcom = d.com[0], d.vcom[0]
        a_com = cmd.com_acc + s.kp_com * (cmd.com - com) + s.kd_com * (cmd.com_vel - vcom)
        task(Jcom, a_com - d.acom[0], s.w_com)
        # torso orientation
        J, drift, vel, oMf = self._frame(self.torso_id, v)
        # lean back against a forward payload moment (about the heading's lateral axis)
        c, sn = np.cos(cmd.heading), np.sin(cmd.heading)
        pitch_moment = float(-sn * cmd.payload_moment[0] + c * cmd.payload_moment[1])
        lean = float(np.clip(s.torso_lean_per_Nm * pitch_moment, 0.0, s.torso_lean_max))
        R_des = rot_z(cmd.heading) @ _rot_y(-lean)
        e_rot = -(R_des @ pin.log3(R_des.T @ oMf.rotation))
        task(J[3:], s.kp_torso * e_rot - s.kd_torso * vel[3:] - drift[3:], s.w_torso)
        if s.w_pelvis > 0:  # pelvis: upright, planned heading (without it the pelvis yaws off the feet in turns)
            J, drift, vel, oMf = self._frame(self.base_id, v)
            R_des = rot_z(cmd.heading)
            e_rot = -(R_des @ pin.log3(R_des.T @ oMf.rotation))
            task(J[3:], s.kp_torso * e_rot - s.kd_torso * vel[3:] - drift[3:], s.w_pelvis)
        # posture (joints only)
        dq = pin.difference(self.model, q, self.q_posture)[6:]
        wp = self.posture_weights
        H[6:nv, 6:nv] += np.diag(wp)
        g[6:nv] -= wp * (s.kp_posture * dq - s.kd_posture * v[6:])
        # forces and regularisation
        H[nv:, nv:] += s.w_force * np.eye(nf)
        g[nv:] -= s.w_force * f_des
        H += s.w_reg * np.eye(n)
        H = 0.5 * (H + H.T)
        # estimated external forces (the payload estimate) enter as generalised forces
        tau_ext = np.zeros(nv)
        for frame, offset, force in cmd.external:
            fid = self.model.getFrameId(frame)
            J = pin.getFrameJacobian(self.model, d, fid, pin.LOCAL_WORLD_ALIGNED)
            tau_ext += (J[:3] - pin.skew(np.asarray(offset, float)) @ J[3:]).T @ np.asarray(force, float)
        for frame, moment in cmd.external_moments:
            J = pin.getFrameJacobian(self.model, d, self.model.getFrameId(frame), pin.LOCAL_WORLD_ALIGNED)
            tau_ext += J[3:].T @ np.asarray(moment, float)
        # floating-base dynamics rows: M_b v_dot + h_b = J_b' f + tau_ext_b
        dyn = np.zeros((6, n))
        dyn[:, :nv] = M[:6]
        dyn[:, nv:] = -Jc[:, :6].T
        A = np.vstack([dyn] + eq_rows)
        b = np.concatenate([-h[:6] + tau_ext[:6]] + eq_rhs)
        # inequalities: pyramids (a sole: its frame's axes; a point foot: the ground normal z, yawed
        # with the foot's x axis), torque limits
        pyramid = []
        for slot, foot in enumerate(stance_feet):
            R = self.data.oMf[self.sole_ids[foot]].rotation
            if len(groups[foot]) == 1:
                R = rot_z(float(np.arctan2(R[1, 0], R[0, 0])))
            tx, ty, nz = R[:, 0], R[:, 1], R[:, 2]
            pyramid.append(np.vstack([tx - self.mu_bar * nz, -tx - self.mu_bar * nz, ty - self.mu_bar * nz, -ty - self.mu_bar * nz, -nz]))
        n_pts = nf // 3
        h_pyr = np.tile(np.array([0.0, 0.0, 0.0, 0.0, -s.f_min]), n_pts)
        Ma = M[6:]
        ha = h[6:] - tau_ext[6:]
        T = np.zeros((nv - 6, n))
        T[:, :nv] = Ma
        T[:, nv:] = -Jc[:, 6:].T
        G_pyr = np.zeros((5 * n_pts, n))
        for slot, D in enumerate(pyramid):  # per point: 4 pyramid faces + f_n >= f_min, (5, 3) blocks
            for c in range(len(groups[stance_feet[slot]])):
                k = offs[slot] // 3 + c
                G_pyr[5 * k : 5 * k + 5, nv + 3 * k : nv + 3 * k + 3] = D
        # joint-limit bounds on v_dot (position and velocity limits)
        if s.joint_limits:
            lim_v, a_lo, a_hi = self.acceleration_bounds(q, v)
            fin_hi, fin_lo = np.isfinite(a_hi), np.isfinite(a_lo)
        else:
            lim_v, a_lo, a_hi = self._lim_v[:0], np.zeros(0), np.zeros(0)
            fin_hi = fin_lo = np.zeros(0, bool)
        E_hi = np.zeros((int(fin_hi.sum()), n))
        E_hi[np.arange(E_hi.shape[0]), lim_v[fin_hi]] = 1.0
        E_lo = np.zeros((int(fin_lo.sum()), n))
        E_lo[np.arange(E_lo.shape[0]), lim_v[fin_lo]] = -1.0
        near_hi = a_hi[fin_hi] <= s.limit_rows_below
        near_lo = a_lo[fin_lo] >= -s.limit_rows_below
        # torque limits: first only the joints near their limit at the last tick (the others are
        # far from it), and the joint-limit rows of the joints near a bound; if the solution breaks
        # any limit, solve again with every row.  If the joint limits make it infeasible, drop them.
        near = np.abs(self.last_tau) >= s.torque_rows_above * self.tau_max
        every = np.ones(nv - 6, bool)
        relaxed = False
        attempts = [(near, near_hi, near_lo), (every, np.ones_like(near_hi), np.ones_like(near_lo)), None]
        for att in attempts:
            if att is None:  # the limits were infeasible with the rest: without them
                relaxed = True
                rows, rh, rl = every, np.zeros_like(near_hi), np.zeros_like(near_lo)
            else:
                rows, rh, rl = att
            G = np.vstack([G_pyr, T[rows], -T[rows], E_hi[rh], E_lo[rl]])
            hvec = np.concatenate([h_pyr, (self.tau_max - ha)[rows], (self.tau_max + ha)[rows], a_hi[fin_hi][rh], -a_lo[fin_lo][rl]])
            x, status, solve_ms = self._solve(H, g, G, hvec, A, b)
            if x is None:
                if att is None or not E_hi.shape[0] + E_lo.shape[0]:
                    break
                continue  # try without the limit rows
            if att is None:
                break
            tau_try = T @ x + ha
            acc = x[lim_v]
            ok = np.all(np.abs(tau_try) <= self.tau_max * (1.0 + 1e-9))
            ok &= bool(np.all(acc[fin_hi] <= a_hi[fin_hi] + 1e-6) and np.all(acc[fin_lo] >= a_lo[fin_lo] - 1e-6))
            if ok or rows.all():
                break
        forces = np.zeros((self.contacts.n_points, 3))
        if x is not None:
            v_dot = x[:nv]
            f = x[nv:]
            tau = Ma @ v_dot + ha - Jc[:, 6:].T @ f
            for slot, foot in enumerate(stance_feet):
                forces[list(groups[foot])] = f[offs[slot] : offs[slot + 1]].reshape(-1, 3)
            self.last_tau = tau
        else:
            v_dot = np.zeros(nv)
            tau = self.last_tau  # hold the last torques: never take the loop down
        at_limit = np.zeros(nv - 6, bool)
        if s.joint_limits and x is not None and not relaxed:
            acc = v_dot[lim_v]
            tight = (np.isfinite(a_hi) & (acc >= a_hi - 1e-6)) | (np.isfinite(a_lo) & (acc <= a_lo + 1e-6))
            at_limit[lim_v[tight] - 6] = True
        return WbcOutput(tau=tau, forces=forces, v_dot=v_dot, status=status, solve_ms=solve_ms,
                         limits_relaxed=relaxed and x is not None, at_limit=at_limit)

    def _solve(self, H, g, G, h, A, b) -> tuple[np.ndarray | None, str, float]:
        """The dense QP: quadprog called directly (the small dense case it is fastest at), else the backend layer."""
        t0 = time.perf_counter()
        if self.settings.solver == "quadprog" and _quadprog is not None:
            try:
                C = np.vstack([A, -G]).T
                bb = np.concatenate([b, -h])
                x = _quadprog.solve_qp(H, -g, C, bb, A.shape[0])[0]
                if np.all(np.isfinite(x)):
                    return x, "solved", 1e3 * (time.perf_counter() - t0)
            except ValueError:  # quadprog: "constraints are inconsistent" or "matrix G is not positive definite"
                pass
        result = self.backend.solve(qpsolvers.Problem(H, g, G, h, A, b))
        ms = 1e3 * (time.perf_counter() - t0)
        if result.status is QPStatus.SOLVED and result.x is not None:
            return result.x, "solved", ms
        return None, result.status.value, ms
