"""Configs: every shipped scenario loads; bad input names the field; the CLI exits 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from acmpc.config import apply_overrides, load_scenario, merge_tables, parse_override, read_scenario_toml, scenario_from_dict
from acmpc.exceptions import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.toml"))
PYBULLET_CONFIGS = sorted((ROOT / "configs" / "pybullet").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_load(path: Path) -> None:
    sc = load_scenario(path)
    assert sc.sim == "centroidal"


@pytest.mark.parametrize("path", PYBULLET_CONFIGS, ids=lambda p: p.name)
def test_shipped_pybullet_configs_load(path: Path) -> None:
    assert load_scenario(path).sim == "pybullet"


def test_the_six_pybullet_scenarios_exist() -> None:
    names = {p.stem for p in PYBULLET_CONFIGS}
    assert {"stand", "walk", "walk_payload", "walk_payload_nominal", "walk_front_load", "walk_push"} <= names


def test_overrides_reach_the_dataclasses() -> None:
    sc = load_scenario(CONFIGS[0], ["payload.mass=12.5", "solver.name=osqp", "mpc.horizon=12", "adaptation.k1=[3, 3, 5]"])
    assert sc.payload.mass == 12.5
    assert sc.solver.name == "osqp"
    assert sc.mpc.horizon == 12
    assert sc.adaptation.k1 == (3.0, 3.0, 5.0)
    assert parse_override("walk.first_foot=left") == (["walk", "first_foot"], "left")


@pytest.mark.parametrize(
    "data,field",
    [
        ({"payload": {"mass": -1.0}}, "payload.mass"),
        ({"payload": {"masss": 1.0}}, "payload.masss"),
        ({"mpc": {"horizon": 0}}, "mpc.horizon"),
        ({"mpc": {"horizon": 1.5}}, "mpc.horizon"),
        ({"mpc": {"lyapunov": "sometimes"}}, "mpc.lyapunov"),
        ({"adaptation": {"k1": [0.1, 0.1, 0.1], "k2": [0.5, 0.5, 0.5], "beta": [1, 1, 1]}}, "adaptation.beta"),
        ({"adaptation": {"k2": -1.0}}, "adaptation.k2"),
        ({"walk": {"n_steps": "ten"}}, "walk.n_steps"),
        ({"sim": "gazebo"}, "sim"),
        ({"controller": {"adaptive": "yes"}}, "controller.adaptive"),
        ({"payload": {"offset": [1, 2]}}, "payload.offset"),
        ({"pybullet": {"adaptation_deficit_source": "contacts"}}, "pybullet.adaptation_deficit_source"),
        ({"pybullet": {"wbc_force_bias_s": -1.0}}, "pybullet.wbc_force_bias_s"),
        ({"pybullet": {"wbc_force_bias_max_ratio": 1.5}}, "pybullet.wbc_force_bias_max_ratio"),
        ({"controller": {"payload_mount": [0.0, 0.1]}}, "controller.payload_mount"),
        ({"pybullet": {"force_cap_ratio": 1.2}}, "pybullet.force_cap_ratio"),
        ({"pybullet": {"force_cap_ratio": -0.1}}, "pybullet.force_cap_ratio"),
        ({"pybullet": {"force_cap_ratio": "most"}}, "pybullet.force_cap_ratio"),
        ({"pybullet": {"limb_torque_ratio": 1.5}}, "pybullet.limb_torque_ratio"),
        ({"mpc": {"limb_torque_knots": 0}}, "mpc.limb_torque_knots"),
        ({"mpc": {"limb_torque_knots": 2.5}}, "mpc.limb_torque_knots"),
        ({"mpc": {"eta_tangent": "previous"}}, "mpc.eta_tangent"),
        ({"mpc": {"force_linearization": "exact"}}, "mpc.force_linearization"),
        ({"controller": {"payload_mount": [0.0, 0.0, "high"]}}, "controller.payload_mount"),
        ({"wbc": {"w_loop": -1.0}}, "wbc.w_loop"),
        ({"wbc": {"hand_loop": "both"}}, "wbc.hand_loop"),
        ({"push": {"force": [0.0, 40.0, 0.0], "start_s": 3.0}}, "push.duration_s"),  # would silently not push
        ({"payload": {"profile": [1, 2]}}, "payload.profile"),
        ({"payload": {"profile": [[1, 0, 3]]}}, "payload.profile"),
        ({"payload": {"profile": [[2, 0], [1, 1]]}}, "payload.profile"),  # time goes back
        ({"payload": {"profile": [[-1, 0]]}}, "payload.profile"),
        ({"payload": {"profile": [[0, 0], [1, 1.5]]}}, "payload.profile"),
        ({"payload": {"profile": [[0, 0], [1, "full"]]}}, "payload.profile"),
        ({"payload": {"profile": [[0, 0], [1, 1]], "ramp_s": 1.0}}, "payload.profile"),  # two schedules
        ({"walk": {"single_support_s": 1e12}}, "walk.single_support_s"),  # a plan too long to hold in memory
        ({"walk": {"n_steps": 100000}}, "walk.n_steps"),
        ({"walk": {"final_stand_s": 4000.0}}, "walk.final_stand_s"),
        ({"robot": {"sole_offset": 0.0}}, "robot.sole_offset"),  # a number, not a list
        ({"payload": {"box_size": [0.2, 0.0, 0.2]}}, "payload.box_size"),
        ({"output": {"video_period_s": 0.0}}, "output.video_period_s"),
        ({"output": {"video_size": [320, -240]}}, "output.video_size"),
        ({"wbc": {"mu": -0.5}}, "wbc.mu"),
        ({"wbc": {"kp_com": -50.0}}, "wbc.kp_com"),
        ({"wbc": {"torque_margin": 1.5}}, "wbc.torque_margin"),
    ],
)
def test_bad_values_name_the_field(data: dict, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data)
    assert info.value.field == field, str(info.value)


def test_override_syntax_error() -> None:
    with pytest.raises(ConfigError):
        apply_overrides({}, ["no_equals_sign"])


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "acmpc.cli", *args], capture_output=True, text=True, cwd=ROOT, timeout=120)


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--set", "payload.mass=-3"], "payload.mass"),
        (["--set", "mpc.horizonn=10"], "mpc.horizonn"),
        (["--solver", "nosuchsolver"], "nosuchsolver"),
    ],
)
def test_cli_bad_config_exits_2_with_one_line(args: list[str], needle: str, tmp_path: Path) -> None:
    r = _cli("run", str(ROOT / "configs" / "stand.toml"), "--out", str(tmp_path), *args)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and needle in lines[0], r.stderr


@pytest.mark.parametrize("flag", ["--out", "--record-qps"])
def test_cli_output_that_cannot_be_a_directory_exits_2_before_running(flag: str, tmp_path: Path) -> None:
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    extra = [] if flag == "--out" else ["--out", str(tmp_path / "o")]
    r = _cli("run", str(ROOT / "configs" / "stand.toml"), *extra, flag, str(a_file))
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(f"acmpc: error: {flag}: cannot make the directory"), r.stderr
    assert a_file.read_text() == ""


def test_cli_broken_toml_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[payload\nmass = 3\n")
    r = _cli("run", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "not valid TOML" in r.stderr


# --------------------------------------------------------------------------- base = "other.toml"


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_a_base_file_is_read_first_and_the_file_replaces_key_by_key(tmp_path: Path) -> None:
    _write(tmp_path / "parent.toml", 'sim = "centroidal"\n[walk]\nforward_speed = 0.3\nn_steps = 6\n'
                                     '[payload]\nmass = 7.0\noffset = [0.1, 0.0, 0.0]\n')
    sub = tmp_path / "sub"
    sub.mkdir()
    child = _write(sub / "child.toml", 'base = "../parent.toml"\n[walk]\nn_steps = 2\n[payload]\noffset = [0.0, 0.2, 0.0]\n')
    sc = load_scenario(child)
    assert sc.walk.forward_speed == 0.3  # from the base
    assert sc.walk.n_steps == 2  # the child's
    assert sc.payload.mass == 7.0
    assert sc.payload.offset == (0.0, 0.2, 0.0)  # a list is replaced whole
    assert load_scenario(child, ["walk.n_steps=5", "payload.mass=1"]).walk.n_steps == 5  # --set comes last
    assert "base" not in read_scenario_toml(child)


def test_bases_chain_and_a_schedule_is_replaced_whole(tmp_path: Path) -> None:
    _write(tmp_path / "a.toml", 'duration_s = 12.0\n[walk]\nn_steps = 4\n[[schedule]]\nt = 2.0\nn_steps = 0\n'
                                '[[schedule]]\nt = 3.0\nn_steps = 2\nforward_speed = 0.1\n')
    _write(tmp_path / "b.toml", 'base = "a.toml"\n[payload]\nmass = 3.0\n')
    c = _write(tmp_path / "c.toml", 'base = "b.toml"\n[[schedule]]\nt = 5.0\nn_steps = 0\n')
    sc = load_scenario(c)
    assert (sc.duration_s, sc.walk.n_steps, sc.payload.mass) == (12.0, 4, 3.0)
    assert [e.t for e in sc.schedule] == [5.0]
    assert [e.t for e in load_scenario(tmp_path / "b.toml").schedule] == [2.0, 3.0]


@pytest.mark.parametrize(
    "files,start,needle",
    [
        ({"x.toml": 'base = "x.toml"\n'}, "x.toml", "name each other"),
        ({"x.toml": 'base = "y.toml"\n', "y.toml": 'base = "x.toml"\n'}, "x.toml", "name each other"),
        ({"x.toml": 'base = "missing.toml"\n'}, "x.toml", "cannot read"),
        ({"x.toml": "base = 3\n"}, "x.toml", "expected a TOML file's path"),
        ({"x.toml": 'base = ""\n'}, "x.toml", "expected a TOML file's path"),
        ({"x.toml": 'base = "y.toml"\n', "y.toml": "[walk\n"}, "x.toml", "not valid TOML"),
    ],
)
def test_a_bad_base_names_the_field(tmp_path: Path, files: dict, start: str, needle: str) -> None:
    for name, text in files.items():
        _write(tmp_path / name, text)
    with pytest.raises(ConfigError) as err:
        load_scenario(tmp_path / start)
    assert needle in str(err.value)
    assert err.value.field in ("base", "config")


def test_base_is_not_an_override() -> None:
    with pytest.raises(ConfigError, match="not from --set") as err:
        load_scenario(CONFIGS[0], ["base=other.toml"])
    assert err.value.field == "base"


def test_merge_tables_leaves_its_inputs_alone() -> None:
    base = {"walk": {"n_steps": 4, "forward_speed": 0.2}, "schedule": [{"t": 1.0}]}
    top = {"walk": {"n_steps": 2}, "schedule": [{"t": 3.0}], "sim": "pybullet"}
    out = merge_tables(base, top)
    assert out == {"walk": {"n_steps": 2, "forward_speed": 0.2}, "schedule": [{"t": 3.0}], "sim": "pybullet"}
    out["walk"]["n_steps"] = 9
    out["schedule"][0]["t"] = 9.0
    assert base["walk"]["n_steps"] == 4 and top["walk"]["n_steps"] == 2 and top["schedule"][0]["t"] == 3.0


def test_the_shipped_pace_is_the_trot_with_its_gait_swing_and_mass() -> None:
    trot = load_scenario(ROOT / "configs" / "pybullet" / "laikago_trot_payload.toml")
    pace = load_scenario(ROOT / "configs" / "pybullet" / "laikago_pace.toml")
    want = load_scenario(ROOT / "configs" / "pybullet" / "laikago_trot_payload.toml",
                         ['walk.gait="pace"', "walk.single_support_s=0.25", "payload.mass=5.0"])
    assert pace == want and pace != trot


def test_a_payload_profile_is_piecewise_linear_held_at_its_ends_and_steps_at_a_repeated_time() -> None:
    sc = load_scenario(ROOT / "configs" / "walk_payload.toml", ["payload.profile=[[2, 0], [3, 1], [7, 1], [8, 0.25], [8, 0.75]]"])
    f = sc.payload.fraction_at
    assert [f(t) for t in (0.0, 1.99, 2.0, 2.5, 3.0, 5.0, 7.0, 7.5, 7.999)] == pytest.approx(
        [0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.625, 0.25], abs=1e-3)
    assert f(8.0) == 0.75 and f(100.0) == 0.75  # the later value of a step, then held
    assert sc.payload.profile[0] == (2.0, 0.0)
    # without a profile: start_s / ramp_s as before
    plain = load_scenario(ROOT / "configs" / "walk_payload.toml", ["payload.start_s=1", "payload.ramp_s=2"]).payload
    assert [plain.fraction_at(t) for t in (0.5, 1.0, 2.0, 3.0, 9.0)] == [0.0, 0.0, 0.5, 1.0, 1.0]
