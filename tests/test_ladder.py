"""Ladders of runs (`acmpc_sims.ladder`): lines stop at their first fall, a run that raises is a row."""

from __future__ import annotations

import json
from pathlib import Path

from acmpc_sims.ladder import run_ladders


def _one_run(name: str, level: float) -> dict:
    if name == "crash" and level >= 2:
        raise TypeError("'NoneType' object is not subscriptable")
    return {"name": name, "level": level, "fell": name == "weak" and level >= 3}


def test_a_crashed_run_is_a_row_and_the_other_lines_go_on(tmp_path: Path) -> None:
    jsonl = tmp_path / "ladder.jsonl"
    rows = run_ladders([("crash",), ("weak",), ("strong",)], [1, 2, 3, 4], _one_run, jsonl, workers=1,
                       error_row=lambda line, level: {"name": line[0], "level": level})
    by = {n: [r for r in rows if r["name"] == n] for n in ("crash", "weak", "strong")}
    assert [r["level"] for r in by["crash"]] == [1, 2]
    assert by["crash"][-1]["fell"] and "TypeError" in by["crash"][-1]["error"]
    assert [r["level"] for r in by["weak"]] == [1, 2, 3] and by["weak"][-1]["fell"]
    assert [r["level"] for r in by["strong"]] == [1, 2, 3, 4] and not any(r["fell"] for r in by["strong"])
    written = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert sorted(map(json.dumps, written)) == sorted(map(json.dumps, rows))
