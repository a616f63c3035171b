"""Recorded QPs load without pickles and reproduce the solution the run used."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from acmpc.centroidal_sim import build_setup, run_centroidal
from acmpc.config import load_scenario
from acmpc.qp import QPSettings, make_backend
from acmpc.record import QPRecorder, load_problem

ROOT = Path(__file__).resolve().parents[1]


def test_recorded_ticks_reload_and_resolve(tmp_path: Path) -> None:
    setup = build_setup(load_scenario(ROOT / "configs" / "walk_payload.toml", ["duration_s=0.2", "output.plots=false"]))
    setup.controller.recorder = QPRecorder(tmp_path)
    run_centroidal(setup)
    files = sorted(tmp_path.glob("tick_*.npz"))
    assert len(files) == 10
    data = np.load(files[3], allow_pickle=False)  # no object arrays anywhere
    for key in data.files:
        assert data[key].dtype != object, key
    for key in ("P", "q", "G", "h", "A", "b", "lb", "ub", "x_run", "tick_x0", "lin_com"):
        assert key in data.files, key
    problem = load_problem(files[3])
    ref = make_backend("clarabel", QPSettings(eps_abs=1e-9)).solve(problem)
    assert ref.status.value == "solved"
    scale = max(1.0, np.abs(ref.x).max())
    assert np.max(np.abs(ref.x - data["x_run"])) <= 1e-3 * scale


def test_tick_arrays_round_trip_with_optional_fields() -> None:
    """`tick_arrays` / `tick_from_arrays`: None fields are left out (their defaults), the contacts and the
    joint-torque rows come back as their dataclasses, every array as written."""
    from dataclasses import fields

    from acmpc.mpc import HorizonContacts, LimbTorque, TickInput
    from acmpc.record import tick_arrays, tick_from_arrays

    rng = np.random.default_rng(2)
    N, P = 4, 8
    con = HorizonContacts(active=rng.random((N, P)) < 0.5, points=rng.normal(size=(N, P, 3)), yaw=rng.normal(size=(N, P)),
                          slot=np.full((N, P), -1), slot_yaw=np.zeros(2), slot_used=np.zeros(2, bool), slot_footstep=np.full(2, -1))
    base = dict(x0=rng.normal(size=9), com_ref=rng.normal(size=(N + 1, 3)), vel_ref=rng.normal(size=(N + 1, 3)),
                acc_ref=rng.normal(size=(N + 1, 3)), theta_hat=rng.normal(size=3), payload_arm=rng.normal(size=(N, 3)),
                contacts=con, f_prev=rng.normal(size=(P, 3)))
    limb = LimbTorque(jac=rng.normal(size=(2, 6, 4, 3)), lo=-np.ones((2, 6)), hi=np.ones((2, 6)), valid=np.array([True, False]))
    for tick in (TickInput(**base), TickInput(**base, force_cap=np.full(P, 300.0), limb_torque=limb, moment_hat=np.ones(3))):
        arrays = tick_arrays(tick)
        assert all(a.dtype != object for a in arrays.values())
        back = tick_from_arrays(arrays)
        for f in fields(tick):
            want, got = getattr(tick, f.name), getattr(back, f.name)
            if want is None:
                assert got is None, f.name
            elif f.name in ("contacts", "limb_torque"):
                for g in fields(want):
                    np.testing.assert_array_equal(getattr(got, g.name), getattr(want, g.name), err_msg=f"{f.name}.{g.name}")
            else:
                np.testing.assert_array_equal(got, want, err_msg=f.name)
