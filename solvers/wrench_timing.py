"""Timing experiments: how fast would the MPC's QP solve with a 6-D wrench per sole instead of 4 corner
forces (``--mode wrench``), or with its later forces held over pairs of knots (``--mode blocking``)?

Not controller options.  Each recorded tick's reduced QP (`acmpc.mpc.MpcQP.build`) is restricted to the
corner forces of the least-norm distribution of a sole wrench w = (F, tau about the sole's centre):
f = T w, T = A^+ with A = [I ... I; [r_1]x ... [r_4]x] (6 x 12).  Each sole and knot then has 6 variables
instead of 12; the corner pyramids become rows on w (through T) and the corners' f_z >= f_min bounds rows
too.  The restricted QP is feasible for the original one (its corner forces are T w) but more
conservative than a contact-wrench cone (the least-norm distribution keeps f_z >= 0 only for a centre of
pressure inside the sole's inscribed diamond), so it is a timing proxy for a wrench formulation, not that
formulation.  ``--mode blocking`` ties the forces of knots 4-5, 6-7, 8-9 (where a pair has the same active
corners): move blocking, which changes the plan's freedom (and so the results) too.  Both QPs go to piqp (sparse, multistage KKT, stage order kept), fresh set-up, best of 3 solves.

    python -m acmpc_solvers.wrench_timing [--mode wrench|blocking] [--dir out/qps/centroidal] [--stride 2]

Record the QPs first: ``acmpc run configs/walk_payload.toml --record-qps out/qps/centroidal --no-plots``.
"""

from __future__ import annotations

import argparse
import glob
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import qpsolvers  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from acmpc.mpc import Linearization, MpcQP, ReducedQP, TickInput, skew  # noqa: E402


def wrench_restriction(qp: MpcQP, tick: TickInput, lin: Linearization) -> tuple[ReducedQP, qpsolvers.Problem, sp.csc_matrix]:
    """(the tick's reduced QP, its restriction to sole wrenches, M): the reduced QP's variables are M z_w.

    Every (knot, surface) whose points are all active gets 6 wrench columns in place of its 3 x points force
    columns (at the same place in the stage order); other columns are kept as they are."""
    L = qp.layout
    red = qp.build(tick, lin)
    pr = red.problem
    n = pr.q.size
    col_of = {int(c): i for i, c in enumerate(red.cols)}
    blocks: dict[int, tuple[list[int], np.ndarray]] = {}  # first column -> (columns, T (3 g, 6))
    for k in range(L.N):
        for g in qp.groups:
            cols = [col_of.get(int(L.f(k, j, a))) for j in g for a in range(3)]
            if len(g) > 1 and all(c is not None for c in cols):
                pts = np.asarray(tick.contacts.points[k, list(g)], float)
                A = np.hstack([np.vstack([np.eye(3), skew(r)]) for r in pts - pts.mean(axis=0)])
                blocks[cols[0]] = (cols, np.linalg.pinv(A))
    in_block = {c for cols, _ in blocks.values() for c in cols}
    rows, cols_m, vals = [], [], []
    kept = []  # (reduced column, new column) of the columns kept as they are
    new = 0
    for c in range(n):
        if c in blocks:
            bc, T = blocks[c]
            for i, cc in enumerate(bc):
                rows += [cc] * 6
                cols_m += list(range(new, new + 6))
                vals += list(T[i])
            new += 6
        elif c not in in_block:
            rows.append(c)
            cols_m.append(new)
            vals.append(1.0)
            kept.append((c, new))
            new += 1
    M = sp.csc_matrix((vals, (rows, cols_m)), shape=(n, new))
    fz = sorted(bc[3 * j + 2] for bc, _ in blocks.values() for j in range(len(bc) // 3))
    S = sp.csc_matrix((np.ones(len(fz)), (np.arange(len(fz)), fz)), shape=(len(fz), n))
    lb = np.full(new, -np.inf)
    ub = np.full(new, np.inf)
    for c, j in kept:
        lb[j], ub[j] = pr.lb[c], pr.ub[c]
    restricted = qpsolvers.Problem(
        (M.T @ pr.P @ M).tocsc(), M.T @ pr.q,
        sp.vstack([pr.G @ M, -(S @ M)]).tocsc(), np.concatenate([pr.h, -pr.lb[fz]]),
        (pr.A @ M).tocsc(), pr.b, lb, ub,
    )
    return red, restricted, M


def blocking_restriction(qp: MpcQP, tick: TickInput, lin: Linearization, first: int = 4) -> tuple[ReducedQP, qpsolvers.Problem, sp.csc_matrix]:
    """(the tick's reduced QP, its move-blocked restriction, M): from knot ``first`` on, the forces of knots
    k and k+1 (k = first, first+2, ...) are one set of variables where both knots have the same active corners
    (the later knot's columns are tied to the earlier's); every other column is kept."""
    L = qp.layout
    red = qp.build(tick, lin)
    pr = red.problem
    n = pr.q.size
    col_of = {int(c): i for i, c in enumerate(red.cols)}
    tied: dict[int, int] = {}  # later knot's column -> earlier knot's column
    act = np.asarray(tick.contacts.active, bool)
    for k in range(first, L.N - 1, 2):
        if not np.array_equal(act[k], act[k + 1]):
            continue
        for j in np.flatnonzero(act[k]):
            for a in range(3):
                c0, c1 = col_of.get(int(L.f(k, j, a))), col_of.get(int(L.f(k + 1, j, a)))
                if c0 is not None and c1 is not None:
                    tied[c1] = c0
    new_of: dict[int, int] = {}
    new = 0
    for c in range(n):
        if c not in tied:
            new_of[c] = new
            new += 1
    rows = list(range(n))
    cols_m = [new_of[tied.get(c, c)] for c in range(n)]
    M = sp.csc_matrix((np.ones(n), (rows, cols_m)), shape=(n, new))
    keep = np.array([c not in tied for c in range(n)])
    restricted = qpsolvers.Problem((M.T @ pr.P @ M).tocsc(), M.T @ pr.q, (pr.G @ M).tocsc(), pr.h, (pr.A @ M).tocsc(), pr.b,
                                   pr.lb[keep], pr.ub[keep])
    return red, restricted, M


def _piqp(pr: qpsolvers.Problem, repeats: int = 3) -> tuple[float, int, bool, np.ndarray]:
    """(best solve time [ms], iterations, solved, x) with piqp sparse, multistage KKT."""
    import piqp

    s = piqp.SparseSolver()
    st = s.settings
    st.verbose = False
    st.kkt_solver = piqp.KKTSolver.sparse_multistage
    keep = np.isfinite(pr.h)
    big = 1e30
    s.setup(sp.csc_matrix(pr.P), pr.q, sp.csc_matrix(pr.A), pr.b, sp.csc_matrix(pr.G)[keep], None, pr.h[keep],
            np.where(np.isfinite(pr.lb), pr.lb, -big), np.where(np.isfinite(pr.ub), pr.ub, big))
    best, status = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        status = s.solve()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best, int(s.result.info.iter), status == piqp.PIQP_SOLVED, np.array(s.result.x)


def main(argv: list[str] | None = None) -> int:
    from acmpc.validation import cli_number
    from acmpc_solvers.nlp_reference import load_tick, mpc_for_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dir", default="out/qps/centroidal", help="recorded ticks (acmpc run --record-qps)")
    ap.add_argument("--config", default="configs/walk_payload.toml", help="the scenario they were recorded with")
    ap.add_argument("--stride", type=cli_number(lo=1, integer=True), default=2)
    ap.add_argument("--mode", choices=("wrench", "blocking"), default="wrench",
                    help="wrench: one 6-D wrench per sole; blocking: forces held over knot pairs from knot 4 on")
    args = ap.parse_args(argv)
    files = sorted(glob.glob(os.path.join(args.dir, "*.npz")))[:: args.stride]
    if not files:
        raise SystemExit(f"no recorded ticks in {args.dir} (acmpc run {args.config} --record-qps {args.dir})")
    qp = mpc_for_config(args.config)
    out = []
    for f in files:
        tick, lin, _ = load_tick(f)
        red, restricted, _ = (wrench_restriction if args.mode == "wrench" else blocking_restriction)(qp, tick, lin)
        a, b = _piqp(red.problem), _piqp(restricted)
        out.append((red.problem.q.size, restricted.q.size, red.problem.G.shape[0], restricted.G.shape[0], *a[:3], *b[:3]))
    R = np.array(out, float)
    med = np.median(R, axis=0)
    print(f"{len(R)} ticks of {args.dir}: variables {med[0]:.0f} -> {med[1]:.0f}, inequality rows {med[2]:.0f} -> {med[3]:.0f}")
    print(f"corners: piqp {med[4]:.3f} ms median (p90 {np.percentile(R[:, 4], 90):.3f}), {med[5]:.0f} iterations, solved {100 * R[:, 6].mean():.0f} %")
    print(f"{args.mode}:  piqp {med[7]:.3f} ms median (p90 {np.percentile(R[:, 7], 90):.3f}), {med[8]:.0f} iterations, solved {100 * R[:, 9].mean():.0f} %")
    print(f"ratio of medians {med[4] / med[7]:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
