"""Pluggable convex-QP backends: one QP per control tick, never raising.

The MPC builds its QP as a :class:`qpsolvers.Problem`::

    minimize    1/2 x' P x + q' x
    subject to  G x <= h,   A x = b,   lb <= x <= ub

with ``P`` symmetric (full, not a triangle) and ``P``, ``G``, ``A`` in
``scipy.sparse`` CSC format.  ``lb``/``ub`` may hold ``-inf``/``+inf``; every
backend handles those (native infinite bounds, or the infinite rows are
dropped when bounds are turned into inequalities).

Within a run the sparsity pattern of ``P``, ``G``, ``A`` (explicit zeros
included) and the variable count stay fixed; only the values change.  The
*persistent* backends exploit this:

``proxqp``
    ``proxsuite.proxqp.sparse.QP`` (``proxqp.dense.QP`` when
    ``QPSettings.dense``).  Box bounds are folded into extra rows of ``C``
    (only for variables with at least one finite bound; the infinite side is
    passed as ``+-inf``); proxsuite's own box support is not used.  Values
    are changed with ``update`` only when the pattern (``indptr`` and
    ``indices`` of every matrix, and which bounds are finite) is identical to
    the one given to ``init``; otherwise the solver object is re-created
    (a sparse ``update`` with a changed pattern silently gives wrong
    solutions).  Warm start passes the previous ``(x, y, z)`` to
    ``QP.solve(x, y, z)``; ``WARM_START_WITH_PREVIOUS_RESULT`` is never used
    (it falsely reports infeasibility).  The duality-gap test is switched on
    (``eps_duality_gap_abs = eps_abs``) and the infeasibility thresholds are
    tightened to ``min(1e-4, 1e-2 * eps_abs)``: at proxsuite's default 1e-4
    feasible problems were reported PRIMAL_INFEASIBLE.  Known limitation:
    proxsuite 0.8 does not detect the infeasibility of two constraints on the
    same row with opposite sides (``x0 <= -1`` in G, ``x0 >= 1`` as a
    bound); it runs to ``max_iter`` (MAX_ITER), so bound ``max_iter``.
``osqp``
    ``osqp.OSQP`` set up once with ``P`` as its upper triangle and the
    constraint matrix ``[A; G; I_box]``, then ``update(Px=, Ax=, q=, l=, u=)``
    (matrix values are sent only when they changed, which spares a KKT
    refactorisation).  Warm start with the previous ``(x, y)``.  Polishing is
    always on and the tolerances come from :class:`QPSettings` (tight by
    default): at OSQP's own default tolerance constraints were violated by
    about 1 N.  OSQP has no dense mode; ``dense`` is ignored.
``piqp``
    ``piqp.SparseSolver`` (``piqp.DenseSolver`` when ``dense``): ``setup``
    once, then ``update``; box bounds are passed natively (``x_l``/``x_u``
    with infinities).  PIQP is an interior-point method and has no warm-start
    interface, so ``warm_start`` has no effect on it.

Every other solver that qpsolvers finds installed (``clarabel``, ``daqp``,
``quadprog``, ``highs``, ...) goes through
``qpsolvers.solve_problem(problem, solver=name, initvals=..., **options)``
with ``QPSettings`` mapped onto the solver's own option names (see
``_generic_options``).  Those are rebuilt from scratch at every tick.  Rows
of G with ``h = +inf`` are dropped; for solvers without native infinite
bounds (clarabel, quadprog, ...) the finite bounds become rows of G and
``lb == ub`` becomes an equality row (quadprog called such feasible problems
inconsistent).  qpsolvers does not expose the status of daqp, highs and
quadprog, so their failures are FAILED, never INFEASIBLE/MAX_ITER.  The
name ``"qpsolvers:<solver>"`` forces that generic path for any solver,
including the three above (useful for benchmarks).

After every solve the primal residual is recomputed on the original problem;
a solution the backend calls optimal but that holds NaN or violates the
constraints by more than ``residual_tol * max(1, |h|_inf, |b|_inf)`` (finite
entries only) is returned as :attr:`QPStatus.INVALID_SOLUTION`.

Nothing global is set here (no environment variables, no thread counts):
limiting BLAS/OpenMP threads is the caller's business.
"""

from __future__ import annotations

import abc
import enum
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from .exceptions import ConfigError, SolverUnavailableError

__all__ = [
    "PERSISTENT_BACKENDS",
    "QPBackend",
    "QPResult",
    "QPSettings",
    "QPStatus",
    "available_backends",
    "make_backend",
]

#: Backends with a persistent implementation (own API, setup once, update).
PERSISTENT_BACKENDS = ("osqp", "piqp", "proxqp")

#: ``pip install`` names of the solvers qpsolvers knows about.
_PIP_NAMES = {
    "clarabel": "clarabel",
    "copt": "coptpy",
    "cvxopt": "cvxopt",
    "daqp": "daqp",
    "ecos": "ecos",
    "gurobi": "gurobipy",
    "highs": "highspy",
    "hpipm": "hpipm_python",
    "kvxopt": "kvxopt",
    "mosek": "mosek",
    "osqp": "osqp",
    "piqp": "piqp",
    "proxqp": "proxsuite",
    "qpalm": "qpalm",
    "qpoases": "qpoases",
    "qpswift": "qpswift",
    "quadprog": "quadprog",
    "scs": "scs",
}


class QPStatus(enum.Enum):
    """Outcome of one QP solve."""

    SOLVED = "solved"
    INFEASIBLE = "infeasible"
    MAX_ITER = "max_iter"  # iteration or time limit reached
    FAILED = "failed"  # exception, numerical trouble, unbounded, unknown status
    INVALID_SOLUTION = "invalid_solution"  # backend said ok, our residual check (or NaN) said no


@dataclass
class QPResult:
    """What one solve returned.

    ``x`` is ``None`` unless ``status`` is SOLVED.  Duals follow the qpsolvers
    convention, Lagrangian ``1/2 x'Px + q'x + y'(Ax - b) + z'(Gx - h) +
    z_box' x`` with ``z >= 0`` and ``z_box = z_ub - z_lb`` (length n, zeros
    for variables without finite bounds).
    """

    status: QPStatus
    x: np.ndarray | None
    y: np.ndarray | None  # duals of A x = b
    z: np.ndarray | None  # duals of G x <= h
    solve_time_s: float  # time inside the backend's solve call only
    setup_time_s: float  # our conversion + the backend's setup/update
    iterations: int | None
    primal_residual: float  # max(|Ax-b|, max(Gx-h,0), bound violation) on the original problem; inf without x
    message: str
    z_box: np.ndarray | None = None  # duals of lb <= x <= ub (extension)

    @property
    def ok(self) -> bool:
        return self.status is QPStatus.SOLVED


@dataclass(frozen=True)
class QPSettings:
    """Solver-agnostic settings, mapped onto each backend's own options."""

    eps_abs: float = 1e-6
    eps_rel: float = 0.0
    max_iter: int | None = None  # None: the backend's default
    time_limit_s: float | None = None  # where the backend supports it (osqp, clarabel, daqp, highs)
    warm_start: bool = True
    dense: bool = False  # dense matrices (forced for dense-only solvers)
    residual_tol: float = 1e-5  # x rejected above residual_tol * max(1, |h|_inf, |b|_inf)

    def __post_init__(self) -> None:
        def bad(field: str, msg: str) -> ConfigError:
            return ConfigError(f"QPSettings.{field}", msg)

        if not (np.isfinite(self.eps_abs) and self.eps_abs > 0):
            raise bad("eps_abs", f"must be a finite number > 0, got {self.eps_abs!r}")
        if not (np.isfinite(self.eps_rel) and self.eps_rel >= 0):
            raise bad("eps_rel", f"must be a finite number >= 0, got {self.eps_rel!r}")
        if self.max_iter is not None and (int(self.max_iter) != self.max_iter or self.max_iter < 1):
            raise bad("max_iter", f"must be None or an integer >= 1, got {self.max_iter!r}")
        if self.time_limit_s is not None and not (self.time_limit_s > 0):
            raise bad("time_limit_s", f"must be None or > 0, got {self.time_limit_s!r}")
        if not (np.isfinite(self.residual_tol) and self.residual_tol > 0):
            raise bad("residual_tol", f"must be a finite number > 0, got {self.residual_tol!r}")


# --------------------------------------------------------------------------
# Problem canonicalisation and checks
# --------------------------------------------------------------------------


def _csc(M: Any, shape: tuple[int, int], name: str) -> sp.csc_matrix:
    """Canonical CSC (sorted indices, no duplicates, explicit zeros kept).

    A dense array becomes a CSC with the *full* pattern so that its pattern
    does not depend on its values.
    """
    if sp.issparse(M):
        if M.format != "csc" or not isinstance(M, sp.csc_matrix):
            M = sp.csc_matrix(M)
        if not M.has_canonical_format:
            M = M.copy()
            M.sum_duplicates()
    else:
        D = np.asarray(M, dtype=float)
        if D.ndim == 1:
            D = D.reshape(1, -1)
        m, n = D.shape
        indptr = np.arange(n + 1, dtype=np.int64) * m
        indices = np.tile(np.arange(m, dtype=np.int64), n)
        M = sp.csc_matrix((D.ravel(order="F"), indices, indptr), shape=(m, n))
    if M.shape != shape:
        raise ValueError(f"{name} has shape {M.shape}, expected {shape}")
    if M.dtype != np.float64:
        M = M.astype(np.float64)
    return M


def _vec(v: Any, size: int, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size != size:
        raise ValueError(f"{name} has {a.size} entries, expected {size}")
    return a


class _Canon:
    """A validated, canonical view of a qpsolvers.Problem.

    Values are untouched except one case: a row of G that is all zeros with h only
    rounding-noise negative (0 <= -7e-18, seen in the LIPMWALK problems of the
    external set) gets h = 0; some backends (proxsuite sparse, OSQP) report such a
    problem infeasible.  The row stays, so the dual sizes do not change.  A zero row
    with a clearly negative h is reported by `trivially_infeasible`."""

    ZERO_ROW_TOL = 1e-12  # [relative to max(1, |h|_inf)] below this a zero row's negative h is noise

    def __init__(self, problem: qpsolvers.Problem):
        P, q, G, h, A, b, lb, ub = problem.unpack()
        self.q = _vec(q, np.size(q), "q")
        n = self.n = self.q.size
        self.P = _csc(P, (n, n), "P")
        if G is not None and (G.shape[0] if hasattr(G, "shape") and np.ndim(G) == 2 else 1) > 0:
            if h is None:
                raise ValueError("G is set but h is None")
            h = np.asarray(h, dtype=float).reshape(-1)
            self.G = _csc(G, (h.size, n), "G")
            self.h = h
            self.zero_rows = np.flatnonzero(np.bincount(self.G.indices[self.G.data != 0], minlength=h.size) == 0)
            if self.zero_rows.size:
                hz = h[self.zero_rows]
                tol = self.ZERO_ROW_TOL * max(1.0, float(np.max(np.abs(h[np.isfinite(h)]), initial=0.0)))
                noise = self.zero_rows[(hz < 0) & (hz >= -tol)]
                if noise.size:
                    self.h = h.copy()
                    self.h[noise] = 0.0
        else:
            self.G, self.h = None, np.zeros(0)
            self.zero_rows = np.zeros(0, int)
        if A is not None and (A.shape[0] if hasattr(A, "shape") and np.ndim(A) == 2 else 1) > 0:
            if b is None:
                raise ValueError("A is set but b is None")
            b = np.asarray(b, dtype=float).reshape(-1)
            self.A = _csc(A, (b.size, n), "A")
            self.b = b
        else:
            self.A, self.b = None, np.zeros(0)
        self.lb = np.full(n, -np.inf) if lb is None else _vec(lb, n, "lb")
        self.ub = np.full(n, np.inf) if ub is None else _vec(ub, n, "ub")
        self.has_lb = lb is not None and bool(np.isfinite(self.lb).any())
        self.has_ub = ub is not None and bool(np.isfinite(self.ub).any())
        self.box_idx = np.flatnonzero(np.isfinite(self.lb) | np.isfinite(self.ub))
        self.m_in = self.h.size
        self.m_eq = self.b.size

    # -- checks ------------------------------------------------------------
    def data_error(self) -> str | None:
        """A message if the data hold NaN or -inf where not allowed."""
        for name, arr in (
            ("P", self.P.data),
            ("q", self.q),
            ("G", self.G.data if self.G is not None else None),
            ("A", self.A.data if self.A is not None else None),
            ("b", self.b),
        ):
            if arr is not None and not np.all(np.isfinite(arr)):
                return f"non-finite values in {name}"
        for name, arr in (("h", self.h), ("lb", self.lb), ("ub", self.ub)):
            if np.isnan(arr).any():
                return f"NaN in {name}"
        return None

    def trivially_infeasible(self) -> str | None:
        if (self.h == -np.inf).any():
            return "h contains -inf"
        if self.zero_rows.size and (self.h[self.zero_rows] < 0).any():
            i = int(self.zero_rows[self.h[self.zero_rows] < 0][0])
            return f"row {i} of G is zero but h[{i}] = {self.h[i]:g} < 0"
        if (self.lb > self.ub).any():
            i = int(np.flatnonzero(self.lb > self.ub)[0])
            return f"lb > ub at index {i} ({self.lb[i]} > {self.ub[i]})"
        if (self.lb == np.inf).any() or (self.ub == -np.inf).any():
            return "lb = +inf or ub = -inf"
        return None

    # -- structure -----------------------------------------------------------
    def key(self, with_pattern: bool = True) -> tuple:
        """Everything that must be identical for an in-place update."""
        parts: list[Any] = [self.n, self.m_eq, self.m_in, self.has_lb, self.has_ub]
        parts += [np.isfinite(self.lb), np.isfinite(self.ub), np.isfinite(self.h)]
        if with_pattern:
            for M in (self.P, self.G, self.A):
                parts += [None, None] if M is None else [M.indptr, M.indices]
        return tuple(parts)

    def box_selector(self) -> sp.csc_matrix:
        """Rows of the identity for the variables with a finite bound."""
        k = self.box_idx.size
        indptr = np.zeros(self.n + 1, dtype=np.int64)
        indptr[self.box_idx + 1] = 1
        return sp.csc_matrix(
            (np.ones(k), np.arange(k, dtype=np.int32), np.cumsum(indptr)), shape=(k, self.n)
        )

    # -- residual ------------------------------------------------------------
    def primal_residual(self, x: np.ndarray) -> float:
        if x is None or x.shape != (self.n,) or not np.all(np.isfinite(x)):
            return float("inf")
        r = 0.0
        if self.A is not None:
            r = max(r, float(np.max(np.abs(self.A @ x - self.b))))
        if self.G is not None:
            with np.errstate(invalid="ignore"):
                r = max(r, float(np.max(np.maximum(self.G @ x - self.h, 0.0))))
        if self.n:
            r = max(r, float(np.max(np.maximum(self.lb - x, 0.0))), float(np.max(np.maximum(x - self.ub, 0.0))))
        return r

    def residual_scale(self) -> float:
        return residual_scale(self.h, self.b)


def residual_scale(h: np.ndarray, b: np.ndarray) -> float:
    """max(1, |h|_inf over finite entries, |b|_inf): the scale of the residual tolerance."""
    s = 1.0
    hf = h[np.isfinite(h)]
    if hf.size:
        s = max(s, float(np.max(np.abs(hf))))
    if b.size:
        s = max(s, float(np.max(np.abs(b))))
    return s


def _keys_equal(a: tuple | None, b: tuple | None) -> bool:
    if a is None or b is None or len(a) != len(b):
        return False
    for u, v in zip(a, b):
        if isinstance(u, np.ndarray) or isinstance(v, np.ndarray):
            if not (isinstance(u, np.ndarray) and isinstance(v, np.ndarray)):
                return False
            if u.shape != v.shape or not np.array_equal(u, v):
                return False
        elif u != v:
            return False
    return True


def _copy_key(key: tuple) -> tuple:
    return tuple(k.copy() if isinstance(k, np.ndarray) else k for k in key)


class _RowStack:
    """Vertical stack of canonical CSC blocks with a frozen pattern.

    Built once per pattern; afterwards the stacked data vector is a single
    gather ``concatenate(block datas)[perm]``, explicit zeros included.
    """

    def __init__(self, blocks: list[sp.csc_matrix], n: int):
        rows, cols, off = [], [], 0
        for B in blocks:
            cols.append(np.repeat(np.arange(n), np.diff(B.indptr)))
            rows.append(B.indices.astype(np.int64) + off)
            off += B.shape[0]
        r = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
        c = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
        self.perm = np.lexsort((r, c))
        self.indices = r[self.perm].astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(c, minlength=n))]).astype(np.int32)
        self.shape = (off, n)

    def data(self, datas: list[np.ndarray]) -> np.ndarray:
        if not datas:
            return np.zeros(0)
        return np.concatenate(datas)[self.perm]

    def matrix(self, datas: list[np.ndarray]) -> sp.csc_matrix:
        return sp.csc_matrix((self.data(datas), self.indices, self.indptr), shape=self.shape)


def _upper_triangle_index(P: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Positions in P.data of the upper triangle (row <= col), and its indptr."""
    n = P.shape[1]
    cols = np.repeat(np.arange(n), np.diff(P.indptr))
    idx = np.flatnonzero(P.indices <= cols)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols[idx], minlength=n))]).astype(np.int32)
    return idx, indptr


def _row_subset_index(M: sp.csc_matrix, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gather map for ``M[keep]`` with the pattern frozen: (data index, indices, indptr)."""
    n = M.shape[1]
    new_row = np.full(M.shape[0], -1, dtype=np.int64)
    new_row[keep] = np.arange(keep.size)
    cols = np.repeat(np.arange(n), np.diff(M.indptr))
    idx = np.flatnonzero(new_row[M.indices] >= 0)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols[idx], minlength=n))]).astype(np.int32)
    return idx, new_row[M.indices[idx]].astype(np.int32), indptr


def _expand_box(n: int, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    out = np.zeros(n)
    out[idx] = values
    return out


def _exc_text(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# --------------------------------------------------------------------------
# Backend base class
# --------------------------------------------------------------------------


class QPBackend(abc.ABC):
    """One QP solver.  ``solve`` never raises; ``reset`` drops any state."""

    name: str = "?"
    persistent: bool = False

    def __init__(self, settings: QPSettings = QPSettings()):
        self.settings = settings

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, settings={self.settings!r})"

    def solve(self, problem: qpsolvers.Problem, initvals: np.ndarray | None = None) -> QPResult:
        t0 = time.perf_counter()
        try:
            canon = _Canon(problem)
            msg = canon.data_error()
            if msg is not None:
                return self._early(QPStatus.FAILED, msg, t0)
            msg = canon.trivially_infeasible()
            if msg is not None:
                return self._early(QPStatus.INFEASIBLE, msg, t0)
            if initvals is not None:
                initvals = np.asarray(initvals, dtype=float).reshape(-1)
                if initvals.size != canon.n or not np.all(np.isfinite(initvals)):
                    initvals = None  # a bad guess is ignored, not fatal
            return self._solve(canon, problem, initvals, t0)
        except BaseException as exc:  # noqa: BLE001 - the contract is "never raises"
            if isinstance(exc, (KeyboardInterrupt, SystemExit, GeneratorExit)):
                raise
            try:
                self.reset()
            except Exception:  # noqa: BLE001
                pass
            return QPResult(
                status=QPStatus.FAILED,
                x=None,
                y=None,
                z=None,
                solve_time_s=0.0,
                setup_time_s=time.perf_counter() - t0,
                iterations=None,
                primal_residual=float("inf"),
                message=f"{self.name}: {_exc_text(exc)}",
            )

    def reset(self) -> None:
        """Drop persistent state (solver objects, warm-start values)."""

    @abc.abstractmethod
    def _solve(
        self, canon: _Canon, problem: qpsolvers.Problem, initvals: np.ndarray | None, t0: float
    ) -> QPResult: ...

    # -- helpers -------------------------------------------------------------
    def _early(self, status: QPStatus, msg: str, t0: float) -> QPResult:
        return QPResult(status, None, None, None, 0.0, time.perf_counter() - t0, None, float("inf"), msg)

    def _finish(
        self,
        canon: _Canon,
        status: QPStatus,
        x: np.ndarray | None,
        y: np.ndarray | None,
        z: np.ndarray | None,
        z_box: np.ndarray | None,
        solve_time: float,
        setup_time: float,
        iterations: int | None,
        message: str,
    ) -> QPResult:
        """Residual check and packaging; only SOLVED results carry x and duals."""
        if x is not None:
            x = np.array(x, dtype=float, copy=True).reshape(-1)
        res = canon.primal_residual(x) if x is not None else float("inf")
        if status is QPStatus.SOLVED:
            tol = self.settings.residual_tol * canon.residual_scale()
            if x is None or x.shape != (canon.n,):
                status, message = QPStatus.INVALID_SOLUTION, f"{message}; no primal solution of size {canon.n}"
            elif not np.all(np.isfinite(x)):
                status, message = QPStatus.INVALID_SOLUTION, f"{message}; solution contains NaN/inf"
            elif not res <= tol:
                status = QPStatus.INVALID_SOLUTION
                message = f"{message}; primal residual {res:.3e} > tolerance {tol:.3e}"
        if status is not QPStatus.SOLVED:
            x = y = z = z_box = None

        def arr(v: Any, size: int) -> np.ndarray | None:
            if v is None:
                return None
            v = np.array(v, dtype=float, copy=True).reshape(-1)
            return v if v.size == size else None

        return QPResult(
            status=status,
            x=x,
            y=arr(y, canon.m_eq),
            z=arr(z, canon.m_in),
            solve_time_s=float(solve_time),
            setup_time_s=float(setup_time),
            iterations=None if iterations is None else int(iterations),
            primal_residual=float(res),
            message=message,
            z_box=arr(z_box, canon.n),
        )


# --------------------------------------------------------------------------
# Persistent backends
# --------------------------------------------------------------------------


class _PersistentBackend(QPBackend):
    """Setup once per pattern, then update values in place."""

    persistent = True
    uses_dense = False  # does this backend honour settings.dense

    def __init__(self, settings: QPSettings = QPSettings()):
        super().__init__(settings)
        self.n_setups = 0  # number of (re-)creations of the solver object
        self.n_updates = 0  # number of in-place updates
        self.reset()

    def reset(self) -> None:
        self._solver: Any = None
        self._key: tuple | None = None
        self._last: dict[str, np.ndarray] = {}
        self._x: np.ndarray | None = None  # last good primal
        self._warm: Any = None  # last good duals, solver layout

    @property
    def _dense(self) -> bool:
        return self.uses_dense and self.settings.dense

    def _changed(self, name: str, values: np.ndarray) -> bool:
        """True (and remembered) if these matrix values differ from last time."""
        old = self._last.get(name)
        if old is not None and old.shape == values.shape and np.array_equal(old, values):
            return False
        self._last[name] = values.copy()
        return True

    def _solve(self, canon, problem, initvals, t0):
        key = canon.key(with_pattern=not self._dense)
        if self._solver is None or not _keys_equal(key, self._key):
            self.reset()
            self._setup(canon)
            self._key = _copy_key(key)
            self.n_setups += 1
            how = "setup"
        else:
            self._update(canon)
            self.n_updates += 1
            how = "update"
        setup_time = time.perf_counter() - t0
        status, x, (y, z, zb), warm, iters, msg, solve_time = self._run(canon, initvals)
        result = self._finish(canon, status, x, y, z, zb, solve_time, setup_time, iters, f"{msg} ({how})")
        if result.status is QPStatus.SOLVED:
            self._x = result.x.copy()
            self._warm = warm
        return result

    @abc.abstractmethod
    def _setup(self, canon: _Canon) -> None: ...

    @abc.abstractmethod
    def _update(self, canon: _Canon) -> None: ...

    @abc.abstractmethod
    def _run(self, canon: _Canon, initvals: np.ndarray | None) -> tuple:
        """-> (status, x, (y_eq, z_ineq, z_box), warm_state, iterations, message, solve_time).

        ``warm_state`` (solver-layout duals) is kept only if the result is SOLVED.
        """

    def _warm_primal(self, initvals: np.ndarray | None) -> np.ndarray | None:
        if initvals is not None:
            return initvals
        return self._x if self.settings.warm_start else None


class _ProxQPBackend(_PersistentBackend):
    """proxsuite ProxQP through its class API; box bounds folded into C rows."""

    name = "proxqp"
    uses_dense = True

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


class _OSQPBackend(_PersistentBackend):
    """OSQP 1.x: setup once (P upper triangle, [A; G; I_box]), then update."""

    name = "osqp"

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


class _PIQPBackend(_PersistentBackend):
    """PIQP sparse/dense solver: setup once then update; native bounds."""

    name = "piqp"
    uses_dense = True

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
        if self._changed("P", canon.P.data):
            kw["P"] = self._mat(canon.P)
        if canon.A is not None and self._changed("A", canon.A.data):
            kw["A"] = self._mat(canon.A)
        if canon.G is not None and self._keep.size and self._changed("G", canon.G.data):
            kw["G"] = self._G(canon)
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
        y = np.array(r.y) if canon.m_eq else None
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
        return status, np.array(r.x), (y, z, zb), None, r.info.iter, st.name, dt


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


# --------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------

_PERSISTENT_CLASSES: dict[str, type[_PersistentBackend]] = {
    "proxqp": _ProxQPBackend,
    "osqp": _OSQPBackend,
    "piqp": _PIQPBackend,
}


def available_backends() -> list[str]:
    """Backend names usable here: the solvers qpsolvers found installed."""
    return sorted(qpsolvers.available_solvers)


def _unavailable(name: str, why: str) -> SolverUnavailableError:
    avail = available_backends()
    pip = _PIP_NAMES.get(name)
    hint = (
        f"install it with `pip install {pip}` (or `pip install qpsolvers[{name}]`)"
        if pip
        else "known solvers can be installed with e.g. `pip install proxsuite osqp piqp clarabel daqp`"
    )
    return SolverUnavailableError(
        f"QP backend {name!r} {why}; available backends: {', '.join(avail) or '(none)'}; {hint}"
    )


def make_backend(name: str, settings: QPSettings = QPSettings()) -> QPBackend:
    """A backend by name (see :func:`available_backends`).

    ``"proxqp"``, ``"osqp"``, ``"piqp"`` give persistent backends; any other
    installed qpsolvers solver, or ``"qpsolvers:<solver>"``, gives the generic
    rebuild-every-tick backend.
    """
    if not isinstance(name, str):
        raise _unavailable(repr(name), "is not a solver name")
    key = name.strip().lower()
    generic = key.startswith("qpsolvers:")
    solver = key.split(":", 1)[1] if generic else key
    if solver not in qpsolvers.available_solvers:
        raise _unavailable(solver, "is not installed" if solver in _PIP_NAMES else "is unknown")
    if not isinstance(settings, QPSettings):
        raise TypeError(f"settings must be a QPSettings, got {type(settings).__name__}")
    if not generic and solver in _PERSISTENT_CLASSES:
        return _PERSISTENT_CLASSES[solver](settings)
    return _GenericBackend(solver, settings, name=key)
