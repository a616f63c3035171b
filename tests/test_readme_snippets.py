"""The README's "Using it from your code" examples run as written (from the repository root)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _section_blocks() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Using it from your code", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def test_the_section_has_both_examples() -> None:
    assert len(_section_blocks()) == 2


def test_scenario_example_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    env: dict = {}
    exec(compile(_section_blocks()[0], "README.md", "exec"), env)
    assert env["summary"]["fell"] is False
    assert env["ctrl"].command.yaw_rate == pytest.approx(0.3)  # the replan took the new command


def test_standalone_qp_example_solves_for_the_payload(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    from acmpc.qp import QPStatus

    monkeypatch.chdir(ROOT)
    env: dict = {}
    exec(compile(_section_blocks()[1], "README.md", "exec"), env)
    assert env["result"].status is QPStatus.SOLVED
    net = env["plan"].forces[0].sum(axis=0)
    # standing still at the reference, the first knot's net force carries the weight and the estimated payload
    assert net[2] == pytest.approx(env["mass"] * 9.81 + 30.0, rel=1e-3)
    assert np.abs(net[:2]).max() < 1e-3
    assert "SOLVED" in capsys.readouterr().out
