"""Backend names: which are installed, which are persistent, and `make_backend`."""

from __future__ import annotations

import qpsolvers

from ..exceptions import SolverUnavailableError
from .backend import QPBackend, _PersistentBackend
from .generic_backend import _GenericBackend
from .osqp_backend import _OSQPBackend
from .piqp_backend import _PIQPBackend
from .proxqp_backend import _ProxQPBackend
from .types import QPSettings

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
