"""The adaptive law's algebra (docs/method.md section 2) against the exact model."""

from __future__ import annotations

import numpy as np
import pytest

from acmpc.adaptation import AdaptiveGains, DeficitFilter, ThetaEstimator, default_beta, lyapunov_rate, tracking_errors, tracking_force
from acmpc.exceptions import ConfigError
from acmpc.model import ContactForces, centroidal_rate

MASS = 90.27


def _derivatives(seed: int):
    rng = np.random.default_rng(seed)
    gains = AdaptiveGains(k1=tuple(rng.uniform(1, 6, 3)), k2=tuple(rng.uniform(1, 6, 3)))
    k1, k2, beta = gains.k1_vec, gains.k2_vec, gains.beta_vec
    x = np.concatenate([rng.normal(size=3), rng.normal(size=3) * 10, rng.normal(size=3)])
    c_d, v_d, a_d = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    theta, theta_hat, u_s = rng.normal(size=3) * 50, rng.normal(size=3) * 50, rng.normal(size=3) * 20
    z1, z2 = tracking_errors(x[0:3], x[3:6], MASS, c_d, v_d, k1)
    u_t = tracking_force(z1, z2, a_d, theta_hat, MASS, k1, k2)
    # the net contact force u_t + u_s applied at one point, theta at another
    contacts = ContactForces(points=np.zeros((1, 3)), forces=(u_t + u_s)[None, :], active=np.ones(1, bool))
    dx = centroidal_rate(x, MASS, contacts)
    dx[3:6] += theta
    z1_dot = dx[0:3] - v_d  # reference acceleration a_d is constant over the instant
    z2_dot = k1 * z1_dot + dx[3:6] / MASS - a_d
    return gains, z1, z2, z1_dot, z2_dot, theta, theta_hat, u_s


@pytest.mark.parametrize("seed", range(5))
def test_error_dynamics(seed: int) -> None:
    gains, z1, z2, z1_dot, z2_dot, theta, theta_hat, u_s = _derivatives(seed)
    np.testing.assert_allclose(z1_dot, -gains.k1_vec * z1 + z2, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(z2_dot, -gains.k2_vec * z2 + (theta - theta_hat + u_s) / MASS, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("seed", range(5))
def test_lyapunov_rate_is_the_derivative_of_V(seed: int) -> None:
    gains, z1, z2, z1_dot, z2_dot, theta, theta_hat, u_s = _derivatives(seed)
    beta, gamma = gains.beta_vec, gains.gamma_vec(MASS)
    theta_hat_dot = gamma * z2
    theta_tilde = theta - theta_hat
    # V = |z1|^2/2 + beta |z2|^2/2 + beta/(2m) theta_tilde' Gamma^-1 theta_tilde
    v_dot = z1 @ z1_dot + np.sum(beta * z2 * z2_dot) - np.sum(beta * theta_tilde * theta_hat_dot / gamma) / MASS
    got = lyapunov_rate(z1, z2, u_s, MASS, gains.k1_vec, gains.k2_vec, beta)
    assert got == pytest.approx(v_dot, rel=1e-10, abs=1e-9)


def test_v_dot_negative_definite_with_default_beta() -> None:
    rng = np.random.default_rng(0)
    for k1, k2 in [(0.1, 0.5), (4.0, 4.0), (1.0, 10.0)]:
        g = AdaptiveGains(k1=(k1,) * 3, k2=(k2,) * 3)
        for _ in range(200):
            z1, z2 = rng.normal(size=3), rng.normal(size=3)
            assert lyapunov_rate(z1, z2, np.zeros(3), MASS, g.k1_vec, g.k2_vec, g.beta_vec) < 0


def test_published_gains_with_beta_one_are_rejected() -> None:
    """k1 = 0.1, k2 = 0.5 (ergoCub) with the seed's beta = 1: 4 beta k1 k2 = 0.2 <= 1."""
    with pytest.raises(ConfigError, match="beta"):
        AdaptiveGains(k1=(0.1,) * 3, k2=(0.5,) * 3, beta=(1.0,) * 3)
    np.testing.assert_allclose(default_beta(np.array([0.1]), np.array([0.5])), [10.0])


@pytest.mark.parametrize("field,value", [("k1", (0.0, 1.0, 1.0)), ("k2", (-1.0, 1.0, 1.0)), ("gamma_over_mass", (1.0, 0.0, 1.0))])
def test_non_positive_gains_rejected(field: str, value) -> None:
    with pytest.raises(ConfigError, match=field):
        AdaptiveGains(**{field: value})


def test_estimator_converges_and_stays_in_its_box() -> None:
    gains = AdaptiveGains(theta_min=(-10.0, -10.0, -100.0), theta_max=(10.0, 10.0, 0.0))
    est = ThetaEstimator.from_gains(gains, MASS)
    for _ in range(1000):
        est.update(np.array([1.0, -1.0, -1.0]), 0.02)
    np.testing.assert_allclose(est.theta_hat, [10.0, -10.0, -100.0])
    off = ThetaEstimator.from_gains(AdaptiveGains(enabled=False), MASS)
    off.update(np.ones(3), 1.0)
    np.testing.assert_array_equal(off.theta_hat, np.zeros(3))


def test_deficit_filter_is_the_exact_response_of_z2() -> None:
    """z2_dF_dot = -k2 z2_dF + dF/m: the step update equals a fine RK4 integration for dF held."""
    k2 = np.array([4.0, 2.0, 6.0])
    f = DeficitFilter(k2, MASS, np.array([0.01, -0.02, 0.0]))
    dF = np.array([50.0, -20.0, 80.0])
    z = f.state.copy()
    h = 1e-4
    for _ in range(200):  # 0.02 s
        rate = lambda y: -k2 * y + dF / MASS  # noqa: E731
        a1 = rate(z)
        a2 = rate(z + 0.5 * h * a1)
        a3 = rate(z + 0.5 * h * a2)
        a4 = rate(z + h * a3)
        z = z + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
    np.testing.assert_allclose(f.update(dF, 0.02), z, rtol=1e-10, atol=1e-14)


def test_a_force_deficit_does_not_wind_the_estimate_up() -> None:
    """No payload (theta = 0), the realised force falls short of the commanded one for 0.5 s (saturation):
    the plain law integrates the resulting z2 into theta_hat; on z2 - z2_dF it stays at zero."""
    gains = AdaptiveGains()
    k2 = gains.k2_vec
    dt = 0.02
    plain = ThetaEstimator.from_gains(gains, MASS)
    comp = ThetaEstimator.from_gains(gains, MASS)
    filt = DeficitFilter(k2, MASS)
    z2_plain = np.zeros(3)
    z2_comp = np.zeros(3)
    worst_plain = 0.0
    for i in range(150):
        dF = np.array([-60.0, 30.0, 0.0]) if 10 <= i < 35 else np.zeros(3)
        # z2_dot = -k2 z2 + (theta - theta_hat + dF)/m, exact step for the held inputs
        a = np.exp(-k2 * dt)
        z2_plain = a * z2_plain + (1 - a) / k2 * (-plain.theta_hat + dF) / MASS
        z2_comp = a * z2_comp + (1 - a) / k2 * (-comp.theta_hat + dF) / MASS
        plain.update(z2_plain, dt)
        comp.update(z2_comp - filt.update(dF, dt), dt)
        worst_plain = max(worst_plain, float(np.abs(plain.theta_hat).max()))
    assert worst_plain > 20.0  # the plain law took the deficit for a disturbance
    np.testing.assert_allclose(comp.theta_hat, 0.0, atol=1e-9)


def test_normalised_gradient() -> None:
    """z2_scale = 0: theta_hat_dot = Gamma z2 exactly; z2_scale = s: Gamma z2 / (1 + (z2/s)^2), half the
    seed's rate at z2 = s and less for larger transients (a push), the seed's law for small z2."""
    m, dt = 90.0, 0.02
    plain = ThetaEstimator.from_gains(AdaptiveGains(), m)
    norm = ThetaEstimator.from_gains(AdaptiveGains(z2_scale=(0.1, 0.1, 0.2)), m)
    gamma = AdaptiveGains().gamma_vec(m)
    z = np.array([0.1, -0.5, 1e-3])
    np.testing.assert_allclose(plain.update(z, dt), dt * gamma * z)
    got = norm.update(z, dt)
    np.testing.assert_allclose(got[0], dt * gamma[0] * 0.05)  # z2 = s: half
    np.testing.assert_allclose(got[1], dt * gamma[1] * -0.5 / 26.0)  # 5 s: 1/26 of the seed's
    np.testing.assert_allclose(got[2], dt * gamma[2] * 1e-3, rtol=1e-4)  # small: the seed's
    with pytest.raises(ConfigError, match="z2_scale"):
        AdaptiveGains(z2_scale=(0.1, -0.1, 0.0))
