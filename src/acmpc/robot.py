"""Robot parameters read from the URDF/SRDF through Pinocchio.

A `RobotSpec` (what a config gives) names the model files, the reference
configuration and the sole/hand frames; `load_robot` turns it into the
`RobotParams` the controller needs (mass, CoM height, sole corners, centroidal
inertia, ...).  Conventions: SI units, world frame z up, gravity -9.81 z;
Pinocchio configuration order with a free-flyer root
``q = (base xyz [m], base quaternion xyzw, joints [rad])``.

Model files come from the ``example-robot-data`` package (cmeel layout:
``<site-packages>/cmeel.prefix/share/example-robot-data/robots``).  This
module does not import pybullet.
"""

from __future__ import annotations

import dataclasses

import importlib.metadata
import os
import sysconfig
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from acmpc.exceptions import ConfigError

__all__ = [
    "RobotSpec",
    "SoleGeometry",
    "RobotParams",
    "robot_preset",
    "robot_names",
    "robots_dir",
    "resolve_robot_path",
    "load_pinocchio_model",
    "load_robot",
    "centroidal_state",
    "QuadrupedSpec",
    "QuadrupedParams",
    "quadruped_preset",
    "is_quadruped",
    "quadruped_names",
    "load_quadruped",
]

_ERD = "example-robot-data"
_FLAT_TOL = 1e-3  # [m] max height of a sole corner above/below z = 0 at q_ref


# ---------------------------------------------------------------------------
# Specs and presets
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RobotSpec:
    """What a config gives about the robot (immutable).

    urdf / srdf: paths relative to example-robot-data's ``robots/`` dir, or absolute.
    reference_configuration: SRDF name (e.g. ``half_sitting``); None = neutral config.
    joint_overrides: ((joint name, angle [rad]), ...) applied after the reference.
    sole_offset: [m] sole frame -> sole plane centre, in the sole frame.
    sole_half_extents: (half length x, half width y) [m]; None = from the URDF
      collision geometry of the sole's body (box bottom face, or the bounding
      rectangle of the spheres' lowest points), about the sole centre.
    hand_frames: (left, right) hand/gripper frame names.
    """

    name: str
    urdf: str
    srdf: str | None
    reference_configuration: str | None
    joint_overrides: tuple[tuple[str, float], ...]
    left_sole_frame: str
    right_sole_frame: str
    sole_offset: tuple[float, float, float]
    sole_half_extents: tuple[float, float] | None
    hand_frames: tuple[str, str]


_PRESETS: dict[str, RobotSpec] = {
    "talos": RobotSpec(
        name="talos",
        urdf="talos_data/robots/talos_reduced_box.urdf",
        srdf="talos_data/srdf/talos.srdf",
        reference_configuration="half_sitting",
        # half_sitting has both ankles rolled by -0.0017 rad (corners +-0.1 mm
        # off the ground); zeroing the ankle roll makes the soles exactly flat
        joint_overrides=(("leg_left_6_joint", 0.0), ("leg_right_6_joint", 0.0)),
        left_sole_frame="left_sole_link",
        right_sole_frame="right_sole_link",
        sole_offset=(0.0, 0.0, 0.0),
        sole_half_extents=None,  # box 0.21 x 0.13 -> (0.105, 0.065)
        hand_frames=("gripper_left_base_link", "gripper_right_base_link"),
    ),
    "g1": RobotSpec(
        name="g1",
        urdf="g1_description/urdf/g1_29dof_rev_1_0.urdf",
        srdf=None,
        reference_configuration=None,
        # knee bend with the feet kept flat (hip + knee + ankle pitch = 0)
        joint_overrides=(
            ("left_hip_pitch_joint", -0.20),
            ("left_knee_joint", 0.42),
            ("left_ankle_pitch_joint", -0.22),
            ("right_hip_pitch_joint", -0.20),
            ("right_knee_joint", 0.42),
            ("right_ankle_pitch_joint", -0.22),
            ("left_shoulder_roll_joint", 0.15),
            ("right_shoulder_roll_joint", -0.15),
        ),
        left_sole_frame="left_ankle_roll_link",
        right_sole_frame="right_ankle_roll_link",
        # 4 contact spheres r = 5 mm centred at x in {-0.05, 0.12}, z = -0.03:
        # lowest points x -0.05..0.12 (centre 0.035), z = -0.035
        sole_offset=(0.035, 0.0, -0.035),
        sole_half_extents=None,  # -> (0.085, 0.03)
        hand_frames=("left_rubber_hand", "right_rubber_hand"),
    ),
}


def robot_names() -> tuple[str, ...]:
    """Names accepted by `robot_preset`."""
    return tuple(_PRESETS)


def robot_spec(cfg) -> RobotSpec:
    """The `RobotSpec` of a `acmpc.config.RobotConfig`: its preset with the fields the config sets.

    A name that is not a preset needs ``robot.urdf``, ``robot.left_sole_frame``,
    ``robot.right_sole_frame``, ``robot.left_hand_frame`` and ``robot.right_hand_frame``.
    """
    _refuse_fields(cfg, ("foot_radius", "foot_sphere_centre", "trunk_frame"), "point-foot robots (robot.foot_frames)", "a robot with soles")
    base = _PRESETS.get(cfg.name)
    if base is None:
        missing = [k for k in ("urdf", "left_sole_frame", "right_sole_frame", "left_hand_frame", "right_hand_frame") if not getattr(cfg, k)]
        if missing:
            raise ConfigError(
                "robot.name",
                f"{cfg.name!r} is not a preset ({', '.join(_PRESETS)}; quadrupeds: {', '.join(_QUADRUPEDS)}); "
                f"a legged robot of your own also needs robot.{', robot.'.join(missing)} "
                "(or, for point feet, robot.urdf and robot.foot_frames)",
            )
        base = RobotSpec(name=cfg.name, urdf=cfg.urdf, srdf=None, reference_configuration=None, joint_overrides=(),
                         left_sole_frame=cfg.left_sole_frame, right_sole_frame=cfg.right_sole_frame, sole_offset=(0.0, 0.0, 0.0),
                         sole_half_extents=None, hand_frames=(cfg.left_hand_frame, cfg.right_hand_frame))
    changes: dict = {"name": cfg.name}
    for key in ("urdf", "left_sole_frame", "right_sole_frame"):
        if getattr(cfg, key):
            changes[key] = getattr(cfg, key)
    if cfg.srdf:
        changes["srdf"] = cfg.srdf
    if cfg.reference_configuration:
        changes["reference_configuration"] = cfg.reference_configuration
    if cfg.joint_overrides:
        changes["joint_overrides"] = tuple((str(k), float(v)) for k, v in cfg.joint_overrides.items())
    if cfg.sole_offset is not None:
        changes["sole_offset"] = tuple(float(x) for x in cfg.sole_offset)
    if cfg.sole_half_extents is not None:
        changes["sole_half_extents"] = tuple(float(x) for x in cfg.sole_half_extents)
    if cfg.left_hand_frame or cfg.right_hand_frame:
        changes["hand_frames"] = (cfg.left_hand_frame or base.hand_frames[0], cfg.right_hand_frame or base.hand_frames[1])
    return dataclasses.replace(base, **changes)


def robot_preset(name: str) -> RobotSpec:
    """The built-in `RobotSpec` called ``name`` ("talos", "g1")."""
    try:
        return _PRESETS[name]
    except (KeyError, TypeError):
        raise ConfigError(
            "robot.name", f"unknown robot {name!r}; allowed: {', '.join(_PRESETS)}"
        ) from None


# ---------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------


def _share_dir() -> Path:
    """``.../share`` holding ``example-robot-data`` (the URDF ``package://`` root)."""
    candidates: list[Path] = []
    try:
        dist = importlib.metadata.distribution(_ERD)
        candidates.append(Path(str(dist.locate_file("cmeel.prefix/share"))))
    except importlib.metadata.PackageNotFoundError:
        pass
    for key in ("purelib", "platlib"):
        candidates.append(Path(sysconfig.get_paths()[key]) / "cmeel.prefix" / "share")
    for env in ("CMAKE_PREFIX_PATH", "AMENT_PREFIX_PATH"):
        for prefix in os.environ.get(env, "").split(os.pathsep):
            if prefix:
                candidates.append(Path(prefix) / "share")
    for cand in candidates:
        if (cand / _ERD / "robots").is_dir():
            return cand
    raise ConfigError(
        "robot.urdf",
        "cannot find example-robot-data (looked in: "
        + ", ".join(str(c) for c in candidates)
        + "); install the example-robot-data package",
    )


def robots_dir() -> Path:
    """example-robot-data's ``robots/`` directory."""
    return _share_dir() / _ERD / "robots"


def resolve_robot_path(path: str, field: str = "robot.urdf") -> str:
    """Absolute path of ``path`` (absolute, or relative to `robots_dir`); must exist."""
    p = Path(path)
    if not p.is_absolute():
        p = robots_dir() / p
    if p.is_dir():
        raise ConfigError(field, f"{str(p)!r} is a directory, not a file (from {path!r})")
    if not p.is_file():
        raise ConfigError(field, f"file not found: {str(p)!r} (from {path!r})")
    return str(p)


def load_pinocchio_model(spec: RobotSpec) -> pin.Model:
    """Pinocchio model of ``spec.urdf`` with a free-flyer root joint (no caching)."""
    return _free_flyer_model(spec.urdf)


def _free_flyer_model(urdf: str) -> pin.Model:
    """Pinocchio model of ``urdf`` (`resolve_robot_path`) with a free-flyer root; ConfigError naming robot.urdf if it
    is not a URDF Pinocchio reads."""
    path = resolve_robot_path(urdf)
    try:
        return pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer())
    except (ValueError, RuntimeError) as exc:  # pinocchio: not a URDF, or one it cannot parse
        raise ConfigError("robot.urdf", f"{path} is not a URDF model Pinocchio can read ({exc})") from None


def mesh_package_dirs(urdf_path: str | Path) -> list[Path]:
    """Where a URDF's ``package://<pkg>/<rest>`` mesh is looked for, as ``<dir>/<pkg>/<rest>``, in order: the folder
    holding example-robot-data (its robots), then the URDF's folder and each of its parents (a robot in a ROS package
    of its own, ``<ws>/src/<pkg>/urdf/robot.urdf``, or a copied preset beside an ``example-robot-data`` folder)."""
    base = Path(urdf_path).resolve().parent
    return [_share_dir(), base, *base.parents]


def _load_collision_model(urdf: str, model: pin.Model) -> pin.GeometryModel:
    """The collision geometry of ``urdf`` (a `RobotSpec` / `QuadrupedSpec` path) for ``model``."""
    path = resolve_robot_path(urdf)
    return pin.buildGeomFromUrdf(model, path, pin.COLLISION, package_dirs=[str(d) for d in mesh_package_dirs(path)])


# ---------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SoleGeometry:
    """One foot's rectangular sole.

    corners: (4, 3) [m] corner offsets r_j in the sole frame, including
      ``sole_offset``; order (+x,+y), (+x,-y), (-x,-y), (-x,+y).
    half_extents: (half length x, half width y) [m].
    """

    frame: str
    corners: np.ndarray
    half_extents: tuple[float, float]


@dataclass(frozen=True, eq=False)
class RobotParams:
    """Robot parameters at the reference configuration (feet flat on z = 0).

    mass [kg]; com_height [m] above the sole plane; com_offset (2,) [m] CoM
    minus the midpoint of the sole centres, heading frame; foot_spacing [m]
    lateral distance between the sole centres; inertia (3,3) [kg m^2]
    centroidal composite inertia about the CoM, world axes; hands_offset (3,)
    [m] hands midpoint minus CoM, heading frame; q_ref Pinocchio
    configuration with the sole plane at z = 0.  The heading frame is the
    world frame yawed by the mean yaw of the soles.
    """

    name: str
    mass: float
    com_height: float
    com_offset: np.ndarray
    foot_spacing: float
    inertia: np.ndarray
    left: SoleGeometry
    right: SoleGeometry
    hands_offset: np.ndarray
    q_ref: np.ndarray
    spec: RobotSpec


# ---------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------


def frame_id(model: pin.Model, name: str) -> int:
    """Pinocchio frame id of ``name``: a URDF link's own (BODY) frame when a fixed joint of the same name
    gives the model a second frame called ``name`` (B1-Z1's ``gripperStator``), else the one frame."""
    if model.existFrame(name, pin.FrameType.BODY):
        return model.getFrameId(name, pin.FrameType.BODY)
    return model.getFrameId(name)


def _frame_id(model: pin.Model, name: str, field: str) -> int:
    if not model.existFrame(name):
        raise ConfigError(field, f"frame {name!r} not in the model")
    return frame_id(model, name)


def _srdf_configuration(model: pin.Model, srdf: str | None, name: str | None) -> np.ndarray:
    """The configuration ``name`` (an SRDF group state) of ``srdf``; the neutral one when both are None."""
    if srdf is None:
        if name is not None:
            raise ConfigError("robot.reference_configuration", f"{name!r} given but robot.srdf is None")
        return pin.neutral(model)
    path = resolve_robot_path(srdf, "robot.srdf")
    if not path.endswith(".srdf"):
        raise ConfigError("robot.srdf", f"expected an .srdf file (the robot's semantic description), got {path}")
    try:
        pin.loadReferenceConfigurations(model, path, False)
    except (ValueError, RuntimeError) as exc:
        raise ConfigError("robot.srdf", f"{path} is not an SRDF Pinocchio can read ({exc})") from None
    names = [entry.key() for entry in model.referenceConfigurations]
    if name is None:
        raise ConfigError("robot.reference_configuration",
                          f"robot.srdf given without the group state to start from; allowed: {', '.join(names) or '(none in the SRDF)'}")
    if name not in names:
        raise ConfigError("robot.reference_configuration", f"{name!r} not in the SRDF; allowed: {', '.join(names)}")
    return np.array(model.referenceConfigurations[name], dtype=float)


def _reference_q(spec: RobotSpec, model: pin.Model) -> np.ndarray:
    """Reference configuration (before the base height is fixed)."""
    q = _srdf_configuration(model, spec.srdf, spec.reference_configuration) if spec.reference_configuration is not None \
        else pin.neutral(model)
    for joint, angle in spec.joint_overrides:
        if not model.existJointName(joint):
            raise ConfigError("robot.joint_overrides", f"joint {joint!r} not in the model")
        jid = model.getJointId(joint)
        if model.joints[jid].nq != 1:
            raise ConfigError("robot.joint_overrides", f"joint {joint!r} is not a 1-DoF joint")
        i = model.joints[jid].idx_q
        lo, hi = model.lowerPositionLimit[i], model.upperPositionLimit[i]
        if not lo <= angle <= hi:
            raise ConfigError(
                "robot.joint_overrides",
                f"{joint} = {angle} rad outside its limits [{lo}, {hi}]",
            )
        q[i] = float(angle)
    return q


def _footprint_from_collision(
    spec: RobotSpec, model: pin.Model, geom: pin.GeometryModel, frame_id: int, field: str
) -> tuple[float, float]:
    """Half extents of the sole rectangle from the collision boxes/spheres of the sole's body.

    Points are expressed in the sole frame; the rectangle is the bounding
    rectangle of the lowest points (box bottom face corners, sphere bottoms),
    and must be centred on ``sole_offset`` (x, y) to within 1 mm.
    """
    frame = model.frames[frame_id]
    pts: list[np.ndarray] = []
    for go in geom.geometryObjects:
        if go.parentJoint != frame.parentJoint:
            continue
        M = frame.placement.actInv(go.placement)  # geometry in the sole frame
        g = go.geometry
        kind = type(g).__name__
        if kind == "Box":
            h = np.asarray(g.halfSide, dtype=float)
            local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
            world = (M.rotation @ local.T).T + M.translation
            zmin = world[:, 2].min()
            pts.extend(world[world[:, 2] < zmin + 1e-9])
        elif kind == "Sphere":
            pts.append(M.translation - np.array([0.0, 0.0, float(g.radius)]))
    if not pts:
        raise ConfigError(
            field,
            f"no box/sphere collision geometry on the body of frame {frame.name!r}; "
            "give robot.sole_half_extents",
        )
    p = np.array(pts)
    lo, hi = p[:, :2].min(axis=0), p[:, :2].max(axis=0)
    centre = 0.5 * (lo + hi)
    off = np.asarray(spec.sole_offset[:2], dtype=float)
    if np.any(np.abs(centre - off) > 1e-3):
        raise ConfigError(
            "robot.sole_offset",
            f"collision footprint of {frame.name!r} is centred at {centre.tolist()} (sole frame), "
            f"sole_offset gives {off.tolist()}",
        )
    half = np.round(np.minimum(hi - off, off - lo), 12)
    return float(half[0]), float(half[1])


def _corners(offset: np.ndarray, half: tuple[float, float]) -> np.ndarray:
    ax, ay = half
    signs = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    c = np.zeros((4, 3))
    c[:, 0] = signs[:, 0] * ax
    c[:, 1] = signs[:, 1] * ay
    return c + offset


def _yaw_matrix(yaw: float) -> np.ndarray:
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])


def load_robot(spec: RobotSpec) -> RobotParams:
    """Read `RobotParams` of ``spec`` from its URDF/SRDF (reference config, feet on z = 0)."""
    model = load_pinocchio_model(spec)
    data = model.createData()
    fid = {
        "left": _frame_id(model, spec.left_sole_frame, "robot.left_sole_frame"),
        "right": _frame_id(model, spec.right_sole_frame, "robot.right_sole_frame"),
    }
    hand_ids = [_frame_id(model, h, f"robot.{side}_hand_frame") for h, side in zip(spec.hand_frames, ("left", "right"))]
    offset = np.asarray(spec.sole_offset, dtype=float)
    if offset.shape != (3,):
        raise ConfigError("robot.sole_offset", f"expected 3 numbers, got {spec.sole_offset!r}")

    # sole rectangles
    soles: dict[str, SoleGeometry] = {}
    geom = None
    for side, f in fid.items():
        if spec.sole_half_extents is None:
            if geom is None:
                geom = _load_collision_model(spec.urdf, model)
            half = _footprint_from_collision(spec, model, geom, f, "robot.sole_half_extents")
        else:
            half = tuple(float(h) for h in spec.sole_half_extents)
            if len(half) != 2 or min(half) <= 0.0:
                raise ConfigError(
                    "robot.sole_half_extents", f"expected 2 positive numbers, got {spec.sole_half_extents!r}"
                )
        soles[side] = SoleGeometry(model.frames[f].name, _frozen(_corners(offset, half)), half)  # type: ignore[arg-type]

    # reference configuration, base height so that the sole plane is z = 0
    q = _reference_q(spec, model)
    pin.framesForwardKinematics(model, data, q)
    centres = np.array([data.oMf[f].act(offset) for f in fid.values()])
    q[2] -= centres[:, 2].mean()
    pin.framesForwardKinematics(model, data, q)
    for side, f in fid.items():
        M = data.oMf[f]
        zc = np.array([M.act(r)[2] for r in soles[side].corners])
        if np.abs(zc).max() > _FLAT_TOL:
            raise ConfigError(
                "robot.reference_configuration",
                f"{side} sole is not flat on z = 0 at the reference configuration: corner heights {zc.tolist()} m",
            )
    centres = np.array([data.oMf[f].act(offset) for f in fid.values()])
    mid = centres.mean(axis=0)

    # heading frame: mean sole yaw
    xaxes = sum(data.oMf[f].rotation[:, 0] for f in fid.values())
    R_h = _yaw_matrix(float(np.arctan2(xaxes[1], xaxes[0])))

    mass = float(pin.computeTotalMass(model))
    com = np.array(pin.centerOfMass(model, data, q), dtype=float)
    pin.ccrba(model, data, q, np.zeros(model.nv))
    inertia = np.array(data.Ig.inertia, dtype=float)
    hands = np.mean([data.oMf[h].translation for h in hand_ids], axis=0)

    return RobotParams(
        name=spec.name,
        mass=mass,
        com_height=float(com[2] - mid[2]),
        com_offset=_frozen((R_h.T @ (com - mid))[:2]),
        foot_spacing=float(abs((R_h.T @ (centres[0] - centres[1]))[1])),
        inertia=_frozen(inertia),
        left=soles["left"],
        right=soles["right"],
        hands_offset=_frozen(R_h.T @ (hands - com)),
        q_ref=_frozen(q),
        spec=spec,
    )


def centroidal_state(model: pin.Model, data: pin.Data, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Measured state x = (c [m], h_l [kg m/s], h_w [kg m^2/s]) in R^9, world frame.

    From `pinocchio.computeCentroidalMomentum`; h_w is about the CoM.  Updates
    ``data`` (kinematics, ``data.com[0]``, ``data.hg``).
    """
    hg = pin.computeCentroidalMomentum(model, data, q, v)
    x = np.empty(9)
    x[0:3] = data.com[0]
    x[3:6] = hg.linear
    x[6:9] = hg.angular
    return x


# ---------------------------------------------------------------------------
# Point-foot robots (quadrupeds)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class QuadrupedSpec:
    """A point-foot robot from its URDF (immutable).

    foot_frames: the feet in the planner's order (front-left, front-right, rear-left, rear-right);
    foot_radius [m]: the foot sphere's radius; foot_centres: ((x, y, z) [m], ...) each foot sphere's
    centre in its foot frame (zeros: centred on the frame).  A foot touches the ground at the bottom of
    its sphere: frame origin + R_frame centre - radius e_z (world); stance: ((joint, angle [rad]), ...) applied to the
    standing configuration, which is ``reference_configuration`` of ``srdf`` (an SRDF group state) or,
    when that is None, the URDF's neutral one (the base height is then set so the feet touch z = 0);
    trunk_frame: the body the payload sits on.
    """

    name: str
    urdf: str
    foot_frames: tuple[str, ...]
    foot_radius: float
    stance: tuple[tuple[str, float], ...]
    trunk_frame: str
    srdf: str | None = None
    reference_configuration: str | None = None
    foot_centres: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),) * 4


def _stance(thigh: float, calf: float) -> tuple[tuple[str, float], ...]:
    return tuple((f"{leg}_{j}_joint", a) for leg in ("FL", "FR", "RL", "RR") for j, a in (("hip", 0.0), ("thigh", thigh), ("calf", calf)))


_QUADRUPEDS: dict[str, QuadrupedSpec] = {
    # Unitree's predecessor of Aliengo (the paper's robot): 25.4 kg in the URDF; a fairly straight stance
    # (thigh 0.5, calf -1.0 rad): with 0.67 / -1.3 the 55 N m knees saturated under an 18 kg load
    "laikago": QuadrupedSpec("laikago", "laikago_description/urdf/laikago.urdf", ("FL_foot", "FR_foot", "RL_foot", "RR_foot"),
                             0.0265, _stance(0.5, -1.0), "trunk"),
    # Go2: 16.1 kg; the feet are meshes in the URDF: 0.0248 m is how far PyBullet finds their lowest point below the foot frame
    "go2": QuadrupedSpec("go2", "go2_description/urdf/go2.urdf", ("FL_foot", "FR_foot", "RL_foot", "RR_foot"),
                         0.0248, _stance(0.9, -1.8), "base"),
}


def quadruped_names() -> tuple[str, ...]:
    return tuple(_QUADRUPEDS)


def quadruped_preset(name: str) -> QuadrupedSpec:
    """The built-in `QuadrupedSpec` called ``name`` ("laikago", "go2")."""
    try:
        return _QUADRUPEDS[name]
    except (KeyError, TypeError):
        raise ConfigError("robot.name", f"unknown quadruped {name!r}; allowed: {', '.join(_QUADRUPEDS)}") from None


def _refuse_fields(cfg, fields: tuple[str, ...], used_by: str, robot: str) -> None:
    """A `ConfigError` naming the first of ``fields`` the config sets: it does nothing for this kind of robot."""
    for name in fields:
        v = getattr(cfg, name)
        if v not in ("", None, (), {}):
            raise ConfigError(f"robot.{name}", f"only for {used_by}; {cfg.name!r} is {robot}: remove it")


def is_quadruped(cfg) -> bool:
    """Whether a `acmpc.config.RobotConfig` describes a point-foot robot: a quadruped preset, or ``foot_frames`` given."""
    return cfg.name in _QUADRUPEDS or bool(cfg.foot_frames)


def quadruped_spec(cfg) -> QuadrupedSpec:
    """The `QuadrupedSpec` of a `acmpc.config.RobotConfig` (see `is_quadruped`).

    A preset (``cfg.name``) with the fields the config sets: ``urdf``, ``foot_frames``, ``foot_radius``,
    ``trunk_frame``, and ``joint_overrides`` ({joint: angle [rad]}) applied to its standing configuration
    (e.g. a straighter stance for heavy loads; the joints must be the preset's stance joints).  A robot of
    your own (a name that is not a preset) needs ``urdf`` and ``foot_frames``; its standing configuration is
    the SRDF group state ``reference_configuration`` of ``srdf`` (or the URDF's neutral one) with
    ``joint_overrides`` applied, ``foot_radius`` and the spheres' centres (``foot_sphere_centre``) default
    to the collision sphere around each foot frame in the URDF, and ``trunk_frame`` to the URDF's root link.
    Fields only robots with soles use are refused by name."""
    _refuse_fields(cfg, ("left_sole_frame", "right_sole_frame", "sole_offset", "sole_half_extents", "left_hand_frame", "right_hand_frame"),
                   "robots with soles", "a point-foot robot")
    if cfg.name in _QUADRUPEDS:
        spec = quadruped_preset(cfg.name)
        if cfg.joint_overrides:
            stance = dict(spec.stance)
            unknown = sorted(set(cfg.joint_overrides) - set(stance))
            if unknown:
                raise ConfigError("robot.joint_overrides", f"{', '.join(map(repr, unknown))} not a stance joint of {cfg.name}; allowed: {', '.join(stance)}")
            stance.update({str(k): float(v) for k, v in cfg.joint_overrides.items()})
            spec = dataclasses.replace(spec, stance=tuple(stance.items()))
        changes = {k: getattr(cfg, k) for k in ("urdf", "trunk_frame", "srdf", "reference_configuration") if getattr(cfg, k)}
        if cfg.foot_frames:
            changes["foot_frames"] = tuple(cfg.foot_frames)
        if cfg.foot_radius is not None:
            changes["foot_radius"] = float(cfg.foot_radius)
        if cfg.foot_sphere_centre is not None:
            changes["foot_centres"] = (tuple(float(x) for x in cfg.foot_sphere_centre),) * 4
        return dataclasses.replace(spec, **changes) if changes else spec
    if not cfg.urdf:
        raise ConfigError("robot.urdf", f"{cfg.name!r} is not a preset (quadrupeds: {', '.join(_QUADRUPEDS)}): "
                                        "a point-foot robot of your own needs its URDF")
    model = _free_flyer_model(cfg.urdf)
    for f in cfg.foot_frames:
        _frame_id(model, f, "robot.foot_frames")
    trunk = cfg.trunk_frame or model.frames[_root_body_frame(model)].name
    _frame_id(model, trunk, "robot.trunk_frame")
    stance = tuple((str(k), float(v)) for k, v in cfg.joint_overrides.items())
    spec = QuadrupedSpec(cfg.name, cfg.urdf, tuple(cfg.foot_frames), 0.0, stance, trunk,
                         srdf=cfg.srdf or None, reference_configuration=cfg.reference_configuration or None)
    if cfg.foot_radius is not None:
        centre = tuple(float(x) for x in cfg.foot_sphere_centre) if cfg.foot_sphere_centre is not None else (0.0, 0.0, 0.0)
        return dataclasses.replace(spec, foot_radius=float(cfg.foot_radius), foot_centres=(centre,) * 4)
    radius, centres = _foot_spheres(cfg.urdf, model, spec.foot_frames)
    return dataclasses.replace(spec, foot_radius=radius, foot_centres=centres)


def root_link(model: pin.Model) -> str:
    """The name of the URDF's root link (the floating base's body: Talos ``base_link``, G1 ``pelvis``)."""
    return model.frames[_root_body_frame(model)].name


def torso_link(model: pin.Model, robot) -> str:
    """The body the whole-body QP holds upright and a push hits by default: a point-foot robot's trunk
    (`QuadrupedSpec.trunk_frame`), Talos' ``torso_2_link``, else the root link."""
    if isinstance(robot, QuadrupedParams):
        return robot.spec.trunk_frame
    return "torso_2_link" if model.existFrame("torso_2_link") else root_link(model)


def _root_body_frame(model: pin.Model) -> int:
    """Index of the body frame of the root link (the floating base's child)."""
    for i, f in enumerate(model.frames):
        if f.type == pin.FrameType.BODY and f.parentJoint == 1:
            return i
    raise ConfigError("robot.trunk_frame", "the URDF has no root link body frame; give robot.trunk_frame")


def _foot_spheres(urdf: str, model: pin.Model, feet: tuple[str, ...]) -> tuple[float, tuple[tuple[float, float, float], ...]]:
    """The feet's collision spheres in the URDF: their radius [m] (the same for all four) and each centre
    in its foot frame [m].  A foot's sphere is the one on the foot's body that contains the frame origin
    (the nearest if several): centred on the frame for most robots, 22.5 mm up the shank for ANYmal."""
    geom = _load_collision_model(urdf, model)
    radii, centres = [], []
    for f in feet:
        frame = model.frames[frame_id(model, f)]
        spheres = [(float(g.geometry.radius), np.array(frame.placement.actInv(g.placement.translation)))
                   for g in geom.geometryObjects if g.parentJoint == frame.parentJoint and type(g.geometry).__name__ == "Sphere"]
        inside = [(r, c) for r, c in spheres if np.linalg.norm(c) <= r + 1e-9]
        if not inside:
            raise ConfigError("robot.foot_radius", f"no collision sphere around {f!r} in the URDF; give the foot radius [m] "
                                                   "(and robot.foot_sphere_centre, the sphere's centre in the foot frame, if it is not there)")
        r, c = min(inside, key=lambda rc: float(np.linalg.norm(rc[1])))
        radii.append(r)
        centres.append(tuple(0.0 if abs(x) < 1e-12 else float(x) for x in c))
    if max(radii) - min(radii) > 1e-9:
        raise ConfigError("robot.foot_radius", f"the feet's collision spheres differ ({radii} m); give one radius [m]")
    return radii[0], tuple(centres)  # type: ignore[return-value]


def foot_contact_offsets(spec: QuadrupedSpec, rotations) -> np.ndarray:
    """(4, 3) [m] world: each foot frame's origin -> its contact point (the bottom of its sphere), for the
    foot frames' world rotations ``rotations`` (4 of (3, 3)): R centre - radius e_z."""
    out = np.array([np.asarray(R, float) @ np.asarray(c, float) for R, c in zip(rotations, spec.foot_centres)])
    out[:, 2] -= spec.foot_radius
    return out


def _stance_q(model: pin.Model, spec: QuadrupedSpec) -> np.ndarray:
    """The standing configuration of ``spec`` before its base height is set: the SRDF group state (or the
    neutral configuration) with ``spec.stance`` applied."""
    q = _srdf_configuration(model, spec.srdf, spec.reference_configuration)
    for joint, angle in spec.stance:
        if not model.existJointName(joint):
            raise ConfigError("robot.stance", f"joint {joint!r} not in the model")
        i = model.joints[model.getJointId(joint)].idx_q
        lo, hi = model.lowerPositionLimit[i], model.upperPositionLimit[i]
        if not lo <= angle <= hi:
            raise ConfigError("robot.joint_overrides", f"{joint} = {angle} rad outside its limits [{lo}, {hi}]")
        q[i] = float(angle)
    return q


@dataclass(frozen=True, eq=False)
class QuadrupedParams:
    """A quadruped at its standing configuration (feet on z = 0), world = heading frame.

    mass [kg]; com_height [m]; inertia (3, 3) [kg m^2] centroidal, world axes; feet (4, 3) [m]
    the contact points (sphere bottoms) minus the CoM at q_ref; q_ref the Pinocchio
    configuration; contacts the point feet (named by their frames) for the MPC and the WBC.
    """

    name: str
    mass: float
    com_height: float
    inertia: np.ndarray
    feet: np.ndarray
    q_ref: np.ndarray
    spec: QuadrupedSpec


def load_quadruped(spec: QuadrupedSpec) -> QuadrupedParams:
    """`QuadrupedParams` of ``spec`` (Pinocchio): the standing configuration with the feet on z = 0."""
    model = _free_flyer_model(spec.urdf)
    data = model.createData()
    fids = [_frame_id(model, f, "robot.foot_frames") for f in spec.foot_frames]
    q = _stance_q(model, spec)
    pin.framesForwardKinematics(model, data, q)
    offsets = foot_contact_offsets(spec, [data.oMf[f].rotation for f in fids])  # the base's height shift below keeps them
    z = np.array([data.oMf[f].translation[2] for f in fids]) + offsets[:, 2]
    q[2] -= z.mean()
    if np.ptp(z) > _FLAT_TOL:
        raise ConfigError("robot.stance", f"the feet are not level at the standing configuration: heights {z.tolist()} m")
    pin.framesForwardKinematics(model, data, q)
    com = np.array(pin.centerOfMass(model, data, q), dtype=float)
    feet = np.array([data.oMf[f].translation for f in fids]) + offsets - com
    pin.ccrba(model, data, q, np.zeros(model.nv))
    return QuadrupedParams(
        name=spec.name, mass=float(pin.computeTotalMass(model)), com_height=float(com[2]),
        inertia=_frozen(np.array(data.Ig.inertia)), feet=_frozen(feet), q_ref=_frozen(q), spec=spec,
    )
