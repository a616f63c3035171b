"""The benchmark's metrics, one external problem through every backend, the NLP reference on one tick."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from acmpc.qp import QPResult, QPSettings, QPStatus, available_backends, make_backend  # noqa: E402
from acmpc_solvers import bench  # noqa: E402
from acmpc_solvers import nlp_reference as nr  # noqa: E402


# --------------------------------------------------------------------------
# A tiny QP with a known primal-dual solution
# --------------------------------------------------------------------------
# min 1/2 |x|^2  s.t.  x1 + x2 + x3 = 1,  x1 <= 0.1 (G row),  x3 <= +inf (G row, never binding),  x2 <= 0.2 (bound)
# -> x = (0.1, 0.2, 0.7), y = -0.7, z = (0.6, 0), z_box = (0, 0.5, 0) (upper bound active: positive),
# f = 0.27, dual residual 0, duality gap 0.


def tiny():
    P = sp.identity(3, format="csc")
    q = np.zeros(3)
    G = sp.csc_matrix(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    h = np.array([0.1, np.inf])
    A = sp.csc_matrix(np.ones((1, 3)))
    b = np.array([1.0])
    lb = np.array([-np.inf, -5.0, -np.inf])
    ub = np.array([np.inf, 0.2, np.inf])
    prob = qpsolvers.Problem(P, q, G, h, A, b, lb, ub)
    sol = dict(x=np.array([0.1, 0.2, 0.7]), y=np.array([-0.7]), z=np.array([0.6, 0.0]), z_box=np.array([0.0, 0.5, 0.0]))
    return prob, sol


def test_metrics_at_the_known_solution():
    prob, s = tiny()
    assert bench.primal_residual(prob, s["x"]) == pytest.approx(0.0, abs=1e-15)
    assert bench.dual_residual(prob, s["x"], s["y"], s["z"], s["z_box"]) == pytest.approx(0.0, abs=1e-15)
    assert bench.duality_gap(prob, s["x"], s["y"], s["z"], s["z_box"]) == pytest.approx(0.0, abs=1e-15)
    assert bench.Canon(prob).objective(s["x"]) == pytest.approx(0.27)
    assert bench.Canon(prob).scale() == 1.0  # max(1, |h finite|, |b|)


def test_metrics_detect_errors():
    prob, s = tiny()
    x = s["x"] + np.array([0.05, 0.0, 0.0])  # violates x1 <= 0.1 by 0.05 and the equality by 0.05
    assert bench.primal_residual(prob, x) == pytest.approx(0.05)
    x = s["x"] + np.array([0.0, 0.3, -0.3])  # violates the bound x2 <= 0.2 by 0.3
    assert bench.primal_residual(prob, x) == pytest.approx(0.3)
    assert bench.primal_residual(prob, None) == float("inf")
    assert bench.primal_residual(prob, np.array([np.nan, 0, 0])) == float("inf")
    # wrong sign convention for the bound dual (z_lb - z_ub instead of z_ub - z_lb)
    assert bench.dual_residual(prob, s["x"], s["y"], s["z"], -s["z_box"]) == pytest.approx(1.0)
    # ... and in the gap it is charged to the lower bound lb2 = -5: |0.54 - 0.7 + 0.06 + (-5)(-0.5)| = 2.4
    assert bench.duality_gap(prob, s["x"], s["y"], s["z"], -s["z_box"]) == pytest.approx(2.4)
    # missing duals: n/a, not 0
    assert bench.dual_residual(prob, s["x"], None, s["z"], s["z_box"]) is None
    assert bench.duality_gap(prob, s["x"], s["y"], None, s["z_box"]) is None
    # a nonzero dual on a row with h = +inf makes the gap infinite
    assert bench.duality_gap(prob, s["x"], s["y"], np.array([0.6, 0.1]), s["z_box"]) == float("inf")


def test_metrics_match_qpsolvers_on_a_finite_problem():
    rng = np.random.default_rng(3)
    n, m, p = 6, 4, 2
    M = rng.normal(size=(n, n))
    P = M @ M.T + np.eye(n)
    prob = qpsolvers.Problem(P, rng.normal(size=n), rng.normal(size=(m, n)), rng.random(m), rng.normal(size=(p, n)), rng.normal(size=p),
                             -np.ones(n), np.ones(n))
    x, y, z, zb = rng.normal(size=n), rng.normal(size=p), rng.random(m), rng.normal(size=n)
    sol = qpsolvers.Solution(prob)
    sol.found, sol.x, sol.y, sol.z, sol.z_box = True, x, y, z, zb
    assert bench.primal_residual(prob, x) == pytest.approx(sol.primal_residual())
    assert bench.dual_residual(prob, x, y, z, zb) == pytest.approx(sol.dual_residual())
    assert bench.duality_gap(prob, x, y, z, zb) == pytest.approx(sol.duality_gap())


def test_shifted_geomean():
    assert bench.shifted_geomean([0.004], 0.01) == pytest.approx(0.004)
    assert bench.shifted_geomean([1.0, 4.0], 1e-12) == pytest.approx(2.0, rel=1e-9)
    v = [0.001, 0.002, 10.0]
    assert min(v) < bench.shifted_geomean(v, 0.01) < np.mean(v)


def test_evaluate_success_and_agreement():
    prob, s = tiny()
    res = QPResult(QPStatus.SOLVED, s["x"], s["y"], s["z"], 1e-3, 2e-3, 5, 0.0, "ok", s["z_box"])
    row = bench.evaluate(prob, res, 1e-6, ref=dict(cost=0.27, x=s["x"]))
    assert row["success"] and row["agrees"] and row["qpb_mid"] and row["qpb_default"]
    assert row["total_ms"] == pytest.approx(3.0)
    bad = QPResult(QPStatus.SOLVED, s["x"] + np.array([1e-3, 0, 0]), s["y"], s["z"], 0.0, 0.0, 1, 0.0, "ok", s["z_box"])
    row = bench.evaluate(prob, bad, 1e-6, ref=dict(cost=0.27, x=s["x"]))
    assert not row["success"] and not row["agrees"]
    failed = QPResult(QPStatus.MAX_ITER, None, None, None, 0.0, 0.0, None, float("inf"), "max iter")
    row = bench.evaluate(prob, failed, 1e-6)
    assert not row["success"] and row["dual_res"] is None and row["gap"] is None


def test_a_raising_backend_is_a_failure_not_a_crash():
    class Boom:
        def solve(self, problem, initvals=None):
            raise RuntimeError("boom")

    prob, _ = tiny()
    res = bench.solve_guarded(Boom(), prob)
    assert res.status is QPStatus.FAILED and "boom" in res.message


def test_variants():
    assert bench.variants("piqp") == [("sparse", "cold"), ("sparse", "warm"), ("dense", "cold"), ("dense", "warm")]
    assert bench.variants("osqp") == [("sparse", "cold"), ("sparse", "warm")]
    if "daqp" in qpsolvers.dense_solvers and "daqp" not in qpsolvers.sparse_solvers:
        assert bench.variants("daqp") == [("dense", "cold"), ("dense", "warm")]


def test_fit_exponent():
    ns = [5, 10, 20, 40]
    assert bench.fit_exponent(ns, [2.0 * n**1.5 for n in ns]) == pytest.approx(1.5)
    assert bench.fit_exponent(ns[:2], [1.0, 2.0]) is None


# --------------------------------------------------------------------------
# One external problem through every backend
# --------------------------------------------------------------------------

EXTERNAL = bench.DEFAULT_EXTERNAL / "LIPMWALK0.npz"


@pytest.mark.skipif(not EXTERNAL.exists(), reason="mpc_qpbenchmark data not available")
@pytest.mark.parametrize("backend", available_backends())
def test_external_problem_every_backend(backend):
    prob = bench._sparsify(qpsolvers.Problem.load(str(EXTERNAL)))
    ref = make_backend("clarabel" if "clarabel" in available_backends() else backend, QPSettings(eps_abs=1e-9)).solve(prob)
    assert ref.ok
    c = bench.Canon(prob)
    refd = dict(cost=c.objective(ref.x), x=ref.x)
    for mode, start in bench.variants(backend):
        be = make_backend(backend, QPSettings(eps_abs=1e-6, warm_start=start == "warm", dense=mode == "dense"))
        res = bench.solve_guarded(be, prob, ref.x if start == "warm" else None)
        row = bench.evaluate(prob, res, 1e-6, refd, c)
        assert row["success"], (backend, mode, start, row["status"], row["message"])
        assert row["agrees"], (backend, mode, start, row.get("cost_rel_err"))
        if row["dual_res"] is not None:
            assert row["dual_res"] < 1e-3


@pytest.mark.skipif(not (bench.DEFAULT_EXTERNAL / "LIPMWALK4.npz").exists(), reason="mpc_qpbenchmark data not available")
@pytest.mark.parametrize("backend", [b for b in ("proxqp", "osqp") if b in available_backends()])
def test_external_zero_row_problem_sparse(backend):
    """LIPMWALK4 has an all-zero row of G with h = -7e-18: proxqp (sparse) and OSQP called it infeasible."""
    prob = bench._sparsify(qpsolvers.Problem.load(str(bench.DEFAULT_EXTERNAL / "LIPMWALK4.npz")))
    ref = make_backend("clarabel", QPSettings(eps_abs=1e-9)).solve(prob)
    c = bench.Canon(prob)
    res = bench.solve_guarded(make_backend(backend, QPSettings(eps_abs=1e-6, dense=False)), prob, None)
    row = bench.evaluate(prob, res, 1e-6, dict(cost=c.objective(ref.x), x=ref.x), c)
    assert row["success"] and row["agrees"], (row["status"], row["message"], row.get("cost_rel_err"))


def test_load_external_sparsifies():
    if not EXTERNAL.exists():
        pytest.skip("mpc_qpbenchmark data not available")
    probs = bench.load_external(EXTERNAL.parent)
    assert len(probs) >= 60
    name, family, p = probs[0]
    assert name == "LIPMWALK0" and family == "LIPMWALK"
    by_name = {n: q for n, _, q in probs}
    quad = by_name.get("QUADCMPC3")
    if quad is not None:  # stored dense, sparse in fact: exact zeros dropped
        assert sp.issparse(quad.P) and quad.P.nnz < 0.1 * quad.P.shape[0] ** 2


# --------------------------------------------------------------------------
# The NLP reference on one tick
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def walking_tick():
    """(MpcQP, TickInput, Linearization) of a single-support tick of the centroidal payload walk."""
    from acmpc.centroidal_sim import build_setup, run_centroidal
    from acmpc.config import load_scenario

    sc = load_scenario(str(ROOT / "configs" / "walk_payload.toml"), ["output.plots=false", "output.progress=false", "duration_s=1.5", "solver.name=piqp"])
    setup = build_setup(sc)
    seen = []
    setup.controller.recorder = lambda t, tick, lin, problem, x, status, ms: seen.append((t, tick, lin))
    run_centroidal(setup)
    for t, tick, lin in reversed(seen):
        if tick.contacts.active[0].sum() == 4 and tick.contacts.slot_used.any():
            return setup.controller.qp, tick, lin
    return (setup.controller.qp,) + seen[-1][1:]


def test_cost_constant_makes_the_cost_a_sum_of_squares(walking_tick):
    qp, tick, lin = walking_tick
    rng = np.random.default_rng(0)
    full = qp.build_full(tick, lin)
    for _ in range(5):
        z = rng.normal(scale=50.0, size=qp.layout.n)
        assert nr.true_cost(qp, tick, z, full) >= -1e-6
    # without the slack penalties (linear), the corner-symmetry term and the Hessian floor (squares with no
    # common zero) the cost is a sum of squares that can all vanish: its unconstrained minimum is 0
    import dataclasses

    import scipy.sparse.linalg as spla
    from acmpc.mpc import MpcQP

    qp0 = MpcQP(dataclasses.replace(qp.settings, w_symmetry=(0.0, 0.0, 0.0), hessian_floor=1e-12), qp.gains, qp.mass, qp.groups)
    full0 = qp0.build_full(tick, lin)
    keep = np.arange(qp0.layout.off_sv)
    P = sp.csc_matrix(full0.P)[keep][:, keep]
    z_star = np.zeros(qp0.layout.n)
    z_star[keep] = spla.spsolve(sp.csc_matrix(P), -np.asarray(full0.q)[keep])
    c0 = nr.cost_constant(qp0, tick)
    assert c0 > 0
    assert abs(nr.true_cost(qp0, tick, z_star, full0)) <= 1e-6 * c0


def test_exact_rollout_is_feasible(walking_tick):
    qp, tick, lin = walking_tick
    red = qp.build(tick, lin)
    res = make_backend("piqp" if "piqp" in available_backends() else "clarabel", QPSettings(eps_abs=1e-8)).solve(red.problem)
    assert res.ok
    z = red.expand(res.x)
    zr = nr.exact_rollout(qp, tick, z)
    v = nr.nonlinear_violation(qp, tick, zr)
    assert v["eq"] < 1e-8 and v["ineq"] < 1e-6


@pytest.mark.skipif(not nr.casadi_available(), reason="casadi not installed (pip install 'casadi>=3.6')")
def test_nlp_reference_beats_the_feasible_qp_plan(walking_tick):
    qp, tick, lin = walking_tick
    red = qp.build(tick, lin)
    res = make_backend("piqp" if "piqp" in available_backends() else "clarabel", QPSettings(eps_abs=1e-8)).solve(red.problem)
    assert res.ok
    z_qp = red.expand(res.x)
    nlp = nr.TickNlp(qp, tick, lin)
    out = nlp.solve(nr.pack_linearization(qp, tick, lin))
    assert out.success, out.status
    assert out.violation["max"] < 1e-6
    zr = nr.exact_rollout(qp, tick, z_qp)
    assert nr.nonlinear_violation(qp, tick, zr)["max"] < 1e-6  # a feasible point of the NLP
    cost_qp = nr.true_cost(qp, tick, zr, nlp.full)
    assert out.cost <= cost_qp + 1e-6 * max(1.0, abs(cost_qp))
    # the QP's own solution violates the exact angular-momentum dynamics (that is what is linearised)
    assert nr.nonlinear_violation(qp, tick, z_qp)["hw_dynamics"] >= 0.0
    # SQP from the QP solution approaches the NLP optimum
    z = z_qp
    for _ in range(3):
        red = qp.build(tick, nr.linearization_from(qp, z, tick))
        r = make_backend("piqp" if "piqp" in available_backends() else "clarabel", QPSettings(eps_abs=1e-8)).solve(red.problem, red.restrict(z))
        assert r.ok
        z = red.expand(r.x)
    cost_sqp = nr.true_cost(qp, tick, nr.exact_rollout(qp, tick, z), nlp.full)
    assert cost_sqp <= cost_qp + 1e-6 * abs(cost_qp)
    assert abs(cost_sqp - out.cost) <= 1e-3 * out.cost


@pytest.mark.parametrize("mode", ["wrench", "blocking"])
def test_wrench_restriction_is_feasible_for_the_corner_qp(tmp_path, mode) -> None:
    """`solvers/wrench_timing.py`: the QP restricted to sole wrenches (corner forces T w) or to forces held over
    knot pairs has fewer variables; its solution, mapped back, satisfies the corner QP's constraints and costs
    no less."""
    from acmpc.centroidal_sim import build_setup, run_centroidal
    from acmpc.config import load_scenario
    from acmpc.qp import QPSettings, make_backend
    from acmpc.record import QPRecorder
    from acmpc_solvers.nlp_reference import load_tick
    from acmpc_solvers.wrench_timing import blocking_restriction, wrench_restriction

    cfg = ROOT / "configs" / "walk_payload.toml"
    setup = build_setup(load_scenario(cfg, ["duration_s=0.2", "output.plots=false"]))
    setup.controller.recorder = QPRecorder(tmp_path)
    run_centroidal(setup)
    qp = setup.controller.qp
    tick, lin, _ = load_tick(sorted(tmp_path.glob("tick_*.npz"))[5])
    red, restricted, M = (wrench_restriction if mode == "wrench" else blocking_restriction)(qp, tick, lin)
    assert restricted.q.size < red.problem.q.size and M.shape == (red.problem.q.size, restricted.q.size)
    solver = make_backend("clarabel", QPSettings(eps_abs=1e-9))
    full, sub = solver.solve(red.problem), make_backend("clarabel", QPSettings(eps_abs=1e-9)).solve(restricted)
    assert full.status.value == "solved" and sub.status.value == "solved"
    x = M @ sub.x
    pr = red.problem
    scale = max(1.0, np.abs(pr.h[np.isfinite(pr.h)]).max(), np.abs(pr.b).max())
    assert np.abs(pr.A @ x - pr.b).max() <= 1e-6 * scale
    assert (pr.G @ x - pr.h).max() <= 1e-6 * scale
    assert (pr.lb - x).max() <= 1e-6 * scale and (x - pr.ub).max() <= 1e-6 * scale
    cost = lambda z: 0.5 * z @ (pr.P @ z) + pr.q @ z  # noqa: E731
    assert cost(x) >= cost(full.x) - 1e-6 * max(1.0, abs(cost(full.x)))


def test_bench_tick_writes_its_table_and_profiles_the_tick(tmp_path, capsys) -> None:
    """`solvers/bench_tick.py` on a short walk: the JSON row per backend with the tick's parts, and with
    ``--profile`` the functions of the tick by own time (the solver's call among them)."""
    import json

    from acmpc_solvers.bench_tick import main as bench_tick

    out = tmp_path / "tick.json"
    assert bench_tick(["--config", str(ROOT / "configs" / "walk_payload.toml"), "--solvers", "piqp",
                       "--set", "duration_s=1.0", "--out", str(out), "--profile", "5"]) == 0
    row = json.loads(out.read_text())["rows"][0]
    assert row["solver"] == "piqp" and row["qp_failures"] == 0 and row["mpc_ticks"] == 50
    assert set(row["parts_median_ms"]) >= {"build", "solver_setup", "solve", "backend", "rest"}
    text = capsys.readouterr().out
    lines = [ln for ln in text[text.index("profile of the tick"):].splitlines() if ln.startswith("| `")]
    assert len(lines) == 5
    assert any("piqp" in ln and "solve" in ln for ln in lines)  # the solver's own call is among them


def test_bench_wbc_replays_the_loop_exactly_and_splits_the_call(tmp_path) -> None:
    """`solvers/bench_wbc.py` on a short stand: the recorded calls replay to the loop's torques bit for bit, and a
    call's time splits into the solve, the kinematics and the assembly (each > 0)."""
    pytest.importorskip("pybullet")
    import json

    from acmpc_solvers.bench_wbc import main as bench_wbc

    out = tmp_path / "wbc.json"
    assert bench_wbc(["--config", str(ROOT / "configs" / "pybullet" / "stand.toml"), "--set", "duration_s=0.3",
                      "--calls", "40", "--passes", "2", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["partial"] is False and data["passes"] == 2
    row = data["rows"][0]
    assert row["calls"] == 40 and not row["fell"]
    assert row["replay_max_dtau_Nm"] == 0.0
    assert row["solve_us"] > 0 and row["kinematics_us"] > 0 and row["assembly_us"] > 0
    assert row["total_us"] == pytest.approx(row["solve_us"] + row["kinematics_us"] + row["assembly_us"])


@pytest.mark.parametrize("flags,needle", [
    (["--eps", "-1"], "--eps"), (["--horizons", "10,x"], "--horizons"), (["--horizons", "0"], "--horizons"),
    (["--limit", "0"], "--limit"), (["--time-limit", "-1"], "--time-limit"), (["--nlp-stride", "0"], "--nlp-stride"),
    (["--run-timeout", "0"], "--run-timeout"), (["--out", "A_FILE"], "--out"),
])
def test_bad_bench_flags_name_the_flag(flags, needle, tmp_path, capsys):
    (tmp_path / "A_FILE").write_text("")
    flags = [str(tmp_path / f) if f == "A_FILE" else f for f in flags]
    assert bench.main(["--out", str(tmp_path), "--sources", "external", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"acmpc bench: error: {needle}:"), err
    assert not (tmp_path / "summary.json").exists()  # nothing ran


def test_a_stopped_bench_keeps_the_sources_it_finished(tmp_path, monkeypatch, capsys):
    """Ctrl-C or SIGTERM (both a KeyboardInterrupt) in the second source: the first is in summary.json."""
    import json

    monkeypatch.setattr(bench, "run_external", lambda args, backends, log: ({"aggregate": [], "rows": 1}, [{"a": 1}]))

    def stopped(args, backends, log):
        raise KeyboardInterrupt

    monkeypatch.setattr(bench, "run_closed_loop", stopped)
    assert bench.main(["--out", str(tmp_path), "--sources", "external,closed-loop", "--solvers", "piqp"]) == 130
    assert "stopped in [closed-loop]; the finished sources (external)" in capsys.readouterr().err
    store = json.loads((tmp_path / "summary.json").read_text())
    assert list(store["sources"]) == ["external"]


def test_a_stopped_tick_bench_writes_the_rows_it_has(tmp_path, monkeypatch):
    import json

    from acmpc.exceptions import Terminated
    from acmpc_solvers import bench_tick

    def one_then_stop(configs, names, overrides, rows):
        rows.append(dict(config="c", solver="piqp", tick_median_ms=1.0, qp_failures=0, fell=False))
        raise Terminated

    monkeypatch.setattr(bench_tick, "_run_rows", one_then_stop)
    out = tmp_path / "tick.json"
    assert bench_tick.main(["--solvers", "piqp", "--out", str(out)]) == 143
    data = json.loads(out.read_text())
    assert data["partial"] is True and [r["solver"] for r in data["rows"]] == ["piqp"]


def test_bench_wbc_replays_the_same_calls_with_each_solver(tmp_path) -> None:
    """``--solvers quadprog,daqp``: one row per solver on the same recorded calls; the recording solver's replay
    is exact, the other's torques agree to the solvers' tolerance; a bad name is refused before any run."""
    pytest.importorskip("pybullet")
    import json

    from acmpc_solvers.bench_wbc import main as bench_wbc

    out = tmp_path / "wbc.json"
    assert bench_wbc(["--config", str(ROOT / "configs" / "pybullet" / "stand.toml"), "--set", "duration_s=0.3",
                      "--set", "wbc.solver=quadprog", "--calls", "30", "--passes", "2", "--solvers", "quadprog,daqp",
                      "--out", str(out)]) == 0
    rows = {r["solver"]: r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {"quadprog", "daqp"} and all(r["recorded_with"] == "quadprog" for r in rows.values())
    assert rows["quadprog"]["replay_max_dtau_Nm"] == 0.0
    assert rows["daqp"]["replay_max_dtau_Nm"] < 1e-5
    with pytest.raises(SystemExit):
        bench_wbc(["--solvers", "foo", "--out", str(out)])
