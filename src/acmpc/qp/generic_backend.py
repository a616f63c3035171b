"""Any other qpsolvers solver, rebuilt every tick through `qpsolvers.solve_problem` (see `acmpc.qp`)."""

from __future__ import annotations

import sys
import time
import warnings
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from .backend import QPBackend
from .canonical import _Canon
from .types import QPSettings, QPStatus


# --------------------------------------------------------------------------
# Generic (qpsolvers) backend
# --------------------------------------------------------------------------

#: qpsolvers solvers whose interface passes infinite lb/ub through correctly;
#: for all others the finite bounds are turned into rows of G.
_NATIVE_INF_BOUNDS = {"daqp", "highs", "osqp", "piqp", "proxqp"}
#: solvers whose qpsolvers interface claims warm start but only warns about it
_NO_INITVALS = {"highs"}


def _generic_options(name: str, s: QPSettings) -> dict[str, Any]:
    """QPSettings mapped onto each solver's own keyword names (qpsolvers kwargs)."""
    e, r, it, tl = s.eps_abs, s.eps_rel, s.max_iter, s.time_limit_s
    o: dict[str, Any] = {}
    if name == "clarabel":
        # Clarabel stops when the feasibility residuals are < tol_feas and
        # (gap_abs < tol_gap_abs or gap_rel < tol_gap_rel).  eps_abs sets
        # tol_feas; the gap tolerances are never loosened past clarabel's
        # 1e-8 defaults: with tol_gap_abs = 1e-6, x was off by up to 2e-4
        # (an interior-point gap maps to a much larger error in x).
        o.update(tol_feas=e, tol_gap_abs=min(e, 1e-8), tol_gap_rel=min(r, 1e-8) if r > 0 else 1e-8)
        if it is not None:
            o["max_iter"] = int(it)
        if tl is not None:
            o["time_limit"] = float(tl)
    elif name == "daqp":
        o["primal_tol"] = e
        if it is not None:
            o["iter_limit"] = int(it)
        if tl is not None:
            o["time_limit"] = float(tl)
    elif name == "highs":
        o.update(primal_feasibility_tolerance=e, dual_feasibility_tolerance=e, output_flag=False)
        if it is not None:
            o["qp_iteration_limit"] = int(it)
        if tl is not None:
            o["time_limit"] = float(tl)
    elif name == "osqp":
        o.update(eps_abs=e, eps_rel=r, polishing=True, raise_error=False)
        o["max_iter"] = int(it) if it is not None else 10000
        if tl is not None:
            o["time_limit"] = float(tl)
    elif name == "proxqp":
        # the functional API cannot set eps_primal_inf: see _ProxQPBackend
        o.update(eps_abs=e, eps_rel=r, check_duality_gap=True, eps_duality_gap_abs=e, eps_duality_gap_rel=r)
        if it is not None:
            o["max_iter"] = int(it)
    elif name in ("piqp", "qpalm"):
        o.update(eps_abs=e, eps_rel=r)
        if it is not None:
            o["max_iter"] = int(it)
    elif name == "scs":
        o.update(eps_abs=e, eps_rel=r)
        if it is not None:
            o["max_iters"] = int(it)
        if tl is not None:
            o["time_limit_secs"] = float(tl)
    elif name in ("cvxopt", "kvxopt"):
        o.update(abstol=e, feastol=e)
        if r > 0:
            o["reltol"] = r
        if it is not None:
            o["maxiters"] = int(it)
    elif name == "ecos":
        o.update(abstol=e, feastol=e)
        if r > 0:
            o["reltol"] = r
        if it is not None:
            o["max_iters"] = int(it)
    elif name == "gurobi":
        o.update(FeasibilityTol=max(e, 1e-9), OptimalityTol=max(e, 1e-9))
        if tl is not None:
            o["TimeLimit"] = float(tl)
    elif name == "hpipm":
        o.update(tol_eq=e, tol_ineq=e, tol_stat=e, tol_comp=e)
        if it is not None:
            o["iter_max"] = int(it)
    elif name == "qpswift":
        o["ABSTOL"] = e
        if r > 0:
            o["RELTOL"] = r
        if it is not None:
            o["MAXITER"] = int(it)
    # quadprog and others: no tolerance options
    return o


def _accepts_initvals(name: str) -> bool:
    if name in _NO_INITVALS:
        return False
    fn = qpsolvers.solvers.solve_function.get(name)
    doc = getattr(sys.modules.get(getattr(fn, "__module__", ""), None), "__doc__", None) or ""
    return "does not support warm starting" not in doc


def _generic_status(name: str, sol: Any) -> tuple[QPStatus, str, int | None]:
    """(status, message, iterations) from a qpsolvers Solution."""
    extras = getattr(sol, "extras", None) or {}
    iters: int | None = None
    text = ""
    status = QPStatus.SOLVED if sol.found else QPStatus.FAILED
    if name == "clarabel" and "status" in extras:
        text = str(extras["status"]).split(".")[-1]
        if not sol.found:
            if "PrimalInfeasible" in text:
                status = QPStatus.INFEASIBLE
            elif text in ("MaxIterations", "MaxTime"):
                status = QPStatus.MAX_ITER
    elif name == "osqp" and "info" in extras:
        info = extras["info"]
        text, iters = str(info.status), int(info.iter)
        if not sol.found:
            if "primal infeasible" in text:
                status = QPStatus.INFEASIBLE
            elif "maximum iterations" in text or "time limit" in text:
                status = QPStatus.MAX_ITER
    elif name == "proxqp" and "info" in extras:
        info = extras["info"]
        text, iters = str(info.status).split(".")[-1], int(info.iter)
        if not sol.found:
            if ("INFEASIBLE" in text and "DUAL" not in text) or "CLOSEST_PRIMAL" in text:
                status = QPStatus.INFEASIBLE
            elif "MAX_ITER" in text:
                status = QPStatus.MAX_ITER
    elif name == "piqp" and "info" in extras:
        info = extras["info"]
        text, iters = str(info.status).split(".")[-1], int(info.iter)
        if not sol.found:
            if "PRIMAL_INFEASIBLE" in text:
                status = QPStatus.INFEASIBLE
            elif "MAX_ITER" in text:
                status = QPStatus.MAX_ITER
    elif name == "quadprog" and "iterations" in extras:
        iters = int(np.asarray(extras["iterations"]).reshape(-1)[0])
    if not text:
        text = "found" if sol.found else "not found (qpsolvers does not expose this solver's status)"
    return status, text, iters


class _GenericBackend(QPBackend):
    """Any installed qpsolvers solver via ``qpsolvers.solve_problem``; no persistence."""

    persistent = False

    def __init__(self, solver: str, settings: QPSettings = QPSettings(), name: str | None = None):
        super().__init__(settings)
        self.solver = solver
        self.name = name or solver
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None

    def _build(self, canon: _Canon):
        """-> (qpsolvers.Problem, dual unpacker)."""
        dense = self.solver not in qpsolvers.sparse_solvers or (
            self.settings.dense and self.solver in qpsolvers.dense_solvers
        )
        n = canon.n
        keep = np.flatnonzero(np.isfinite(canon.h))  # drop rows with h = +inf
        G_blocks: list[sp.csc_matrix] = []
        h_parts: list[np.ndarray] = []
        if canon.G is not None and keep.size:
            G_blocks.append(canon.G if keep.size == canon.m_in else canon.G[keep])
            h_parts.append(canon.h[keep])
        native = self.solver in _NATIVE_INF_BOUNDS
        lb = ub = None
        fl = np.flatnonzero(np.isfinite(canon.lb))
        fu = np.flatnonzero(np.isfinite(canon.ub))
        fixed = np.zeros(0, dtype=np.int64)
        P, A, b = canon.P, canon.A, canon.b
        if native:
            lb = canon.lb if fl.size else None
            ub = canon.ub if fu.size else None
            n_lb = n_ub = 0
        else:
            I = sp.identity(n, format="csr")
            # lb == ub becomes an equality row, not two opposite inequalities
            # (quadprog declared such feasible problems inconsistent)
            is_fixed = np.isfinite(canon.lb) & (canon.lb == canon.ub)
            if is_fixed.any():
                fixed = np.flatnonzero(is_fixed)
                fl = np.flatnonzero(np.isfinite(canon.lb) & ~is_fixed)
                fu = np.flatnonzero(np.isfinite(canon.ub) & ~is_fixed)
                E = I[fixed].tocsc()
                A = E if A is None else sp.vstack([A, E], format="csc")
                b = np.concatenate([canon.b, canon.lb[fixed]])
            if fl.size:
                G_blocks.append(-I[fl].tocsc())
                h_parts.append(-canon.lb[fl])
            if fu.size:
                G_blocks.append(I[fu].tocsc())
                h_parts.append(canon.ub[fu])
            n_lb, n_ub = fl.size, fu.size
        G = sp.vstack(G_blocks, format="csc") if G_blocks else None
        h = np.concatenate(h_parts) if h_parts else None
        if dense:
            P = P.toarray()
            G = G.toarray() if G is not None else None
            A = A.toarray() if A is not None else None
        prob = qpsolvers.Problem(P, canon.q, G, h, A, b if A is not None else None, lb, ub)
        k = keep.size if canon.G is not None else 0

        def duals(sol) -> tuple:
            y_all = None if sol.y is None else np.asarray(sol.y, dtype=float).reshape(-1)
            y = y_all[: canon.m_eq] if (canon.m_eq and y_all is not None) else None
            z_all = None if sol.z is None else np.asarray(sol.z, dtype=float).reshape(-1)
            z = None
            if canon.m_in and z_all is not None and z_all.size >= k:
                z = np.zeros(canon.m_in)
                z[keep] = z_all[:k]
            zb = np.zeros(n)
            if native:
                if sol.z_box is not None and np.size(sol.z_box) == n:
                    zb = np.asarray(sol.z_box, dtype=float).reshape(-1)
            elif z_all is not None and z_all.size == k + n_lb + n_ub:
                zb[fl] -= z_all[k : k + n_lb]
                zb[fu] += z_all[k + n_lb :]
            if fixed.size and y_all is not None and y_all.size == canon.m_eq + fixed.size:
                zb[fixed] = y_all[canon.m_eq :]
            return y, z, zb

        return prob, duals

    def _solve(self, canon, problem, initvals, t0):
        prob, duals = self._build(canon)
        x0 = initvals
        if x0 is None and self.settings.warm_start and self._x is not None and self._x.size == canon.n:
            x0 = self._x
        if not _accepts_initvals(self.solver):
            x0 = None
        opts = _generic_options(self.solver, self.settings)
        t1 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            sol = qpsolvers.solve_problem(prob, solver=self.solver, initvals=x0, **opts)
        t2 = time.perf_counter()
        build = getattr(sol, "build_time", None)
        inner = getattr(sol, "solve_time", None)
        if inner is None or build is None or not (0 <= inner <= t2 - t1):
            solve_time, setup_time = t2 - t1, t1 - t0
        else:
            solve_time, setup_time = inner, (t2 - t0) - inner
        status, text, iters = _generic_status(self.solver, sol)
        if caught:
            text += "; " + "; ".join(sorted({str(w.message) for w in caught}))
        y, z, zb = duals(sol) if sol.x is not None else (None, None, None)
        result = self._finish(canon, status, sol.x, y, z, zb, solve_time, setup_time, iters, text)
        if result.status is QPStatus.SOLVED:
            self._x = result.x.copy()
        return result
