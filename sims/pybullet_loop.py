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

from acmpc.centroidal_sim import Setup, build_setup, run_meta, true_disturbance
from acmpc.config import Scenario
from acmpc.contacts import ContactSet, ContactSurface
from acmpc.controller import rot_z
from acmpc.exceptions import ConfigError
from acmpc.model import GRAVITY
from acmpc.robot import QuadrupedParams, centroidal_state
from acmpc.runlog import RunLog, friction_violation
from acmpc.wbc import SwingTarget, WbcCommand, WholeBodyController

from .pybullet_env import HumanoidEnv, Terrain, VideoRecorder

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

    def __post_init__(self) -> None:
        if not self.feet:
            self.feet = [FootSwitch() for _ in range(self.wbc.contacts.n_surfaces)]


def _yaw(R: np.ndarray) -> float:
    return float(math.atan2(R[1, 0], R[0, 0]))


def _min_jerk(s: float) -> tuple[float, float]:
    s = min(max(s, 0.0), 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


def build_pybullet(sc: Scenario, solver: str | None = None) -> PybulletRun:
    """The controller of `build_setup`, a PyBullet world with the payload, and the whole-body QP."""
    setup = build_setup(sc, solver)
    robot = setup.robot
    pb = sc.pybullet
    terrain = Terrain(kind=pb.terrain, height_m=pb.terrain_height_m, block_m=pb.terrain_block_m, seed=pb.terrain_seed)
    env = HumanoidEnv(robot.spec, gui=pb.gui, lateral_friction=pb.friction, params=robot, terrain=terrain)
    model = env.model
    # the whole-body QP's contacts: the same surfaces as the MPC's, their points in the foot frames (a
    # sole's corners; a point foot's sphere bottom, below its frame along world z: see acmpc.wbc)
    if isinstance(robot, QuadrupedParams):
        contacts = ContactSet(tuple(ContactSurface(f, np.array([[0.0, 0.0, -robot.spec.foot_radius]])) for f in robot.spec.foot_frames))
        torso = robot.spec.trunk_frame
    else:
        contacts = ContactSet(tuple(ContactSurface(sole.frame, np.asarray(sole.corners, float)) for sole in (robot.left, robot.right)))
        torso = "torso_2_link" if model.existFrame("torso_2_link") else model.frames[2].name
    wbc = WholeBodyController(
        model,
        contacts,
        torso,
        np.asarray(robot.q_ref, float),
        sc.wbc,
    )
    loaded = sc.payload.mass > 0 or np.any(np.asarray(sc.payload.force) != 0)
    if loaded and sc.payload.kind == "point" and not model.existFrame(sc.payload.link):
        env.close()
        raise ConfigError("payload.link", f"no link {sc.payload.link!r} in the {robot.name} model")
    add_disturbances(env, sc, push_start_s=setup.push_start_s)
    # the plan starts where the robot stands
    return PybulletRun(setup=setup, env=env, wbc=wbc)


def add_disturbances(env: HumanoidEnv, sc: Scenario, push_start_s: float) -> None:
    """The scenario's payload and push in the PyBullet world (unknown to every controller).

    A box is held by the hands; a point load acts at ``payload.offset`` from the CoM in the
    heading frame (``offset_frame = "heading"``) or at a point fixed in ``payload.link``'s URDF
    frame (``"link"``).  ``push_start_s`` [s]: when the push starts on this controller's clock.
    """
    pl = sc.payload
    if pl.mass > 0 or np.any(np.asarray(pl.force) != 0):
        if pl.kind == "box" and env.quadruped:  # strapped on the trunk at payload.offset (trunk frame)
            env.add_box_on_link(pl.mass, pl.box_size, env.spec.trunk_frame, offset=pl.offset)
        elif pl.kind == "box":
            env.add_box_payload(pl.mass, size=pl.box_size)
            if np.any(np.asarray(pl.force) != 0):
                env.add_external_force(pl.force, env.spec.hand_frames[0], t_start=pl.start_s)
        else:
            weight = pl.mass * GRAVITY + np.asarray(pl.force, float)
            offset = np.asarray(pl.offset, float)
            if pl.offset_frame == "link":
                env.add_external_force(weight, pl.link, link_point=offset, t_start=pl.start_s, ramp_s=pl.ramp_s)
            else:
                env.add_external_force(weight, pl.link, com_offset_world=offset, offset_in_heading=True, t_start=pl.start_s, ramp_s=pl.ramp_s)
    if sc.push.duration_s > 0:
        env.push(sc.push.force, sc.push.link, t_start=push_start_s, duration=sc.push.duration_s)


def _payload_point(run: PybulletRun, sc: Scenario, com: np.ndarray) -> np.ndarray:
    """p_theta [m] world, known from kinematics (the same definition as the plant's): the hands'
    midpoint for a box; CoM + offset turned by the measured heading (root link yaw); or the
    point fixed in the carrying link's URDF frame (``payload.offset_frame = "link"``)."""
    d = run.wbc.data
    m = run.wbc.model
    pl = sc.payload
    if pl.kind == "box" and run.env.quadruped:  # on the trunk: the controller knows the trunk, not the offset
        return d.oMf[m.getFrameId(run.env.spec.trunk_frame)].translation.copy()
    if pl.kind == "box":
        pts = [d.oMf[m.getFrameId(f)].translation for f in run.setup.robot.spec.hand_frames]
        return np.mean(pts, axis=0)
    if pl.offset_frame == "link":
        return d.oMf[m.getFrameId(pl.link)].act(np.asarray(pl.offset, float))
    return com + rot_z(_yaw(d.oMf[run.wbc.base_id].rotation)) @ np.asarray(pl.offset, float)


def _external_estimate(run: PybulletRun, sc: Scenario, theta_hat: np.ndarray, p_theta: np.ndarray):
    """theta_hat as generalised-force input to the WBC: half on each hand, or at the point on the link."""
    if sc.payload.kind == "box" and run.env.quadruped:
        return ((run.env.spec.trunk_frame, np.zeros(3), theta_hat),)
    if sc.payload.kind == "box":
        return tuple((f, np.zeros(3), 0.5 * theta_hat) for f in run.setup.robot.spec.hand_frames)
    link = sc.payload.link
    m = run.wbc.model
    if not m.existFrame(link):
        return ()
    origin = run.wbc.data.oMf[m.getFrameId(link)].translation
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
        pos[2] = sole_z - LATE_DESCENT_SPEED * dt
        return SwingTarget(pos, np.array([0.0, 0.0, -LATE_DESCENT_SPEED]), np.zeros(3), float(step.yaw))
    pos, vel, acc, yaw = traj
    nxt = plan.next_footstep(foot, t)
    pos = np.asarray(pos, float).copy()
    vel = np.asarray(vel, float).copy()
    pos[2] += sole_z
    if nxt is not None:
        delta = ctrl.step_adjustments.get(nxt.index, np.zeros(2))
        prev_end = max((s.t_end for s in plan.footsteps if s.foot == foot and s.t_end <= t + 1e-9), default=t)
        T = max(nxt.t_start - prev_end, 1e-3)
        b, bd = _min_jerk((t - prev_end) / T)
        shift = rot_z(nxt.yaw)[:, :2] @ delta
        pos += b * shift
        vel += bd / T * shift
    return SwingTarget(pos, vel, np.asarray(acc, float), float(yaw))


def _land(run: PybulletRun, foot: int, step) -> None:
    """Tell the controller where ``step`` actually landed (the measured sole pose)."""
    model, data = run.wbc.model, run.env.data
    oMf = data.oMf[run.wbc.sole_ids[foot]]
    centre = oMf.translation.copy()
    centre[2] = 0.0
    run.setup.controller.land(step, centre, _yaw(oMf.rotation))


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
    x, y, z, w = q[3:7]
    r22 = 1.0 - 2.0 * (x * x + y * y)  # R[2, 2] of the base orientation
    return bool(q[2] < env.min_base_height or np.arccos(np.clip(r22, -1.0, 1.0)) > env.max_tilt)


def _saturation(log: RunLog, names: list[str], ratio: float = 0.97) -> dict[str, int]:
    """MPC ticks at which the most loaded joint used >= ``ratio`` of its torque limit, per joint."""
    r = np.asarray(log.rows.get("torque_ratio_max", []), float)
    j = np.asarray(log.rows.get("torque_ratio_argmax", []), float).astype(int)
    out: dict[str, int] = {}
    for k in j[r >= ratio]:
        out[names[k]] = out.get(names[k], 0) + 1
    return out


def _lift_time(plan, foot: int, t: float) -> float:
    """When ``foot`` last lifted off before t [s]."""
    return max((st.t_end for st in plan.footsteps if st.foot == foot and st.t_end <= t + 1e-9), default=0.0)


def run_pybullet(run: PybulletRun, out_dir: Path | None = None, progress: bool = False, video: bool = True) -> dict[str, Any]:
    """Run the PyBullet closed loop; write log.npz, summary.json, plots and video; return the summary."""
    setup, env, wbc = run.setup, run.env, run.wbc
    sc = setup.scenario
    ctrl = setup.controller
    s = ctrl.settings
    robot = setup.robot
    model, data = env.model, env.data
    m = robot.mass
    dt = env.dt
    mpc_every = max(1, int(round(1.0 / (s.rate_hz * dt))))
    wbc_every = max(1, int(round(1.0 / (sc.pybullet.wbc_rate_hz * dt))))
    n_steps = int(round(setup.duration_s / dt))
    q, v = env.state()
    pin.framesForwardKinematics(model, data, q)
    sole_z = float(np.mean([data.oMf[fid].translation[2] for fid in wbc.sole_ids]))  # foot frames above the ground
    c0 = np.asarray(pin.centerOfMass(model, data, q), float)  # logged: the plan assumes the soles' midpoint at the origin
    log = RunLog(
        meta=run_meta(
            setup,
            "pybullet",
            plant_rate_hz=1.0 / dt,
            wbc_rate_hz=sc.pybullet.wbc_rate_hz,
            friction=sc.pybullet.friction,
            wbc="pinocchio+" + sc.wbc.solver,
            initial_com_m=c0.tolist(),
        )
    )
    recorder = None
    if video and sc.output.video:
        w, h = (int(x) for x in sc.output.video_size)
        recorder = VideoRecorder(env, period=sc.output.video_period_s, width=w, height=h)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, unit="ms", desc="pybullet", leave=False)
    contacts = wbc.contacts
    feet = range(contacts.n_surfaces)
    forces = np.zeros((contacts.n_points, 3))
    heading = 0.0
    wbc_forces = np.zeros((contacts.n_points, 3))
    theta_hat = np.zeros(3)
    moment_hat = np.zeros(3)  # [N m] the controller's estimate of an unexplained moment (`acmpc.attitude`)
    tau = np.zeros(model.nv - 6)
    tau_ratio = np.zeros(model.nv - 6)  # |tau| / limit of the torques applied now
    fell = False
    partial = True
    error = None
    wbc_fail = 0
    limits_relaxed = 0
    at_limit_ticks = np.zeros(model.nv - 6, int)  # MPC ticks with a joint's measured position within 0.5 deg of a URDF limit
    saturated = False  # since the last MPC tick: a whole-body failure (or a torque at its limit, if asked)
    deficit_sum, deficit_n = np.zeros(3), 0  # whole-body net contact force - MPC's [N] (world), summed since the last MPC tick
    held_axes = np.array([a in sc.pybullet.hold_adaptation_axes for a in "xyz"])
    held_ticks = 0
    wbc_ms: list[float] = []
    contact_err: list[float] = []
    wall0 = time.perf_counter()
    t = 0.0
    try:
        for i in range(n_steps):
            t = env.time
            if i % wbc_every:  # between whole-body ticks the torques are held
                env.step()
                continue
            q, v = env.state()
            x = centroidal_state(model, data, q, v)  # also fills data (CoM, frames) for this state
            env.set_com_estimate(x[0:3])  # point loads ahead of the CoM use it until the next whole-body tick
            pin.framesForwardKinematics(model, data, q)
            if i % mpc_every == 0:
                heading = float(ctrl.reference.heading(t))  # planned yaw, refreshed at the MPC rate
            p_theta = _payload_point(run, sc, x[0:3])
            # contact switching: the plan, with early and late touchdowns from the measured contacts
            plan_stance = [st is not None for st in ctrl.plan.stance(t + 1e-9)]
            foot_f = env.foot_forces()
            for foot, side in enumerate(env.foot_names):
                touching = foot_f[side][2] > sc.pybullet.touchdown_force_N
                down = sc.pybullet.touchdown_height_m > 0 and data.oMf[wbc.sole_ids[foot]].translation[2] - sole_z < sc.pybullet.touchdown_height_m
                _switch_contact(run, foot, t, plan_stance[foot], touching, dt, down)
            if i % mpc_every == 0:
                deficit = deficit_sum / deficit_n if deficit_n else np.zeros(3)
                out = ctrl.step(t, x, payload_point=p_theta, adapt=~held_axes if saturated else True,
                                force_deficit=deficit if sc.pybullet.adaptation_deficit else None,
                                rotation=pin.Quaternion(q[3:7]).toRotationMatrix())
                moment_hat = out.info.moment_hat
                held_ticks += int(saturated and ctrl.estimator.enabled)
                saturated = False
                deficit_sum, deficit_n = np.zeros(3), 0
                forces = out.forces
                theta_hat = out.info.theta_hat
                com_ref, _, _ = ctrl.reference.sample(t)
                yaw = ctrl.horizon_contacts(t).yaw[0]
                viol = friction_violation(out.forces, out.active, yaw, s.mu_bar, s.f_min)
                log.record_tick(out, x, com_ref, true_disturbance(sc, t) + sc.push.force_at(t, setup.push_start_s), viol)
                log.record(
                    **{f"foot_force_{n.lower()}": foot_f[n] for n in env.foot_names},
                    **{f"mpc_force_{n.lower()}": forces[contacts.slice(k)].sum(0) for k, n in enumerate(env.foot_names)},
                    torque_clipped=float(env.clipped.any()),
                    torque_ratio_max=float(np.max(tau_ratio)),
                    torque_ratio_argmax=float(np.argmax(tau_ratio)),
                    **{f"wbc_force_{n.lower()}": wbc_forces[contacts.slice(k)].sum(0) for k, n in enumerate(env.foot_names)},
                    wbc_force_deficit=deficit,
                    base_rpy=pin.rpy.matrixToRpy(pin.Quaternion(q[3:7]).toRotationMatrix()),  # floating base roll, pitch, yaw [rad] (world)
                )
                if t >= SETTLE_S and all(run.feet[f].in_stance for f in feet) and all(plan_stance):
                    meas = sum(foot_f[n] for n in env.foot_names)
                    contact_err.append(float(np.linalg.norm(meas - forces.sum(0))))
                qj = q[wbc._lim_q]
                near = (qj >= wbc.q_max - LIMIT_TOUCH_RAD) | (qj <= wbc.q_min + LIMIT_TOUCH_RAD)
                at_limit_ticks[wbc._lim_v[near] - 6] += 1
                if bar is not None:
                    bar.update(mpc_every)
            # the whole-body tick
            c_ref, v_ref, _ = ctrl.reference.sample(t)
            c_ref = c_ref + ctrl.com_shift
            stance = tuple(run.feet[f].in_stance for f in feet)
            f_cmd = forces.copy()
            for foot in feet:
                if not stance[foot]:
                    f_cmd[contacts.slice(foot)] = 0.0
            a_com = (forces.sum(0) + m * GRAVITY + theta_hat) / m
            cmd = WbcCommand(
                stance=stance,
                forces=f_cmd,
                com=c_ref,
                com_vel=v_ref,
                com_acc=a_com,
                heading=heading,
                swing=tuple(
                    None if stance[f] else _swing_target(run, f, t, run.feet[f].late_since, sole_z) for f in feet
                ),
                external=_external_estimate(run, sc, theta_hat, p_theta),
                external_moments=((wbc.model.frames[wbc.base_id].name, moment_hat),) if np.any(moment_hat) else (),
                payload_moment=np.cross(p_theta - x[0:3], theta_hat) + moment_hat,
            )
            res = wbc.compute(q, v, cmd)
            if i % mpc_every == 0:  # where each foot is and where the swing wanted it (nan in stance) [m]
                log.record(
                    foot_z=[wbc.data.oMf[fid].translation[2] for fid in wbc.sole_ids],
                    swing_target_z=[np.nan if tg is None else tg.position[2] for tg in cmd.swing],
                )
            wbc_ms.append(res.solve_ms)
            if res.status != "solved":
                wbc_fail += 1
            limits_relaxed += int(res.limits_relaxed)
            tau = res.tau
            tau_ratio = np.abs(tau) / wbc.tau_max
            if res.status != "solved" or np.max(tau_ratio) >= sc.pybullet.hold_adaptation_torque_ratio:
                saturated = True
            if res.status == "solved":
                deficit_sum += res.forces.sum(0) - f_cmd.sum(0)
                deficit_n += 1
            wbc_forces = res.forces
            env.set_torques(tau)
            env.step()
            if _fallen(env, q):
                fell = True
                break
        partial = False
    except BaseException as exc:  # noqa: BLE001 - the log must be written whatever happened
        error = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - wall0
        render_s = 1e-3 * sum(recorder.render_ms) if recorder is not None else 0.0
        summary = log.summary(fell=fell, wall_time_s=wall, duration_s=env.time, partial=partial, error=error)
        summary.update(
            real_time_factor_without_video=env.time / max(wall - render_s, 1e-9),
            video_render_s=render_s,
            wbc_failures=wbc_fail,
            wbc_limits_relaxed=limits_relaxed,
            position_limit_ticks={n: int(c) for n, c in zip(env.joint_names, at_limit_ticks) if c},
            adaptation_held_ticks=held_ticks,
            wbc_solve_ms={"median": float(np.median(wbc_ms)) if wbc_ms else None, "p99": float(np.percentile(wbc_ms, 99)) if wbc_ms else None},
            torque_clip_counts={n: int(c) for n, c in zip(env.joint_names, env.clip_counts) if c},
            torque_saturated_ticks=_saturation(log, env.joint_names),
            touchdowns=[f.touchdowns for f in run.feet],
            early_touchdowns=[f.early for f in run.feet],
            late_touchdowns=[f.late for f in run.feet],
            stance_force_err_N={"median": float(np.median(contact_err)) if contact_err else None, "max": float(np.max(contact_err)) if contact_err else None},
        )
        if out_dir is not None:
            if recorder is not None and recorder.frames:
                try:
                    summary["video"] = str(recorder.save(out_dir / "video.gif"))
                except Exception as exc:  # noqa: BLE001 - the video must not lose the run
                    summary["video_error"] = str(exc)
            log.save_with_plots(out_dir, summary, sc.output.plots)
        env.close()
    return summary
