"""OSQP through its own API, persistent (see `acmpc.qp`)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from .backend import _PersistentBackend
from .canonical import _Canon, _RowStack, _expand_box, _upper_triangle_index
from .types import QPStatus


class _OSQPBackend(_PersistentBackend):
    """OSQP 1.x: setup once (P upper triangle, [A; G; I_box]), then update."""

    name = "osqp"
    _pattern_attrs = ("_up_idx", "_stack", "_m")

    def _bounds(self, canon: _Canon):
        l = np.concatenate([canon.b, np.full(canon.m_in, -np.inf), canon.lb[canon.box_idx]])
        u = np.concatenate([canon.b, canon.h, canon.ub[canon.box_idx]])
        return l, u

    def _con_datas(self, canon: _Canon) -> list[np.ndarray]:
        datas = []
        if canon.A is not None:
            datas.append(canon.A.data)
        if canon.G is not None:
            datas.append(canon.G.data)
        datas.append(np.ones(canon.box_idx.size))
        return datas

    def _setup(self, canon):
        import osqp

        self._osqp = osqp
        self._up_idx, up_indptr = _upper_triangle_index(canon.P)
        P_up = sp.csc_matrix((canon.P.data[self._up_idx], canon.P.indices[self._up_idx], up_indptr), shape=canon.P.shape)
        blocks = [M for M in (canon.A, canon.G) if M is not None] + [canon.box_selector()]
        self._stack = _RowStack(blocks, canon.n)
        self._m = self._stack.shape[0]
        opts: dict[str, Any] = dict(
            verbose=False,
            eps_abs=self.settings.eps_abs,
            eps_rel=self.settings.eps_rel,
            polishing=True,
            warm_starting=True,
            max_iter=int(self.settings.max_iter) if self.settings.max_iter is not None else 10000,
        )
        if self.settings.time_limit_s is not None:
            opts["time_limit"] = float(self.settings.time_limit_s)
        solver = osqp.OSQP()
        if self._m:
            l, u = self._bounds(canon)
            solver.setup(P=P_up, q=canon.q, A=self._stack.matrix(self._con_datas(canon)), l=l, u=u, **opts)
        else:
            solver.setup(P=P_up, q=canon.q, A=None, l=None, u=None, **opts)
        self._solver = solver
        self._changed("P", canon.P.data)
        self._changed("C", self._stack.data(self._con_datas(canon)))

    def _update(self, canon):
        kw: dict[str, Any] = {"q": canon.q}
        if self._m:
            kw["l"], kw["u"] = self._bounds(canon)
            Ax = self._stack.data(self._con_datas(canon))
            if self._changed("C", Ax):
                kw["Ax"] = Ax
        if self._changed("P", canon.P.data):
            kw["Px"] = canon.P.data[self._up_idx]
        self._solver.update(**kw)

    def _run(self, canon, initvals):
        S = self._osqp.SolverStatus
        solver = self._solver
        x0 = self._warm_primal(initvals)
        if x0 is None:
            # cold start, explicitly (OSQP would otherwise keep its last iterate)
            solver.warm_start(x=np.zeros(canon.n), y=np.zeros(self._m))
        else:
            ok = self.settings.warm_start and self._warm is not None
            solver.warm_start(x=x0, y=self._warm if ok else np.zeros(self._m))
        t = time.perf_counter()
        res = solver.solve(raise_error=False)
        dt = time.perf_counter() - t
        sv = res.info.status_val
        if sv == S.OSQP_SOLVED:
            status = QPStatus.SOLVED
        elif sv in (S.OSQP_PRIMAL_INFEASIBLE, S.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            status = QPStatus.INFEASIBLE
        elif sv in (S.OSQP_MAX_ITER_REACHED, S.OSQP_TIME_LIMIT_REACHED):
            status = QPStatus.MAX_ITER
        else:  # solved inaccurate, dual infeasible (unbounded), non-convex, unsolved, sigint
            status = QPStatus.FAILED
        polish = {1: "polished", -1: "polish failed", 0: "not polished"}.get(int(res.info.status_polish), "")
        msg = f"{res.info.status}, {polish}"
        x = None if res.x is None else np.array(res.x)
        y = None if res.y is None else np.array(res.y)
        me, mi = canon.m_eq, canon.m_in
        if y is None or y.size != self._m:
            duals: tuple = (None, None, None)
        else:
            duals = (y[:me], y[me : me + mi], _expand_box(canon.n, canon.box_idx, y[me + mi :]))
        return status, x, duals, y, res.info.iter, msg, dt
