"""PyBullet closed loop (short): stand with a payload, two steps, forces realised, CLI with video."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from acmpc.config import load_scenario  # noqa: E402
from sims.pybullet_loop import build_pybullet, run_pybullet  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
G = 9.81


@pytest.fixture(scope="module")
def box_two_steps(tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("pb")
    sc = load_scenario(
        ROOT / "configs" / "pybullet" / "walk_payload.toml",
        ["walk.n_steps=2", "walk.initial_stand_s=2.0", "walk.final_stand_s=1.0", "output.plots=false"],
    )
    return run_pybullet(build_pybullet(sc), out, video=False), out


def test_stand_then_two_steps_with_a_box(box_two_steps) -> None:
    s, _ = box_two_steps
    assert s["sim"] == "pybullet"
    assert not s["fell"], s
    assert s["qp_failures"] == 0 and s["wbc_failures"] == 0
    assert s["touchdowns"] == [1, 1]
    assert s["distance_m"] > 0.1
    assert s["theta_rel_err"] <= 0.1, s["theta_rel_err"]  # the box's weight, estimated through the arms
    assert s["com_height_err_final_m"] <= 0.005


def test_held_adaptation_is_logged_and_counted(box_two_steps) -> None:
    s, out = box_two_steps
    log = np.load(out / "log.npz")
    assert s["adaptation_held_ticks"] == int(np.sum(log["adapted"] == 0.0))
    # held ticks keep theta_hat exactly
    held = np.flatnonzero(log["adapted"][1:] == 0.0) + 1
    assert np.array_equal(log["theta_hat"][held], log["theta_hat"][held - 1])


@pytest.mark.slow
def test_push_in_single_support_with_front_load_setup() -> None:
    """Campaign seed 1 trial 8 (front-load set-up, 0 kg, a 70 N push at 5.2 s in single support):
    the adaptive MPC fell when theta_hat kept integrating while the arms' torques were at their
    limits (wind-up); with the adaptation held on saturated ticks it walks on."""
    from acmpc.campaign import CampaignSpec, trial_overrides, trial_specs

    spec = next(
        s for s in trial_specs(CampaignSpec(config=str(ROOT / "configs/pybullet/walk.toml"), trials=9, sim="pybullet", seed=1,
                                            kinds=("front",), fractions=(0.0,), controllers=("adaptive",), overrides=("walk.n_steps=6",),
                                            body_mass_kg=90.27))
        if s["trial"] == 8
    )
    sc = load_scenario(spec["config"], trial_overrides(spec))
    assert abs(np.linalg.norm(sc.push.force) - 69.7) < 0.1
    s = run_pybullet(build_pybullet(sc), None, video=False)
    assert not s["fell"], s
    assert s["adaptation_held_ticks"] > 0


def test_stance_contact_forces_match_the_mpc(box_two_steps) -> None:
    """In double support the ground forces PyBullet reports sum to the MPC's within 3 % of the weight carried."""
    s, out = box_two_steps
    log = np.load(out / "log.npz")
    t = log["t"]
    both = (log["active"][:, :4].any(1)) & (log["active"][:, 4:].any(1)) & (t >= 0.5)
    measured = log["foot_force_left"][both] + log["foot_force_right"][both]
    asked = log["mpc_force_left"][both] + log["mpc_force_right"][both]
    weight = (s["mass_kg"] + s["payload_mass_kg"]) * G
    err = np.linalg.norm(measured - asked, axis=1)
    assert np.median(err) <= 0.03 * weight, (np.median(err), weight)
    assert np.percentile(err, 90) <= 0.08 * weight, (np.percentile(err, 90), weight)


def test_cli_pybullet_writes_video(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "acmpc.cli", "run", str(ROOT / "configs" / "pybullet" / "stand.toml"), "--set", "duration_s=0.5", "--out", str(tmp_path), "--no-plots"],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "video.gif").stat().st_size > 1000
    assert (tmp_path / "summary.json").exists()
