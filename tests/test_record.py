"""Recorded QPs load without pickles and reproduce the solution the run used."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from acmpc.centroidal_sim import build_setup, run_centroidal
from acmpc.config import load_scenario
from acmpc.qp import QPSettings, make_backend
from acmpc.record import QPRecorder, load_problem

ROOT = Path(__file__).resolve().parents[1]


def test_recorded_ticks_reload_and_resolve(tmp_path: Path) -> None:
    setup = build_setup(load_scenario(ROOT / "configs" / "walk_payload.toml", ["duration_s=0.2", "output.plots=false"]))
    setup.controller.recorder = QPRecorder(tmp_path)
    run_centroidal(setup)
    files = sorted(tmp_path.glob("tick_*.npz"))
    assert len(files) == 10
    data = np.load(files[3], allow_pickle=False)  # no object arrays anywhere
    for key in ("P", "q", "G", "h", "A", "b", "lb", "ub", "x_run", "tick_x0", "lin_com"):
        assert data[key].dtype != object, key
    problem = load_problem(files[3])
    ref = make_backend("clarabel", QPSettings(eps_abs=1e-9)).solve(problem)
    assert ref.status.value == "solved"
    scale = max(1.0, np.abs(ref.x).max())
    assert np.max(np.abs(ref.x - data["x_run"])) <= 1e-3 * scale
