"""PIQP through its own API, persistent (see `acmpc.qp`)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from .backend import _PersistentBackend
from .canonical import _Canon, _row_subset_index
from .types import QPStatus


class _PIQPBackend(_PersistentBackend):
    """PIQP sparse/dense solver: setup once then update; native bounds."""

    name = "piqp"
    uses_dense = True
    prepares = True
    uses_initvals = False  # an interior point: it starts from its own point
    _pattern_attrs = ("_keep", "_gsub")

    # Rows of G with h = +inf are dropped (PIQP would print a warning to
    # stdout at every setup); which rows those are is part of the pattern key.

    def _mat(self, M: sp.csc_matrix | None):
        if M is None:
            return None
        return np.asfortranarray(M.toarray()) if self._dense else M

    def _G(self, canon: _Canon):
        if canon.G is None or self._keep.size == 0:
            return None
        if self._keep.size == canon.m_in:
            return self._mat(canon.G)
        if self._dense:
            return np.asfortranarray(canon.G.toarray()[self._keep])
        idx, indices, indptr = self._gsub
        return sp.csc_matrix((canon.G.data[idx], indices, indptr), shape=(self._keep.size, canon.n))

    def _h(self, canon: _Canon):
        return canon.h[self._keep] if self._keep.size else None

    def _setup(self, canon):
        import piqp

        self._piqp = piqp
        self._keep = np.flatnonzero(np.isfinite(canon.h))
        if canon.G is not None and 0 < self._keep.size < canon.m_in:
            self._gsub = _row_subset_index(canon.G, self._keep)
        solver = piqp.DenseSolver() if self._dense else piqp.SparseSolver()
        s = solver.settings
        s.eps_abs = self.settings.eps_abs
        s.eps_rel = self.settings.eps_rel
        s.verbose = False
        if not self._dense:
            s.kkt_solver = getattr(piqp.KKTSolver, self.settings.kkt_solver)
        # an update keeps the pattern (the same MPC schedule): keep the setup's Ruiz scaling
        # instead of recomputing it (about a third of the update's cost; same solutions to eps)
        s.preconditioner_reuse_on_update = True
        if self.settings.max_iter is not None:
            s.max_iter = int(self.settings.max_iter)
        solver.setup(
            self._mat(canon.P),
            canon.q,
            self._mat(canon.A),
            canon.b if canon.m_eq else None,
            self._G(canon),
            None,
            self._h(canon),
            canon.lb if canon.has_lb else None,
            canon.ub if canon.has_ub else None,
        )
        self._solver = solver
        self._changed("P", canon.P.data)
        if canon.A is not None:
            self._changed("A", canon.A.data)
        if canon.G is not None:
            self._changed("G", canon.G.data)

    def _update(self, canon):
        kw: dict[str, Any] = {"c": canon.q}
        if canon.m_eq:
            kw["b"] = canon.b
        if self._keep.size:
            kw["h_u"] = self._h(canon)
        if canon.has_lb:
            kw["x_l"] = canon.lb
        if canon.has_ub:
            kw["x_u"] = canon.ub
        fresh = self._fresh  # set up by `prepare` on other values: write them all and scale on these
        if self._changed("P", canon.P.data) or fresh:
            kw["P"] = self._mat(canon.P)
        if canon.A is not None and (self._changed("A", canon.A.data) or fresh):
            kw["A"] = self._mat(canon.A)
        if canon.G is not None and self._keep.size and (self._changed("G", canon.G.data) or fresh):
            kw["G"] = self._G(canon)
        if fresh:
            self._solver.settings.preconditioner_reuse_on_update = False
            try:
                self._solver.update(**kw)
            finally:
                self._solver.settings.preconditioner_reuse_on_update = True
            self._fresh = False
            return
        self._solver.update(**kw)

    def _run(self, canon, initvals):
        piqp = self._piqp
        t = time.perf_counter()
        st = self._solver.solve()
        dt = time.perf_counter() - t
        if st == piqp.PIQP_SOLVED:
            status = QPStatus.SOLVED
        elif st == piqp.PIQP_PRIMAL_INFEASIBLE:
            status = QPStatus.INFEASIBLE
        elif st == piqp.PIQP_MAX_ITER_REACHED:
            status = QPStatus.MAX_ITER
        else:  # dual infeasible (unbounded), numerics, unsolved, invalid settings
            status = QPStatus.FAILED
        r = self._solver.result
        y = r.y if canon.m_eq else None  # `_finish` copies x and the duals out of the solver's result
        z = None
        if canon.m_in:
            z = np.zeros(canon.m_in)
            if self._keep.size:
                z[self._keep] = np.asarray(r.z_u, dtype=float).reshape(-1)
        zb = np.zeros(canon.n)
        if canon.has_ub:
            zb += np.asarray(r.z_bu, dtype=float).reshape(-1)
        if canon.has_lb:
            zb -= np.asarray(r.z_bl, dtype=float).reshape(-1)
        return status, r.x, (y, z, zb), None, r.info.iter, st.name, dt
