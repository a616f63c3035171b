"""The backend base classes: `QPBackend` (checks, timing, the residual test) and the persistent (setup once, update) base."""

from __future__ import annotations

import abc
import time
from typing import Any

import numpy as np
import qpsolvers

from .canonical import _Canon, _copy_key, _exc_text, _key_digest, _keys_equal
from .types import QPResult, QPSettings, QPStatus


# --------------------------------------------------------------------------
# Backend base class
# --------------------------------------------------------------------------


class QPBackend(abc.ABC):
    """One QP solver.  ``solve`` never raises; ``reset`` drops any state."""

    name: str = "?"
    persistent: bool = False
    prepares: bool = False  # does `prepare` set solvers up ahead (piqp)
    uses_initvals: bool = True  # does ``solve`` use its initial guess (a caller may skip building one if not)

    def __init__(self, settings: QPSettings = QPSettings()):
        self.settings = settings

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, settings={self.settings!r})"

    def solve(self, problem: qpsolvers.Problem, initvals: np.ndarray | None = None, pattern: bytes | None = None) -> QPResult:
        """Solve ``problem`` (never raises).  ``pattern``: a token the caller guarantees to be equal only
        for problems whose P, A and G have the same sparsity patterns (e.g. the MPC's contact schedule,
        `acmpc.mpc.ReducedQP.pattern`); persistent backends then compare it instead of the index arrays."""
        t0 = time.perf_counter()
        try:
            canon = _Canon(problem)
            canon.pattern = pattern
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

    def prepare(self, problem: qpsolvers.Problem, pattern: bytes | None = None) -> bool:
        """Set up the solver of ``problem``'s sparsity pattern ahead of its first solve (a backend that keeps
        solvers per pattern; see `_PersistentBackend.prepare`).  True if a solver was set up now; this base
        class keeps nothing and returns False."""
        return False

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
    """Setup once per pattern, then update values in place.

    Up to ``settings.pattern_pool`` patterns are kept, each with its solver
    object and warm start: a pattern seen before is updated, not set up again.
    """

    persistent = True
    uses_dense = False  # does this backend honour settings.dense
    # `prepare` is offered only where the first update of a prepared solver leaves it as a setup on that
    # tick's values would (the subclass's `_update` handles ``self._fresh``): piqp
    _pattern_attrs: tuple[str, ...] = ()  # the subclass's per-pattern attributes (made by `_setup`)
    _BASE_ATTRS = ("_solver", "_key", "_last", "_x", "_warm", "_fresh")

    def __init__(self, settings: QPSettings = QPSettings()):
        super().__init__(settings)
        self.n_setups = 0  # number of (re-)creations of the solver object
        self.n_updates = 0  # number of in-place updates
        self.n_pool_hits = 0  # updates of a pattern kept from before the last pattern change
        self.n_prepared = 0  # solvers set up ahead of their first solve (`prepare`)
        self.reset()

    def reset(self) -> None:
        self._pool: dict[bytes, dict[str, Any]] = {}  # pattern digest -> saved attributes (insertion = age)
        self._pinned: set[bytes] = set()  # prepared patterns: kept in the pool beyond pattern_pool
        self._digest: bytes | None = None
        self._forget_current()

    def _forget_current(self) -> None:
        self._solver: Any = None
        self._key: tuple | None = None
        self._last: dict[str, np.ndarray] = {}
        self._x: np.ndarray | None = None  # last good primal
        self._warm: Any = None  # last good duals, solver layout
        self._fresh = False  # set up by `prepare` on other values: its first update writes every value

    def prepare(self, problem: qpsolvers.Problem, pattern: bytes | None = None) -> bool:
        """Set up the solver of ``problem``'s pattern now and keep it in the pool (pinned: it does not count
        against ``pattern_pool``), without touching the current one.  The values of ``problem`` only have to
        have the pattern (and the finite bounds and rows) of the problems to come; the first solve of the
        pattern then writes every value (and a scaling computed from them), as a setup on that tick's values
        would.  A real-time loop calls this before it starts, for every pattern it knows it will meet (the
        MPC: `AdaptiveMpcController.prepare_patterns`).  True if a solver was set up now; False if the
        pattern was there already, the backend does not prepare, or the problem is not valid."""
        if not self.prepares:
            return False
        try:
            canon = _Canon(problem)
            canon.pattern = pattern
            if canon.data_error() is not None:
                return False
            key = canon.key(with_pattern=not self._dense)
            digest = _key_digest(key)
            if digest == self._digest or digest in self._pool:
                return False
        except Exception:  # noqa: BLE001 - preparing is an optimisation: the solve sets up what is missing
            return False
        attrs = self._BASE_ATTRS + self._pattern_attrs
        current = {a: getattr(self, a, None) for a in attrs}
        try:
            self._forget_current()
            self._setup(canon)
            self._key = _copy_key(key)
            self._fresh = True
            self._pool[digest] = {a: getattr(self, a, None) for a in attrs}
            self._pinned.add(digest)
            self.n_prepared += 1
            return True
        except Exception:  # noqa: BLE001 - as above
            return False
        finally:  # the current pattern's solver stays current, whatever happened
            for a, v in current.items():
                setattr(self, a, v)

    def _switch_pattern(self, digest: bytes) -> bool:
        """Park the current pattern's solver in the pool and bring back ``digest``'s; True if it was there."""
        attrs = self._BASE_ATTRS + self._pattern_attrs
        saved = self._pool.pop(digest, None)
        if self._solver is not None and self._digest is not None and self._digest != digest:
            self._pool[self._digest] = {a: getattr(self, a, None) for a in attrs}
            pinned = len(self._pinned.intersection(self._pool))
            while len(self._pool) > max(self.settings.pattern_pool - 1, 0) + pinned:
                victim = next((d for d in self._pool if d not in self._pinned), None)
                if victim is None:
                    break
                self._pool.pop(victim)  # the least recently used that was not prepared
        self._digest = digest
        if saved is None:
            self._forget_current()
            return False
        for a, v in saved.items():
            setattr(self, a, v)
        return True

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
            if self._switch_pattern(_key_digest(key)) and _keys_equal(key, self._key):
                self._update(canon)
                self.n_updates += 1
                self.n_pool_hits += 1
                how = "update, pattern kept"
            else:
                self._forget_current()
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
