"""Failure modes never take the controller down: each falls back, is counted, and the run goes on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from acmpc.centroidal_sim import build_setup, run_centroidal
from acmpc.config import load_scenario
from acmpc.qp import QPStatus
from fake_backends import StatusBackend

ROOT = Path(__file__).resolve().parents[1]


def stand(*overrides: str):
    return build_setup(load_scenario(ROOT / "configs" / "stand.toml", ["output.plots=false", *overrides]))


def test_infeasible_reports_fall_back() -> None:
    setup = stand("duration_s=1.0")
    setup.controller.backend = StatusBackend(QPStatus.INFEASIBLE)
    s = run_centroidal(setup)
    assert s["qp_failures"] == s["mpc_ticks"] == 50 and not s["fell"]
    assert s["fallback_by_status"] == {"infeasible": 50}


def test_backend_exception_is_a_failure_not_a_crash(monkeypatch) -> None:
    setup = stand("duration_s=1.0", "solver.name=piqp")
    backend = setup.controller.backend
    calls = {"n": 0}
    real = backend._run  # the persistent piqp path: raise inside the backend on every 3rd solve

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] % 3 == 0:
            raise RuntimeError("solver blew up")
        return real(*args, **kwargs)

    monkeypatch.setattr(backend, "_run", flaky)
    s = run_centroidal(setup)
    assert not s["fell"]
    assert 10 <= s["qp_failures"] <= 20, s["qp_failures"]  # one in three, fallen back to the shifted plan
    assert set(s["fallback_by_status"]) == {"failed"}


def test_nan_state_falls_back_and_recovers() -> None:
    setup = stand("duration_s=1.0")
    ctrl = setup.controller
    x = setup.x0.copy()
    good = ctrl.step(0.0, x)
    bad = x.copy()
    bad[4] = np.nan
    out = ctrl.step(0.02, bad)
    assert out.info.status == "invalid_state" and out.info.fallback
    assert np.all(np.isfinite(out.forces))
    np.testing.assert_allclose(out.forces.sum(0), good.forces.sum(0), rtol=0.2)  # the shifted previous plan
    again = ctrl.step(0.04, x)
    assert again.info.status == "solved" and ctrl.failures == 1


def test_over_budget_solves_fall_back() -> None:
    setup = stand("duration_s=1.0", "mpc.time_budget_ms=0.001")
    s = run_centroidal(setup)
    assert s["qp_failures"] == s["mpc_ticks"] and not s["fell"]
    assert s["fallback_by_status"] == {"over_budget": 50}


@pytest.mark.parametrize("value", ["-1.0", "\"fast\""])
def test_bad_time_budget_is_a_config_error(value: str) -> None:
    from acmpc.exceptions import ConfigError

    with pytest.raises(ConfigError, match="mpc.time_budget_ms"):
        load_scenario(ROOT / "configs" / "stand.toml", [f"mpc.time_budget_ms={value}"])


def test_force_cap_of_the_wrong_shape_is_a_clear_error() -> None:
    """A plant's force cap must have one entry >= 0 per contact point; a cap is honoured by the tick."""
    setup = stand("duration_s=1.0")
    ctrl = setup.controller
    n = ctrl.contacts.n_points
    with pytest.raises(ValueError, match=r"force_cap: expected 8 numbers"):
        ctrl.step(0.0, setup.x0.copy(), force_cap=np.full(4, 300.0))
    with pytest.raises(ValueError, match="force_cap"):
        ctrl.step(0.0, setup.x0.copy(), force_cap=np.full(n, -1.0))
    out = ctrl.step(0.0, setup.x0.copy(), force_cap=np.full(n, 150.0))
    assert out.info.status == "solved" and out.forces[:, 2].max() <= 150.0 + 1e-6


def test_fallback_forces_respect_the_force_cap() -> None:
    """A failed solve falls back to the spread weight, clipped to the tick's force cap like the QP's."""
    setup = stand("duration_s=1.0")
    ctrl = setup.controller
    ctrl.backend = StatusBackend(QPStatus.INFEASIBLE)
    n = ctrl.contacts.n_points
    free = ctrl.step(0.0, setup.x0.copy())
    assert free.info.fallback and free.forces[:, 2].max() > 100.0  # about a 1/8 of the weight per corner
    out = ctrl.step(0.02, setup.x0.copy(), force_cap=np.full(n, 100.0))
    assert out.info.fallback and out.forces[:, 2].max() <= 100.0 + 1e-9
