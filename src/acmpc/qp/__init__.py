"""Pluggable convex-QP backends: one QP per control tick, never raising.

One module per backend, as qpsolvers does: `proxqp_backend`, `osqp_backend`,
`piqp_backend`, `generic_backend` (any other qpsolvers solver); `types`
(status, result, settings), `canonical` (the checked canonical problem),
`backend` (the base classes), `registry` (`make_backend`).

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

from .canonical import residual_scale
from .registry import PERSISTENT_BACKENDS, available_backends, make_backend
from .backend import QPBackend
from .types import KKT_SOLVERS, QPResult, QPSettings, QPStatus

__all__ = [
    "KKT_SOLVERS",
    "PERSISTENT_BACKENDS",
    "QPBackend",
    "QPResult",
    "QPSettings",
    "QPStatus",
    "available_backends",
    "make_backend",
    "residual_scale",
]
