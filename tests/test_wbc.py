"""Whole-body QP: torque limits hold, pruned torque rows change nothing, stance forces realise the command."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from acmpc.contacts import ContactSet, ContactSurface
from acmpc.exceptions import ConfigError
from acmpc.robot import load_pinocchio_model, load_robot, robot_preset
from acmpc.wbc import WbcCommand, WbcSettings, WholeBodyController, arm_joints


@pytest.fixture(scope="module")
def talos():
    spec = robot_preset("talos")
    return spec, load_pinocchio_model(spec), load_robot(spec)


def make(talos, **kw) -> WholeBodyController:
    spec, model, robot = talos
    contacts = ContactSet(tuple(ContactSurface(sole.frame, sole.corners) for sole in (robot.left, robot.right)))
    return WholeBodyController(model, contacts, "torso_2_link", np.asarray(robot.q_ref), dataclasses.replace(WbcSettings(), **kw),
                               arm_frames=spec.hand_frames)


def standing_command(robot, extra_mass: float = 0.0) -> WbcCommand:
    model_com = np.zeros(3)
    f = np.zeros((8, 3))
    f[:, 2] = (robot.mass + extra_mass) * 9.81 / 8
    return WbcCommand(stance=(True, True), forces=f, com=model_com, com_vel=np.zeros(3), com_acc=np.zeros(3), heading=0.0, swing=(None, None))


def perturbed_state(model, robot, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """q_ref with every joint moved by ~0.02 rad, and a random velocity (~0.1)."""
    rng = np.random.default_rng(seed)
    q = np.asarray(robot.q_ref).copy()
    q[7:] += rng.normal(scale=0.02, size=model.nq - 7)
    return q, rng.normal(scale=0.1, size=model.nv)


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
    q, v = perturbed_state(model, robot, 0)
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


def test_arm_joints_from_the_hand_frames() -> None:
    """The arm joints are found from the hand frames, not from joint names: G1's shoulders to wrists,
    not its waist (shared by both hands) nor its legs."""
    spec = robot_preset("g1")
    model = load_pinocchio_model(spec)
    arm = arm_joints(model, spec.hand_frames)
    names = [model.names[j] for j in range(2, model.njoints) if arm[model.joints[j].idx_v - 6]]
    assert names and all(("shoulder" in n or "elbow" in n or "wrist" in n) for n in names), names
    assert len(names) == 14 and not any("waist" in n or "hip" in n for n in names)
    with pytest.raises(ConfigError, match="robot.hand_frames"):
        arm_joints(model, ("no_such_hand",))


def _joint(model, name: str) -> tuple[int, int]:
    jt = model.joints[model.getJointId(name)]
    return jt.idx_q, jt.idx_v


def test_acceleration_bounds_stop_at_the_margin(talos) -> None:
    """a_hi held for the look-ahead h brings the joint exactly to q_max - margin; velocity bounds hold v_max."""
    spec, model, robot = talos
    wbc = make(talos)
    s = wbc.settings
    q, v = np.asarray(robot.q_ref).copy(), np.zeros(model.nv)
    iq, iv = _joint(model, "arm_left_2_joint")  # shoulder roll, q_min = 0
    q[iq] = 0.05
    v[iv] = -0.8  # moving towards its lower stop
    idx, lo, hi = wbc.acceleration_bounds(q, v)
    k = int(np.nonzero(idx == iv)[0][0])
    h = s.limit_horizon_s
    assert q[iq] + v[iv] * h + 0.5 * lo[k] * h * h == pytest.approx(model.lowerPositionLimit[iq] + s.limit_margin_rad)
    assert lo[k] > 0.0  # it must brake
    # velocity: a joint beyond its velocity limit is decelerated
    v2 = np.zeros(model.nv)
    v2[iv] = 1.5 * model.velocityLimit[iv]
    q2 = np.asarray(robot.q_ref).copy()
    q2[iq] = 1.0  # mid-range
    _, lo2, hi2 = wbc.acceleration_bounds(q2, v2)
    assert hi2[k] < 0.0
    assert hi2[k] == pytest.approx((model.velocityLimit[iv] - v2[iv]) / s.velocity_horizon_s)


def test_a_joint_moving_into_its_stop_is_braked(talos) -> None:
    """With the limits, the QP's acceleration keeps the joint inside; without them the posture PD alone does not."""
    spec, model, robot = talos
    q, v = np.asarray(robot.q_ref).copy(), np.zeros(model.nv)
    iq, iv = _joint(model, "arm_left_2_joint")
    q[iq] = 0.03
    v[iv] = -1.0
    cmd = standing_command(robot)
    cmd.com = np.asarray(pin.centerOfMass(model, model.createData(), q))
    ctrl = {}
    for on in (True, False):
        ctrl[on] = make(talos, joint_limits=on)
        ctrl[on].q_posture = ctrl[on].q_posture.copy()
        ctrl[on].q_posture[iq] = -0.5  # a posture target past the stop drives the joint into it
    with_limits = ctrl[True].compute(q, v, cmd)
    without = ctrl[False].compute(q, v, cmd)
    assert with_limits.status == "solved" and without.status == "solved"
    h = WbcSettings().limit_horizon_s
    reach = lambda a: q[iq] + v[iv] * h + 0.5 * a * h * h  # noqa: E731
    assert reach(with_limits.v_dot[iv]) >= model.lowerPositionLimit[iq] + WbcSettings().limit_margin_rad - 1e-6
    assert reach(without.v_dot[iv]) < model.lowerPositionLimit[iq]
    assert with_limits.at_limit[iv - 6]


def test_limits_that_cannot_be_met_are_dropped_not_fatal(talos) -> None:
    """A joint far past its stop, the arm's torque limits too small to bring it back: solved without the limits."""
    spec, model, robot = talos
    q, v = np.asarray(robot.q_ref).copy(), np.zeros(model.nv)
    iq, iv = _joint(model, "arm_left_2_joint")
    q[iq] = -1.0  # 57 deg past the stop
    v[iv] = -3.0
    wbc = make(talos)
    wbc.tau_max = wbc.tau_max.copy()
    for name in model.names[2:]:
        if name.startswith("arm_left") or name.startswith("torso"):
            wbc.tau_max[_joint(model, name)[1] - 6] = 0.01
    cmd = standing_command(robot)
    cmd.com = np.asarray(pin.centerOfMass(model, model.createData(), q))
    out = wbc.compute(q, v, cmd)
    assert out.status == "solved"
    assert out.limits_relaxed
    assert np.all(np.abs(out.tau) <= wbc.tau_max * (1 + 1e-6))


def test_torque_limits_that_conflict_with_the_contacts_are_dropped_last(talos) -> None:
    """Each corner must push at least 250 N (`f_min`, twice the robot's weight in all) with knees limited to 1 N m:
    infeasible with every limit and without the joint limits, so the QP is solved with the dynamics, no-slip and
    friction rows alone (the plant clips); the torques it returns are the dynamics' own, not the last tick's held
    ones (before 2026-12-24 it held those: a 0.7 m/s ANYmal trot ran a knee through 3 rad that way)."""
    spec, model, robot = talos
    q, v = np.asarray(robot.q_ref).copy(), np.zeros(model.nv)
    wbc = make(talos, f_min=250.0)
    cmd = standing_command(robot)
    cmd.com = np.asarray(pin.centerOfMass(model, model.createData(), q))
    normal = wbc.compute(q, v, cmd)
    assert normal.status == "solved" and not normal.torque_limits_dropped
    wbc.tau_max = wbc.tau_max.copy()
    knees = [_joint(model, f"leg_{side}_4_joint")[1] - 6 for side in ("left", "right")]
    wbc.tau_max[knees] = 1.0  # [N m]: pushing 2000 N the knees need ~145 N m
    wbc.last_tau = np.full(model.nv - 6, 7.0)  # what holding the last torques would have returned
    out = wbc.compute(q, v, cmd)
    assert out.status == "solved" and out.limits_relaxed and out.torque_limits_dropped
    assert np.all(np.abs(out.tau[knees]) > 10.0)  # beyond the limit: the plant clips them
    # the torques are the dynamics' own: M v_dot + h - sum J_p' f_p = (0, tau)
    data = model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    gen = pin.rnea(model, data, q, v, out.v_dot).copy()
    for surface, fid in enumerate(wbc.sole_ids):
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        for r, f in zip(wbc.contact_offsets(surface, data.oMf[fid].rotation), out.forces[wbc.contacts.slice(surface)]):
            skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
            gen -= (J[:3] - skew @ J[3:]).T @ f
    np.testing.assert_allclose(gen[:6], 0.0, atol=1e-6)
    np.testing.assert_allclose(gen[6:], out.tau, atol=1e-6)


def _box_command(robot, model, q, box_kg: float) -> WbcCommand:
    """Standing with a box of ``box_kg`` in both hands: its weight estimated exactly, half on each hand."""
    cmd = standing_command(robot, extra_mass=box_kg)
    cmd.com = np.asarray(pin.centerOfMass(model, model.createData(), q))
    half = np.array([0.0, 0.0, -0.5 * box_kg * 9.81])
    cmd.external = tuple((f, np.zeros(3), half) for f in robot.spec.hand_frames)
    return cmd


def test_closed_loop_rows_hold_and_the_internal_wrench_moves_no_momentum(talos) -> None:
    spec, model, robot = talos
    q, v = perturbed_state(model, robot, 3)
    wbc = make(talos)
    wbc.close_loop(*spec.hand_frames)
    out = wbc.compute(q, v, _box_command(robot, model, q, 10.0))
    assert out.status == "solved"
    J_rel, rhs = wbc._loop_rows(v)  # the kinematics of the last compute: this (q, v)
    # a motion of the floating base moves both hands rigidly: the loop's wrench has no base component
    assert np.abs(J_rel[:, :6]).max() <= 1e-9
    np.testing.assert_allclose(J_rel @ out.v_dot, rhs, atol=1e-6)
    with pytest.raises(ConfigError, match="robot.hand_frames"):
        wbc.close_loop("no_such_frame", spec.hand_frames[1])


def test_a_closed_loop_holds_a_box_the_arms_alone_cannot(talos) -> None:
    """22.57 kg in the hands at q_ref: each elbow would need ~116 % of its torque limit alone.  With the
    loop the two arms squeeze the box and stay within their limits at a fraction of the arm
    acceleration (measured 0.9 against 7.7 rad/s^2; both with the loop's arm posture weight)."""
    spec, model, robot = talos
    q, v = np.asarray(robot.q_ref), np.zeros(model.nv)
    arms = np.array([model.joints[j].idx_v for j in range(2, model.njoints) if model.names[j].startswith("arm_")])
    free = make(talos, w_posture_arms=WbcSettings().w_posture_arms_loop)
    held = make(talos)
    held.close_loop(*spec.hand_frames)
    cmd = _box_command(robot, model, q, 22.57)
    a = free.compute(q, v, cmd)
    b = held.compute(q, v, cmd)
    assert a.status == b.status == "solved"
    assert np.all(np.abs(b.tau) <= held.tau_max * (1 + 1e-6))
    # without the loop the arms can only meet their torque limits by dropping the box (accelerating)
    assert np.abs(a.v_dot[arms]).max() > 5 * max(np.abs(b.v_dot[arms]).max(), 0.1), (
        np.abs(a.v_dot[arms]).max(), np.abs(b.v_dot[arms]).max())


def test_joint_damping_is_in_the_dynamics(talos) -> None:
    """The URDF's viscous joint damping (Talos: 1 N m s/rad on the torso and arms), which PyBullet applies,
    is in the whole-body QP's dynamics when ``joint_damping`` is on: the same accelerations and forces, each
    torque larger by its damping times its velocity.  Off (the default), the QP plans as if the joints had none."""
    spec, model, robot = talos
    damping = np.asarray(model.damping[6:], float)
    assert np.count_nonzero(damping) >= 10
    q, v = perturbed_state(model, robot, 3)
    cmd = standing_command(robot)
    cmd.com = np.asarray(pin.centerOfMass(model, model.createData(), q))
    on, off = make(talos, joint_damping=True).compute(q, v, cmd), make(talos).compute(q, v, cmd)
    assert on.status == off.status == "solved"
    np.testing.assert_allclose(on.v_dot, off.v_dot, atol=1e-7)
    np.testing.assert_allclose(on.forces, off.forces, atol=1e-5)
    np.testing.assert_allclose(on.tau - off.tau, damping * v[6:], atol=1e-5)


def _go2_wbc(**kw):
    from acmpc.contacts import sphere_foot
    from acmpc.robot import load_quadruped, quadruped_preset, resolve_robot_path

    params = load_quadruped(quadruped_preset("go2"))
    spec = params.spec
    model = pin.buildModelFromUrdf(resolve_robot_path(spec.urdf), pin.JointModelFreeFlyer())
    contacts = ContactSet(tuple(sphere_foot(f, c, spec.foot_radius) for f, c in zip(spec.foot_frames, spec.foot_centres)))
    wbc = WholeBodyController(model, contacts, spec.trunk_frame, np.asarray(params.q_ref, float),
                              dataclasses.replace(WbcSettings(), **kw))
    return wbc, model, np.asarray(params.q_ref, float)


def test_composite_inertia_is_pinocchios_centroidal_inertia() -> None:
    from acmpc.wbc import composite_inertia

    _, model, q_ref = _go2_wbc()
    d = model.createData()
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = q_ref.copy()
        q[7:] += rng.uniform(-0.5, 0.5, model.nq - 7)
        q[3:7] = pin.Quaternion(pin.rpy.rpyToMatrix(*rng.uniform(-0.6, 0.6, 3))).coeffs()
        pin.crba(model, d, q)
        M = np.triu(d.M) + np.triu(d.M, 1).T
        pin.forwardKinematics(model, d, q)
        I = composite_inertia(M, d.oMi[1].rotation)
        pin.ccrba(model, d, q, np.zeros(model.nv))
        assert np.allclose(I, d.Ig.inertia, atol=1e-12)


def test_torso_feedforward_lets_a_trot_stance_take_a_sideways_force() -> None:
    """Two diagonal point feet cannot cancel the moment of a sideways force about their line: without the
    feed-forward the trunk-orientation tasks refuse most of the MPC's sideways force; with it the whole-body
    QP realises it (sims/CAMPAIGN.md, "held-out commands")."""
    realised = {}
    for ff in (False, True):
        wbc, model, q = _go2_wbc(torso_feedforward=ff, w_force=10.0)
        d = model.createData()
        com = pin.centerOfMass(model, d, q)
        m = sum(i.mass for i in model.inertias)
        f = np.zeros((4, 3))
        f[[0, 3], 2] = m * 9.81 / 2  # FL and RR stand
        f[[0, 3], 1] = 10.0  # 20 N to the left
        cmd = WbcCommand(stance=(True, False, False, True), forces=f, com=np.asarray(com), com_vel=np.zeros(3),
                         com_acc=np.array([0.0, 20.0 / m, 0.0]), heading=0.0, swing=(None, None, None, None))
        out = wbc.compute(q, np.zeros(model.nv), cmd)
        assert out.status == "solved"
        realised[ff] = out.forces.sum(0)[1]
    # standing still, force weight 10: 10.5 N of 20 without, 16.2 N with (the legs' own inertia takes the rest)
    assert realised[False] < 12.0 and realised[True] > 15.0, realised


def test_daqp_and_quadprog_give_the_same_torques(talos) -> None:
    """``wbc.solver = "daqp"`` (a dual active set on the dense arrays) solves the same whole-body QP as quadprog:
    a standing stance under a payload, from perturbed states, with the torque rows pruned by the last torques."""
    spec, model, robot = talos
    for seed in range(4):
        q, v = perturbed_state(model, robot, seed)
        cmd = standing_command(robot, extra_mass=10.0 * seed)
        cmd.com = np.asarray(pin.centerOfMass(model, model.createData(), q)) + np.array([0.01 * seed, -0.005, 0.0])
        a, b = make(talos, solver="quadprog"), make(talos, solver="daqp")
        for _ in range(2):
            oa, ob = a.compute(q, v, cmd), b.compute(q, v, cmd)
        assert oa.status == ob.status == "solved"
        np.testing.assert_allclose(ob.tau, oa.tau, atol=1e-6 * max(1.0, float(np.abs(oa.tau).max())))
        np.testing.assert_allclose(ob.forces, oa.forces, atol=1e-6 * robot.mass * 9.81)
