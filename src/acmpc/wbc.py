"""Whole-body inverse dynamics: the MPC's corner forces and the plan's motion into joint torques.

Pinocchio + qpsolvers (through `acmpc.qp`), not placo: the QP tracks the
MPC's *corner* forces with the same corner parametrisation and friction
pyramids as the MPC, which placo's contact models do not expose.

Decision variables ``x = (v_dot, f)``: the generalised acceleration (nv) and
3-D world forces at the 4 corners of each stance sole.  Torques are
eliminated, ``tau = M_a v_dot + h_a - J_a' f`` (actuated rows), so::

    min  w_f |f - f_mpc|^2 + sum_tasks w_i |J_i v_dot + Jdot_i v - a_i*|^2 + reg
    s.t. M_b v_dot + h_b = J_b' f              (floating-base rows: Newton-Euler)
         J_foot v_dot + Jdot_foot v = -Kd v_foot   (each stance sole: no slip)
         friction pyramids, f_z >= f_min per corner
         tau_min <= M_a v_dot + h_a - J_a' f <= tau_max

Tasks: CoM (PD to the reference), swing soles (PD on position and
orientation), torso orientation (upright, planned heading), posture (PD to
the reference configuration).  All vectors world frame (Pinocchio
LOCAL_WORLD_ALIGNED); corner offsets in the sole frame.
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

from .qp import QPBackend, QPSettings, QPStatus, make_backend


@dataclass(frozen=True)
class WbcSettings:
    """Weights (dimensionless, on [N] or [m/s^2]/[rad/s^2] errors) and PD gains [1/s^2], [1/s]."""

    w_force: float = 1.0
    w_com: float = 10.0
    w_swing: float = 1.0e3
    w_torso: float = 10.0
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
    solver: str = "quadprog"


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

    stance: tuple[bool, bool]  # (left, right) soles in contact
    forces: np.ndarray  # (8, 3) [N] desired corner forces (left 0-3, right 4-7)
    com: np.ndarray  # (3,) [m]
    com_vel: np.ndarray
    com_acc: np.ndarray
    heading: float  # [rad] torso yaw
    swing: tuple[SwingTarget | None, SwingTarget | None]
    external: tuple[tuple[str, np.ndarray, np.ndarray], ...] = ()
    """Estimated external forces: (frame, world offset of the point from the frame [m], force [N] world)."""
    payload_moment: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """[N m] the estimated payload's moment about the CoM (world): the torso leans back against it."""


@dataclass
class WbcOutput:
    tau: np.ndarray  # (nv - 6,) [N m] actuated joints, Pinocchio order
    forces: np.ndarray  # (8, 3) corner forces the QP settled on (zero in swing)
    v_dot: np.ndarray
    status: str
    solve_ms: float


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class WholeBodyController:
    """Inverse-dynamics QP for a free-flyer humanoid with two rectangular soles."""

    def __init__(
        self,
        model: "pin.Model",
        sole_frames: tuple[str, str],
        corners: tuple[np.ndarray, np.ndarray],
        torso_frame: str,
        q_posture: np.ndarray,
        settings: WbcSettings = WbcSettings(),
        backend: QPBackend | None = None,
    ):
        self.model = model
        self.data = model.createData()
        self.settings = settings
        self.sole_ids = tuple(model.getFrameId(f) for f in sole_frames)
        self.torso_id = model.getFrameId(torso_frame)
        self.corners = tuple(np.asarray(c, float) for c in corners)  # (4, 3) sole-frame offsets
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

    def compute(self, q: np.ndarray, v: np.ndarray, cmd: WbcCommand) -> WbcOutput:
        """Joint torques for the command at state (q, v) (Pinocchio convention)."""
        s = self.settings
        nv = self.nv
        self._kinematics(q, v)
        d = self.data
        M = d.M.copy()
        M = np.triu(M) + np.triu(M, 1).T
        h = d.nle.copy()
        stance_feet = [i for i in (0, 1) if cmd.stance[i]]
        nf = 12 * len(stance_feet)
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
            for c in range(4):
                r = R @ self.corners[foot][c]
                Jp = J[:3] - pin.skew(r) @ J[3:]
                Jc[12 * slot + 3 * c : 12 * slot + 3 * c + 3] = Jp
            f_des[12 * slot : 12 * slot + 12] = cmd.forces[4 * foot : 4 * foot + 4].ravel()
            row = np.zeros((6, n))
            row[:, :nv] = J
            eq_rows.append(row)
            eq_rhs.append(-drift - s.kd_stance * vel)
        # swing soles
        for foot in (0, 1):
            tgt = cmd.swing[foot]
            if cmd.stance[foot] or tgt is None:
                continue
            J, drift, vel, oMf = self._frame(self.sole_ids[foot], v)
            e_pos = tgt.position - oMf.translation
            R_des = _rot_z(tgt.yaw)
            e_rot = R_des @ pin.log3(R_des.T @ oMf.rotation) * -1.0
            a_lin = tgt.acceleration + s.kp_swing * e_pos + s.kd_swing * (tgt.velocity - vel[:3])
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
        R_des = _rot_z(cmd.heading) @ _rot_y(-lean)
        e_rot = -(R_des @ pin.log3(R_des.T @ oMf.rotation))
        task(J[3:], s.kp_torso * e_rot - s.kd_torso * vel[3:] - drift[3:], s.w_torso)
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
        # floating-base dynamics rows: M_b v_dot + h_b = J_b' f + tau_ext_b
        dyn = np.zeros((6, n))
        dyn[:, :nv] = M[:6]
        dyn[:, nv:] = -Jc[:, :6].T
        A = np.vstack([dyn] + eq_rows)
        b = np.concatenate([-h[:6] + tau_ext[:6]] + eq_rhs)
        # inequalities: pyramids (world-aligned sole frame: yaw of the sole), torque limits
        pyramid = []
        for slot, foot in enumerate(stance_feet):
            R = self.data.oMf[self.sole_ids[foot]].rotation
            tx, ty, nz = R[:, 0], R[:, 1], R[:, 2]
            pyramid.append(np.vstack([tx - self.mu_bar * nz, -tx - self.mu_bar * nz, ty - self.mu_bar * nz, -ty - self.mu_bar * nz, -nz]))
        h_pyr = np.tile(np.array([0.0, 0.0, 0.0, 0.0, -s.f_min]), 4 * len(stance_feet))
        Ma = M[6:]
        ha = h[6:] - tau_ext[6:]
        T = np.zeros((nv - 6, n))
        T[:, :nv] = Ma
        T[:, nv:] = -Jc[:, 6:].T
        n_pyr = 20 * len(stance_feet)
        G_pyr = np.zeros((n_pyr, n))
        for slot, D in enumerate(pyramid):  # per corner: 4 pyramid faces + f_n >= f_min, (5, 3) blocks
            for c in range(4):
                r0 = 20 * slot + 5 * c
                c0 = nv + 12 * slot + 3 * c
                G_pyr[r0 : r0 + 5, c0 : c0 + 3] = D
        # torque limits: first only the joints near their limit at the last tick (the others are
        # far from it); if the solution breaks any limit, solve again with every joint's rows
        near = np.abs(self.last_tau) >= s.torque_rows_above * self.tau_max
        for rows in (near, np.ones(nv - 6, bool)):
            G = np.vstack([G_pyr, T[rows], -T[rows]])
            hvec = np.concatenate([h_pyr, (self.tau_max - ha)[rows], (self.tau_max + ha)[rows]])
            x, status, solve_ms = self._solve(H, g, G, hvec, A, b)
            if x is None or rows.all():
                break
            tau_try = T @ x + ha
            if np.all(np.abs(tau_try) <= self.tau_max * (1.0 + 1e-9)):
                break
        forces = np.zeros((8, 3))
        if x is not None:
            v_dot = x[:nv]
            f = x[nv:]
            tau = Ma @ v_dot + ha - Jc[:, 6:].T @ f
            for slot, foot in enumerate(stance_feet):
                forces[4 * foot : 4 * foot + 4] = f[12 * slot : 12 * slot + 12].reshape(4, 3)
            self.last_tau = tau
        else:
            v_dot = np.zeros(nv)
            tau = self.last_tau  # hold the last torques: never take the loop down
        return WbcOutput(tau=tau, forces=forces, v_dot=v_dot, status=status, solve_ms=solve_ms)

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
