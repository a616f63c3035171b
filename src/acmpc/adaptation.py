"""Adaptive tracking law (docs/method.md section 2), for any mass.

Per axis (diagonal gains), with the CoM reference ``c_d`` and its derivatives::

    z1 = c - c_d                                     [m]
    z2 = k1 z1 + h_l/m - c_d_dot                     [m/s]
    u_t = m ( -(k1 + k2) z2 + k1^2 z1 - g + c_d_ddot ) - theta_hat       [N]
        = -m k1 k2 z1 - (k1 + k2)(h_l - m c_d_dot) + m (c_d_ddot - g) - theta_hat
    theta_hat_dot = Gamma_theta z2                   (projected onto a box)

With the net contact force ``F = u_t + u_s`` the error dynamics are
``z1_dot = -k1 z1 + z2``, ``z2_dot = -k2 z2 + (theta_tilde + u_s)/m`` and the
Lyapunov function ``V = |z1|^2/2 + beta |z2|^2/2 + beta/(2m) theta_tilde'
Gamma^-1 theta_tilde`` has

    V_dot = -z1'k1 z1 + z1'z2 - beta z2'k2 z2 + beta z2'u_s/m,

whose first three terms are negative definite iff ``4 beta k1 k2 > 1`` on
every axis.  All vectors are in the world frame.

Actuation deficit (anti wind-up).  When the net contact force actually
commanded to the robot differs from the MPC's by a known ``dF`` (the
whole-body layer could not realise it: torque or joint limits), the tracking
error contains the response to ``dF``, ``z2_dF`` with ``z2_dF_dot = -k2 z2_dF
+ dF/m``, which is not an estimation error.  `DeficitFilter` integrates it and
the estimator adapts on ``z2 - z2_dF``: with ``dF = 0`` (forces realised) this
is exactly the law above; a transient saturation does not wind theta_hat up,
and a steady load that saturates a joint is still estimated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .exceptions import ConfigError
from .model import GRAVITY
from .validation import vector


def _vec3(value, name: str) -> np.ndarray:
    return vector(value, 3, name)


@dataclass(frozen=True)
class AdaptiveGains:
    """Gains of the adaptive law, per world axis (x, y, z).

    k1, k2 [1/s]; gamma_over_mass [1/s^2] (Gamma_theta = m * gamma_over_mass,
    in [kg/s^2]); beta [s^2], the Lyapunov weight on z2 (None: 1/(2 k1 k2),
    twice the smallest safe value); theta_min/theta_max [N], the box onto which
    theta_hat is projected.
    """

    k1: tuple[float, float, float] = (4.0, 4.0, 4.0)
    k2: tuple[float, float, float] = (4.0, 4.0, 4.0)
    gamma_over_mass: tuple[float, float, float] = (8.0, 8.0, 64.0)  # horizontal slow (pushes, a swinging load), vertical fast (the weight)
    beta: tuple[float, float, float] | None = None
    theta_min: tuple[float, float, float] = (-300.0, -300.0, -600.0)
    theta_max: tuple[float, float, float] = (300.0, 300.0, 300.0)
    # [m/s] per axis: normalised gradient, theta_hat_dot = Gamma z2 / (1 + (z2 / z2_scale)^2); a push's large
    # transient z2 adapts at most Gamma z2_scale / 2 (0: off, the seed's law theta_hat_dot = Gamma z2)
    z2_scale: tuple[float, float, float] = (0.0, 0.0, 0.0)
    enabled: bool = True

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "gamma_over_mass"):
            v = _vec3(getattr(self, name), name)
            if np.any(v <= 0):
                raise ConfigError(name, f"must be > 0 on every axis, got {v.tolist()}")
        if np.any(_vec3(self.z2_scale, "z2_scale") < 0):
            raise ConfigError("z2_scale", f"must be >= 0 [m/s] on every axis (0: off), got {list(self.z2_scale)}")
        k1, k2 = self.k1_vec, self.k2_vec
        beta = self.beta_vec
        if np.any(beta <= 0):
            raise ConfigError("beta", f"must be > 0 on every axis, got {beta.tolist()}")
        if np.any(4.0 * beta * k1 * k2 <= 1.0):
            raise ConfigError(
                "beta",
                f"4 beta k1 k2 must be > 1 on every axis (Lyapunov decrease), got "
                f"{(4.0 * beta * k1 * k2).tolist()}; raise beta or the gains, or leave beta unset",
            )
        lo, hi = _vec3(self.theta_min, "theta_min"), _vec3(self.theta_max, "theta_max")
        if np.any(lo > hi):
            raise ConfigError("theta_min", f"must be <= theta_max per axis, got {lo.tolist()} > {hi.tolist()}")
        if np.any(lo > 0) or np.any(hi < 0):
            raise ConfigError("theta_min", f"the box theta_min <= theta_hat <= theta_max [N] must hold 0 on every axis (the "
                                           f"estimate starts at 0, and no load must stay a value it can take), got {lo.tolist()}, {hi.tolist()}")

    @property
    def k1_vec(self) -> np.ndarray:
        return _vec3(self.k1, "k1")

    @property
    def k2_vec(self) -> np.ndarray:
        return _vec3(self.k2, "k2")

    @property
    def beta_vec(self) -> np.ndarray:
        if self.beta is None:
            return default_beta(self.k1_vec, self.k2_vec)
        return _vec3(self.beta, "beta")

    def gamma_vec(self, mass: float) -> np.ndarray:
        """Gamma_theta [kg/s^2] per axis for a robot of mass ``mass`` [kg]."""
        return mass * _vec3(self.gamma_over_mass, "gamma_over_mass")


def default_beta(k1: np.ndarray, k2: np.ndarray) -> np.ndarray:
    """beta = 1/(2 k1 k2): twice the smallest weight with 4 beta k1 k2 > 1."""
    return 1.0 / (2.0 * np.asarray(k1) * np.asarray(k2))


def tracking_errors(
    com: np.ndarray, h_lin: np.ndarray, mass: float, com_ref: np.ndarray, vel_ref: np.ndarray, k1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(z1 [m], z2 [m/s]) of the coordinate change (seed eq. 5)."""
    z1 = com - com_ref
    z2 = k1 * z1 + h_lin / mass - vel_ref
    return z1, z2


def tracking_force(
    z1: np.ndarray,
    z2: np.ndarray,
    acc_ref: np.ndarray,
    theta_hat: np.ndarray,
    mass: float,
    k1: np.ndarray,
    k2: np.ndarray,
) -> np.ndarray:
    """u_t [N], the net contact force of the adaptive law (seed eq. 6, any mass)."""
    return mass * (-(k1 + k2) * z2 + k1 * k1 * z1 - GRAVITY + acc_ref) - theta_hat


def lyapunov_rate(
    z1: np.ndarray, z2: np.ndarray, u_s: np.ndarray, mass: float, k1: np.ndarray, k2: np.ndarray, beta: np.ndarray
) -> float:
    """V_dot of the (z, theta_tilde) subsystem given the MPC's correction u_s [N]."""
    return float(-np.sum(k1 * z1 * z1) + np.sum(z1 * z2) - np.sum(beta * k2 * z2 * z2) + np.sum(beta * z2 * u_s) / mass)


@dataclass
class DeficitFilter:
    """z2_dF [m/s] (world): the part of z2 caused by a known net-force deficit dF [N].

    ``z2_dF_dot = -k2 z2_dF + dF/m``, integrated exactly for dF held over each step.
    """

    k2: np.ndarray
    mass: float
    state: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def update(self, deficit: np.ndarray, dt: float) -> np.ndarray:
        """Advance by ``dt`` [s] with the deficit ``deficit`` [N] (world) held; returns the state."""
        a = np.exp(-self.k2 * dt)
        self.state = a * self.state + (1.0 - a) / self.k2 * np.asarray(deficit, float) / self.mass
        return self.state


@dataclass
class ThetaEstimator:
    """theta_hat [N] (world), integrated with theta_hat_dot = Gamma z2 and projected on a box."""

    gamma: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    theta_hat: np.ndarray = field(default_factory=lambda: np.zeros(3))
    enabled: bool = True
    z2_scale: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [m/s] normalisation per axis (0: off)

    @classmethod
    def from_gains(cls, gains: AdaptiveGains, mass: float, theta0: np.ndarray | None = None) -> "ThetaEstimator":
        th = np.zeros(3) if theta0 is None else np.asarray(theta0, float).copy()
        return cls(
            gamma=gains.gamma_vec(mass),
            lower=_vec3(gains.theta_min, "theta_min"),
            upper=_vec3(gains.theta_max, "theta_max"),
            z2_scale=_vec3(gains.z2_scale, "z2_scale"),
            theta_hat=th,
            enabled=gains.enabled,
        )

    def update(self, z2: np.ndarray, dt: float) -> np.ndarray:
        """Advance theta_hat by one step of ``dt`` [s] (explicit Euler, then projection)."""
        if self.enabled:
            if np.any(self.z2_scale > 0):
                ratio = np.divide(z2, self.z2_scale, out=np.zeros(3), where=self.z2_scale > 0)
                z2 = z2 / (1.0 + ratio * ratio)
            self.theta_hat = np.clip(self.theta_hat + dt * self.gamma * z2, self.lower, self.upper)
        return self.theta_hat
