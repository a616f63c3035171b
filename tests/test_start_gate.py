"""Starting the walk once the payload estimate has settled (`controller.start_when_settled`)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from acmpc.centroidal_sim import build_setup, run_centroidal
from acmpc.config import load_scenario
from acmpc.controller import StartSettings
from acmpc.exceptions import ConfigError
from acmpc.planning import TrotGeometry, plan_trot, replan_trot

from test_planning import QUAD_FEET, TROT_CMD

ROOT = Path(__file__).resolve().parents[1]
QUIET = ["output.plots=false", "output.progress=false"]


def _run(config: str, *overrides: str, out: Path | None = None) -> tuple[dict, object]:
    setup = build_setup(load_scenario(ROOT / "configs" / config, [*QUIET, *overrides]))
    return run_centroidal(setup, out), setup


def test_the_walk_waits_for_the_estimate_of_an_unknown_payload(tmp_path: Path) -> None:
    """A 15 kg box from t = 0: the estimate is still moving at the planned lift-off, so the walk starts
    later, after theta_hat has stayed within 2 % of the weight for 0.4 s; the run is longer by the delay
    and the whole walk is still walked."""
    s0, setup0 = _run("walk_payload.toml")
    s1, setup1 = _run("walk_payload.toml", "controller.start_when_settled=true", out=tmp_path)
    ctrl, st = setup1.controller, setup1.controller.start
    lift0 = setup0.controller.plan.stepping_interval()[0]
    lift1 = ctrl.plan.stepping_interval()[0]
    assert s1["start_delay_s"] > 0.2 and lift1 == pytest.approx(lift0 + s1["start_delay_s"], abs=1e-6)
    assert s1["start_settled_s"] is not None and s1["start_settled_s"] < lift1 <= s1["start_settled_s"] + st.lead_s + st.chunk_s + 1e-6
    assert s1["duration_s"] == pytest.approx(s0["duration_s"] + s1["start_delay_s"], abs=0.01)
    assert not s1["fell"] and s1["theta_rel_err"] < 0.01
    assert [r["reason"] for r in s1["replans"]] == ["settle"] * len(s1["replans"])
    # the estimate did settle by the time the walk was let go: theta_hat over the window before it
    log = np.load(tmp_path / "log.npz")
    t, th = log["t"], log["theta_hat"]
    win = (t > s1["start_settled_s"] - st.window_s + 1e-6) & (t <= s1["start_settled_s"] + 1e-6)
    assert np.ptp(th[win], axis=0).max() <= st.tol_weight * setup1.robot.mass * 9.81
    before = t < s1["start_settled_s"] - st.window_s
    assert np.ptp(th[before], axis=0).max() > st.tol_weight * setup1.robot.mass * 9.81  # it was moving before
    # the same walk, later: every footstep keeps its place and is shifted by the delay
    assert len(setup0.controller.plan.footsteps) == len(ctrl.plan.footsteps)
    for a, b in zip(setup0.controller.plan.footsteps, ctrl.plan.footsteps):
        assert a.foot == b.foot
        np.testing.assert_allclose(a.position, b.position, atol=1e-9)
        if a.t_start > 0:
            assert b.t_start == pytest.approx(a.t_start + s1["start_delay_s"], abs=1e-6)
    assert json.loads((tmp_path / "summary.json").read_text())["start_delay_s"] == s1["start_delay_s"]


def test_a_push_timed_on_the_walk_moves_with_it(tmp_path: Path) -> None:
    """``push.walk_phase``: the push keeps its place in the postponed walk (theta_true shows it there)."""
    push = ["push.force=[0, 40, 0]", "push.duration_s=0.2", "push.walk_phase=0.3", "walk.n_steps=4"]
    s0, setup0 = _run("walk_payload.toml", *push)
    s1, setup1 = _run("walk_payload.toml", *push, "controller.start_when_settled=true", out=tmp_path)
    assert s1["start_delay_s"] > 0.2
    assert setup1.push_start_s == pytest.approx(setup0.push_start_s + s1["start_delay_s"], abs=1e-9)
    log = np.load(tmp_path / "log.npz")
    on = log["t"][np.abs(log["theta_true"][:, 1]) > 1.0]
    assert on.min() == pytest.approx(setup1.push_start_s, abs=0.021) and on.max() < setup1.push_start_s + 0.2
    assert not s1["fell"]


def test_a_settled_estimate_leaves_the_run_as_it_was(tmp_path: Path) -> None:
    """No payload: theta_hat stays put, the gate opens before the planned lift-off and nothing changes."""
    s0, _ = _run("walk.toml", "walk.n_steps=4", out=tmp_path / "off")
    s1, _ = _run("walk.toml", "walk.n_steps=4", "controller.start_when_settled=true", out=tmp_path / "on")
    assert s1["start_delay_s"] == 0.0 and s1["start_settled_s"] is not None and "replans" not in s1
    a, b = np.load(tmp_path / "off" / "log.npz"), np.load(tmp_path / "on" / "log.npz")
    for key in ("com", "forces", "theta_hat"):
        np.testing.assert_array_equal(a[key], b[key])


def test_the_wait_ends_after_max_wait_s() -> None:
    """An estimate that never counts as settled (tolerance 1e-9 of the weight): the walk starts
    settle_max_wait_s late, and stands."""
    s, setup = _run("walk_payload.toml", "controller.start_when_settled=true", "controller.settle_tol_weight=1e-9",
                    "controller.settle_max_wait_s=0.5", "walk.n_steps=4")
    assert s["start_settled_s"] is None and s["start_delay_s"] == pytest.approx(0.5, abs=1e-9)
    assert not s["fell"]


def test_a_trot_restarts_from_the_stand_when_asked() -> None:
    """All four feet down before the first lift-off: by default a replan keeps the old plan's lift-off;
    with ``restart`` the first lift-off is ``initial_stand_s`` after t, and the steps are the same."""
    plan, ref = plan_trot(TROT_CMD, QUAD_FEET, 0.42)
    lift = plan.stepping_interval()[0]
    t = 0.5 * lift
    geo = TrotGeometry(QUAD_FEET, 0.42)
    kept, _ = replan_trot(plan, ref, t, TROT_CMD, geo)
    assert kept.stepping_interval()[0] == pytest.approx(lift)
    later, _ = replan_trot(plan, ref, t, dataclasses.replace(TROT_CMD, initial_stand_s=1.25), geo, restart=True)
    assert later.stepping_interval()[0] == pytest.approx(t + 1.25)
    for a, b in zip(kept.footsteps, later.footsteps):
        np.testing.assert_allclose(a.position, b.position, atol=1e-12)
        assert a.foot == b.foot
        if a.t_start > 0:
            assert b.t_start == pytest.approx(a.t_start + (t + 1.25 - lift))


@pytest.mark.parametrize("key,value,needle", [
    ("start_when_settled", "1", "start_when_settled"),
    ("settle_window_s", "0", "settle_window_s"),
    ("settle_tol_weight", "-0.1", "settle_tol_weight"),
    ("settle_max_wait_s", "-1", "settle_max_wait_s"),
    ("settle_lead_s", "nan", "settle_lead_s"),
])
def test_bad_start_settings_name_the_field(key: str, value: str, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        load_scenario(ROOT / "configs" / "walk.toml", [f"controller.{key}={value}"])


def test_start_settings_defaults_are_off() -> None:
    assert StartSettings().enabled is False
    assert load_scenario(ROOT / "configs" / "walk.toml").controller.start_settings() == StartSettings()


@pytest.mark.slow
def test_go2_with_its_box_walks_off_fast_once_the_estimate_has_settled(tmp_path: Path) -> None:
    """PyBullet, Go2 with its unknown 7.7 kg box (48 %) at 0.5 m/s, the walk planned 0.5 s after the load is on
    (so it fell at 1.9 s with the 5 cm footstep bounds of its config until 2026-12-25; with 15 cm it stands
    without the gate too): with the gate it waits for the estimate and trots on; a push timed on the walk's
    phase is moved in the PyBullet world too."""
    from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

    sc = load_scenario(ROOT / "configs" / "pybullet" / "go2_trot_payload.toml",
                       [*QUIET, "output.video=false", "walk.forward_speed=0.5", "controller.start_when_settled=true",
                        "push.force=[0, 5, 0]", "push.duration_s=0.1", "push.walk_phase=0.5"])
    run = build_pybullet(sc)
    push0 = run.setup.push_start_s
    s = run_pybullet(run, tmp_path, video=False)
    assert not s["fell"], s
    assert s["start_delay_s"] > 0.5 and s["theta_rel_err"] < 0.15
    ef = run.env._forces[run.push_handle]
    assert ef.t_start == pytest.approx(push0 + s["start_delay_s"]) and ef.t_end == pytest.approx(ef.t_start + 0.1)
