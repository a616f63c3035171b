"""Whole-body QP: torque limits hold, pruned torque rows change nothing, stance forces realise the command."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from acmpc.robot import load_pinocchio_model, load_robot, robot_preset
from acmpc.wbc import WbcCommand, WbcSettings, WholeBodyController


@pytest.fixture(scope="module")
def talos():
    spec = robot_preset("talos")
    return spec, load_pinocchio_model(spec), load_robot(spec)


def make(talos, **kw) -> WholeBodyController:
    spec, model, robot = talos
    return WholeBodyController(
        model, (spec.left_sole_frame, spec.right_sole_frame), (robot.left.corners, robot.right.corners),
        "torso_2_link", np.asarray(robot.q_ref), dataclasses.replace(WbcSettings(), **kw),
    )


def standing_command(robot, extra_mass: float = 0.0) -> WbcCommand:
    model_com = np.zeros(3)
    f = np.zeros((8, 3))
    f[:, 2] = (robot.mass + extra_mass) * 9.81 / 8
    return WbcCommand(stance=(True, True), forces=f, com=model_com, com_vel=np.zeros(3), com_acc=np.zeros(3), heading=0.0, swing=(None, None))


def test_static_stance_realises_the_forces(talos) -> None:
    spec, model, robot = talos
    wbc = make(talos)
    q, v = np.asarray(robot.q_ref), np.zeros(model.nv)
    cmd = standing_command(robot)
    cmd.com = np.asarray(pin.centerOfMass(model, model.createData(), q))
    out = wbc.compute(q, v, cmd)
    assert out.status == "solved"
    total = out.forces.sum(0)
    assert abs(total[2] - robot.mass * 9.81) <= 1.0, total
    # the evenly split command is not moment-consistent with q_ref's CoM offset (6 mm): the QP trades a
    # little horizontal force for the CoM task, bounded here at 1 % of the weight
    assert np.linalg.norm(total[:2]) <= 0.01 * robot.mass * 9.81, total
    assert np.all(np.abs(out.tau) <= wbc.tau_max + 1e-6)


def test_pruned_torque_rows_give_the_full_solution(talos) -> None:
    spec, model, robot = talos
    rng = np.random.default_rng(0)
    q = np.asarray(robot.q_ref).copy()
    q[7:] += rng.normal(scale=0.02, size=model.nq - 7)
    v = rng.normal(scale=0.1, size=model.nv)
    cmd = standing_command(robot, extra_mass=10.0)
    cmd.com = np.asarray(pin.centerOfMass(model, model.createData(), q)) + np.array([0.01, 0.0, 0.0])
    full = make(talos, torque_rows_above=0.0)
    pruned = make(talos, torque_rows_above=0.5)
    for _ in range(3):  # the pruned controller uses the last torques to pick its rows
        a = full.compute(q, v, cmd)
        b = pruned.compute(q, v, cmd)
    np.testing.assert_allclose(b.tau, a.tau, atol=1e-6)


def test_a_binding_torque_limit_is_respected(talos) -> None:
    spec, model, robot = talos
    q, v = np.asarray(robot.q_ref), np.zeros(model.nv)
    wbc = make(talos)
    cmd = standing_command(robot)
    cmd.com = np.asarray(pin.centerOfMass(model, model.createData(), q)) + np.array([0.05, 0.0, 0.0])
    free = wbc.compute(q, v, cmd).tau
    j = int(np.argmax(np.abs(free)))
    wbc.last_tau = np.zeros_like(free)  # the pruned rows would miss joint j: the check must catch it
    wbc.tau_max = wbc.tau_max.copy()
    wbc.tau_max[j] = 0.5 * abs(free[j])
    out = wbc.compute(q, v, cmd)
    assert out.status == "solved"
    assert abs(out.tau[j]) <= wbc.tau_max[j] * (1 + 1e-6), (out.tau[j], wbc.tau_max[j])


def test_arm_posture_weight_selects_the_arm_joints(talos) -> None:
    spec, model, robot = talos
    wbc = make(talos, w_posture=0.1, w_posture_arms=2.0)
    names = [n for n in model.names[2:]]  # one velocity per actuated joint on Talos
    assert len(names) == model.nv - 6
    for name, w in zip(names, wbc.posture_weights):
        assert w == (2.0 if name.startswith("arm_") else 0.1), name
    assert int(np.sum(wbc.posture_weights == 2.0)) == 14
