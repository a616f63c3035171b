"""Tests of acmpc.qp: every installed backend against a high-accuracy reference."""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp

from acmpc.exceptions import ConfigError, SolverUnavailableError
from acmpc.qp import (
    PERSISTENT_BACKENDS,
    QPResult,
    QPSettings,
    QPStatus,
    available_backends,
    make_backend,
)

BACKENDS = available_backends()
PERSISTENT = [b for b in PERSISTENT_BACKENDS if b in BACKENDS]
DENSE_CAPABLE = [b for b in BACKENDS if b in qpsolvers.dense_solvers]
TOL = 1e-5
#: Settings of the reference-matching tests.  At the default eps_abs = 1e-6
#: proxqp's x is within ~2e-5 of the optimum (see test_default_settings_accuracy);
#: 1e-7 puts every backend within 1e-5.
S = QPSettings(eps_abs=1e-7)


# --------------------------------------------------------------------------
# Problem generators and reference
# --------------------------------------------------------------------------


def _pattern(rng, m, n, density):
    """A fixed random pattern (every row and column has at least one entry)."""
    mask = rng.random((m, n)) < density
    mask[np.arange(m), rng.integers(0, n, m)] = True
    return mask


def _csc_from_mask(mask, values):
    """CSC with exactly the pattern of ``mask`` (explicit zeros kept)."""
    rows, cols = np.nonzero(mask)
    order = np.lexsort((rows, cols))
    rows, cols = rows[order], cols[order]
    m, n = mask.shape
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n))])
    return sp.csc_matrix((values(rows, cols), rows, indptr), shape=(m, n))


class QPFamily:
    """Strictly convex QPs with a frozen sparsity pattern and changing values."""

    def __init__(self, seed=0, n=14, m_eq=4, m_in=10, density=0.35):
        rng = np.random.default_rng(seed)
        self.n, self.m_eq, self.m_in = n, m_eq, m_in
        self.mask_L = np.tril(_pattern(rng, n, n, 0.25))
        np.fill_diagonal(self.mask_L, True)
        self.mask_A = _pattern(rng, m_eq, n, density)
        self.mask_G = _pattern(rng, m_in, n, density)
        self.lb_finite = rng.random(n) < 0.5
        self.ub_finite = rng.random(n) < 0.5

    def problem(self, rng, mask_A=None, mask_G=None, zeros=True):
        n = self.n
        mask_A = self.mask_A if mask_A is None else mask_A
        mask_G = self.mask_G if mask_G is None else mask_G
        # P = L L' / n + I built on a pattern that is the same for every draw
        L = _csc_from_mask(self.mask_L, lambda r, c: rng.standard_normal(r.size))
        P = sp.csc_matrix((L @ L.T) / n + sp.identity(n))

        def vals(r, c):
            v = rng.standard_normal(r.size)
            if zeros:  # a few explicit zeros in the pattern
                v[rng.random(r.size) < 0.1] = 0.0
            return v

        A = _csc_from_mask(mask_A, vals)
        G = _csc_from_mask(mask_G, vals)
        x_feas = rng.uniform(-0.5, 0.5, n)
        b = A @ x_feas
        h = G @ x_feas + rng.uniform(0.0, 0.3, self.m_in)
        h[0] = np.inf  # an inactive row given as +inf
        lb = np.where(self.lb_finite, x_feas - rng.uniform(0.0, 0.2, n), -np.inf)
        ub = np.where(self.ub_finite, x_feas + rng.uniform(0.0, 0.2, n), np.inf)
        q = 5.0 * rng.standard_normal(n)  # pushes the optimum onto constraints
        return qpsolvers.Problem(P, q, G, h, A, b, lb, ub)


def moved_entry(mask, rng):
    """Same number of nonzeros, one entry moved to a previously empty slot."""
    new = mask.copy()
    on = np.argwhere(new)
    off = np.argwhere(~new)
    i = on[rng.integers(len(on))]
    j = off[rng.integers(len(off))]
    new[tuple(i)] = False
    new[tuple(j)] = True
    return new


def reference(problem):
    """High-accuracy solution: clarabel with tight tolerances on a folded problem."""
    P, q, G, h, A, b, lb, ub = problem.unpack()
    n = q.size
    blocks, rhs = [], []
    if G is not None:
        keep = np.isfinite(h)
        blocks.append(sp.csc_matrix(G)[keep])
        rhs.append(h[keep])
    I = sp.identity(n, format="csr")
    if lb is not None:
        f = np.isfinite(lb)
        blocks.append(-I[f])
        rhs.append(-lb[f])
    if ub is not None:
        f = np.isfinite(ub)
        blocks.append(I[f])
        rhs.append(ub[f])
    Gf = sp.vstack(blocks, format="csc")
    hf = np.concatenate(rhs)
    sol = qpsolvers.solve_problem(
        qpsolvers.Problem(sp.csc_matrix(P), q, Gf, hf, A, b),
        solver="clarabel",
        tol_feas=1e-10,
        tol_gap_abs=1e-10,
        tol_gap_rel=1e-10,
    )
    assert sol.found
    return sol.x


def assert_matches(result: QPResult, problem, x_ref, where=""):
    assert result.status is QPStatus.SOLVED, f"{where}: {result.status} {result.message}"
    assert result.x is not None and result.x.shape == x_ref.shape
    err = float(np.max(np.abs(result.x - x_ref)))
    assert err < TOL, f"{where}: |x - x_ref|_inf = {err:.2e} ({result.message})"
    assert result.primal_residual < 1e-5, f"{where}: residual {result.primal_residual}"
    assert result.solve_time_s >= 0.0 and result.setup_time_s >= 0.0


# --------------------------------------------------------------------------
# Every backend, one random QP
# --------------------------------------------------------------------------


def test_backends_are_listed():
    assert BACKENDS == sorted(BACKENDS)
    assert "clarabel" in BACKENDS  # the reference solver of these tests


@pytest.mark.parametrize("name", BACKENDS)
def test_random_qp_matches_reference(name):
    fam = QPFamily(seed=1)
    rng = np.random.default_rng(11)
    prob = fam.problem(rng)
    x_ref = reference(prob)
    # the problem has active inequalities and active bounds
    assert np.any(np.isclose(prob.G @ x_ref, prob.h, atol=1e-7))
    assert np.any(np.isclose(x_ref, prob.lb, atol=1e-7) | np.isclose(x_ref, prob.ub, atol=1e-7))
    be = make_backend(name, S)
    res = be.solve(prob)
    assert_matches(res, prob, x_ref, name)
    assert res.y is not None and res.y.shape == (fam.m_eq,)
    # a second solve (warm-started where supported) gives the same answer
    res2 = be.solve(prob, initvals=res.x)
    assert_matches(res2, prob, x_ref, f"{name} (2nd)")


@pytest.mark.parametrize("name", BACKENDS)
def test_default_settings_accuracy(name):
    """With the default QPSettings every backend is within 1e-4 over a sequence."""
    fam = QPFamily(seed=15)
    rng = np.random.default_rng(25)
    be = make_backend(name)
    worst = 0.0
    for _ in range(10):
        prob = fam.problem(rng)
        res = be.solve(prob)
        assert res.status is QPStatus.SOLVED, res.message
        assert res.primal_residual < 1e-5
        worst = max(worst, float(np.max(np.abs(res.x - reference(prob)))))
    assert worst < 1e-4, worst


@pytest.mark.parametrize("name", DENSE_CAPABLE)
def test_random_qp_dense_mode(name):
    fam = QPFamily(seed=2)
    prob = fam.problem(np.random.default_rng(12))
    x_ref = reference(prob)
    be = make_backend(name, QPSettings(eps_abs=1e-7, dense=True))
    assert_matches(be.solve(prob), prob, x_ref, f"{name} dense")


@pytest.mark.parametrize("name", PERSISTENT)
def test_dense_arrays_in_problem(name):
    """A Problem given with numpy arrays also works for the sparse solvers."""
    fam = QPFamily(seed=3)
    rng = np.random.default_rng(13)
    be = make_backend(name, S)
    for _ in range(3):
        prob = fam.problem(rng)
        dense = qpsolvers.Problem(
            prob.P.toarray(), prob.q, prob.G.toarray(), prob.h, prob.A.toarray(), prob.b, prob.lb, prob.ub
        )
        assert_matches(be.solve(dense), dense, reference(prob), name)
    assert be.n_setups == 1


@pytest.mark.parametrize("name", BACKENDS)
def test_duals_satisfy_stationarity(name):
    fam = QPFamily(seed=4)
    prob = fam.problem(np.random.default_rng(14))
    res = make_backend(name, QPSettings(eps_abs=1e-8)).solve(prob)
    assert res.status is QPStatus.SOLVED
    assert res.y is not None and res.z is not None and res.z_box is not None
    grad = prob.P @ res.x + prob.q + prob.A.T @ res.y + prob.G.T @ res.z + res.z_box
    assert np.max(np.abs(grad)) < 1e-4, name
    assert np.all(res.z >= -1e-6)


@pytest.mark.parametrize("name", BACKENDS)
def test_fixed_variables(name):
    """lb == ub on some variables (contacts switched off in the MPC)."""
    fam = QPFamily(seed=16)
    rng = np.random.default_rng(26)
    be = make_backend(name, S)
    for _ in range(3):
        prob = fam.problem(rng)
        j = np.flatnonzero(fam.lb_finite & fam.ub_finite)[:2]
        assert j.size == 2
        prob.ub[j] = prob.lb[j]
        x_ref = reference(prob)
        res = be.solve(prob)
        assert_matches(res, prob, x_ref, name)
        grad = prob.P @ res.x + prob.q + prob.A.T @ res.y + prob.G.T @ res.z + res.z_box
        assert np.max(np.abs(grad)) < 1e-4, name


# --------------------------------------------------------------------------
# Infeasible problems
# --------------------------------------------------------------------------


def _infeasible_bound_vs_row():
    """x0 <= -1 (row of G) and x0 >= 1 (lower bound)."""
    n = 3
    P = sp.identity(n, format="csc")
    G = sp.csc_matrix(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]]))
    h = np.array([-1.0, 5.0])
    lb = np.array([1.0, -np.inf, -np.inf])
    ub = np.array([np.inf, np.inf, 2.0])
    return qpsolvers.Problem(P, np.ones(n), G, h, None, None, lb, ub)


def _infeasible_eq_vs_rows():
    """x0 + x1 = 3 with x0 <= 1 and x1 <= 1."""
    P = sp.identity(2, format="csc")
    A = sp.csc_matrix(np.array([[1.0, 1.0]]))
    G = sp.csc_matrix(np.eye(2))
    return qpsolvers.Problem(P, np.zeros(2), G, np.ones(2), A, np.array([3.0]))


@pytest.mark.parametrize("make", [_infeasible_bound_vs_row, _infeasible_eq_vs_rows])
@pytest.mark.parametrize("name", BACKENDS)
def test_infeasible_not_solved(name, make):
    be = make_backend(name, S)
    res = be.solve(make())
    assert res.status is not QPStatus.SOLVED, res.message
    assert res.x is None
    assert isinstance(res.message, str)


@pytest.mark.parametrize("name", ["proxqp", "osqp", "piqp", "clarabel"])
def test_infeasible_detected_as_such(name):
    if name not in BACKENDS:
        pytest.skip(f"{name} not installed")
    res = make_backend(name).solve(_infeasible_eq_vs_rows())
    assert res.status is QPStatus.INFEASIBLE, res.message
    if name != "proxqp":
        # proxsuite 0.8 does not find the certificate when the conflict is
        # between two rows with the same coefficients and opposite sides
        # (x0 <= -1 in G, x0 >= 1 as a bound): it runs to max_iter instead.
        res = make_backend(name).solve(_infeasible_bound_vs_row())
        assert res.status is QPStatus.INFEASIBLE, res.message


def test_proxqp_infeasible_bound_conflict_hits_max_iter():
    """Documents the proxsuite limitation above; max_iter bounds the cost."""
    if "proxqp" not in BACKENDS:
        pytest.skip("proxqp not installed")
    res = make_backend("proxqp", QPSettings(max_iter=200)).solve(_infeasible_bound_vs_row())
    assert res.status in (QPStatus.MAX_ITER, QPStatus.INFEASIBLE)


def test_trivially_infeasible_bounds():
    prob = qpsolvers.Problem(
        sp.identity(2, format="csc"), np.zeros(2), None, None, None, None, np.array([1.0, 0.0]), np.array([0.0, 1.0])
    )
    res = make_backend("clarabel").solve(prob)
    assert res.status is QPStatus.INFEASIBLE and "lb > ub" in res.message


@pytest.mark.parametrize("name", BACKENDS)
def test_zero_row_with_rounding_noise_is_feasible(name):
    """An all-zero row of G with h = -7e-18 (as in the external LIPMWALK problems) is
    0 <= 0 to every backend; the row is kept, so the dual has one entry per row."""
    fam = QPFamily(seed=1)
    prob = fam.problem(np.random.default_rng(11))
    x_ref = reference(prob)
    G = sp.vstack([sp.csc_matrix(prob.G), sp.csc_matrix((1, prob.G.shape[1]))], format="csc")
    noisy = qpsolvers.Problem(prob.P, prob.q, G, np.append(prob.h, -7e-18), prob.A, prob.b, prob.lb, prob.ub)
    res = make_backend(name, S).solve(noisy)
    assert_matches(res, noisy, x_ref, name)
    if res.z is not None:
        assert res.z.shape == (G.shape[0],)


def test_zero_row_with_negative_h_is_infeasible():
    G = sp.csc_matrix(np.array([[1.0, 0.0], [0.0, 0.0]]))
    prob = qpsolvers.Problem(sp.identity(2, format="csc"), np.zeros(2), G, np.array([1.0, -1e-3]))
    res = make_backend("clarabel").solve(prob)
    assert res.status is QPStatus.INFEASIBLE and "row 1 of G is zero" in res.message


def test_nan_data_is_failed():
    prob = QPFamily(seed=5).problem(np.random.default_rng(5))
    prob.q[0] = np.nan
    res = make_backend(BACKENDS[0]).solve(prob)
    assert res.status is QPStatus.FAILED and "q" in res.message


# --------------------------------------------------------------------------
# Persistent backends: same pattern, changing values, one pattern change
# --------------------------------------------------------------------------


@pytest.mark.parametrize("pool", [1, 16])
@pytest.mark.parametrize("dense", [False, True])
@pytest.mark.parametrize("name", PERSISTENT)
def test_persistent_sequence_with_pattern_change(name, dense, pool):
    fam = QPFamily(seed=6)
    rng = np.random.default_rng(16)
    alt_A = moved_entry(fam.mask_A, rng)
    alt_G = moved_entry(fam.mask_G, rng)
    be = make_backend(name, QPSettings(eps_abs=1e-7, dense=dense, pattern_pool=pool))
    for k in range(20):
        if k in (10, 15):  # same nnz count, different indices: must re-setup (or bring back its solver)
            prob = fam.problem(rng, mask_A=alt_A, mask_G=alt_G)
        else:
            prob = fam.problem(rng)
        res = be.solve(prob)
        assert_matches(res, prob, reference(prob), f"{name} tick {k}")
    if dense and be.uses_dense:  # the dense solvers do not depend on the pattern
        assert be.n_setups == 1 and be.n_updates == 19 and be.n_pool_hits == 0
    elif pool == 1:  # setup at 0, re-setup at 10, 11, 15 and 16
        assert be.n_setups == 5 and be.n_updates == 15 and be.n_pool_hits == 0
    else:  # setup at 0 and 10; at 11, 15 and 16 the kept solver of that pattern is updated
        assert be.n_setups == 2 and be.n_updates == 18 and be.n_pool_hits == 3


@pytest.mark.parametrize("name", PERSISTENT)
def test_pattern_token_stands_for_the_index_arrays(name):
    """`QPBackend.solve(..., pattern=token)`: the caller's token replaces the comparison of the index
    arrays.  The sequence above with one token per pattern gives the same solutions, set-ups and pool hits
    as without tokens; a change of which bounds are finite still re-sets the solver up under one token."""
    fam = QPFamily(seed=6)
    alt = moved_entry(fam.mask_A, np.random.default_rng(16)), moved_entry(fam.mask_G, np.random.default_rng(17))
    runs = []
    for use_token in (False, True):
        rng = np.random.default_rng(16)
        be = make_backend(name, QPSettings(eps_abs=1e-7))
        xs = []
        for k in range(20):
            moved = k in (10, 15)
            prob = fam.problem(rng, mask_A=alt[0], mask_G=alt[1]) if moved else fam.problem(rng)
            res = be.solve(prob, pattern=(b"moved" if moved else b"base") if use_token else None)
            assert_matches(res, prob, reference(prob), f"{name} tick {k} token {use_token}")
            xs.append(res.x)
        runs.append((xs, be.n_setups, be.n_updates, be.n_pool_hits))
    assert runs[0][1:] == runs[1][1:] == (2, 18, 3)
    assert all(np.array_equal(a, b) for a, b in zip(runs[0][0], runs[1][0]))
    # same token, bounds made infinite: the key still sees it
    prob = fam.problem(np.random.default_rng(3))
    unbounded = qpsolvers.Problem(prob.P, prob.q, prob.G, prob.h, prob.A, prob.b, None, None)
    be = make_backend(name, QPSettings(eps_abs=1e-7))
    be.solve(prob, pattern=b"base")
    assert_matches(be.solve(unbounded, pattern=b"base"), unbounded, reference(unbounded), name)
    assert be.n_setups == 2


@pytest.mark.parametrize("name", PERSISTENT)
def test_pattern_pool_keeps_at_most_its_size(name):
    fam = QPFamily(seed=11)
    rng = np.random.default_rng(21)
    masks = [(fam.mask_A, fam.mask_G)]
    for _ in range(3):
        masks.append((moved_entry(masks[-1][0], rng), moved_entry(masks[-1][1], rng)))
    be = make_backend(name, QPSettings(eps_abs=1e-7, pattern_pool=2))
    order = [0, 1, 0, 2, 3, 0, 3]  # pool of 2: 0, 1 set up; 0 kept; 2, 3 set up (1 dropped); 0 again set up; 3 kept
    for i in order:
        prob = fam.problem(rng, mask_A=masks[i][0], mask_G=masks[i][1])
        assert_matches(be.solve(prob), prob, reference(prob), f"{name} pattern {i}")
    assert be.n_setups == 5 and be.n_pool_hits == 2


@pytest.mark.parametrize("name", PERSISTENT)
def test_prepared_pattern_solves_as_a_setup_would(name):
    """`QPBackend.prepare`: a solver set up ahead on other values gives at its first solve the x of a solver
    set up on that problem (to 1e-9: piqp's update of changed variable bounds is not bitwise its set-up; the
    MPC's bounds stay, and its runs are bitwise equal, `tests/test_closed_loop.py`); the current pattern
    stays current, and a prepared pattern is kept beyond ``pattern_pool``.  Backends that do not prepare
    return False."""
    fam = QPFamily(seed=12)
    rng = np.random.default_rng(22)
    alt = moved_entry(fam.mask_A, rng), moved_entry(fam.mask_G, rng)
    base = [fam.problem(rng) for _ in range(3)]
    ahead, target, again = (fam.problem(rng, mask_A=alt[0], mask_G=alt[1]) for _ in range(3))
    be = make_backend(name, QPSettings(eps_abs=1e-7, pattern_pool=1))
    assert_matches(be.solve(base[0], pattern=b"base"), base[0], reference(base[0]), name)
    made = be.prepare(ahead, pattern=b"alt")
    assert made is be.prepares
    if not made:
        return
    assert be.n_prepared == 1 and not be.prepare(ahead, pattern=b"alt")  # there already
    assert not be.prepare(base[1], pattern=b"base")  # the current one
    assert_matches(be.solve(base[1], pattern=b"base"), base[1], reference(base[1]), name)
    assert (be.n_setups, be.n_updates) == (1, 1)  # still current: updated
    res = be.solve(target, pattern=b"alt")
    assert (be.n_setups, be.n_pool_hits) == (1, 1)
    fresh = make_backend(name, QPSettings(eps_abs=1e-7)).solve(target, pattern=b"alt")
    np.testing.assert_allclose(res.x, fresh.x, rtol=0.0, atol=1e-9)
    assert_matches(res, target, reference(target), name)
    # pool of 1: the unprepared pattern is dropped when it is left, the prepared one is kept
    assert_matches(be.solve(base[2], pattern=b"base"), base[2], reference(base[2]), name)
    assert_matches(be.solve(again, pattern=b"alt"), again, reference(again), name)
    assert (be.n_setups, be.n_pool_hits) == (2, 2)
    # a problem that is not valid is not prepared (the solve reports it)
    bad = qpsolvers.Problem(base[0].P, np.full(fam.n, np.nan), base[0].G, base[0].h, base[0].A, base[0].b)
    assert not be.prepare(bad, pattern=b"bad")


def test_a_failing_prepare_leaves_the_current_solver(monkeypatch):
    """A set-up that raises inside `prepare` returns False and keeps the current pattern's solver: the next
    solve of that pattern is an update."""
    if "piqp" not in BACKENDS:
        pytest.skip("piqp not installed")
    fam = QPFamily(seed=13)
    rng = np.random.default_rng(23)
    alt = moved_entry(fam.mask_A, rng), moved_entry(fam.mask_G, rng)
    be = make_backend("piqp", QPSettings(eps_abs=1e-7))
    be.solve(fam.problem(rng), pattern=b"base")

    def boom(canon):
        raise RuntimeError("set-up failed")

    monkeypatch.setattr(be, "_setup", boom)
    assert not be.prepare(fam.problem(rng, mask_A=alt[0], mask_G=alt[1]), pattern=b"alt")
    monkeypatch.undo()
    prob = fam.problem(rng)
    assert_matches(be.solve(prob, pattern=b"base"), prob, reference(prob), "piqp")
    assert (be.n_setups, be.n_updates, be.n_prepared) == (1, 1, 0)


@pytest.mark.parametrize("name", PERSISTENT)
def test_persistent_bound_finiteness_change_resets(name):
    fam = QPFamily(seed=7)
    rng = np.random.default_rng(17)
    be = make_backend(name, S)
    prob = fam.problem(rng)
    assert_matches(be.solve(prob), prob, reference(prob), name)
    prob = fam.problem(rng)
    j = int(np.flatnonzero(~fam.ub_finite)[0])
    prob.ub[j] = prob.lb[j] + 0.05 if np.isfinite(prob.lb[j]) else 0.1
    assert_matches(be.solve(prob), prob, reference(prob), name)
    assert be.n_setups == 2


@pytest.mark.parametrize("name", PERSISTENT)
def test_persistent_recovers_after_infeasible(name):
    fam = QPFamily(seed=8)
    fam.lb_finite[:] = True
    fam.ub_finite[:] = True
    rng = np.random.default_rng(18)
    be = make_backend(name, S)
    for k in range(3):
        prob = fam.problem(rng)
        assert_matches(be.solve(prob), prob, reference(prob), f"{name} {k}")
    # same pattern and same finite bounds, but b[0] out of reach of the box
    bad = fam.problem(rng)
    reach = np.abs(bad.A[[0]]).toarray().ravel() @ np.maximum(np.abs(bad.lb), np.abs(bad.ub))
    bad.b[0] = reach + 10.0
    res = be.solve(bad)
    assert res.status is not QPStatus.SOLVED
    assert be.n_setups == 1  # the infeasible problem went through update()
    for k in range(3):
        prob = fam.problem(rng)
        assert_matches(be.solve(prob), prob, reference(prob), f"{name} after infeasible {k}")


@pytest.mark.parametrize("name", PERSISTENT)
def test_persistent_reset(name):
    fam = QPFamily(seed=9)
    rng = np.random.default_rng(19)
    be = make_backend(name, S)
    be.solve(fam.problem(rng))
    be.reset()
    prob = fam.problem(rng)
    assert_matches(be.solve(prob), prob, reference(prob), name)
    assert be.n_setups == 2


def test_warm_start_off_still_correct():
    fam = QPFamily(seed=10)
    rng = np.random.default_rng(20)
    for name in PERSISTENT:
        be = make_backend(name, QPSettings(eps_abs=1e-7, warm_start=False))
        for _ in range(3):
            prob = fam.problem(rng)
            assert_matches(be.solve(prob), prob, reference(prob), name)


# --------------------------------------------------------------------------
# Never raises; residual check
# --------------------------------------------------------------------------


@pytest.mark.parametrize("name", BACKENDS)
def test_exception_in_solver_is_failed(name, monkeypatch):
    prob = QPFamily(seed=11).problem(np.random.default_rng(21))
    be = make_backend(name, S)
    assert be.solve(prob).status is QPStatus.SOLVED

    def boom(*args, **kwargs):
        raise RuntimeError("solver exploded")

    if be.persistent:
        monkeypatch.setattr(be, "_run", boom)
    else:
        monkeypatch.setattr(qpsolvers, "solve_problem", boom)
    res = be.solve(prob)
    assert res.status is QPStatus.FAILED
    assert res.x is None
    assert "solver exploded" in res.message and "RuntimeError" in res.message
    monkeypatch.undo()
    # usable again afterwards (state dropped, re-created)
    assert_matches(be.solve(prob), prob, reference(prob), name)


def test_exception_inside_osqp_library(monkeypatch):
    if "osqp" not in BACKENDS:
        pytest.skip("osqp not installed")
    import osqp

    def boom(self, *a, **k):
        raise ValueError("osqp internal error")

    monkeypatch.setattr(osqp.OSQP, "solve", boom)
    res = make_backend("osqp").solve(QPFamily(seed=12).problem(np.random.default_rng(22)))
    assert res.status is QPStatus.FAILED and "osqp internal error" in res.message


def test_garbage_problem_is_failed():
    be = make_backend(BACKENDS[0])
    prob = qpsolvers.Problem(sp.identity(3, format="csc"), np.zeros(3))
    prob.q = np.zeros(4)  # inconsistent with P
    res = be.solve(prob)
    assert res.status is QPStatus.FAILED and res.message


def _fake_solution(problem, x):
    sol = qpsolvers.Solution(problem)
    sol.found = True
    sol.x = x
    sol.y = np.zeros(0)
    sol.z = np.zeros(0)
    return sol


@pytest.mark.parametrize("bad", ["violating", "nan"])
def test_invalid_solution_detected(monkeypatch, bad):
    fam = QPFamily(seed=13)
    prob = fam.problem(np.random.default_rng(23))
    x_ref = reference(prob)
    x = x_ref + 1e-2 if bad == "violating" else np.full_like(x_ref, np.nan)
    monkeypatch.setattr(qpsolvers, "solve_problem", lambda p, solver, **kw: _fake_solution(p, x))
    res = make_backend("clarabel").solve(prob)
    assert res.status is QPStatus.INVALID_SOLUTION, res.message
    assert res.x is None


def test_residual_tolerance_is_scaled(monkeypatch):
    """A violation of 1e-4 passes with |h|_inf = 100 and tol 1e-5 (scaled 1e-3)."""
    P = sp.identity(2, format="csc")
    G = sp.csc_matrix(np.array([[1.0, 0.0], [0.0, 1.0]]))
    h = np.array([1.0, 100.0])
    prob = qpsolvers.Problem(P, -np.array([5.0, 0.0]), G, h)
    x = np.array([1.0 + 1e-4, 0.0])
    monkeypatch.setattr(qpsolvers, "solve_problem", lambda p, solver, **kw: _fake_solution(p, x))
    res = make_backend("clarabel").solve(prob)
    assert res.status is QPStatus.SOLVED
    assert res.primal_residual == pytest.approx(1e-4)
    res = make_backend("clarabel", QPSettings(residual_tol=1e-7)).solve(prob)
    assert res.status is QPStatus.INVALID_SOLUTION


# --------------------------------------------------------------------------
# Registry and settings
# --------------------------------------------------------------------------


def test_make_backend_unknown():
    with pytest.raises(SolverUnavailableError) as info:
        make_backend("nope")
    msg = str(info.value)
    assert "nope" in msg and "pip install" in msg
    for name in BACKENDS:
        assert name in msg


def test_make_backend_names():
    for name in BACKENDS:
        be = make_backend(name, S)
        assert be.name == name
        assert be.persistent == (name in PERSISTENT_BACKENDS)
    be = make_backend("qpsolvers:" + BACKENDS[0])
    assert not be.persistent


def test_settings_validation():
    with pytest.raises(ConfigError):
        QPSettings(eps_abs=0.0)
    with pytest.raises(ConfigError):
        QPSettings(max_iter=0)
    with pytest.raises(ConfigError):
        QPSettings(time_limit_s=-1.0)


def test_max_iter_reported():
    if "osqp" not in BACKENDS:
        pytest.skip("osqp not installed")
    prob = QPFamily(seed=14).problem(np.random.default_rng(24))
    res = make_backend("osqp", QPSettings(max_iter=2, eps_abs=1e-10)).solve(prob)
    assert res.status is QPStatus.MAX_ITER and res.x is None
