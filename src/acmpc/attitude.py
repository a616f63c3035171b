"""Attitude feedback and an adaptive estimate of an unknown external moment (world frame).

The adaptive law of `acmpc.adaptation` estimates a force theta at a known point
p_theta.  A payload whose position is unknown also applies a moment the
estimate does not explain, (p_true - p_theta) x theta: 12 N m for 18 kg 7 cm
ahead of the point the controller assumes.  With the angular momentum pulled
to its reference only, that moment tilts the trunk until the legs saturate.
This module closes the rotational loop the same way the CoM loop is closed,
on small angles::

    e_R   = log(R R_d^T)                      [rad]  world, R_d = Rz(planned heading)
    hw_ref = hw_turn - I_k kp e_R             [kg m^2/s] the MPC's angular-momentum reference,
                                              I_k = Rz(psi_k) I Rz(psi_k)^T at the knot's planned heading
    tau_hat_dot = gamma (h_w - hw_ref)        [N m / s]  in the heading frame (a load on the trunk turns
                                              with it), projected onto |tau_hat_i| <= moment_max

The MPC predicts with ``h_w_dot = sum (p_j - c) x f_j + (p_theta - c) x theta_hat
+ tau_hat``; at rest (tau_hat_dot = 0, h_w = 0) the attitude error is zero,
whatever the constant moment: integral action on the attitude, as
theta_hat is on the CoM.  Gains per axis (kp: world roll x, pitch y, yaw z; gamma: the
heading frame's roll, pitch, yaw, `MomentEstimator`); zero
gains (the default) switch each part off, and the controller is then exactly
the one of docs/method.md (sections 1-3).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pinocchio as pin

from .exceptions import ConfigError
from .model import rot_z
from .validation import vector


def _vec3(value, name: str) -> np.ndarray:
    return vector(value, 3, name, lo=0.0)


@dataclass(frozen=True)
class AttitudeGains:
    """Attitude feedback and moment adaptation (config section ``[attitude]``).

    kp [1/s] per world axis: the attitude error's weight in the angular-momentum
    reference (0: no attitude feedback, the seed's eta reference); gamma [1/s^2]
    per axis: adaptation rate of the moment estimate (0: no estimate);
    moment_max [N m]: the box onto which the estimate is projected.
    """

    kp: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gamma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    moment_max: float = 60.0

    def __post_init__(self) -> None:
        _vec3(self.kp, "attitude.kp")
        _vec3(self.gamma, "attitude.gamma")
        if not isinstance(self.moment_max, (int, float)) or not np.isfinite(self.moment_max) or self.moment_max < 0:
            raise ConfigError("attitude.moment_max", f"must be a number >= 0 [N m], got {self.moment_max!r}")

    @cached_property
    def kp_vec(self) -> np.ndarray:
        """kp as a read-only (3,) array [1/s] (read every MPC tick: made once; the gains are frozen)."""
        v = _vec3(self.kp, "attitude.kp")
        v.setflags(write=False)
        return v

    @property
    def gamma_vec(self) -> np.ndarray:
        return _vec3(self.gamma, "attitude.gamma")


def attitude_error(rotation: np.ndarray, heading: float) -> np.ndarray:
    """e_R = log(R Rz(heading)^T) [rad] (3,), world axes: how far the body is rotated from upright at the heading."""
    return np.asarray(pin.log3(np.asarray(rotation, float) @ rot_z(float(heading)).T), float)


def attitude_momentum(err: np.ndarray, kp: np.ndarray, dt_knots: np.ndarray, inertia: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """I_k kp e_R exp(-kp dt_k) [kg m^2/s] (K, 3), world: what the attitude feedback subtracts from hw_ref.

    err (3,) [rad] e_R now; kp (3,) [1/s]; dt_knots (K,) [s] knot times from now;
    inertia (3, 3) [kg m^2] the centroidal inertia at heading 0 (world axes), turned
    with the planned heading of each knot, headings (K,) [rad]:
    I_k = Rz(psi_k) I Rz(psi_k)^T (a robot that has turned 90 deg rolls with
    its roll inertia, not its pitch inertia).
    """
    R = rot_z(np.asarray(headings, float))
    I_k = R @ np.asarray(inertia, float) @ R.transpose(0, 2, 1)
    decay = np.exp(-np.outer(dt_knots, kp))  # (K, 3)
    return np.einsum("kab,kb->ka", I_k, decay * (kp * np.asarray(err, float)))


class MomentEstimator:
    """tau_hat [N m] (world): ``update(eta, dt, heading)`` integrates gamma * eta, eta = h_w - hw_ref
    [kg m^2/s], in the heading frame (world turned by the planned heading psi, rad).

    A payload fixed on the trunk applies a moment that is constant in the trunk's frame, not in the
    world's: the estimate is kept in the heading frame (``tau_local``; gains per heading axis: roll
    about the heading's x, pitch about its y, yaw) and turned into the world, Rz(psi) tau_local, so a
    turning robot keeps it (at heading 0 the two frames coincide)."""

    def __init__(self, gains: AttitudeGains):
        self.gamma = gains.gamma_vec
        self.limit = float(gains.moment_max)
        self.tau_local = np.zeros(3)  # [N m] heading frame
        self.tau_hat = np.zeros(3)  # [N m] world: Rz(heading of the last update) tau_local

    @property
    def enabled(self) -> bool:
        return bool(np.any(self.gamma > 0))

    def update(self, eta: np.ndarray, dt: float, heading: float = 0.0) -> np.ndarray:
        """One explicit-Euler step of the law in the heading frame, projected onto the box; returns
        tau_hat (world, a copy)."""
        R = rot_z(float(heading))
        eta_local = R.T @ np.asarray(eta, float)
        self.tau_local = np.clip(self.tau_local + dt * self.gamma * eta_local, -self.limit, self.limit)
        self.tau_hat = R @ self.tau_local
        return self.tau_hat.copy()

    def reset(self) -> None:
        self.tau_local = np.zeros(3)
        self.tau_hat = np.zeros(3)
