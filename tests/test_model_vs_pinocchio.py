"""Acceptance: acmpc.model's centroidal dynamics equal Pinocchio's rigid-body dynamics.

For random configurations, velocities, joint torques and world-frame forces at
the 8 sole corners (plus an optional disturbance at a hand), the forward
dynamics ``a = aba(q, v, tau, fext)`` gives the rate of centroidal momentum
``dhg`` (computeCentroidalMomentumTimeVariation); `centroidal_rate` must
reproduce it from (x, mass, forces) alone, whatever the joint torques.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from acmpc.model import GRAVITY, ContactForces, Disturbance, centroidal_rate
from acmpc.robot import RobotParams, centroidal_state, load_pinocchio_model, load_robot, resolve_robot_path, robot_preset

RTOL = 1e-8
TALOS_SEEDS = list(range(8))


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / max(1.0, np.linalg.norm(b)))


def assert_close(name: str, got: np.ndarray, ref: np.ndarray, tol: float = RTOL) -> float:
    err = rel_err(got, ref)
    assert err <= tol, (
        f"{name}: rel err {err:.3e} > tol {tol:.1e}\n  acmpc     = {np.array2string(np.asarray(got), precision=12)}"
        f"\n  pinocchio = {np.array2string(np.asarray(ref), precision=12)}"
    )
    return err


class Setup:
    def __init__(self, name: str):
        self.params: RobotParams = load_robot(robot_preset(name))
        self.model = load_pinocchio_model(self.params.spec)
        self.sole_ids = [self.model.getFrameId(s.frame) for s in (self.params.left, self.params.right)]
        self.hand_ids = [self.model.getFrameId(h) for h in self.params.spec.hand_frames]


@pytest.fixture(scope="module")
def talos() -> Setup:
    return Setup("talos")


@pytest.fixture(scope="module")
def g1() -> Setup:
    return Setup("g1")


def random_state(model: pin.Model, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random base pose, joint angles within limits, velocities and torques (none on the base)."""
    q = np.empty(model.nq)
    q[0:3] = rng.uniform([-2.0, -2.0, 0.3], [2.0, 2.0, 1.5])
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)  # (x, y, z, w), uniform on SO(3)
    lo, hi = model.lowerPositionLimit[7:], model.upperPositionLimit[7:]
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    q[7:] = rng.uniform(lo, hi)
    v = rng.normal(scale=1.0, size=model.nv)
    tau = np.zeros(model.nv)
    tau[6:] = rng.normal(scale=30.0, size=model.nv - 6)
    return q, v, tau


def world_to_joint_force(data: pin.Data, joint: int, point: np.ndarray, force: np.ndarray) -> pin.Force:
    """World force ``force`` [N] at world ``point`` [m] as a pin.Force in ``joint``'s local frame."""
    return data.oMi[joint].actInv(pin.Force(force, np.cross(point, force)))


def corner_points(s: Setup, data: pin.Data) -> tuple[np.ndarray, list[int]]:
    """(8, 3) world corner points of both soles (data must hold frame placements) and their parent joints."""
    pts, joints = [], []
    for fid, sole in zip(s.sole_ids, (s.params.left, s.params.right)):
        M = data.oMf[fid]
        for r in sole.corners:
            pts.append(M.act(r))
            joints.append(s.model.frames[fid].parentJoint)
    return np.array(pts), joints


def run_case(s: Setup, seed: int, with_disturbance: bool, active: np.ndarray | None = None) -> dict[str, float]:
    model = s.model
    rng = np.random.default_rng(seed)
    data = model.createData()
    q, v, tau = random_state(model, rng)
    pin.framesForwardKinematics(model, data, q)

    points, joints = corner_points(s, data)
    forces = rng.normal(scale=150.0, size=(8, 3))
    forces[:, 2] += 110.0  # mostly pushing up, as a contact would
    if active is None:
        active = np.ones(8, dtype=bool)
    fext = [pin.Force.Zero() for _ in range(model.njoints)]
    for p, f, j, on in zip(points, forces, joints, active):
        if on:
            fext[j] += world_to_joint_force(data, j, p, f)

    disturbance = None
    if with_disturbance:
        hid = s.hand_ids[seed % 2]
        point = data.oMf[hid].act(rng.uniform(-0.05, 0.05, size=3))  # a point rigidly on the hand
        force = rng.normal(scale=80.0, size=3)
        j = model.frames[hid].parentJoint
        fext[j] += world_to_joint_force(data, j, point, force)
        disturbance = Disturbance(force, point)

    a = pin.aba(model, data, q, v, tau, fext)
    dhg = pin.computeCentroidalMomentumTimeVariation(model, data, q, v, a)

    meas = model.createData()
    x = centroidal_state(model, meas, q, v)
    rate = centroidal_rate(x, s.params.mass, ContactForces(points, forces, active), disturbance)

    vdata = model.createData()
    com = pin.centerOfMass(model, vdata, q, v)
    vcom = vdata.vcom[0]

    errs = {
        "dh_l": assert_close("h_l dot (linear)", rate[3:6], dhg.linear),
        "dh_w": assert_close("h_w dot (angular about CoM)", rate[6:9], dhg.angular),
        "c": assert_close("CoM", x[0:3], com),
        "h_l": assert_close("h_l = m * vcom", x[3:6], s.params.mass * vcom),
        "c_dot": assert_close("c_dot = h_l / m", rate[0:3], vcom),
    }
    # the joint torques are internal: the momentum rate is independent of tau
    a0 = pin.aba(model, data, q, v, np.zeros(model.nv), fext)
    dhg0 = pin.computeCentroidalMomentumTimeVariation(model, data, q, v, a0)
    errs["tau-free"] = assert_close("dhg independent of tau", dhg0.vector, dhg.vector)
    # sanity: the net force includes gravity
    net = forces[active].sum(axis=0) + s.params.mass * GRAVITY + (disturbance.force if disturbance else 0.0)
    errs["net"] = assert_close("net external force", dhg.linear, net)
    return errs


def test_momentum_rate_talos(talos: Setup, capsys):
    worst: dict[str, float] = {}
    for seed in TALOS_SEEDS:
        for k, e in run_case(talos, seed, with_disturbance=False).items():
            worst[k] = max(worst.get(k, 0.0), e)
    with capsys.disabled():
        print(f"\n[talos, {len(TALOS_SEEDS)} seeds] max rel err: " + ", ".join(f"{k} {e:.1e}" for k, e in worst.items()))


@pytest.mark.parametrize("seed", [100, 101, 102])
def test_momentum_rate_talos_with_hand_disturbance(talos: Setup, seed: int, capsys):
    errs = run_case(talos, seed, with_disturbance=True)
    with capsys.disabled():
        print(f"\n[talos + hand disturbance, seed {seed}] " + ", ".join(f"{k} {e:.1e}" for k, e in errs.items()))


def test_momentum_rate_talos_some_contacts_inactive(talos: Setup):
    active = np.array([True, False, True, True, False, False, True, False])
    run_case(talos, 7, with_disturbance=True, active=active)


@pytest.mark.parametrize("seed", [0, 1])
def test_momentum_rate_g1(g1: Setup, seed: int):
    run_case(g1, seed, with_disturbance=True)


@pytest.mark.parametrize("name", ["talos", "g1"])
def test_centroidal_momentum_sum_of_bodies(name: str, talos: Setup, g1: Setup, capsys):
    """h from `centroidal_state` = sum of body spatial momenta (oMi * inertias, oMi * v_i) moved to the CoM."""
    s = talos if name == "talos" else g1
    model = s.model
    worst = 0.0
    for seed in range(5):
        q, v, _ = random_state(model, np.random.default_rng(1000 + seed))
        x = centroidal_state(model, model.createData(), q, v)

        data = model.createData()
        pin.forwardKinematics(model, data, q, v)
        momentum = pin.Force.Zero()  # about the world origin, world axes
        total = pin.Inertia.Zero()
        for j in range(1, model.njoints):
            I_world = data.oMi[j].act(model.inertias[j])
            momentum += I_world * data.oMi[j].act(data.v[j])
            total += I_world
        c = total.lever
        h_l = momentum.linear
        h_w = momentum.angular - np.cross(c, h_l)  # transport to the CoM

        assert total.mass == pytest.approx(s.params.mass, rel=1e-12)
        worst = max(
            worst,
            assert_close("c (sum of bodies)", x[0:3], c),
            assert_close("h_l (sum of bodies)", x[3:6], h_l),
            assert_close("h_w about CoM (sum of bodies)", x[6:9], h_w),
        )
    with capsys.disabled():
        print(f"\n[{name}] h vs sum of body momenta: max rel err {worst:.1e}")


@pytest.mark.parametrize("name", ["laikago", "go2"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_momentum_rate_quadruped_point_feet(name: str, seed: int):
    """Four point feet (the foot spheres' lowest points at a random state) and a force on the trunk:
    the model's momentum rate is Pinocchio's to 1e-8 relative."""
    from acmpc.robot import load_quadruped, quadruped_preset

    p = load_quadruped(quadruped_preset(name))
    model = pin.buildModelFromUrdf(resolve_robot_path(p.spec.urdf), pin.JointModelFreeFlyer())
    assert pin.computeTotalMass(model) == pytest.approx(p.mass, rel=1e-12)
    rng = np.random.default_rng(seed)
    data = model.createData()
    q, v, tau = random_state(model, rng)
    pin.framesForwardKinematics(model, data, q)
    fids = [model.getFrameId(f) for f in p.spec.foot_frames]
    points = np.array([data.oMf[f].translation - np.array([0.0, 0.0, p.spec.foot_radius]) for f in fids])
    forces = rng.normal(scale=40.0, size=(4, 3))
    forces[:, 2] += 60.0
    active = np.array([True, rng.random() < 0.5, True, rng.random() < 0.5])
    fext = [pin.Force.Zero() for _ in range(model.njoints)]
    for pt, f, fid, on in zip(points, forces, fids, active):
        if on:
            j = model.frames[fid].parentJoint
            fext[j] += world_to_joint_force(data, j, pt, f)
    trunk = model.getFrameId(p.spec.trunk_frame)
    point = data.oMf[trunk].act(rng.uniform(-0.1, 0.1, size=3))  # a payload on the trunk
    force = np.array([0.0, 0.0, -9.81 * 10.0]) + rng.normal(scale=5.0, size=3)
    j = model.frames[trunk].parentJoint
    fext[j] += world_to_joint_force(data, j, point, force)
    a = pin.aba(model, data, q, v, tau, fext)
    dhg = pin.computeCentroidalMomentumTimeVariation(model, data, q, v, a)
    x = centroidal_state(model, model.createData(), q, v)
    rate = centroidal_rate(x, p.mass, ContactForces(points, forces, active), Disturbance(force, point))
    assert_close("h_l dot", rate[3:6], dhg.linear, 1e-8)
    assert_close("h_w dot", rate[6:9], dhg.angular, 1e-8)
