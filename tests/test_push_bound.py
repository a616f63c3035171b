"""The stance-sole push bound (`acmpc.push_bound`) against a numerically integrated pendulum."""

from __future__ import annotations

import math

import numpy as np
import pytest

from acmpc.push_bound import ankle_push_limit, capture_after_push

G = 9.81


def _simulate(force: float, m: float, z: float, c0: float, v0: float, edge: float, T: float, h: float,
              dt: float = 1e-5) -> float:
    """Capture point at the push's end: point mass at height z, centre of pressure at ``edge``, the ground's
    horizontal force chosen so that the moments about the CoM (ground and push at h above it) cancel."""
    c, v = c0, v0
    for _ in range(int(round(T / dt))):
        f_ground = m * G * (c - edge) / z + h * force / z  # zero moment about the CoM
        # the moments about the CoM of the ground force (at (edge, -z) from the CoM) and the push (at (0, h))
        tau = (edge - c) * m * G + z * f_ground - h * force
        assert abs(tau) < 1e-9 * m * G
        a = (f_ground + force) / m
        c, v = c + dt * v + 0.5 * dt * dt * a, v + dt * a
    return c + v / math.sqrt(G / z)


@pytest.mark.parametrize("h", [0.0, 0.38])
def test_limit_is_where_the_integrated_capture_point_reaches_the_edge(h: float) -> None:
    m, z, T, edge = 100.3, 0.874, 0.2, 0.065
    c0, v0 = 0.04, -0.164  # moving away from the edge: xi0 = c0 + v0 / omega
    xi0 = c0 + v0 / math.sqrt(G / z)
    f_max = ankle_push_limit(m, z, edge - xi0, T, h)
    assert _simulate(0.99 * f_max, m, z, c0, v0, edge, T, h) < edge
    assert _simulate(1.01 * f_max, m, z, c0, v0, edge, T, h) > edge
    assert capture_after_push(f_max, m, z, xi0, edge, T, h) == pytest.approx(edge, abs=1e-12)
    for f in (0.5 * f_max, f_max, 1.5 * f_max):
        assert capture_after_push(f, m, z, xi0, edge, T, h) == pytest.approx(_simulate(f, m, z, c0, v0, edge, T, h), abs=2e-5)


def test_a_push_above_the_com_costs_the_factor_one_plus_h_over_z() -> None:
    free = ankle_push_limit(100.0, 0.9, 0.08, 0.2, 0.0)
    upright = ankle_push_limit(100.0, 0.9, 0.08, 0.2, 0.45)
    assert free / upright == pytest.approx(1.5)
    # more margin, a lower CoM, a shorter push: a larger limit
    assert ankle_push_limit(100.0, 0.9, 0.10, 0.2) > free
    assert ankle_push_limit(100.0, 0.8, 0.08, 0.2) > free
    assert ankle_push_limit(100.0, 0.9, 0.08, 0.1) > free
    assert ankle_push_limit(100.0, 0.9, 0.0, 0.2) == 0.0
    assert ankle_push_limit(100.0, 0.9, -0.01, 0.2) == 0.0


def test_talos_right_push_at_five_seconds() -> None:
    """The figures of sims/CAMPAIGN.md: Talos and a 10 kg box (100.3 kg), CoM 0.874 m high, the capture point
    2.2 cm inside the right sole's centre when the push starts, a 6.5 cm half-wide sole, the push 0.38 m
    above the CoM for 0.2 s: about 140 N with the body upright, 200 N with the body free to roll."""
    assert ankle_push_limit(100.3, 0.874, 0.087, 0.2, 0.38) == pytest.approx(139.5, abs=1.0)
    assert ankle_push_limit(100.3, 0.874, 0.087, 0.2, 0.0) == pytest.approx(200.2, abs=1.0)


@pytest.mark.parametrize("field, args", [
    ("mass", (0.0, 0.9, 0.05, 0.2)),
    ("com_height", (90.0, -0.9, 0.05, 0.2)),
    ("duration", (90.0, 0.9, 0.05, float("nan"))),
    ("margin", (90.0, 0.9, float("inf"), 0.2)),
    ("push_height", (90.0, 0.9, 0.05, 0.2, -1.0)),
])
def test_bad_input_names_the_field(field: str, args: tuple) -> None:
    with pytest.raises(ValueError, match=field):
        ankle_push_limit(*args)


def test_values_are_plain_floats() -> None:
    assert isinstance(ankle_push_limit(np.float64(90.0), 0.9, 0.05, 0.2), float)


def test_the_script_reads_the_push_start_from_a_log(tmp_path) -> None:
    """`sims/push_bound.py` on a synthetic log: the right foot's sole centre at y = -0.09, the CoM moving
    right at 0.1 m/s; a push to the right at t = 1 s."""
    import json

    from acmpc.config import load_scenario
    from acmpc_sims.push_bound import bound_of_run

    t = np.arange(0.0, 2.0, 0.02)
    z = 0.87
    com = np.column_stack([np.zeros_like(t), -0.1 * t, np.full_like(t, z)])
    feet = np.tile(np.array([[0.0, 0.09], [0.0, -0.09]]), (t.size, 1, 1))
    np.savez(tmp_path / "log.npz", t=t, com=com, foot_xy=feet, foot_z=np.zeros((t.size, 2)), base_rpy=np.zeros((t.size, 3)))
    (tmp_path / "summary.json").write_text(json.dumps(dict(mass_kg=90.0, payload_mass_kg=10.0, payload_kind="box", fell=False)))
    sc = load_scenario("configs/pybullet/walk_push.toml", ["push.force=[0,-120,0]", "push.start_s=1.0", "push.duration_s=0.2"])
    r = bound_of_run(tmp_path, sc, h=0.2, half=(0.1, 0.065))
    xi0 = -0.1 * 1.0 - 0.1 / math.sqrt(G / z)  # along y; the push is along -y
    margin = (0.09 + 0.065) - (-xi0)
    assert r["t_s"] == pytest.approx(1.0)
    assert r["margin_m"] == pytest.approx(margin, abs=1e-9)
    assert r["mass_kg"] == 100.0
    assert r["limit_upright_N"] == pytest.approx(ankle_push_limit(100.0, z, margin, 0.2, 0.2))
    assert r["limit_free_N"] == pytest.approx(ankle_push_limit(100.0, z, margin, 0.2, 0.0))
