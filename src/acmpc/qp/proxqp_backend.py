"""proxsuite ProxQP through its class API, persistent (see `acmpc.qp`)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from .backend import _PersistentBackend
from .canonical import _Canon, _RowStack, _expand_box
from .types import QPStatus


class _ProxQPBackend(_PersistentBackend):
    """proxsuite ProxQP through its class API; box bounds folded into C rows."""

    name = "proxqp"
    uses_dense = True
    _pattern_attrs = ("_stack", "_n_in")

    def _rows(self, canon: _Canon):
        l = np.concatenate([np.full(canon.m_in, -np.inf), canon.lb[canon.box_idx]])
        u = np.concatenate([canon.h, canon.ub[canon.box_idx]])
        return l, u

    def _C_sparse(self, canon: _Canon) -> sp.csc_matrix | None:
        datas = ([canon.G.data] if canon.G is not None else []) + [np.ones(canon.box_idx.size)]
        return self._stack.matrix(datas) if self._stack.shape[0] else None

    def _C_dense(self, canon: _Canon) -> np.ndarray | None:
        blocks = []
        if canon.G is not None:
            blocks.append(canon.G.toarray())
        if canon.box_idx.size:
            blocks.append(canon.box_selector().toarray())
        return np.vstack(blocks) if blocks else None

    def _setup(self, canon):
        from proxsuite import proxqp

        self._proxqp = proxqp
        n_in = canon.m_in + canon.box_idx.size
        l, u = self._rows(canon)
        if self._dense:
            qp = proxqp.dense.QP(canon.n, canon.m_eq, n_in)
        else:
            blocks = ([canon.G] if canon.G is not None else []) + [canon.box_selector()]
            self._stack = _RowStack(blocks, canon.n)
            qp = proxqp.sparse.QP(canon.n, canon.m_eq, n_in)
        s = qp.settings
        s.eps_abs = self.settings.eps_abs
        s.eps_rel = self.settings.eps_rel
        # Without the duality-gap test proxsuite stops on primal/dual residuals
        # alone and x was off by up to ~1e-4 at eps_abs = 1e-6.
        s.check_duality_gap = True
        s.eps_duality_gap_abs = self.settings.eps_abs
        s.eps_duality_gap_rel = self.settings.eps_rel
        # The default infeasibility thresholds (1e-4) reported feasible,
        # strictly convex problems as PRIMAL_INFEASIBLE on a cold start.
        s.eps_primal_inf = s.eps_dual_inf = min(1e-4, 1e-2 * self.settings.eps_abs)
        s.verbose = False
        if self.settings.max_iter is not None:
            s.max_iter = int(self.settings.max_iter)
        if self._dense:
            qp.init(
                canon.P.toarray(),
                canon.q,
                canon.A.toarray() if canon.A is not None else None,
                canon.b if canon.m_eq else None,
                self._C_dense(canon),
                l if n_in else None,
                u if n_in else None,
            )
        else:
            qp.init(
                canon.P,
                canon.q,
                canon.A,
                canon.b if canon.m_eq else None,
                self._C_sparse(canon),
                l if n_in else None,
                u if n_in else None,
            )
        self._solver = qp
        self._n_in = n_in
        # remember the values sent, so unchanged matrices are not re-sent
        self._changed("P", canon.P.data)
        if canon.A is not None:
            self._changed("A", canon.A.data)
        if canon.G is not None:
            self._changed("G", canon.G.data)

    def _update(self, canon):
        l, u = self._rows(canon)
        kw: dict[str, Any] = {"g": canon.q}
        if canon.m_eq:
            kw["b"] = canon.b
        if self._n_in:
            kw["l"], kw["u"] = l, u
        if self._changed("P", canon.P.data):
            kw["H"] = canon.P.toarray() if self._dense else canon.P
        if canon.A is not None and self._changed("A", canon.A.data):
            kw["A"] = canon.A.toarray() if self._dense else canon.A
        if canon.G is not None and self._changed("G", canon.G.data):
            kw["C"] = self._C_dense(canon) if self._dense else self._C_sparse(canon)
        self._solver.update(**kw)

    def _run(self, canon, initvals):
        proxqp = self._proxqp
        qp = self._solver
        x0 = self._warm_primal(initvals)
        t = time.perf_counter()
        if x0 is not None:
            y0 = z0 = None
            if self.settings.warm_start and self._warm is not None:
                y0, z0 = self._warm
            qp.solve(x0, y0, z0)
        else:
            qp.settings.initial_guess = proxqp.EQUALITY_CONSTRAINED_INITIAL_GUESS
            qp.solve()
        dt = time.perf_counter() - t
        info = qp.results.info
        st = info.status
        out = proxqp.QPSolverOutput
        if st == out.PROXQP_SOLVED:
            status = QPStatus.SOLVED
        elif st in (out.PROXQP_PRIMAL_INFEASIBLE, out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE):
            status = QPStatus.INFEASIBLE
        elif st == out.PROXQP_MAX_ITER_REACHED:
            status = QPStatus.MAX_ITER
        else:  # dual infeasible (unbounded), not run
            status = QPStatus.FAILED
        res = qp.results
        x, y, z = np.array(res.x), np.array(res.y), np.array(res.z)
        duals = (y, z[: canon.m_in], _expand_box(canon.n, canon.box_idx, z[canon.m_in :]))
        return status, x, duals, (y, z), info.iter, str(st).split(".")[-1], dt
