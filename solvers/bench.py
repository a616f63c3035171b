"""QP backend comparison for acmpc (the project's issue 4).

    acmpc bench [--sources recorded,external,closed-loop,scaling,nlp] [--solvers piqp,osqp,...]
                [--eps 1e-6] [--out out/bench]
    python -m acmpc_solvers.bench ...          (same; run from the repository root)

Sources
-------
``recorded``
    The QPs the controller solved in closed loop, recorded with
    ``acmpc run CONFIG --record-qps DIR`` (default: ``out/qps/centroidal`` from
    ``configs/walk_payload.toml`` and ``out/qps/pybullet`` from
    ``configs/pybullet/walk_payload.toml``).  Each file's ``tick_*``/``lin_*``
    arrays rebuild the problem with the controller's own `MpcQP.build`, so
    the backends see the controller's sparse pattern (a file's dense arrays,
    handed to the layer as they are, keep a full pattern and make the sparse
    backends 20-100x slower; the rebuilt problem is checked against them).
``external``
    The 62 problems of mpc_qpbenchmark (``--external-dir``), loaded with
    ``qpsolvers.Problem.load`` (``allow_pickle=False``) and converted to
    ``scipy.sparse`` with exact zeros dropped, as qpsolvers does for sparse
    solvers.
``closed-loop``
    ``configs/walk_payload.toml`` on the exact centroidal dynamics with each
    backend (warm start, the controller's defaults): falls, CoM errors,
    tick time (as `solvers/bench_tick.py`).
``scaling``
    The same closed loop for horizons 5, 10, 20, 30, 40 knots
    (``--set mpc.horizon=N``, 4 s), tick time against N and the fitted
    exponent a of ``t ~ N^a``; a backend whose median tick exceeds
    ``--scaling-budget-ms`` is not run at longer horizons.
``nlp``
    `acmpc_solvers.nlp_reference`: the exact nonlinear MPC problem in CasADi/IPOPT
    on recorded ticks against 1, 2, 3 QPs per tick with the fastest warm
    backend, timed side by side.

Variants and metrics
--------------------
Every backend runs with ``QPSettings(eps_abs=eps)`` (the layer maps eps onto
each solver's own options), ``cold`` (a new backend object per problem, no
initial guess) and ``warm`` (one backend object for a sequence, its own warm
start on, ``initvals`` = the previous problem's solution when the size
matches), ``sparse`` and ``dense`` (``QPSettings.dense``; only where the
backend honours it: proxqp and piqp; daqp and quadprog are dense only; osqp,
clarabel, highs sparse only).

- primal residual ``max(|Ax-b|, (Gx-h)+, (lb-x)+, (x-ub)+)`` (inf-norm);
- dual residual ``|Px + q + A'y + G'z + z_box|_inf``;
- duality gap ``|x'Px + q'x + b'y + h'z + lb'min(z_box,0) + ub'max(z_box,0)|``
  (finite rows only), with the qpsolvers sign convention (z >= 0, z_box =
  z_ub - z_lb); "n/a" where a backend returns no duals;
- success: status SOLVED and primal residual <= eps * max(1, |h|_inf, |b|_inf)
  (the scaling of acmpc.qp);
- agreement: |f(x) - f_ref| <= agree_tol * max(1, |f_ref|) with f_ref from
  clarabel at eps = 1e-9 (piqp at 1e-9 where clarabel fails; the two are
  cross-checked and their largest disagreement reported);
- qpbenchmark's own criterion: found and primal, dual residual and gap all
  below 1 ("default" settings of mpc_qpbenchmark) or below 1e-6 ("mid");
- time limit: ``QPSettings.time_limit_s`` = 10 s (``--time-limit``; honoured by
  osqp, clarabel, daqp, highs): without one HiGHS cycled forever on 3 of the
  recorded PyBullet QPs;
- time: ``setup_time_s + solve_time_s`` of the layer (conversion, setup or
  update, solve; not the MPC's build), median, p99 and the shifted geometric
  mean with a shift of 10 ms, failures charged 10 s (qpbenchmark charges its
  10 s time limit; its report.py shifts by 10 on runtimes in seconds, which
  for millisecond solves would flatten every ratio to 1, hence 10 ms here).

Output (``--out``): ``report.md``, ``results.csv`` (one row per source,
set, backend and variant), ``problems_<source>.csv`` (one row per problem),
``closed_loop.csv``, ``scaling.csv``, ``nlp.csv``, ``summary.json`` (running
one source keeps the others' stored results) and PNG plots.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import glob
import json
import math
import os
import platform
import re
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Iterable

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import qpsolvers  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from acmpc.exceptions import interrupt_status, stop_on_sigterm  # noqa: E402
from acmpc.qp import QPResult, QPSettings, QPStatus, available_backends, make_backend, residual_scale  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_EXTERNAL = Path(os.environ.get("ACMPC_QPBENCH_DIR", str(ROOT / "solvers" / "data" / "mpc_qpbenchmark" / "data")))
ALL_SOURCES = ("recorded", "external", "closed-loop", "scaling", "nlp")
SHIFT_S = 0.010  # shifted geometric mean shift [s]
FAIL_TIME_S = 10.0  # time charged to a failure in the shifted geometric mean [s]
REF_EPS = 1e-9
AGREE_TOL = 1e-5
SLOW_DEFAULT = ("osqp", "quadprog", "highs")
HORIZONS = (5, 10, 20, 30, 40)
#: mpc_qpbenchmark's success tolerances (primal = dual = gap) for its "default" and "mid_accuracy" settings
QPB_TOL = {"default": 1.0, "mid": 1e-6}


# --------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------


class Canon:
    """A problem's data as arrays (sparse matrices kept sparse), with the residual scale of acmpc.qp."""

    def __init__(self, problem: qpsolvers.Problem):
        P, q, G, h, A, b, lb, ub = problem.unpack()
        self.q = np.asarray(q, float).reshape(-1)
        n = self.n = self.q.size

        def mat(M, rows):
            if M is None or rows == 0:
                return None
            M = sp.csr_matrix(M) if sp.issparse(M) else np.atleast_2d(np.asarray(M, float))
            return M

        self.P = sp.csr_matrix(P) if sp.issparse(P) else np.asarray(P, float).reshape(n, n)
        self.h = np.zeros(0) if h is None else np.asarray(h, float).reshape(-1)
        self.b = np.zeros(0) if b is None else np.asarray(b, float).reshape(-1)
        self.G = mat(G, self.h.size)
        self.A = mat(A, self.b.size)
        self.lb = np.full(n, -np.inf) if lb is None else np.asarray(lb, float).reshape(-1)
        self.ub = np.full(n, np.inf) if ub is None else np.asarray(ub, float).reshape(-1)
        self.has_box = bool(np.isfinite(self.lb).any() or np.isfinite(self.ub).any())

    def scale(self) -> float:
        """max(1, |h|_inf (finite entries), |b|_inf): the residual scale of acmpc.qp."""
        return residual_scale(self.h, self.b)

    def objective(self, x: np.ndarray) -> float:
        return float(0.5 * x @ (self.P @ x) + self.q @ x)


def _canon(problem) -> Canon:
    return problem if isinstance(problem, Canon) else Canon(problem)


def primal_residual(problem, x) -> float:
    """max(|Ax - b|, max(Gx - h, 0), max(lb - x, 0), max(x - ub, 0)), inf-norm; inf without a finite x."""
    c = _canon(problem)
    if x is None:
        return float("inf")
    x = np.asarray(x, float).reshape(-1)
    if x.shape != (c.n,) or not np.all(np.isfinite(x)):
        return float("inf")
    r = 0.0
    if c.A is not None:
        r = max(r, float(np.max(np.abs(c.A @ x - c.b))))
    if c.G is not None:
        fin = np.isfinite(c.h)
        if fin.any():
            r = max(r, float(np.max(np.maximum((c.G @ x)[fin] - c.h[fin], 0.0))))
    if c.n:
        with np.errstate(invalid="ignore"):
            r = max(r, float(np.max(np.maximum(c.lb - x, 0.0))), float(np.max(np.maximum(x - c.ub, 0.0))))
    return r


def _duals_ok(c: Canon, y, z, z_box) -> bool:
    if c.b.size and y is None:
        return False
    if c.h.size and z is None:
        return False
    if c.has_box and z_box is None:
        return False
    return True


def dual_residual(problem, x, y, z, z_box) -> float | None:
    """|Px + q + A'y + G'z + z_box|_inf; None when the duals needed are missing."""
    c = _canon(problem)
    if x is None or not _duals_ok(c, y, z, z_box):
        return None
    x = np.asarray(x, float).reshape(-1)
    r = c.P @ x + c.q
    if c.A is not None:
        r = r + c.A.T @ np.asarray(y, float).reshape(-1)
    if c.G is not None:
        r = r + c.G.T @ np.asarray(z, float).reshape(-1)
    if z_box is not None:
        r = r + np.asarray(z_box, float).reshape(-1)
    return float(np.max(np.abs(r))) if r.size else 0.0


def duality_gap(problem, x, y, z, z_box) -> float | None:
    """|x'Px + q'x + b'y + h'z + lb'min(z_box, 0) + ub'max(z_box, 0)| (finite h, lb, ub only); None without duals.

    A nonzero dual on a row with h = +inf (or a bound at +-inf) makes the gap inf.
    """
    c = _canon(problem)
    if x is None or not _duals_ok(c, y, z, z_box):
        return None
    x = np.asarray(x, float).reshape(-1)
    g = float(x @ (c.P @ x) + c.q @ x)
    if c.b.size:
        g += float(c.b @ np.asarray(y, float).reshape(-1))
    if c.h.size:
        zz = np.asarray(z, float).reshape(-1)
        fin = np.isfinite(c.h)
        if np.any(zz[~fin] != 0):
            return float("inf")
        g += float(c.h[fin] @ zz[fin])
    if z_box is not None:
        zb = np.asarray(z_box, float).reshape(-1)
        neg, pos = np.minimum(zb, 0.0), np.maximum(zb, 0.0)
        fl, fu = np.isfinite(c.lb), np.isfinite(c.ub)
        if np.any(neg[~fl] != 0) or np.any(pos[~fu] != 0):
            return float("inf")
        g += float(c.lb[fl] @ neg[fl] + c.ub[fu] @ pos[fu])
    return abs(g)


def shifted_geomean(values: Iterable[float], shift: float = SHIFT_S) -> float:
    """exp(mean(log(v + shift))) - shift (values >= 0)."""
    v = np.asarray(list(values), float)
    if v.size == 0:
        return float("nan")
    return float(np.exp(np.mean(np.log(v + shift))) - shift)


def failure_result(message: str, t0: float) -> QPResult:
    return QPResult(QPStatus.FAILED, None, None, None, 0.0, time.perf_counter() - t0, None, float("inf"), message)


def solve_guarded(backend, problem, initvals=None) -> QPResult:
    """backend.solve, with any exception turned into a FAILED result (the layer never raises, but a benchmark must go on)."""
    t0 = time.perf_counter()
    try:
        return backend.solve(problem, initvals)
    except Exception as exc:  # noqa: BLE001
        return failure_result(f"exception: {type(exc).__name__}: {exc}", t0)


def evaluate(problem, res: QPResult, eps: float, ref: dict | None = None, canon: Canon | None = None, agree_tol: float = AGREE_TOL) -> dict[str, Any]:
    """Metrics of one solve (see the module docstring)."""
    c = canon or _canon(problem)
    x = res.x
    found = x is not None and res.status is QPStatus.SOLVED
    pr = primal_residual(c, x) if found else float("inf")
    tol = eps * c.scale()
    dr = duality_gap_v = None
    cost = None
    if found:
        dr = dual_residual(c, x, res.y, res.z, res.z_box)
        duality_gap_v = duality_gap(c, x, res.y, res.z, res.z_box)
        cost = c.objective(x)
    success = bool(found and pr <= tol)
    row: dict[str, Any] = dict(
        status=res.status.value,
        found=bool(found),
        success=success,
        solve_ms=1e3 * res.solve_time_s,
        setup_ms=1e3 * res.setup_time_s,
        total_ms=1e3 * (res.solve_time_s + res.setup_time_s),
        iterations=res.iterations,
        primal_res=pr,
        primal_tol=tol,
        dual_res=dr,
        gap=duality_gap_v,
        cost=cost,
        message=(res.message or "")[:160].replace("\n", " "),
    )
    for name, t in QPB_TOL.items():
        row[f"qpb_{name}"] = bool(found and pr < t and dr is not None and dr < t and duality_gap_v is not None and duality_gap_v < t)
    if ref is not None and ref.get("cost") is not None:
        row["cost_ref"] = ref["cost"]
        if cost is not None:
            err = abs(cost - ref["cost"]) / max(1.0, abs(ref["cost"]))
            row["cost_rel_err"] = err
            xr = ref.get("x")
            row["x_err"] = float(np.max(np.abs(x - xr)) / max(1.0, float(np.max(np.abs(xr))))) if xr is not None and xr.size == x.size else None
            row["agrees"] = bool(success and err <= agree_tol)
        else:
            row["agrees"] = False
    return row


# --------------------------------------------------------------------------
# Problem sets
# --------------------------------------------------------------------------


def _natural_key(s: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def load_external(directory: Path) -> list[tuple[str, str, qpsolvers.Problem]]:
    """(name, family, problem) for every .npz in mpc_qpbenchmark's data folder, sorted naturally."""
    out = []
    for f in sorted(glob.glob(str(Path(directory) / "*.npz")), key=lambda p: _natural_key(Path(p).stem)):
        name = Path(f).stem
        p = qpsolvers.Problem.load(f)  # allow_pickle=False; a missing term -> None
        out.append((name, re.sub(r"\d+$", "", name), _sparsify(p)))
    return out


def _sparsify(p: qpsolvers.Problem) -> qpsolvers.Problem:
    """Dense arrays -> CSC with exact zeros dropped (what qpsolvers gives sparse solvers); empty blocks -> None."""

    def m(M):
        if M is None:
            return None
        M = sp.csc_matrix(M)
        M.eliminate_zeros()
        return M if M.shape[0] else None

    G, A = m(p.G), m(p.A)
    return qpsolvers.Problem(m(p.P), np.asarray(p.q, float), G, p.h if G is not None else None, A, p.b if A is not None else None, p.lb, p.ub)


def load_recorded(directory: Path, config: Path | None, limit: int | None = None) -> tuple[list[tuple[str, str, qpsolvers.Problem]], dict[str, Any]]:
    """Recorded ticks rebuilt with the controller's builder (sparse pattern); falls back to the file's arrays, sparsified."""
    files = sorted(glob.glob(str(Path(directory) / "*.npz")))
    if limit:
        files = files[:limit]
    info: dict[str, Any] = dict(files=len(files), rebuilt=0, fallback=0, max_rebuild_diff=0.0)
    qp = None
    if config is not None and files:
        try:
            from acmpc_solvers.nlp_reference import mpc_for_config

            qp = mpc_for_config(config)
        except Exception as exc:  # noqa: BLE001
            info["rebuild_error"] = f"{type(exc).__name__}: {exc}"
    out = []
    for f in files:
        name = Path(f).stem
        stored = qpsolvers.Problem.load(f)
        prob = None
        if qp is not None:
            try:
                from acmpc_solvers.nlp_reference import load_tick

                tick, lin, _ = load_tick(f)
                prob = qp.build(tick, lin).problem
                diff = _max_diff(prob, stored)
                info["max_rebuild_diff"] = max(info["max_rebuild_diff"], diff)
                if not diff <= 1e-9:
                    prob = None
            except Exception:  # noqa: BLE001
                prob = None
        if prob is None:
            prob = _sparsify(stored)
            info["fallback"] += 1
        else:
            info["rebuilt"] += 1
        out.append((name, Path(directory).name, prob))
    return out, info


def _max_diff(a: qpsolvers.Problem, b: qpsolvers.Problem) -> float:
    worst = 0.0
    for x, y in zip(a.unpack(), b.unpack()):
        if x is None and y is None:
            continue
        X = x.toarray() if sp.issparse(x) else np.asarray(x, float)
        Y = y.toarray() if sp.issparse(y) else np.asarray(y, float)
        if X.size == 0 and Y.size == 0:
            continue
        if X.shape != Y.shape:
            return float("inf")
        fx, fy = np.isfinite(X), np.isfinite(Y)
        if not np.array_equal(fx, fy) or not np.array_equal(X[~fx], Y[~fy]):
            return float("inf")
        if fx.any():
            worst = max(worst, float(np.max(np.abs(X[fx] - Y[fx]))))
    return worst


# --------------------------------------------------------------------------
# Running QP sets
# --------------------------------------------------------------------------


def variants(name: str) -> list[tuple[str, str]]:
    """(mode, start) pairs that are distinct for this backend."""
    base = name.split(":", 1)[-1]
    if base in ("proxqp", "piqp") and not name.startswith("qpsolvers:"):
        modes = ["sparse", "dense"]
    elif base in qpsolvers.dense_solvers and base not in qpsolvers.sparse_solvers:
        modes = ["dense"]
    elif base in qpsolvers.dense_solvers and base in qpsolvers.sparse_solvers:
        modes = ["sparse", "dense"]
    else:
        modes = ["sparse"]
    return [(m, s) for m in modes for s in ("cold", "warm")]


def references(problems, eps_ref: float = REF_EPS, log=print, time_limit_s: float | None = FAIL_TIME_S) -> tuple[list[dict], float]:
    """High-accuracy reference per problem: clarabel at eps_ref (piqp where clarabel fails); and their max disagreement."""
    refs, worst = [], 0.0
    have = set(available_backends())
    for name, _, prob in problems:
        c = Canon(prob)
        ref = dict(cost=None, x=None, by=None)
        sols = {}
        for solver in ("clarabel", "piqp"):
            if solver not in have:
                continue
            r = solve_guarded(make_backend(solver, QPSettings(eps_abs=eps_ref, warm_start=False, time_limit_s=time_limit_s)), prob)
            if r.status is QPStatus.SOLVED and r.x is not None:
                sols[solver] = (c.objective(r.x), r.x)
        if sols:
            by = "clarabel" if "clarabel" in sols else next(iter(sols))
            ref = dict(cost=sols[by][0], x=sols[by][1], by=by)
            if len(sols) == 2:
                (fa, _), (fb, _) = sols["clarabel"], sols["piqp"]
                worst = max(worst, abs(fa - fb) / max(1.0, abs(fa)))
        else:
            log(f"    no reference for {name}")
        refs.append(ref)
    return refs, worst


def run_qp_set(source: str, set_name: str, problems, refs, backends, eps: float, slow: set[str], log=print,
               time_limit_s: float | None = FAIL_TIME_S) -> list[dict[str, Any]]:
    """Every backend x variant over one problem set; one row per solve."""
    rows = []
    canons = [Canon(p) for _, _, p in problems]
    for name in backends:
        if source == "recorded" and name in slow:
            idx = [i for i in range(len(problems)) if (i // 10) % 5 == 0]  # blocks of 10 consecutive ticks out of every 50
        else:
            idx = list(range(len(problems)))
        for mode, start in variants(name):
            # the MPC's own QPs come stage by stage: piqp solves them with its multistage KKT solver,
            # as the controller does; other problems get piqp's general sparse LDL
            kkt = "sparse_multistage" if source == "recorded" else "sparse_ldlt"
            settings = QPSettings(eps_abs=eps, warm_start=(start == "warm"), dense=(mode == "dense"), time_limit_s=time_limit_s, kkt_solver=kkt)
            t_wall = time.perf_counter()
            backend = None
            prev_x = None
            n_ok = 0
            for i in idx:
                pname, family, prob = problems[i]
                t0 = time.perf_counter()
                try:
                    if start == "cold" or backend is None:
                        backend = make_backend(name, settings)
                    init = prev_x if (start == "warm" and prev_x is not None and prev_x.size == canons[i].n) else None
                    res = solve_guarded(backend, prob, init)
                except Exception as exc:  # noqa: BLE001 - e.g. make_backend raising
                    res = failure_result(f"exception: {type(exc).__name__}: {exc}", t0)
                    backend = None
                row = dict(source=source, set=set_name, family=family, problem=pname, backend=name, mode=mode, start=start)
                row.update(evaluate(prob, res, eps, refs[i], canons[i]))
                rows.append(row)
                n_ok += row["success"]
                if start == "warm":
                    prev_x = res.x if res.x is not None else None
            log(f"    {set_name:10s} {name:9s} {mode:6s} {start:4s}: {n_ok}/{len(idx)} ok, {time.perf_counter() - t_wall:6.1f} s")
    return rows


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (source, set, backend, mode, start)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["source"], r["set"], r["backend"], r["mode"], r["start"]), []).append(r)
    out = []
    for (source, set_name, backend, mode, start), g in groups.items():
        n = len(g)
        succ = [r for r in g if r["success"]]
        found = [r for r in g if r["found"]]
        tot = np.array([r["total_ms"] for r in g])
        sgm_times = [r["total_ms"] / 1e3 if r["success"] else FAIL_TIME_S for r in g]
        dual = [r["dual_res"] for r in found if r["dual_res"] is not None]
        gap = [r["gap"] for r in found if r["gap"] is not None]
        statuses: dict[str, int] = {}
        for r in g:
            if not r["success"]:
                key = r["status"] if r["status"] != "solved" else "residual>tol"
                statuses[key] = statuses.get(key, 0) + 1
        agg = dict(
            source=source, set=set_name, backend=backend, mode=mode, start=start, n=n,
            success_pct=100.0 * len(succ) / n,
            agree_pct=100.0 * sum(1 for r in g if r.get("agrees")) / n if any("agrees" in r for r in g) else None,
            qpb_default_pct=100.0 * sum(r["qpb_default"] for r in g) / n,
            qpb_mid_pct=100.0 * sum(r["qpb_mid"] for r in g) / n,
            total_ms_median=float(np.median(tot)),
            total_ms_p99=float(np.percentile(tot, 99)),
            solve_ms_median=float(np.median([r["solve_ms"] for r in g])),
            sgm_ms=1e3 * shifted_geomean(sgm_times, SHIFT_S),
            primal_res_median=float(np.median([r["primal_res"] for r in found])) if found else None,
            primal_res_max=float(np.max([r["primal_res"] for r in found])) if found else None,
            dual_res_median=float(np.median(dual)) if dual else None,
            dual_res_max=float(np.max(dual)) if dual else None,
            gap_median=float(np.median(gap)) if gap else None,
            gap_max=float(np.max(gap)) if gap else None,
            duals="yes" if found and len(dual) == len(found) else ("n/a" if not dual else f"{len(dual)}/{len(found)}"),
            cost_rel_err_max=max([r["cost_rel_err"] for r in succ if r.get("cost_rel_err") is not None], default=None),
            x_err_max=max([r["x_err"] for r in succ if r.get("x_err") is not None], default=None),
            failures=";".join(f"{k}:{v}" for k, v in sorted(statuses.items())),
        )
        out.append(agg)
    # SGM relative to the best of each set (qpbenchmark's "shm" column)
    for key in {(a["source"], a["set"]) for a in out}:
        best = min(a["sgm_ms"] for a in out if (a["source"], a["set"]) == key)
        for a in out:
            if (a["source"], a["set"]) == key:
                a["sgm_rel"] = a["sgm_ms"] / best if best > 0 else None
    return out


# --------------------------------------------------------------------------
# Closed loop and scaling
# --------------------------------------------------------------------------


def closed_loop_run(config: Path, backend: str, overrides: list[str], timeout_s: float | None = 900.0) -> dict[str, Any]:
    """One closed-loop run in a child process, killed after ``timeout_s`` (a backend that cycles must not hang the benchmark)."""
    import subprocess

    if timeout_s is None:
        return _closed_loop_inproc(config, backend, overrides)
    code = (
        "import json, sys; sys.path.insert(0, %r); from acmpc_solvers.bench import _closed_loop_inproc; "
        "print('@@ROW@@' + json.dumps(_closed_loop_inproc(%r, %r, %r), default=float))" % (str(ROOT), str(config), backend, list(overrides))
    )
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    t0 = time.perf_counter()
    try:
        cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout_s, env=env, cwd=str(ROOT))
    except subprocess.TimeoutExpired:
        return dict(backend=backend, overrides=" ".join(overrides), error=f"timeout: killed after {timeout_s:.0f} s", fell=None,
                    wall_s=time.perf_counter() - t0)
    for line in cp.stdout.splitlines():
        if line.startswith("@@ROW@@"):
            return json.loads(line[len("@@ROW@@"):])
    tail = (cp.stderr or "").strip().splitlines()[-1:] or ["no output"]
    return dict(backend=backend, overrides=" ".join(overrides), error=f"child exited {cp.returncode}: {tail[0][:200]}", fell=None,
                wall_s=time.perf_counter() - t0)


def _closed_loop_inproc(config: Path | str, backend: str, overrides: list[str]) -> dict[str, Any]:
    """One centroidal closed-loop run with a backend (as solvers/bench_tick.py); errors become a row, not a crash."""
    from acmpc.centroidal_sim import build_setup, run_centroidal
    from acmpc.config import load_scenario

    row: dict[str, Any] = dict(backend=backend, overrides=" ".join(overrides))
    t0 = time.perf_counter()
    try:
        sc = load_scenario(str(config), ["output.plots=false", "output.progress=false", f"solver.name={backend}", *overrides])
        setup = build_setup(sc)
        s = run_centroidal(setup)
    except Exception as exc:  # noqa: BLE001
        row.update(error=f"{type(exc).__name__}: {exc}", fell=None, wall_s=time.perf_counter() - t0)
        return row
    row.update(
        horizon=setup.controller.settings.horizon,
        n_vars_full=setup.controller.qp.layout.n,
        fell=bool(s["fell"]),
        mpc_ticks=s["mpc_ticks"],
        qp_failures=s["qp_failures"],
        com_err_rms_mm=1e3 * s["com_err_rms_m"],
        com_err_max_mm=1e3 * s["com_err_max_m"],
        com_height_err_final_mm=1e3 * s["com_height_err_final_m"] if s.get("com_height_err_final_m") is not None else None,
        theta_rel_err=s.get("theta_rel_err"),
        tick_ms_median=s["mpc_tick_ms"]["median"],
        tick_ms_p99=s["mpc_tick_ms"]["p99"],
        tick_ms_max=s["mpc_tick_ms"]["max"],
        solve_ms_median=s.get("solve_ms_median"),
        build_ms_median=s.get("build_ms_median"),
        real_time_factor=s.get("real_time_factor"),
        wall_s=time.perf_counter() - t0,
    )
    return row


def fit_exponent(ns, ts) -> float | None:
    """Least-squares slope of log t against log N (None with fewer than 3 points)."""
    pts = [(n, t) for n, t in zip(ns, ts) if t is not None and t > 0 and np.isfinite(t)]
    if len(pts) < 3:
        return None
    x = np.log([p[0] for p in pts])
    y = np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


# --------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------


def _fmt(v, kind="g3"):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "n/a" if v is None else ("inf" if v == float("inf") else "nan")
    if isinstance(v, bool):
        return "yes" if v else "no"
    if kind == "pct":
        return f"{v:.1f}"
    if kind == "ms":
        return f"{v:.2f}" if v < 100 else f"{v:.0f}"
    if kind == "e":
        return f"{v:.1e}"
    if kind == "x":
        return f"{v:.1f}"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    if not rows:
        return
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})


def machine_info() -> dict[str, Any]:
    from importlib import metadata

    versions = {}
    for p in ("qpsolvers", "proxsuite", "osqp", "clarabel", "piqp", "daqp", "quadprog", "highspy", "casadi", "numpy", "scipy"):
        try:
            versions[p] = metadata.version(p)
        except Exception:  # noqa: BLE001
            pass
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return dict(platform=platform.platform(), cpu=cpu, cpus=os.cpu_count(), python=sys.version.split()[0], versions=versions,
                openblas_threads=os.environ.get("OPENBLAS_NUM_THREADS"))


def loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def make_plots(out: Path, store: dict[str, Any]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401

    written = []
    sc = store.get("sources", {}).get("scaling")
    if sc and sc.get("rows"):
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
        by: dict[str, list] = {}
        for r in sc["rows"]:
            if r.get("tick_ms_median") is not None:
                by.setdefault(r["backend"], []).append(r)
        for b, rs in sorted(by.items()):
            rs = sorted(rs, key=lambda r: r["horizon"])
            ns = [r["horizon"] for r in rs]
            a = sc.get("exponents", {}).get(b, {}).get("tick")
            axes[0].loglog(ns, [r["tick_ms_median"] for r in rs], "o-", label=f"{b} (a={a:.2f})" if a is not None else b)
            axes[1].loglog(ns, [r["solve_ms_median"] for r in rs], "o-", label=b)
        for ax, title in zip(axes, ("MPC tick time (median)", "QP setup + solve (median)")):
            ax.set_xlabel("horizon N [knots]")
            ax.set_ylabel("ms")
            ax.set_title(title)
            ax.grid(True, which="both", alpha=0.3)
            ax.set_xticks(list(HORIZONS))
            ax.set_xticklabels([str(n) for n in HORIZONS])
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        axes[0].legend(fontsize=8)
        fig.suptitle("centroidal walk_payload, 4 s, warm start; t ~ N^a")
        fig.tight_layout()
        fig.savefig(out / "scaling.png", dpi=110)
        plt.close(fig)
        written.append("scaling.png")
    for source in ("recorded", "external"):
        src = store.get("sources", {}).get(source)
        if not src or not src.get("aggregate"):
            continue
        aggs = [a for a in src["aggregate"] if a["start"] == "warm" and a["mode"] in ("sparse", "dense")]
        sets = sorted({a["set"] for a in aggs})
        fig, ax = plt.subplots(figsize=(10, 4.2))
        labels = sorted({(a["backend"], a["mode"]) for a in aggs})
        width = 0.8 / max(1, len(sets))
        for si, set_name in enumerate(sets):
            vals = []
            for lab in labels:
                m = [a for a in aggs if a["set"] == set_name and (a["backend"], a["mode"]) == lab]
                vals.append(m[0]["total_ms_median"] if m else np.nan)
            ax.bar(np.arange(len(labels)) + si * width, vals, width, label=set_name)
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(labels)) + 0.4 - width / 2)
        ax.set_xticklabels([f"{b}\n{m}" for b, m in labels], fontsize=8)
        ax.set_ylabel("median setup + solve [ms] (warm)")
        ax.set_title(f"{source} QPs")
        ax.grid(True, axis="y", which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"{source}_times.png", dpi=110)
        plt.close(fig)
        written.append(f"{source}_times.png")
    nl = store.get("sources", {}).get("nlp")
    if nl and nl.get("rows"):
        rows = [r for r in nl["rows"] if r.get("nlp_success")]
        if rows:
            fig, ax = plt.subplots(figsize=(7, 4))
            for k in (1, 2, 3):
                v = np.array([r.get(f"qp{k}_gap", np.nan) for r in rows], float)
                v = np.sort(np.abs(v[np.isfinite(v)]))
                if v.size:
                    ax.semilogx(np.maximum(v, 1e-10), np.linspace(0, 1, v.size), label=f"{k} QP{'s' if k > 1 else ''} per tick")
            ax.axvline(0.01, color="k", ls="--", lw=0.8, label="1 % goal")
            ax.set_xlabel("relative cost gap to the NLP optimum (plan made exactly feasible)")
            ax.set_ylabel("fraction of ticks")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(out / "nlp_gap.png", dpi=110)
            plt.close(fig)
            written.append("nlp_gap.png")
    return written


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def render_report(store: dict[str, Any]) -> str:
    meta = store.get("meta", {})
    mi = meta.get("machine", {})
    S = store.get("sources", {})
    parts = [
        "# QP backend comparison (acmpc issue 4)",
        "",
        f"Generated by `acmpc bench` (`solvers/bench.py`). Machine: {mi.get('platform')}, {mi.get('cpu')}, "
        f"{mi.get('cpus')} CPUs, Python {mi.get('python')}, OPENBLAS_NUM_THREADS={mi.get('openblas_threads')}.",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in mi.get("versions", {}).items()) + ".",
        "",
        f"Tolerance eps = {meta.get('eps')} (QPSettings.eps_abs). Success: status SOLVED and primal residual <= eps * max(1, |h|inf, |b|inf). "
        f"Agreement: |f - f_ref| <= {AGREE_TOL:g} * max(1, |f_ref|), f_ref = clarabel at eps {REF_EPS:g} (piqp where clarabel fails). "
        f"qpb-def / qpb-mid: mpc_qpbenchmark's own test (found, primal & dual residual & gap < 1 resp. < 1e-6). "
        f"Times are the layer's setup + solve (not the MPC build); SGM = shifted geometric mean, shift {SHIFT_S * 1e3:g} ms, "
        f"failures charged {FAIL_TIME_S:g} s; rel = SGM / best SGM of the set. cold = new backend object per problem, no guess; "
        "warm = one object over the sequence, initvals = previous solution.",
        "",
    ]
    for source in ("recorded", "external"):
        src = S.get(source)
        if not src:
            continue
        parts.append(f"## {source.capitalize()} QPs")
        parts.append("")
        parts.append(f"Run {src.get('date')}; load average at start/end {src.get('load_start')} / {src.get('load_end')}; wall {src.get('wall_s', 0):.0f} s.")
        for k, v in (src.get("notes") or {}).items():
            parts.append(f"- {k}: {v}")
        parts.append("")
        header = ["set", "backend", "mode", "start", "n", "success %", "agree %", "qpb-def %", "qpb-mid %", "median ms", "p99 ms",
                  "SGM ms", "rel", "primal res med / max", "dual res med / max", "gap med / max", "max cost err", "max x err", "failures"]
        body = []
        for a in sorted(src["aggregate"], key=lambda a: (a["set"], a["backend"], a["mode"], a["start"])):
            body.append([
                a["set"], a["backend"], a["mode"], a["start"], str(a["n"]), _fmt(a["success_pct"], "pct"), _fmt(a["agree_pct"], "pct"),
                _fmt(a["qpb_default_pct"], "pct"), _fmt(a["qpb_mid_pct"], "pct"), _fmt(a["total_ms_median"], "ms"), _fmt(a["total_ms_p99"], "ms"),
                _fmt(a["sgm_ms"], "ms"), _fmt(a.get("sgm_rel"), "x"),
                f"{_fmt(a['primal_res_median'], 'e')} / {_fmt(a['primal_res_max'], 'e')}",
                f"{_fmt(a['dual_res_median'], 'e')} / {_fmt(a['dual_res_max'], 'e')}" if a["duals"] != "n/a" else "n/a",
                f"{_fmt(a['gap_median'], 'e')} / {_fmt(a['gap_max'], 'e')}" if a["duals"] != "n/a" else "n/a",
                _fmt(a.get("cost_rel_err_max"), "e"), _fmt(a.get("x_err_max"), "e"),
                a["failures"] or "-",
            ])
        parts.append(_table(header, body))
        parts.append("")
        if source == "external" and src.get("families"):
            parts.append("Per family (cold, sparse where available): successes / problems, and agreement with the reference.")
            parts.append("")
            fams = sorted({f for v in src["families"].values() for f in v})
            header = ["backend"] + [f"{f} ok" for f in fams] + [f"{f} agree" for f in fams] + ["failed problems (why)"]
            body = []
            for b, fv in sorted(src["families"].items()):
                body.append([b] + [f"{fv[f]['ok']}/{fv[f]['n']}" for f in fams] + [f"{fv[f]['agree']}/{fv[f]['n']}" for f in fams]
                            + [src.get("failed_detail", {}).get(b, "-")])
            parts.append(_table(header, body))
            parts.append("")
        if src.get("findings"):
            for line in src["findings"]:
                parts.append(f"- {line}")
            parts.append("")
    cl = S.get("closed-loop")
    if cl:
        parts.append("## Closed loop (centroidal walk_payload, 15 kg unknown payload, warm start)")
        parts.append("")
        parts.append(f"Run {cl.get('date')}; load average at start/end {cl.get('load_start')} / {cl.get('load_end')}.")
        parts.append("")
        header = ["backend", "fell", "QP failures", "CoM err RMS mm", "CoM err max mm", "final height err mm", "tick median ms", "tick p99 ms",
                  "solve median ms", "build median ms", "x fastest"]
        body = []
        for r in cl["rows"]:
            body.append([r["backend"], _fmt(r.get("fell")), f"{r.get('qp_failures')}/{r.get('mpc_ticks')}" if "mpc_ticks" in r else r.get("error", "?"),
                         _fmt(r.get("com_err_rms_mm")), _fmt(r.get("com_err_max_mm")), _fmt(r.get("com_height_err_final_mm"), "e"),
                         _fmt(r.get("tick_ms_median"), "ms"), _fmt(r.get("tick_ms_p99"), "ms"), _fmt(r.get("solve_ms_median"), "ms"),
                         _fmt(r.get("build_ms_median"), "ms"), _fmt(r.get("ratio_to_fastest"), "x")])
        parts.append(_table(header, body))
        parts.append("")
    scl = S.get("scaling")
    if scl:
        parts.append("## Scaling with the horizon (centroidal walk_payload, 4 s, warm start)")
        parts.append("")
        parts.append(f"Run {scl.get('date')}; load average at start/end {scl.get('load_start')} / {scl.get('load_end')}. "
                     f"Median MPC tick [ms] (QP setup + solve in brackets); a = slope of log(tick) on log(N) over the horizons run "
                     f"(a_solve: same for setup + solve). Not run: a shorter horizon's median tick was above {scl.get('budget_ms')} ms. "
                     "![scaling](scaling.png)")
        parts.append("")
        hs = scl.get("horizons", list(HORIZONS))
        header = ["backend"] + [f"N={n}" for n in hs] + ["a (tick)", "a (solve)", "falls / failures"]
        body = []
        by: dict[str, dict[int, dict]] = {}
        for r in scl["rows"]:
            by.setdefault(r["backend"], {})[r.get("horizon_req")] = r
        for b in sorted(by):
            cells = []
            notes = []
            for n in hs:
                r = by[b].get(n)
                if r is None or r.get("skipped"):
                    cells.append("not run")
                elif r.get("tick_ms_median") is None:
                    cells.append("error")
                else:
                    cells.append(f"{r['tick_ms_median']:.1f} ({r['solve_ms_median']:.1f})")
                    if r.get("fell") or r.get("qp_failures"):
                        notes.append(f"N={n}: {'fell, ' if r.get('fell') else ''}{r.get('qp_failures')} fail")
            ex = scl.get("exponents", {}).get(b, {})
            body.append([b] + cells + [_fmt(ex.get("tick")), _fmt(ex.get("solve")), "; ".join(notes) or "-"])
        parts.append(_table(header, body))
        parts.append("")
    nl = S.get("nlp")
    if nl:
        parts.append("## Nonlinear reference (CasADi + IPOPT) vs one QP per tick")
        parts.append("")
        s = nl.get("summary", {})
        if nl.get("rows"):
            from acmpc_solvers.nlp_reference import summarize

            s = summarize(nl["rows"])
        parts.append(f"Run {nl.get('date')}; load average at start/end {nl.get('load_start')} / {nl.get('load_end')}. QP backend: "
                     f"**{nl.get('backend')}** (warm, over every recorded tick in order), IPOPT on every {nl.get('stride')}-th tick "
                     f"({s.get('compared')} ticks compared, {s.get('nlp_failures')} IPOPT failures), IPOPT initialised at the tick's "
                     "linearisation point. Cost = the MPC cost with its constant (>= 0); gap = (J(QP plan made exactly feasible) - J_NLP) / J_NLP; "
                     "raw = the QP solution as returned (it violates the exact h_w dynamics by 'viol'). Plan difference vs the NLP optimum.")
        parts.append("")
        header = ["QPs per tick", "time ms (median)", "gap median", "gap p90", "gap max", "ticks with gap <= 1 %", "raw gap median", "viol raw max", "max |f diff| N (median / max)",
                  "max CoM diff m (median / max)"]
        body = []
        for k in (1, 2, 3):
            if s.get(f"qp{k}_gap_median") is None:
                continue
            body.append([str(k), _fmt(s.get(f"qp{k}_cum_ms_median"), "ms"), f"{100 * s[f'qp{k}_gap_median']:.3f} %", f"{100 * s[f'qp{k}_gap_p90']:.3f} %",
                         f"{100 * s[f'qp{k}_gap_max']:.3f} %", f"{100 * s[f'qp{k}_within_1pct']:.0f} %", f"{100 * s[f'qp{k}_gap_raw_median']:.3f} %", _fmt(s.get(f"qp{k}_violation_raw_max"), "e"),
                         f"{_fmt(s.get(f'qp{k}_df_max_N_median'))} / {_fmt(s.get(f'qp{k}_df_max_N_max'))}",
                         f"{_fmt(s.get(f'qp{k}_dcom_max_m_median'), 'e')} / {_fmt(s.get(f'qp{k}_dcom_max_m_max'), 'e')}"])
        body.append(["IPOPT (NLP)", _fmt(s.get("nlp_solve_ms_median"), "ms"), "0 (reference)", "", "", "", "", _fmt(s.get("nlp_violation_max"), "e"), "", ""])
        parts.append(_table(header, body))
        parts.append("")
        ratio = nl.get("ratios", {})
        parts.append(f"- Time ratio IPOPT / QP (build + setup + solve, same ticks, same run): median of per-tick ratios "
                     f"{_fmt(s.get('time_ratio_total_median'), 'x')}x, ratio of medians {_fmt(s.get('ratio_of_medians_total'), 'x')}x "
                     f"(IPOPT median {_fmt(s.get('nlp_solve_ms_median'), 'ms')} ms, p90 {_fmt(s.get('nlp_solve_ms_p90'), 'ms')} ms, "
                     f"{_fmt(s.get('nlp_iter_median'))} iterations; CasADi graph + nlpsol construction {_fmt(s.get('nlp_build_ms_median'), 'ms')} ms per tick, not counted).")
        if ratio.get("closed_loop_tick_ms") is not None:
            parts.append(f"- Closed loop: fastest warm backend's median tick ({ratio.get('closed_loop_backend')}, whole tick incl. build) "
                         f"{_fmt(ratio['closed_loop_tick_ms'], 'ms')} ms vs IPOPT median solve {_fmt(s.get('nlp_solve_ms_median'), 'ms')} ms: "
                         f"{_fmt(ratio.get('closed_loop_ratio'), 'x')}x.")
        parts.append(f"- Goals: QP >= 20x faster than IPOPT: **{'met' if (s.get('time_ratio_total_median') or 0) >= 20 else 'not met'}** "
                     f"({_fmt(s.get('time_ratio_total_median'), 'x')}x); cost gap <= 1 % with one QP per tick: median "
                     f"{100 * (s.get('qp1_gap_median') or float('nan')):.2f} % (**{'met' if (s.get('qp1_gap_median') or 1) <= 0.01 else 'not met'}** for the median), "
                     f"but only {100 * (s.get('qp1_within_1pct') or 0):.0f} % of the ticks are within 1 % (p90 {100 * (s.get('qp1_gap_p90') or float('nan')):.1f} %, "
                     f"max {100 * (s.get('qp1_gap_max') or float('nan')):.1f} %); with 3 QPs per tick "
                     f"{100 * (s.get('qp3_within_1pct') or 0):.0f} % of the ticks are within 1 % (max {100 * (s.get('qp3_gap_max') or float('nan')):.2f} %).")
        for line in nl.get("findings", []):
            parts.append(f"- {line}")
        worst = sorted([r for r in nl.get("rows", []) if r.get("qp1_gap") is not None], key=lambda r: -r["qp1_gap"])[:4]
        if worst:
            parts.append("- Largest one-QP gaps: " + "; ".join(
                f"{r['set']} tick {r['tick']} (t = {r['t']:.1f} s, J_NLP = {r['nlp_cost']:.0f}, gap {100 * r['qp1_gap']:.1f} %, "
                f"after 2 QPs {100 * r.get('qp2_gap', float('nan')):.1f} %, after 3 {100 * r.get('qp3_gap', float('nan')):.2f} %)" for r in worst)
                + ". The raw QP cost is below the optimum there (it ignores part of the exact h_w dynamics); re-integrating h_w exactly "
                "raises the w_eta |h_w|^2 term, which dominates when the rest of the cost is small.")
        parts.append("")
        if Path(store.get("out", "."), "nlp_gap.png").exists():
            parts.append("![gap](nlp_gap.png)")
            parts.append("")
    rec = store.get("recommendation")
    if rec:
        parts.append("## Recommended default backend")
        parts.append("")
        parts.append(rec)
        parts.append("")
    return "\n".join(parts) + "\n"


def recommend(store: dict[str, Any]) -> str | None:
    """The backend with 100 % success on every recorded set and in closed loop, fastest closed-loop tick."""
    S = store.get("sources", {})
    rec = S.get("recorded")
    cl = S.get("closed-loop")
    if not rec and not cl:
        return None
    cands: dict[str, dict] = {}
    if rec:
        for a in rec["aggregate"]:
            if a["start"] != "warm":
                continue
            c = cands.setdefault(a["backend"], dict(ok=True, median=[], modes={}))
            c["modes"].setdefault(a["mode"], []).append(a)
    text = []
    good = []
    for b, c in cands.items():
        best_mode = None
        for mode, aggs in c["modes"].items():
            if all(a["success_pct"] == 100.0 and (a["agree_pct"] is None or a["agree_pct"] == 100.0) for a in aggs):
                med = max(a["total_ms_median"] for a in aggs)
                if best_mode is None or med < best_mode[1]:
                    best_mode = (mode, med)
        if best_mode:
            good.append((b, best_mode[0], best_mode[1]))
    cl_rows = {r["backend"]: r for r in (cl or {}).get("rows", [])}
    ranked = []
    for b, mode, med in good:
        r = cl_rows.get(b)
        if r is not None and (r.get("fell") or r.get("qp_failures")):
            continue
        ranked.append((r["tick_ms_median"] if r and r.get("tick_ms_median") else med, b, mode, med))
    ranked.sort()
    if not ranked:
        return "No backend solved every recorded QP and ran the closed loop without a failure."
    _, b, mode, med = ranked[0]
    text.append(f"**{b}** ({mode}, warm): 100 % success and agreement on every recorded QP set "
                f"(median setup + solve {med:.2f} ms on the slower set)")
    if b in cl_rows:
        r = cl_rows[b]
        text[-1] += f", no failure and the fastest closed-loop tick ({r['tick_ms_median']:.2f} ms median, p99 {r['tick_ms_p99']:.2f} ms)."
    if len(ranked) > 1:
        text.append("Next: " + ", ".join(f"{x[1]} ({x[2]}, {x[0]:.2f} ms)" for x in ranked[1:4]) + ".")
    return " ".join(text)


# --------------------------------------------------------------------------
# Sources
# --------------------------------------------------------------------------


def _source_header(name: str) -> dict[str, Any]:
    return dict(date=datetime.datetime.now().isoformat(timespec="seconds"), load_start=loadavg())


def run_recorded(args, backends, log) -> tuple[dict, list]:
    t0 = time.perf_counter()
    src = _source_header("recorded")
    all_rows, notes = [], {}
    for spec in args.recorded:
        directory, _, config = spec.partition("=")
        directory = Path(directory)
        problems, info = load_recorded(directory, Path(config) if config else None, args.limit)
        if not problems:
            log(f"  {directory}: no recorded QPs (make them with `acmpc run CONFIG --record-qps {directory}`)")
            continue
        notes[str(directory)] = (f"{info['files']} QPs, {info['rebuilt']} rebuilt with MpcQP.build (max |diff| vs the file {info['max_rebuild_diff']:.1e}), "
                                 f"{info['fallback']} from the file's arrays")
        log(f"  {directory}: {len(problems)} QPs; reference (clarabel eps {REF_EPS:g})")
        refs, worst = references(problems, log=log)
        notes[str(directory)] += f"; reference clarabel vs piqp at {REF_EPS:g}: max relative cost difference {worst:.1e}"
        all_rows += run_qp_set("recorded", directory.name, problems, refs, backends, args.eps, set(args.slow), log, args.time_limit)
    slow_used = [b for b in backends if b in args.slow]
    if slow_used:
        notes["subsampled"] = (f"{', '.join(slow_used)}: blocks of 10 consecutive ticks out of every 50 (20 %), to keep the run short; "
                               "warm starts run inside the blocks")
    src.update(aggregate=aggregate(all_rows), notes=notes, load_end=loadavg(), wall_s=time.perf_counter() - t0)
    return src, all_rows


def diagnose(problem: qpsolvers.Problem) -> list[str]:
    """Degeneracies that explain failures: empty rows of G with h < 0, a singular Hessian."""
    out = []
    c = Canon(problem)
    if c.G is not None:
        G = sp.csr_matrix(c.G)
        empty = np.diff(G.indptr) == 0
        if sp.issparse(c.G):
            empty |= np.asarray(abs(G).sum(axis=1)).reshape(-1) == 0
        neg = empty & (c.h < 0)
        if neg.any():
            out.append(f"G has {int(empty.sum())} all-zero rows, {int(neg.sum())} with h < 0 (h = {', '.join(f'{v:.1e}' for v in c.h[neg][:3])}): "
                       "0 <= h is infeasible by that much")
    if c.n <= 1000:
        P = c.P.toarray() if sp.issparse(c.P) else np.asarray(c.P)
        ev = float(np.linalg.eigvalsh(0.5 * (P + P.T)).min())
        if ev <= 1e-10 * max(1.0, float(np.abs(P).max())):
            out.append(f"P only semi-definite (min eigenvalue {ev:.1e}, {int(np.sum(np.diag(P) == 0))} zero diagonal entries)")
    return out


def clip_empty_rows(problem: qpsolvers.Problem) -> qpsolvers.Problem:
    """The same problem with h raised to 0 on all-zero rows of G (the rounding residue some test problems carry)."""
    c = Canon(problem)
    if c.G is None:
        return problem
    G = sp.csr_matrix(c.G)
    empty = (np.diff(G.indptr) == 0) | (np.asarray(abs(G).sum(axis=1)).reshape(-1) == 0)
    h = c.h.copy()
    h[empty] = np.maximum(h[empty], 0.0)
    return qpsolvers.Problem(problem.P, problem.q, problem.G, h, problem.A, problem.b, problem.lb, problem.ub)


def run_external(args, backends, log) -> tuple[dict, list]:
    t0 = time.perf_counter()
    src = _source_header("external")
    problems = load_external(Path(args.external_dir))
    if args.limit:
        problems = problems[: args.limit]
    if not problems:
        log(f"  no external problems in {args.external_dir}")
        return {}, []
    log(f"  {len(problems)} external problems; reference (clarabel eps {REF_EPS:g})")
    refs, worst = references(problems, log=log)
    rows = run_qp_set("external", "mpc_qpbenchmark", problems, refs, backends, args.eps, set(), log, args.time_limit)
    fams: dict[str, dict[str, dict[str, int]]] = {}
    failed: dict[str, list[str]] = {}
    for b in backends:
        vs = variants(b)
        mode = "sparse" if ("sparse", "cold") in vs else vs[0][0]
        for r in rows:
            if r["backend"] != b or r["mode"] != mode or r["start"] != "cold":
                continue
            f = fams.setdefault(b, {}).setdefault(r["family"], dict(n=0, ok=0, agree=0))
            f["n"] += 1
            f["ok"] += r["success"]
            f["agree"] += bool(r.get("agrees"))
            if not r["success"] or not r.get("agrees"):
                why = r["status"] if not r["success"] else f"cost err {r.get('cost_rel_err', float('nan')):.1e}"
                if r["status"] == "solved" and not r["success"]:
                    why = f"primal res {r['primal_res']:.1e} > {r['primal_tol']:.1e}"
                msg = r["message"].split(";")[0][:70]
                failed.setdefault(b, []).append(f"{r['problem']} ({why}: {msg})")
    # why: the data's degeneracies, and whether the failing backends solve the problem once they are removed
    by_name = {n: p for n, _, p in problems}
    failing = sorted({r["problem"] for r in rows if not r["success"]}, key=_natural_key)
    diag: dict[str, str] = {}
    for pname in failing:
        d = diagnose(by_name[pname])
        if any("all-zero rows" in x for x in d):
            fixed = []
            for b in sorted({r["backend"] for r in rows if r["problem"] == pname and not r["success"]}):
                rr = solve_guarded(make_backend(b, QPSettings(eps_abs=args.eps, warm_start=False, time_limit_s=args.time_limit)), clip_empty_rows(by_name[pname]))
                fixed.append(f"{b} {'solves' if rr.ok else 'still fails'}")
            d.append("with h clipped to 0 on those rows: " + ", ".join(fixed))
        diag[pname] = "; ".join(d) or "no degeneracy found"
    findings = [f"{p}: {v}" for p, v in diag.items()]
    src.update(
        aggregate=aggregate(rows),
        families=fams,
        failed_detail={b: "; ".join(v[:6]) + (f"; ... {len(v) - 6} more" if len(v) > 6 else "") for b, v in failed.items()},
        findings=findings,
        notes={"reference": f"clarabel at {REF_EPS:g}; clarabel vs piqp max relative cost difference {worst:.1e}",
               "warm": "warm = one backend object along each family in index order (LIPMWALK0..29, WHLIPBAL0..29, QUADCMPC3..4)",
               "published": "mpc_qpbenchmark (default settings, cold, 64 problems): 100 % for qpalm, osqp, daqp, clarabel, scs, proxqp, piqp; "
                            "quadprog 93.8 %; qpalm and scs are not installed here"},
        load_end=loadavg(),
        wall_s=time.perf_counter() - t0,
    )
    return src, rows


def run_closed_loop(args, backends, log) -> tuple[dict, list]:
    src = _source_header("closed-loop")
    rows = []
    for b in backends:
        r = closed_loop_run(Path(args.config), b, list(args.set), args.run_timeout)
        rows.append(r)
        log(f"  {b:9s} tick median {r.get('tick_ms_median', float('nan')):7.2f} ms  p99 {r.get('tick_ms_p99', float('nan')):7.2f}  "
            f"failures {r.get('qp_failures')}  fell {r.get('fell')}  {r.get('error', '')}")
    ok = [r for r in rows if r.get("tick_ms_median") is not None and not r.get("fell") and not r.get("qp_failures")]
    best = min(ok, key=lambda r: r["tick_ms_median"]) if ok else None
    for r in rows:
        r["ratio_to_fastest"] = r["tick_ms_median"] / best["tick_ms_median"] if best and r.get("tick_ms_median") else None
    src.update(rows=rows, fastest=best["backend"] if best else None, load_end=loadavg())
    return src, rows


def run_scaling(args, backends, log) -> tuple[dict, list]:
    src = _source_header("scaling")
    rows = []
    exps: dict[str, dict[str, float | None]] = {}
    for b in backends:
        too_slow = False
        brow = []
        for n in args.horizons:
            if too_slow:
                r = dict(backend=b, horizon_req=n, skipped=True)
            else:
                r = closed_loop_run(Path(args.config), b, [f"mpc.horizon={n}", f"duration_s={args.scaling_duration}", *args.set], args.run_timeout)
                r["horizon_req"] = n
                if r.get("tick_ms_median") is None or r["tick_ms_median"] > args.scaling_budget_ms:
                    too_slow = True
                log(f"  {b:9s} N={n:3d}: tick median {r.get('tick_ms_median', float('nan')):8.2f} ms (solve {r.get('solve_ms_median', float('nan')):8.2f})"
                    f"  failures {r.get('qp_failures')}  fell {r.get('fell')}  wall {r.get('wall_s', 0):.0f} s {r.get('error', '')}")
            rows.append(r)
            brow.append(r)
        run = [r for r in brow if r.get("tick_ms_median") is not None]
        exps[b] = dict(
            tick=fit_exponent([r["horizon_req"] for r in run], [r["tick_ms_median"] for r in run]),
            solve=fit_exponent([r["horizon_req"] for r in run], [r["solve_ms_median"] for r in run]),
            tick_n_ge_10=fit_exponent([r["horizon_req"] for r in run if r["horizon_req"] >= 10], [r["tick_ms_median"] for r in run if r["horizon_req"] >= 10]),
        )
    src.update(rows=rows, exponents=exps, horizons=list(args.horizons), budget_ms=args.scaling_budget_ms, load_end=loadavg())
    return src, rows


def fastest_warm_backend(store: dict[str, Any], backends: list[str]) -> str:
    """Fastest warm backend with 100 % success on the recorded sets (median setup + solve on the slower set), else piqp."""
    rec = store.get("sources", {}).get("recorded")
    best = None
    if rec:
        per: dict[tuple[str, str], list] = {}
        for a in rec["aggregate"]:
            if a["start"] == "warm" and a["backend"] in backends:
                per.setdefault((a["backend"], a["mode"]), []).append(a)
        for (b, mode), aggs in per.items():
            if all(a["success_pct"] == 100.0 for a in aggs):
                med = max(a["total_ms_median"] for a in aggs)
                if best is None or med < best[0]:
                    best = (med, b)
    if best:
        return best[1]
    return "piqp" if "piqp" in backends else backends[0]


def run_nlp(args, backends, store, log) -> tuple[dict, list]:
    from acmpc_solvers import nlp_reference as nr

    src = _source_header("nlp")
    if not nr.casadi_available():
        log("  casadi is not installed (pip install 'casadi>=3.6'): nlp source skipped")
        return {}, []
    backend = args.nlp_backend or fastest_warm_backend(store, backends)
    sets = {}
    for spec in args.recorded:
        directory, _, config = spec.partition("=")
        if config:
            sets[Path(directory).name] = (Path(directory), Path(config))
    log(f"  backend {backend}, IPOPT every {args.nlp_stride}-th tick")
    rows = nr.compare_recorded(sets=sets, stride=args.nlp_stride, backend=backend, eps=args.eps, max_ticks=args.limit, progress=False)
    summ = nr.summarize(rows)
    ratios = {}
    cl = store.get("sources", {}).get("closed-loop")
    if cl and cl.get("fastest") and summ.get("nlp_solve_ms_median"):
        r = next(r for r in cl["rows"] if r["backend"] == cl["fastest"])
        ratios = dict(closed_loop_backend=cl["fastest"], closed_loop_tick_ms=r["tick_ms_median"],
                      closed_loop_ratio=summ["nlp_solve_ms_median"] / r["tick_ms_median"])
    per_set = {}
    for set_name in sets:
        per_set[set_name] = nr.summarize([r for r in rows if r["set"] == set_name])
    src.update(rows=rows, summary=summ, per_set=per_set, ratios=ratios, backend=backend, stride=args.nlp_stride, load_end=loadavg())
    log(f"  IPOPT median {summ.get('nlp_solve_ms_median')} ms, QP median {summ.get('qp_total_ms_median')} ms, gap1 median {summ.get('qp1_gap_median')}")
    return src, rows


# --------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="acmpc bench", description="QP backend comparison: recorded MPC QPs, mpc_qpbenchmark, closed loop, scaling, NLP reference")
    ap.add_argument("--sources", default=",".join(ALL_SOURCES), help=f"comma-separated subset of {','.join(ALL_SOURCES)}")
    ap.add_argument("--solvers", default=None, help="comma-separated backends (default: every installed one)")
    ap.add_argument("--eps", type=float, default=1e-6, help="tolerance, QPSettings.eps_abs")
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--time-limit", type=float, default=FAIL_TIME_S,
                    help="QPSettings.time_limit_s for the QP sources (osqp, clarabel, daqp, highs honour it; qpbenchmark uses 10 s)")
    ap.add_argument("--recorded", action="append", default=None, metavar="DIR=CONFIG",
                    help="recorded QP directory and the config that recorded it (repeatable; default: out/qps/centroidal and out/qps/pybullet)")
    ap.add_argument("--external-dir", default=str(DEFAULT_EXTERNAL))
    ap.add_argument("--slow", default=",".join(SLOW_DEFAULT), help="backends run on a 20 %% subsample of the recorded QPs")
    ap.add_argument("--limit", type=int, default=None, help="at most this many problems per set (quick runs)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "walk_payload.toml"), help="closed-loop and scaling scenario")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra overrides for closed-loop and scaling")
    ap.add_argument("--horizons", default=",".join(map(str, HORIZONS)))
    ap.add_argument("--run-timeout", type=float, default=900.0, help="closed-loop and scaling runs: kill a run after this many seconds")
    ap.add_argument("--scaling-duration", type=float, default=4.0)
    ap.add_argument("--scaling-budget-ms", type=float, default=250.0)
    ap.add_argument("--nlp-stride", type=int, default=7)  # coprime with the 5 MPC ticks per knot: every phase of the knot cycle
    ap.add_argument("--nlp-backend", default=None, help="QP backend for the nlp source (default: fastest warm on the recorded QPs)")
    return ap


def _flag_errors(args: argparse.Namespace) -> list[str]:
    """What is wrong with the numeric flags, each naming its flag (empty: nothing)."""
    out = []
    if not (math.isfinite(args.eps) and args.eps > 0):
        out.append(f"--eps: must be a number > 0, got {args.eps}")
    if not args.horizons or any(n < 1 for n in args.horizons):
        out.append("--horizons: expected comma-separated integers >= 1 (knots)")
    for flag, v in (("--time-limit", args.time_limit), ("--run-timeout", args.run_timeout),
                    ("--scaling-duration", args.scaling_duration), ("--scaling-budget-ms", args.scaling_budget_ms)):
        if not (math.isfinite(v) and v > 0):
            out.append(f"{flag}: must be a number > 0, got {v}")
    for flag, v in (("--limit", args.limit), ("--nlp-stride", args.nlp_stride)):
        if v is not None and v < 1:
            out.append(f"{flag}: must be an integer >= 1, got {v}")
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    sources = [s.strip() for s in args.sources.split(",") if s.strip()]
    bad = [s for s in sources if s not in ALL_SOURCES]
    if bad:
        print(f"acmpc bench: error: unknown source(s) {', '.join(bad)}; allowed: {', '.join(ALL_SOURCES)}", file=sys.stderr)
        return 2
    installed = available_backends()
    if args.solvers:
        backends = [b.strip() for b in args.solvers.split(",") if b.strip()]
        missing = [b for b in backends if b.split(":", 1)[-1] not in installed]
        if missing:
            print(f"acmpc bench: error: backend(s) {', '.join(missing)} not installed; available: {', '.join(installed)}", file=sys.stderr)
            return 2
    else:
        backends = installed
    if args.recorded is None:
        from acmpc_solvers.nlp_reference import DEFAULT_RECORDED

        args.recorded = [f"{d}={c}" for d, c in DEFAULT_RECORDED.values()]
    args.slow = [s.strip() for s in args.slow.split(",") if s.strip()]
    try:
        args.horizons = [int(h) for h in args.horizons.split(",") if h.strip()]
    except ValueError:
        args.horizons = []
    problems = _flag_errors(args)
    if problems:
        print(f"acmpc bench: error: {problems[0]}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"acmpc bench: error: --out: cannot make the directory {str(out)!r} ({exc.strerror or exc})", file=sys.stderr)
        return 2
    store_path = out / "summary.json"
    store: dict[str, Any] = {}
    if store_path.exists():
        try:
            store = json.loads(store_path.read_text())
        except (OSError, json.JSONDecodeError):
            store = {}
    store.setdefault("sources", {})
    store["meta"] = dict(machine=machine_info(), eps=args.eps, backends=backends, date=datetime.datetime.now().isoformat(timespec="seconds"))
    store["out"] = str(out)

    def log(msg: str) -> None:
        print(msg, flush=True)

    runners = {
        "recorded": lambda: run_recorded(args, backends, log),
        "external": lambda: run_external(args, backends, log),
        "closed-loop": lambda: run_closed_loop(args, backends, log),
        "scaling": lambda: run_scaling(args, backends, log),
        "nlp": lambda: run_nlp(args, backends, store, log),
    }
    csv_names = {"recorded": "problems_recorded.csv", "external": "problems_external.csv", "closed-loop": "closed_loop.csv",
                 "scaling": "scaling.csv", "nlp": "nlp.csv"}
    status = 0
    for source in ALL_SOURCES:  # a fixed order: nlp uses the recorded and closed-loop results
        if source not in sources:
            continue
        log(f"[{source}] load average {loadavg()}")
        try:
            src, rows = runners[source]()
        except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: the finished sources are already in summary.json
            done = [s for s in ALL_SOURCES if s in sources and s in store["sources"] and s != source]
            print(f"acmpc bench: stopped in [{source}]; the finished sources ({', '.join(done) or 'none'}) are in {store_path}",
                  file=sys.stderr)
            return interrupt_status(exc)
        except Exception:  # noqa: BLE001 - one broken source must not lose the others
            traceback.print_exc()
            status = 1
            continue
        if src:
            src["eps"] = args.eps
            store["sources"][source] = src
            write_csv(out / csv_names[source], rows)
        store_path.write_text(json.dumps(store, indent=1, default=_json_default) + "\n")
    agg_rows = []
    for source in ("recorded", "external"):
        agg_rows += store["sources"].get(source, {}).get("aggregate", [])
    for r in store["sources"].get("closed-loop", {}).get("rows", []):
        agg_rows.append(dict(source="closed-loop", set=Path(args.config).stem, backend=r["backend"], mode="sparse", start="warm", **{k: v for k, v in r.items() if k != "backend"}))
    for r in store["sources"].get("scaling", {}).get("rows", []):
        agg_rows.append(dict(source="scaling", set=f"N={r.get('horizon_req')}", backend=r["backend"], mode="sparse", start="warm", **{k: v for k, v in r.items() if k != "backend"}))
    nls = store["sources"].get("nlp", {}).get("summary")
    if nls:
        agg_rows.append(dict(source="nlp", set="recorded", backend=store["sources"]["nlp"].get("backend"), mode="sparse", start="warm", **nls))
    write_csv(out / "results.csv", agg_rows)
    store["recommendation"] = recommend(store)
    try:
        make_plots(out, store)
    except Exception:  # noqa: BLE001
        traceback.print_exc()
    store_path.write_text(json.dumps(store, indent=1, default=_json_default) + "\n")
    (out / "report.md").write_text(render_report(store))
    log(f"written {out}/report.md, results.csv, summary.json")
    return status


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


if __name__ == "__main__":
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    stop_on_sigterm()
    sys.exit(main())
