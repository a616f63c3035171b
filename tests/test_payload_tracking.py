"""`sims/payload_tracking.py`: the changes of a load found in a log and the estimate's errors around them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from acmpc_sims.payload_tracking import changes, main, tracking


def _run(tmp_path: Path) -> Path:
    """A synthetic 50 Hz log: 100 N carried, put down over 1 s from 2 s, dropped back on at 6 s; the
    estimate follows 0.2 s late (a 20 N error during the ramp)."""
    t = np.arange(0.0, 9.0, 0.02)
    share = np.clip(1.0 - (t - 2.0), 0.0, 1.0) + (t >= 6.0)
    true = np.zeros((len(t), 3))
    true[:, 2] = -100.0 * share
    late = np.clip(1.0 - (t - 2.2), 0.0, 1.0) + (t >= 6.2)
    hat = np.zeros_like(true)
    hat[:, 2] = -100.0 * late
    com = np.zeros((len(t), 3))
    com[:, 2] = 0.9 + 0.01 * ((t > 6.0) & (t < 6.5))  # 10 mm up just after the drop
    com_ref = np.zeros_like(com)
    com_ref[:, 2] = 0.9
    run = tmp_path / "run"
    run.mkdir()
    np.savez(run / "log.npz", t=t, theta_true=true, theta_hat=hat, com=com, com_ref=com_ref)
    (run / "summary.json").write_text(json.dumps(dict(robot="talos", fell=False, theta_err_N=0.0, com_height_err_final_m=0.0,
                                                      qp_failures=0, wbc_failures=0, adaptation_held_ticks=0)))
    return run


def test_changes_and_their_errors(tmp_path: Path) -> None:
    run = _run(tmp_path)
    a = np.load(run / "log.npz")
    found = changes(a["t"], a["theta_true"][:, 2])
    assert [(round(a["t"][i], 2), round(a["t"][j], 2)) for i, j in found] == [(2.0, 3.0), (5.98, 6.0)]
    r = tracking(run)
    put, drop = r["changes"]
    assert put["change_N"] == 100.0 and drop["change_N"] == -100.0
    assert abs(put["err_peak_N"] - 20.0) < 1e-6 and put["err_settled_N"] == 0.0  # 0.2 s late on a 100 N/s ramp
    assert drop["err_peak_N"] == 100.0 and drop["err_settled_N"] == 0.0  # the step: the whole load, 0.2 s
    assert abs(drop["height_err_peak_mm"] - 10.0) < 1e-6 and put["height_err_peak_mm"] == 0.0
    out = tmp_path / "changes.json"
    assert main([str(run), "--json", str(out)]) == 0
    assert json.loads(out.read_text())[0]["changes"] == r["changes"]
    assert main([str(tmp_path / "missing")]) == 2
