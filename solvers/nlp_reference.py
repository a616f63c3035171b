"""The MPC's nonlinear program, solved without linearisation (CasADi + IPOPT).

Each MPC tick the controller solves one convex QP: the bilinear torque
``(p_j(delta) - c) x f_j`` of the angular-momentum dynamics, the
angular-momentum contraction ``||h_w(k+1)|| <= max(||h_w(k)||, alpha_bar)``
and (with ``mpc.lyapunov = "horizon"``) the Lyapunov decrease at k >= 1 are
linearised around the shifted previous solution.  This module states the
same problem exactly, on the full decision vector of `acmpc.mpc.Layout`:

- cost: ``1/2 z'Pz + q'z + const`` from `MpcQP.build_full` (the cost has no
  linearisation; ``const`` = the terms ``w_z1 |c_ref|^2`` and
  ``w_rate |f_prev|^2`` the QP drops, so the cost is the true weighted sum of
  squares, >= 0, and relative gaps mean something);
- the rows of `build_full` that are exactly linear (CoM and linear-momentum
  dynamics, u_s definitions, friction pyramids, the k = 0 Lyapunov row, the
  polyhedral eta box) and the bounds, unchanged;
- in place of the linearised rows, `MpcQP.nonlinear_residuals` written in
  CasADi symbols: ``h_w(k+1) = h_w(k) + dt (sum_j (p_j(delta) - c(k)) x f_j(k)
  + arm_k x theta)``, the Lyapunov decrease ``g_k(z) <= s_k`` (k >= 1, if
  enabled), ``||h_w(1)||^2 <= (max(||h_w(0)||, alpha_bar) + s_0)^2`` and, for
  ``mpc.eta = "horizon"``, ``||h_w(k+1)|| - s_k <= max(||h_w(k)||, alpha_bar)``;
- the columns the reduced QP drops (inactive corners, unused footstep slots)
  fixed at zero, which is where the full problem's optimum puts them.

It is solved by IPOPT (exact Hessian, MUMPS, tol 1e-8) from the tick's
linearisation point (the information the QP had).  A QP solution is judged on
this problem twice: as returned (cost, and how much it violates the exact
constraints) and made exactly feasible (h_w re-integrated through the exact
torque from the plan's forces, CoM and footsteps; slacks raised to the least
value covering the exact constraints), which is what the plan would really
cost.  ``python -m solvers.nlp_reference`` runs the comparison on recorded
ticks; `acmpc_solvers.bench` calls the same code for its ``nlp`` source.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from acmpc.mpc import (  # noqa: E402
    EtaForm,
    Linearization,
    MpcQP,
    QPSolutionView,
    TickInput,
    yaw_planar,
)
from acmpc.qp import QPBackend, QPSettings, QPStatus, make_backend  # noqa: E402
from acmpc.record import tick_from_arrays  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

#: recorded-QP directory -> the scenario that recorded it (to rebuild MpcQP)
DEFAULT_RECORDED = {
    "centroidal": (ROOT / "out" / "qps" / "centroidal", ROOT / "configs" / "walk_payload.toml"),
    "pybullet": (ROOT / "out" / "qps" / "pybullet", ROOT / "configs" / "pybullet" / "walk_payload.toml"),
}

IPOPT_OPTIONS = {
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 3000,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": 0,
}


def casadi_available() -> bool:
    try:
        import casadi  # noqa: F401
    except Exception:  # noqa: BLE001
        return False
    return True


# --------------------------------------------------------------------------
# Recorded ticks
# --------------------------------------------------------------------------


def load_tick(path: str | Path) -> tuple[TickInput, Linearization, dict[str, Any]]:
    """(TickInput, Linearization, meta) of a file written by `acmpc.record.QPRecorder`."""
    with np.load(path, allow_pickle=False) as z:
        files = z.files
        if not any(k.startswith("tick_") for k in files):
            raise ValueError(f"{path}: no tick_* arrays (not recorded by acmpc.record)")
        tick = tick_from_arrays(z)
        lin = Linearization(**{k[4:]: z[k] for k in files if k.startswith("lin_")})
        meta = {k[5:]: z[k].item() if z[k].shape == () else z[k] for k in files if k.startswith("meta_")}
        meta["x_run"] = z["x_run"] if "x_run" in files else None
    return tick, lin, meta


def mpc_for_config(config: str | Path, overrides: Sequence[str] = ()) -> MpcQP:
    """The `MpcQP` a scenario's controller uses (settings, gains, robot mass); ``overrides`` as `--set` takes them
    (give the ones the recording was made with when they change the QP, e.g. ``mpc.eta_memory=6``)."""
    from acmpc.centroidal_sim import build_setup
    from acmpc.config import load_scenario

    setup = build_setup(load_scenario(str(config), ["output.plots=false", "output.progress=false", *overrides]))
    return setup.controller.qp


def linearization_from(qp: MpcQP, z: np.ndarray, tick: TickInput, like: Linearization | None = None) -> Linearization:
    """Re-linearisation at a full-layout iterate (what the controller does between SQP iterations: the remembered
    eta planes of ``like``, the tick's first linearisation, stay)."""
    lin = Linearization.at(qp.unpack(z, tick.x0))
    return lin if like is None else dataclasses.replace(lin, eta_planes=like.eta_planes)


def pack_linearization(qp: MpcQP, tick: TickInput, lin: Linearization) -> np.ndarray:
    """A full-layout point from a linearisation (state N extrapolated, slacks 0)."""
    L = qp.layout
    N, m, dt = L.N, qp.mass, qp.settings.dt
    states = np.zeros((N + 1, 9))
    states[0] = tick.x0
    states[1:N, 0:3] = lin.com[1:N]
    states[1:N, 3:6] = lin.h_lin[1:N]
    states[N, 3:6] = lin.h_lin[N - 1]
    states[N, 0:3] = lin.com[N - 1] + dt * lin.h_lin[N - 1] / m
    states[1:, 6:9] = lin.h_ang[1:]
    act = tick.contacts.active
    view = QPSolutionView(
        states=states,
        forces=lin.forces * act[:, :, None],
        u_s=lin.u_s.copy(),
        delta=lin.delta * tick.contacts.slot_used[:, None],
        slack_lyapunov=np.zeros(L.n_lyap),
        slack_eta=np.zeros(L.n_eta_slack),
    )
    return qp.pack(view)


# --------------------------------------------------------------------------
# Exact cost, constraints, feasibility completion (numpy)
# --------------------------------------------------------------------------


def cost_constant(qp: MpcQP, tick: TickInput) -> float:
    """The constant the QP's cost omits: sum w_z1 |c_ref(k)|^2 + w_eta |hw_ref(k)|^2 (k = 1..N) + sum_j w_rate |f_prev_j|^2 (active at k = 0)."""
    s = qp.settings
    N = qp.layout.N
    w = np.asarray(s.w_z1, float)
    c = float(np.sum(w * tick.com_ref[1 : N + 1] ** 2))
    c += float(np.sum(np.asarray(s.w_eta, float) * tick.eta_ref()[1 : N + 1] ** 2))
    act0 = tick.contacts.active[0].astype(float)
    c += float(s.w_force_rate * np.sum(act0[:, None] * tick.f_prev**2))
    return c


def _corner_points(qp: MpcQP, tick: TickInput, delta: np.ndarray) -> np.ndarray:
    con = tick.contacts
    pts = np.array(con.points, float, copy=True)
    has = con.slot >= 0
    if np.any(has):
        shift = np.einsum("sab,sb->sa", yaw_planar(con.slot_yaw), delta)
        pts[has] += shift[con.slot[has]]
    return pts


def exact_rollout(qp: MpcQP, tick: TickInput, z: np.ndarray) -> np.ndarray:
    """z with h_w re-integrated through the exact torque and slacks set to the least feasible value.

    CoM, linear momentum, forces, u_s and footsteps are the plan's own; the
    result satisfies every equality of the nonlinear problem exactly, and its
    inequalities up to what the linear rows of the plan already violated.
    """
    L = qp.layout
    s = qp.settings
    N, dt = L.N, s.dt
    z = np.array(z, float, copy=True)
    view = qp.unpack(z, tick.x0)
    act = tick.contacts.active.astype(float)
    F = view.forces * act[:, :, None]
    pts = _corner_points(qp, tick, view.delta)
    theta_p = tick.theta_hat if s.predict_with_theta_hat else np.zeros(3)
    X = view.states
    for k in range(N):
        torque = np.cross(pts[k] - X[k, 0:3], F[k]).sum(0) + np.cross(tick.payload_arm[k], theta_p)
        X[k + 1, 6:9] = X[k, 6:9] + dt * torque
    z[: 9 * N] = X[1:].ravel()
    need_l, need_e = slack_requirements(qp, tick, z)
    z[L.off_sv : L.off_se] = need_l
    z[L.off_se : L.n] = need_e
    return z


def slack_requirements(qp: MpcQP, tick: TickInput, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least slacks (>= 0) for which z satisfies the exact Lyapunov and eta constraints."""
    L = qp.layout
    s = qp.settings
    res = qp.nonlinear_residuals(z, tick)
    need_l = np.maximum(res["lyapunov"], 0.0)
    need_e = np.maximum(res["eta"], 0.0)
    if L.n_eta_slack and s.eta_form_enum is EtaForm.POLYHEDRAL:
        href = tick.eta_ref()
        hw1 = z[L.x(1, 6 + np.arange(3))] - href[1]
        r0 = max(float(np.linalg.norm(tick.x0[6:9] - href[0])), s.alpha_bar)
        need_e[0] = max(0.0, float(np.max(np.abs(hw1))) - r0 / np.sqrt(3.0))
    return need_l, need_e


def true_cost(qp: MpcQP, tick: TickInput, z: np.ndarray, full=None) -> float:
    """1/2 z'Pz + q'z + const on the full layout (the nonlinear problem's objective)."""
    if full is None:
        full = qp.build_full(tick, _dummy_lin(qp, tick))
    P = full.P
    return float(0.5 * z @ (P @ z) + full.q @ z + cost_constant(qp, tick))


def _dummy_lin(qp: MpcQP, tick: TickInput) -> Linearization:
    """Any linearisation: the cost and the exact rows of build_full do not depend on it."""
    N, S = qp.layout.N, qp.layout.S
    com = np.repeat(tick.x0[None, 0:3], N, 0)
    return Linearization(
        com=com,
        forces=np.zeros((N, qp.layout.P, 3)),
        delta=np.zeros((S, 2)),
        h_ang=np.zeros((N + 1, 3)),
        h_lin=np.zeros((N, 3)),
        u_s=np.zeros((N, 3)),
    )


def nonlinear_violation(qp: MpcQP, tick: TickInput, z: np.ndarray, full=None) -> dict[str, float]:
    """How much z violates the exact problem: equalities (max |.|), inequalities (max positive part), both."""
    L = qp.layout
    if full is None:
        full = qp.build_full(tick, _dummy_lin(qp, tick))
    res = qp.nonlinear_residuals(z, tick)
    eq = max(float(np.max(np.abs(res["dynamics"]))), float(np.max(np.abs(res["u_s"]))))
    need_l, need_e = slack_requirements(qp, tick, z)
    ineq = 0.0
    if need_l.size:
        ineq = max(ineq, float(np.max(need_l - z[L.off_sv : L.off_se])))
    if need_e.size:
        ineq = max(ineq, float(np.max(need_e - z[L.off_se : L.n])))
    npyr = 4 * L.P * L.N
    Gp = full.G[:npyr]
    ineq = max(ineq, float(np.max(Gp @ z - full.h[:npyr])))
    with np.errstate(invalid="ignore"):
        ineq = max(ineq, float(np.max(np.nan_to_num(full.lb - z, nan=0.0, neginf=0.0))), float(np.max(np.nan_to_num(z - full.ub, nan=0.0, neginf=0.0))))
    ineq = max(ineq, 0.0)
    return {"eq": eq, "ineq": ineq, "max": max(eq, ineq), "hw_dynamics": float(np.max(np.abs(res["dynamics"].reshape(L.N, 9)[:, 6:9])))}


# --------------------------------------------------------------------------
# The NLP in CasADi
# --------------------------------------------------------------------------


@dataclass
class NlpResult:
    status: str
    success: bool
    z: np.ndarray | None
    cost: float  # true cost (with the constant)
    iterations: int | None
    solve_time_s: float  # wall time of the IPOPT call (function evaluations included)
    build_time_s: float  # CasADi graph and nlpsol construction (not counted as solve time)
    violation: dict[str, float] | None


class TickNlp:
    """The exact MPC problem of one tick, as a CasADi/IPOPT NLP on the full layout."""

    def __init__(self, qp: MpcQP, tick: TickInput, lin: Linearization, ipopt_options: dict | None = None):
        import casadi as ca

        t0 = time.perf_counter()
        self.qp, self.tick = qp, tick
        L = qp.layout
        s = qp.settings
        N, dt, m = L.N, s.dt, qp.mass
        self.full = full = qp.build_full(tick, lin)
        keep = qp.build(tick, lin).keep
        n = L.n
        P = sp.csc_matrix(full.P)
        q = np.asarray(full.q, float)
        A = sp.csr_matrix(full.A)
        G = sp.csr_matrix(full.G)
        self.const = cost_constant(qp, tick)
        lb = np.array(full.lb, float)
        ub = np.array(full.ub, float)
        lb[~keep] = 0.0
        ub[~keep] = 0.0
        self.lbx, self.ubx = lb, ub

        # exact linear rows
        hw_rows = L.dyn_row(np.arange(N)[:, None], 6 + np.arange(3)).ravel()
        eq_keep = np.ones(L.n_eq, bool)
        eq_keep[hw_rows] = False
        in_keep = np.zeros(L.n_in, bool)
        npyr = 4 * L.P * N
        in_keep[:npyr] = np.repeat(tick.contacts.active.ravel(), 4)  # inactive corners: 0 z <= 1
        poly = s.eta_form_enum is EtaForm.POLYHEDRAL
        if L.n_lyap:
            in_keep[L.off_lyap_row] = True  # k = 0: exact (state measured)
        if L.n_eta_rows and poly:
            in_keep[L.off_eta_row : L.off_eta_row + 6] = True  # the inscribed box is linear
        A_ex, b_ex = A[eq_keep], full.b[eq_keep]
        G_ex, h_ex = G[in_keep], full.h[in_keep]

        z = ca.SX.sym("z", n)
        self._z = z

        def dm(M):
            M = sp.csc_matrix(M)
            return ca.DM(ca.Sparsity(M.shape[0], M.shape[1], M.indptr.tolist(), M.indices.tolist()), M.data.tolist())

        J = 0.5 * ca.bilin(dm(P), z, z) + ca.dot(ca.DM(q), z) + self.const
        g_parts, lbg, ubg = [], [], []
        if A_ex.shape[0]:
            g_parts.append(ca.mtimes(dm(A_ex), z) - ca.DM(b_ex))
            lbg.append(np.zeros(A_ex.shape[0]))
            ubg.append(np.zeros(A_ex.shape[0]))
        if G_ex.shape[0]:
            g_parts.append(ca.mtimes(dm(G_ex), z) - ca.DM(h_ex))
            lbg.append(np.full(G_ex.shape[0], -np.inf))
            ubg.append(np.zeros(G_ex.shape[0]))

        # states: X[0] measured, X[k] = z[9(k-1):9k]
        x0 = tick.x0
        X = [ca.DM(x0)] + [z[9 * (k - 1) : 9 * k] for k in range(1, N + 1)]
        con = tick.contacts
        act = con.active
        theta_p = tick.theta_hat if s.predict_with_theta_hat else np.zeros(3)
        planar = yaw_planar(con.slot_yaw)  # (S, 3, 2)
        hw_eq = []
        for k in range(N):
            c_k = X[k][0:3]
            torque = ca.DM(np.cross(tick.payload_arm[k], theta_p))
            for j in range(L.P):
                if not act[k, j]:
                    continue
                f = z[int(L.f(k, j, 0)) : int(L.f(k, j, 0)) + 3]
                p = ca.DM(con.points[k, j])
                sl = int(con.slot[k, j])
                if sl >= 0:
                    d = z[int(L.d(sl, 0)) : int(L.d(sl, 0)) + 2]
                    p = p + ca.mtimes(ca.DM(planar[sl]), d)
                torque = torque + ca.cross(p - c_k, f)
            hw_eq.append(X[k + 1][6:9] - X[k][6:9] - dt * torque)
        g_parts.append(ca.vertcat(*hw_eq))
        lbg.append(np.zeros(3 * N))
        ubg.append(np.zeros(3 * N))

        ineq = []
        if L.n_lyap > 1:  # Lyapunov decrease at k >= 1, exact
            k1, k2, beta = qp.k1, qp.k2, qp.beta
            for k in range(1, L.n_lyap):
                z1 = X[k][0:3] - ca.DM(tick.com_ref[k])
                z2 = ca.DM(k1) * z1 + X[k][3:6] / m - ca.DM(tick.vel_ref[k])
                us = z[int(L.u(k, 0)) : int(L.u(k, 0)) + 3]
                gk = (
                    -ca.dot(ca.DM(k1) * z1, z1)
                    + ca.dot(z1, z2)
                    - ca.dot(ca.DM(beta * k2) * z2, z2)
                    + ca.dot(ca.DM(beta) * z2, us) / m
                )
                ineq.append(gk - z[L.off_sv + k])
        if L.n_eta_rows:
            eps2 = 1e-12
            href = tick.eta_ref()
            eta = [X[k][6:9] - ca.DM(href[k]) for k in range(N + 1)]
            if not poly:
                r0 = max(float(np.linalg.norm(x0[6:9] - href[0])), s.alpha_bar)
                ineq.append(ca.dot(eta[1], eta[1]) - (r0 + z[L.off_se]) ** 2)
            for k in range(1, L.n_eta_slack):
                nk1 = ca.sqrt(ca.dot(eta[k + 1], eta[k + 1]) + eps2)
                nk = ca.sqrt(ca.dot(eta[k], eta[k]) + eps2)
                ineq.append(nk1 - z[L.off_se + k] - ca.fmax(nk, s.alpha_bar))
        if ineq:
            g_parts.append(ca.vertcat(*ineq))
            lbg.append(np.full(len(ineq), -np.inf))
            ubg.append(np.zeros(len(ineq)))
        self.lbg = np.concatenate(lbg)
        self.ubg = np.concatenate(ubg)
        opts = dict(IPOPT_OPTIONS)
        if ipopt_options:
            opts.update(ipopt_options)
        self.solver = ca.nlpsol("mpc_nlp", "ipopt", {"x": z, "f": J, "g": ca.vertcat(*g_parts)}, opts)
        self.n_constraints = int(self.lbg.size)
        self.build_time_s = time.perf_counter() - t0

    def solve(self, z0: np.ndarray) -> NlpResult:
        z0 = np.clip(np.asarray(z0, float), self.lbx, self.ubx)
        t = time.perf_counter()
        try:
            sol = self.solver(x0=z0, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        except Exception as exc:  # noqa: BLE001 - a failed NLP is a result, not a crash
            return NlpResult(f"exception: {exc}", False, None, float("nan"), None, time.perf_counter() - t, self.build_time_s, None)
        dt = time.perf_counter() - t
        st = self.solver.stats()
        z = np.asarray(sol["x"], float).reshape(-1)
        status = str(st.get("return_status", "?"))
        ok = bool(st.get("success", False)) or status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
        viol = nonlinear_violation(self.qp, self.tick, z, self.full)
        return NlpResult(status, ok, z, true_cost(self.qp, self.tick, z, self.full), int(st.get("iter_count", -1)), dt, self.build_time_s, viol)


# --------------------------------------------------------------------------
# QP vs NLP on recorded ticks
# --------------------------------------------------------------------------


def _solve_qp(backend: QPBackend, qp: MpcQP, tick: TickInput, lin: Linearization, init_full: np.ndarray | None):
    """Build + solve one QP; -> (z_full or None, build_s, setup_s, solve_s, status)."""
    tb = time.perf_counter()
    reduced = qp.build(tick, lin)
    build_s = time.perf_counter() - tb
    init = None
    if init_full is not None:
        init = reduced.restrict(init_full)
    try:
        r = backend.solve(reduced.problem, init, pattern=reduced.pattern)
    except Exception as exc:  # noqa: BLE001
        return None, build_s, 0.0, 0.0, f"exception: {exc}"
    if r.status is not QPStatus.SOLVED or r.x is None:
        return None, build_s, r.setup_time_s, r.solve_time_s, r.status.value
    return reduced.expand(r.x), build_s, r.setup_time_s, r.solve_time_s, "solved"


def compare_recorded(
    sets: dict[str, tuple[Path, Path]] | None = None,
    stride: int = 7,
    backend: str = "piqp",
    eps: float = 1e-6,
    sqp_max: int = 3,
    max_ticks: int | None = None,
    init: str = "lin",
    progress: bool = False,
    overrides: Sequence[str] = (),
) -> list[dict[str, Any]]:
    """One row per sampled tick: NLP optimum vs the 1-QP (and 2-, 3-QP SQP) solutions.

    The QP backend runs warm over *every* tick of each recording in order
    (initvals = previous tick's solution when the size matches), so its
    timing is the closed-loop one; IPOPT runs on every ``stride``-th tick in
    the same process, side by side.
    """
    sets = sets or DEFAULT_RECORDED
    rows: list[dict[str, Any]] = []
    for set_name, (directory, config) in sets.items():
        files = sorted(glob.glob(str(Path(directory) / "*.npz")))
        if not files:
            continue
        qp = mpc_for_config(config, overrides)
        settings = QPSettings(eps_abs=eps, warm_start=True, kkt_solver="sparse_multistage")  # as the controller runs piqp
        main_backend = make_backend(backend, settings)
        sqp_backend = make_backend(backend, settings)
        prev: np.ndarray | None = None
        sampled = 0
        for i, f in enumerate(files):
            tick, lin, meta = load_tick(f)
            z1, b_s, su_s, so_s, st1 = _solve_qp(main_backend, qp, tick, lin, prev)
            prev = z1 if z1 is not None else None
            if i % stride:
                continue
            if max_ticks is not None and sampled >= max_ticks:
                break
            sampled += 1
            row: dict[str, Any] = dict(set=set_name, file=Path(f).name, tick=int(meta.get("tick", i)), t=float(meta.get("t", np.nan)),
                                       backend=backend, n_active=int(tick.contacts.active[0].sum()))
            row.update(qp_build_ms=1e3 * b_s, qp_setup_ms=1e3 * su_s, qp_solve_ms=1e3 * so_s, qp_total_ms=1e3 * (b_s + su_s + so_s), qp_status=st1)
            try:
                nlp = TickNlp(qp, tick, lin)
            except Exception as exc:  # noqa: BLE001
                row.update(nlp_status=f"build failed: {exc}", nlp_success=False)
                rows.append(row)
                continue
            z_init = pack_linearization(qp, tick, lin) if init == "lin" or z1 is None else z1
            res = nlp.solve(z_init)
            row.update(nlp_status=res.status, nlp_success=res.success, nlp_cost=res.cost, nlp_iter=res.iterations,
                       nlp_solve_ms=1e3 * res.solve_time_s, nlp_build_ms=1e3 * res.build_time_s,
                       nlp_violation=res.violation["max"] if res.violation else np.nan, n_vars=qp.layout.n, n_con=nlp.n_constraints)
            # SQP iterations k = 1..sqp_max (k = 1 is the controller's real-time QP)
            z_k, lin_k = z1, lin
            cum_ms = row["qp_total_ms"]
            for k in range(1, sqp_max + 1):
                if k > 1:
                    if z_k is None:
                        break
                    lin_k = linearization_from(qp, z_k, tick, like=lin)
                    z_k, b2, su2, so2, _ = _solve_qp(sqp_backend, qp, tick, lin_k, z_k)
                    cum_ms += 1e3 * (b2 + su2 + so2)
                if z_k is None:
                    row[f"qp{k}_status"] = "failed"
                    break
                raw_cost = true_cost(qp, tick, z_k, nlp.full)
                raw_viol = nonlinear_violation(qp, tick, z_k, nlp.full)
                z_roll = exact_rollout(qp, tick, z_k)
                roll_cost = true_cost(qp, tick, z_roll, nlp.full)
                roll_viol = nonlinear_violation(qp, tick, z_roll, nlp.full)
                row[f"qp{k}_status"] = "solved"
                row[f"qp{k}_cum_ms"] = cum_ms
                row[f"qp{k}_cost_raw"] = raw_cost
                row[f"qp{k}_violation_raw"] = raw_viol["max"]
                row[f"qp{k}_hw_residual"] = raw_viol["hw_dynamics"]
                row[f"qp{k}_cost_feasible"] = roll_cost
                row[f"qp{k}_violation_feasible"] = roll_viol["max"]
                if res.success and res.z is not None:
                    denom = max(abs(res.cost), 1e-9)
                    row[f"qp{k}_gap_raw"] = (raw_cost - res.cost) / denom
                    row[f"qp{k}_gap"] = (roll_cost - res.cost) / denom
                    vq, vn = qp.unpack(z_k, tick.x0), qp.unpack(res.z, tick.x0)
                    actm = tick.contacts.active[:, :, None]
                    row[f"qp{k}_df_max_N"] = float(np.max(np.abs((vq.forces - vn.forces) * actm)))
                    row[f"qp{k}_dcom_max_m"] = float(np.max(np.linalg.norm(vq.states[:, 0:3] - vn.states[:, 0:3], axis=1)))
                    row[f"qp{k}_dhw_max"] = float(np.max(np.linalg.norm(vq.states[:, 6:9] - vn.states[:, 6:9], axis=1)))
            if res.success:
                row["time_ratio_total"] = row["nlp_solve_ms"] / row["qp_total_ms"] if row["qp_total_ms"] > 0 else np.nan
                qs = row["qp_setup_ms"] + row["qp_solve_ms"]
                row["time_ratio_solve"] = row["nlp_solve_ms"] / qs if qs > 0 else np.nan
            rows.append(row)
            if progress:
                print(f"  {set_name} tick {row['tick']:4d}: nlp {row.get('nlp_status')} {row.get('nlp_solve_ms', np.nan):7.1f} ms, "
                      f"qp {row['qp_total_ms']:6.2f} ms, gap1 {row.get('qp1_gap', np.nan):+.2e}", flush=True)
    return rows


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians / maxima over ticks where both the NLP and the QP solved."""
    ok = [r for r in rows if r.get("nlp_success") and r.get("qp1_status") == "solved"]
    out: dict[str, Any] = dict(ticks=len(rows), compared=len(ok), nlp_failures=sum(1 for r in rows if not r.get("nlp_success")))
    if not ok:
        return out

    def col(name):
        return np.array([r[name] for r in ok if name in r and r[name] is not None and np.isfinite(r[name])], float)

    def stat(name, f):
        v = col(name)
        return float(f(v)) if v.size else None

    out["nlp_solve_ms_median"] = stat("nlp_solve_ms", np.median)
    out["nlp_solve_ms_p90"] = stat("nlp_solve_ms", lambda v: np.percentile(v, 90))
    out["nlp_build_ms_median"] = stat("nlp_build_ms", np.median)
    out["nlp_iter_median"] = stat("nlp_iter", np.median)
    out["qp_total_ms_median"] = stat("qp_total_ms", np.median)
    out["qp_solve_ms_median"] = stat("qp_solve_ms", np.median)
    out["ratio_of_medians_total"] = out["nlp_solve_ms_median"] / out["qp_total_ms_median"] if out["qp_total_ms_median"] else None
    out["time_ratio_total_median"] = stat("time_ratio_total", np.median)
    out["time_ratio_total_min"] = stat("time_ratio_total", np.min)
    out["nlp_violation_max"] = stat("nlp_violation", np.max)
    for k in (1, 2, 3):
        if f"qp{k}_gap" not in ok[0] and not any(f"qp{k}_gap" in r for r in ok):
            continue
        out[f"qp{k}_gap_median"] = stat(f"qp{k}_gap", np.median)
        out[f"qp{k}_gap_p90"] = stat(f"qp{k}_gap", lambda v: np.percentile(v, 90))
        out[f"qp{k}_gap_max"] = stat(f"qp{k}_gap", np.max)
        out[f"qp{k}_gap_min"] = stat(f"qp{k}_gap", np.min)
        g = col(f"qp{k}_gap")
        out[f"qp{k}_within_1pct"] = float(np.mean(g <= 0.01)) if g.size else None
        out[f"qp{k}_gap_raw_median"] = stat(f"qp{k}_gap_raw", np.median)
        out[f"qp{k}_violation_raw_max"] = stat(f"qp{k}_violation_raw", np.max)
        out[f"qp{k}_violation_raw_median"] = stat(f"qp{k}_violation_raw", np.median)
        out[f"qp{k}_hw_residual_max"] = stat(f"qp{k}_hw_residual", np.max)
        out[f"qp{k}_violation_feasible_max"] = stat(f"qp{k}_violation_feasible", np.max)
        out[f"qp{k}_df_max_N_median"] = stat(f"qp{k}_df_max_N", np.median)
        out[f"qp{k}_df_max_N_max"] = stat(f"qp{k}_df_max_N", np.max)
        out[f"qp{k}_dcom_max_m_median"] = stat(f"qp{k}_dcom_max_m", np.median)
        out[f"qp{k}_dcom_max_m_max"] = stat(f"qp{k}_dcom_max_m", np.max)
        out[f"qp{k}_cum_ms_median"] = stat(f"qp{k}_cum_ms", np.median)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="NLP (CasADi/IPOPT) reference vs the MPC's QP on recorded ticks")
    from acmpc.validation import cli_number

    ap.add_argument("--stride", type=cli_number(lo=1, integer=True), default=7,
                    help="every N-th recorded tick gets an IPOPT solve (keep it coprime with the MPC ticks per knot, 5 at 50 Hz "
                         "and 0.1 s knots: a multiple of 5 samples one phase of the knot cycle only, and the ticks where "
                         "the horizon's contact schedule moves are the hardest)")
    ap.add_argument("--backend", default="piqp")
    ap.add_argument("--eps", type=cli_number(lo=0.0, strict=True), default=1e-6)
    ap.add_argument("--max-ticks", type=cli_number(lo=1, integer=True), default=None, help="per recording")
    ap.add_argument("--init", choices=["lin", "qp"], default="lin", help="IPOPT initial point: the tick's linearisation point or the QP solution")
    ap.add_argument("--out", default=None, help="write rows and summary as JSON here")
    ap.add_argument("--recorded", action="append", default=None, metavar="NAME=DIR=CONFIG",
                    help="a recording and the scenario that made it (repeatable; default: out/qps/centroidal and out/qps/pybullet)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="the overrides the recordings were made with, where they change the QP (e.g. mpc.eta_memory=6)")
    args = ap.parse_args(argv)
    if not casadi_available():
        print("casadi is not installed: pip install 'casadi>=3.6'", file=sys.stderr)
        return 2
    sets = None
    if args.recorded:
        sets = {}
        for item in args.recorded:
            parts = item.split("=")
            if len(parts) != 3 or not all(parts):
                ap.error(f"--recorded: expected NAME=DIR=CONFIG, got {item!r}")
            sets[parts[0]] = (Path(parts[1]), Path(parts[2]))
    rows = compare_recorded(sets=sets, stride=args.stride, backend=args.backend, eps=args.eps, max_ticks=args.max_ticks,
                            init=args.init, progress=True, overrides=args.overrides)
    summ = summarize(rows)
    print(json.dumps(summ, indent=1))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(dict(summary=summ, rows=rows), indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
