"""`sims/wbc_replay.py`: replaying recorded whole-body QP calls with changed settings."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_wbc_replay_reproduces_the_run(capsys) -> None:
    """`sims/wbc_replay.py`: the shipped column equals the run (it raises otherwise); a variant prints."""
    pytest.importorskip("pybullet")
    from acmpc_sims.wbc_replay import main

    assert main([str(ROOT / "configs/pybullet/stand.toml"), "--set", "duration_s=0.3", "--window", "0.1,0.2",
                 "--every-ms", "50", "--axis", "2", "--variant", "notorso:w_torso=0,w_pelvis=0"]) == 0
    out = capsys.readouterr().out
    assert "| 0.10 |" in out and "notorso left" in out
