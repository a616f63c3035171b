"""Walking commands that change while the robot walks ([[schedule]]): parsing, the replanned walk, PyBullet."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from acmpc.config import load_scenario, scenario_from_dict
from acmpc.exceptions import ConfigError

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "configs" / "pybullet" / "walk_schedule.toml"


def test_schedule_entries_are_validated_and_named() -> None:
    sc = load_scenario(DEMO)
    assert [c.t for c in sc.schedule] == [4.0, 10.4, 11.6] and sc.schedule[2].forward_speed == -0.15
    with pytest.raises(ConfigError, match=r"schedule\[1\]\.n_steps"):
        scenario_from_dict({"duration_s": 5.0, "schedule": [{"t": 1.0}, {"t": 2.0, "n_steps": -1}]})
    with pytest.raises(ConfigError, match=r"schedule\[0\]\.speed: unknown key"):
        scenario_from_dict({"duration_s": 5.0, "schedule": [{"t": 1.0, "speed": 0.1}]})
    with pytest.raises(ConfigError, match="schedule: entries must be in time order"):
        scenario_from_dict({"duration_s": 5.0, "schedule": [{"t": 2.0}, {"t": 1.0}]})
    with pytest.raises(ConfigError, match="duration_s"):
        scenario_from_dict({"schedule": [{"t": 1.0}]})
    with pytest.raises(ConfigError, match="schedule: expected an array of tables"):
        scenario_from_dict({"duration_s": 5.0, "schedule": {"t": 1.0}})


QUAD_DEMO = ROOT / "configs" / "pybullet" / "laikago_trot_schedule.toml"


def test_a_quadruped_trot_follows_a_command_schedule(tmp_path: Path) -> None:
    """Laikago's schedule on the exact centroidal dynamics: a left turn while trotting, sideways, stop,
    back; the trot replans at each change (`replan_trot`), ends at the commanded heading, and the
    12 kg box is still estimated.  The run goes on 2 s past the demo's 15.5 s: the stop at the end of the
    walk back leaves the CoM swaying +-2 cm with the horizontal estimate (up to 16 N, gone by 16.5 s,
    measured on 2026-12-17), and where in that sway the demo's last instant falls differs between
    machines (AVX2 / AVX-512 builds of the solver) and with the solver's set-ups: the walk back is
    measured to the settled end."""
    from acmpc.centroidal_sim import build_setup, run_centroidal

    setup = build_setup(load_scenario(QUAD_DEMO, ['sim="centroidal"', "output.plots=false", "duration_s=17.5"]))
    s = run_centroidal(setup, tmp_path)
    assert not s["fell"] and s["qp_failures"] == 0
    assert [(r["t"], r["n_steps"]) for r in s["replans"]] == [(2.5, 13), (7.5, 8), (10.5, 0), (11.5, 6)]
    plan = setup.controller.plan
    assert all(abs(f.yaw) < 1e-12 for f in plan.footsteps if f.t_start <= 2.5)  # started footsteps stay
    assert abs(np.degrees(plan.footsteps[-1].yaw) - 90.0) < 0.5
    log = np.load(tmp_path / "log.npz")
    t, com, ref = log["t"], log["com"], log["com_ref"]
    at = lambda tt: np.searchsorted(t, tt)  # noqa: E731
    ctrl = setup.controller
    feet = lambda tt: np.mean([ctrl.footholds.place(f)[0] for f in plan.stance(tt)], axis=0)  # noqa: E731 - planned footholds
    # heading 90 deg: sideways to the right is world +x, backwards is world -y.  The commands move the planned
    # footholds: 8 sideways steps of 3.5 cm (7.5 s to the stop), 6 backwards steps of 5.25 cm (from 11.5 s)
    side, back = feet(11.4) - feet(7.5), feet(17.4) - feet(11.4)
    assert side[0] > 0.2 and abs(side[1]) < 0.05 and back[1] < -0.2 and abs(back[0]) < 0.1
    # The CoM comes along, but its sideways part varies with the machine's solver build: each replan starts from
    # the landed feet, which the MPC's footstep adjustment had moved (up to its 10 cm bound, a direction its cost
    # barely weighs) during the turn and the stop.  Measured 2026-12-24 on 7.5 -> 11.4 s: piqp's AVX-512 build
    # 0.15 m, clarabel 0.24 m, for footholds moved 0.25-0.26 m (the AVX2 build gave > 0.2 m from 7.5 to 10.5 s
    # before).  So: at least half the footholds' move sideways, the whole walk back, and settled on its reference
    # (the stop at the end of the walk back leaves a sway of +-2 cm, gone by 16.5 s).
    com_side, com_back = com[at(11.4)] - com[at(7.5)], com[at(17.4)] - com[at(11.5)]
    assert com_side[0] > 0.5 * side[0] and com_back[1] < -0.2
    assert np.linalg.norm(com[at(17.4)] - ref[at(17.4)]) < 0.01
    assert s["theta_rel_err"] < 0.01 and s["com_height_err_final_m"] < 0.005


def test_command_change_mid_walk_replans_and_is_logged(tmp_path: Path) -> None:
    """The demo's schedule on the exact centroidal dynamics: each change replans at its time, the log
    carries the command followed, the turn ends at the commanded heading, and the payload is still
    estimated."""
    from acmpc.centroidal_sim import build_setup, run_centroidal

    setup = build_setup(load_scenario(DEMO, ['sim="centroidal"', "output.plots=false"]))
    s = run_centroidal(setup, tmp_path)
    assert not s["fell"] and s["qp_failures"] == 0
    assert [(r["t"], r["reason"], r["n_steps"]) for r in s["replans"]] == [(4.0, "schedule", 6), (10.4, "schedule", 0), (11.6, "schedule", 4)]
    log = np.load(tmp_path / "log.npz")
    t, cmd = log["t"], log["command"]
    np.testing.assert_allclose(cmd[t < 4.0][-1], [0.2, 0.0, 0.0])
    np.testing.assert_allclose(cmd[(t >= 4.0) & (t < 10.4)][0], [0.1, 0.0, 0.39])
    np.testing.assert_allclose(cmd[-1], [-0.15, 0.0, 0.0])
    heading = float(setup.controller.reference.heading(s["duration_s"] - 0.1))
    assert abs(np.degrees(heading) - 89.4) < 0.5
    # started footsteps stay: the plan's first six footsteps are the original walk's (heading 0)
    assert all(abs(f.yaw) < 1e-12 for f in setup.controller.plan.footsteps[:6])
    # walking back: the CoM ends behind where it stopped, along the new heading
    stop = log["com"][np.searchsorted(t, 11.6)]
    back = log["com"][-1] - stop
    fwd = np.array([np.cos(heading), np.sin(heading)])
    assert float(back[:2] @ fwd) < -0.3
    assert s["theta_rel_err"] < 0.01 and s["com_height_err_final_m"] < 0.005


@pytest.mark.slow
def test_schedule_demo_walks_in_pybullet() -> None:
    from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

    s = run_pybullet(build_pybullet(load_scenario(DEMO, ["output.plots=false", "output.video=false"])), None, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0
    assert len(s["replans"]) == 3 and s["com_height_err_final_m"] < 0.005


@pytest.mark.slow
def test_a_box_carried_from_a_to_b_and_put_down_then_walking_back(tmp_path: Path) -> None:
    """`configs/pybullet/walk_carry.toml`: a `payload.profile` (picked up at 0.5-1.5 s, put down at 9-10 s)
    with a `[[schedule]]` (walk back from 11 s).  The box is estimated while carried, the estimate goes
    back to zero once it is put down, and the robot ends near where it started.  (After the walk stops at
    7.1 s, the estimate rings by +-17 N for about a second.)"""
    from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

    sc = load_scenario(ROOT / "configs" / "pybullet" / "walk_carry.toml", ["output.plots=false", "output.video=false"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0 and len(s["replans"]) == 1
    log = np.load(tmp_path / "log.npz")
    t, com, th = log["t"], log["com"], log["theta_hat"]
    load = sc.payload.mass * 9.81
    stop = (t > 8.5) & (t < 9.0)  # at B, still carrying
    assert np.all(com[stop, 0] - com[0, 0] > 0.7), com[stop, 0]
    assert np.abs(th[stop, 2] + load).max() < 0.05 * load
    back = (t > 10.6) & (t < 11.0)  # put down, not yet walking back
    assert np.abs(th[back, 2]).max() < 0.05 * load
    assert abs(com[-1, 0] - com[0, 0]) < 0.3 and s["theta_err_N"] < 0.05 * load and s["com_height_err_final_m"] < 0.005


@pytest.mark.slow
def test_quadruped_schedule_trots_in_pybullet() -> None:
    from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

    s = run_pybullet(build_pybullet(load_scenario(QUAD_DEMO, ["output.plots=false", "output.video=false"])), None, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0
    assert len(s["replans"]) == 4 and s["com_height_err_final_m"] < 0.005 and s["theta_rel_err"] < 0.02


def test_schedule_gait_and_timing_are_validated_and_kept_when_not_given() -> None:
    from acmpc.config import CommandChange
    from acmpc.planning import WalkCommand

    with pytest.raises(ConfigError, match=r"^schedule\[0\]\.gait: got 'gallop'; allowed: trot, pace, bound, crawl"):
        scenario_from_dict({"duration_s": 5.0, "schedule": [{"t": 1.0, "gait": "gallop"}]})
    with pytest.raises(ConfigError, match=r"^schedule\[0\]\.single_support_s: must be a duration > 0"):
        scenario_from_dict({"duration_s": 5.0, "schedule": [{"t": 1.0, "single_support_s": -0.3}]})
    cmd = WalkCommand(gait="crawl", single_support_s=0.4, double_support_s=0.2)
    kept = CommandChange(t=1.0, forward_speed=0.1, n_steps=3).applied_to(cmd)
    assert (kept.gait, kept.single_support_s, kept.double_support_s, kept.forward_speed, kept.n_steps) == ("crawl", 0.4, 0.2, 0.1, 3)
    new = CommandChange(t=1.0, gait="trot", single_support_s=0.3, double_support_s=0.05).applied_to(cmd)
    assert (new.gait, new.single_support_s, new.double_support_s) == ("trot", 0.3, 0.05)


def test_a_two_foot_robot_refuses_a_quadruped_gait() -> None:
    from acmpc.centroidal_sim import build_setup

    for extra in (["walk.gait=\"crawl\""], ["duration_s=6.0", "schedule=[{t = 1.0, gait = \"pace\"}]"]):
        with pytest.raises(ConfigError, match=r"^walk\.gait: a two-foot robot walks"):
            build_setup(load_scenario(ROOT / "configs" / "walk.toml", ["output.plots=false", *extra]))
    ctrl = build_setup(load_scenario(ROOT / "configs" / "walk.toml", ["output.plots=false"])).controller
    with pytest.raises(ConfigError, match=r"^walk\.gait: a two-foot robot walks"):  # the same from code
        ctrl.replan(1.0, dataclasses.replace(ctrl.command, gait="crawl"))


def test_a_quadruped_switches_from_a_trot_to_a_crawl_while_walking(tmp_path: Path) -> None:
    """Laikago with the 18 kg (71 %) box on the exact centroidal dynamics: it trots, then a [[schedule]] entry
    changes the gait and the step timing (a crawl, one foot at a time, 0.4 s swings and 0.2 s four-foot stances),
    and the last one stops.  After the change every swing lifts one foot and three stand; the box is still
    estimated."""
    from acmpc.centroidal_sim import build_setup, run_centroidal

    sc = load_scenario(ROOT / "configs" / "laikago_trot_payload.toml", [
        "output.plots=false", "output.progress=false", "duration_s=12.0",
        "schedule=[{t = 2.5, forward_speed = 0.1, n_steps = 12, gait = \"crawl\", single_support_s = 0.4, double_support_s = 0.2},"
        " {t = 9.5, n_steps = 0}]"])
    setup = build_setup(sc)
    s = run_centroidal(setup, tmp_path)
    assert not s["fell"] and s["qp_failures"] == 0
    assert [(r["t"], r["n_steps"]) for r in s["replans"]] == [(2.5, 12), (9.5, 0)]
    plan = setup.controller.plan
    touchdowns = sorted({f.t_start for f in plan.footsteps if f.t_start > 2.5})
    after = [sorted(f.foot for f in plan.footsteps if f.t_start == td) for td in touchdowns]
    assert len(after[0]) == 2  # the trot pair in the air at 2.5 s lands as planned
    assert all(len(feet) == 1 for feet in after[1:]) and len(after) >= 9  # then one foot at a time
    assert np.allclose(np.diff(touchdowns[1:]), 0.6)
    log = np.load(tmp_path / "log.npz")
    act = log["active"][log["t"] > 3.5]
    assert act.sum(axis=1).min() >= 3  # point feet: never fewer than three on the ground while crawling
    assert s["theta_rel_err"] < 0.01 and s["com_height_err_final_m"] < 0.005


@pytest.mark.slow
def test_a_quadruped_switches_to_a_crawl_and_picks_up_a_heavy_box_in_pybullet(tmp_path: Path) -> None:
    """`configs/pybullet/laikago_gait_schedule.toml`: Laikago trots, crawls from t = 2.5 s, and picks up an unknown
    35 kg (138 %) box over 4-5 s while crawling.  After the switch no more than one foot is planned in the air; the box
    is estimated and the walk ends level (measured: theta_rel_err 0.0054, final height error 0.47 mm)."""
    from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

    sc = load_scenario(ROOT / "configs" / "pybullet" / "laikago_gait_schedule.toml", ["output.plots=false", "output.video=false"])
    s = run_pybullet(build_pybullet(sc), tmp_path, video=False)
    assert not s["fell"] and s["wbc_failures"] == 0 and s["qp_failures"] == 0, s
    assert [(r["t"], r["reason"]) for r in s["replans"]] == [(2.5, "schedule")]
    log = np.load(tmp_path / "log.npz")
    t, act = log["t"], log["active"]
    assert act[(t > 0.5) & (t < 2.5)].sum(axis=1).min() == 2  # trotting: a diagonal pair in the air
    assert act[t > 3.0].sum(axis=1).min() == 3  # crawling: one foot at a time
    assert s["theta_rel_err"] < 0.05 and s["com_height_err_final_m"] < 0.005
