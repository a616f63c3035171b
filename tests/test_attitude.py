"""Attitude feedback and the moment estimate (acmpc.attitude): algebra, the MPC's prediction, the WBC's dynamics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from acmpc.adaptation import AdaptiveGains
from acmpc.attitude import AttitudeGains, MomentEstimator, attitude_error
from acmpc.contacts import ContactSet, sphere_foot
from acmpc.exceptions import ConfigError
from acmpc.mpc import MpcQP, MpcSettings
from acmpc.robot import load_quadruped, quadruped_preset, resolve_robot_path
from acmpc.wbc import WbcCommand, WbcSettings, WholeBodyController

from test_mpc_builder import MASS, SOLES, random_point, random_tick


def test_attitude_error_is_the_world_rotation_vector() -> None:
    roll = pin.rpy.rpyToMatrix(0.1, 0.0, 0.0)
    np.testing.assert_allclose(attitude_error(roll, 0.0), [0.1, 0.0, 0.0], atol=1e-12)
    # pitched by 0.05 at heading 0.7: the error is about the heading's lateral axis, in world axes
    R = pin.rpy.rpyToMatrix(0.0, 0.0, 0.7) @ pin.rpy.rpyToMatrix(0.0, 0.05, 0.0)
    e = attitude_error(R, 0.7)
    np.testing.assert_allclose(e, 0.05 * np.array([-np.sin(0.7), np.cos(0.7), 0.0]), atol=1e-12)
    # a heading error is a yaw error
    np.testing.assert_allclose(attitude_error(pin.rpy.rpyToMatrix(0, 0, 0.3), 0.1), [0, 0, 0.2], atol=1e-12)


def test_moment_estimator_integrates_and_projects() -> None:
    est = MomentEstimator(AttitudeGains(gamma=(10.0, 0.0, 5.0), moment_max=3.0))
    assert est.enabled
    est.update(np.array([1.0, 1.0, -1.0]), 0.1)
    np.testing.assert_allclose(est.tau_hat, [1.0, 0.0, -0.5])
    for _ in range(100):
        est.update(np.array([1.0, 1.0, -1.0]), 0.1)
    np.testing.assert_allclose(est.tau_hat, [3.0, 0.0, -3.0])  # the box
    assert not MomentEstimator(AttitudeGains()).enabled


def test_moment_estimate_turns_with_the_heading() -> None:
    """A moment fixed in the trunk's frame (a load ahead of it: pitch) stays estimated while the robot
    turns: the estimate lives in the heading frame, so after a 90 deg turn the same body-pitch moment,
    now about world -x, needs no re-adaptation, and a pitch-only gain still sees it."""
    est = MomentEstimator(AttitudeGains(gamma=(0.0, 10.0, 0.0), moment_max=10.0))
    for _ in range(2):  # a pitch error at heading 0
        est.update(np.array([0.0, 1.0, 0.0]), 0.1)
    np.testing.assert_allclose(est.tau_hat, [0.0, 2.0, 0.0], atol=1e-12)
    est.update(np.zeros(3), 0.1, heading=np.pi / 2)  # turned: the estimate turns with it
    np.testing.assert_allclose(est.tau_hat, [-2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(est.tau_local, [0.0, 2.0, 0.0], atol=1e-12)
    est.update(np.array([-1.0, 0.0, 0.0]), 0.1, heading=np.pi / 2)  # the body-pitch error, now about world -x
    np.testing.assert_allclose(est.tau_hat, [-3.0, 0.0, 0.0], atol=1e-12)
    world = MomentEstimator(AttitudeGains(gamma=(0.0, 10.0, 0.0), moment_max=10.0))
    world.update(np.array([-1.0, 0.0, 0.0]), 0.1)  # at heading 0 the same world error is a roll: gain 0
    np.testing.assert_allclose(world.tau_hat, 0.0)


@pytest.mark.parametrize("field,value", [("kp", (1.0, -1.0, 0.0)), ("gamma", (np.nan, 0.0, 0.0)), ("moment_max", -1.0), ("kp", (1.0, 2.0))])
def test_bad_gains_name_the_field(field: str, value) -> None:
    with pytest.raises(ConfigError, match=f"attitude.{field}"):
        AttitudeGains(**{field: value})


def test_mpc_predicts_with_the_moment_estimate() -> None:
    """tau_hat enters the angular-momentum dynamics of every knot: the residual moves by dt tau_hat."""
    rng = np.random.default_rng(11)
    N, S = 4, 2
    qp = MpcQP(MpcSettings(horizon=N, step_slots=S), AdaptiveGains(), MASS, SOLES)
    tick = random_tick(rng, N, S)
    z = random_point(qp, tick, rng)
    tau = np.array([3.0, -2.0, 1.0])
    r0 = qp.nonlinear_residuals(z, tick)["dynamics"].reshape(N, 9)
    r1 = qp.nonlinear_residuals(z, dataclasses.replace(tick, moment_hat=tau))["dynamics"].reshape(N, 9)
    np.testing.assert_allclose(r0[:, 6:9] - r1[:, 6:9], np.tile(qp.settings.dt * tau, (N, 1)), atol=1e-9)
    np.testing.assert_allclose(r0[:, :6], r1[:, :6], atol=1e-12)
    # and the linear QP agrees with the nonlinear residual at knot 0 (exact there)
    from test_mpc_builder import lin_at

    prob = qp.build_full(dataclasses.replace(tick, moment_hat=tau), lin_at(qp, z, tick))
    np.testing.assert_allclose((prob.A @ z - prob.b)[:9], r1[0], atol=1e-8)


def test_wbc_realises_an_external_moment_through_the_feet() -> None:
    """A pure moment on the trunk, known to the WBC, is balanced by the foot forces (standing Laikago)."""
    robot = load_quadruped(quadruped_preset("laikago"))
    model = pin.buildModelFromUrdf(resolve_robot_path(robot.spec.urdf), pin.JointModelFreeFlyer())
    contacts = ContactSet(tuple(sphere_foot(f, c, robot.spec.foot_radius) for f, c in zip(robot.spec.foot_frames, robot.spec.foot_centres)))
    wbc = WholeBodyController(model, contacts, robot.spec.trunk_frame, np.asarray(robot.q_ref), dataclasses.replace(WbcSettings(), w_force=1e-3))
    q, v = np.asarray(robot.q_ref), np.zeros(model.nv)
    data = model.createData()
    com = np.asarray(pin.centerOfMass(model, data, q))
    pin.framesForwardKinematics(model, data, q)
    pts = np.array([data.oMf[model.getFrameId(f)].translation - [0, 0, robot.spec.foot_radius] for f in robot.spec.foot_frames])
    f = np.zeros((4, 3))
    f[:, 2] = robot.mass * 9.81 / 4
    moment = np.array([-6.0, 4.0, 0.0])
    cmd = WbcCommand(stance=(True,) * 4, forces=f, com=com, com_vel=np.zeros(3), com_acc=np.zeros(3), heading=0.0,
                     swing=(None,) * 4, external_moments=((robot.spec.trunk_frame, moment),))
    out = wbc.compute(q, v, cmd)
    assert out.status == "solved"
    foot_moment = sum(np.cross(pts[k] - com, out.forces[k]) for k in range(4))
    # the tasks keep the trunk still, so the feet cancel the moment (to the few % the posture/CoM tasks trade)
    np.testing.assert_allclose(foot_moment[:2], -moment[:2], atol=0.1 * np.linalg.norm(moment))
    without = wbc.compute(q, v, dataclasses.replace(cmd, external_moments=()))
    assert np.linalg.norm(sum(np.cross(pts[k] - com, without.forces[k]) for k in range(4))[:2]) < 0.5


def test_controller_reference_feeds_back_the_attitude_and_estimates_the_moment() -> None:
    """hw_ref = -I kp e_R (no turn) and tau_hat integrates gamma (h_w - hw_ref); zero gains change nothing."""
    from pathlib import Path

    from acmpc.centroidal_sim import build_setup
    from acmpc.config import load_scenario

    cfg = Path(__file__).resolve().parents[1] / "configs" / "laikago_trot_payload.toml"
    sc = load_scenario(cfg, ["attitude.kp=[8, 8, 0]", "attitude.gamma=[64, 64, 0]"])
    setup = build_setup(sc)
    ctrl = setup.controller
    R = pin.rpy.rpyToMatrix(0.05, -0.02, 0.0)
    out = ctrl.step(0.0, setup.x0, rotation=R)
    e = attitude_error(R, 0.0)
    want = -setup.robot.inertia @ (np.array([8.0, 8.0, 0.0]) * e)
    np.testing.assert_allclose(out.info.attitude_err, e, atol=1e-12)
    np.testing.assert_allclose(out.info.hw_ref, want, atol=1e-9)
    np.testing.assert_allclose(out.info.moment_hat, ctrl.period * 64.0 * np.array([1, 1, 0]) * (setup.x0[6:9] - want), atol=1e-9)
    plain = build_setup(load_scenario(cfg, ["attitude.kp=[0, 0, 0]", "attitude.gamma=[0, 0, 0]"])).controller.step(0.0, setup.x0, rotation=R)
    np.testing.assert_allclose(plain.info.hw_ref, 0.0, atol=1e-12)
    np.testing.assert_allclose(plain.info.moment_hat, 0.0)


def test_attitude_momentum_turns_with_the_heading() -> None:
    """The feedback uses the inertia of the turned robot: rotating the error and the heading by psi
    rotates the result by psi (a robot that has turned 90 deg rolls with its roll inertia)."""
    from acmpc.attitude import attitude_momentum

    inertia = np.array([[0.2, 0.01, 0.0], [0.01, 0.9, 0.02], [0.0, 0.02, 1.0]])  # roll axis softer than pitch
    kp = np.array([8.0, 8.0, 2.0])
    dts = np.linspace(0.0, 1.0, 11)
    err = np.array([0.05, -0.02, 0.01])
    at0 = attitude_momentum(err, kp, dts, inertia, np.zeros(11))
    np.testing.assert_allclose(at0[0], inertia @ (kp * err))
    for psi in (0.7, np.pi / 2, -2.0):
        c, s = np.cos(psi), np.sin(psi)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        got = attitude_momentum(Rz @ err, kp, dts, inertia, np.full(11, psi))
        np.testing.assert_allclose(got, at0 @ Rz.T, atol=1e-12)
    # at 90 deg a pure roll error (about the body's x = world y) meets the roll inertia, 0.2, not the pitch one
    roll = attitude_momentum(np.array([0.0, 0.1, 0.0]), kp, dts[:1], inertia, np.array([np.pi / 2]))[0]
    assert abs(roll[1] - 0.2 * 8.0 * 0.1) < 1e-12
