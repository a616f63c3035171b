"""Bad input names the field (or argument) and what it allows; runs that leave the physical envelope are falls.

These cases were found by an audit of the CLI and the Python API (2026-12-25): each one used to end in a
traceback from deep inside pinocchio, numpy or codecs, or to be accepted and give wrong results silently.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from acmpc.campaign import CampaignSpec
from acmpc.config import load_scenario, parse_override
from acmpc.exceptions import ConfigError
from acmpc.mpc import MpcSettings
from acmpc.setup import build_setup
from acmpc.wbc import WbcSettings

ROOT = Path(__file__).resolve().parents[1]
WALK = ROOT / "configs" / "walk_payload.toml"
PB_WALK = ROOT / "configs" / "pybullet" / "walk_payload.toml"


def _field_of(path: Path, overrides: list[str]) -> str:
    with pytest.raises(ConfigError) as info:
        load_scenario(path, overrides)
    return info.value.field


@pytest.mark.parametrize("overrides, field", [
    (["plant.rate_hz=10"], "mpc.rate_hz"),  # 50 Hz does not divide 10 Hz
    (["mpc.rate_hz=1500"], "mpc.rate_hz"),  # faster than the plant
    (["mpc.rate_hz=333"], "mpc.rate_hz"),  # not a whole number of plant steps
    (["plant.rate_hz=77"], "mpc.rate_hz"),
])
def test_an_mpc_rate_that_does_not_divide_the_plant_rate_is_refused(overrides, field) -> None:
    # the plants round the tick to whole steps while the adaptive law integrates with 1 / mpc.rate_hz
    assert _field_of(WALK, overrides) == field


def test_rates_that_divide_are_accepted() -> None:
    assert load_scenario(WALK, ["mpc.rate_hz=100"]).mpc.rate_hz == 100.0
    assert load_scenario(PB_WALK, ["pybullet.wbc_rate_hz=250"]).pybullet.wbc_rate_hz == 250.0


@pytest.mark.parametrize("overrides, field", [
    (["pybullet.wbc_rate_hz=333"], "pybullet.wbc_rate_hz"),  # not a divisor of PyBullet's 1 kHz
    (["pybullet.wbc_rate_hz=1e6"], "pybullet.wbc_rate_hz"),  # faster than the physics
    (["pybullet.wbc_rate_hz=40"], "pybullet.wbc_rate_hz"),  # slower than the MPC (50 Hz)
    (["plant.rate_hz=500"], "plant.rate_hz"),  # PyBullet steps at 1 kHz whatever this says
    (["pybullet.terrain_block_m=1e-4"], "pybullet.terrain_block_m"),  # 1e10 cells
])
def test_pybullet_rates_and_terrain_are_checked_when_the_config_loads(overrides, field) -> None:
    assert _field_of(PB_WALK, overrides) == field


@pytest.mark.parametrize("kw, field", [
    (dict(mu=1e308), "mu"), (dict(alpha_bar=float("nan")), "alpha_bar"), (dict(alpha_bar="a"), "alpha_bar"),
    (dict(time_budget_ms=float("nan")), "time_budget_ms"), (dict(w_force_rate=float("nan")), "w_force_rate"),
    (dict(step_upper=(float("nan"), 0.3)), "step_lower"), (dict(step_lower="ab"), "step_lower"),
    (dict(sqp_iterations=True), "sqp_iterations"), (dict(predict_with_theta_hat="no"), "predict_with_theta_hat"),
    (dict(f_min="0"), "f_min"),
])
def test_mpc_settings_built_in_python_are_checked_too(kw, field) -> None:
    with pytest.raises(ConfigError) as info:
        MpcSettings(**kw)
    assert info.value.field == field


def test_wbc_solver_names_the_field() -> None:
    with pytest.raises(ConfigError) as info:
        WbcSettings(solver="foo")
    assert info.value.field == "wbc.solver" and "daqp" in str(info.value) and "quadprog" in str(info.value)
    assert WbcSettings(solver="daqp").solver == "daqp"
    # spelled otherwise, the name is the same solver on the same path (daqp called directly), not a generic backend
    assert WbcSettings(solver=" DAQP ").solver == "daqp"
    assert WbcSettings(solver="qpsolvers:daqp").solver == "qpsolvers:daqp"
    for bad in ("foo:daqp", "qpsolvers:quadprogx", "qpsolvers:"):
        with pytest.raises(ConfigError) as info:
            WbcSettings(solver=bad)
        assert info.value.field == "wbc.solver"


def test_a_toml_override_that_does_not_parse_is_an_error_not_a_string() -> None:
    with pytest.raises(ConfigError) as info:
        parse_override("payload.offset=[1,2")
    assert info.value.field == "payload.offset" and "not valid TOML" in str(info.value)
    with pytest.raises(ConfigError, match="need quotes"):
        parse_override("schedule=[{t=1,gait=pace,n_steps=2}]")
    assert parse_override("walk.gait=trot") == (["walk", "gait"], "trot")  # a bare word stays a string


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "acmpc.cli", *args], capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_files_that_are_not_what_the_field_names_exit_2(tmp_path: Path) -> None:
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe bad")
    for args, expect in ((["run", str(binary)], "not a UTF-8 text"),
                         (["run", str(WALK), "--set", f"robot.urdf={ROOT / 'README.md'}"], "robot.urdf"),
                         (["run", str(WALK), "--set", f"robot.urdf={tmp_path}"], "is a directory"),
                         (["run", str(WALK), "--set", f"robot.srdf={ROOT / 'README.md'}"], "robot.srdf: expected an .srdf")):
        r = _cli(*args, "--out", str(tmp_path / "out"), "--no-video", "--no-plots", "--no-progress")
        assert r.returncode == 2, (args, r.stderr[-500:])
        assert expect in r.stderr and "Traceback" not in r.stderr, r.stderr[-500:]


@pytest.mark.parametrize("kw, flag", [
    (dict(seed=-1), "--seed"), (dict(speed_range=(5.0, 6.0)), "--speed-range"), (dict(lateral_max=10.0), "--lateral-max"),
    (dict(fractions=(1e6,)), "--fractions"), (dict(kinds=("box", "box")), "--kinds"), (dict(controllers=("",)), "--controllers"),
])
def test_campaign_flags_are_checked_before_any_trial(kw, flag) -> None:
    with pytest.raises(ValueError, match=flag):
        CampaignSpec(config=str(WALK), trials=1, **kw)


@pytest.fixture(scope="module")
def controller():
    setup = build_setup(load_scenario(WALK, ["walk.n_steps=2"]))
    return setup.controller, setup.x0


@pytest.mark.parametrize("call, arg", [
    (lambda c, x: c.step(float("nan"), x), "t:"),
    (lambda c, x: c.step(float("inf"), x), "t:"),
    (lambda c, x: c.step(1e9, x), "t:"),  # a 1.5 TiB reference before
    (lambda c, x: c.step(0.0, x[:8]), "x:"),
    (lambda c, x: c.step(0.0, x, adapt=np.array([True, False])), "adapt:"),
    (lambda c, x: c.step(0.0, x, payload_point=np.zeros(2)), "payload_point:"),
    (lambda c, x: c.step(0.0, x, force_deficit=np.full(3, np.nan)), "force_deficit:"),  # theta_hat NaN for good before
    (lambda c, x: c.replan(1e6, c.command), "t:"),  # hung before
    (lambda c, x: c.replan(-1.0, c.command), "t:"),
    (lambda c, x: c.replan(1.0, None), "command:"),
    (lambda c, x: c.replan(1.0, c.command, com_state=(np.full(3, np.nan), np.zeros(3))), "com_state:"),
    (lambda c, x: c.replan(1.0, c.command, first_foot=5), "first_foot:"),
    (lambda c, x: c.prepare_patterns(float("nan")), "t0:"),
    (lambda c, x: c.prepare_patterns(0.0, 1e7), "t1:"),  # hung before
])
def test_controller_arguments_are_checked(controller, call, arg) -> None:
    c, x = controller
    with pytest.raises(ValueError) as info:
        call(c, x)
    assert str(info.value).startswith(arg), str(info.value)


def test_the_ticks_must_go_forwards_and_a_list_state_is_fine() -> None:
    setup = build_setup(load_scenario(WALK, ["walk.n_steps=2"]))
    c, x = setup.controller, setup.x0
    c.step(0.0, list(x))
    c.step(0.02, x)
    with pytest.raises(ValueError, match="forwards in time"):
        c.step(0.0, x)


@pytest.mark.parametrize("overrides, reason", [
    (["push.force=[1e5,0,0]", "push.duration_s=0.2", "push.start_s=1"], "rise"),  # 688 m away, 'fell: false' before
    (["payload.force=[0,0,1e9]"], "rise"),
    (["payload.mass=0", "payload.offset=[0,0,0]", "payload.force=[0,0,-3000]", "payload.ramp_s=0.5"], "height"),
])
def test_the_centroidal_plant_calls_a_run_that_leaves_the_legs_reach_a_fall(overrides, reason) -> None:
    from acmpc.centroidal_sim import run_centroidal

    s = run_centroidal(build_setup(load_scenario(WALK, ["walk.n_steps=2", "output.plots=false", *overrides])))
    assert s["fell"] and s["fall_reason"] == reason, (s["fell"], s["fall_reason"])


def test_the_reach_test_catches_a_com_carried_off_sideways() -> None:
    from acmpc.centroidal_sim import CentroidalPlant
    from acmpc.runner import run_closed_loop

    setup = build_setup(load_scenario(WALK, ["walk.n_steps=2", "output.plots=false"]))
    plant = CentroidalPlant(setup)
    plant.x = plant.x.copy()
    plant.x[1] += 2.0 * setup.robot.com_height  # the CoM 1.75 m to the side of both feet, at its height
    s = run_closed_loop(setup, plant, None, False)
    assert s["fell"] and s["fall_reason"] == "reach" and s["duration_s"] < 0.1


def test_a_walk_that_stands_has_no_fall_reason() -> None:
    from acmpc.centroidal_sim import run_centroidal

    s = run_centroidal(build_setup(load_scenario(WALK, ["walk.n_steps=2", "output.plots=false"])))
    assert not s["fell"] and s["fall_reason"] is None


@pytest.mark.parametrize("cls, kw, field", [
    ("PayloadConfig", dict(offset=(1, 2)), "offset"), ("PayloadConfig", dict(offset=(float("nan"), 0, 0)), "offset"),
    ("PayloadConfig", dict(force=(float("nan"), 0, 0)), "force"), ("PayloadConfig", dict(box_size=5), "box_size"),
    ("PayloadConfig", dict(profile=((1,),)), "profile"), ("PushConfig", dict(force=(float("nan"), 0, 0), duration_s=1), "force"),
])
def test_config_sections_built_in_python_check_their_vectors(cls, kw, field) -> None:
    import acmpc.config as config

    with pytest.raises(ConfigError) as info:
        getattr(config, cls)(**kw)
    assert info.value.field == field


@pytest.mark.parametrize("overrides, message", [
    (["walk.double_support_s=1e-6"], "walk.double_support_s"),  # named plan.dt, a key no config has, before
    (["robot.sole_half_extents=[1e3,1e3]"], "robot.sole_half_extents"),  # named feet.foot_spacing before
    (["robot.sole_offset=[0,0,5]"], "robot.sole_offset"),  # named feet.com_height before
])
def test_a_derived_value_names_the_keys_it_comes_from(overrides, message) -> None:
    with pytest.raises(ConfigError) as info:
        build_setup(load_scenario(WALK, overrides))
    assert message in str(info.value) and "np.float64" not in str(info.value)


def test_solver_max_iter_reaches_the_backend_and_is_checked() -> None:
    setup = build_setup(load_scenario(WALK, ["walk.n_steps=1", "solver.max_iter=50"]))
    assert setup.controller.backend.settings.max_iter == 50
    assert build_setup(load_scenario(WALK, ["walk.n_steps=1"])).controller.backend.settings.max_iter is None
    assert _field_of(WALK, ["solver.max_iter=-1"]) == "solver.max_iter"


@pytest.mark.parametrize("overrides, needle", [
    (["payload.start_s=1e9"], "payload.start_s"),
    (["push.force=[0,50,0]", "push.duration_s=0.2", "push.start_s=1e9"], "push:"),
    (["duration_s=0.001"], "duration_s"),
])
def test_events_after_the_runs_end_are_warned_of(overrides, needle) -> None:
    setup = build_setup(load_scenario(WALK, ["walk.n_steps=1", *overrides]))
    assert any(w.startswith(needle) for w in setup.warnings), setup.warnings
    assert not build_setup(load_scenario(WALK, ["walk.n_steps=1"])).warnings


def test_a_theta_box_without_zero_is_refused() -> None:
    assert _field_of(WALK, ["adaptation.theta_min=[10,10,10]"]) == "adaptation.theta_min"


def test_a_run_that_mostly_fell_back_says_so() -> None:
    from acmpc.centroidal_sim import run_centroidal

    # a time budget no solve meets: every tick applies the shifted previous plan (the run goes on)
    s = run_centroidal(build_setup(load_scenario(WALK, ["walk.n_steps=1", "output.plots=false", "mpc.time_budget_ms=0.001"])))
    assert s["qp_failures"] == s["mpc_ticks"] > 0
    assert any(w.startswith("qp_failures:") for w in s["warnings"]), s["warnings"]
    s = run_centroidal(build_setup(load_scenario(WALK, ["walk.n_steps=1", "output.plots=false"])))
    assert s["qp_failures"] == 0 and not s["warnings"]


@pytest.mark.parametrize("flag", ["--out", "--solver", "--record-qps"])
def test_an_empty_cli_value_is_an_error_not_the_default(flag, tmp_path) -> None:
    args = ["run", str(WALK), "--no-video", "--no-plots", "--no-progress", flag, ""]
    if flag != "--out":
        args += ["--out", str(tmp_path / "out")]
    r = _cli(*args)
    assert r.returncode == 2 and f"{flag}: an empty value" in r.stderr, r.stderr[-300:]


def _standing_quadruped_tick():
    """One tick of four point feet standing (the README's standalone example): (qp, tick, lin)."""
    from acmpc.adaptation import AdaptiveGains
    from acmpc.mpc import HorizonContacts, Linearization, MpcQP, TickInput

    N, mass = 6, 20.0
    feet = np.array([[0.2, 0.15, 0.0], [0.2, -0.15, 0.0], [-0.2, 0.15, 0.0], [-0.2, -0.15, 0.0]])
    qp = MpcQP(MpcSettings(horizon=N), AdaptiveGains(), mass, groups=((0,), (1,), (2,), (3,)))
    S = qp.settings.step_slots
    con = HorizonContacts(active=np.ones((N, 4), bool), points=np.repeat(feet[None], N, axis=0), yaw=np.zeros((N, 4)),
                          slot=np.full((N, 4), -1), slot_yaw=np.zeros(S), slot_used=np.zeros(S, bool), slot_footstep=np.full(S, -1))
    c = np.array([0.0, 0.0, 0.3])
    ref, zero = np.tile(c, (N + 1, 1)), np.zeros((N + 1, 3))
    tick = TickInput(x0=np.concatenate([c, np.zeros(6)]), com_ref=ref, vel_ref=zero, acc_ref=zero, theta_hat=np.zeros(3),
                     payload_arm=np.zeros((N, 3)), contacts=con, f_prev=np.zeros((4, 3)))
    f = np.zeros((N, 4, 3))
    f[..., 2] = mass * 9.81 / 4
    lin = Linearization(com=ref[:N].copy(), forces=f, delta=np.zeros((S, 2)), h_ang=zero.copy(), h_lin=np.zeros((N, 3)), u_s=np.zeros((N, 3)))
    return qp, tick, lin


@pytest.mark.parametrize("field,change", [
    ("tick.x0", lambda t, l: (dataclasses.replace(t, x0=t.x0[:6]), l)),
    ("tick.com_ref", lambda t, l: (dataclasses.replace(t, com_ref=t.com_ref[:-1]), l)),
    ("tick.f_prev", lambda t, l: (dataclasses.replace(t, f_prev=np.zeros((3, 3))), l)),
    ("tick.force_cap", lambda t, l: (dataclasses.replace(t, force_cap=np.ones(3)), l)),
    ("tick.contacts.active", lambda t, l: (dataclasses.replace(t, contacts=dataclasses.replace(t.contacts, active=np.ones((6, 3), bool))), l)),
    ("tick.contacts.slot_used", lambda t, l: (dataclasses.replace(t, contacts=dataclasses.replace(t.contacts, slot_used=None)), l)),
    ("lin.forces", lambda t, l: (t, dataclasses.replace(l, forces=l.forces[:, :3]))),
    ("lin.eta_planes", lambda t, l: (t, dataclasses.replace(l, eta_planes=np.zeros(3)))),
])
def test_qp_inputs_of_the_wrong_shape_name_the_field(field, change) -> None:
    """`MpcQP.build` / `build_full` on inputs of the wrong shape: a ValueError naming the field and the shape it
    expected (numpy's broadcast errors from deep inside the fill before)."""
    qp, tick, lin = _standing_quadruped_tick()
    qp.build(tick, lin)  # the well-shaped tick builds
    bad_tick, bad_lin = change(tick, lin)
    for build in (qp.build, qp.build_full):
        with pytest.raises(ValueError, match=rf"^{field.replace('.', '[.]')}: expected "):
            build(bad_tick, bad_lin)


def test_a_config_error_survives_a_worker_process() -> None:
    """ConfigError pickles with its field and message: raised in a ProcessPoolExecutor worker (the payload sweep's and
    push limits' ladders), it reaches the parent as itself.  It could not be unpickled before, which broke the pool:
    every later run of the ladder failed as BrokenProcessPool."""
    import pickle
    from concurrent.futures import ProcessPoolExecutor

    e = pickle.loads(pickle.dumps(ConfigError("push.duration_s", "must be > 0")))
    assert isinstance(e, ConfigError) and e.field == "push.duration_s" and str(e) == "push.duration_s: must be > 0"
    with ProcessPoolExecutor(max_workers=1) as pool:
        with pytest.raises(ConfigError, match="^horizon: must be an integer >= 2"):
            pool.submit(MpcSettings, horizon=1).result()
        assert pool.submit(abs, -2).result() == 2  # the pool still works
