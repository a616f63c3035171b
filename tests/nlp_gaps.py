"""One QP per tick against the exact NLP on a centroidal run's own ticks (the slow gap tests share it)."""

from __future__ import annotations

import numpy as np
import pytest

from acmpc.centroidal_sim import run_centroidal
from acmpc.qp import QPSettings, make_backend


def one_qp_gaps(setup, every: int, t0: float = 1.0, t1: float = 5.0) -> np.ndarray:
    """Run ``setup`` and return the relative cost gap of one QP (made exactly feasible) to the NLP optimum
    (CasADi + IPOPT) on every ``every``-th recorded tick with t0 <= t < t1 [s]."""
    nr = pytest.importorskip("acmpc_solvers.nlp_reference")
    seen = []
    setup.controller.recorder = lambda t, tick, lin, problem, x, status, ms: seen.append((t, tick, lin))
    summary = run_centroidal(setup)
    assert not summary["fell"] and summary["qp_failures"] == 0
    qp = setup.controller.qp
    backend = make_backend("piqp", QPSettings(eps_abs=1e-6))
    gaps = []
    for i, (t, tick, lin) in enumerate(seen):
        if not t0 <= t < t1 or i % every:
            continue
        nlp = nr.TickNlp(qp, tick, lin)
        res = nlp.solve(nr.pack_linearization(qp, tick, lin))
        assert res.success, res.status
        red = qp.build(tick, lin)
        r = backend.solve(red.problem)
        assert r.ok
        z = nr.exact_rollout(qp, tick, red.expand(r.x))
        gaps.append((nr.true_cost(qp, tick, z, nlp.full) - res.cost) / abs(res.cost))
    return np.array(gaps)
