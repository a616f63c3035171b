"""The plant's RK4 step (`acmpc.model.rk4_step`) against RK4 written on `centroidal_rate`."""

from __future__ import annotations

import numpy as np
import pytest

from acmpc.model import ContactForces, Disturbance, centroidal_rate, rk4_step


def _rk4_reference(x, dt, mass, contacts, disturbance, offset):
    def rate(xs):
        d = disturbance
        if d is not None and offset is not None:
            d = Disturbance(d.force, xs[0:3] + offset)
        return centroidal_rate(xs, mass, contacts, d)

    k1 = rate(x)
    k2 = rate(x + 0.5 * dt * k1)
    k3 = rate(x + 0.5 * dt * k2)
    k4 = rate(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("moving", [True, False, None])
def test_rk4_step_matches_the_rate_function(seed: int, moving: bool | None):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 10))
    x = np.concatenate([rng.normal(0, 1, 3) + [0, 0, 0.9], rng.normal(0, 5, 3), rng.normal(0, 2, 3)])
    contacts = ContactForces(points=rng.normal(0, 0.5, (n, 3)), forces=rng.normal(0, 200, (n, 3)), active=rng.random(n) < 0.7)
    dist = None if moving is None else Disturbance(rng.normal(0, 100, 3), rng.normal(0, 0.5, 3))
    offset = rng.normal(0, 0.3, 3) if moving else None
    dt = float(rng.uniform(1e-4, 0.02))
    got = rk4_step(x, dt, 90.0, contacts, dist, disturbance_offset=offset)
    want = _rk4_reference(x, dt, 90.0, contacts, dist, offset)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-11)
    # a step that moves: the test is not trivially satisfied by returning x
    assert np.max(np.abs(got - x)) > 1e-6


def test_cross_matches_numpy():
    rng = np.random.default_rng(0)
    from acmpc.model import cross

    a, b = rng.normal(size=(4, 5, 3)), rng.normal(size=(5, 3))
    np.testing.assert_array_equal(cross(a, b), np.cross(a, b))
    np.testing.assert_array_equal(cross(a[0, 0], b[1]), np.cross(a[0, 0], b[1]))


@pytest.mark.parametrize("moving", [True, False, None])
def test_held_contacts_give_the_same_step(moving: bool | None):
    """`rk4_step_held` with `contact_moments` computed once (the centroidal plant holds the contacts between MPC
    ticks) is `rk4_step` to the last bit, step after step."""
    from acmpc.model import contact_moments, rk4_step_held

    rng = np.random.default_rng(7)
    contacts = ContactForces(points=rng.normal(0, 0.5, (8, 3)), forces=rng.normal(0, 200, (8, 3)), active=rng.random(8) < 0.6)
    moments = contact_moments(contacts)
    x_a = x_b = np.concatenate([[0.0, 0.0, 0.9], rng.normal(0, 5, 3), rng.normal(0, 2, 3)])
    for k in range(20):
        dist = None if moving is None else Disturbance(rng.normal(0, 100, 3), rng.normal(0, 0.5, 3))
        offset = rng.normal(0, 0.3, 3) if moving else None
        x_a = rk4_step(x_a, 1e-3, 90.0, contacts, dist, disturbance_offset=offset)
        x_b = rk4_step_held(x_b, 1e-3, 90.0, moments, dist, disturbance_offset=offset)
        assert np.array_equal(x_a, x_b)


def test_rate_terms_held_over_steps_give_the_same_steps():
    """The centroidal plant computes `held_rate_terms` once while the forces, the payload and its offset are
    held, while the CoM (and with it the payload's point) moves: `rk4_affine` on them is `rk4_step` to the last bit."""
    from acmpc.model import contact_moments, held_rate_terms, rk4_affine

    rng = np.random.default_rng(11)
    contacts = ContactForces(points=rng.normal(0, 0.5, (8, 3)), forces=rng.normal(0, 200, (8, 3)), active=rng.random(8) < 0.6)
    theta, offset = rng.normal(0, 100, 3), rng.normal(0, 0.3, 3)
    x_a = x_b = np.concatenate([[0.0, 0.0, 0.9], rng.normal(0, 5, 3), rng.normal(0, 2, 3)])
    terms = held_rate_terms(90.0, contact_moments(contacts), Disturbance(theta, x_b[0:3] + offset), disturbance_offset=offset)
    for _ in range(30):
        x_a = rk4_step(x_a, 1e-3, 90.0, contacts, Disturbance(theta, x_a[0:3] + offset), disturbance_offset=offset)
        x_b = rk4_affine(x_b, 1e-3, terms)
        assert np.array_equal(x_a, x_b)
