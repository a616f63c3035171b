"""Closed loop on the exact centroidal dynamics: the issue's acceptance figures, fallbacks, logs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from acmpc.centroidal_sim import build_setup, run_centroidal
from acmpc.config import load_scenario
from acmpc.qp import QPStatus
from fake_backends import StatusBackend

ROOT = Path(__file__).resolve().parents[1]
G = 9.81
CONTRACT = [
    "sim", "robot", "solver", "adaptive", "stability_constraints", "duration_s", "wall_time_s",
    "real_time_factor", "fell", "distance_m", "theta_true", "theta_hat_final", "theta_rel_err",
    "com_err_rms_m", "com_err_max_m", "com_height_err_final_m", "friction_violation_max_N",
    "lyapunov_slack_ticks", "eta_slack_ticks", "qp_failures", "mpc_ticks", "mpc_tick_ms",
]


def run(config: str, *overrides: str, out: Path | None = None) -> dict:
    sc = load_scenario(ROOT / "configs" / config, ["output.plots=false", "output.progress=false", *overrides])
    return run_centroidal(build_setup(sc), out)


def assert_acceptance(s: dict) -> None:
    """The bounds of issue 2 for a payload walk."""
    m = s["mass_kg"]
    assert not s["fell"]
    assert s["theta_rel_err"] is not None and s["theta_rel_err"] <= 0.05, s["theta_rel_err"]
    assert s["com_height_err_final_m"] <= 0.005, s["com_height_err_final_m"]
    assert s["com_err_rms_m"] <= 0.02, s["com_err_rms_m"]
    assert s["friction_violation_max_N"] <= 1e-6 * m * G, s["friction_violation_max_N"]
    assert s["qp_failures"] == 0
    assert s["distance_m"] >= 1.0


def test_stand_with_payload_converges(tmp_path: Path) -> None:
    s = run("stand.toml", "payload.mass=15", "duration_s=3.0", out=tmp_path)
    assert set(CONTRACT) <= set(s), set(CONTRACT) - set(s)
    assert not s["fell"] and s["qp_failures"] == 0
    assert s["theta_rel_err"] <= 0.05
    assert s["com_height_err_final_m"] <= 0.005
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["mpc_ticks"] == s["mpc_ticks"] == 150
    log = np.load(tmp_path / "log.npz")
    for key in ("t", "com", "com_ref", "forces", "theta_hat", "lyapunov_rate", "eta_margin", "lyapunov_slack", "solve_ms"):
        assert len(log[key]) == 150, key
    # where the wall time went, per simulated second: the parts add up to the total
    split = s["wall_s_per_sim_s"]
    assert set(split) == {"mpc", "plant", "rest", "total"}, split
    assert split["mpc"] > 0 and split["plant"] > 0
    assert split["mpc"] + split["plant"] + split["rest"] == pytest.approx(split["total"])
    assert split["total"] == pytest.approx(s["wall_time_s"] / s["duration_s"])
    # the Lyapunov constraint holds at every tick where its slack is unused
    unused = log["lyapunov_slack"] <= 1e-6
    assert np.all(log["lyapunov_rate"][unused] <= 1e-6 * max(1.0, np.abs(log["lyapunov_rate"]).max()))


def test_failed_solves_fall_back_and_are_counted() -> None:
    sc = load_scenario(ROOT / "configs" / "stand.toml", ["duration_s=1.0", "output.plots=false"])
    setup = build_setup(sc)
    setup.controller.backend = StatusBackend(QPStatus.FAILED)
    s = run_centroidal(setup)
    assert s["qp_failures"] == s["mpc_ticks"] == 50
    assert not s["fell"]  # the adaptive law spread over the corners still stands


def test_interrupted_run_writes_partial_log(tmp_path: Path) -> None:
    sc = load_scenario(ROOT / "configs" / "stand.toml", ["duration_s=2.0", "output.plots=false"])
    setup = build_setup(sc)
    real_step = setup.controller.step
    calls = {"n": 0}

    def step(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 20:
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    setup.controller.step = step
    with pytest.raises(KeyboardInterrupt):
        run_centroidal(setup, tmp_path)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["partial"] is True and s["mpc_ticks"] == 19 and "KeyboardInterrupt" in s["error"]
    assert len(np.load(tmp_path / "log.npz")["t"]) == 19


def test_cli_writes_summary_log_and_plots(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "acmpc.cli", "run", str(ROOT / "configs" / "stand.toml"), "--set", "duration_s=1.0", "--out", str(tmp_path)],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )
    assert r.returncode == 0, r.stderr
    for name in ("summary.json", "log.npz", "com.png", "theta.png", "normal_forces.png", "margins.png", "solve_times.png"):
        assert (tmp_path / name).exists(), name


@pytest.mark.slow
def test_walk_payload_acceptance() -> None:
    assert_acceptance(run("walk_payload.toml"))


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [
        ("payload.mass=0", "payload.force=[0, 50, 0]"),  # lateral 50 N
        ("payload.mass=0", "payload.force=[0, 0, 50]"),  # upward 50 N
        ("payload.offset=[0.4, -0.15, 0.2]",),  # the payload at another point
        ("payload.mass=10", "payload.offset=[0.3, 0.0, 0.1]", "walk.yaw_rate=0.2"),  # turning
    ],
    ids=["lateral50N", "upward50N", "other-point", "turning"],
)
def test_other_disturbances_acceptance(overrides: tuple[str, ...]) -> None:
    assert_acceptance(run("walk_payload.toml", *overrides))


@pytest.mark.slow
def test_adaptation_removes_the_nominal_sag() -> None:
    nominal = run("walk_payload_nominal.toml")
    adaptive = run("walk_payload.toml")
    assert not nominal["fell"]
    # the nominal MPC sags by theta / (m k1 k2) ~ 0.1 m; the adaptive one stays within 5 mm
    assert nominal["com_height_err_final_m"] > 0.05
    assert adaptive["com_height_err_final_m"] < 0.1 * nominal["com_height_err_final_m"]


@pytest.mark.slow
def test_second_humanoid_g1_walks_with_payload() -> None:
    s = run("g1_walk_payload.toml")
    assert s["robot"] == "g1" and abs(s["mass_kg"] - 33.34) < 0.01
    assert_acceptance(s)


def test_push_moves_the_com_and_is_rejected(tmp_path: Path) -> None:
    """A 150 N lateral push at the CoM for 0.2 s (centroidal sim): logged as part of theta_true,
    the CoM is pushed sideways (momentum 30 N s on 90 kg) and comes back."""
    push = ["push.force=[0.0, 150.0, 0.0]", "push.start_s=1.0", "push.duration_s=0.2", "duration_s=3.0", "controller.recovery=false"]
    s = run("stand.toml", *push, out=tmp_path)
    quiet = np.load(tmp_path / "log.npz")
    assert not s["fell"] and s["qp_failures"] == 0
    t, y = quiet["t"], quiet["com"][:, 1] - quiet["com"][0, 1]
    window = (t >= 1.0) & (t < 1.2)
    assert np.allclose(quiet["theta_true"][window], [0.0, 150.0, 0.0])
    assert np.allclose(quiet["theta_true"][~window], 0.0)
    assert y[t < 1.0].max() < 1e-6  # nothing before the push
    assert y.max() > 0.005  # pushed towards +y
    assert abs(y[-1]) < 0.25 * y.max()  # and recovering


def test_held_adaptation_keeps_theta_hat() -> None:
    """``step(adapt=False)`` holds theta_hat (conditional integration); the next step adapts again."""
    sc = load_scenario(ROOT / "configs" / "stand.toml", ["payload.mass=15", "output.progress=false"])
    ctrl = build_setup(sc).controller
    x = np.zeros(9)
    x[0:3] = ctrl.reference.sample(0.0)[0] - np.array([0.0, 0.0, 0.02])  # 2 cm low: z2 != 0
    first = ctrl.step(0.0, x).info
    assert first.adapted and np.linalg.norm(first.theta_hat) > 0
    held = ctrl.step(ctrl.period, x, adapt=False).info
    assert not held.adapted and np.array_equal(held.theta_hat, first.theta_hat)
    again = ctrl.step(2 * ctrl.period, x).info
    assert again.adapted and not np.array_equal(again.theta_hat, first.theta_hat)


def test_a_push_while_standing_is_caught_by_recovery_steps() -> None:
    """The same push with capture-point recovery on: the walk is replanned from the measured CoM,
    two steps are added (the stand had none), the first with the foot on the push side (+y: left),
    the MPC places them (within its bounds), and the CoM ends balanced over the new feet."""
    sc = load_scenario(ROOT / "configs" / "stand.toml", ["push.force=[0.0, 150.0, 0.0]", "push.start_s=1.0", "push.duration_s=0.2",
                                                          "duration_s=5.0", "output.progress=false"])
    setup = build_setup(sc)
    s = run_centroidal(setup, None)
    ctrl = setup.controller
    assert not s["fell"] and s["qp_failures"] == 0
    rec = [r for r in ctrl.replans if r["reason"] == "recovery"]
    assert len(rec) >= 1 and 1.0 < rec[0]["t"] < 1.3
    new = [f for f in ctrl.plan.footsteps if f.t_start > rec[0]["t"]]
    assert len(new) >= 2 and new[0].foot == 0  # the left foot first: the push is towards +y
    left, right = (max((f for f in ctrl.plan.footsteps if f.foot == ft), key=lambda f: f.t_start) for ft in (0, 1))
    mid = 0.5 * (np.asarray(left.position[:2]) + ctrl.step_adjustments.get(left.index, np.zeros(2))
                 + np.asarray(right.position[:2]) + ctrl.step_adjustments.get(right.index, np.zeros(2)))
    c_end = ctrl.reference.sample(5.0)[0][:2]
    assert np.linalg.norm(c_end - mid) < 0.02, (c_end, mid)


@pytest.mark.slow
@pytest.mark.parametrize("config,mass_frac", [("laikago_trot_payload.toml", 18.0 / 25.43), ("go2_trot_payload.toml", 7.7 / 16.09),
                                             ("go1_trot_payload.toml", 6.0 / 13.10), ("a1_trot_payload.toml", 6.0 / 13.74),
                                             ("hyq_trot_payload.toml", 30.0 / 86.77), ("anymal_c_trot_payload.toml", 20.0 / 52.13),
                                             ("solo12_trot_payload.toml", 1.0 / 2.50), ("laikago_crawl_payload.toml", 30.0 / 25.43)])
def test_quadruped_trots_with_an_unknown_payload(config: str, mass_frac: float) -> None:
    """Point feet, a trot, the same MPC: Laikago carries 71 % of its mass, Go2 48 %, Go1, A1, HyQ, ANYmal C and Solo12
    (robots of the user's own, not presets; ANYmal's and Solo's standing configurations from their SRDFs) 46, 44, 35, 38
    and 40 %, and Laikago crawling (one foot at a time) 118 %, on the exact
    centroidal dynamics; the estimate converges, the final height error is under 5 mm, no friction
    violation and no QP failure.  The nominal MPC sags by about theta / (m k1 k2)."""
    s = run(config)
    assert s["robot"] in ("laikago", "go2", "go1", "a1", "hyq", "anymal_c", "solo12")
    assert s["payload_mass_kg"] == pytest.approx(mass_frac * s["mass_kg"], rel=0.01)
    assert not s["fell"] and s["qp_failures"] == 0
    assert s["theta_rel_err"] < 0.01
    assert s["com_height_err_final_m"] < 0.005
    assert s["friction_violation_max_N"] < 1e-6
    nominal = run(config, "controller.adaptive=false", "controller.stability_constraints=false")
    assert nominal["com_height_err_final_m"] > 0.02


def test_current_contacts_follow_the_stance_and_the_footholds() -> None:
    """The plant's contact lookup is cached on the stance and the footholds: it changes with a lift-off and with
    where a footstep landed, and its arrays are read-only (shared between plant steps)."""
    setup = build_setup(load_scenario(ROOT / "configs" / "walk_payload.toml", ["output.plots=false", "output.progress=false"]))
    ctrl = setup.controller
    first = next(f for f in ctrl.plan.footsteps if f.t_start > 0.0)  # the first step's landing
    lift = max(f.t_end for f in ctrl.plan.footsteps_of(first.foot) if f.t_end <= first.t_start)
    a0, p0 = ctrl.current_contacts(0.5)
    assert a0.all() and not a0.flags.writeable and not p0.flags.writeable
    a1, p1 = ctrl.current_contacts(0.5 * (lift + first.t_start))  # one foot swinging
    assert 0 < a1.sum() < a1.size
    t_land = first.t_start + 0.01
    a2, p2 = ctrl.current_contacts(t_land)
    ctrl.land(first, np.asarray(first.position, float) + [0.03, -0.02, 0.0], float(first.yaw))
    a3, p3 = ctrl.current_contacts(t_land)
    cols = ctrl.contacts.slice(first.foot)
    np.testing.assert_allclose(p3[cols] - p2[cols], np.broadcast_to([0.03, -0.02, 0.0], p2[cols].shape), atol=1e-12)
    assert a3.all()


def test_prepared_solvers_take_the_setups_out_of_the_ticks(tmp_path: Path) -> None:
    """``solver.prepare`` (default): the solvers of the plan's contact schedules are set up before the loop.
    No tick then sets a solver up, and the log is bitwise the one of a run that sets each up on its first
    use and keeps it (a pool as large as the prepared set; the default pool of 16 would drop some of the
    walk's 20-odd schedules and set them up again, which moves results at the solver's tolerance)."""
    runs = {}
    for prepare in (True, False):
        sc = load_scenario(ROOT / "configs" / "walk_payload.toml",
                           ["output.plots=false", "output.progress=false", "walk.n_steps=3", "solver.pattern_pool=64",
                            f"solver.prepare={str(prepare).lower()}"])
        setup = build_setup(sc)
        s = run_centroidal(setup, tmp_path / str(prepare))
        runs[prepare] = (s, setup.controller.backend, np.load(tmp_path / str(prepare) / "log.npz"))
    (s_on, be_on, log_on), (s_off, be_off, log_off) = runs[True], runs[False]
    assert s_on["solver_prepared"] >= 10 and s_off["solver_prepared"] == 0
    assert be_on.n_setups == 0 and be_off.n_setups == s_on["solver_prepared"]
    timing = {k for k in log_on.files if k.endswith("_ms") or k.startswith("tick_")}
    for k in set(log_on.files) - timing:
        a, b = log_on[k], log_off[k]
        if a.dtype.kind in "fiub":
            assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), k
    assert s_on["theta_rel_err"] == s_off["theta_rel_err"] and not s_on["fell"]
