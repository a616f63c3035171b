"""SIGTERM and SIGINT during `acmpc run` and `acmpc campaign` leave their logs (tests send the signals)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _default_signals() -> None:
    # a shell starting a job in the background (``cmd &``, as CI runners may) sets SIGINT to
    # "ignore", which the child inherits and Python then keeps: give the child the default handler
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "acmpc.cli", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_signals)


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout, f"{path} never appeared"
        time.sleep(0.2)


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signalled_run_writes_its_partial_log(tmp_path: Path, sig: int, code: int) -> None:
    """A long centroidal run stopped mid-way: exit status 128 + signal, log.npz and summary.json with partial = true."""
    out = tmp_path / "run"
    proc = _start(["run", str(ROOT / "configs" / "walk.toml"), "--set", "walk.n_steps=200", "--out", str(out), "--no-plots"])
    time.sleep(6.0)  # imports and a few hundred ticks
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    s = json.loads((out / "summary.json").read_text())
    assert s["partial"] is True and s["mpc_ticks"] > 0
    log = np.load(out / "log.npz")
    assert len(log["t"]) == s["mpc_ticks"]


@pytest.mark.slow
def test_a_terminated_campaign_keeps_its_trials_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "camp"
    args = ["campaign", str(ROOT / "configs" / "walk.toml"), "--trials", "4", "--kinds", "box", "--fractions", "0,0.1",
            "--controllers", "nominal", "--sim", "centroidal", "--set", "walk.n_steps=2", "--workers", "1", "--no-progress",
            "--out", str(out)]
    proc = _start(args)
    jsonl = out / "trials.jsonl"
    _wait_for(jsonl, proc)
    t0 = time.time()
    while not jsonl.read_text().strip() and time.time() - t0 < 120:  # at least one trial finished
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    done = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
    assert 1 <= len(done) < 8
    resumed = subprocess.run([sys.executable, "-m", "acmpc.cli", *args, "--resume"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    allrec = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
    keys = {(r["trial"], r["fraction"]) for r in allrec}
    assert len(allrec) == 8 and len(keys) == 8


def test_a_run_stopped_inside_a_tick_record_keeps_whole_ticks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A signal can land between two of a tick record's appends (CI saw it: 'status' one row longer than the rest,
    and the partial summary failed).  Stopped there on purpose: the run still writes its log and summary, with the
    half-written tick dropped and every tick array of one length."""
    from acmpc.centroidal_sim import build_setup, run_centroidal
    from acmpc.config import load_scenario
    from acmpc.runlog import RunLog

    sc = load_scenario(str(ROOT / "configs" / "walk_payload.toml"), ["output.plots=false", "output.progress=false", "duration_s=2.0"])
    setup = build_setup(sc)
    plain = RunLog.record
    calls = {"ticks": 0}

    def record(self, **values):
        if "eta_form" not in values:
            return plain(self, **values)
        calls["ticks"] += 1
        if calls["ticks"] < 30:
            return plain(self, **values)
        keys = list(values)
        plain(self, **{k: values[k] for k in keys[:12]})  # half the tick, then the "signal"
        raise KeyboardInterrupt

    monkeypatch.setattr(RunLog, "record", record)
    with pytest.raises(KeyboardInterrupt):
        run_centroidal(setup, tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["partial"] and summary["mpc_ticks"] == 29 and "KeyboardInterrupt" in summary["error"]
    log = np.load(tmp_path / "log.npz")
    for key in ("t", "com", "status", "eta_form", "eta_margin", "tick_ms"):
        assert len(log[key]) == 29, (key, len(log[key]))


def test_a_plant_that_fails_to_finish_still_leaves_the_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The plant's last figures (video, its summary fields) come after the loop; if they fail, the run's log and
    summary are written anyway, with the error named, and the run still fails."""
    from acmpc import centroidal_sim
    from acmpc.config import load_scenario

    def broken(self, summary, wall_s, out_dir):
        raise RuntimeError("no video today")

    monkeypatch.setattr(centroidal_sim.CentroidalPlant, "finish", broken)
    sc = load_scenario(str(ROOT / "configs" / "walk_payload.toml"), ["output.plots=false", "output.progress=false", "duration_s=0.5"])
    with pytest.raises(RuntimeError, match="no video today"):
        centroidal_sim.run_centroidal(centroidal_sim.build_setup(sc), tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["finish_error"] == "RuntimeError: no video today" and summary["mpc_ticks"] == 25
    assert (tmp_path / "log.npz").exists()


def test_saturation_counts_survive_a_half_written_tick() -> None:
    """The PyBullet plant's saturation count reads two per-tick lists; a run stopped between their appends leaves one
    longer, and the count uses the ticks both have."""
    pytest.importorskip("pybullet")
    from acmpc.runlog import RunLog
    from acmpc_sims.pybullet_loop import _saturation

    log = RunLog(meta={})
    for r, j in ((0.99, 1), (0.5, 0), (0.98, 1)):
        log.record(torque_ratio_max=r, torque_ratio_argmax=j)
    log.record(torque_ratio_max=0.99)  # the tick the signal cut
    assert _saturation(log, ["hip", "knee"]) == {"knee": 2}
