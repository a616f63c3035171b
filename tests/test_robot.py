"""Robot parameters read through Pinocchio, cross-checked against the URDF text."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from acmpc.exceptions import ConfigError
from acmpc.robot import (
    RobotParams,
    centroidal_state,
    load_pinocchio_model,
    load_robot,
    resolve_robot_path,
    robot_names,
    robot_preset,
    robots_dir,
)

SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.fixture(scope="module")
def talos() -> RobotParams:
    return load_robot(robot_preset("talos"))


@pytest.fixture(scope="module")
def g1() -> RobotParams:
    return load_robot(robot_preset("g1"))


def _urdf_root(params: RobotParams) -> ET.Element:
    return ET.parse(resolve_robot_path(params.spec.urdf)).getroot()


def _urdf_mass(root: ET.Element) -> float:
    return sum(float(m.get("value")) for m in root.findall("./link/inertial/mass"))


def _sole_body_link(root: ET.Element, sole_link: str) -> ET.Element:
    """The link carrying the sole's collision geometry: the sole link itself, or the
    link it is rigidly fixed to."""
    links = {link.get("name"): link for link in root.findall("link")}
    name = sole_link
    while links[name].find("collision") is None:
        joint = next(j for j in root.findall("joint") if j.find("child").get("link") == name)
        assert joint.get("type") == "fixed", f"no collision geometry rigidly attached to {sole_link}"
        name = joint.find("parent").get("link")
    return links[name]


def _world_points(model, data, frame: str, local: np.ndarray) -> np.ndarray:
    M = data.oMf[model.getFrameId(frame)]
    return np.array([M.act(r) for r in local])


# --------------------------------------------------------------------- presets


def test_preset_names_and_unknown():
    assert set(robot_names()) == {"talos", "g1"}
    with pytest.raises(ConfigError) as err:
        robot_preset("atlas")
    assert err.value.field == "robot.name"
    assert "talos" in str(err.value) and "g1" in str(err.value) and "atlas" in str(err.value)


def test_spec_is_immutable():
    spec = robot_preset("talos")
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.name = "x"  # type: ignore[misc]
    for field in dataclasses.fields(spec):
        assert not isinstance(getattr(spec, field.name), (list, dict, np.ndarray)), field.name


def test_robots_dir_found():
    assert (robots_dir() / robot_preset("talos").urdf).is_file()
    assert Path(resolve_robot_path(robot_preset("g1").urdf)).is_absolute()


def test_import_does_not_pull_pybullet():
    code = "import sys, acmpc.robot; assert 'pybullet' not in sys.modules, 'pybullet imported'"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(SRC), env.get("PYTHONPATH", "")) if p)
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


def test_pinocchio_model_has_free_flyer():
    model = load_pinocchio_model(robot_preset("talos"))
    assert model.joints[1].shortname() == "JointModelFreeFlyer"
    assert model.nq == 7 + 32 and model.nv == 6 + 32


# ---------------------------------------------------------------------- Talos


def test_talos_mass(talos: RobotParams):
    root = _urdf_root(talos)
    assert talos.mass == pytest.approx(90.27, abs=0.01)
    assert talos.mass == pytest.approx(_urdf_mass(root), abs=1e-9)


def test_talos_sole_extents_from_urdf_box(talos: RobotParams):
    root = _urdf_root(talos)
    for sole in (talos.left, talos.right):
        link = _sole_body_link(root, sole.frame)
        size = [float(s) for s in link.find("collision/geometry/box").get("size").split()]
        assert sole.half_extents == pytest.approx((size[0] / 2, size[1] / 2), abs=1e-12)
        assert sole.half_extents == pytest.approx((0.105, 0.065), abs=1e-12)


def test_corner_ordering(talos: RobotParams, g1: RobotParams):
    for params in (talos, g1):
        off = np.asarray(params.spec.sole_offset)
        for sole in (params.left, params.right):
            ax, ay = sole.half_extents
            expected = off + np.array([[ax, ay, 0], [ax, -ay, 0], [-ax, -ay, 0], [-ax, ay, 0]])
            np.testing.assert_allclose(sole.corners, expected, atol=1e-12)
            assert sole.corners.shape == (4, 3)


def test_talos_reference_configuration(talos: RobotParams):
    model = load_pinocchio_model(talos.spec)
    data = model.createData()
    q = talos.q_ref
    assert q.shape == (model.nq,)
    assert np.linalg.norm(q[3:7]) == pytest.approx(1.0, abs=1e-12)
    pin.framesForwardKinematics(model, data, q)
    for sole in (talos.left, talos.right):
        M = data.oMf[model.getFrameId(sole.frame)]
        assert abs(M.translation[2]) < 1e-9, f"{sole.frame} at z = {M.translation[2]}"
        np.testing.assert_allclose(M.rotation[:, 2], [0, 0, 1], atol=1e-9)  # flat
        np.testing.assert_allclose(_world_points(model, data, sole.frame, sole.corners)[:, 2], 0, atol=1e-9)
    # the left foot is on +y
    yl = data.oMf[model.getFrameId(talos.left.frame)].translation[1]
    yr = data.oMf[model.getFrameId(talos.right.frame)].translation[1]
    assert yl > yr
    assert talos.foot_spacing == pytest.approx(yl - yr, abs=1e-12)
    # the rest of half_sitting is untouched (only the ankle-roll overrides)
    pin.loadReferenceConfigurations(model, resolve_robot_path(talos.spec.srdf), False)
    half = np.array(model.referenceConfigurations["half_sitting"])
    changed = {model.names[j] for j in range(2, model.njoints) if q[model.idx_qs[j]] != half[model.idx_qs[j]]}
    assert changed <= {name for name, _ in talos.spec.joint_overrides}


def test_talos_plausible_figures(talos: RobotParams):
    assert 0.8 < talos.com_height < 1.0
    assert 0.12 < talos.foot_spacing < 0.25
    assert np.all(np.abs(talos.com_offset) < 0.03)
    assert talos.com_offset.shape == (2,) and talos.hands_offset.shape == (3,)
    assert talos.hands_offset[0] > 0.0  # hands in front of the CoM


def test_inertia_independent_route(talos: RobotParams, g1: RobotParams):
    """data.Ig against the sum of body inertias (oMi * model.inertias) moved to the CoM."""
    for params in (talos, g1):
        model = load_pinocchio_model(params.spec)
        data = model.createData()
        pin.forwardKinematics(model, data, params.q_ref)
        total = pin.Inertia.Zero()
        for j in range(1, model.njoints):
            total += data.oMi[j].act(model.inertias[j])
        c = total.lever  # combined CoM, world
        # pin.Inertia addition applies the parallel-axis theorem: total.inertia is about c, world axes
        np.testing.assert_allclose(params.inertia, total.inertia, atol=1e-9)
        assert total.mass == pytest.approx(params.mass, abs=1e-9)
        np.testing.assert_allclose(params.inertia, params.inertia.T, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(params.inertia) > 0)
        x = centroidal_state(model, data, params.q_ref, np.zeros(model.nv))
        np.testing.assert_allclose(x[0:3], c, atol=1e-12)
        np.testing.assert_allclose(x[2], params.com_height, atol=1e-12)  # sole plane at z = 0
        np.testing.assert_allclose(x[3:9], 0, atol=1e-12)


def test_arrays_read_only(talos: RobotParams):
    for arr in (talos.q_ref, talos.inertia, talos.com_offset, talos.hands_offset, talos.left.corners):
        with pytest.raises(ValueError):
            arr[0] = 1.0


# ------------------------------------------------------------------------- G1


def test_g1_loads(g1: RobotParams):
    root = _urdf_root(g1)
    assert g1.mass == pytest.approx(33.34, abs=0.01)
    assert g1.mass == pytest.approx(_urdf_mass(root), abs=1e-9)
    assert 0.55 < g1.com_height < 0.8
    assert 0.15 < g1.foot_spacing < 0.3
    assert np.all(np.abs(g1.com_offset) < 0.03)


def test_g1_sole_from_spheres(g1: RobotParams):
    """Corners span the bounding rectangle of the contact spheres' lowest points."""
    root = _urdf_root(g1)
    model = load_pinocchio_model(g1.spec)
    data = model.createData()
    pin.framesForwardKinematics(model, data, g1.q_ref)
    for sole in (g1.left, g1.right):
        link = _sole_body_link(root, sole.frame)
        bottoms = []
        for col in link.findall("collision"):
            xyz = np.array([float(s) for s in col.find("origin").get("xyz").split()])
            r = float(col.find("geometry/sphere").get("radius"))
            bottoms.append(xyz - [0, 0, r])
        bottoms = np.array(bottoms)
        assert len(bottoms) == 4
        np.testing.assert_allclose(sole.corners.min(axis=0), bottoms.min(axis=0), atol=1e-12)
        np.testing.assert_allclose(sole.corners.max(axis=0), bottoms.max(axis=0), atol=1e-12)
        assert sole.half_extents == pytest.approx((0.085, 0.03), abs=1e-12)
        # feet flat on the ground at q_ref: sphere bottoms and corners at z = 0
        np.testing.assert_allclose(_world_points(model, data, sole.frame, bottoms)[:, 2], 0, atol=1e-9)
        np.testing.assert_allclose(_world_points(model, data, sole.frame, sole.corners)[:, 2], 0, atol=1e-9)


# ----------------------------------------------------------------- bad specs


@pytest.mark.parametrize(
    "change, field",
    [
        ({"left_sole_frame": "no_such_frame"}, "robot.left_sole_frame"),
        ({"hand_frames": ("no_such_frame", "right_rubber_hand")}, "robot.left_hand_frame"),
        ({"joint_overrides": (("no_such_joint", 0.1),)}, "robot.joint_overrides"),
        ({"joint_overrides": (("left_knee_joint", 10.0),)}, "robot.joint_overrides"),
        ({"urdf": "nowhere/robot.urdf"}, "robot.urdf"),
        ({"sole_offset": (0.0, 0.0, -0.035)}, "robot.sole_offset"),
        ({"reference_configuration": "half_sitting"}, "robot.reference_configuration"),
        ({"sole_half_extents": (0.1, -0.03)}, "robot.sole_half_extents"),
    ],
)
def test_bad_spec_raises_config_error(change: dict, field: str):
    spec = dataclasses.replace(robot_preset("g1"), **change)
    with pytest.raises(ConfigError) as err:
        load_robot(spec)
    assert err.value.field == field


def test_explicit_half_extents_used():
    spec = dataclasses.replace(robot_preset("talos"), sole_half_extents=(0.1, 0.06))
    params = load_robot(spec)
    assert params.left.half_extents == (0.1, 0.06)
    np.testing.assert_allclose(params.left.corners[0], [0.1, 0.06, 0.0])


def test_a_quadruped_stance_can_be_overridden_and_is_checked():
    """robot.joint_overrides changes a quadruped preset's standing configuration (feet still on z = 0);
    joints outside the stance or angles outside the URDF limits are refused by name."""
    from acmpc.config import RobotConfig
    from acmpc.robot import load_quadruped, quadruped_preset, quadruped_spec

    assert quadruped_spec(RobotConfig(name="laikago")) is quadruped_preset("laikago")
    legs = ("FL", "FR", "RL", "RR")
    straighter = {**{f"{leg}_thigh_joint": 0.4 for leg in legs}, **{f"{leg}_calf_joint": -0.8 for leg in legs}}
    base = load_quadruped(quadruped_preset("laikago"))
    tall = load_quadruped(quadruped_spec(RobotConfig(name="laikago", joint_overrides=straighter)))
    assert dict(tall.spec.stance)["RR_calf_joint"] == -0.8 and dict(tall.spec.stance)["RR_hip_joint"] == 0.0
    assert tall.com_height > base.com_height + 0.01
    np.testing.assert_allclose(tall.feet[:, 2], -tall.com_height, atol=1e-9)
    assert tall.mass == base.mass
    with pytest.raises(ConfigError, match="^robot.joint_overrides: 'no_joint' not a stance joint of laikago; allowed: FL_hip_joint"):
        quadruped_spec(RobotConfig(name="laikago", joint_overrides={"no_joint": 0.1}))
    with pytest.raises(ConfigError, match="^robot.joint_overrides: FL_calf_joint = 5.0 rad outside its limits"):
        load_quadruped(quadruped_spec(RobotConfig(name="laikago", joint_overrides={"FL_calf_joint": 5.0})))


def test_a_point_foot_robot_of_your_own():
    """A quadruped that is not a preset is a config: its URDF, foot frames and standing joints.  Go2 described by
    hand (under another name) loads to the preset's figures; the foot radius defaults to the foot frames'
    collision spheres (Go1: 0.02 m in its URDF); the trunk to the URDF's root link."""
    from acmpc.config import RobotConfig
    from acmpc.robot import is_quadruped, load_quadruped, quadruped_preset, quadruped_spec

    go2 = quadruped_preset("go2")
    mine = RobotConfig(name="my_go2", urdf=go2.urdf, foot_frames=go2.foot_frames, foot_radius=go2.foot_radius,
                       trunk_frame=go2.trunk_frame, joint_overrides=dict(go2.stance))
    assert is_quadruped(mine) and is_quadruped(RobotConfig(name="go2")) and not is_quadruped(RobotConfig(name="talos"))
    a, b = load_quadruped(quadruped_spec(mine)), load_quadruped(go2)
    assert a.name == "my_go2" and a.mass == b.mass and a.com_height == pytest.approx(b.com_height, abs=1e-12)
    np.testing.assert_allclose(a.feet, b.feet, atol=1e-12)
    np.testing.assert_allclose(a.inertia, b.inertia, atol=1e-12)
    legs = ("FL", "FR", "RL", "RR")
    go1 = quadruped_spec(RobotConfig(name="go1", urdf="go1_description/urdf/go1.urdf", foot_frames=tuple(f"{l}_foot" for l in legs),
                                     joint_overrides={**{f"{l}_thigh_joint": 0.8 for l in legs}, **{f"{l}_calf_joint": -1.6 for l in legs}}))
    urdf = ET.parse(resolve_robot_path(go1.urdf)).getroot()
    sphere = urdf.find("./link[@name='FL_foot']/collision/geometry/sphere")
    assert go1.foot_radius == pytest.approx(float(sphere.get("radius")))
    root = {j.find("child").get("link") for j in urdf.findall("joint")}
    assert go1.trunk_frame in {l.get("name") for l in urdf.findall("link")} - root  # a link that is nobody's child
    assert go1.foot_centres == ((0.0, 0.0, 0.0),) * 4  # spheres centred on the frames
    params = load_quadruped(go1)
    np.testing.assert_allclose(params.feet[:, 2], -params.com_height, atol=1e-9)  # the feet on the ground


ANYMAL = dict(name="anymal_c", urdf="anymal_c_simple_description/urdf/anymal.urdf", srdf="anymal_c_simple_description/srdf/anymal.srdf",
              reference_configuration="standing", foot_frames=("LF_FOOT", "RF_FOOT", "LH_FOOT", "RH_FOOT"))


def test_a_point_foot_robot_stands_in_its_srdf_configuration_on_its_sphere_bottoms():
    """ANYmal C: the standing configuration is the SRDF's group state (the config's srdf and
    reference_configuration, which the point-foot loader used to ignore, leaving the legs straight), and
    its feet are spheres of 3 cm centred 22.5 mm up the shank from the foot frames: the radius and the
    centres come from the URDF, each sphere's bottom stands on z = 0 at q_ref, and those bottoms (7 mm
    beside the frames, 8.6 mm below them) are the contact points the controller uses."""
    from acmpc.config import RobotConfig
    from acmpc.robot import foot_contact_offsets, load_quadruped, quadruped_spec

    spec = quadruped_spec(RobotConfig(**ANYMAL))
    assert spec.foot_radius == pytest.approx(0.03)
    np.testing.assert_allclose(spec.foot_centres, [[0.0, 0.0, 0.0225]] * 4, atol=1e-12)
    params = load_quadruped(spec)
    model = load_pinocchio_model(spec)  # type: ignore[arg-type]
    pin.loadReferenceConfigurations(model, resolve_robot_path(ANYMAL["srdf"]), False)
    srdf_q = np.array(model.referenceConfigurations["standing"])
    np.testing.assert_allclose(params.q_ref[7:], srdf_q[7:], atol=1e-12)  # every joint as the SRDF stands it
    data = model.createData()
    geom = pin.buildGeomFromUrdf(model, resolve_robot_path(spec.urdf), pin.COLLISION, package_dirs=[str(robots_dir().parent)])
    gdata = geom.createData()
    pin.framesForwardKinematics(model, data, params.q_ref)
    pin.updateGeometryPlacements(model, data, geom, gdata, params.q_ref)
    com = pin.centerOfMass(model, data, params.q_ref)
    for k, f in enumerate(spec.foot_frames):
        fid = model.getFrameId(f)
        sphere = next(g for i, g in enumerate(geom.geometryObjects) if g.parentJoint == model.frames[fid].parentJoint
                      and type(g.geometry).__name__ == "Sphere" and g.geometry.radius == pytest.approx(0.03))
        i = geom.getGeometryId(sphere.name)
        bottom = gdata.oMg[i].translation - np.array([0.0, 0.0, 0.03])
        assert bottom[2] == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(params.feet[k], bottom - com, atol=1e-9)
        offset = foot_contact_offsets(spec, [data.oMf[m].rotation for m in (model.getFrameId(x) for x in spec.foot_frames)])[k]
        assert 0.005 < np.linalg.norm(offset[:2]) < 0.01 and offset[2] == pytest.approx(-0.0086, abs=2e-4)
    # overrides go on top of the SRDF's configuration
    bent = load_quadruped(quadruped_spec(RobotConfig(**ANYMAL, joint_overrides={"LF_KFE": -0.7, "RF_KFE": -0.7, "LH_KFE": 0.7, "RH_KFE": 0.7})))
    j = model.joints[model.getJointId("LF_KFE")].idx_q
    assert bent.q_ref[j] == -0.7 and bent.q_ref[j - 2] == srdf_q[j - 2]  # LF_HAA still the SRDF's


SOLO12 = dict(name="solo12", urdf="solo_description/robots/solo12.urdf", srdf="solo_description/srdf/solo.srdf",
              reference_configuration="standing", foot_frames=("FL_FOOT", "FR_FOOT", "HL_FOOT", "HR_FOOT"), trunk_frame="base_link")


def test_mesh_feet_need_their_radius_given_and_then_stand_on_it():
    """Solo12's feet are meshes (a 16 mm wheel), so the URDF has no collision sphere to read a radius
    from: the loader says which field to give instead of guessing.  Given, the feet's sphere bottoms
    stand on z = 0 straight below the frames (centres on the frames) in the SRDF's standing configuration."""
    from acmpc.config import RobotConfig
    from acmpc.robot import load_quadruped, quadruped_spec

    with pytest.raises(ConfigError, match="^robot.foot_radius:.*no collision sphere around 'FL_FOOT'"):
        quadruped_spec(RobotConfig(**SOLO12))
    spec = quadruped_spec(RobotConfig(**SOLO12, foot_radius=0.016))
    params = load_quadruped(spec)
    assert params.mass == pytest.approx(2.5, abs=0.01)
    np.testing.assert_allclose(params.feet[:, 2], -params.com_height, atol=1e-9)
    model = load_pinocchio_model(spec)  # type: ignore[arg-type]
    data = model.createData()
    pin.framesForwardKinematics(model, data, params.q_ref)
    frames = np.array([data.oMf[model.getFrameId(f)].translation for f in spec.foot_frames])
    np.testing.assert_allclose(frames[:, 2], 0.016, atol=1e-9)  # each frame one radius above the ground
    pin.loadReferenceConfigurations(model, resolve_robot_path(SOLO12["srdf"]), False)
    np.testing.assert_allclose(params.q_ref[7:], np.array(model.referenceConfigurations["standing"])[7:], atol=1e-12)


@pytest.mark.parametrize("change,field,says", [
    (dict(reference_configuration=""), "robot.reference_configuration", "standing"),  # an SRDF without its group state
    (dict(reference_configuration="crouch"), "robot.reference_configuration", "allowed: standing"),
    (dict(srdf="", reference_configuration="standing"), "robot.reference_configuration", "robot.srdf"),
])
def test_a_point_foot_srdf_configuration_is_checked(change: dict, field: str, says: str):
    from acmpc.config import RobotConfig
    from acmpc.robot import load_quadruped, quadruped_spec

    with pytest.raises(ConfigError, match=f"^{field}:.*{says}"):
        load_quadruped(quadruped_spec(RobotConfig(**{**ANYMAL, **change})))


@pytest.mark.parametrize("change,field", [(dict(foot_radius=0.02), "robot.foot_radius"), (dict(trunk_frame="torso_2_link"), "robot.trunk_frame")])
def test_point_foot_fields_are_refused_for_a_robot_with_soles(change: dict, field: str):
    from acmpc.config import RobotConfig
    from acmpc.robot import robot_spec

    with pytest.raises(ConfigError, match=f"^{field}: only for point-foot robots"):
        robot_spec(RobotConfig(name="talos", **change))


def test_a_foot_sphere_centre_needs_its_radius():
    from acmpc.config import RobotConfig

    with pytest.raises(ConfigError, match="^robot.foot_sphere_centre:"):
        RobotConfig(**ANYMAL, foot_sphere_centre=(0.0, 0.0, 0.0225))
    given = RobotConfig(**ANYMAL, foot_radius=0.03, foot_sphere_centre=(0.0, 0.0, 0.0225))
    from acmpc.robot import quadruped_spec

    assert quadruped_spec(given).foot_centres == ((0.0, 0.0, 0.0225),) * 4


@pytest.mark.parametrize("change,field", [
    (dict(foot_frames=("FL_foot", "FR_foot", "RL_foot")), "robot.foot_frames"),
    (dict(foot_frames=("FL_foot", "FR_foot", "RL_foot", "nope")), "robot.foot_frames"),
    (dict(urdf=""), "robot.urdf"),
    (dict(foot_radius=-0.01), "robot.foot_radius"),
    (dict(trunk_frame="nope"), "robot.trunk_frame"),
    (dict(left_sole_frame="FL_foot"), "robot.left_sole_frame"),  # a field of robots with soles: it would do nothing
    (dict(sole_half_extents=(0.1, 0.05)), "robot.sole_half_extents"),
])
def test_a_bad_point_foot_robot_is_refused_by_field(change: dict, field: str):
    from acmpc.config import RobotConfig
    from acmpc.robot import quadruped_spec

    legs = ("FL", "FR", "RL", "RR")
    base = dict(name="go1", urdf="go1_description/urdf/go1.urdf", foot_frames=tuple(f"{l}_foot" for l in legs))
    with pytest.raises(ConfigError, match=f"^{field}:"):
        quadruped_spec(RobotConfig(**{**base, **change}))


def test_a_link_named_like_its_fixed_joint_is_the_link():
    """B1-Z1's gripper link `gripperStator` hangs on a fixed joint of the same name, so Pinocchio has two
    frames of that name and its own lookup raised (a ValueError from deep inside a run with the payload
    there); `frame_id` takes the link's BODY frame, and a name used once is looked up as before."""
    from acmpc.robot import frame_id

    model = pin.buildModelFromUrdf(resolve_robot_path("b1_description/urdf/b1-z1.urdf"), pin.JointModelFreeFlyer())
    with pytest.raises(ValueError):
        model.getFrameId("gripperStator")
    fid = frame_id(model, "gripperStator")
    assert model.frames[fid].name == "gripperStator" and model.frames[fid].type == pin.FrameType.BODY
    assert frame_id(model, "FL_foot") == model.getFrameId("FL_foot")
    assert frame_id(model, "joint1") == model.getFrameId("joint1")  # a joint's frame, no link of that name
