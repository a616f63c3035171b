"""One closed loop for every plant: the MPC tick, the log and a finish that never loses the run.

A *plant* is what the controller drives: the exact centroidal dynamics
(`acmpc.centroidal_sim.CentroidalPlant`) or a PyBullet world with its
whole-body layer (`acmpc_sims.pybullet_loop.PybulletPlant`, humanoids and
quadrupeds).  A new simulator or robot is a new plant (or a config), not
another loop.  After ``plant.start(log)``, each plant step ``i``::

    t = plant.sense(i)                        read the state (and switch contacts)
    every plant.mpc_every steps:
        out = controller.step(t, **plant.mpc_inputs(t))      the MPC tick
        log.record_tick(...); plant.on_mpc(t, out, log)
    fell = plant.advance(i, t)                apply the latest command, integrate one step

On an exception or Ctrl-C the log so far is written with ``partial: true``
and the exception is re-raised.  This module imports no simulator.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from .runlog import RunLog, friction_violation
from .mpc import LimbTorque
from .setup import Setup, run_meta, true_disturbance


@dataclass
class MpcInputs:
    """What a plant measured for one MPC tick (world frame): the arguments of `AdaptiveMpcController.step`."""

    x: np.ndarray  # (9,) centroidal state (c [m], h_l [kg m/s], h_w [kg m^2/s])
    payload_point: np.ndarray | None = None  # [m] where theta acts, if known from kinematics
    adapt: bool | np.ndarray = True  # False (or a per-axis mask): hold theta_hat this tick
    force_deficit: np.ndarray | None = None  # [N] net contact force commanded minus the MPC's, since the last tick
    rotation: np.ndarray | None = None  # (3, 3) floating-base orientation (attitude feedback)
    force_cap: np.ndarray | None = None  # (P,) [N] most normal force each contact point's limb can push now
    limb_torque: LimbTorque | None = None  # the stance limbs' joint-torque bounds on their forces (acmpc.mpc.LimbTorque)


class Plant(Protocol):
    """The interface `run_closed_loop` drives (see the module docstring for the order of calls)."""

    sim: str  # "centroidal", "pybullet": the summary's ``sim``
    n_steps: int  # plant steps of the run
    mpc_every: int  # plant steps between MPC ticks

    def meta(self) -> dict[str, Any]: ...  # extra summary fields describing the plant

    def start(self, log: RunLog) -> None: ...  # the run's log (plants may record their own fields)

    def sense(self, i: int) -> float: ...  # read the state before step i; the time [s]

    def mpc_inputs(self, t: float) -> MpcInputs: ...

    def on_mpc(self, t: float, out: Any, log: RunLog) -> None: ...  # use the tick's output; log plant fields

    def advance(self, i: int, t: float) -> bool: ...  # one plant step; True when the robot fell

    def elapsed(self) -> float: ...  # simulated time so far [s]

    def wall_parts(self) -> dict[str, float]: ...  # wall time [s] so far in the plant's own parts (e.g. physics, whole-body QP)

    def finish(self, summary: dict[str, Any], wall_s: float, out_dir: Path | None) -> None: ...  # plant fields, video

    def close(self) -> None: ...


FAILED_TICKS_WARN_RATIO = 0.1  # a run whose MPC fell back on more than this share of its ticks gets a warning


def reference_height(log: RunLog) -> float:
    """[m] the CoM reference's height at the first MPC tick (nan before any tick)."""
    ref = log.rows.get("com_ref")
    return float(np.asarray(ref[0], float)[2]) if ref else float("nan")


def theta_at_bound_ticks(log: RunLog, ctrl: Any) -> int:
    """MPC ticks whose theta_hat sat on its box (`adaptation.theta_min` / `theta_max`, some axis): the estimate
    could not follow further, so a load beyond the box is underestimated without any other sign."""
    th = log.arrays().get("theta_hat")
    est = getattr(ctrl, "estimator", None)
    if th is None or not len(th) or est is None or not est.enabled:
        return 0
    lo, hi = np.asarray(est.lower, float), np.asarray(est.upper, float)
    return int(np.any((th <= lo + 1e-9) | (th >= hi - 1e-9), axis=1).sum())


def run_closed_loop(setup: Setup, plant: Plant, out_dir: Path | None = None, progress: bool = False) -> dict[str, Any]:
    """Run ``plant`` under ``setup.controller``; write log.npz, summary.json (and plots) to out_dir; return the summary."""
    sc, ctrl = setup.scenario, setup.controller
    s = ctrl.settings
    log = RunLog(meta=run_meta(setup, plant.sim, **plant.meta()))
    plant.start(log)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=plant.n_steps, unit="ms", desc=plant.sim, leave=False)
    fell = False
    partial = True
    error: str | None = None
    pending = list(sc.schedule)  # command changes still to come (build_setup checked that the robot replans)
    mpc_s = 0.0  # [s] wall time in the controller's MPC ticks
    prepare_s, prepared = 0.0, 0
    wall0 = time.perf_counter()
    try:
        if sc.solver.prepare:  # the solvers of the plan's contact schedules, set up before the loop (not in a tick)
            prepared = ctrl.prepare_patterns()
            prepare_s = time.perf_counter() - wall0
            wall0 = time.perf_counter()  # the run's wall time starts after it
        n_total = plant.n_steps
        steps_per_s = plant.n_steps / setup.duration_s if setup.duration_s > 0 else 0.0
        delay, push0 = 0.0, setup.push_start_s
        i = -1
        while i + 1 < n_total:
            i += 1
            t = plant.sense(i)
            if i % plant.mpc_every == 0:
                while pending and pending[0].t <= t + 1e-9:
                    change = pending.pop(0)
                    ctrl.replan(t, change.applied_to(ctrl.command), reason="schedule")
                inp = plant.mpc_inputs(t)
                t_mpc = time.perf_counter()
                out = ctrl.step(t, inp.x, payload_point=inp.payload_point, adapt=inp.adapt,
                                force_deficit=inp.force_deficit, rotation=inp.rotation, force_cap=inp.force_cap,
                                limb_torque=inp.limb_torque)
                mpc_s += time.perf_counter() - t_mpc
                if ctrl.start_delay_s != delay:  # the walk starts later (`StartSettings`)
                    delay = ctrl.start_delay_s
                    if not sc.duration_s > 0:  # the run follows its plan
                        n_total = plant.n_steps + int(round(delay * steps_per_s))
                        if bar is not None:
                            bar.total = n_total
                    if sc.push.walk_phase >= 0:  # a push timed on the walk's phase moves with it
                        setup.push_start_s = push0 + delay
                        retime = getattr(plant, "retime_push", None)
                        if retime is not None:
                            retime(setup.push_start_s)
                com_plan, _, _ = ctrl.reference.sample(t)
                yaw = out.yaw if out.yaw is not None else ctrl.horizon_contacts(t).yaw[0]
                viol = friction_violation(out.forces, out.active, yaw, s.mu_bar, s.f_min)
                theta_true = true_disturbance(sc, t) + sc.push.force_at(t, setup.push_start_s)
                log.record_tick(out, inp.x, com_plan, theta_true, viol)
                if sc.schedule:  # the command being followed [m/s, m/s, rad/s] (heading frame)
                    log.record(command=[ctrl.command.forward_speed, ctrl.command.lateral_speed, ctrl.command.yaw_rate])
                plant.on_mpc(t, out, log)
                if bar is not None:
                    bar.update(plant.mpc_every)
            if plant.advance(i, t):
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
        summary = log.summary(fell=fell, wall_time_s=wall, duration_s=plant.elapsed(), partial=partial, error=error)
        summary["wall_s_per_sim_s"] = wall_split(wall, plant.elapsed(), mpc_s, plant.wall_parts())
        summary["theta_at_bound_ticks"] = theta_at_bound_ticks(log, ctrl)
        summary["warnings"] = list(setup.warnings)  # what the scenario asked for that the run did not do
        n_ticks, n_failed = int(summary.get("mpc_ticks") or 0), int(summary.get("qp_failures") or 0)
        if n_ticks and n_failed > FAILED_TICKS_WARN_RATIO * n_ticks:  # the run went on, but mostly on shifted plans
            summary["warnings"].append(f"qp_failures: {n_failed} of {n_ticks} MPC ticks fell back to the shifted previous plan "
                                       "(the QP failed or ran out of time): the run says little about the controller")
        lag, height = summary.get("com_err_final_xy_m"), reference_height(log)
        if not fell and lag is not None and np.isfinite(lag) and lag > height:  # it stood, but not where the plan went
            summary["warnings"].append(f"com_err_final_xy_m: the CoM ended {lag:.2f} m from its reference, more than its own "
                                       f"height ({height:.2f} m): the robot did not follow the plan, though it did not fall")
        summary["solver_prepared"] = prepared  # solvers set up before the loop (`solver.prepare`), and the time [s]
        summary["solver_prepare_s"] = prepare_s
        if ctrl.start.enabled:  # `StartSettings`: when the estimate settled and how much later the walk started
            summary["start_settled_s"] = ctrl.start_settled_s
            summary["start_delay_s"] = float(ctrl.start_delay_s)
        if ctrl.replans:
            summary["replans"] = ctrl.replans  # every replan: time, reason, command, the next footsteps
        if ctrl.step_timing.enabled:
            summary["step_retimes"] = ctrl.retimes  # every step-timing change: time, foot, touchdown old -> new, deficits
        try:
            finish_exc: BaseException | None = None
            try:
                plant.finish(summary, wall, out_dir)
            except BaseException as exc:  # noqa: BLE001 - the plant's last figures must not cost the log
                summary["finish_error"] = f"{type(exc).__name__}: {exc}"
                finish_exc = exc
            if out_dir is not None:
                log.save_with_plots(out_dir, summary, sc.output.plots)
            if finish_exc is not None and error is None:  # a run that failed already raises its own error
                raise finish_exc
        finally:
            plant.close()
    return summary


def wall_split(wall_s: float, sim_s: float, mpc_s: float, plant_parts: dict[str, float]) -> dict[str, float | None]:
    """Wall seconds per simulated second: the MPC ticks, each of the plant's parts, the rest (log, glue), the total."""
    if sim_s <= 0:
        return {"total": None}
    out: dict[str, float | None] = {"mpc": mpc_s / sim_s}
    out.update({k: v / sim_s for k, v in plant_parts.items()})
    out["rest"] = (wall_s - mpc_s - sum(plant_parts.values())) / sim_s
    out["total"] = wall_s / sim_s
    return out
