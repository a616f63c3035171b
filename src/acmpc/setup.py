"""What a run is made of, from a `Scenario`: robot, contacts, plan, QP backend and controller (no simulator).

`build_setup` is shared by every plant (`acmpc.centroidal_sim`, `acmpc_sims.pybullet_loop`) and by
users who drive `Setup.controller` from their own loop.
"""

from __future__ import annotations

import dataclasses

from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import Scenario
from .contacts import ContactSet, ContactSurface, point_foot
from .controller import AdaptiveMpcController, ReanchorSettings, RecoverySettings
from .exceptions import ConfigError, SolverUnavailableError
from .model import GRAVITY
from .planning import FeetGeometry, TrotGeometry, validate_two_foot_command, plan_trot, plan_walk
from .qp import QPSettings, make_backend
from .robot import QuadrupedParams, RobotParams, is_quadruped, load_quadruped, load_robot, quadruped_spec, robot_spec


@dataclass
class Setup:
    """Everything a run is made of, built from a `Scenario`."""

    scenario: Scenario
    robot: RobotParams
    controller: AdaptiveMpcController
    duration_s: float
    x0: np.ndarray
    push_start_s: float = 0.0  # [s] when the scenario's push starts on this plan's clock
    warnings: tuple[str, ...] = ()  # what the scenario asks for that this run will not do (`scenario_warnings`)


def scenario_warnings(sc: Scenario, duration_s: float, push_start_s: float) -> tuple[str, ...]:
    """Events a run of ``duration_s`` [s] would drop without a word: a payload, push or [[schedule]] entry that
    starts at or after the run's end, or a run shorter than one MPC period (one tick)."""
    out = []
    if duration_s < 1.0 / sc.mpc.rate_hz:
        out.append(f"duration_s: the run ({duration_s:g} s) is shorter than one MPC period (1 / mpc.rate_hz = {1.0 / sc.mpc.rate_hz:g} s): "
                   "only the tick at t = 0 runs")
    p = sc.payload
    if (p.mass > 0 or any(p.force)) and not p.profile and p.start_s >= duration_s:
        out.append(f"payload.start_s = {p.start_s:g} s is at or after the run's end ({duration_s:g} s): the payload never acts")
    if any(sc.push.force) and sc.push.duration_s > 0 and push_start_s >= duration_s:
        out.append(f"push: it starts at {push_start_s:g} s, at or after the run's end ({duration_s:g} s): no push")
    for i, change in enumerate(sc.schedule):
        if change.t >= duration_s:
            out.append(f"schedule[{i}].t = {change.t:g} s is at or after the run's end ({duration_s:g} s): never applied")
    return tuple(out)


def robot_contacts(robot: RobotParams) -> ContactSet:
    """The robot's contact surfaces in the planner's foot order: each sole's corners about its centre (sole frame) [m]."""
    surfaces = []
    for sole in (robot.left, robot.right):
        centre = sole.corners.mean(axis=0)
        surfaces.append(ContactSurface(sole.frame, np.asarray(sole.corners, float) - centre))
    return ContactSet(tuple(surfaces))


#: where each `FeetGeometry` field of a biped comes from (its error names these robot.* keys)
_FEET_SOURCES = {
    "feet.foot_spacing": "feet (the sole frames' distance; robot.sole_half_extents, robot.foot_frames)",
    "feet.sole_half_extents": "soles (robot.sole_half_extents)",
    "feet.com_height": "CoM height above the soles (robot.sole_offset, robot.joint_overrides, the URDF)",
    "feet.com_offset": "CoM offset from the feet's centre (robot.joint_overrides, the URDF)",
}


def build_setup(sc: Scenario, solver: str | None = None) -> Setup:
    """Robot, plan, backend and controller for a scenario (the simulator is separate).

    A humanoid (two soles) walks (`plan_walk`, replanning and recovery steps available); a
    quadruped (four point feet) trots (`plan_trot`; replanning for a command schedule)."""
    feet: FeetGeometry | None
    trot: TrotGeometry | None = None
    if is_quadruped(sc.robot):
        robot = load_quadruped(quadruped_spec(sc.robot))
        contacts = ContactSet(tuple(point_foot(f) for f in robot.spec.foot_frames))
        trot = TrotGeometry(robot.feet[:, :2], robot.com_height)
        plan, reference = plan_trot(sc.walk, trot.feet_offsets, trot.com_height)
        feet = None
    else:
        for change in sc.schedule:  # refused before the run, not at the change (`plan_walk` refuses walk.gait)
            validate_two_foot_command(change.applied_to(sc.walk))
        robot = load_robot(robot_spec(sc.robot))
        contacts = robot_contacts(robot)
        try:
            feet = FeetGeometry(
                foot_spacing=robot.foot_spacing,
                sole_half_extents=tuple(robot.left.half_extents),
                com_height=robot.com_height,
                com_offset=tuple(robot.com_offset),
            )
        except ConfigError as exc:  # the geometry comes from the robot's model and its robot.* fields: name those
            raise ConfigError(f"robot ({exc.field})", f"the robot's {_FEET_SOURCES.get(exc.field, 'geometry')} "
                              f"does not make a walkable stance: {str(exc).split(': ', 1)[-1]}") from None
        plan, reference = plan_walk(sc.walk, feet)
    sc = with_default_links(sc, robot)
    try:
        backend = make_backend(
            solver or sc.solver.name,
            QPSettings(
                eps_abs=sc.solver.eps_abs,
                warm_start=sc.solver.warm_start,
                dense=sc.solver.dense,
                kkt_solver=sc.solver.kkt_solver,
                pattern_pool=sc.solver.pattern_pool,
                max_iter=sc.solver.max_iter or None,
                time_limit_s=1e-3 * sc.mpc.time_budget_ms if sc.mpc.time_budget_ms > 0 else None,
            ),
        )
    except SolverUnavailableError as exc:
        raise ConfigError("solver.name", str(exc)) from None
    mpc = sc.effective_mpc()
    controller = AdaptiveMpcController(
        mass=robot.mass,
        contacts=contacts,
        plan=plan,
        reference=reference,
        settings=mpc,
        gains=sc.effective_gains(),
        backend=backend,
        payload_offset=payload_offset(sc, robot),
        shift_com=sc.controller.com_shift,
        warm_start=sc.solver.warm_start,
        yaw_inertia=float(robot.inertia[2, 2]),
        inertia=np.asarray(robot.inertia, float),
        attitude=sc.attitude,
        feet=feet,
        trot=trot,
        command=sc.walk,
        recovery=RecoverySettings(sc.controller.recovery, sc.controller.recovery_threshold_m, sc.controller.recovery_min_steps),
        step_timing=sc.controller.step_timing_settings(),
        reanchor=ReanchorSettings(sc.controller.reanchor, sc.controller.reanchor_threshold_m),
        start=sc.controller.start_settings(),
    )
    duration = sc.duration_s if sc.duration_s > 0 else plan.duration
    c0, _, _ = reference.sample(0.0)
    x0 = np.concatenate([c0, np.zeros(6)])
    push_start_s = sc.push.start_time(plan.stepping_interval())
    return Setup(scenario=sc, robot=robot, controller=controller, duration_s=float(duration), x0=x0,
                 push_start_s=push_start_s, warnings=scenario_warnings(sc, float(duration), push_start_s))


def with_default_links(sc: Scenario, robot: RobotParams | QuadrupedParams) -> Scenario:
    """``sc`` with the links left "" named: ``payload.link`` the URDF's root link, ``push.link`` the torso
    the whole-body QP holds upright (`acmpc.robot.torso_link`)."""
    if sc.payload.link and sc.push.link:
        return sc
    from .robot import load_pinocchio_model, root_link, torso_link

    model = load_pinocchio_model(robot.spec)  # type: ignore[arg-type]
    return dataclasses.replace(
        sc,
        payload=dataclasses.replace(sc.payload, link=sc.payload.link or root_link(model)),
        push=dataclasses.replace(sc.push, link=sc.push.link or torso_link(model, robot)),
    )


def payload_offset(sc: Scenario, robot: RobotParams | QuadrupedParams) -> np.ndarray:
    """Where theta acts relative to the CoM, heading frame [m]: the hands for a humanoid's box (a
    quadruped's box sits on its trunk at `payload.offset`), `payload.offset` for a point in the
    heading frame, and for a point on a link (``offset_frame = "link"``) where that point is at
    the reference configuration (the centroidal plant has no joint motion)."""
    pl = sc.payload
    if pl.kind == "box" and isinstance(robot, RobotParams):
        return np.asarray(robot.hands_offset, float)
    if pl.offset_frame == "link":
        import pinocchio as pin

        from .robot import frame_id, load_pinocchio_model

        model = load_pinocchio_model(robot.spec)
        if not model.existFrame(pl.link):
            raise ConfigError("payload.link", f"no frame {pl.link!r} in the {robot.name} model")
        data = model.createData()
        q = np.asarray(robot.q_ref, float)
        pin.framesForwardKinematics(model, data, q)
        com = pin.centerOfMass(model, data, q)
        return np.asarray(data.oMf[frame_id(model, pl.link)].act(np.asarray(pl.offset, float)) - com, float)
    return np.asarray(pl.offset, float)


def true_disturbance(sc: Scenario, t: float) -> np.ndarray:
    """theta [N] (world) acting at time t: payload weight plus the explicit force."""
    ramp = sc.payload.fraction_at(t)
    if ramp == 0.0:
        return np.zeros(3)
    return ramp * (sc.payload.mass * GRAVITY + np.asarray(sc.payload.force, float))


def run_meta(setup: Setup, sim: str, **extra: Any) -> dict[str, Any]:
    """The summary fields that describe a run (both simulators)."""
    sc, ctrl = setup.scenario, setup.controller
    s = ctrl.settings
    meta = dict(
        sim=sim,
        robot=setup.robot.name,
        solver=ctrl.backend.name,
        adaptive=bool(sc.controller.adaptive),
        stability_constraints=bool(sc.controller.stability_constraints),
        mass_kg=setup.robot.mass,
        payload_mass_kg=sc.payload.mass,
        payload_kind=sc.payload.kind,
        payload_offset_m=ctrl.payload_offset.tolist() if ctrl.payload_offset is not None else None,
        disturbance_force_N=list(sc.payload.force),
        mpc_rate_hz=s.rate_hz,
        horizon=s.horizon,
        horizon_dt_s=s.dt,
        lyapunov_scope=s.lyapunov,
        eta_scope=s.eta,
        eta_form=s.eta_form,
    )
    meta.update(extra)
    return meta
