"""QP status, result and settings: what every backend returns and takes."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from ..exceptions import ConfigError

# piqp's sparse KKT solvers (piqp.KKTSolver)
KKT_SOLVERS = ("sparse_ldlt", "sparse_ldlt_eq_cond", "sparse_ldlt_ineq_cond", "sparse_ldlt_cond", "sparse_multistage")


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
    # piqp's sparse KKT solver ("sparse_multistage" exploits a problem whose variables come stage by
    # stage, as the MPC's do); other backends ignore it
    kkt_solver: str = "sparse_ldlt"
    # persistent backends: solver objects kept, one per sparsity pattern, so that a pattern that comes back
    # (a walk's contact schedules recur every step) is updated in place instead of set up again; 1: the last only
    pattern_pool: int = 16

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
        if self.kkt_solver not in KKT_SOLVERS:
            raise bad("kkt_solver", f"got {self.kkt_solver!r}, allowed: {', '.join(KKT_SOLVERS)}")
        if isinstance(self.pattern_pool, bool) or not isinstance(self.pattern_pool, int) or self.pattern_pool < 1:
            raise bad("pattern_pool", f"must be an integer >= 1, got {self.pattern_pool!r}")
