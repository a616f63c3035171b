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

import math
from dataclasses import dataclass

import numpy as np

GRAVITY = np.array([0.0, 0.0, -9.81])  # [m/s^2] world frame


def rot_z(yaw):
    """Rotation about the world z axis by ``yaw`` [rad]: (3, 3), or (..., 3, 3) for an array of yaws."""
    if np.ndim(yaw) == 0:
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    yaw = np.asarray(yaw, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(yaw.shape + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1], out[..., 2, 2] = c, -s, s, c, 1.0
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis of (..., 3) arrays (the same arithmetic as ``np.cross``, without its
    axis handling, which costs ~10x the product on small arrays)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape == (3,) and b.shape == (3,):  # two 3-vectors (most calls): plain floats, the same arithmetic
        a0, a1, a2 = a.tolist()
        b0, b1, b2 = b.tolist()
        return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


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
        return cross(self.points - point, f).sum(axis=0)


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
        dx[6:9] += cross(disturbance.point - c, disturbance.force)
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
    return rk4_step_held(x, dt, mass, contact_moments(contacts), disturbance, disturbance_offset)


def contact_moments(contacts: ContactForces) -> tuple[np.ndarray, np.ndarray]:
    """(net force F [N], sum_j p_j x f_j [N m]) of the active contacts, world: what `rk4_step_held` needs of
    them (a caller holding the contacts over several steps computes it once)."""
    f = contacts.forces * contacts.active[:, None]
    return f.sum(axis=0), cross(contacts.points, f).sum(axis=0)


def rk4_step_held(
    x: np.ndarray,
    dt: float,
    mass: float,
    moments: tuple[np.ndarray, np.ndarray],
    disturbance: Disturbance | None = None,
    disturbance_offset: np.ndarray | None = None,
) -> np.ndarray:
    """`rk4_step` with the contacts given as `contact_moments` (the same arithmetic)."""
    return rk4_affine(x, dt, held_rate_terms(mass, moments, disturbance, disturbance_offset))


def held_rate_terms(
    mass: float,
    moments: tuple[np.ndarray, np.ndarray],
    disturbance: Disturbance | None = None,
    disturbance_offset: np.ndarray | None = None,
) -> tuple[float, ...]:
    """The constants of the centroidal rate while forces, contact points and the disturbance are held.

    With them held, the rate is affine in the state::

        c' = h_l / m,  h_l' = F + m g + theta,  h_w' = T0 - c x Fc,

    with T0 = sum p_j x f_j (+ the disturbance's constant part) and Fc the
    forces whose arm is measured from the CoM.  Returns the 10 floats
    (1/m [1/kg], Fc [N], T0 [N m], F + m g + theta [N]), world frame, for
    `rk4_affine`; a caller holding all of them over several steps computes
    them once.  ``disturbance_offset`` (p_theta - c, held) makes the
    disturbance's moment a constant and ``disturbance.point`` unused.
    """
    F, T0 = moments
    Fc = F
    g_total = F + mass * GRAVITY
    if disturbance is not None:
        g_total = g_total + disturbance.force
        if disturbance_offset is not None:  # p_theta - c = offset: a constant torque
            T0 = T0 + cross(disturbance_offset, disturbance.force)
        else:  # (p - c) x theta = p x theta - c x theta
            T0 = T0 + cross(disturbance.point, disturbance.force)
            Fc = Fc + disturbance.force
    return (1.0 / mass, *Fc.tolist(), *T0.tolist(), *g_total.tolist())


def rk4_affine(x: np.ndarray, dt: float, terms: tuple[float, ...]) -> np.ndarray:
    """One RK4 step [s] of the affine centroidal rate given by `held_rate_terms` (scalar arithmetic:
    the four stages of `centroidal_rate` with the forces held)."""
    inv_m, fx, fy, fz, tx, ty, tz, gx, gy, gz = terms

    def rate(xs: list[float]) -> list[float]:
        cx, cy, cz = xs[0], xs[1], xs[2]
        return [
            xs[3] * inv_m, xs[4] * inv_m, xs[5] * inv_m,
            gx, gy, gz,
            tx - (cy * fz - cz * fy), ty - (cz * fx - cx * fz), tz - (cx * fy - cy * fx),
        ]

    x0 = np.asarray(x, dtype=float).tolist()
    h = 0.5 * dt
    k1 = rate(x0)
    k2 = rate([a + h * b for a, b in zip(x0, k1)])
    k3 = rate([a + h * b for a, b in zip(x0, k2)])
    k4 = rate([a + dt * b for a, b in zip(x0, k3)])
    w = dt / 6.0
    return np.array([a + w * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(x0, k1, k2, k3, k4)])


def euler_step(
    x: np.ndarray,
    dt: float,
    mass: float,
    contacts: ContactForces,
    disturbance: Disturbance | None = None,
) -> np.ndarray:
    """One forward-Euler step, the MPC's prediction model (docs/method.md section 3, constraint 1)."""
    return x + dt * centroidal_rate(x, mass, contacts, disturbance)
