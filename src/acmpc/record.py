"""Recording each tick's QP in the mpc_qpbenchmark ``.npz`` format (plus the tick's data).

One file per MPC tick, ``DIR/<prefix>_<tick:05d>.npz``, with dense float arrays
``P, q, G, h, A, b, lb, ub`` for ``min 1/2 x'Px + q'x s.t. Gx <= h, Ax = b,
lb <= x <= ub`` (infinite bounds kept as +-inf; no object arrays, so the files
load with ``allow_pickle=False``), the solution the run's backend returned
(``x_run``, NaN if it failed), scalar metadata (``meta_t``, ``meta_tick``,
``meta_status``, ``meta_solve_ms``) and the tick's inputs (``tick_*``,
``lin_*``: enough to rebuild the QP or the nonlinear problem it linearises).
"""

from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import qpsolvers

from .mpc import HorizonContacts, LimbTorque, Linearization, TickInput


def _dense(M) -> np.ndarray:
    if M is None:
        return np.zeros((0, 0))
    return M.toarray() if hasattr(M, "toarray") else np.asarray(M, float)


def save_problem(path: Path, problem: qpsolvers.Problem, **extra: np.ndarray) -> None:
    """Write a problem as plain dense arrays (loadable by `qpsolvers.Problem.load`)."""
    n = problem.q.size
    np.savez_compressed(
        path,
        P=_dense(problem.P),
        q=np.asarray(problem.q, float),
        G=_dense(problem.G) if problem.G is not None else np.zeros((0, n)),
        h=np.asarray(problem.h if problem.h is not None else np.zeros(0), float),
        A=_dense(problem.A) if problem.A is not None else np.zeros((0, n)),
        b=np.asarray(problem.b if problem.b is not None else np.zeros(0), float),
        lb=np.asarray(problem.lb if problem.lb is not None else np.full(n, -np.inf), float),
        ub=np.asarray(problem.ub if problem.ub is not None else np.full(n, np.inf), float),
        **extra,
    )


def load_problem(path: Path) -> qpsolvers.Problem:
    """Read a problem written by `save_problem` (or an mpc_qpbenchmark file)."""
    return qpsolvers.Problem.load(str(path))


def tick_arrays(tick: TickInput) -> dict[str, np.ndarray]:
    """The tick's inputs as plain arrays: ``tick_<field>``, ``tick_contacts_<field>`` (the HorizonContacts),
    ``tick_limb_torque_<field>`` (the joint-torque rows, if any); a field (or sub-field) that is None is left
    out (its default).  `tick_from_arrays` reads them back."""
    out: dict[str, np.ndarray] = {}
    for f in fields(tick):
        value = getattr(tick, f.name)
        if value is None:
            continue
        if f.name in ("contacts", "limb_torque"):
            for sub, arr in asdict(value).items():
                if arr is not None:
                    out[f"tick_{f.name}_{sub}"] = np.asarray(arr)
        else:
            out[f"tick_{f.name}"] = np.asarray(value)
    return out


def tick_from_arrays(z) -> TickInput:
    """The TickInput of arrays written by `tick_arrays` (a mapping, e.g. an open ``.npz``)."""
    files = list(z.keys()) if hasattr(z, "keys") else list(z.files)

    def group(prefix: str) -> dict[str, np.ndarray]:
        return {k[len(prefix):]: z[k] for k in files if k.startswith(prefix)}

    con = HorizonContacts(**group("tick_contacts_"))
    limb = group("tick_limb_torque_")
    plain = {k: v for k, v in group("tick_").items() if not k.startswith(("contacts_", "limb_torque_"))}
    return TickInput(contacts=con, limb_torque=LimbTorque(**limb) if limb else None, **plain)


class QPRecorder:
    """Saves every tick's QP (as solved) to ``out_dir``."""

    def __init__(self, out_dir: Path, prefix: str = "tick", every: int = 1):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.every = max(1, int(every))
        self.count = 0
        self.saved = 0

    def __call__(self, t: float, tick: TickInput, lin: Linearization, problem: qpsolvers.Problem, x: np.ndarray | None, status: str, solve_ms: float) -> None:
        k = self.count
        self.count += 1
        if k % self.every:
            return
        extra: dict[str, np.ndarray] = {
            "x_run": np.asarray(x, float) if x is not None else np.full(problem.q.size, np.nan),
            "meta_t": np.asarray(t, float),
            "meta_tick": np.asarray(k),
            "meta_status": np.asarray(status),
            "meta_solve_ms": np.asarray(solve_ms, float),
        }
        extra.update(tick_arrays(tick))
        for name, value in asdict(lin).items():
            extra[f"lin_{name}"] = np.asarray(value)
        save_problem(self.out_dir / f"{self.prefix}_{k:05d}.npz", problem, **extra)
        self.saved += 1
