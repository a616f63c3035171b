"""Joint-torque rows on the stance limbs' forces (`acmpc.mpc.LimbTorque`): built, kept, binding, dropped when infeasible."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from acmpc.config import load_scenario
from acmpc.exceptions import ConfigError
from acmpc.mpc import LimbTorque, MpcSettings
from acmpc.setup import build_setup

ROOT = Path(__file__).resolve().parents[1]


def _controller(joints: int = 1):
    setup = build_setup(load_scenario(ROOT / "configs" / "walk_payload.toml", ["output.plots=false", "output.progress=false"]))
    ctrl = setup.controller
    ctrl.use_limb_torque(joints)
    return setup, ctrl


def _lateral_rows(ctrl, bound_N: float, valid=(True, True)) -> LimbTorque:
    """One 'joint' per sole whose torque is its corners' summed f_y [N]: |sum f_y| <= bound_N."""
    n_s, n_g = len(ctrl.qp.groups), ctrl.qp.group_size
    jac = np.zeros((n_s, 1, n_g, 3))
    jac[:, 0, :, 1] = 1.0
    return LimbTorque(jac=jac, lo=np.full((n_s, 1), -bound_N), hi=np.full((n_s, 1), bound_N), valid=np.array(valid))


def _pushed_state(setup) -> np.ndarray:
    x = setup.x0.copy()
    x[4] = -0.4 * setup.robot.mass  # 0.4 m/s sideways: the MPC wants a large lateral force now
    return x


def _sole_fy(ctrl, forces: np.ndarray) -> np.ndarray:
    return np.array([forces[list(g), 1].sum() for g in ctrl.qp.groups])


def test_rows_bound_the_first_knot_forces() -> None:
    setup, free = _controller()
    x = _pushed_state(setup)
    out_free = free.step(0.0, x)
    assert np.max(np.abs(_sole_fy(free, out_free.forces))) > 60.0, "the test needs a tick that wants > 60 N sideways on a sole"
    _, ctrl = _controller()
    out = ctrl.step(0.0, x, limb_torque=_lateral_rows(ctrl, 40.0))
    assert not out.info.fallback and ctrl.limb_rows_dropped == 0
    fy = _sole_fy(ctrl, out.forces)
    assert np.all(np.abs(fy) <= 40.0 + 1e-3), fy
    assert np.max(np.abs(fy)) > 39.0, "the bound binds"


def test_rows_only_for_valid_stance_surfaces() -> None:
    setup, ctrl = _controller()
    x = _pushed_state(setup)
    out = ctrl.step(0.0, x, limb_torque=_lateral_rows(ctrl, 40.0, valid=(True, False)))
    fy = _sole_fy(ctrl, out.forces)
    assert abs(fy[0]) <= 40.0 + 1e-3
    assert abs(fy[1]) > 40.0, "the invalid surface is not bounded"
    con = ctrl.horizon_contacts(0.0)  # rows leave the reduced problem with their surface
    n_rows = [ctrl.qp._reduction(con, np.array([keep]))[2].size for keep in ([True, True], [True, False], [False, False])]
    assert n_rows[0] - n_rows[1] == 2 and n_rows[1] - n_rows[2] == 2, n_rows


def test_infeasible_rows_are_dropped_not_fatal() -> None:
    setup, ctrl = _controller()
    n_s = len(ctrl.qp.groups)
    rows = _lateral_rows(ctrl, 1.0)
    impossible = LimbTorque(jac=rows.jac, lo=np.full((n_s, 1), 5e3), hi=np.full((n_s, 1), 6e3), valid=rows.valid)
    out = ctrl.step(0.0, setup.x0, limb_torque=impossible)  # 5 kN sideways on each sole: beyond friction
    assert ctrl.limb_rows_dropped == 1
    assert not out.info.fallback and out.info.status == "solved"


def test_settings_and_shapes_are_checked() -> None:
    with pytest.raises(ConfigError, match="limb_torque_knots"):
        MpcSettings(horizon=10, limb_torque_knots=11)
    with pytest.raises(ConfigError, match="limb_torque_joints"):
        MpcSettings(limb_torque_joints=-1)
    setup, ctrl = _controller(joints=2)
    with pytest.raises(ValueError, match="limb_torque: expected jac"):
        ctrl.step(0.0, setup.x0, limb_torque=_lateral_rows(ctrl, 40.0))  # 1 row given, 2 expected


def test_off_by_default_leaves_the_problem_unchanged() -> None:
    setup = build_setup(load_scenario(ROOT / "configs" / "walk_payload.toml", ["output.plots=false"]))
    ctrl = setup.controller
    assert ctrl.qp.layout.n_limb_rows == 0
    out = ctrl.step(0.0, setup.x0, limb_torque=_lateral_rows(ctrl, 40.0))  # ignored without rows
    assert not out.info.fallback


def test_pybullet_rows_are_the_limbs_jacobians_and_bias() -> None:
    """The plant's rows: B = -dp_i/dq of each sole corner over its leg joints (finite differences of the
    forward kinematics), and the bounds ratio * limit - h over those joints (Pinocchio's nonLinearEffects)."""
    pytest.importorskip("pybullet")
    import pinocchio as pin

    from acmpc_sims.pybullet_loop import PybulletPlant, build_pybullet, limb_joint_columns

    sc = load_scenario(ROOT / "configs/pybullet/stand.toml", ["pybullet.limb_torque_ratio=0.8", "output.video=false"])
    run = build_pybullet(sc)
    try:
        plant = PybulletPlant(run, video=False)
        plant.sense(0)
        lt = plant._limb_torque()
        model, wbc = run.env.model, run.wbc
        cols = limb_joint_columns(model, wbc.sole_ids)
        assert [c.size for c in cols] == [6, 6] and lt.jac.shape == (2, 6, 4, 3) and lt.valid.all()
        data = model.createData()
        q0 = plant.q.copy()

        def corners(q):
            pin.framesForwardKinematics(model, data, q)
            return [data.oMf[fid].act(np.asarray(c, float)) for fid, cs in zip(wbc.sole_ids, wbc.corners) for c in cs]

        eps = 1e-6
        for g, cg in enumerate(cols):
            for r, iv in enumerate(cg):
                dq = np.zeros(model.nv)
                dq[iv] = eps
                dp = (np.array(corners(pin.integrate(model, q0, dq))) - np.array(corners(pin.integrate(model, q0, -dq)))) / (2 * eps)
                np.testing.assert_allclose(lt.jac[g, r], -dp[4 * g : 4 * g + 4], atol=1e-6)
        nle = pin.nonLinearEffects(model, data, q0, plant.v)
        for g, cg in enumerate(cols):
            np.testing.assert_allclose(lt.hi[g], 0.8 * model.effortLimit[cg] - nle[cg], atol=1e-9)
            np.testing.assert_allclose(lt.lo[g], -0.8 * model.effortLimit[cg] - nle[cg], atol=1e-9)
        assert run.setup.controller.qp.limb_rows == 6
    finally:
        run.env.close()

