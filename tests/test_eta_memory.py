"""`mpc.eta_memory`: tangent planes of the eta ball kept from past ticks (`Linearization.eta_planes`).

The linearised contraction ||eta(1)|| <= r bounds eta(1) by one plane, tangent along the shifted plan's eta(1).  The
QP's own eta(1) can turn across that plane and end outside the ball (measured on the centroidal payload walk: up
to 0.30 kg m^2/s outside).  Every tangent plane of the ball bounds it, so the planes along the last ticks'
planned eta(1) tighten the outer approximation without cutting into the ball.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import qpsolvers

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from acmpc.centroidal_sim import build_setup, run_centroidal  # noqa: E402
from acmpc.config import load_scenario  # noqa: E402
from acmpc.exceptions import ConfigError  # noqa: E402
from acmpc.mpc import Linearization, MpcSettings  # noqa: E402
from acmpc.qp import QPSettings, make_backend  # noqa: E402
from nlp_gaps import one_qp_gaps  # noqa: E402


def _setup(memory: int, duration: float, *extra: str):
    sc = load_scenario(str(ROOT / "configs" / "walk_payload.toml"),
                       ["output.plots=false", "output.progress=false", f"duration_s={duration}", "solver.name=piqp",
                        f"mpc.eta_memory={memory}", "mpc.force_linearization=shifted", *extra])
    return build_setup(sc)


@pytest.mark.parametrize("bad", [-1, 33, 1.5, True, "6"])
def test_the_count_is_validated(bad) -> None:
    with pytest.raises(ConfigError, match="eta_memory") as info:
        MpcSettings(eta_memory=bad)
    assert "0..32" in str(info.value)


def _recorded_ticks(memory: int, duration: float):
    setup = _setup(memory, duration)
    seen = []
    setup.controller.recorder = lambda t, tick, lin, problem, x, status, ms: seen.append((t, tick, lin, x))
    summary = run_centroidal(setup)
    return setup, summary, seen


def test_every_plane_is_a_row_of_the_qp_and_holds_at_its_solution() -> None:
    """The first knot's eta rows are the tangent plane along the shifted plan's eta(1) (until M directions are
    remembered), then the remembered directions, newest last; each row is d' h_w(1) <= r + d' hw_ref(1) + slack,
    and the solved plan satisfies all of them."""
    M = 4
    setup, summary, seen = _recorded_ticks(M, 1.5)
    assert summary["qp_failures"] == 0
    qp, s = setup.controller.qp, setup.controller.settings
    L = qp.layout
    backend = make_backend("piqp", QPSettings(eps_abs=1e-8))
    rng = np.random.default_rng(5)
    checked = 0
    for t, tick, lin, _ in seen[30::5]:
        planes = rng.normal(size=(3, 3))
        planes /= np.linalg.norm(planes, axis=1, keepdims=True)
        lin = dataclasses.replace(lin, eta_planes=planes)  # 3 of the 4 remembered: the first row repeats d1
        red = qp.build(tick, lin)
        r = backend.solve(red.problem)
        assert r.ok
        z = red.expand(r.x)
        href = tick.eta_ref()
        r0 = max(float(np.linalg.norm(tick.x0[6:9] - href[0])), s.alpha_bar)
        d1 = lin.h_ang[1] - href[1]
        d1 = d1 / np.linalg.norm(d1)
        view = qp.unpack(z, tick.x0)
        eta1 = view.states[1, 6:9] - href[1]
        slack = float(view.slack_eta[0])
        for d in np.vstack([d1, d1, planes]):  # 1 + M rows: d1, d1 (not yet remembered), the 3 planes
            assert d @ eta1 <= r0 + slack + 1e-6
        G = red.problem.G.toarray()
        col = {int(c): k for k, c in enumerate(red.cols)}
        cols = [col[int(L.x(1, 6 + j))] for j in range(3)]
        rows = np.flatnonzero(np.abs(G[:, cols]).sum(1) > 0)[: 1 + M]
        np.testing.assert_allclose(G[np.ix_(rows, cols)], np.vstack([d1, d1, planes]), atol=1e-12)
        np.testing.assert_allclose(red.problem.h[rows], r0 + np.vstack([d1, d1, planes]) @ href[1], atol=1e-12)
        checked += 1
    assert checked >= 8


def test_the_controller_remembers_the_planned_directions() -> None:
    """After a tick the newest remembered direction is that tick's planned eta(1), unit length; at most M kept;
    the next tick's linearisation carries them."""
    M = 3
    setup, summary, seen = _recorded_ticks(M, 1.0)
    ctrl = setup.controller
    assert ctrl._eta_planes.shape == (M, 3)
    np.testing.assert_allclose(np.linalg.norm(ctrl._eta_planes, axis=1), 1.0, atol=1e-12)
    qp = ctrl.qp
    for (_, tick0, lin0, x0), (_, _, lin1, _) in zip(seen[10:20], seen[11:21]):
        eta1 = qp.unpack(qp.build(tick0, lin0).expand(x0), tick0.x0).states[1, 6:9] - tick0.eta_ref()[1]
        np.testing.assert_allclose(lin1.eta_planes[-1], eta1 / np.linalg.norm(eta1), atol=1e-9)
        assert len(lin1.eta_planes) == M
    assert len(Linearization(**{f.name: getattr(seen[0][2], f.name) for f in dataclasses.fields(Linearization)
                                if f.name != "eta_planes"}).eta_planes) == 0


def test_the_planes_keep_the_walks_plan_near_the_ball() -> None:
    """The centroidal payload walk, 10.8 s: without memory the plan's eta(1) ends up to 0.30 kg m^2/s outside the
    exact ball (68 ticks by more than 0.01); with 6 planes 0.035 (10 ticks) (measured 2026-12-25).  Tracking and
    the estimate do not change beyond a few per cent."""
    runs = {}
    for M in (0, 6):
        setup = _setup(M, 10.8)
        runs[M] = run_centroidal(setup)
        assert not runs[M]["fell"] and runs[M]["qp_failures"] == 0
    off, on = runs[0], runs[6]
    assert off["eta_violation_max"] > 0.2
    assert on["eta_violation_max"] <= 0.25 * off["eta_violation_max"], (off["eta_violation_max"], on["eta_violation_max"])
    assert on["eta_violation_ticks"] <= 0.6 * off["eta_violation_ticks"], (off["eta_violation_ticks"], on["eta_violation_ticks"])
    assert abs(on["com_err_rms_m"] - off["com_err_rms_m"]) <= 0.05 * off["com_err_rms_m"]
    assert on["theta_rel_err"] <= 2e-3


def _gaps(memory: int) -> np.ndarray:
    """The relative cost gap of one QP (made exactly feasible) to the NLP optimum on every 3rd tick of 1-5 s of
    the centroidal payload walk, with the interpolated forces."""
    return one_qp_gaps(_setup(memory, 5.0, "mpc.force_linearization=interpolated"), every=3)


@pytest.mark.slow
def test_remembered_planes_close_the_gap_to_the_nlp() -> None:
    """Every 3rd tick of 1-5 s of the centroidal payload walk (interpolated forces): one QP per tick lands within
    1 % of IPOPT's optimum on 78 % of them (67 ticks) with the single plane and on 88 % with 6 remembered planes,
    and the p90 gap goes from 13.7 % to 1.1 % (measured 2026-12-25).  The gap the planes remove is the plan's eta(1)
    outside the ball, which the exact problem prices as eta slack."""
    nr = pytest.importorskip("acmpc_solvers.nlp_reference")
    if not nr.casadi_available():
        pytest.skip("casadi not installed (pip install 'casadi>=3.6')")
    single, kept = _gaps(0), _gaps(6)
    assert len(single) == len(kept) >= 60
    assert np.all(single >= -1e-4) and np.all(kept >= -1e-4)  # a feasible plan costs no less than the optimum
    within_0, within_6 = float(np.mean(single <= 0.01)), float(np.mean(kept <= 0.01))
    assert within_6 >= within_0 + 0.08, (within_0, within_6)
    assert np.percentile(kept, 90) <= 0.3 * np.percentile(single, 90), (np.percentile(single, 90), np.percentile(kept, 90))


def test_the_nlp_comparison_names_a_bad_recording_argument(capsys) -> None:
    """`python -m solvers.nlp_reference --recorded` wants NAME=DIR=CONFIG and says so."""
    nr = pytest.importorskip("acmpc_solvers.nlp_reference")
    if not nr.casadi_available():
        pytest.skip("casadi not installed")
    with pytest.raises(SystemExit) as info:
        nr.main(["--recorded", "centroidal=out/qps"])
    assert info.value.code == 2
    assert "--recorded: expected NAME=DIR=CONFIG" in capsys.readouterr().err


def test_recorded_planes_survive_the_recording(tmp_path) -> None:
    """A recorded tick keeps its linearisation's planes, so the NLP comparison rebuilds the QP the loop solved."""
    from acmpc.record import QPRecorder

    nr = pytest.importorskip("acmpc_solvers.nlp_reference")
    setup = _setup(6, 0.5)
    setup.controller.recorder = QPRecorder(tmp_path)
    run_centroidal(setup)
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) >= 20
    tick, lin, _ = nr.load_tick(files[15])
    assert lin.eta_planes.shape == (6, 3)
    qp = nr.mpc_for_config(ROOT / "configs" / "walk_payload.toml", ["mpc.eta_memory=6"])
    stored = qpsolvers.Problem.load(str(files[15]))
    red = qp.build(tick, lin)
    np.testing.assert_allclose(red.problem.h, stored.h, rtol=0, atol=1e-9)
    G_stored = stored.G.toarray() if hasattr(stored.G, "toarray") else np.asarray(stored.G)
    np.testing.assert_allclose(red.problem.G.toarray(), G_stored, rtol=0, atol=1e-12)
    without = nr.mpc_for_config(ROOT / "configs" / "walk_payload.toml", ["mpc.eta_memory=0"]).build(tick, lin)
    assert without.problem.G.shape[0] == red.problem.G.shape[0] - 6  # the recording needs its override


@pytest.mark.slow
def test_the_exact_contraction_is_not_free_for_g1(tmp_path) -> None:
    """Why `eta_memory` is not the default, not even for the humanoids: G1 on Talos's walk config (its own config's
    tuning left out, 4 steps) walks with the single plane, whose plan leaves the exact eta ball by up to 1.5 kg m^2/s;
    with 6 planes the plan stays within 0.01 of it, no slack used, and G1 falls at 4.3 s (measured 2026-12-25)."""
    pytest.importorskip("pybullet")
    from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

    runs = {}
    for M in (0, 6):
        sc = load_scenario(str(ROOT / "configs" / "pybullet" / "walk.toml"),
                           ["robot.name=g1", "walk.n_steps=4", "walk.final_stand_s=1.0", "output.plots=false",
                            f"mpc.eta_memory={M}"])
        runs[M] = run_pybullet(build_pybullet(sc), tmp_path / str(M), video=False)
    assert not runs[0]["fell"] and runs[0]["eta_violation_max"] > 0.5, runs[0]
    assert runs[6]["fell"] and runs[6]["eta_violation_max"] < 0.05 and runs[6]["eta_slack_ticks"] == 0, runs[6]
