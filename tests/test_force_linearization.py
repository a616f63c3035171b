"""`mpc.force_linearization`: the forces the bilinear torque is linearised at (`AdaptiveMpcController`).

The algebra of the momentum-matched sums, and the claim it is there for: where the horizon's contact schedule
moves, one QP per tick lands within 1 % of the exact NLP's optimum (CasADi + IPOPT, `solvers/nlp_reference.py`)
far more often with the interpolated forces than with the shifted previous ones.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from acmpc.centroidal_sim import build_setup  # noqa: E402
from acmpc.config import load_scenario  # noqa: E402
from acmpc.exceptions import ConfigError  # noqa: E402
from acmpc.model import GRAVITY  # noqa: E402
from acmpc.mpc import FORCE_LINEARIZATIONS, MpcSettings  # noqa: E402
from nlp_gaps import one_qp_gaps  # noqa: E402


def _setup(mode: str, duration: float):
    sc = load_scenario(str(ROOT / "configs" / "walk_payload.toml"),
                       ["output.plots=false", "output.progress=false", f"duration_s={duration}", "solver.name=piqp",
                        f"mpc.force_linearization={mode}", "mpc.eta_memory=0"])
    return build_setup(sc)


def test_the_mode_is_validated() -> None:
    assert FORCE_LINEARIZATIONS == ("shifted", "momentum", "interpolated")
    with pytest.raises(ConfigError, match="force_linearization") as info:
        MpcSettings(force_linearization="exact")
    assert "interpolated" in str(info.value)


def test_momentum_forces_sum_to_the_plans_momentum_rate() -> None:
    """Each knot's forces over its active corners sum to dh/dt - m g - theta; the difference goes to the active
    corners in proportion to their normal forces (evenly where none carries any); an inactive corner stays at zero."""
    setup = _setup("momentum", 0.1)
    ctrl = setup.controller
    N, P, dt, m = ctrl.settings.horizon, ctrl.contacts.n_points, ctrl.settings.dt, ctrl.mass
    rng = np.random.default_rng(3)
    act = rng.random((N, P)) < 0.6
    act[:, 0] = True
    forces = rng.uniform(0.0, 200.0, (N, P, 3))
    forces[..., 2] = rng.uniform(0.0, 400.0, (N, P))
    forces[1, :, 2] = 0.0  # a knot whose corners carry nothing
    h_lin = rng.normal(scale=5.0, size=(N + 1, 3))

    class _Tick:
        theta_hat = np.array([3.0, -2.0, -60.0])

    out = ctrl._momentum_forces(forces, act, h_lin, _Tick())
    need = (h_lin[1:] - h_lin[:-1]) / dt - m * GRAVITY - _Tick.theta_hat
    need[-1] = need[-2]  # the shifted plan holds its last state
    for k in range(N):
        np.testing.assert_allclose(out[k][act[k]].sum(0), need[k], rtol=1e-12, atol=1e-9)
        assert np.all(out[k][~act[k]] == 0.0)
        fz = forces[k, act[k], 2]
        share = fz / fz.sum() if fz.sum() > 0 else np.full(fz.size, 1.0 / fz.size)
        np.testing.assert_allclose(out[k][act[k]] - forces[k][act[k]], np.outer(share, need[k] - forces[k][act[k]].sum(0)), atol=1e-9)


def _gaps_at_schedule_shifts(mode: str) -> np.ndarray:
    """The relative cost gap of one QP (made exactly feasible) to the NLP optimum, on the walking ticks of 1-5 s
    where a knot boundary passes (every 5th tick at 50 Hz with 0.1 s knots: the horizon's contact schedule moves)."""
    return one_qp_gaps(_setup(mode, 5.0), every=5)


@pytest.mark.slow
def test_interpolated_forces_close_the_gap_where_the_schedule_moves() -> None:
    """On the 40 ticks of 1-5 s of the centroidal payload walk where a knot boundary passes, one QP per tick lands
    within 1 % of IPOPT's optimum on 35 % of them with the shifted forces and on 72 % with the interpolated ones
    (measured 2026-12-25; median gap 1.6 % -> 0.07 %).  A contact that enters a knot got half the weight on top
    of the other foot's share; the interpolated forces' sums follow the plan's momentum."""
    nr = pytest.importorskip("acmpc_solvers.nlp_reference")
    if not nr.casadi_available():
        pytest.skip("casadi not installed (pip install 'casadi>=3.6')")
    shifted, interpolated = _gaps_at_schedule_shifts("shifted"), _gaps_at_schedule_shifts("interpolated")
    assert len(shifted) == len(interpolated) == 40
    assert np.all(shifted >= -1e-4) and np.all(interpolated >= -1e-4)  # a feasible plan costs no less than the optimum
    within_s, within_i = float(np.mean(shifted <= 0.01)), float(np.mean(interpolated <= 0.01))
    assert within_i >= 0.6 and within_i >= within_s + 0.25, (within_s, within_i)
    assert np.median(interpolated) <= 0.2 * np.median(shifted), (np.median(shifted), np.median(interpolated))
