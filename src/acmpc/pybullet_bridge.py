"""PyBullet <-> Pinocchio state conversion (pure: numpy + pinocchio, no pybullet).

PyBullet reports, for a floating base, the pose of the base link's *inertial*
frame (its centre of mass, axes along the principal axes of inertia) and the
world-frame linear velocity of that frame's origin plus the world-frame
angular velocity.  Pinocchio's free-flyer uses the URDF base frame:

- ``q[0:3]`` base origin position (world), ``q[3:7]`` base orientation as a
  quaternion ``(x, y, z, w)``;
- ``v[0:3]`` linear velocity of the base origin expressed in the base
  (local) frame, ``v[3:6]`` angular velocity in the base (local) frame.

The inertial frame's pose in the base frame, ``(local_inertial_pos,
local_inertial_orn)``, is ``pybullet.getDynamicsInfo(body, -1)[3:5]``.

Joint order also differs: PyBullet indexes joints in URDF order, Pinocchio
orders them depth-first (for Talos: legs, torso, arms, head in Pinocchio but
torso, head, arms, legs in PyBullet).  `JointMap` holds the permutation.

Everything here takes and returns plain numpy arrays, so it can be tested
without a simulator; `sims/pybullet_env.py` reads the arrays from PyBullet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pinocchio as pin

from .model import cross

__all__ = [
    "JointMap",
    "PyBulletState",
    "StateBridge",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "quat_conjugate",
    "base_from_inertial",
    "inertial_from_base",
]


# ---------------------------------------------------------------------------
# Quaternions (x, y, z, w), unit, Hamilton convention (as PyBullet and Pinocchio)
# ---------------------------------------------------------------------------


def quat_to_matrix(quat_xyzw: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a quaternion ``(x, y, z, w)`` (normalised first)."""
    x, y, z, w = quat_xyzw
    n2 = x * x + y * y + z * z + w * w
    if abs(n2 - 1.0) > 1e-15:
        n = np.sqrt(n2)
        x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` of a rotation matrix, with ``w >= 0``."""
    quat = pin.Quaternion(np.asarray(R, dtype=float))
    out = np.array([quat.x, quat.y, quat.z, quat.w])
    out /= np.linalg.norm(out)
    return out if out[3] >= 0.0 else -out


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Hamilton product ``a * b`` of two ``(x, y, z, w)`` quaternions (R(a b) = R(a) R(b))."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conjugate(a: Sequence[float]) -> np.ndarray:
    """Inverse of a unit quaternion ``(x, y, z, w)``."""
    return np.array([-a[0], -a[1], -a[2], a[3]], dtype=float)


def _canonical(quat: np.ndarray) -> np.ndarray:
    quat = np.asarray(quat, dtype=float)
    quat = quat / np.linalg.norm(quat)
    return quat if quat[3] >= 0.0 else -quat


# ---------------------------------------------------------------------------
# Base frame
# ---------------------------------------------------------------------------


def base_from_inertial(
    pos_inertial_world: Sequence[float],
    quat_xyzw: Sequence[float],
    lin_vel_world: Sequence[float],
    ang_vel_world: Sequence[float],
    local_inertial_pos: Sequence[float],
    local_inertial_orn: Sequence[float],
) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio free-flyer ``(q_base (7,), v_base (6,))`` from PyBullet's base readings.

    Inputs are what ``getBasePositionAndOrientation`` / ``getBaseVelocity``
    return (inertial frame pose; world linear velocity of the inertial frame
    origin, world angular velocity) and the inertial frame's pose in the
    URDF base frame (``getDynamicsInfo(body, -1)[3:5]``).

    ``q_base = (p_B world, quat_B xyzw with w >= 0)``; ``v_base = (R_B^T
    v_B, R_B^T w)`` with ``v_B`` the world velocity of the base origin.
    """
    loc = _canonical(np.asarray(local_inertial_orn, dtype=float))
    return _base_from_inertial(
        pos_inertial_world, quat_xyzw, lin_vel_world, ang_vel_world,
        np.asarray(local_inertial_pos, dtype=float), quat_to_matrix(loc).T, quat_conjugate(loc),
    )


def _base_from_inertial(
    pos_inertial_world: Sequence[float],
    quat_xyzw: Sequence[float],
    lin_vel_world: Sequence[float],
    ang_vel_world: Sequence[float],
    r: np.ndarray,
    R_loc_T: np.ndarray,
    quat_loc_inv: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """`base_from_inertial` with the inertial frame's pose in the base frame precomputed:
    ``r`` (3,) [m], ``R_loc_T`` its rotation transposed (3, 3), ``quat_loc_inv`` its inverse
    quaternion (x, y, z, w).  The base quaternion is ``quat_I * quat_loc^-1`` (normalised, w >= 0)."""
    R_B = quat_to_matrix(quat_xyzw) @ R_loc_T  # R_I = R_B R_loc
    r_world = R_B @ r  # inertial origin minus base origin, world
    q_base = np.empty(7)
    q_base[0:3] = np.asarray(pos_inertial_world, dtype=float) - r_world
    qx, qy, qz, qw = quat_multiply(quat_xyzw, quat_loc_inv).tolist()
    scale = (1.0 if qw >= 0.0 else -1.0) / math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    q_base[3:7] = (qx * scale, qy * scale, qz * scale, qw * scale)
    w = np.asarray(ang_vel_world, dtype=float)
    v_B = np.asarray(lin_vel_world, dtype=float) - cross(w, r_world)  # the world velocity of the base origin
    return q_base, (np.stack([v_B, w]) @ R_B).ravel()  # (R_B' v_B, R_B' w)


def inertial_from_base(
    q_base: Sequence[float],
    v_base: Sequence[float],
    local_inertial_pos: Sequence[float],
    local_inertial_orn: Sequence[float],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of `base_from_inertial`.

    Returns ``(pos_inertial_world (3,), quat_inertial_xyzw (4,), lin_vel_world
    (3,), ang_vel_world (3,))``, what ``resetBasePositionAndOrientation`` /
    ``resetBaseVelocity`` take.
    """
    q_base = np.asarray(q_base, dtype=float)
    v_base = np.asarray(v_base, dtype=float)
    quat_B = q_base[3:7] / np.linalg.norm(q_base[3:7])
    R_B = quat_to_matrix(quat_B)
    r_world = R_B @ np.asarray(local_inertial_pos, dtype=float)
    p_I = q_base[0:3] + r_world
    quat_I = _canonical(quat_multiply(quat_B, np.asarray(local_inertial_orn, dtype=float)))
    w = R_B @ v_base[3:6]
    v_I = R_B @ v_base[0:3] + cross(w, r_world)
    return p_I, quat_I, v_I, w


# ---------------------------------------------------------------------------
# Joints
# ---------------------------------------------------------------------------


class JointMap:
    """Index maps between PyBullet joint order and Pinocchio ``q[7:]`` / ``v[6:]``.

    ``pb_joint_names``: names of PyBullet's revolute/prismatic joints, in
    PyBullet joint-index order.  The Pinocchio model must have a free-flyer
    root and the same set of 1-DoF joints (revolute, prismatic, or
    continuous; a continuous joint has ``nq = 2``, stored as (cos, sin)).

    Attributes (all int arrays of length ``n = len(pb_joint_names)``):
      ``v_index[k]``: index in ``v[6:]`` of PyBullet joint k;
      ``q_index[k]``: index in ``q[7:]`` of PyBullet joint k (first slot of
        a continuous joint);
      ``pb_from_pin``: ``x_pb = x_pin[pb_from_pin]`` for v-sized vectors
        (velocities, torques); ``pin_from_pb``: ``x_pin = x_pb[pin_from_pb]``.
    ``names`` (PyBullet order) and ``pin_names`` (Pinocchio v order).
    """

    def __init__(self, pb_joint_names: Sequence[str], model: pin.Model):
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in pb_joint_names]
        if model.joints[1].shortname() != "JointModelFreeFlyer":
            raise ValueError(f"Pinocchio model root is {model.joints[1].shortname()}, expected a free flyer")
        pin_names: list[str] = []
        q_idx: dict[str, int] = {}
        v_idx: dict[str, int] = {}
        nq: dict[str, int] = {}
        for jid in range(2, model.njoints):
            joint = model.joints[jid]
            name = model.names[jid]
            if joint.nv != 1:
                raise ValueError(f"Pinocchio joint {name!r} has {joint.nv} DoF; only 1-DoF joints are supported")
            pin_names.append(name)
            q_idx[name] = joint.idx_q - 7
            v_idx[name] = joint.idx_v - 6
            nq[name] = joint.nq
        if len(set(names)) != len(names):
            raise ValueError("duplicate PyBullet joint names")
        missing = sorted(set(pin_names) - set(names))
        extra = sorted(set(names) - set(pin_names))
        if missing or extra:
            raise ValueError(
                f"PyBullet and Pinocchio joints differ: only in Pinocchio {missing}, only in PyBullet {extra}"
            )
        self.names: tuple[str, ...] = tuple(names)
        self.pin_names: tuple[str, ...] = tuple(sorted(pin_names, key=lambda n: v_idx[n]))
        self.n = len(names)
        self.nq = model.nq - 7
        self.v_index = np.array([v_idx[n] for n in names], dtype=int)
        self.q_index = np.array([q_idx[n] for n in names], dtype=int)
        self.pb_from_pin = self.v_index.copy()
        self.pin_from_pb = np.argsort(self.v_index)
        cont = np.array([nq[n] == 2 for n in names], dtype=bool)
        self._continuous = np.flatnonzero(cont)  # PyBullet indices of continuous joints
        self._simple = np.flatnonzero(~cont)

    # -- v-sized vectors (velocities, torques, limits) ----------------------

    def to_pinocchio(self, x_pb: Sequence[float]) -> np.ndarray:
        """A per-joint vector (velocity, torque, ...) from PyBullet order to Pinocchio ``v[6:]`` order."""
        return np.asarray(x_pb, dtype=float)[self.pin_from_pb]

    def to_pybullet(self, x_pin: Sequence[float]) -> np.ndarray:
        """A per-joint vector from Pinocchio ``v[6:]`` order to PyBullet order."""
        return np.asarray(x_pin, dtype=float)[self.pb_from_pin]

    # -- configurations -----------------------------------------------------

    def q_joints(self, angles_pb: Sequence[float]) -> np.ndarray:
        """Pinocchio ``q[7:]`` from PyBullet joint positions."""
        a = np.asarray(angles_pb, dtype=float)
        q = np.empty(self.nq)
        q[self.q_index[self._simple]] = a[self._simple]
        for k in self._continuous:
            q[self.q_index[k]] = np.cos(a[k])
            q[self.q_index[k] + 1] = np.sin(a[k])
        return q

    def angles(self, q_joints: Sequence[float]) -> np.ndarray:
        """PyBullet joint positions from Pinocchio ``q[7:]``."""
        qj = np.asarray(q_joints, dtype=float)
        a = np.empty(self.n)
        a[self._simple] = qj[self.q_index[self._simple]]
        for k in self._continuous:
            a[k] = np.arctan2(qj[self.q_index[k] + 1], qj[self.q_index[k]])
        return a


# ---------------------------------------------------------------------------
# Whole state
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PyBulletState:
    """A robot state in PyBullet's terms.

    base_pos / base_orn: inertial frame pose (world; quaternion x, y, z, w);
    base_lin_vel / base_ang_vel: world velocity of the inertial frame origin,
    world angular velocity; joint_pos / joint_vel: PyBullet joint order.
    """

    base_pos: np.ndarray
    base_orn: np.ndarray
    base_lin_vel: np.ndarray
    base_ang_vel: np.ndarray
    joint_pos: np.ndarray
    joint_vel: np.ndarray


class StateBridge:
    """Pinocchio ``(q, v)`` <-> PyBullet readings for one robot.

    ``pb_joint_names``: PyBullet revolute/prismatic joint names in index order;
    ``local_inertial_pos`` / ``local_inertial_orn``: the base inertial frame in
    the URDF base frame (``getDynamicsInfo(body, -1)[3:5]``).
    """

    def __init__(
        self,
        model: pin.Model,
        pb_joint_names: Sequence[str],
        local_inertial_pos: Sequence[float],
        local_inertial_orn: Sequence[float],
    ):
        self.model = model
        self.joints = JointMap(pb_joint_names, model)
        self.local_inertial_pos = np.array(local_inertial_pos, dtype=float)
        self.local_inertial_orn = _canonical(np.array(local_inertial_orn, dtype=float))
        self._R_loc_T = quat_to_matrix(self.local_inertial_orn).T
        self._quat_loc_inv = quat_conjugate(self.local_inertial_orn)

    def pinocchio_state(
        self,
        base_pos: Sequence[float],
        base_orn: Sequence[float],
        base_lin_vel: Sequence[float],
        base_ang_vel: Sequence[float],
        joint_pos: Sequence[float],
        joint_vel: Sequence[float],
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(q, v)`` in Pinocchio's convention from PyBullet's readings (see `PyBulletState`)."""
        q_base, v_base = _base_from_inertial(
            base_pos, base_orn, base_lin_vel, base_ang_vel, self.local_inertial_pos, self._R_loc_T, self._quat_loc_inv
        )
        q = np.empty(self.model.nq)
        v = np.empty(self.model.nv)
        q[0:7] = q_base
        q[7:] = self.joints.q_joints(joint_pos)
        v[0:6] = v_base
        v[6:] = self.joints.to_pinocchio(joint_vel)
        return q, v

    def pybullet_state(self, q: Sequence[float], v: Sequence[float] | None = None) -> PyBulletState:
        """PyBullet's base/joint values for the Pinocchio state ``(q, v)`` (v = None: zero)."""
        q = np.asarray(q, dtype=float)
        v = np.zeros(self.model.nv) if v is None else np.asarray(v, dtype=float)
        if q.shape != (self.model.nq,) or v.shape != (self.model.nv,):
            raise ValueError(f"expected q ({self.model.nq},), v ({self.model.nv},); got {q.shape}, {v.shape}")
        p_I, quat_I, v_I, w = inertial_from_base(q[0:7], v[0:6], self.local_inertial_pos, self.local_inertial_orn)
        return PyBulletState(
            base_pos=p_I,
            base_orn=quat_I,
            base_lin_vel=v_I,
            base_ang_vel=w,
            joint_pos=self.joints.angles(q[7:]),
            joint_vel=self.joints.to_pybullet(v[6:]),
        )
