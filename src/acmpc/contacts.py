"""Contact surfaces as data: which points of the robot push on the ground, grouped by foot.

A legged robot touches the ground with a set of *surfaces* (feet).  Each is a
frame on the robot with fixed contact points in that frame: a rectangular
sole has its 4 corners (the seed's assumption: the sole's wrench is carried
by 3-D forces at its vertices), a point foot has one point at its origin.
Every point applies a 3-D force (world frame) inside the friction pyramid
about the ground normal (z: the flat-ground assumption) when its surface is in
contact.  The MPC, the controller and the log only see the flat list of points
(``n_points``) and which points belong to which surface (``groups``); nothing
below counts feet.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .exceptions import ConfigError


@dataclass(frozen=True, eq=False)
class ContactSurface:
    """One foot: ``name``, and its contact points (k, 3) [m] in the surface frame (x forward, z up).

    ``radius`` [m]: a foot sphere's radius, for a foot that rolls (a point foot): its point is then the
    sphere's centre and the contact is ``radius`` below it along world z; 0 for a sole."""

    name: str
    points: np.ndarray
    radius: float = 0.0

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1 or not np.all(np.isfinite(pts)):
            raise ConfigError(f"contacts.{self.name}", f"points must be a (k >= 1, 3) array of finite numbers, got shape {pts.shape}")
        if not isinstance(self.radius, (int, float)) or isinstance(self.radius, bool) or not self.radius >= 0:
            raise ConfigError(f"contacts.{self.name}.radius", f"must be a number >= 0 [m], got {self.radius!r}")
        pts.setflags(write=False)
        object.__setattr__(self, "points", pts)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


def sole(name: str, half_x: float, half_y: float) -> ContactSurface:
    """A rectangular sole of half extents (half_x, half_y) [m] about its centre: its 4 corners."""
    if not half_x > 0 or not half_y > 0:
        raise ConfigError(f"contacts.{name}", f"sole half extents must be > 0, got ({half_x!r}, {half_y!r})")
    return ContactSurface(name, np.array([[half_x, half_y, 0.0], [-half_x, half_y, 0.0], [-half_x, -half_y, 0.0], [half_x, -half_y, 0.0]]))


def point_foot(name: str) -> ContactSurface:
    """A point foot: one contact point at the surface frame's origin (a 3-D force, no torque)."""
    return ContactSurface(name, np.zeros((1, 3)))


def sphere_foot(name: str, centre, radius: float) -> ContactSurface:
    """A point foot as the whole-body controller sees it: a sphere of ``radius`` [m] centred at ``centre``
    [m] in the foot frame ``name``; it touches the ground at the sphere's bottom (a 3-D force, no torque)."""
    return ContactSurface(name, np.asarray(centre, float).reshape(1, 3), float(radius))


@dataclass(frozen=True, eq=False)
class ContactSet:
    """The robot's contact surfaces in a fixed order; their points are numbered surface after surface."""

    surfaces: tuple[ContactSurface, ...]

    def __post_init__(self) -> None:
        if not self.surfaces:
            raise ConfigError("contacts", "a robot needs at least one contact surface")
        names = [s.name for s in self.surfaces]
        if len(set(names)) != len(names):
            raise ConfigError("contacts", f"surface names must be unique, got {names}")

    @property
    def n_surfaces(self) -> int:
        return len(self.surfaces)

    @cached_property
    def n_points(self) -> int:
        return sum(s.n_points for s in self.surfaces)

    @cached_property
    def groups(self) -> tuple[tuple[int, ...], ...]:
        """Point indices of each surface, e.g. ((0, 1, 2, 3), (4, 5, 6, 7)) for two soles."""
        out, k = [], 0
        for s in self.surfaces:
            out.append(tuple(range(k, k + s.n_points)))
            k += s.n_points
        return tuple(out)

    def slice(self, surface: int) -> slice:
        """The points of surface ``surface`` in the flat point list."""
        return self._slices[surface]

    @cached_property
    def _slices(self) -> tuple[slice, ...]:
        return tuple(slice(g[0], g[-1] + 1) for g in self.groups)

    def surface_of_point(self) -> np.ndarray:
        """(n_points,) surface index of each point."""
        return np.concatenate([np.full(s.n_points, i) for i, s in enumerate(self.surfaces)])
