"""The largest push a stance sole can take without a step: a linear-inverted-pendulum bound.

A push of F [N] along a horizontal unit direction u, for T [s], at a height h [m] above the CoM,
while one sole carries the robot and no step can help (the push goes towards the stance foot, the
other foot cannot land on that side).  Along u, with the CoM at constant height z (omega^2 = g / z),
the centre of pressure p at most at the sole's outer edge e, and the capture point xi = c + c_dot / omega:

- **upright body** (zero rate of centroidal angular momentum): the ground must also cancel the push's
  moment h F about the CoM, which costs centre-of-pressure range, so the CoM sees the push amplified:
  c_ddot = omega^2 (c - p) + (1 + h / z) F / m, and xi_dot = omega (xi - p) + (1 + h / z) F / (m omega);
- **free rotation** (the push's moment goes into the body's angular momentum, a hip strategy): h = 0.

With p = e through the push (the best an ankle can do), xi(T) <= e (captured on the sole) holds iff

    F <= m omega^2 (e - xi0) / ((1 + h / z) (1 - exp(-omega T)))

where xi0 is the capture point at the push's start; ``e - xi0`` [m] is how far it lies inside the
sole's outer edge along u.  A real whole-body controller reaches less (finite torques, foot roll,
a sole that tips before its edge carries everything); a larger push needs a step across the stance
foot or a body that may rotate.
"""

from __future__ import annotations

import math

from .model import GRAVITY

_G = -float(GRAVITY[2])  # [m/s^2]

__all__ = ["ankle_push_limit", "capture_after_push"]


def _check(name: str, value: float, positive: bool = True) -> float:
    v = float(value)
    if not math.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"{name}: must be a finite number{' > 0' if positive else ''}, got {value!r}")
    return v


def ankle_push_limit(mass: float, com_height: float, margin: float, duration: float, push_height: float = 0.0) -> float:
    """The largest push [N] the sole takes without a step (see the module docstring).

    mass [kg] (robot and anything it carries), com_height z [m] above the sole, margin = e - xi0 [m]
    (the capture point at the push's start, inside the sole's outer edge along the push: > 0; <= 0:
    no push can be taken, returns 0), duration T [s], push_height h [m] above the CoM (0: the push's
    moment goes into body rotation, or the push acts at the CoM)."""
    m = _check("mass", mass)
    z = _check("com_height", com_height)
    T = _check("duration", duration)
    d = _check("margin", margin, positive=False)
    h = _check("push_height", push_height, positive=False)
    if 1.0 + h / z <= 0:
        raise ValueError(f"push_height: must be above -com_height = {-z:g} m, got {push_height!r}")
    if d <= 0:
        return 0.0
    omega = math.sqrt(_G / z)
    return m * omega**2 * d / ((1.0 + h / z) * (1.0 - math.exp(-omega * T)))


def capture_after_push(force: float, mass: float, com_height: float, xi0: float, edge: float, duration: float,
                       push_height: float = 0.0) -> float:
    """The capture point [m] along the push at its end, with the centre of pressure held at ``edge`` [m]
    through it (closed form of xi_dot = omega (xi - edge) + (1 + h / z) F / (m omega)); ``xi0`` [m] at its start."""
    m = _check("mass", mass)
    z = _check("com_height", com_height)
    T = _check("duration", duration)
    omega = math.sqrt(_G / z)
    b = (1.0 + float(push_height) / z) * float(force) / (m * omega)
    return float(edge) - b / omega + (float(xi0) - float(edge) + b / omega) * math.exp(omega * T)
