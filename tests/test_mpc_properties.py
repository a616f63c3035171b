"""Property-based: over random states and contact schedules the QP stays feasible (slacks) and its forces obey the pyramids."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from acmpc.adaptation import AdaptiveGains
from acmpc.model import rot_z
from acmpc.mpc import HorizonContacts, Linearization, MpcQP, MpcSettings, TickInput
from acmpc.qp import QPSettings, QPStatus, make_backend

MASS = 90.27
SOLES = ((0, 1, 2, 3), (4, 5, 6, 7))  # two soles of 4 corners (Talos)
N, S = 6, 2
QP = MpcQP(MpcSettings(horizon=N, step_slots=S), AdaptiveGains(), MASS, SOLES)
CORNERS = np.array([[0.105, 0.065, 0], [0.105, -0.065, 0], [-0.105, -0.065, 0], [-0.105, 0.065, 0]], float)


def schedule(rng: np.random.Generator) -> HorizonContacts:
    """A walking-like schedule: at every knot at least one foot down, feet 0.17 m apart, random yaws and footstep slots."""
    phase = rng.integers(0, 3, size=N)  # 0 both, 1 left only, 2 right only
    active = np.zeros((N, 8), bool)
    active[:, :4] = (phase != 2)[:, None]
    active[:, 4:] = (phase != 1)[:, None]
    points = np.zeros((N, 8, 3))
    yaw = np.zeros((N, 8))
    for foot, y in ((0, 0.085), (1, -0.085)):
        psi = rng.uniform(-0.5, 0.5)
        centre = np.array([rng.uniform(-0.2, 0.2), y, 0.0])
        points[:, 4 * foot : 4 * foot + 4] = centre + CORNERS @ rot_z(psi).T
        yaw[:, 4 * foot : 4 * foot + 4] = psi
    slot = np.where(rng.random((N, 8)) < 0.3, rng.integers(0, S, size=(N, 8)), -1)
    slot = np.repeat(slot[:, ::4], 4, axis=1)  # a foot's corners share their footstep
    return HorizonContacts(active=active, points=points, yaw=yaw, slot=slot, slot_yaw=rng.uniform(-0.5, 0.5, S),
                           slot_used=np.ones(S, bool), slot_footstep=np.arange(S))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_qp_always_feasible_and_forces_in_the_pyramids(seed: int) -> None:
    rng = np.random.default_rng(seed)
    con = schedule(rng)
    x0 = np.concatenate([[rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.7, 1.0)],
                         rng.normal(scale=20, size=3), rng.normal(scale=5, size=3)])
    ref = np.array([0.0, 0.0, 0.88]) + rng.normal(scale=0.05, size=(N + 1, 3))
    tick = TickInput(x0=x0, com_ref=ref, vel_ref=rng.normal(scale=0.2, size=(N + 1, 3)), acc_ref=rng.normal(scale=1.0, size=(N + 1, 3)),
                     theta_hat=rng.normal(scale=80, size=3), payload_arm=rng.normal(scale=0.3, size=(N, 3)), contacts=con,
                     f_prev=np.zeros((8, 3)))
    forces = np.zeros((N, 8, 3))
    forces[..., 2] = MASS * 9.81 / np.maximum(con.active.sum(1), 1)[:, None] * con.active
    lin = Linearization(com=np.vstack([x0[:3], ref[1:N]]), forces=forces, delta=np.zeros((S, 2)), h_ang=np.zeros((N + 1, 3)),
                        h_lin=np.zeros((N, 3)), u_s=np.zeros((N, 3)))
    reduced = QP.build(tick, lin)
    res = make_backend("clarabel", QPSettings(eps_abs=1e-8)).solve(reduced.problem)
    assert res.status is QPStatus.SOLVED, res.message  # the slacks keep it feasible
    view = QP.unpack(reduced.expand(res.x), x0)
    mu_bar = QP.settings.mu_bar
    tol = 1e-6 * MASS * 9.81
    for k in range(N):
        for j in np.flatnonzero(con.active[k]):
            f = rot_z(con.yaw[k, j]).T @ view.forces[k, j]
            assert abs(f[0]) <= mu_bar * f[2] + tol and abs(f[1]) <= mu_bar * f[2] + tol and f[2] >= -tol, (k, j, f)
