"""PyBullet closed loop: the adaptive MPC on the measured centroidal state, whole-body torques at 1 kHz.

One tick of the loop (1 ms of simulation):

    PyBullet state -> Pinocchio (q, v) -> centroidal state x (c, h_l, h_w)
    -> [every 1/mpc.rate_hz] MPC tick: contact-point forces f (P, 3) (the soles' corners), theta_hat
    -> contact switching (plan, with early / late touchdown from the measured contacts)
    -> whole-body QP (acmpc.wbc) -> joint torques -> PyBullet step

The payload (a box held in the hands, or a constant force at a point ahead
of the CoM) is unknown to the controller: it only sees theta_hat.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from acmpc.runner import MpcInputs, run_closed_loop
from acmpc.setup import Setup, build_setup
from acmpc.config import Scenario
from acmpc.contacts import ContactSet, ContactSurface, sphere_foot
from acmpc.exceptions import ConfigError
from acmpc.model import GRAVITY, cross, rot_z
from acmpc.mpc import LimbTorque, skew
from acmpc.planning import ContactPlan
from acmpc.robot import QuadrupedParams, RobotParams, centroidal_state, torso_link
from acmpc.runlog import RunLog
from acmpc.wbc import SwingTarget, WbcCommand, WholeBodyController

from .pybullet_env import BoxPayload, HumanoidEnv, Terrain, VideoRecorder

EARLY_TOUCHDOWN_PHASE = 0.8  # an early contact after this fraction of the swing ends it
LATE_TOUCHDOWN_MAX_S = 0.15  # [s] how long a late foot keeps descending before it is declared in stance
LATE_DESCENT_SPEED = 0.1  # [m/s]
LIMIT_TOUCH_RAD = math.radians(0.5)  # a joint this close to a URDF position limit counts as at its stop
SETTLE_S = 0.2  # [s] the robot starts 3 mm above the ground: contact-force errors count from here


@dataclass
class FootSwitch:
    """Contact state of one foot as the whole-body controller sees it."""

    in_stance: bool = True
    late_since: float | None = None
    touchdowns: int = 0
    early: int = 0
    late: int = 0


@dataclass
class PybulletRun:
    setup: Setup
    env: HumanoidEnv
    wbc: WholeBodyController
    feet: list[FootSwitch] = field(default_factory=list)  # one per contact surface (foot)
    limb_cols: list[np.ndarray] | None = None  # with joint-torque rows: each foot's limb velocity indices
    push_handle: int | None = None  # the scenario's push in the PyBullet world (`HumanoidEnv.push`), if any

    def __post_init__(self) -> None:
        if not self.feet:
            self.feet = [FootSwitch() for _ in range(self.wbc.contacts.n_surfaces)]


def foothold_offset_xy(robot: RobotParams | QuadrupedParams, foot: int, yaw: float, rotation: np.ndarray) -> np.ndarray:
    """[m] (x, y), world: a foot's frame -> its foothold (the plan's footstep position).  A flat foot's:
    the centre of its sole at heading ``yaw`` (`acmpc.robot.RobotSpec.sole_offset`: G1 35 mm forward,
    Talos 0); a point foot's: the bottom of its sphere for the frame's world ``rotation`` (3, 3)
    (`acmpc.robot.QuadrupedSpec.foot_centres`: 0 for a sphere centred on the frame, ANYmal's 7 mm)."""
    if isinstance(robot, QuadrupedParams):
        return np.asarray(rotation, float)[:2] @ np.asarray(robot.spec.foot_centres[foot], float)
    return rot_z(yaw)[:2, :2] @ np.asarray(robot.spec.sole_offset[:2], float)


def _yaw(R: np.ndarray) -> float:
    return float(math.atan2(R[1, 0], R[0, 0]))


def _min_jerk(s: float) -> tuple[float, float]:
    s = min(max(s, 0.0), 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


def build_pybullet(sc: Scenario, solver: str | None = None) -> PybulletRun:
    """The controller of `build_setup`, a PyBullet world with the payload, and the whole-body QP."""
    setup = build_setup(sc, solver)
    sc = setup.scenario  # its payload and push links named
    robot = setup.robot
    pb = sc.pybullet
    terrain = Terrain(kind=pb.terrain, height_m=pb.terrain_height_m, block_m=pb.terrain_block_m, seed=pb.terrain_seed)
    env = HumanoidEnv(robot.spec, gui=pb.gui, lateral_friction=pb.friction, params=robot, terrain=terrain, leg_collisions=pb.leg_collisions)
    model = env.model
    # the whole-body QP's contacts: the same surfaces as the MPC's, their points in the foot frames (a
    # sole's corners; a point foot's sphere, which touches at its bottom: see acmpc.wbc)
    if isinstance(robot, QuadrupedParams):
        contacts = ContactSet(tuple(sphere_foot(f, c, robot.spec.foot_radius) for f, c in zip(robot.spec.foot_frames, robot.spec.foot_centres)))
        torso = robot.spec.trunk_frame
    else:
        contacts = ContactSet(tuple(ContactSurface(sole.frame, np.asarray(sole.corners, float)) for sole in (robot.left, robot.right)))
        torso = torso_link(model, robot)
    wbc = WholeBodyController(
        model,
        contacts,
        torso,
        np.asarray(robot.q_ref, float),
        sc.wbc,
        arm_frames=() if isinstance(robot, QuadrupedParams) else tuple(robot.spec.hand_frames),
    )
    if pb.start_on_plan:  # the plan's initial footholds are where the robot's feet stand
        env.shift_start(plan_start_offset(env, setup.controller.plan, wbc, robot))
    loaded = sc.payload.mass > 0 or np.any(np.asarray(sc.payload.force) != 0)
    if loaded and sc.payload.kind == "point" and not model.existFrame(sc.payload.link):
        env.close()
        raise ConfigError("payload.link", f"no link {sc.payload.link!r} in the {robot.name} model")
    if sc.push.duration_s > 0 and not model.existFrame(sc.push.link):
        env.close()
        raise ConfigError("push.link", f"no link {sc.push.link!r} in the {robot.name} model (\"\": the torso, {torso})")
    push_handle = add_disturbances(env, sc, push_start_s=setup.push_start_s)
    held = [pl for pl in env.payloads if isinstance(pl, BoxPayload) and len(pl.links) == 2]
    if sc.wbc.hand_loop and held:  # the box in both hands: a closed loop (its mass stays unknown)
        wbc.close_loop(*held[0].links)
    elif sc.wbc.hand_loop:
        setup.warnings = (*setup.warnings, "wbc.hand_loop: no box is held in two hands (payload.kind = \"box\" with a "
                          "mass or force, on a robot with hands), so there is no loop to close")
    limb_cols = None
    if pb.limb_torque_ratio > 0:
        limb_cols = limb_joint_columns(model, wbc.sole_ids)
        setup.controller.use_limb_torque(max(len(c) for c in limb_cols))
    # the plan starts where the robot stands
    return PybulletRun(setup=setup, env=env, wbc=wbc, limb_cols=limb_cols, push_handle=push_handle)


def plan_start_offset(env: HumanoidEnv, plan: ContactPlan, wbc: WholeBodyController,
                      robot: RobotParams | QuadrupedParams) -> np.ndarray:
    """[m] (x, y), world: how far the robot must move so that its feet stand on the plan's first footholds.

    The plan puts the soles' midpoint (a humanoid) or the CoM (point feet) at the world origin; the URDF's
    reference pose puts the floating base there, which leaves the feet off the plan by the sole frames'
    position relative to the base (Talos 8.8 mm, G1 36 mm in x, Laikago 4.9 mm).  A foothold is a sole's
    centre or a point foot's sphere bottom (its frame moved by `foothold_offset_xy`), in the ground plane."""
    q, _ = env.state()
    pin.framesForwardKinematics(env.model, env.data, q)
    first = {}
    for step in plan.footsteps:
        if step.t_start == 0.0 and step.foot not in first:
            first[step.foot] = np.asarray(step.position[:2], float)
    if sorted(first) != list(range(len(wbc.sole_ids))):
        raise ValueError(f"the plan's initial stance names feet {sorted(first)}, the robot has {len(wbc.sole_ids)}")
    d = []
    for i, fid in enumerate(wbc.sole_ids):
        M = env.data.oMf[fid]
        d.append(first[i] - M.translation[:2] - foothold_offset_xy(robot, i, _yaw(M.rotation), M.rotation))
    return np.mean(d, axis=0)


def limb_joint_columns(model: pin.Model, frame_ids) -> list[np.ndarray]:
    """The velocity indices of the 1-DoF joints between the floating base and each frame (its limb)."""
    out = []
    for fid in frame_ids:
        chain = model.supports[model.frames[fid].parentJoint]
        out.append(np.array([model.joints[j].idx_v for j in chain if j > 1 and model.joints[j].nv == 1], int))
    return out


def add_disturbances(env: HumanoidEnv, sc: Scenario, push_start_s: float) -> int | None:
    """The scenario's payload and push in the PyBullet world (unknown to every controller).

    A box is held by the hands (strapped on a quadruped's trunk) from t = 0, its weight from
    ``payload.start_s`` on, growing over ``payload.ramp_s`` (picked up), or following ``payload.profile``
    (put down: its mass goes to 1 g and it stays in the hands; `HumanoidEnv.schedule_payload_mass`);
    a point load acts at ``payload.offset`` from the CoM in the heading frame (``offset_frame =
    "heading"``) or at a point fixed in ``payload.link``'s URDF frame (``"link"``), on the same schedule.
    ``payload.force`` acts at the first hand (the trunk).  ``push_start_s`` [s]: when the push starts on
    this controller's clock.  Returns the push's force handle (None without a push).
    """
    pl = sc.payload
    if pl.mass > 0 or np.any(np.asarray(pl.force) != 0):
        if pl.kind == "box":
            if env.quadruped:  # strapped on the trunk at payload.offset (trunk frame)
                box, holder = env.add_box_on_link(pl.mass, pl.box_size, env.spec.trunk_frame, offset=pl.offset), env.spec.trunk_frame
            else:
                box, holder = env.add_box_payload(pl.mass, size=pl.box_size), env.spec.hand_frames[0]
            if pl.start_s > 0 or pl.ramp_s > 0 or pl.profile:  # in the hands (on the trunk) from t = 0, its weight on schedule
                env.schedule_payload_mass(box, pl.mass, pl.fraction_at)
            if np.any(np.asarray(pl.force) != 0):
                env.add_external_force(pl.force, holder, t_start=pl.start_s, fraction=pl.fraction_at)
        else:
            weight = pl.mass * GRAVITY + np.asarray(pl.force, float)
            offset = np.asarray(pl.offset, float)
            if pl.offset_frame == "link":
                env.add_external_force(weight, pl.link, link_point=offset, t_start=pl.start_s, fraction=pl.fraction_at)
            else:
                env.add_external_force(weight, pl.link, com_offset_world=offset, offset_in_heading=True, t_start=pl.start_s,
                                       fraction=pl.fraction_at)
    if sc.push.duration_s > 0:
        return env.push(sc.push.force, sc.push.link, t_start=push_start_s, duration=sc.push.duration_s)
    return None


def _payload_point(run: PybulletRun, sc: Scenario, com: np.ndarray) -> np.ndarray:
    """p_theta [m] world, known from kinematics (the same definition as the plant's): the hands'
    midpoint for a box (a quadruped's box: the mount ``controller.payload_mount``, trunk frame); CoM +
    offset turned by the measured heading (root link yaw); or the point fixed in the carrying link's
    URDF frame (``payload.offset_frame = "link"``).  Read off the environment's kinematics of the
    state just sensed (`PybulletPlant.sense`), not the whole-body controller's of its last tick."""
    d = run.env.data
    fid = run.wbc.frame_id
    pl = sc.payload
    if pl.kind == "box" and run.env.quadruped:  # on the trunk: the mount is known, not where on it the box sits
        return d.oMf[fid(run.env.spec.trunk_frame)].act(np.asarray(sc.controller.payload_mount, float))
    if pl.kind == "box":
        pts = [d.oMf[fid(f)].translation for f in run.setup.robot.spec.hand_frames]
        return sum(pts) / len(pts)  # the same arithmetic as np.mean over the points
    if pl.offset_frame == "link":
        return d.oMf[fid(pl.link)].act(np.asarray(pl.offset, float))
    return com + rot_z(_yaw(d.oMf[run.wbc.base_id].rotation)) @ np.asarray(pl.offset, float)


def _external_estimate(run: PybulletRun, sc: Scenario, theta_hat: np.ndarray, p_theta: np.ndarray):
    """theta_hat as generalised-force input to the WBC: half on each hand, at a quadruped's payload mount,
    or at the point on the link."""
    if sc.payload.kind == "box" and run.env.quadruped:
        trunk = run.env.data.oMf[run.wbc.frame_id(run.env.spec.trunk_frame)]
        return ((run.env.spec.trunk_frame, trunk.rotation @ np.asarray(sc.controller.payload_mount, float), theta_hat),)
    if sc.payload.kind == "box":
        return tuple((f, np.zeros(3), 0.5 * theta_hat) for f in run.setup.robot.spec.hand_frames)
    link = sc.payload.link
    m = run.wbc.model
    if not m.existFrame(link):
        return ()
    origin = run.env.data.oMf[run.wbc.frame_id(link)].translation  # this state's, as p_theta's
    return ((link, p_theta - origin, theta_hat),)


def _swing_target(run: PybulletRun, foot: int, t: float, late_since: float | None, sole_z: float) -> SwingTarget | None:
    plan = run.setup.controller.plan
    ctrl = run.setup.controller
    traj = plan.swing_trajectory(foot, t, height=run.setup.scenario.pybullet.swing_height_m)
    if traj is None:
        # late touchdown: keep descending onto the planned (adjusted) footstep
        step = plan.stance(t + 1e-9)[foot]
        if step is None:
            return None
        centre, yaw = ctrl.footholds.place(step)
        delta = ctrl.step_adjustments.get(step.index, np.zeros(2))
        pos = np.asarray(step.position, float) + rot_z(step.yaw)[:, :2] @ delta
        dt = t - (late_since if late_since is not None else t)
        pos = pos.copy()
        pos[:2] -= foothold_offset_xy(run.setup.robot, foot, float(step.yaw), run.env.data.oMf[run.wbc.sole_ids[foot]].rotation)  # the whole-body QP moves the foot's frame
        pos[2] = sole_z - LATE_DESCENT_SPEED * dt
        return SwingTarget(pos, np.array([0.0, 0.0, -LATE_DESCENT_SPEED]), np.zeros(3), float(step.yaw))
    pos, vel, acc, yaw = traj
    nxt = plan.next_footstep(foot, t)
    pos = np.asarray(pos, float).copy()
    vel = np.asarray(vel, float).copy()
    pos[2] += sole_z
    if nxt is not None:
        delta = ctrl.step_adjustments.get(nxt.index, np.zeros(2))
        phase, T = plan.swing_phase(foot, t)  # the plan's swing phase (continuous through a step-timing change)
        T = max(T, 1e-3)
        b, bd = _min_jerk(phase)
        shift = rot_z(nxt.yaw)[:, :2] @ delta
        pos += b * shift
        vel += bd / T * shift
    pos[:2] -= foothold_offset_xy(run.setup.robot, foot, float(yaw), run.env.data.oMf[run.wbc.sole_ids[foot]].rotation)  # the plan moves the foothold, the whole-body QP the frame
    return SwingTarget(pos, vel, np.asarray(acc, float), float(yaw))


def _land(run: PybulletRun, foot: int, step) -> None:
    """Tell the controller where ``step`` actually landed (the measured sole pose)."""
    oMf = run.env.data.oMf[run.wbc.sole_ids[foot]]
    yaw = _yaw(oMf.rotation)
    centre = oMf.translation.copy()
    centre[:2] += foothold_offset_xy(run.setup.robot, foot, yaw, oMf.rotation)
    centre[2] = 0.0
    run.setup.controller.land(step, centre, yaw)


def _switch_contact(run: PybulletRun, foot: int, t: float, planned: bool, touching: bool, dt: float, down: bool = False) -> None:
    """Update one foot's stance flag.

    Lift-off follows the plan.  Touchdown: at the planned time if the foot
    touches (or is ``down``: at its standing height); a late foot keeps
    descending until it touches (or for at most LATE_TOUCHDOWN_MAX_S); an
    early contact in the last part of the swing starts the stance at once.
    Each touchdown records the measured foothold.
    """
    fs = run.feet[foot]
    plan = run.setup.controller.plan
    if not planned:
        nxt = plan.next_footstep(foot, t)
        lift = _lift_time(plan, foot, t)
        phase = (t - lift) / max(nxt.t_start - lift, 1e-3) if nxt is not None else 0.0
        if fs.in_stance and phase < EARLY_TOUCHDOWN_PHASE:
            fs.in_stance = False  # lift-off on schedule (an early stance is kept)
        elif not fs.in_stance and touching and phase >= EARLY_TOUCHDOWN_PHASE and nxt is not None:
            fs.in_stance = True
            fs.touchdowns += 1
            fs.early += 1
            _land(run, foot, nxt)
        return
    if fs.in_stance:
        return
    if fs.late_since is None:
        fs.late_since = t
    if touching or down or t - fs.late_since > LATE_TOUCHDOWN_MAX_S:
        if t - fs.late_since > 2 * dt:
            fs.late += 1
        fs.in_stance = True
        fs.touchdowns += 1
        fs.late_since = None
        _land(run, foot, plan.stance(t + 1e-9)[foot])


def _fallen(env: HumanoidEnv, q: np.ndarray) -> bool:
    """`HumanoidEnv.fallen` from an already-read configuration: base too low or tilted past max_tilt."""
    x, y = float(q[3]), float(q[4])
    r22 = 1.0 - 2.0 * (x * x + y * y)  # R[2, 2] of the base orientation
    return bool(q[2] < env.min_base_height or math.acos(min(max(r22, -1.0), 1.0)) > env.max_tilt)


def _saturation(log: RunLog, names: list[str], ratio: float = 0.97) -> dict[str, int]:
    """MPC ticks at which the most loaded joint used >= ``ratio`` of its torque limit, per joint."""
    r = np.asarray(log.rows.get("torque_ratio_max", []), float)
    j = np.asarray(log.rows.get("torque_ratio_argmax", []), float).astype(int)
    n = min(r.size, j.size)  # a run stopped between the two appends of a tick leaves one of them longer
    r, j = r[:n], j[:n]
    out: dict[str, int] = {}
    for k in j[r >= ratio]:
        out[names[k]] = out.get(names[k], 0) + 1
    return out


def _lift_time(plan, foot: int, t: float) -> float:
    """When ``foot`` last lifted off before t [s]."""
    return max((st.t_end for st in plan.footsteps if st.foot == foot and st.t_end <= t + 1e-9), default=0.0)


class PybulletPlant:
    """A PyBullet world driven through the whole-body QP (`acmpc.runner.Plant`): humanoids and quadrupeds.

    Plant steps are PyBullet's (1 ms).  Every ``1/wbc_rate_hz`` the state is read, contacts are
    switched (plan, early and late touchdowns from the measured contacts) and the whole-body QP
    turns the latest MPC forces into joint torques, held until the next whole-body tick.
    """

    sim = "pybullet"

    def __init__(self, run: PybulletRun, video: bool = True):
        self.run = run
        setup, env, wbc = run.setup, run.env, run.wbc
        sc = self.sc = setup.scenario
        ctrl = self.ctrl = setup.controller
        model, data = env.model, env.data
        self.dt = env.dt
        self.mpc_every = max(1, int(round(1.0 / (ctrl.settings.rate_hz * self.dt))))
        self.wbc_every = max(1, int(round(1.0 / (sc.pybullet.wbc_rate_hz * self.dt))))
        # both are whole numbers of 1 ms steps, the MPC's a multiple of the whole-body QP's (`Scenario._check_rates`)
        self.n_steps = int(round(setup.duration_s / self.dt))
        q, v = env.state()
        pin.framesForwardKinematics(model, data, q)
        self.sole_z = float(np.mean([data.oMf[fid].translation[2] for fid in wbc.sole_ids]))  # foot frames above the ground
        self.c0 = np.asarray(pin.centerOfMass(model, data, q), float)  # logged (the start, on the plan's footholds with pybullet.start_on_plan)
        self.recorder = None
        if video and sc.output.video:
            w, h = (int(x) for x in sc.output.video_size)
            self.recorder = VideoRecorder(env, period=sc.output.video_period_s, width=w, height=h)
        contacts = self.contacts = wbc.contacts
        self.feet = range(contacts.n_surfaces)
        self.forces = np.zeros((contacts.n_points, 3))
        self.heading = 0.0
        self.wbc_forces = np.zeros((contacts.n_points, 3))
        self.theta_hat = np.zeros(3)
        self.moment_hat = np.zeros(3)  # [N m] the controller's estimate of an unexplained moment (`acmpc.attitude`)
        self.tau_ratio = np.zeros(model.nv - 6)  # |tau| / limit of the torques applied now
        self.wbc_fail = 0
        self.limits_relaxed = 0
        self.torque_limits_dropped = 0  # whole-body ticks solved without the torque limits (the plant clipped)
        self.at_limit_ticks = np.zeros(model.nv - 6, int)  # MPC ticks with a joint's measured position within 0.5 deg of a URDF limit
        self.saturated = False  # since the last MPC tick: a whole-body failure (or a torque at its limit, if asked)
        self.deficit_sum, self.deficit_n = np.zeros(3), 0  # whole-body net contact force - MPC's [N] (world), summed since the last MPC tick
        self.held_axes = np.array([a in sc.pybullet.hold_adaptation_axes for a in "xyz"])
        self.held_ticks = 0
        self.wbc_ms: list[float] = []
        self.wbc_wall_s = 0.0  # [s] wall time in the whole-body controller (build + solve)
        self.contact_err: list[float] = []
        self.q, self.v = q, v
        self.rotation = pin.Quaternion(q[3:7]).toRotationMatrix()
        self.x = np.zeros(9)
        self.p_theta = np.zeros(3)
        self.foot_f: dict = {}
        self.plan_stance: list[bool] = []
        self.deficit = np.zeros(3)
        # [N] (world) the ground's measured net force minus the whole-body QP's planned one, low-passed over
        # pybullet.wbc_force_bias_s on the axes the deficit measures: the whole-body model's steady error,
        # taken off the forces the whole-body QP is asked for (0 when off)
        self.force_bias = np.zeros(3)
        self.bias_axes = np.array([sc.pybullet.adaptation_deficit_source == "measured" or a == 2 for a in range(3)])
        self.bias_on = sc.pybullet.wbc_force_bias_s > 0.0 and sc.pybullet.adaptation_deficit_source != "wbc"
        self.bias_gain = min(1.0, self.wbc_every * self.dt / sc.pybullet.wbc_force_bias_s) if self.bias_on else 0.0
        self.bias_max = sc.pybullet.wbc_force_bias_max_ratio * setup.robot.mass * float(np.linalg.norm(GRAVITY))
        self.force_cap: np.ndarray | None = None  # [N] per point foot (`_force_cap`), this MPC tick's
        self._log: RunLog | None = None
        self.leg_clearance_min = math.inf  # [m] closest the lower legs came (humanoids), at the MPC ticks
        self.leg_penetration_ticks = 0  # MPC ticks with the lower legs through each other

    def start(self, log: RunLog) -> None:
        self._log = log

    def retime_push(self, t_start: float) -> None:
        """Start the scenario's push at ``t_start`` [s] instead (the walk it is timed on starts later)."""
        if self.run.push_handle is not None:
            self.run.env.retime_external_force(self.run.push_handle, t_start)

    def meta(self) -> dict[str, Any]:
        sc = self.sc
        return dict(plant_rate_hz=1.0 / self.dt, wbc_rate_hz=sc.pybullet.wbc_rate_hz, friction=sc.pybullet.friction,
                    wbc="pinocchio+" + sc.wbc.solver, initial_com_m=self.c0.tolist())

    def sense(self, i: int) -> float:
        run, env, wbc, sc, ctrl = self.run, self.run.env, self.run.wbc, self.sc, self.ctrl
        t = env.time
        if i % self.wbc_every:  # between whole-body ticks the torques are held
            return t
        model, data = env.model, env.data
        self.q, self.v = q, v = env.state()
        self.rotation = pin.Quaternion(q[3:7]).toRotationMatrix()  # floating base orientation (world)
        self.x = x = centroidal_state(model, data, q, v)  # also fills data (joint placements, CoM) for this state
        env.set_com_estimate(x[0:3])  # point loads ahead of the CoM use it until the next whole-body tick
        pin.updateFramePlacements(model, data)  # the joint placements are this state's already
        if i % self.mpc_every == 0:
            self.heading = float(ctrl.reference.heading(t))  # planned yaw, refreshed at the MPC rate
        self.p_theta = _payload_point(run, sc, x[0:3])
        # contact switching: the plan, with early and late touchdowns from the measured contacts
        self.plan_stance = [st is not None for st in ctrl.plan.stance(t + 1e-9)]
        self.foot_f = foot_f = env.foot_forces()
        for foot, side in enumerate(env.foot_names):
            touching = foot_f[side][2] > sc.pybullet.touchdown_force_N
            down = sc.pybullet.touchdown_height_m > 0 and data.oMf[wbc.sole_ids[foot]].translation[2] - self.sole_z < sc.pybullet.touchdown_height_m
            _switch_contact(run, foot, t, self.plan_stance[foot], touching, self.dt, down)
        return t

    def mpc_inputs(self, t: float) -> MpcInputs:
        sc = self.sc
        self.deficit = self.deficit_sum / self.deficit_n if self.deficit_n else np.zeros(3)
        self.force_cap = self._force_cap()
        return MpcInputs(x=self.x, payload_point=self.p_theta, adapt=~self.held_axes if self.saturated else True,
                         force_deficit=self.deficit if sc.pybullet.adaptation_deficit else None,
                         rotation=self.rotation, force_cap=self.force_cap, limb_torque=self._limb_torque())

    def _limb_torque(self) -> LimbTorque | None:
        """Each stance limb's joint torques as tau = h + B f over its contact points' forces (quasi-static:
        tau = h_limb - sum_i J_i' f_i with J_i the point's world-aligned position Jacobian, h the Coriolis and
        gravity terms), bounded by ``pybullet.limb_torque_ratio`` times the URDF limits; None when off."""
        ratio = self.sc.pybullet.limb_torque_ratio
        R = self.ctrl.qp.limb_rows
        if ratio <= 0 or not R:
            return None
        env, wbc = self.run.env, self.run.wbc
        model, data = env.model, env.data
        if self.run.limb_cols is None:  # made by `build_pybullet`; a run built by hand may lack them
            self.run.limb_cols = limb_joint_columns(model, wbc.sole_ids)
        pin.computeJointJacobians(model, data, self.q)
        pin.updateFramePlacements(model, data)
        nle = pin.nonLinearEffects(model, data, self.q, self.v)
        n_s, n_g = len(wbc.sole_ids), self.ctrl.qp.group_size
        jac = np.zeros((n_s, R, n_g, 3))
        lo = np.full((n_s, R), -1.0)
        hi = np.full((n_s, R), 1.0)
        valid = np.array([self.run.feet[f].in_stance for f in self.feet], bool)
        for g, fid in enumerate(wbc.sole_ids):
            if not valid[g]:
                continue
            cols = self.run.limb_cols[g]
            J6 = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            for i, r in enumerate(wbc.contact_offsets(g, data.oMf[fid].rotation)):
                Ji = J6[:3, cols] - skew(r) @ J6[3:, cols]  # the point's world position Jacobian
                jac[g, : cols.size, i, :] = -Ji.T
            lim = ratio * model.effortLimit[cols]
            lo[g, : cols.size] = -lim - nle[cols]
            hi[g, : cols.size] = lim - nle[cols]
        return LimbTorque(jac=jac, lo=lo, hi=hi, valid=valid)

    def _force_cap(self) -> np.ndarray | None:
        """(feet,) [N]: the normal force each point foot's leg can push in this configuration.

        ``pybullet.force_cap_ratio`` times the largest f_z with |J' f_z e_z| <= the URDF torque limits of
        the leg's joints (J the world-aligned position Jacobian of the foot's contact point); None when off or not point feet."""
        ratio = self.sc.pybullet.force_cap_ratio
        env = self.run.env
        if ratio <= 0 or not env.quadruped:
            return None
        model, data = env.model, env.data
        caps = np.empty(len(self.run.wbc.sole_ids))
        limits = model.effortLimit[6:]
        for j, fid in enumerate(self.run.wbc.sole_ids):
            J6 = pin.computeFrameJacobian(model, data, self.q, fid, pin.LOCAL_WORLD_ALIGNED)
            frame = model.frames[fid]
            r = self.run.wbc.contact_offsets(j, (data.oMi[frame.parentJoint] * frame.placement).rotation)[0]
            tau_per_n = np.abs(J6[2, 6:] - (skew(r) @ J6[3:, 6:])[2])  # the contact point's vertical Jacobian row
            legs = tau_per_n > 1e-6
            caps[j] = ratio * float(np.min(limits[legs] / tau_per_n[legs])) if legs.any() else np.inf
        return caps

    def on_mpc(self, t: float, out: Any, log: RunLog) -> None:
        run, env, wbc, ctrl = self.run, self.run.env, self.run.wbc, self.ctrl
        contacts = self.contacts
        self.held_ticks += int(self.saturated and ctrl.estimator.enabled)
        self.saturated = False
        self.deficit_sum, self.deficit_n = np.zeros(3), 0
        self.forces = forces = out.forces
        self.theta_hat = out.info.theta_hat
        self.moment_hat = out.info.moment_hat
        foot_f, q = self.foot_f, self.q
        log.record(
            **{f"foot_force_{n.lower()}": foot_f[n] for n in env.foot_names},
            **{f"mpc_force_{n.lower()}": forces[contacts.slice(k)].sum(0) for k, n in enumerate(env.foot_names)},
            torque_clipped=float(env.clipped.any()),
            torque_ratio_max=float(np.max(self.tau_ratio)),
            torque_ratio_argmax=float(np.argmax(self.tau_ratio)),
            **{f"wbc_force_{n.lower()}": self.wbc_forces[contacts.slice(k)].sum(0) for k, n in enumerate(env.foot_names)},
            wbc_force_deficit=self.deficit,
            wbc_force_bias=self.force_bias,
            base_rpy=pin.rpy.matrixToRpy(self.rotation),  # floating base roll, pitch, yaw [rad] (world)
        )
        if self.force_cap is not None:  # [N] per foot: the MPC's cap on its normal force this tick
            log.record(force_cap=self.force_cap)
        clearance = env.leg_clearance()  # [m] between the lower legs (< 0: through each other; no self-collision here)
        if clearance is not None:
            log.record(leg_clearance=clearance)
            self.leg_clearance_min = min(self.leg_clearance_min, clearance)
            self.leg_penetration_ticks += int(clearance < 0.0)
        if t >= SETTLE_S and all(run.feet[f].in_stance for f in self.feet) and all(self.plan_stance):
            meas = sum(foot_f[n] for n in env.foot_names)
            self.contact_err.append(float(np.linalg.norm(meas - forces.sum(0))))
        qj = q[wbc._lim_q]
        near = (qj >= wbc.q_max - LIMIT_TOUCH_RAD) | (qj <= wbc.q_min + LIMIT_TOUCH_RAD)
        self.at_limit_ticks[wbc._lim_v[near] - 6] += 1

    def advance(self, i: int, t: float) -> bool:
        run, env, wbc, sc, ctrl = self.run, self.run.env, self.run.wbc, self.sc, self.ctrl
        if i % self.wbc_every:
            env.step()
            return False
        m = run.setup.robot.mass
        feet, contacts, x, q, v = self.feet, self.contacts, self.x, self.q, self.v
        c_ref, v_ref, _ = ctrl.reference.sample(t)
        c_ref = c_ref + ctrl.com_shift
        stance = tuple(run.feet[f].in_stance for f in feet)
        f_cmd = self.forces.copy()
        for foot in feet:
            if not stance[foot]:
                f_cmd[contacts.slice(foot)] = 0.0
        a_com = (self.forces.sum(0) + m * GRAVITY + self.theta_hat) / m
        f_wbc = f_cmd
        if self.bias_on:  # ask for less of what the ground gives beyond the plan, spread as the normal forces are
            fz = np.maximum(f_cmd[:, 2], 0.0)
            if fz.sum() > 1.0:
                f_wbc = f_cmd - np.outer(fz / fz.sum(), self.force_bias)
        cmd = WbcCommand(
            stance=stance,
            forces=f_wbc,
            com=c_ref,
            com_vel=v_ref,
            com_acc=a_com,
            heading=self.heading,
            swing=tuple(
                None if stance[f] else _swing_target(run, f, t, run.feet[f].late_since, self.sole_z) for f in feet
            ),
            external=_external_estimate(run, sc, self.theta_hat, self.p_theta),
            external_moments=((wbc.model.frames[wbc.base_id].name, self.moment_hat),) if np.any(self.moment_hat) else (),
            payload_moment=cross(self.p_theta - x[0:3], self.theta_hat) + self.moment_hat,
        )
        t_wbc = time.perf_counter()
        res = wbc.compute(q, v, cmd)
        self.wbc_wall_s += time.perf_counter() - t_wbc
        if i % self.mpc_every == 0:  # where each foot is and where the swing wanted it (nan in stance) [m]
            self._log.record(
                foot_z=[wbc.data.oMf[fid].translation[2] for fid in wbc.sole_ids],
                foot_xy=[wbc.data.oMf[fid].translation[:2] for fid in wbc.sole_ids],
                swing_target_z=[np.nan if tg is None else tg.position[2] for tg in cmd.swing],
                swing_target_xy=[np.full(2, np.nan) if tg is None else tg.position[:2] for tg in cmd.swing],
            )
        self.wbc_ms.append(res.solve_ms)
        if res.status != "solved":
            self.wbc_fail += 1
        self.limits_relaxed += int(res.limits_relaxed)
        self.torque_limits_dropped += int(res.torque_limits_dropped)
        tau = res.tau
        self.tau_ratio = np.abs(tau) / wbc.tau_max
        if res.status != "solved" or res.torque_limits_dropped or np.max(self.tau_ratio) >= sc.pybullet.hold_adaptation_torque_ratio:
            self.saturated = True
        source = sc.pybullet.adaptation_deficit_source
        measured = env.total_contact_force() if source != "wbc" else None  # the ground's net force now (the last torques' effect)
        planned = res.forces.sum(0) if res.status == "solved" else None
        if self.bias_on and planned is not None:
            gap = np.where(self.bias_axes, measured - planned, 0.0)
            self.force_bias = np.clip(self.force_bias + self.bias_gain * (gap - self.force_bias), -self.bias_max, self.bias_max)
        if source == "measured":
            self.deficit_sum += measured - f_cmd.sum(0)
            self.deficit_n += 1
        elif planned is not None:
            realised = planned.copy()
            if source == "measured_vertical":  # the ground's weight, the plan's sideways force
                realised[2] = measured[2]
            self.deficit_sum += realised - f_cmd.sum(0)
            self.deficit_n += 1
        self.wbc_forces = res.forces
        env.set_torques(tau)
        env.step()
        return _fallen(env, q)

    def elapsed(self) -> float:
        return self.run.env.time

    def wall_parts(self) -> dict[str, float]:
        """Wall time [s] so far in PyBullet's own stepping and in the whole-body controller."""
        return {"pybullet_step": self.run.env.step_wall_s, "wbc": self.wbc_wall_s}

    def finish(self, summary: dict[str, Any], wall_s: float, out_dir: Path | None) -> None:
        env, wbc_ms, contact_err = self.run.env, self.wbc_ms, self.contact_err
        render_s = 1e-3 * sum(self.recorder.render_ms) if self.recorder is not None else 0.0
        summary.update(
            real_time_factor_without_video=env.time / max(wall_s - render_s, 1e-9),
            video_render_s=render_s,
            wbc_failures=self.wbc_fail,
            wbc_limits_relaxed=self.limits_relaxed,
            wbc_torque_limits_dropped=self.torque_limits_dropped,
            limb_rows_dropped=self.ctrl.limb_rows_dropped,
            position_limit_ticks={n: int(c) for n, c in zip(env.joint_names, self.at_limit_ticks) if c},
            adaptation_held_ticks=self.held_ticks,
            leg_clearance_min_m=None if not math.isfinite(self.leg_clearance_min) else self.leg_clearance_min,
            leg_penetration_ticks=self.leg_penetration_ticks if math.isfinite(self.leg_clearance_min) else None,
            wbc_solve_ms={"median": float(np.median(wbc_ms)) if wbc_ms else None, "p99": float(np.percentile(wbc_ms, 99)) if wbc_ms else None},
            torque_clip_counts={n: int(c) for n, c in zip(env.joint_names, env.clip_counts) if c},
            torque_saturated_ticks=_saturation(self._log, env.joint_names) if self._log is not None else {},
            touchdowns=[f.touchdowns for f in self.run.feet],
            early_touchdowns=[f.early for f in self.run.feet],
            late_touchdowns=[f.late for f in self.run.feet],
            stance_force_err_N={"median": float(np.median(contact_err)) if contact_err else None, "max": float(np.max(contact_err)) if contact_err else None},
        )
        if out_dir is not None and self.recorder is not None and self.recorder.frames:
            try:
                summary["video"] = str(self.recorder.save(out_dir / "video.gif"))
            except Exception as exc:  # noqa: BLE001 - the video must not lose the run
                summary["video_error"] = str(exc)

    def close(self) -> None:
        self.run.env.close()


def run_pybullet(run: PybulletRun, out_dir: Path | None = None, progress: bool = False, video: bool = True) -> dict[str, Any]:
    """Run the PyBullet closed loop; write log.npz, summary.json, plots and video; return the summary."""
    plant = PybulletPlant(run, video=video)
    return run_closed_loop(run.setup, plant, out_dir, progress)
