"""Smoke tests of `acmpc campaign` (centroidal, 2-step walks, one trial per cell)."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from acmpc import campaign as camp
from acmpc.cli import main

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "walk.toml")
SHORT = ["walk.n_steps=2", "walk.final_stand_s=0.5", "walk.initial_stand_s=0.5"]


def test_module_does_not_import_pybullet():
    import subprocess

    code = "import sys, acmpc.campaign, acmpc.cli; sys.exit('pybullet' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_seeding_same_seed_same_parameters():
    spec = dict(config=CONFIG, trials=3, body_mass_kg=90.0)
    a = camp.trial_specs(camp.CampaignSpec(**spec, seed=7))
    b = camp.trial_specs(camp.CampaignSpec(**spec, seed=7))
    c = camp.trial_specs(camp.CampaignSpec(**spec, seed=8))
    assert [s["params"] for s in a] == [s["params"] for s in b]
    assert [s["params"] for s in a] != [s["params"] for s in c]
    # trial i has the same parameters in every cell and for every controller (paired comparison)
    assert len({json.dumps(s["params"]) for s in a if s["trial"] == 1}) == 1
    p = a[0]["params"]
    assert 0.1 <= p["forward_speed"] <= 0.3 and -0.2 <= p["yaw_rate"] <= 0.2 and 0.6 <= p["friction"] <= 1.0
    assert {s["mass_kg"] for s in a} == {0.0, 9.0, 15.3, 22.5}
    # the overrides a trial gets: front load on the root link (the pelvis), picked up during a 2 s stand; the same push in both sims
    front = next(s for s in a if s["kind"] == "front" and s["controller"] == "nominal")
    ov = camp.trial_overrides(front)
    assert "payload.link=\"\"" in ov and "walk.initial_stand_s=2.0" in ov and "controller.adaptive=false" in ov
    assert not any(o.startswith("pybullet.") for o in ov)
    ov_pb = camp.trial_overrides({**front, "sim": "pybullet"})
    assert any(o.startswith("pybullet.friction") for o in ov_pb)
    assert [o for o in ov if o.startswith("push.")] == [o for o in ov_pb if o.startswith("push.")] != []


def test_failed_trial_is_recorded_not_raised():
    spec = camp.trial_specs(camp.CampaignSpec(config=CONFIG, trials=1, body_mass_kg=90.0, kinds=("box",), fractions=(0.0,), controllers=("nominal",)))[0]
    rec = camp.run_trial({**spec, "overrides": ["walk.n_steps=-3"]})
    assert rec["success"] is False and "n_steps" in rec["error"]


@pytest.mark.slow
def test_smoke_campaign_centroidal(tmp_path):
    args = ["campaign", CONFIG, "--trials", "1", "--fractions", "0,0.25", "--kinds", "box", "--workers", "2", "--seed", "3",
            "--out", str(tmp_path), "--no-progress", "--max-h-err", "0.1"] + [a for s in SHORT for a in ("--set", s)]
    assert main(args) == 0
    for name in ("table.md", "table.csv", "trials.jsonl", "campaign.json", "success.png"):
        assert (tmp_path / name).exists(), name
    recs = camp.load_records(tmp_path / "trials.jsonl")
    assert len(recs) == 4 and all(r["error"] is None for r in recs)
    meta = json.loads((tmp_path / "campaign.json").read_text())
    assert meta["speed_range"] == [0.1, 0.3] and meta["lateral_max"] == 0.0
    # each record carries the run's CoM tracking: a walk that stands but lags its plan shows here
    assert all(0.0 < r["com_err_rms_m"] <= r["com_err_max_m"] for r in recs)
    rows = list(csv.DictReader(open(tmp_path / "table.csv")))
    assert len(rows) == 4 and all(int(r["n"]) == 1 for r in rows)
    by = {(r["fraction"], r["controller"]): r for r in rows}
    assert float(by[("0.25", "adaptive")]["success_pct"]) == 100.0
    # the nominal MPC sags by more than 0.1 m under a quarter of the body mass (centroidal: it does not fall)
    assert float(by[("0.25", "nominal")]["success_pct"]) == 0.0 and float(by[("0.25", "nominal")]["no_fall_pct"]) == 100.0
    assert "| box |" in (tmp_path / "table.md").read_text()


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray not installed")
def test_ray_backend(tmp_path):
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"OPENBLAS_NUM_THREADS": "1"}})
    try:
        c = camp.CampaignSpec(config=CONFIG, trials=1, kinds=("box",), fractions=(0.0,), controllers=("nominal", "adaptive"),
                              overrides=tuple(SHORT), body_mass_kg=90.27, seed=3)
        recs = camp.run_campaign(c, tmp_path, workers=2, backend="ray", progress=False)
    finally:
        ray.shutdown()
    assert len(recs) == 2 and all(r["success"] and r["error"] is None for r in recs)
    assert (tmp_path / "table.md").exists()


def _crashing_trial(spec):
    """Stands in for `run_trial`: trial 0 of the nominal 0 kg cell kills its worker process."""
    import os

    if spec["trial"] == 0 and spec["controller"] == "nominal" and spec["fraction"] == 0.0:
        os._exit(3)
    keys = ("sim", "kind", "fraction", "mass_kg", "controller", "trial", "seed", "params")
    return {**{k: spec[k] for k in keys}, "success": True, "fell": False, "error": None, "com_height_err_final_m": 0.0}


def test_worker_crash_is_one_failed_trial(tmp_path, monkeypatch):
    monkeypatch.setattr(camp, "run_trial", _crashing_trial)  # the forked workers inherit it
    c = camp.CampaignSpec(config=CONFIG, trials=3, body_mass_kg=90.0, kinds=("box",), fractions=(0.0, 0.1))
    recs = camp.run_campaign(c, tmp_path, workers=2, progress=False)
    assert len(recs) == 12
    failed = [r for r in recs if not r["success"]]
    assert len(failed) == 1 and failed[0]["trial"] == 0 and "died" in failed[0]["error"]
    assert (tmp_path / "table.md").exists()


def _ok_trial(spec):
    keys = ("sim", "kind", "fraction", "mass_kg", "controller", "trial", "seed", "params")
    return {**{k: spec[k] for k in keys}, "success": True, "fell": False, "error": None, "com_height_err_final_m": 0.001}


def test_resume_runs_only_the_missing_trials(tmp_path, monkeypatch):
    monkeypatch.setattr(camp, "run_trial", _ok_trial)
    c = camp.CampaignSpec(config=CONFIG, trials=1, body_mass_kg=90.0, kinds=("box",), fractions=(0.0, 0.1))
    assert len(camp.run_campaign(c, tmp_path, progress=False)) == 4
    c2 = camp.CampaignSpec(config=CONFIG, trials=2, body_mass_kg=90.0, kinds=("box",), fractions=(0.0, 0.1))
    recs = camp.run_campaign(c2, tmp_path, progress=False, resume=True)
    assert len(recs) == 8 and len(camp.load_records(tmp_path / "trials.jsonl")) == 8
    assert sorted(r["trial"] for r in recs) == [0] * 4 + [1] * 4
    # a resume with nothing left to run still records the campaign's push maximum (here a share of the weight)
    c3 = dataclasses.replace(c2, push_max_weight=0.25)
    camp.run_campaign(c3, tmp_path, progress=False, resume=True)
    meta = json.loads((tmp_path / "campaign.json").read_text())
    assert meta["push_max_N"] == pytest.approx(0.25 * 90.0 * 9.81) and meta["push_max_weight"] == 0.25


def test_push_sweep_cells_push_relative_to_the_heading():
    """push_lateral / push_forward / push_backward: a 10 kg box, one cell per magnitude, the force at the
    cell's magnitude perpendicular to (or along) the planned heading at the push, in the same gait phase
    on every controller's clock (push.walk_phase)."""
    import math

    from acmpc.config import load_scenario
    from acmpc.planning import planned_heading

    c = camp.CampaignSpec(config=CONFIG, trials=4, body_mass_kg=90.0, kinds=("push_lateral", "push_forward", "push_backward"),
                          push_levels=(100.0, 175.0), controllers=("nominal", "adaptive"))
    specs = camp.trial_specs(c)
    assert len(specs) == 4 * 3 * 2 * 2
    assert {s["mass_kg"] for s in specs} == {camp.PUSH_PAYLOAD_KG} and {s["push_N"] for s in specs} == {100.0, 175.0}
    sides = set()
    for s in specs:
        sc = load_scenario(CONFIG, camp.trial_overrides(s))
        assert sc.payload.kind == "box" and sc.payload.mass == camp.PUSH_PAYLOAD_KG
        f = np.asarray(sc.push.force)
        assert np.linalg.norm(f) == pytest.approx(s["push_N"], rel=1e-4) and f[2] == 0.0
        h = planned_heading(sc.walk, sc.push.start_s)
        along = f[0] * math.cos(h) + f[1] * math.sin(h)
        across = -f[0] * math.sin(h) + f[1] * math.cos(h)
        if s["kind"] == "push_lateral":
            assert abs(along) < 1e-3 * s["push_N"]
            sides.add(np.sign(across))
        else:
            assert abs(across) < 1e-3 * s["push_N"]
            assert np.sign(along) == (1.0 if s["kind"] == "push_forward" else -1.0)
        assert 0.0 <= sc.push.walk_phase <= 1.0 and sc.push.duration_s == pytest.approx(0.2)
    assert sides == {-1.0, 1.0}  # left and right pushes among the trials


def test_push_limits_read_the_sweep():
    rows = [dict(kind="push_lateral", controller="adaptive", push_N=n, success_pct=p) for n, p in ((50, 100), (100, 100), (150, 95), (175, 100))]
    assert camp.push_limits(rows, ["adaptive"]) == {"push_lateral": {"adaptive": "100 (150 N: 95 %)"}}


def test_quadruped_cells_put_the_box_on_the_trunk():
    """trunk / trunk_uneven: a box on a quadruped's trunk at a jittered offset; uneven ground seeded per trial."""
    from acmpc.config import load_scenario

    cfg = str(Path(__file__).resolve().parents[1] / "configs" / "pybullet" / "laikago_trot.toml")
    c = camp.CampaignSpec(config=cfg, trials=3, sim="pybullet", kinds=("trunk", "trunk_uneven"), fractions=(0.0, 0.71),
                          controllers=("nominal", "adaptive"), seed=2)
    specs = camp.trial_specs(c)
    assert {s["mass_kg"] for s in specs} == {0.0, round(0.71 * 25.433, 2)}
    seeds = set()
    for s in specs:
        sc = load_scenario(cfg, camp.trial_overrides(s))
        assert sc.robot.name == "laikago" and sc.payload.kind == "box"
        assert max(abs(sc.payload.offset[0]), abs(sc.payload.offset[1])) <= c.jitter_m + 1e-9 and sc.payload.offset[2] == 0.1
        assert sc.pybullet.terrain == ("blocks" if s["kind"] == "trunk_uneven" else "flat")
        if s["kind"] == "trunk_uneven":
            seeds.add(sc.pybullet.terrain_seed)
    assert seeds == {2000, 2001, 2002}


def test_pushes_heavier_than_the_robot_are_warned_about(tmp_path, capsys) -> None:
    """The default random pushes (up to 80 N) are 3.3x Solo12's weight: measured on seed 71, its centroidal trunk cells
    at 30 / 60 % stood in 50 / 60 % of 10 trials, the same trials falling in both, and in 100 / 100 % with
    `--push-max-weight 0.5`.  The campaign says so before it starts (and in campaign.json); not for Talos (9 %)."""
    root = Path(__file__).resolve().parents[1] / "configs"
    solo = camp.CampaignSpec(config=str(root / "solo12_trot_payload.toml"), trials=1, kinds=("trunk",), fractions=(0.3,),
                             controllers=("adaptive",), overrides=("duration_s=0.2",))
    (w,) = camp.push_warnings(solo, camp.trial_specs(solo))
    assert w.startswith("--push-max: random pushes up to 80 N are 3.3x the robot's weight") and "--push-max-weight" in w
    camp.run_campaign(solo, tmp_path, progress=False)
    assert "acmpc campaign: warning: --push-max" in capsys.readouterr().err
    assert json.loads((tmp_path / "campaign.json").read_text())["warnings"] == [w]
    scaled = dataclasses.replace(solo, push_max_weight=0.5)
    assert camp.push_warnings(scaled, camp.trial_specs(scaled)) == []
    talos = camp.CampaignSpec(config=str(root / "walk_payload.toml"), trials=1, kinds=("box",), fractions=(0.1,))
    assert camp.push_warnings(talos, camp.trial_specs(talos)) == []


def test_cells_the_robot_cannot_have_are_refused_before_any_trial() -> None:
    """A trunk box on a two-foot robot (it would be a box in the hands under another name) and placo's biped walk on a
    point-foot robot (every trial was an error naming the robot "not a preset") are refused, naming the flag."""
    root = Path(__file__).resolve().parents[1] / "configs" / "pybullet"
    talos = camp.CampaignSpec(config=str(root / "walk_payload.toml"), trials=1, sim="pybullet", kinds=("trunk",), fractions=(0.1,))
    with pytest.raises(ValueError, match=r"--kinds: 'trunk' .* 'talos' walks on two feet \(allowed for it: box, front"):
        camp.trial_specs(talos)
    laikago = camp.CampaignSpec(config=str(root / "laikago_trot.toml"), trials=1, sim="pybullet", kinds=("trunk",),
                                fractions=(0.1,), controllers=("adaptive", "placo"))
    with pytest.raises(ValueError, match=r"--controllers: 'placo' .* 'laikago' has point feet \(allowed for it: nominal, adaptive\)"):
        camp.trial_specs(laikago)
    assert camp.trial_specs(dataclasses.replace(laikago, controllers=("adaptive",)))  # the trunk cell itself is fine


@pytest.mark.parametrize("config,payload_link,push_link", [
    ("walk.toml", "base_link", "torso_2_link"),          # Talos: as before
    ("g1_walk_payload.toml", "pelvis", "pelvis"),       # G1 has neither base_link nor torso_2_link
    ("laikago_trot.toml", "trunk", "trunk"),
])
def test_campaign_cells_name_links_the_robot_has(config: str, payload_link: str, push_link: str):
    """The front-load cell and the pushes used Talos' links (base_link, torso_2_link), so every G1 trial
    raised; their links are now the robot's own: the point load on the URDF's root link, the push on
    the torso the whole-body QP holds upright (a quadruped's trunk)."""
    from acmpc.config import load_scenario
    from acmpc.setup import build_setup

    cfg = str(Path(__file__).resolve().parents[1] / "configs" / "pybullet" / config)
    kinds = ("trunk",) if "laikago" in config else ("front",)
    c = camp.CampaignSpec(config=cfg, trials=1, sim="pybullet", kinds=kinds, fractions=(0.1,), controllers=("adaptive",), seed=3)
    for s in camp.trial_specs(c):
        sc = build_setup(load_scenario(cfg, camp.trial_overrides(s))).scenario
        assert (sc.payload.link, sc.push.link) == (payload_link, push_link)


def test_random_pushes_can_scale_with_the_robots_weight():
    """``--push-max`` is in N (80 N: 9 % of Talos's weight, 3.3x Solo12's); ``--push-max-weight`` gives the
    same share of every robot's weight.  Each trial's push is its drawn share of that maximum."""
    from acmpc.config import load_scenario

    base = dict(config=CONFIG, trials=3, kinds=("box",), fractions=(0.1,), controllers=("adaptive",))
    for mass in (90.0, 2.5):
        absolute = camp.trial_specs(camp.CampaignSpec(**base, body_mass_kg=mass))
        relative = camp.trial_specs(camp.CampaignSpec(**base, body_mass_kg=mass, push_max_weight=0.25))
        assert {s["push_max_N"] for s in absolute} == {80.0}
        assert [s["push_max_N"] for s in relative] == pytest.approx([0.25 * mass * 9.81] * len(relative))
        for s in relative:
            f = np.asarray(load_scenario(CONFIG, camp.trial_overrides(s)).push.force)
            assert np.linalg.norm(f) == pytest.approx(s["params"]["push_scale"] * 0.25 * mass * 9.81, abs=2e-4)  # written to 0.1 mN
    with pytest.raises(ValueError, match="--push-max-weight"):
        camp.trial_specs(camp.CampaignSpec(**base, body_mass_kg=90.0, push_max_weight=-1.0))


def test_putdown_cells_carry_the_box_from_the_start_and_put_it_down_while_walking():
    """putdown: the box carried from t = 0 and put down at U(0.2, 0.8) of the walk phase over U(0, 1) s,
    the same instant and ramp for every controller of a trial; the trial's other parameters are those the
    seed gave before this kind existed (its draws come last)."""
    from acmpc.config import load_scenario
    from acmpc.planning import stepping_interval

    cfg = str(Path(__file__).resolve().parents[1] / "configs" / "pybullet" / "walk.toml")
    c = camp.CampaignSpec(config=cfg, trials=4, sim="pybullet", kinds=("putdown",), fractions=(0.17,),
                          controllers=("placo", "adaptive"), seed=1, overrides=("walk.n_steps=6",))
    specs = camp.trial_specs(c)
    profiles = {}
    for s in specs:
        sc = load_scenario(cfg, camp.trial_overrides(s))
        pl = sc.payload
        assert pl.kind == "box" and pl.mass == s["mass_kg"] and pl.start_s == 0 and pl.ramp_s == 0
        (t0, f0), (t1, f1), (t2, f2) = pl.profile
        assert (t0, f0, f1, f2) == (0.0, 1.0, 1.0, 0.0)
        a, b = stepping_interval(sc.walk)
        assert a + 0.2 * (b - a) - 1e-3 <= t1 <= a + 0.8 * (b - a) + 1e-3 and 0.0 <= t2 - t1 <= 1.0 + 1e-3
        assert pl.fraction_at(0.0) == 1.0 and pl.fraction_at(t2 + 0.01) == 0.0
        profiles.setdefault(s["trial"], set()).add(pl.profile)
    assert len(profiles) == 4 and all(len(v) == 1 for v in profiles.values())  # paired across controllers
    assert len({next(iter(v)) for v in profiles.values()}) == 4  # and different between trials
    p = camp.sample_params(1, 0)
    assert list(p)[-3:] == ["putdown_phase", "putdown_ramp_s", "lateral_unit"]


def test_speed_range_and_lateral_speed_draws_keep_every_other_parameter():
    """--speed-range and --lateral-max: each trial's forward speed is its U(0.1, 0.3) draw mapped onto the
    range, its lateral speed U(-v, v) a draw after all the others; the defaults give the paper's trials
    (the same overrides, no lateral speed), and every other parameter stays what the seed gave."""
    from acmpc.config import load_scenario

    cfg = str(ROOT / "configs" / "pybullet" / "a1_trot_payload.toml")
    base = dict(config=cfg, trials=6, sim="pybullet", kinds=("trunk",), fractions=(0.2,), controllers=("adaptive",),
                seed=4, body_mass_kg=13.7)
    plain = camp.trial_specs(camp.CampaignSpec(**base))
    assert plain == camp.trial_specs(camp.CampaignSpec(**base, speed_range=(0.1, 0.3), lateral_max=0.0))
    assert not any(o.startswith("walk.lateral_speed") for s in plain for o in camp.trial_overrides(s))
    omni = camp.trial_specs(camp.CampaignSpec(**base, speed_range=(-0.2, 0.4), lateral_max=0.15))
    fwd, lat = [], []
    for a, b in zip(plain, omni):
        pa, pb = a["params"], b["params"]
        assert {k: v for k, v in pa.items() if k != "forward_speed"} == {k: v for k, v in pb.items() if k not in ("forward_speed", "lateral_speed")}
        u = (pa["forward_speed"] - 0.1) / 0.2
        assert pb["forward_speed"] == pytest.approx(-0.2 + 0.6 * u, abs=1e-12)
        assert pb["lateral_speed"] == pytest.approx(0.15 * pa["lateral_unit"], abs=1e-12)
        walk = load_scenario(cfg, camp.trial_overrides(b)).walk
        assert walk.forward_speed == pb["forward_speed"] and walk.lateral_speed == pb["lateral_speed"]
        fwd.append(walk.forward_speed)
        lat.append(walk.lateral_speed)
        # the push instant does not depend on the speeds
        assert [o for o in camp.trial_overrides(a) if o.startswith("push.start_s")] == \
            [o for o in camp.trial_overrides(b) if o.startswith("push.start_s")]
    assert min(fwd) >= -0.2 and max(fwd) <= 0.4 and max(map(abs, lat)) <= 0.15
    assert min(fwd) < 0.1 and any(v < 0 for v in lat) and any(v > 0 for v in lat)  # the draws spread over the ranges
    # on the command line a range may start with a minus sign
    from acmpc.cli import _join_negative_values, _parser

    args = _parser().parse_args(_join_negative_values(["campaign", cfg, "--speed-range", "-0.2,0.4", "--lateral-max", "0.15"]))
    assert args.speed_range == "-0.2,0.4" and args.lateral_max == 0.15
    for bad, needle in (({"speed_range": (0.3, 0.1)}, "--speed-range"), ({"speed_range": (0.1,)}, "--speed-range"),
                        ({"lateral_max": -0.1}, "--lateral-max"), ({"lateral_max": float("nan")}, "--lateral-max")):
        with pytest.raises(ValueError, match=needle):
            camp.CampaignSpec(**base, **bad)


@pytest.mark.parametrize("flags,needle", [
    (["--fractions", "-0.1"], "--fractions"), (["--fractions", "abc"], "--fractions"), (["--push-levels", "50,x"], "--push-levels"),
    (["--trials", "0"], "--trials"), (["--workers", "0"], "--workers"), (["--push-max", "-5"], "--push-max"),
    (["--jitter", "nan"], "--jitter"), (["--trial-timeout", "-1"], "--trial-timeout"), (["--max-h-err", "0"], "--max-h-err"),
    (["--speed-range", "0.3,0.1"], "--speed-range"), (["--speed-range", "fast"], "--speed-range"), (["--lateral-max", "-1"], "--lateral-max"),
    (["--report"], "--report"),  # no trials.jsonl there
    (["--out", "A_FILE"], "--out"),  # a file, not a directory
])
def test_bad_campaign_flags_name_the_flag(flags: list[str], needle: str, tmp_path, capsys) -> None:
    import argparse

    p = argparse.ArgumentParser()
    camp.add_arguments(p)
    (tmp_path / "A_FILE").write_text("")
    flags = [str(tmp_path / f) if f == "A_FILE" else f for f in flags]
    args = p.parse_args([CONFIG, "--out", str(tmp_path), "--no-progress", *flags])
    assert camp.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"acmpc: error: {needle}:"), err
    assert not (tmp_path / "trials.jsonl").exists()  # nothing ran
