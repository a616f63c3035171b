"""Exact centroidal dynamics (docs/method.md section 1) and its integrators.

State vector ``x = (c, h_l, h_w)`` in R^9, all in the world frame:

- ``c``   [m]        centre of mass position,
- ``h_l`` [kg m/s]   linear momentum ``m * c_dot``,
- ``h_w`` [kg m^2/s] angular momentum about the CoM.

Contact points ``p_j`` [m] (world) apply forces ``f_j`` [N] (world) when
active; an unknown constant force ``theta`` [N] (world) acts at ``p_theta``::

    c_dot   = h_l / m
    h_l_dot = sum_j Gamma_j f_j + m g + theta
    h_w_dot = sum_j Gamma_j (p_j - c) x f_j + (p_theta - c) x theta

The plant integrates this with RK4 (`rk4_step`, forces held over the step);
the MPC predicts with forward Euler (`euler_step`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY = np.array([0.0, 0.0, -9.81])  # [m/s^2] world frame


@dataclass(frozen=True)
class ContactForces:
    """Forces at contact points, world frame.

    points: (n, 3) [m] application points; forces: (n, 3) [N];
    active: (n,) bool contact status Gamma_j (inactive forces are ignored).
    """

    points: np.ndarray
    forces: np.ndarray
    active: np.ndarray

    def net_force(self) -> np.ndarray:
        """Sum of the active forces [N]."""
        return (self.forces * self.active[:, None]).sum(axis=0)

    def torque_about(self, point: np.ndarray) -> np.ndarray:
        """Sum of active (p_j - point) x f_j [N m]."""
        f = self.forces * self.active[:, None]
        return np.cross(self.points - point, f).sum(axis=0)


@dataclass(frozen=True)
class Disturbance:
    """Constant external force ``force`` [N] (world) acting at ``point`` [m] (world)."""

    force: np.ndarray
    point: np.ndarray


def centroidal_rate(
    x: np.ndarray,
    mass: float,
    contacts: ContactForces,
    disturbance: Disturbance | None = None,
) -> np.ndarray:
    """Time derivative of x = (c, h_l, h_w) under contact forces and a disturbance."""
    c = x[0:3]
    h_l = x[3:6]
    dx = np.empty(9)
    dx[0:3] = h_l / mass
    dx[3:6] = contacts.net_force() + mass * GRAVITY
    dx[6:9] = contacts.torque_about(c)
    if disturbance is not None:
        dx[3:6] += disturbance.force
        dx[6:9] += np.cross(disturbance.point - c, disturbance.force)
    return dx


def rk4_step(
    x: np.ndarray,
    dt: float,
    mass: float,
    contacts: ContactForces,
    disturbance: Disturbance | None = None,
    disturbance_offset: np.ndarray | None = None,
) -> np.ndarray:
    """One RK4 step of length ``dt`` [s] with forces held constant (zero-order hold).

    Contact points are fixed in the world over the step.  If ``disturbance_offset``
    (world, [m]) is given the disturbance point moves with the CoM
    (``p_theta = c + offset``, a payload carried by the robot); otherwise it is
    fixed at ``disturbance.point``.
    """

    def rate(xs: np.ndarray) -> np.ndarray:
        d = disturbance
        if d is not None and disturbance_offset is not None:
            d = Disturbance(d.force, xs[0:3] + disturbance_offset)
        return centroidal_rate(xs, mass, contacts, d)

    k1 = rate(x)
    k2 = rate(x + 0.5 * dt * k1)
    k3 = rate(x + 0.5 * dt * k2)
    k4 = rate(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def euler_step(
    x: np.ndarray,
    dt: float,
    mass: float,
    contacts: ContactForces,
    disturbance: Disturbance | None = None,
) -> np.ndarray:
    """One forward-Euler step, the MPC's prediction model (docs/method.md section 3, constraint 1)."""
    return x + dt * centroidal_rate(x, mass, contacts, disturbance)
