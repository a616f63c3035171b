"""Re-anchoring a walk after a catching step: the rest of the walk starts from where the feet landed."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from acmpc.centroidal_sim import build_setup
from acmpc.config import load_scenario
from acmpc.exceptions import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _controller(*overrides: str):
    sc = load_scenario(ROOT / "configs" / "walk.toml", ["output.progress=false", *overrides])
    return build_setup(sc).controller


def _land_sideways(ctrl, offset_m: float) -> tuple[float, object]:
    """Land the walk's second footstep ``offset_m`` [m] outwards of its plan (a catching step); returns
    (a time in the double support after it, that footstep)."""
    plan = ctrl.plan
    step = sorted((f for f in plan.footsteps if f.t_start > 0.0), key=lambda f: f.t_start)[1]
    t = step.t_start + 0.05
    ctrl.commit_touchdowns(t)  # everything up to it lands on its plan
    side = ctrl._foot_side[step.foot]
    out = np.array([-math.sin(step.yaw), math.cos(step.yaw), 0.0]) * side * offset_m
    ctrl.land(step, np.asarray(step.position, float) + out, float(step.yaw))
    return t, step


def test_a_step_landed_far_sideways_re_anchors_the_rest_of_the_walk() -> None:
    ctrl = _controller("controller.reanchor=true", "controller.reanchor_threshold_m=0.08")
    n_left = ctrl.remaining_steps(0.0)
    t, caught = _land_sideways(ctrl, 0.15)
    left_before = ctrl.remaining_steps(t)
    ctrl._reanchor_after_catch(t)
    assert [r["reason"] for r in ctrl.replans] == ["reanchor"]
    assert ctrl.remaining_steps(t) == left_before < n_left  # same number of steps to go
    landed = ctrl.footholds.landed[caught.index][0][:2]
    other = next(f for f in ctrl.plan.footsteps if f.t_start > t and f.foot != caught.foot)
    # the next step of the other foot is placed a foot spacing across from the landed foot, not on the old path
    across = np.array([-math.sin(other.yaw), math.cos(other.yaw)])
    gap = float(np.dot(landed - np.asarray(other.position[:2]), across)) * ctrl._foot_side[caught.foot]
    assert gap == pytest.approx(ctrl.feet.foot_spacing, abs=0.03), gap
    ctrl._reanchor_after_catch(t + 0.01)  # once per catching step
    assert len(ctrl.replans) == 1


def test_a_step_landed_near_its_plan_or_with_the_feature_off_keeps_the_plan() -> None:
    for overrides, offset in ((("controller.reanchor=true",), 0.03), (("controller.reanchor=false",), 0.15)):
        ctrl = _controller(*overrides)
        plan = ctrl.plan
        t, _ = _land_sideways(ctrl, offset)
        ctrl._reanchor_after_catch(t)
        assert ctrl.replans == [] and ctrl.plan is plan, (overrides, offset)


def test_reanchor_settings_are_validated() -> None:
    with pytest.raises(ConfigError, match="reanchor_threshold_m"):
        _controller("controller.reanchor_threshold_m=0")
    with pytest.raises(ConfigError, match="reanchor"):
        _controller("controller.reanchor=1")
