"""The QP builder: every linearisation against finite differences, and the pattern is fixed."""

from __future__ import annotations

import numpy as np
import pytest

from acmpc.adaptation import AdaptiveGains
from acmpc.mpc import HorizonContacts, Linearization, MpcQP, MpcSettings, TickInput

MASS = 90.27
SOLES = ((0, 1, 2, 3), (4, 5, 6, 7))  # two soles of 4 corners (Talos)


def random_tick(rng: np.random.Generator, N: int, S: int) -> TickInput:
    active = np.repeat(rng.random((N, 2)) < 0.7, 4, axis=1)  # a foot's 4 corners share their status
    points = rng.normal(scale=0.3, size=(N, 8, 3))
    points[..., 2] = 0.0
    yaw = rng.uniform(-1.0, 1.0, size=(N, 8))
    slot = np.where(rng.random((N, 8)) < 0.4, rng.integers(0, S, size=(N, 8)), -1)
    contacts = HorizonContacts(
        active=active,
        points=points,
        yaw=yaw,
        slot=slot,
        slot_yaw=rng.uniform(-1, 1, size=S),
        slot_used=np.ones(S, bool),
        slot_footstep=np.arange(S),
    )
    x0 = np.concatenate([[0.1, 0.0, 0.88], rng.normal(size=3) * 5, rng.normal(size=3) * 2])
    return TickInput(
        x0=x0,
        com_ref=np.array([0.0, 0.0, 0.88]) + rng.normal(scale=0.05, size=(N + 1, 3)),
        vel_ref=rng.normal(scale=0.1, size=(N + 1, 3)),
        acc_ref=rng.normal(scale=0.5, size=(N + 1, 3)),
        theta_hat=rng.normal(scale=50, size=3),
        payload_arm=rng.normal(scale=0.3, size=(N, 3)),
        contacts=contacts,
        f_prev=rng.normal(scale=50, size=(8, 3)),
    )


def random_point(qp: MpcQP, tick: TickInput, rng: np.random.Generator) -> np.ndarray:
    L = qp.layout
    z = rng.normal(size=L.n)
    view = qp.unpack(z, tick.x0)
    view.states[1:, 0:3] = tick.x0[0:3] + rng.normal(scale=0.05, size=(L.N, 3))
    view.states[1:, 3:6] *= 5.0
    view.states[1:, 6:9] *= 2.0  # |h_w| above alpha_bar: the contraction branch is active
    view.forces *= 100.0
    view.u_s *= 20.0
    view.delta *= 0.02
    return qp.pack(view)


def lin_at(qp: MpcQP, z: np.ndarray, tick: TickInput) -> Linearization:
    v = qp.unpack(z, tick.x0)
    N = qp.layout.N
    return Linearization(
        com=v.states[:N, 0:3].copy(),
        forces=v.forces,
        delta=v.delta,
        h_ang=v.states[:, 6:9].copy(),
        h_lin=v.states[:N, 3:6].copy(),
        u_s=v.u_s,
    )


def fd_jacobian(fun, z: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    f0 = fun(z)
    J = np.zeros((f0.size, z.size))
    for i in range(z.size):
        dz = np.zeros_like(z)
        dz[i] = eps
        J[:, i] = (fun(z + dz) - fun(z - dz)) / (2 * eps)
    return J


def assert_close(name: str, got: np.ndarray, want: np.ndarray, tol: float) -> None:
    err = np.max(np.abs(got - want)) / max(1.0, np.max(np.abs(want)))
    assert err <= tol, f"{name}: relative error {err:.3e} > {tol:.1e}\ngot  {got}\nwant {want}"


@pytest.mark.parametrize("seed,turning", [(0, False), (1, False), (2, False), (3, True), (4, True)])
def test_linearisations_match_finite_differences(seed: int, turning: bool) -> None:
    """turning: an angular-momentum reference (eta = h_w - hw_ref), as on a turning walk."""
    rng = np.random.default_rng(seed)
    N, S = 5, 2
    settings = MpcSettings(horizon=N, step_slots=S, lyapunov="horizon", eta="horizon", eta_form="linearized", alpha_bar=0.05)
    qp = MpcQP(settings, AdaptiveGains(), MASS, SOLES)
    tick = random_tick(rng, N, S)
    if turning:
        tick.hw_ref = np.zeros((N + 1, 3))
        tick.hw_ref[:, 2] = rng.uniform(0.3, 1.0) + rng.normal(scale=0.1, size=N + 1)
        tick.hw_ref[:, :2] = rng.normal(scale=0.1, size=(N + 1, 2))
    z = random_point(qp, tick, rng)
    prob = qp.build_full(tick, lin_at(qp, z, tick))
    A, G = prob.A.toarray(), prob.G.toarray()
    L = qp.layout

    def eq_fun(zz: np.ndarray) -> np.ndarray:
        r = qp.nonlinear_residuals(zz, tick)
        return np.concatenate([r["dynamics"], r["u_s"]])

    # value at the linearisation point, and the Jacobian
    assert_close("equality value", A @ z - prob.b, eq_fun(z), 1e-9)
    assert_close("equality Jacobian", A, fd_jacobian(eq_fun, z), 1e-6)

    def lyap_fun(zz: np.ndarray) -> np.ndarray:
        return qp.nonlinear_residuals(zz, tick)["lyapunov_all"]

    rows = slice(L.off_lyap_row, L.off_lyap_row + N)
    slack = z[L.off_sv : L.off_sv + N]
    assert_close("lyapunov value", G[rows] @ z - prob.h[rows], lyap_fun(z) - slack, 1e-9)
    Jl = fd_jacobian(lyap_fun, z)
    Jl[:, L.off_sv : L.off_sv + N] -= np.eye(N)
    assert_close("lyapunov Jacobian", G[rows], Jl, 1e-6)

    def eta_fun(zz: np.ndarray) -> np.ndarray:
        return qp.nonlinear_residuals(zz, tick)["eta_all"]

    erows = slice(L.off_eta_row, L.off_eta_row + N)
    eslack = z[L.off_se : L.off_se + N]
    # at k = 0 the bound is max(|eta(0)|, alpha_bar): the row is n'eta(1) <= r0
    val = G[erows] @ z - prob.h[erows]
    assert_close("eta value", val, eta_fun(z) - eslack, 1e-9)
    Je = fd_jacobian(eta_fun, z)
    Je[:, L.off_se : L.off_se + N] -= np.eye(N)
    assert_close("eta Jacobian", G[erows], Je, 1e-6)


def test_first_knot_constraints_are_exact_away_from_linearisation_point() -> None:
    """At k = 0 the state is measured: the Lyapunov row is exactly linear in the QP variables."""
    rng = np.random.default_rng(5)
    N, S = 4, 2
    qp = MpcQP(MpcSettings(horizon=N, step_slots=S), AdaptiveGains(), MASS, SOLES)
    tick = random_tick(rng, N, S)
    z_lin = random_point(qp, tick, rng)
    prob = qp.build_full(tick, lin_at(qp, z_lin, tick))
    z = random_point(qp, tick, rng)  # far from the linearisation point
    L = qp.layout
    r = qp.nonlinear_residuals(z, tick)
    row = L.off_lyap_row
    assert_close("lyapunov k=0", prob.G[row] @ z - prob.h[row], r["lyapunov_all"][:1] - z[L.off_sv], 1e-9)
    # the first block of the dynamics (k = 0 -> 1) is linear too: exact anywhere
    assert_close("dynamics k=0", (prob.A @ z - prob.b)[:9], r["dynamics"][:9], 1e-9)


def test_pattern_is_fixed_across_ticks() -> None:
    rng = np.random.default_rng(3)
    N, S = 6, 3
    qp = MpcQP(MpcSettings(horizon=N, step_slots=S), AdaptiveGains(), MASS, SOLES)
    patterns = set()
    for _ in range(4):
        tick = random_tick(rng, N, S)
        prob = qp.build_full(tick, lin_at(qp, random_point(qp, tick, rng), tick))
        patterns.add((prob.A.indices.tobytes(), prob.A.indptr.tobytes(), prob.G.indices.tobytes(), prob.P.indptr.tobytes()))
        assert np.allclose(prob.P.toarray(), prob.P.toarray().T)
        assert np.linalg.eigvalsh(prob.P.toarray()).min() > 0
    assert len(patterns) == 1


def test_reduced_pattern_token_follows_the_reduced_patterns() -> None:
    """`ReducedQP.pattern` (the backends' token): equal exactly when the reduced P, A and G have the same
    patterns; reused values (the cached reduced P, the schedule-only A blocks) equal a fresh build's."""
    rng = np.random.default_rng(5)
    N, S = 6, 3
    qp = MpcQP(MpcSettings(horizon=N, step_slots=S), AdaptiveGains(), MASS, SOLES)
    ticks = [random_tick(rng, N, S) for _ in range(3)]
    ticks.append(ticks[0])  # the first schedule again, after others
    seen: dict[bytes, tuple] = {}
    for i, tick in enumerate(ticks):
        lin = lin_at(qp, random_point(qp, tick, rng), tick)
        red = qp.build(tick, lin)
        pr = red.problem
        pat = tuple(M.indices.tobytes() + M.indptr.tobytes() for M in (pr.P, pr.A, pr.G))
        assert seen.setdefault(red.pattern, pat) == pat
        fresh = MpcQP(MpcSettings(horizon=N, step_slots=S), AdaptiveGains(), MASS, SOLES).build(tick, lin).problem
        for name in ("P", "A", "G"):
            np.testing.assert_array_equal(getattr(pr, name).toarray(), getattr(fresh, name).toarray(), err_msg=f"{name}, tick {i}")
    assert len(seen) == 3  # three random schedules, the fourth a repeat


def test_reduced_problem_solves_the_full_one() -> None:
    """Dropping inactive corners and unused slots changes nothing but the size."""
    from acmpc.qp import QPSettings, make_backend

    rng = np.random.default_rng(11)
    N, S = 6, 2
    # bounds that hold the decoupled (dropped) variables' optimum, 0, strictly inside: with the default inward
    # bound 0 the unused slot's y sits on its bound, where an interior point stops 2.5e-5 short of it
    qp = MpcQP(MpcSettings(horizon=N, step_slots=S, step_lower=(-0.1, -0.05)), AdaptiveGains(), MASS, SOLES)
    tick = random_tick(rng, N, S)
    tick.contacts.points[..., 2] = 0.0
    tick.contacts.slot_used[1] = False
    tick.contacts.slot[tick.contacts.slot == 1] = -1
    lin = lin_at(qp, random_point(qp, tick, rng), tick)
    backend = make_backend("clarabel", QPSettings(eps_abs=1e-9))
    full = backend.solve(qp.build_full(tick, lin))
    reduced = qp.build(tick, lin)
    assert reduced.problem.P.shape[0] < qp.layout.n
    red = make_backend("clarabel", QPSettings(eps_abs=1e-9)).solve(reduced.problem)
    assert full.status.value == "solved" and red.status.value == "solved"
    z_red = reduced.expand(red.x)
    inactive = ~reduced.keep
    assert np.max(np.abs(full.x[inactive])) < 1e-6  # decoupled corners sit at zero in the full problem
    np.testing.assert_allclose(z_red[reduced.keep], full.x[reduced.keep], atol=1e-5 * max(1.0, np.abs(full.x).max()))


def test_angular_momentum_reference_moves_the_optimum() -> None:
    """With hw_ref, the cost pulls h_w towards it (linear term -2 w_eta hw_ref); without, towards 0."""
    rng = np.random.default_rng(7)
    N, S = 6, 2
    settings = MpcSettings(horizon=N, step_slots=S, lyapunov="off", eta="off")
    qp = MpcQP(settings, AdaptiveGains(), MASS, SOLES)
    tick = random_tick(rng, N, S)
    z = random_point(qp, tick, rng)
    lin = lin_at(qp, z, tick)
    base = qp.build_full(tick, lin)
    tick.hw_ref = np.zeros((N + 1, 3))
    tick.hw_ref[:, 2] = 0.6
    turn = qp.build_full(tick, lin)
    L = qp.layout
    cols = L.x(np.arange(1, N + 1), 8)
    np.testing.assert_allclose(turn.q[cols] - base.q[cols], -2.0 * settings.w_eta[2] * 0.6)
    other = np.setdiff1d(np.arange(L.n), cols)
    np.testing.assert_array_equal(turn.q[other], base.q[other])


def test_footstep_bounds_open_outwards_for_each_foot() -> None:
    """step_lower/upper are the left foot's (y: - inwards, + outwards); the right foot's are mirrored."""
    rng = np.random.default_rng(11)
    N, S = 4, 2
    settings = MpcSettings(horizon=N, step_slots=S, step_lower=(-0.1, -0.05), step_upper=(0.1, 0.12))
    qp = MpcQP(settings, AdaptiveGains(), MASS, SOLES)
    tick = random_tick(rng, N, S)
    tick.contacts.slot_side = np.array([1, -1])
    z = random_point(qp, tick, rng)
    prob = qp.build_full(tick, lin_at(qp, z, tick))
    L = qp.layout
    cols = L.d(np.arange(S)[:, None], np.arange(2))
    np.testing.assert_allclose(prob.lb[cols], [[-0.1, -0.05], [-0.1, -0.12]])
    np.testing.assert_allclose(prob.ub[cols], [[0.1, 0.12], [0.1, 0.05]])


def test_reduced_problem_comes_stage_by_stage_and_multistage_piqp_agrees() -> None:
    """The solver sees f(k), u_s(k), x(k+1) for k = 0..N-1, then delta and slacks; each
    constraint row sits at its first variable's stage; piqp's multistage KKT solver
    gives the general LDL's solution."""
    from acmpc.qp import QPSettings, make_backend

    rng = np.random.default_rng(5)
    N, S = 6, 2
    qp = MpcQP(MpcSettings(horizon=N, step_slots=S), AdaptiveGains(), MASS, SOLES)
    tick = random_tick(rng, N, S)
    lin = lin_at(qp, random_point(qp, tick, rng), tick)
    red = qp.build(tick, lin)
    L = qp.layout
    stage = np.full(L.n, float(N))
    for k in range(N):
        stage[L.f(k, np.arange(L.P)[:, None], np.arange(3)).ravel()] = k
        stage[L.u(k, np.arange(3))] = k
        stage[L.x(k + 1, np.arange(9))] = k
    s = stage[red.cols]
    assert np.all(np.diff(s) >= 0), "columns out of stage order"
    assert set(s[s < N]) == set(range(N))
    for M in (red.problem.A, red.problem.G):
        M = M.tocsr()
        first = [s[M.indices[M.indptr[i] : M.indptr[i + 1]]].min() for i in range(M.shape[0]) if M.indptr[i + 1] > M.indptr[i]]
        assert np.all(np.diff(first) >= 0), "rows out of stage order"
    x = {}
    for kkt in ("sparse_ldlt", "sparse_multistage"):
        r = make_backend("piqp", QPSettings(eps_abs=1e-9, kkt_solver=kkt)).solve(red.problem)
        assert r.status.value == "solved", (kkt, r.message)
        x[kkt] = r.x
    np.testing.assert_allclose(x["sparse_multistage"], x["sparse_ldlt"], atol=1e-5 * max(1.0, np.abs(x["sparse_ldlt"]).max()))


def test_force_cap_bounds_only_the_active_normal_forces_and_the_solution_keeps_it() -> None:
    """TickInput.force_cap (per contact point) lowers f_z's upper bound where the corner is active,
    leaves the inactive ones and every other bound alone, and the solved forces respect it."""
    from acmpc.qp import QPSettings, make_backend

    rng = np.random.default_rng(13)
    N, S = 6, 2
    qp = MpcQP(MpcSettings(horizon=N, step_slots=S), AdaptiveGains(), MASS, SOLES)
    tick = random_tick(rng, N, S)
    tick.contacts.points[..., 2] = 0.0
    lin = lin_at(qp, random_point(qp, tick, rng), tick)
    base = qp.build_full(tick, lin)
    cap = rng.uniform(60.0, 200.0, size=8)
    tick.force_cap = cap
    capped = qp.build_full(tick, lin)
    L = qp.layout
    fz = L.f(np.arange(N)[:, None], np.arange(8)[None, :], 2)  # (N, 8) columns of f_z
    act = tick.contacts.active
    want = np.where(act, np.minimum(cap[None, :], MpcSettings().f_max), base.ub[fz])
    np.testing.assert_array_equal(capped.ub[fz], want)
    other = np.setdiff1d(np.arange(L.n), fz.ravel())
    np.testing.assert_array_equal(capped.ub[other], base.ub[other])
    np.testing.assert_array_equal(capped.lb, base.lb)
    res = make_backend("clarabel", QPSettings(eps_abs=1e-9)).solve(capped)
    assert res.status.value == "solved"
    forces = qp.unpack(res.x, tick.x0).forces[..., 2]  # (N, 8)
    assert np.all(forces[act] <= np.broadcast_to(cap, (N, 8))[act] + 1e-6)
    uncapped = make_backend("clarabel", QPSettings(eps_abs=1e-9)).solve(base)
    assert np.max(qp.unpack(uncapped.x, tick.x0).forces[..., 2][act] - np.broadcast_to(cap, (N, 8))[act]) > 1.0  # the cap binds


@pytest.mark.parametrize("tangent", ["predicted", "measured"])
def test_eta_tangent_plane_touches_where_configured(tangent: str) -> None:
    """The linearised contraction's row is the unit direction of the previous solution's eta(1)
    ("predicted") or of the measured eta(0) ("measured"), with right-hand side max(|eta0|, alpha_bar)."""
    rng = np.random.default_rng(17)
    N, S = 5, 2
    settings = MpcSettings(horizon=N, step_slots=S, eta="first", eta_form="linearized", eta_tangent=tangent, alpha_bar=0.05)
    qp = MpcQP(settings, AdaptiveGains(), MASS, SOLES)
    tick = random_tick(rng, N, S)
    z = random_point(qp, tick, rng)
    lin = lin_at(qp, z, tick)
    prob = qp.build_full(tick, lin)
    L = qp.layout
    row = prob.G.toarray()[L.off_eta_row]
    cols = L.x(1, 6 + np.arange(3))
    eta0 = tick.x0[6:9]
    d = (eta0 if tangent == "measured" else lin.h_ang[1]) / np.linalg.norm(eta0 if tangent == "measured" else lin.h_ang[1])
    np.testing.assert_allclose(row[cols], d, atol=1e-12)
    assert prob.h[L.off_eta_row] == pytest.approx(max(np.linalg.norm(eta0), 0.05))


def test_eta_tangent_is_validated() -> None:
    from acmpc.exceptions import ConfigError

    with pytest.raises(ConfigError, match="eta_tangent"):
        MpcSettings(eta_tangent="previous")
