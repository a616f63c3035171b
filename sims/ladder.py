"""Ladders of runs: each line (a controller and a case) raises one level at a time until the first fall.

Lines run side by side, their runs in worker processes; every finished run is appended to a
JSON-lines file at once, so an interrupted ladder keeps what it measured.  A run that raises is a row
too (``error``: the exception, counted as a fall: its line stops there), so one crash does not lose
the other lines.
"""

from __future__ import annotations

import json
import threading
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Sequence


def run_ladders(
    lines: Sequence[tuple],
    levels: Sequence[float],
    one_run: Callable[..., dict[str, Any]],
    jsonl: Path,
    workers: int = 2,
    describe: Callable[[dict[str, Any]], str] = lambda r: json.dumps(r),
    error_row: Callable[[tuple, float], dict[str, Any]] = lambda line, level: {"line": list(line), "level": level},
) -> list[dict[str, Any]]:
    """``one_run(*line, level)`` for each line and level in order, a line stopping at its first
    ``fell``; rows in line order (each line's levels in order), also written to ``jsonl``.  A run that
    raises gives ``{**error_row(line, level), "fell": True, "error": "<type>: <message>"}``."""
    lock = threading.Lock()
    jsonl.parent.mkdir(parents=True, exist_ok=True)
    with open(jsonl, "w") as partial, ProcessPoolExecutor(max_workers=workers) as pool:

        def run_line(line: tuple) -> list[dict[str, Any]]:
            out = []
            for level in levels:
                try:
                    r = pool.submit(one_run, *line, level).result()
                    text = None
                except Exception as exc:  # noqa: BLE001 - a crashed run is a measured outcome, reported
                    r = {**error_row(line, level), "fell": True, "error": f"{type(exc).__name__}: {exc}"}
                    text = f"{line} {level:g}: run failed: {r['error']}"
                out.append(r)
                with lock:
                    partial.write(json.dumps(r) + "\n")
                    partial.flush()
                    print(text or describe(r), flush=True)
                if r["fell"]:
                    break
            return out

        with ThreadPoolExecutor(max_workers=max(1, len(lines))) as threads:
            return [r for out in threads.map(run_line, lines) for r in out]
