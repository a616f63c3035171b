"""A PyBullet environment for a humanoid in torque control, with Pinocchio-convention state.

`HumanoidEnv(spec)` loads the robot of an `acmpc.robot.RobotSpec` (Talos by
default in the presets) on a flat plane, at 1 kHz, with the default joint
motors disabled, and exposes:

- ``state() -> (q, v)`` in Pinocchio's free-flyer convention (through
  `acmpc.pybullet_bridge`), ``reset_state(q, v)``;
- ``set_torques(tau)`` (Pinocchio ``v[6:]`` order, clipped to the URDF effort
  limits) and ``step()`` (one time step; torques and external forces are
  re-applied before every step: PyBullet clears both after each step);
- ground contact forces per point / per foot, as world forces *on the robot*;
- payloads: a rigid box held by both hands (`add_box_payload`), or a constant
  external force at a point (`add_external_force`), and timed pushes (`push`);
- headless rendering (`render_frame`) and `VideoRecorder` (animated GIF);
- ``fallen()``.

Conventions verified on PyBullet 3.2.7 (see tests/test_pybullet_bridge.py):

- the base pose/velocity PyBullet reports is that of the base link's inertial
  frame (Talos: offset (-0.08222, 0.00838, -0.07261) m, rotated by ~2 deg);
- ``getLinkState(..., computeLinkVelocity=1)[6]`` is the velocity of the link's
  inertial frame origin (its CoM), not of the URDF link frame;
- friction coefficients of the two bodies multiply: the robot's links are set
  to 1.0 so that the plane's ``lateral_friction`` is the contact's coefficient;
- ``getContactPoints``: for an unfiltered query (internal body order A, B)
  the force on A is ``normalForce * contactNormalOnB + lateralFriction1 *
  lateralFrictionDir1 + lateralFriction2 * lateralFrictionDir2``; a query
  filtered with ``bodyA`` swaps A and B and flips the normal but NOT the
  friction directions, so this module only uses unfiltered queries;
- ``TORQUE_CONTROL`` forces and ``applyExternalForce`` act for one step only.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pinocchio as pin
import pybullet as p
import pybullet_data

from acmpc.model import cross, rot_z
from acmpc.exceptions import ConfigError
from acmpc.pybullet_bridge import (
    StateBridge,
    quat_conjugate,
    quat_multiply,
    quat_to_matrix,
)
from acmpc.robot import (
    QuadrupedParams,
    QuadrupedSpec,
    RobotParams,
    RobotSpec,
    frame_id,
    load_quadruped,
    load_robot,
    resolve_robot_path,
)

__all__ = [
    "Contact",
    "FootContact",
    "BoxPayload",
    "HumanoidEnv",
    "TalosEnv",
    "VideoRecorder",
]

_MOVABLE = (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC)
LOWER_LEG_LINKS = 2  # moving links above a foot counted as its lower leg (ankle, shank) for `leg_clearance`
# collision groups of the robot's links with `leg_collisions`: bits Bullet's own filters (dynamic 1, static 2,
# ...) do not use; every robot link's mask keeps all the other bits (the ground, the box, blocks)
_GROUP_LEFT_LEG, _GROUP_RIGHT_LEG, _GROUP_ROBOT = 1 << 10, 1 << 11, 1 << 12
_MASK_WORLD = -1 & ~(_GROUP_LEFT_LEG | _GROUP_RIGHT_LEG | _GROUP_ROBOT)


# ---------------------------------------------------------------------------
# Result types
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Contact:
    """Ground contact points of one link (or group of rigidly attached links).

    points: (k, 3) contact points on the ground [m], world; forces: (k, 3)
    forces the ground exerts on the robot [N], world (normal + friction);
    normal_forces: (k,) [N] (>= 0).
    """

    link: str
    points: np.ndarray
    forces: np.ndarray
    normal_forces: np.ndarray

    @property
    def total(self) -> np.ndarray:
        """Total force on the robot [N], world."""
        return self.forces.sum(axis=0) if len(self.forces) else np.zeros(3)

    def moment_about(self, point: Sequence[float]) -> np.ndarray:
        """Moment of the contact forces about ``point`` [N m], world."""
        if not len(self.forces):
            return np.zeros(3)
        return cross(self.points - np.asarray(point, dtype=float), self.forces).sum(axis=0)

    @property
    def cop(self) -> np.ndarray | None:
        """Centre of pressure (normal-force-weighted mean point), None without force."""
        fz = self.normal_forces.sum() if len(self.normal_forces) else 0.0
        if fz <= 1e-9:
            return None
        return (self.points * self.normal_forces[:, None]).sum(axis=0) / fz


@dataclass(frozen=True, eq=False)
class FootContact(Contact):
    """A foot's contact: `Contact` plus the sole frame and the wrench about it.

    side: "left" / "right"; sole_frame: the spec's sole frame name;
    sole_position: (3,) that frame's origin, world; torque: (3,) moment of
    the contact forces about ``sole_position`` [N m], world axes.
    """

    side: str = ""
    sole_frame: str = ""
    sole_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torque: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(eq=False)
class _ExternalForce:
    force: np.ndarray  # world [N]
    link: int  # PyBullet link index (-1 base)
    local_point: np.ndarray | None  # in the link's inertial frame, or None
    com_offset: np.ndarray | None  # offset from the robot CoM (world axes, or the robot's heading axes), or None
    t_start: float
    t_end: float
    offset_in_heading: bool = False  # com_offset turns with the root link's yaw (a load carried ahead of the robot)
    fraction: Callable[[float], float] | None = None  # fraction of the force at time t [s] (None: all of it)

    def scale(self, t: float) -> float:
        """Fraction of the force applied at time t [s]."""
        return 1.0 if self.fraction is None else float(self.fraction(t))


@dataclass(eq=False)
class BoxPayload:
    """A box held by constraints; ``body`` its PyBullet id, ``constraints`` their ids."""

    body: int
    mass: float
    size: tuple[float, float, float]
    links: tuple[str, ...]
    constraints: tuple[int, ...]


# ---------------------------------------------------------------------------
# The environment
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Terrain:
    """The ground: flat (PyBullet's plane), or seeded random blocks the controller does not know.

    ``blocks``: a heightfield of square cells ``block_m`` [m] wide, each at a height drawn
    U(0, ``height_m``) [m] from ``seed``, over ``size_m`` (x, y) [m] centred on the start, flat
    within ``clear_m`` [m] of the start (the robot stands there at t = 0).
    """

    kind: str = "flat"
    height_m: float = 0.04
    block_m: float = 0.2
    seed: int = 0
    size_m: tuple[float, float] = (12.0, 8.0)
    clear_m: float = 0.5
    resolution_m: float = 0.02

    def __post_init__(self) -> None:
        if self.kind not in ("flat", "blocks"):
            raise ConfigError("pybullet.terrain", f"got {self.kind!r}, allowed: flat, blocks")
        for name in ("height_m", "block_m", "resolution_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"pybullet.terrain_{name}", f"must be > 0, got {getattr(self, name)!r}")

    def heights(self) -> np.ndarray:
        """(rows, cols) [m] heights on the grid of spacing ``resolution_m``, row = y, column = x."""
        nx = int(round(self.size_m[0] / self.resolution_m)) + 1
        ny = int(round(self.size_m[1] / self.resolution_m)) + 1
        x = (np.arange(nx) - (nx - 1) / 2) * self.resolution_m
        y = (np.arange(ny) - (ny - 1) / 2) * self.resolution_m
        rng = np.random.default_rng(self.seed)
        cells = int(np.ceil(max(self.size_m) / self.block_m)) + 2
        table = rng.uniform(0.0, self.height_m, size=(cells, cells))
        ix = np.floor((x + self.size_m[0] / 2) / self.block_m).astype(int)
        iy = np.floor((y + self.size_m[1] / 2) / self.block_m).astype(int)
        h = table[np.ix_(iy, ix)]
        clear = (np.abs(y)[:, None] <= self.clear_m) & (np.abs(x)[None, :] <= self.clear_m)
        h[clear] = 0.0
        return h

    def create(self, client: int) -> int:
        """The ground body in ``client``."""
        if self.kind == "flat":
            return p.loadURDF(str(Path(pybullet_data.getDataPath()) / "plane.urdf"), physicsClientId=client)
        h = self.heights()
        rows, cols = h.shape
        shape = p.createCollisionShape(
            p.GEOM_HEIGHTFIELD, meshScale=[self.resolution_m, self.resolution_m, 1.0],
            heightfieldData=h.ravel().tolist(), numHeightfieldRows=cols, numHeightfieldColumns=rows, physicsClientId=client,
        )
        # PyBullet centres the heightfield on its height range: lift it so z = 0 is the ground's zero
        body = p.createMultiBody(0, shape, basePosition=[0.0, 0.0, 0.5 * (h.max() + h.min())], physicsClientId=client)
        p.changeVisualShape(body, -1, rgbaColor=[0.55, 0.6, 0.55, 1.0], physicsClientId=client)
        return body


BOX_MIN_KG = 1e-3  # [kg] a box payload's mass before it is picked up (PyBullet makes a massless body static)
MASSLESS_LINK_KG = 1e-6  # PyBullet mass [kg] of a URDF link without <inertial> (massless by the URDF spec)
MASSLESS_LINK_INERTIA = 1e-10  # its principal inertia [kg m^2]


def links_without_inertial(urdf_path: str | Path) -> tuple[str, ...]:
    """Names of the links of a URDF file that have no ``<inertial>`` element (massless by the URDF spec)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(str(urdf_path)).getroot()
    return tuple(str(link.get("name")) for link in root.findall("link") if link.find("inertial") is None)


def _matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> quaternion (x, y, z, w)."""
    q = pin.Quaternion(np.asarray(R, dtype=float))
    return np.array([q.x, q.y, q.z, q.w])


class HumanoidEnv:
    """A humanoid on flat ground in PyBullet, torque-controlled, Pinocchio conventions.

    Parameters
    ----------
    spec: the robot (`acmpc.robot.robot_preset("talos")`, ...).
    gui: ``p.GUI`` instead of ``p.DIRECT`` (needs a display).
    dt: time step [s] (1 kHz default).
    lateral_friction: ground friction coefficient (the robot links are 1.0;
      PyBullet multiplies the two).
    q0: initial Pinocchio configuration; default the spec's reference
      configuration ``q_ref`` (soles on z = 0) lifted by ``lift``.
    lift: [m] added to ``q0``'s base height when ``q0`` is None; None = the
      penetration of the robot's collision geometry into the ground at
      ``q_ref`` (Talos: the sole boxes reach 3 mm below the sole frames).
    self_collision: enable self collision (off by default).
    joint_damping: None keeps the URDF ``<dynamics damping>`` (Talos 0.5-1
      N m s/rad), a number overrides every joint's damping.
    check_mass: raise `ConfigError` if PyBullet's total mass differs from
      Pinocchio's by more than ``mass_tol`` [kg].  Links without
      ``<inertial>`` (massless in the URDF spec and in Pinocchio; PyBullet
      would give them 1 kg: G1, Romeo, A1) get `MASSLESS_LINK_KG` first.
    min_base_height: `fallen` threshold on the base height [m]; None = 0.6 q0[2].
    max_tilt: `fallen` threshold on the base tilt [rad].
    """

    def __init__(
        self,
        spec: RobotSpec,
        *,
        gui: bool = False,
        dt: float = 1e-3,
        lateral_friction: float = 1.0,
        q0: np.ndarray | None = None,
        lift: float | None = None,
        self_collision: bool = False,
        leg_collisions: bool = False,
        joint_damping: float | None = None,
        check_mass: bool = True,
        mass_tol: float = 1e-3,
        min_base_height: float | None = None,
        max_tilt: float = np.deg2rad(45.0),
        params: RobotParams | QuadrupedParams | None = None,
        terrain: Terrain | None = None,
    ):
        self.spec = spec
        self.dt = float(dt)
        self.quadruped = isinstance(spec, QuadrupedSpec)
        self.model = pin.buildModelFromUrdf(resolve_robot_path(spec.urdf), pin.JointModelFreeFlyer())
        self.data = self.model.createData()
        if params is None:
            params = load_quadruped(spec) if self.quadruped else load_robot(spec)
        self.params = params
        self.urdf_path = resolve_robot_path(spec.urdf)

        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise RuntimeError("cannot connect to PyBullet")
        self._connected = True
        try:
            c = self.client
            if gui:
                p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=c)
            p.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
            p.setTimeStep(self.dt, physicsClientId=c)

            self.terrain = terrain if terrain is not None else Terrain()
            self.plane = self.terrain.create(c)
            p.changeDynamics(self.plane, -1, lateralFriction=float(lateral_friction), physicsClientId=c)
            self.lateral_friction = float(lateral_friction)

            flags = p.URDF_USE_INERTIA_FROM_FILE
            if self_collision:
                flags |= p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS
            elif leg_collisions and not self.quadruped:
                flags |= p.URDF_USE_SELF_COLLISION  # every pair but the lower legs' is filtered out below
            try:
                self.robot = p.loadURDF(self.urdf_path, [0.0, 0.0, 1.0], flags=flags, physicsClientId=c)
            except p.error:  # meshes PyBullet does not find on its own: absolute names (`_load_urdf_resolved`)
                self.robot = _load_urdf_resolved(self.urdf_path, flags, c)

            # links and joints
            self.num_links = p.getNumJoints(self.robot, physicsClientId=c)
            self.base_link_name = p.getBodyInfo(self.robot, physicsClientId=c)[0].decode()
            self._link_index: dict[str, int] = {self.base_link_name: -1}
            self._link_name: dict[int, str] = {-1: self.base_link_name}
            self._parent: dict[int, int] = {}
            self._joint_type: dict[int, int] = {}
            movable, names, limits = [], [], []
            for j in range(self.num_links):
                info = p.getJointInfo(self.robot, j, physicsClientId=c)
                link = info[12].decode()
                self._link_index[link] = j
                self._link_name[j] = link
                self._parent[j] = info[16]
                self._joint_type[j] = info[2]
                if info[2] in _MOVABLE:
                    movable.append(j)
                    names.append(info[1].decode())
                    limits.append(info[10])
            self.joint_indices = np.array(movable, dtype=int)  # PyBullet order
            self._joint_indices_list = [int(j) for j in movable]

            dyn = p.getDynamicsInfo(self.robot, -1, physicsClientId=c)
            self.base_inertial_pos = np.array(dyn[3], dtype=float)
            self.base_inertial_orn = np.array(dyn[4], dtype=float)
            self.bridge = StateBridge(self.model, names, self.base_inertial_pos, self.base_inertial_orn)
            self.jmap = self.bridge.joints
            self.joint_names = self.jmap.pin_names  # Pinocchio v[6:] order

            # effort limits (URDF), Pinocchio order; 0 / missing = unlimited
            lim_pb = np.array(limits, dtype=float)
            lim = self.jmap.to_pinocchio(lim_pb)
            lim_pin = np.asarray(self.model.effortLimit[6:], dtype=float)
            if not np.allclose(lim, lim_pin, rtol=0.0, atol=1e-9):
                raise ConfigError("robot.urdf", "PyBullet and Pinocchio read different effort limits")
            self.effort_limit = np.where(lim > 0.0, lim, np.inf)

            # masses: a link without <inertial> is massless by the URDF spec (Pinocchio reads it so);
            # PyBullet gives it 1 kg and a unit inertia.  Such links are set to a negligible mass and
            # inertia (a Featherstone body needs a positive mass) when they are the root or hang on a
            # fixed joint (G1's sensor frames, Romeo's, A1's base); one on a moving joint keeps PyBullet's
            # 1 kg and the mass check below refuses the model.
            self.massless_links = tuple(
                name for name in links_without_inertial(self.urdf_path)
                if name in self._link_index
                and (self._link_index[name] == -1 or self._joint_type[self._link_index[name]] == p.JOINT_FIXED)
            )
            for name in self.massless_links:
                p.changeDynamics(self.robot, self._link_index[name], mass=MASSLESS_LINK_KG,
                                 localInertiaDiagonal=[MASSLESS_LINK_INERTIA] * 3, physicsClientId=c)
            self.link_masses = np.array(
                [p.getDynamicsInfo(self.robot, j, physicsClientId=c)[0] for j in range(-1, self.num_links)]
            )
            self.mass = float(self.link_masses.sum())
            self.pinocchio_mass = float(pin.computeTotalMass(self.model))
            if check_mass and abs(self.mass - self.pinocchio_mass) > mass_tol:
                raise ConfigError(
                    "robot.urdf",
                    f"PyBullet mass {self.mass:.4f} kg != Pinocchio mass {self.pinocchio_mass:.4f} kg "
                    f"({len(self.massless_links)} fixed links without <inertial> were made massless; "
                    "PyBullet gives one on a moving joint 1 kg): give every moving link an <inertial>",
                )

            # dynamics: no artificial body damping (PyBullet's default is 0.04), friction 1 on the
            # robot (PyBullet multiplies it by the plane's).  Separate calls: a changeDynamics call
            # that sets linear/angularDamping silently ignores lateralFriction (PyBullet 3.2.7).
            p.changeDynamics(self.robot, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
            for j in range(-1, self.num_links):
                p.changeDynamics(self.robot, j, lateralFriction=1.0, physicsClientId=c)
                if joint_damping is not None and j >= 0:
                    p.changeDynamics(self.robot, j, jointDamping=float(joint_damping), physicsClientId=c)
            bad = [j for j in range(-1, self.num_links)
                   if p.getDynamicsInfo(self.robot, j, physicsClientId=c)[1] != 1.0]
            if bad:
                raise RuntimeError(f"could not set the friction of links {bad}")
            # disable the default velocity motors
            p.setJointMotorControlArray(
                self.robot,
                self._joint_indices_list,
                p.VELOCITY_CONTROL,
                forces=[0.0] * len(self._joint_indices_list),
                physicsClientId=c,
            )

            # feet: the link carrying each sole frame's collision geometry, plus links fixed to it
            # the feet, in the planner's order: a humanoid's soles ("left", "right"), a quadruped's
            # point feet ("FL", "FR", "RL", "RR")
            if self.quadruped:
                self.sole_frames = {f.split("_")[0]: f for f in spec.foot_frames}
            else:
                self.sole_frames = {"left": spec.left_sole_frame, "right": spec.right_sole_frame}
            self.foot_names = tuple(self.sole_frames)
            self._sole_fid = {s: frame_id(self.model, f) for s, f in self.sole_frames.items()}
            self.foot_links: dict[str, tuple[int, ...]] = {}
            self.foot_link_names: dict[str, str] = {}
            for side, frame in self.sole_frames.items():
                root = self._rigid_root(self._pin_frame_link(frame))
                group = tuple(sorted(self._rigid_group(root)))
                self.foot_links[side] = group
                # the link of the group that carries collision geometry (the sole box), else the root
                carrier = next(
                    (l for l in group if p.getCollisionShapeData(self.robot, l, physicsClientId=c)), root
                )
                self.foot_link_names[side] = self._link_name[carrier]
            self._foot_of_link = {l: s for s, g in self.foot_links.items() for l in g}
            # a humanoid's lower legs: each foot's links and the two moving links above them (ankle, shank),
            # those with collision geometry; `leg_clearance` measures between the two sides
            self.lower_legs: dict[str, tuple[int, ...]] = {}
            if not self.quadruped:
                for side, group in self.foot_links.items():
                    links = set(group)
                    top = self._rigid_root(min(group))
                    for _ in range(LOWER_LEG_LINKS):  # up one moving link (with what is fixed to it) at a time
                        parent = self._parent.get(top, -1)
                        if parent < 0:
                            break
                        top = self._rigid_root(parent)
                        links |= self._rigid_group(top)
                    self.lower_legs[side] = tuple(sorted(l for l in links if l >= 0 and p.getCollisionShapeData(self.robot, l, physicsClientId=c)))
            if leg_collisions and not self_collision and len(self.lower_legs) == 2:  # point feet: nothing to do
                # collision groups instead of one filter per link pair (1800 calls, 0.4 s): a lower leg's mask
                # also holds the other leg's group; no robot link's mask holds its own groups
                left, right = set(self.lower_legs["left"]), set(self.lower_legs["right"])
                for i in range(-1, self.num_links):
                    group, mask = (_GROUP_LEFT_LEG, _MASK_WORLD | _GROUP_RIGHT_LEG) if i in left else (
                        (_GROUP_RIGHT_LEG, _MASK_WORLD | _GROUP_LEFT_LEG) if i in right else (_GROUP_ROBOT, _MASK_WORLD))
                    p.setCollisionFilterGroupMask(self.robot, i, group, mask, physicsClientId=c)

            # state
            self.time = 0.0
            self.step_count = 0
            self.step_wall_s = 0.0  # [s] wall time spent in p.stepSimulation
            self.tau = np.zeros(self.jmap.n)  # applied (clipped), Pinocchio order
            self._tau_pb: tuple[np.ndarray, list[float]] = (self.tau, [0.0] * self.jmap.n)  # (tau, in PyBullet order as a list)
            self.tau_cmd = np.zeros(self.jmap.n)
            self.clipped = np.zeros(self.jmap.n, dtype=bool)
            self.clip_counts = np.zeros(self.jmap.n, dtype=int)
            self._forces: dict[int, _ExternalForce] = {}
            self._next_force_id = 0
            self.payloads: list[BoxPayload] = []
            self._callbacks: list[Callable[["HumanoidEnv"], None]] = []
            self._contact_cache: tuple[int, list] | None = None
            self._com_estimate: np.ndarray | None = None
            self._render_scene: _RenderScene | None = None
            self.camera = dict(distance=3.0, yaw=35.0, pitch=-15.0, target_z=0.8, fov=60.0)
            if self.quadruped:  # a knee-high robot
                self.camera.update(distance=1.4, pitch=-20.0, target_z=0.25)

            if q0 is None:
                q0 = np.array(self.params.q_ref, dtype=float)
                if lift is None:
                    self.reset_state(q0)
                    lift = self._ground_penetration()
                q0[2] += float(lift)
            self.lift = float(lift) if lift is not None else 0.0
            self.q0 = np.array(q0, dtype=float)
            self.reset_state(self.q0)
            self.min_base_height = 0.6 * float(self.q0[2]) if min_base_height is None else float(min_base_height)
            self.max_tilt = float(max_tilt)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ links

    def link_index(self, link: str | int) -> int:
        """PyBullet link index of a URDF link name (the base link is -1)."""
        if isinstance(link, (int, np.integer)):
            if not -1 <= int(link) < self.num_links:
                raise ConfigError("sim.link", f"link index {link} out of range")
            return int(link)
        try:
            return self._link_index[link]
        except KeyError:
            raise ConfigError("sim.link", f"unknown link {link!r}") from None

    def link_name(self, index: int) -> str:
        return self._link_name[int(index)]

    def _pin_frame_link(self, frame: str) -> int:
        """PyBullet link of a Pinocchio frame: the link itself, or the child link of its joint."""
        if frame in self._link_index:
            return self._link_index[frame]
        if not self.model.existFrame(frame):
            raise ConfigError("robot.left_sole_frame", f"frame {frame!r} (a sole or foot frame) not in the model")
        jname = self.model.names[self.model.frames[frame_id(self.model, frame)].parentJoint]
        for j in range(self.num_links):
            if p.getJointInfo(self.robot, j, physicsClientId=self.client)[1].decode() == jname:
                return j
        raise ConfigError("robot.left_sole_frame", f"no PyBullet link for frame {frame!r} (a sole or foot frame)")

    def _rigid_root(self, link: int) -> int:
        while link >= 0 and self._joint_type[link] == p.JOINT_FIXED:
            link = self._parent[link]
        return link

    def _rigid_group(self, root: int) -> set[int]:
        group = {root}
        changed = True
        while changed:
            changed = False
            for j in range(self.num_links):
                if j not in group and self._joint_type[j] == p.JOINT_FIXED and self._parent[j] in group:
                    group.add(j)
                    changed = True
        return group

    def _ground_penetration(self) -> float:
        """How deep the robot's collision geometry reaches below the ground now [m] (>= 0)."""
        p.performCollisionDetection(physicsClientId=self.client)
        pts = p.getClosestPoints(self.robot, self.plane, 0.05, physicsClientId=self.client)
        if not pts:
            return 0.0
        return max(0.0, -min(pt[8] for pt in pts))

    # ------------------------------------------------------------------ state

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q, v)`` in Pinocchio's free-flyer convention."""
        c = self.client
        pos, orn = p.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        lin, ang = p.getBaseVelocity(self.robot, physicsClientId=c)
        js = p.getJointStates(self.robot, self._joint_indices_list, physicsClientId=c)
        jpv = np.array([s[:2] for s in js])  # (n, 2): position, velocity
        return self.bridge.pinocchio_state(pos, orn, lin, ang, jpv[:, 0], jpv[:, 1])

    def reset_state(self, q: np.ndarray, v: np.ndarray | None = None) -> None:
        """Teleport the robot to the Pinocchio state ``(q, v)`` (v None: at rest)."""
        s = self.bridge.pybullet_state(q, v)
        c = self.client
        p.resetBasePositionAndOrientation(self.robot, s.base_pos.tolist(), s.base_orn.tolist(), physicsClientId=c)
        p.resetBaseVelocity(self.robot, s.base_lin_vel.tolist(), s.base_ang_vel.tolist(), physicsClientId=c)
        for j, a, w in zip(self._joint_indices_list, s.joint_pos, s.joint_vel):
            p.resetJointState(self.robot, j, float(a), float(w), physicsClientId=c)
        self._contact_cache = None

    def shift_start(self, dxy: Sequence[float]) -> None:
        """Move the start configuration ``q0`` by ``dxy`` [m] (world x, y) and reset the robot to it at rest.

        For a controller whose plan puts the robot's feet elsewhere than the URDF's reference pose does
        (e.g. the soles' midpoint at the world origin); call it before adding payloads."""
        d = np.asarray(dxy, dtype=float)
        if d.shape != (2,) or not np.all(np.isfinite(d)):
            raise ValueError(f"dxy must be 2 finite numbers [m], got {dxy!r}")
        self.q0[:2] += d
        self.reset_state(self.q0)

    def com(self) -> np.ndarray:
        """Robot CoM [m], world (Pinocchio, from the current state; payloads excluded)."""
        q, _ = self.state()
        return np.array(pin.centerOfMass(self.model, self.data, q), dtype=float)

    def set_com_estimate(self, com: np.ndarray | None) -> None:
        """A CoM [m] (world) to use for ``com_offset_world`` forces until the next call.

        A controller that already computed the CoM passes it here, which saves
        a state read per step; None goes back to computing it every step.
        """
        self._com_estimate = None if com is None else np.array(com, dtype=float)

    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """URDF base frame ``(position (3,), rotation (3, 3))``, world."""
        q, _ = self.state()
        return q[0:3].copy(), quat_to_matrix(q[3:7])

    # ------------------------------------------------------------------ torques and stepping

    def set_torques(self, tau: Sequence[float]) -> np.ndarray:
        """Joint torques in Pinocchio ``v[6:]`` order, held until changed.

        Clipped to the URDF effort limits; returns the boolean mask (Pinocchio
        order) of the clipped joints (also in ``self.clipped``; per-joint
        counts of clipped calls in ``self.clip_counts``).  ``self.tau`` holds
        the applied torques, ``self.tau_cmd`` the requested ones.
        """
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (self.jmap.n,):
            raise ValueError(f"expected {self.jmap.n} torques, got shape {tau.shape}")
        if not np.all(np.isfinite(tau)):
            raise ValueError("non-finite torque")
        self.tau_cmd = tau.copy()
        self.tau = np.clip(tau, -self.effort_limit, self.effort_limit)
        self._tau_pb = (self.tau, self.jmap.to_pybullet(self.tau).tolist())
        self.clipped = np.abs(tau) > self.effort_limit
        self.clip_counts += self.clipped
        return self.clipped.copy()

    def clipped_joints(self) -> list[str]:
        """Names of the joints clipped by the last `set_torques`."""
        return [n for n, c in zip(self.joint_names, self.clipped) if c]

    def step(self, n: int = 1) -> None:
        """Advance ``n`` time steps (torques and external forces re-applied before each)."""
        c = self.client
        for _ in range(int(n)):
            if self._tau_pb[0] is not self.tau:  # self.tau replaced without set_torques
                self._tau_pb = (self.tau, self.jmap.to_pybullet(self.tau).tolist())
            p.setJointMotorControlArray(
                self.robot,
                self._joint_indices_list,
                p.TORQUE_CONTROL,
                forces=self._tau_pb[1],
                physicsClientId=c,
            )
            self._apply_external_forces()
            t0 = _time.perf_counter()
            p.stepSimulation(physicsClientId=c)
            self.step_wall_s += _time.perf_counter() - t0  # [s] wall time inside PyBullet's own stepping
            self.step_count += 1
            self.time = self.step_count * self.dt
            self._contact_cache = None
            for cb in self._callbacks:
                cb(self)

    def add_step_callback(self, fn: Callable[["HumanoidEnv"], None]) -> None:
        """Call ``fn(env)`` after every step (e.g. a `VideoRecorder`)."""
        self._callbacks.append(fn)

    def remove_step_callback(self, fn: Callable[["HumanoidEnv"], None]) -> None:
        self._callbacks.remove(fn)

    # ------------------------------------------------------------------ external forces

    def add_external_force(
        self,
        force_world: Sequence[float],
        link: str | int = -1,
        *,
        point_world: Sequence[float] | None = None,
        com_offset_world: Sequence[float] | None = None,
        offset_in_heading: bool = False,
        link_point: Sequence[float] | None = None,
        t_start: float = 0.0,
        duration: float = np.inf,
        fraction: Callable[[float], float] | None = None,
    ) -> int:
        """A constant world force on ``link``, applied every step in ``[t_start, t_start + duration)``,
        scaled by ``fraction(t)`` (t [s]; e.g. `acmpc.config.PayloadConfig.fraction_at`: a load picked up
        or put down) if given.

        Where it acts: ``point_world`` (a world point now, then fixed to the
        link and moving with it), or ``com_offset_world`` (the robot's current
        CoM plus this world offset, recomputed every step: e.g. (0.35, 0, 0)
        for a load 0.35 m ahead of the CoM; with ``offset_in_heading`` the offset is
        rotated by the robot's heading, the yaw of the root link's URDF frame, so
        the load stays ahead of a turning robot), or ``link_point`` (a point
        fixed in ``link``'s URDF frame, given in that frame), or none (the link's CoM).
        Returns a handle for `remove_external_force`.
        """
        if sum(x is not None for x in (point_world, com_offset_world, link_point)) > 1:
            raise ValueError("give at most one of point_world, com_offset_world, link_point")
        li = self.link_index(link)
        local = None
        if point_world is not None:
            pos, R = self._link_inertial_pose(li)
            local = R.T @ (np.asarray(point_world, dtype=float) - pos)
        elif link_point is not None:
            local = self._urdf_to_inertial(li, np.asarray(link_point, dtype=float).reshape(3))
        ef = _ExternalForce(
            force=np.array(force_world, dtype=float).reshape(3),
            link=li,
            local_point=local,
            com_offset=None if com_offset_world is None else np.array(com_offset_world, dtype=float).reshape(3),
            offset_in_heading=bool(offset_in_heading),
            t_start=float(t_start),
            t_end=float(t_start) + float(duration),
            fraction=fraction,
        )
        h = self._next_force_id
        self._next_force_id += 1
        self._forces[h] = ef
        return h

    def push(
        self,
        force: Sequence[float],
        link: str | int = -1,
        t_start: float = 0.0,
        duration: float = 0.1,
        point_world: Sequence[float] | None = None,
    ) -> int:
        """A timed push: ``force`` [N, world] on ``link`` during ``[t_start, t_start + duration)``."""
        return self.add_external_force(force, link, point_world=point_world, t_start=t_start, duration=duration)

    def retime_external_force(self, handle: int, t_start: float) -> None:
        """Move the force ``handle`` to start at ``t_start`` [s], keeping how long it lasts."""
        ef = self._forces[handle]
        ef.t_end, ef.t_start = float(t_start) + (ef.t_end - ef.t_start), float(t_start)

    def remove_external_force(self, handle: int) -> None:
        self._forces.pop(handle, None)

    def external_force_point(self, handle: int) -> np.ndarray:
        """Where the force ``handle`` acts now [m], world."""
        return self._force_point(self._forces[handle], None)

    def _link_inertial_pose(self, li: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.client
        if li == -1:
            pos, orn = p.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        else:
            ls = p.getLinkState(self.robot, li, computeForwardKinematics=1, physicsClientId=c)
            pos, orn = ls[0], ls[1]
        return np.array(pos, dtype=float), quat_to_matrix(orn)

    def _urdf_to_inertial(self, li: int, point: np.ndarray) -> np.ndarray:
        """A point given in link ``li``'s URDF frame, expressed in its inertial frame [m]."""
        if li == -1:  # the base: PyBullet reports the inertial frame; its pose in the URDF frame is fixed
            return quat_to_matrix(self.base_inertial_orn).T @ (point - self.base_inertial_pos)
        ls = p.getLinkState(self.robot, li, computeForwardKinematics=1, physicsClientId=self.client)
        R_in, R_fr = quat_to_matrix(ls[1]), quat_to_matrix(ls[5])
        return R_in.T @ (np.asarray(ls[4]) + R_fr @ point - np.asarray(ls[0]))

    def heading(self) -> float:
        """The robot's heading [rad]: yaw of the root link's URDF frame (Pinocchio's base)."""
        _, orn = p.getBasePositionAndOrientation(self.robot, physicsClientId=self.client)
        R = quat_to_matrix(orn) @ quat_to_matrix(self.base_inertial_orn).T
        return math.atan2(R[1, 0], R[0, 0])

    def _force_point(self, ef: _ExternalForce, com: np.ndarray | None) -> np.ndarray:
        if ef.com_offset is not None:
            offset = ef.com_offset
            if ef.offset_in_heading:
                offset = rot_z(self.heading()) @ offset
            return (self.com() if com is None else com) + offset
        pos, R = self._link_inertial_pose(ef.link)
        return pos if ef.local_point is None else pos + R @ ef.local_point

    def _apply_external_forces(self) -> None:
        if not self._forces:
            return
        t = self.time
        com = None
        for ef in self._forces.values():
            if not ef.t_start - 1e-12 <= t < ef.t_end - 1e-12:
                continue
            if ef.com_offset is not None and com is None:
                com = self._com_estimate if self._com_estimate is not None else self.com()
            point = self._force_point(ef, com)
            p.applyExternalForce(
                self.robot, ef.link, (ef.scale(t) * ef.force).tolist(), point.tolist(), p.WORLD_FRAME, physicsClientId=self.client
            )

    def external_force_total(self) -> np.ndarray:
        """Sum of the external forces active at the current time [N], world."""
        t = self.time
        tot = np.zeros(3)
        for ef in self._forces.values():
            if ef.t_start - 1e-12 <= t < ef.t_end - 1e-12:
                tot += ef.scale(t) * ef.force
        return tot

    # ------------------------------------------------------------------ payload box

    def add_box_payload(
        self,
        mass: float,
        size: Sequence[float] = (0.25, 0.35, 0.25),
        between: Sequence[str] | None = None,
        max_force: float = 1e6,
        rgba: Sequence[float] = (0.85, 0.55, 0.2, 1.0),
    ) -> BoxPayload:
        """A rigid box (``mass`` [kg], ``size`` full extents [m]) held by the links ``between``.

        Created at the midpoint of the links' URDF frames (default: the spec's
        hand frames), axes yawed with the base, moving with the hands, fixed to
        each link by a ``JOINT_FIXED`` constraint (``max_force`` [N]).  The box
        does not collide with the robot (it does with the ground).  It weighs at
        least `BOX_MIN_KG`: PyBullet makes a body of mass 0 static, and a static
        box welded to the hands would hold the robot in place.
        """
        mass = max(float(mass), BOX_MIN_KG)
        c = self.client
        links = tuple(self.spec.hand_frames if between is None else between)
        idx = [self.link_index(l) for l in links]
        if any(i < 0 for i in idx):
            raise ConfigError("payload.between", "the box cannot be attached to the base link")
        half = [0.5 * float(s) for s in size]
        states = [
            p.getLinkState(self.robot, i, computeLinkVelocity=1, computeForwardKinematics=1, physicsClientId=c)
            for i in idx
        ]
        frame_pos = [np.array(s[4]) for s in states]
        mid = np.mean(frame_pos, axis=0)
        _, R_base = self.base_pose()
        yaw = float(np.arctan2(R_base[1, 0], R_base[0, 0]))
        q_box = np.array([0.0, 0.0, np.sin(0.5 * yaw), np.cos(0.5 * yaw)])
        R_box = quat_to_matrix(q_box)
        # velocity: mean of the attachment frames' velocities
        vel = np.mean(
            [np.array(s[6]) + cross(np.array(s[7]), fp - np.array(s[0])) for s, fp in zip(states, frame_pos)], axis=0
        )
        ang = np.mean([np.array(s[7]) for s in states], axis=0)
        cs = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba), physicsClientId=c)
        body = p.createMultiBody(
            baseMass=float(mass),
            baseCollisionShapeIndex=cs,
            baseVisualShapeIndex=vs,
            basePosition=mid.tolist(),
            baseOrientation=q_box.tolist(),
            physicsClientId=c,
        )
        p.resetBaseVelocity(body, vel.tolist(), ang.tolist(), physicsClientId=c)
        p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)  # alone (see above)
        for j in range(-1, self.num_links):
            p.setCollisionFilterPair(self.robot, body, j, -1, 0, physicsClientId=c)
        cids = []
        for i, s, fp in zip(idx, states, frame_pos):
            com_pos, com_orn = np.array(s[0]), np.array(s[1])
            R_com = quat_to_matrix(com_orn)
            cid = p.createConstraint(
                parentBodyUniqueId=self.robot,
                parentLinkIndex=i,
                childBodyUniqueId=body,
                childLinkIndex=-1,
                jointType=p.JOINT_FIXED,
                jointAxis=[0.0, 0.0, 0.0],
                parentFramePosition=(R_com.T @ (fp - com_pos)).tolist(),
                childFramePosition=(R_box.T @ (fp - mid)).tolist(),
                parentFrameOrientation=quat_multiply(quat_conjugate(com_orn), q_box).tolist(),
                childFrameOrientation=[0.0, 0.0, 0.0, 1.0],
                physicsClientId=c,
            )
            p.changeConstraint(cid, maxForce=float(max_force), physicsClientId=c)
            cids.append(cid)
        payload = BoxPayload(body, float(mass), tuple(float(s) for s in size), links, tuple(cids))
        self.payloads.append(payload)
        self._contact_cache = None
        return payload

    def add_box_on_link(
        self,
        mass: float,
        size: Sequence[float],
        link: str | int,
        offset: Sequence[float] = (0.0, 0.0, 0.0),
        max_force: float = 1e6,
        rgba: Sequence[float] = (0.85, 0.55, 0.2, 1.0),
    ) -> BoxPayload:
        """A rigid box (``mass`` [kg], ``size`` full extents [m]) fixed on ``link`` (the base too),
        its centre at ``offset`` [m] in the link's URDF frame, its axes the link's: a load strapped
        on a quadruped's trunk.  It does not collide with the robot (it does with the ground).  At least
        `BOX_MIN_KG`, as in `add_box_payload` (a static box on the trunk would anchor the robot)."""
        mass = max(float(mass), BOX_MIN_KG)
        c = self.client
        li = self.link_index(link)
        p_in, R_in = self._link_inertial_pose(li)
        if li == -1:
            p_fr, R_fr = self.base_pose()
        else:
            ls = p.getLinkState(self.robot, li, computeForwardKinematics=1, physicsClientId=c)
            p_fr, R_fr = np.array(ls[4]), quat_to_matrix(ls[5])
        centre = p_fr + R_fr @ np.asarray(offset, dtype=float)
        q_box = _matrix_to_quat(R_fr)
        half = [0.5 * float(x) for x in size]
        cs = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba), physicsClientId=c)
        body = p.createMultiBody(baseMass=float(mass), baseCollisionShapeIndex=cs, baseVisualShapeIndex=vs,
                                 basePosition=centre.tolist(), baseOrientation=q_box.tolist(), physicsClientId=c)
        p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        for j in range(-1, self.num_links):
            p.setCollisionFilterPair(self.robot, body, j, -1, 0, physicsClientId=c)
        q_in = _matrix_to_quat(R_in)
        cid = p.createConstraint(
            parentBodyUniqueId=self.robot, parentLinkIndex=li, childBodyUniqueId=body, childLinkIndex=-1,
            jointType=p.JOINT_FIXED, jointAxis=[0.0, 0.0, 0.0],
            parentFramePosition=(R_in.T @ (centre - p_in)).tolist(), childFramePosition=[0.0, 0.0, 0.0],
            parentFrameOrientation=quat_multiply(quat_conjugate(q_in), q_box).tolist(),
            childFrameOrientation=[0.0, 0.0, 0.0, 1.0], physicsClientId=c,
        )
        p.changeConstraint(cid, maxForce=float(max_force), physicsClientId=c)
        payload = BoxPayload(body, float(mass), tuple(float(x) for x in size), (self.link_name(li),), (cid,))
        self.payloads.append(payload)
        self._contact_cache = None
        return payload

    def remove_payload(self, payload: BoxPayload) -> None:
        for cid in payload.constraints:
            p.removeConstraint(cid, physicsClientId=self.client)
        p.removeBody(payload.body, physicsClientId=self.client)
        self.payloads.remove(payload)
        self._contact_cache = None

    def payload_pose(self, payload: BoxPayload) -> tuple[np.ndarray, np.ndarray]:
        """Box ``(position (3,), quaternion xyzw (4,))``, world."""
        pos, orn = p.getBasePositionAndOrientation(payload.body, physicsClientId=self.client)
        return np.array(pos), np.array(orn)

    @property
    def payload_mass(self) -> float:
        return float(sum(pl.mass for pl in self.payloads))

    def set_payload_mass(self, payload: BoxPayload, mass: float) -> None:
        """Change a box's mass [kg] (its inertia scales with it).  PyBullet makes a body of mass 0 static, so a
        box is never lighter than `BOX_MIN_KG` (a box not picked up yet: its 1 g hangs in the hands)."""
        m = max(float(mass), BOX_MIN_KG)
        a, b, c = payload.size
        inertia = [m / 12.0 * (b * b + c * c), m / 12.0 * (a * a + c * c), m / 12.0 * (a * a + b * b)]
        p.changeDynamics(payload.body, -1, mass=m, localInertiaDiagonal=inertia, physicsClientId=self.client)
        payload.mass = m

    def schedule_payload_mass(self, payload: BoxPayload, mass: float, fraction: Callable[[float], float]) -> None:
        """Give a box ``mass`` [kg] times ``fraction(t)`` (e.g. `acmpc.config.PayloadConfig.fraction_at`: a load
        picked up), at least `BOX_MIN_KG`: its mass is set after every step for the next one."""

        def update(env: "HumanoidEnv") -> None:
            target = mass * fraction(env.time)
            if max(target, BOX_MIN_KG) != payload.mass:
                env.set_payload_mass(payload, target)

        self.set_payload_mass(payload, mass * fraction(self.time))
        self.add_step_callback(update)

    # ------------------------------------------------------------------ contacts

    def _robot_ground_contacts(self) -> list[tuple[int, np.ndarray, np.ndarray, float]]:
        """(link, point on ground, force on robot, normal force) of every robot-ground contact point."""
        if self._contact_cache is not None and self._contact_cache[0] == self.step_count:
            return self._contact_cache[1]
        robot, plane = self.robot, self.plane
        cps = [  # unfiltered: internal A/B order
            cp for cp in p.getContactPoints(physicsClientId=self.client)
            if (cp[1] == robot and cp[2] == plane) or (cp[1] == plane and cp[2] == robot)
        ]
        out = []
        if cps:
            # force on A: normal * normal_on_B + friction_1 * dir_1 + friction_2 * dir_2, all points at once
            mag = np.array([(cp[9], cp[10], cp[12]) for cp in cps])  # (k, 3)
            dirs = np.array([(cp[7], cp[11], cp[13]) for cp in cps])  # (k, 3 directions, 3)
            f_on_a = mag[:, 0:1] * dirs[:, 0] + mag[:, 1:2] * dirs[:, 1] + mag[:, 2:3] * dirs[:, 2]
            on_a = [cp[1] == robot for cp in cps]
            ground = np.array([cp[6] if a else cp[5] for cp, a in zip(cps, on_a)])  # the point on the ground
            for k, (cp, a) in enumerate(zip(cps, on_a)):
                out.append((int(cp[3] if a else cp[4]), ground[k], f_on_a[k] if a else -f_on_a[k], float(cp[9])))
        self._contact_cache = (self.step_count, out)
        return out

    @staticmethod
    def _pack(name: str, rows: list) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
        if rows:
            pts = np.array([r[1] for r in rows])
            fs = np.array([r[2] for r in rows])
            fn = np.array([r[3] for r in rows])
        else:
            pts, fs, fn = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        return name, pts, fs, fn

    def contact_forces(self, link: str | int) -> Contact:
        """Ground contact points and forces (on the robot, world) of one link."""
        li = self.link_index(link)
        rows = [r for r in self._robot_ground_contacts() if r[0] == li]
        return Contact(*self._pack(self.link_name(li), rows))

    def foot_contacts(self) -> dict[str, FootContact]:
        """Per foot ("left", "right"): ground contact points and forces on the robot, world.

        A foot is the link carrying the sole box (Talos ``leg_left_6_link``)
        plus the links rigidly fixed to it; ``torque`` is the moment about the
        spec's sole frame origin.
        """
        q, _ = self.state()
        pin.framesForwardKinematics(self.model, self.data, q)
        contacts = self._robot_ground_contacts()
        out = {}
        for side, group in self.foot_links.items():
            rows = [r for r in contacts if r[0] in group]
            name, pts, fs, fn = self._pack(self.foot_link_names[side], rows)
            sole = np.array(self.data.oMf[self._sole_fid[side]].translation)
            torque = cross(pts - sole, fs).sum(axis=0) if len(fs) else np.zeros(3)
            out[side] = FootContact(name, pts, fs, fn, side, self.sole_frames[side], sole, torque)
        return out

    def foot_wrenches(self) -> dict[str, np.ndarray]:
        """Per foot: (6,) world-axes wrench (force, moment about the sole frame origin) on the robot."""
        return {s: np.concatenate([c.total, c.torque]) for s, c in self.foot_contacts().items()}

    def leg_clearance(self, reach: float = 0.05) -> float | None:
        """Closest distance [m] between the two lower legs' collision geometry (negative: they interpenetrate,
        which this world allows: the robot is loaded without self-collision); ``reach`` when farther apart;
        None for a robot without two lower legs (point feet)."""
        if len(self.lower_legs) != 2:
            return None
        a, b = self.lower_legs.values()
        best = reach
        for la in a:
            for lb in b:
                for q in p.getClosestPoints(self.robot, self.robot, reach, la, lb, physicsClientId=self.client):
                    best = min(best, q[8])
        return float(best)

    def foot_forces(self) -> dict[str, np.ndarray]:
        """Total ground force on each foot [N], world."""
        contacts = self._robot_ground_contacts()
        return {
            side: sum((r[2] for r in contacts if r[0] in group), np.zeros(3))
            for side, group in self.foot_links.items()
        }

    def total_contact_force(self) -> np.ndarray:
        """Total ground force on the robot (all links) [N], world."""
        return sum((r[2] for r in self._robot_ground_contacts()), np.zeros(3))

    def ground_contact_links(self) -> set[str]:
        """Names of the robot links touching the ground."""
        return {self.link_name(r[0]) for r in self._robot_ground_contacts()}

    def non_foot_ground_contacts(self) -> set[str]:
        """Links other than the feet touching the ground (knees, hands, ... : a fall)."""
        return {self.link_name(r[0]) for r in self._robot_ground_contacts() if r[0] not in self._foot_of_link}

    # ------------------------------------------------------------------ falls

    def base_tilt(self) -> float:
        """Angle between the base z axis and the world z axis [rad]."""
        _, R = self.base_pose()
        return float(np.arccos(np.clip(R[2, 2], -1.0, 1.0)))

    def fallen(self) -> bool:
        """Base below ``min_base_height`` or tilted by more than ``max_tilt``."""
        pos, R = self.base_pose()
        tilt = float(np.arccos(np.clip(R[2, 2], -1.0, 1.0)))
        return bool(pos[2] < self.min_base_height or tilt > self.max_tilt)

    # ------------------------------------------------------------------ rendering

    def render_frame(self, width: int = 320, height: int = 240, meshes: str = "collision") -> np.ndarray:
        """An RGB image (height, width, 3) uint8: ER_TINY_RENDERER, no shadows, camera following the base.

        ``meshes="collision"`` (default) renders a copy of the robot whose
        visuals are its collision meshes (6x fewer triangles for Talos: about
        20 ms instead of 50 ms per 320x240 frame) in a separate, never-stepped
        PyBullet client, synchronised to the simulation at each frame, with
        the payload boxes and a red marker at each active external force;
        ``"visual"`` renders the simulation client itself (full meshes).
        """
        if meshes not in ("collision", "visual"):
            raise ValueError(f"meshes must be 'collision' or 'visual', got {meshes!r}")
        if meshes == "collision":
            if self._render_scene is None:
                self._render_scene = _RenderScene(self)
            self._render_scene.sync()
            client = self._render_scene.client
        else:
            client = self.client
        cam = self.camera
        pos, _ = p.getBasePositionAndOrientation(self.robot, physicsClientId=self.client)
        target = [pos[0], pos[1], cam["target_z"]]
        view = p.computeViewMatrixFromYawPitchRoll(
            target, cam["distance"], cam["yaw"], cam["pitch"], 0.0, 2, physicsClientId=client
        )
        proj = p.computeProjectionMatrixFOV(cam["fov"], width / height, 0.05, 20.0, physicsClientId=client)
        _, _, rgba, _, _ = p.getCameraImage(
            width,
            height,
            view,
            proj,
            shadow=0,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=client,
        )
        img = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
        return np.ascontiguousarray(img[:, :, :3])

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        scene = getattr(self, "_render_scene", None)
        if scene is not None:
            scene.close()
            self._render_scene = None
        if getattr(self, "_connected", False):
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass
            self._connected = False

    def __enter__(self) -> "HumanoidEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


class TalosEnv(HumanoidEnv):
    """`HumanoidEnv` with the Talos preset (``robot_preset("talos")``)."""

    def __init__(self, **kwargs):
        from acmpc.robot import robot_preset

        super().__init__(robot_preset("talos"), **kwargs)


# ---------------------------------------------------------------------------
# Render scene (a light copy of the world for headless images)
# ---------------------------------------------------------------------------


def resolve_mesh_uri(uri: str, urdf_path: str | Path) -> Path | None:
    """The file a URDF's mesh ``filename`` names, or None: ``package://<pkg>/<rest>`` is ``<dir>/<pkg>/<rest>`` for the
    first of `acmpc.robot.mesh_package_dirs` that has it (as Pinocchio looks it up); a relative name is relative to
    the URDF's folder."""
    from acmpc.robot import mesh_package_dirs

    if uri.startswith("file://"):
        uri = uri[len("file://"):]
    if not uri.startswith("package://"):
        path = Path(uri) if Path(uri).is_absolute() else Path(urdf_path).resolve().parent / uri
        return path if path.is_file() else None
    pkg, _, rest = uri[len("package://"):].partition("/")
    return next((d / pkg / rest for d in mesh_package_dirs(urdf_path) if (d / pkg / rest).is_file()), None)


def resolve_meshes(root, urdf_path: str | Path) -> list[str]:
    """Make every mesh filename of the URDF element tree ``root`` (read from ``urdf_path``) absolute
    (`resolve_mesh_uri`); return the names not found, which are left as they are."""
    missing = []
    for mesh in root.iter("mesh"):
        uri = mesh.get("filename", "")
        found = resolve_mesh_uri(uri, urdf_path)
        if found is None:
            missing.append(uri)
        else:
            mesh.set("filename", str(found))
    return missing


def _resolved_urdf_text(urdf_path: str | Path) -> tuple[str, list[str]]:
    """The URDF's text with every mesh filename made absolute (`resolve_meshes`), and the names not found."""
    import xml.etree.ElementTree as ET

    root = ET.parse(str(urdf_path)).getroot()
    missing = resolve_meshes(root, urdf_path)
    return ET.tostring(root, encoding="unicode"), missing


def _load_urdf_resolved(urdf_path: str, flags: int, client: int) -> int:
    """Load a URDF PyBullet could not load as it is (its meshes named by ``package://`` paths PyBullet does not find,
    e.g. a copy of an example-robot-data robot outside its install): from a copy whose mesh names are absolute.
    A mesh found nowhere is a ConfigError naming it."""
    import os
    import tempfile

    text, missing = _resolved_urdf_text(urdf_path)
    if missing:
        raise ConfigError("robot.urdf", f"{urdf_path}: PyBullet cannot load it: {len(missing)} mesh file(s) not found, "
                                        f"e.g. {missing[0]!r} (package://<pkg>/<rest> is looked up as <dir>/<pkg>/<rest> in "
                                        "example-robot-data's install and in the URDF's folder and each of its parents)")
    fd, path = tempfile.mkstemp(prefix="acmpc_robot_", suffix=".urdf")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        try:
            return p.loadURDF(path, [0.0, 0.0, 1.0], flags=flags, physicsClientId=client)
        except p.error as exc:
            raise ConfigError("robot.urdf", f"{urdf_path}: PyBullet cannot load it ({exc}), its meshes found") from None
    finally:
        os.unlink(path)


def _collision_as_visual_urdf(urdf_path: str) -> str:
    """URDF text whose visuals are the collision geometries (mesh names made absolute, `resolve_meshes`)."""
    import copy
    import xml.etree.ElementTree as ET

    root = ET.parse(urdf_path).getroot()
    for link in root.findall("link"):
        name = link.get("name", "")
        if "leg" in name or "arm" in name:
            rgba = "0.35 0.36 0.40 1"
        elif "gripper" in name or "wrist" in name:
            rgba = "0.85 0.55 0.20 1"
        else:
            rgba = "0.80 0.80 0.83 1"
        for vis in link.findall("visual"):
            link.remove(vis)
        for k, col in enumerate(link.findall("collision")):
            vis = copy.deepcopy(col)
            vis.tag = "visual"
            vis.attrib.pop("name", None)
            mat = ET.SubElement(vis, "material", {"name": f"m_{name}_{k}"})
            ET.SubElement(mat, "color", {"rgba": rgba})
            link.append(vis)
    resolve_meshes(root, urdf_path)  # the copy is read from a temporary file: no name may stay relative
    return ET.tostring(root, encoding="unicode")


class _RenderScene:
    """A never-stepped PyBullet client with the robot (collision meshes as visuals),
    a ground plane, the payload boxes and external-force markers, synchronised to
    an `HumanoidEnv` on demand."""

    def __init__(self, env: HumanoidEnv):
        import os
        import tempfile

        self.env = env
        self.client = p.connect(p.DIRECT)
        c = self.client
        text = _collision_as_visual_urdf(env.urdf_path)
        fd, path = tempfile.mkstemp(prefix="acmpc_render_", suffix=".urdf")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            self.robot = p.loadURDF(path, [0.0, 0.0, 1.0], flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        finally:
            os.unlink(path)
        if p.getNumJoints(self.robot, physicsClientId=c) != env.num_links:
            raise RuntimeError("render copy of the robot has a different link count")
        self.plane = env.terrain.create(c)  # the same ground (flat, or the same blocks)
        self.boxes: dict[int, int] = {}  # env payload body -> render body
        self.markers: list[int] = []
        self._marker_shape = p.createVisualShape(
            p.GEOM_SPHERE, radius=0.04, rgbaColor=[0.9, 0.1, 0.1, 1.0], physicsClientId=c
        )

    def sync(self) -> None:
        env, c, e = self.env, self.client, self.env.client
        pos, orn = p.getBasePositionAndOrientation(env.robot, physicsClientId=e)
        p.resetBasePositionAndOrientation(self.robot, pos, orn, physicsClientId=c)
        js = p.getJointStates(env.robot, env._joint_indices_list, physicsClientId=e)
        for j, s in zip(env._joint_indices_list, js):
            p.resetJointState(self.robot, j, s[0], 0.0, physicsClientId=c)
        # payload boxes
        live = {pl.body for pl in env.payloads}
        for body in list(self.boxes):
            if body not in live:
                p.removeBody(self.boxes.pop(body), physicsClientId=c)
        for pl in env.payloads:
            if pl.body not in self.boxes:
                half = [0.5 * s for s in pl.size]
                vs = p.createVisualShape(
                    p.GEOM_BOX, halfExtents=half, rgbaColor=[0.85, 0.55, 0.2, 1.0], physicsClientId=c
                )
                self.boxes[pl.body] = p.createMultiBody(0.0, -1, vs, [0.0, 0.0, 0.0], physicsClientId=c)
            bpos, born = p.getBasePositionAndOrientation(pl.body, physicsClientId=e)
            p.resetBasePositionAndOrientation(self.boxes[pl.body], bpos, born, physicsClientId=c)
        # external force markers
        t = env.time
        points = [
            env._force_point(ef, None)
            for ef in env._forces.values()
            if ef.t_start - 1e-12 <= t < ef.t_end - 1e-12
        ]
        while len(self.markers) < len(points):
            self.markers.append(p.createMultiBody(0.0, -1, self._marker_shape, [0, 0, -10], physicsClientId=c))
        for k, m in enumerate(self.markers):
            where = points[k].tolist() if k < len(points) else [0.0, 0.0, -10.0]
            p.resetBasePositionAndOrientation(m, where, [0, 0, 0, 1], physicsClientId=c)

    def close(self) -> None:
        try:
            p.disconnect(physicsClientId=self.client)
        except p.error:
            pass


# ---------------------------------------------------------------------------
# Video
# ---------------------------------------------------------------------------


class VideoRecorder:
    """Collects a frame every ``period`` [s] of simulated time; writes an animated GIF.

    ``VideoRecorder(env)`` captures a frame now and registers itself as a
    step callback of ``env`` (frames at t0, t0 + period, ...; ``attach=False``
    to call `capture` yourself).  ``render_ms`` lists the
    wall time of each frame [ms].
    """

    def __init__(
        self,
        env: HumanoidEnv,
        period: float = 0.05,
        width: int = 320,
        height: int = 240,
        attach: bool = True,
        max_frames: int | None = None,
    ):
        self.env = env
        self.period = float(period)
        self.width = int(width)
        self.height = int(height)
        self.max_frames = max_frames
        self.frames: list[np.ndarray] = []
        self.times: list[float] = []
        self.render_ms: list[float] = []
        self._next = env.time
        self._attached = False
        if attach:
            self.capture()
            self._next += self.period
            env.add_step_callback(self._on_step)
            self._attached = True

    def detach(self) -> None:
        """Stop recording on steps (frames kept)."""
        if self._attached:
            self.env.remove_step_callback(self._on_step)
            self._attached = False

    def _on_step(self, env: HumanoidEnv) -> None:
        if env.time + 1e-9 >= self._next:
            self.capture()
            while self._next <= env.time + 1e-9:
                self._next += self.period

    def capture(self) -> np.ndarray | None:
        if self.max_frames is not None and len(self.frames) >= self.max_frames:
            return None
        t0 = _time.perf_counter()
        img = self.env.render_frame(self.width, self.height)
        self.render_ms.append(1e3 * (_time.perf_counter() - t0))
        self.frames.append(img)
        self.times.append(self.env.time)
        return img

    def save(self, path: str | Path, speed: float = 1.0) -> Path:
        """Write the frames as an animated GIF (``speed`` 1 = real time); returns the path."""
        from PIL import Image

        if not self.frames:
            raise ValueError("no frames recorded")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        images = [Image.fromarray(f).convert("P", palette=Image.ADAPTIVE, colors=128) for f in self.frames]
        duration = max(20, int(round(1e3 * self.period / speed)))  # GIF delays are in 10 ms units
        images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0, optimize=False)
        return path
