"""The built wheel stands alone: installed outside the repository it runs a centroidal and a PyBullet config."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_installed_outside_the_repo_runs_both_simulators(tmp_path: Path) -> None:
    wheels = tmp_path / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(ROOT)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = wheels.glob("acmpc-*.whl")
    tops = {name.split("/")[0] for name in zipfile.ZipFile(wheel).namelist()}
    # the project's own names only: no generic top-level `sims` or `solvers`
    assert {"acmpc", "acmpc_sims", "acmpc_solvers"} <= tops and not tops & {"sims", "solvers", "tests"}, tops
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    work = tmp_path / "user"
    work.mkdir()
    shutil.copy(ROOT / "configs" / "walk_payload.toml", work)
    shutil.copy(ROOT / "configs" / "pybullet" / "laikago_trot.toml", work)
    env = {**os.environ, "PYTHONPATH": str(target)}  # ahead of the repository's editable install
    where = subprocess.run([sys.executable, "-c", "import acmpc, acmpc_sims; print(acmpc.__file__); print(acmpc_sims.__file__)"],
                           capture_output=True, text=True, cwd=work, env=env, timeout=120)
    assert all(Path(p).is_relative_to(target) for p in where.stdout.split()), where.stdout
    for config, sim in (("walk_payload.toml", "centroidal"), ("laikago_trot.toml", "pybullet")):
        r = subprocess.run([sys.executable, "-m", "acmpc.cli", "run", config, "--set", "walk.n_steps=2", "--no-plots", "--no-video",
                            "--out", f"out_{sim}"], capture_output=True, text=True, cwd=work, env=env, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        summary = json.loads((work / f"out_{sim}" / "summary.json").read_text())
        assert summary["sim"] == sim and not summary["fell"]
