"""Randomized, seeded trial campaigns in the form of the paper's Table I.

    acmpc campaign CONFIG --trials N [--workers W] [--seed S] [--backend local|ray]
                   [--sim centroidal|pybullet] [--out DIR] [--set key=value ...]

A *cell* is a payload kind ("box" in the hands, "front": a point load on the
pelvis 0.35 m ahead of the CoM, picked up over 1 s during a 2 s stand; for a
quadruped "trunk": a box strapped on the trunk 10 cm above its origin, jittered
U(-j, j) in x and y, "trunk_uneven": the same on seeded random 4 cm blocks;
"putdown": the box carried from t = 0 and put down while walking, at U(0.2, 0.8)
of the walk phase over U(0, 1) s) and
a payload mass given as a fraction of the robot's body mass, or a push sweep
("push_lateral", "push_forward", "push_backward": a 10 kg box, one cell per
push magnitude).  Each cell runs
``--trials`` randomized trials per controller; trial ``i`` of a cell has the
same random parameters for every controller (paired comparison):

- forward speed U(0.1, 0.3) m/s (``--speed-range lo,hi``: U(lo, hi), negative for
  backwards), yaw rate U(-0.2, 0.2) rad/s, lateral speed 0 (``--lateral-max v``:
  U(-v, v) m/s, drawn after every other parameter, so the others stay the same);
- point jitter: the front load's application point moves by U(-j, j) per axis
  (``--jitter``, default 0.03 m; the box is held by the hands, no jitter);
- a push: time U(0.2, 0.8) of the walk phase, horizontal direction U(0, 2 pi),
  magnitude U(0, ``--push-max``) N (or U(0, ``--push-max-weight`` m g): the same share of
  every robot's weight), 0.2 s (``push.*``: on ``push.link`` in
  PyBullet, at the CoM in the centroidal simulator);
- ground friction U(0.6, 1.0) (PyBullet ``pybullet.friction``; the centroidal
  plant has no friction limit and ``mpc.mu`` stays the controller's belief).

Controllers: ``placo`` (placo's LIPM walk + DynamicsSolver, PyBullet only,
`acmpc_sims.placo_baseline`), ``nominal`` (no adaptation, no stability
constraints), ``adaptive`` (adaptive stable MPC).  A trial succeeds when it
runs to the end without falling; a trial that raises is a failed trial with
its message.  The final CoM height error is averaged over the trials that did not fall.
Results: ``trials.jsonl`` (appended as trials finish),
``table.md``, ``table.csv``, ``success.png``.

This module does not import pybullet (the workers do, for ``--sim pybullet``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .planning import GRAVITY_ACC, MAX_FORWARD_SPEED, MAX_LATERAL_SPEED
from .validation import cli_numbers, is_number

CONTROLLERS: dict[str, list[str]] = {
    "placo": [],
    "placo_limits": ["placo.joint_limits=true"],  # placo with its DynamicsSolver's joint and velocity limits on
    "nominal": ["controller.adaptive=false", "controller.stability_constraints=false"],
    "adaptive": ["controller.adaptive=true", "controller.stability_constraints=true"],
}
KINDS: dict[str, list[str]] = {
    "box": ["payload.kind=\"box\""],
    "front": [
        "payload.kind=\"point\"",
        "payload.offset=[0.35, 0.0, 0.0]",
        "payload.link=\"\"",  # the URDF's root link (Talos base_link, G1 pelvis)
        "payload.ramp_s=1.0",
        "walk.initial_stand_s=2.0",
    ],
    # quadrupeds: a box strapped on the trunk at TRUNK_OFFSET + U(-j, j) in x and y (trunk frame; the
    # controller puts theta at the config's `controller.payload_mount`), on flat ground or on seeded random blocks
    "trunk": ["payload.kind=\"box\""],
    "trunk_uneven": ["payload.kind=\"box\"", "pybullet.terrain=\"blocks\"", "pybullet.swing_height_m=0.08"],
    # the box (in the hands, on a quadruped's trunk at its config's offset) carried from t = 0 and put down
    # while walking: at U(0.2, 0.8) of the walk phase, over U(0, 1) s (`payload.profile`)
    "putdown": ["payload.kind=\"box\"", "payload.start_s=0", "payload.ramp_s=0"],
}
TRUNK_OFFSET = (0.0, 0.0, 0.1)
# push-sweep kinds: a 10 kg box in the hands, a push of a given magnitude relative to the heading
PUSH_KINDS: dict[str, float] = {"push_lateral": 0.5 * math.pi, "push_forward": 0.0, "push_backward": math.pi}
PUSH_PAYLOAD_KG = 10.0
FRONT_OFFSET = (0.35, 0.0, 0.0)
QUIET = ["output.plots=false", "output.progress=false", "output.video=false"]
PUSH_DURATION_S = 0.2
SPEED_RANGE = (0.1, 0.3)  # [m/s] the paper's protocol: forward speed U(0.1, 0.3)
SPEED_MAX = MAX_FORWARD_SPEED  # [m/s] the largest speed a trial may draw (the walk command's limit)
FRACTION_MAX = 5.0  # the heaviest payload cell, times the body mass
SUMMARY_KEYS = ("fell", "com_height_err_final_m", "com_err_final_xy_m", "com_err_rms_m", "com_err_max_m", "distance_m", "theta_rel_err", "theta_err_N", "qp_failures", "duration_s", "wall_time_s",
                "adaptation_held_ticks", "wbc_failures", "wbc_limits_relaxed", "wbc_torque_limits_dropped", "leg_clearance_min_m", "leg_penetration_ticks",
                "start_delay_s")


@dataclass
class CampaignSpec:
    """What to run; `trial_specs` expands it into one dict per trial (picklable)."""

    config: str
    trials: int
    sim: str = "centroidal"
    seed: int = 0
    kinds: tuple[str, ...] = ("box", "front")
    fractions: tuple[float, ...] = (0.0, 0.1, 0.17, 0.25)
    controllers: tuple[str, ...] = ("nominal", "adaptive")
    overrides: tuple[str, ...] = ()
    jitter_m: float = 0.03
    push_max_N: float = 80.0
    push_max_weight: float | None = None  # set: the push maximum is this fraction of the robot's weight (replaces push_max_N)
    push_levels: tuple[float, ...] = (50.0, 100.0, 150.0, 175.0, 200.0)  # [N] cells of the push kinds
    speed_range: tuple[float, float] = SPEED_RANGE  # [m/s] forward speed U(lo, hi) (heading frame)
    lateral_max: float = 0.0  # [m/s] lateral speed U(-v, v) (heading frame, + to the left); 0: the config's
    body_mass_kg: float | None = None
    timeout_s: float | None = 180.0  # [s] wall clock per trial (a stalled simulation is a failed trial)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Raise ValueError naming the command-line flag of a bad value."""
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ValueError(f"--trials: must be an integer >= 1, got {self.trials!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"--seed: must be an integer >= 0, got {self.seed!r}")
        for flag, names in (("--kinds", self.kinds), ("--controllers", self.controllers)):
            names = tuple(n.strip() for n in names)
            if not names or not all(names):
                raise ValueError(f"{flag}: expected comma-separated names, got {','.join(names)!r}")
            dup = sorted({n for n in names if names.count(n) > 1})
            if dup:
                raise ValueError(f"{flag}: {', '.join(dup)} given twice (each cell runs once)")
        if any(is_number(v) and v > FRACTION_MAX for v in self.fractions):
            raise ValueError(f"--fractions: payload masses are fractions of the body mass, at most {FRACTION_MAX:g}, got {list(self.fractions)!r}")
        for flag, values in (("--fractions", self.fractions), ("--push-levels", self.push_levels)):
            if not values or not all(is_number(v) and v >= 0 for v in values):
                raise ValueError(f"{flag}: must be numbers >= 0, got {list(values)!r}")
        for flag, v in (("--push-max", self.push_max_N), ("--jitter", self.jitter_m)):
            if not is_number(v) or v < 0:
                raise ValueError(f"{flag}: must be a number >= 0, got {v!r}")
        lo_hi = tuple(self.speed_range)
        if len(lo_hi) != 2 or not all(is_number(v) for v in lo_hi) or lo_hi[0] > lo_hi[1]:
            raise ValueError(f"--speed-range: expected lo,hi [m/s] with lo <= hi, got {list(lo_hi)!r}")
        if max(abs(lo_hi[0]), abs(lo_hi[1])) > SPEED_MAX:
            raise ValueError(f"--speed-range: |lo|, |hi| must be <= {SPEED_MAX:g} m/s (the walk's forward speed limit), got {list(lo_hi)!r}")
        if not is_number(self.lateral_max) or not 0 <= self.lateral_max <= MAX_LATERAL_SPEED:
            raise ValueError(f"--lateral-max: must be a number in [0, {MAX_LATERAL_SPEED:g}] [m/s] (the walk's lateral speed limit), got {self.lateral_max!r}")
        if self.timeout_s is not None and (not is_number(self.timeout_s) or self.timeout_s <= 0):
            raise ValueError(f"--trial-timeout: must be a number > 0 [s] (0 on the command line: none), got {self.timeout_s!r}")


def _numbers(flag: str, text: str) -> tuple[float, ...]:
    """A comma-separated list of numbers from the command line (ValueError naming ``flag``)."""
    try:
        return cli_numbers()(text)
    except argparse.ArgumentTypeError as exc:
        raise ValueError(f"{flag}: {exc}") from None


def push_max_newtons(c: "CampaignSpec", m_body: float) -> float:
    """The largest random push [N]: ``push_max_N``, or ``push_max_weight`` times the robot's weight."""
    if c.push_max_weight is None:
        return float(c.push_max_N)
    w = c.push_max_weight
    if not is_number(w) or w < 0:
        raise ValueError(f"--push-max-weight: must be a fraction of the body weight >= 0, got {w!r}")
    return float(w) * m_body * GRAVITY_ACC


def spec_body_mass(c: "CampaignSpec", specs: list[dict]) -> float | None:
    """The robot's mass [kg] the trials were made with, read back from a loaded cell (mass / fraction), else
    ``c.body_mass_kg`` (None: neither; what campaign.json records)."""
    return next((s["mass_kg"] / s["fraction"] for s in specs if s["fraction"]), c.body_mass_kg)


def push_warnings(c: "CampaignSpec", specs: list[dict]) -> list[str]:
    """What to say before the trials: random pushes in newtons (``--push-max``) larger than the robot's weight, which
    knock a small robot over whatever the controller (80 N, the default, is 9 % of Talos's weight but 3.3x Solo12's)."""
    if c.push_max_weight is not None or not specs or not any(sp["kind"] in KINDS for sp in specs):
        return []
    m_body = spec_body_mass(c, specs)  # the mass `trial_specs` used; the URDF's only when no cell carries a load
    if m_body is None:
        m_body = body_mass(c.config, c.overrides)
    weight = m_body * GRAVITY_ACC
    push = float(specs[0]["push_max_N"])
    if push <= weight:
        return []
    return [f"--push-max: random pushes up to {push:g} N are {push / weight:.1f}x the robot's weight ({weight:.0f} N, "
            f"{m_body:.1f} kg); --push-max-weight F draws them up to F times the weight instead (the quadruped campaigns "
            "use 0.5)"]


def body_mass(config: str, overrides: Iterable[str] = ()) -> float:
    """The robot's mass [kg] from its URDF (Pinocchio; no pybullet)."""
    from .config import load_scenario
    from .robot import load_robot, robot_spec

    from .robot import is_quadruped, load_quadruped, quadruped_spec

    sc = load_scenario(config, list(overrides))
    if is_quadruped(sc.robot):
        return float(load_quadruped(quadruped_spec(sc.robot)).mass)
    return float(load_robot(robot_spec(sc.robot)).mass)


def sample_params(seed: int, trial: int) -> dict[str, float]:
    """The random parameters of trial ``trial``: the same for every cell and controller with this seed."""
    rng = np.random.default_rng([int(seed), int(trial)])
    return dict(
        forward_speed=float(rng.uniform(0.1, 0.3)),
        yaw_rate=float(rng.uniform(-0.2, 0.2)),
        jitter_x=float(rng.uniform(-1.0, 1.0)),
        jitter_y=float(rng.uniform(-1.0, 1.0)),
        jitter_z=float(rng.uniform(-1.0, 1.0)),
        push_phase=float(rng.uniform(0.2, 0.8)),
        push_angle=float(rng.uniform(0.0, 2.0 * math.pi)),
        push_scale=float(rng.uniform(0.0, 1.0)),
        friction=float(rng.uniform(0.6, 1.0)),
        push_side=float(rng.choice([-1.0, 1.0])),  # push kinds: to the left (+1) or right (-1) of the heading
        # drawn after the others, so every earlier parameter of a trial is what it was before they existed
        putdown_phase=float(rng.uniform(0.2, 0.8)),  # "putdown": when, as a fraction of the walk phase
        putdown_ramp_s=float(rng.uniform(0.0, 1.0)),  # "putdown": over how long [s]
        lateral_unit=float(rng.uniform(-1.0, 1.0)),  # lateral speed / `CampaignSpec.lateral_max`
    )


def trial_velocity(params: dict[str, float], speed_range: tuple[float, float] = SPEED_RANGE,
                   lateral_max: float = 0.0) -> tuple[float, float]:
    """A trial's forward and lateral speed [m/s] (heading frame): its forward draw U(0.1, 0.3) mapped
    linearly onto ``speed_range`` (the draw itself for the default range), its lateral draw times
    ``lateral_max``."""
    forward = params["forward_speed"]
    if tuple(speed_range) != SPEED_RANGE:
        u = (forward - SPEED_RANGE[0]) / (SPEED_RANGE[1] - SPEED_RANGE[0])
        forward = float(speed_range[0] + u * (speed_range[1] - speed_range[0]))
    return forward, float(lateral_max * params["lateral_unit"])


def trial_overrides(spec: dict) -> list[str]:
    """The ``--set`` overrides of one trial (the scenario is loaded from ``spec['config']`` with them)."""
    from .config import load_scenario
    from .planning import planned_heading, stepping_interval

    p = spec["params"]
    kind = "box" if spec["kind"] in PUSH_KINDS else spec["kind"]
    base = [*spec["overrides"], f"sim=\"{spec['sim']}\"", *KINDS[kind], *CONTROLLERS.get(spec["controller"], []), *QUIET]
    walk = dataclasses.replace(load_scenario(spec["config"], base).walk, forward_speed=p["forward_speed"], yaw_rate=p["yaw_rate"])
    out = [*base, f"payload.mass={spec['mass_kg']}", f"walk.forward_speed={p['forward_speed']}", f"walk.yaw_rate={p['yaw_rate']}"]
    if "lateral_speed" in p:  # a campaign with --lateral-max (the walk's timing and heading below do not depend on it)
        out.append(f"walk.lateral_speed={p['lateral_speed']}")
    if spec["kind"] == "front":
        j = spec["jitter_m"]
        off = [FRONT_OFFSET[0] + j * p["jitter_x"], FRONT_OFFSET[1] + j * p["jitter_y"], FRONT_OFFSET[2] + j * p["jitter_z"]]
        out.append(f"payload.offset=[{off[0]:.6f}, {off[1]:.6f}, {off[2]:.6f}]")
    if spec["kind"] in ("trunk", "trunk_uneven"):
        j = spec["jitter_m"]
        off = [TRUNK_OFFSET[0] + j * p["jitter_x"], TRUNK_OFFSET[1] + j * p["jitter_y"], TRUNK_OFFSET[2]]
        out.append(f"payload.offset=[{off[0]:.6f}, {off[1]:.6f}, {off[2]:.6f}]")
        if spec["kind"] == "trunk_uneven":
            out.append(f"pybullet.terrain_seed={1000 * int(spec['seed']) + int(spec['trial'])}")
    walk_s = walk.n_steps * (walk.single_support_s + walk.double_support_s)
    t_push = walk.initial_stand_s + p["push_phase"] * walk_s
    if spec["kind"] == "putdown":
        t_put = walk.initial_stand_s + p["putdown_phase"] * walk_s
        out.append(f"payload.profile=[[0, 1], [{t_put:.4f}, 1], [{t_put + p['putdown_ramp_s']:.4f}, 0]]")
    # the same gait phase on every controller's clock (placo's walk starts later): push.walk_phase
    t0, t1 = stepping_interval(walk)
    phase = min(max((t_push - t0) / (t1 - t0), 0.0), 1.0) if t1 > t0 else -1.0
    if spec["kind"] in PUSH_KINDS:  # the cell's magnitude, relative to the planned heading at the push
        mag = float(spec["push_N"])
        rel = PUSH_KINDS[spec["kind"]] * (p.get("push_side", 1.0) if spec["kind"] == "push_lateral" else 1.0)
        angle = planned_heading(walk, t_push) + rel
    else:
        mag = spec["push_max_N"] * p["push_scale"]
        angle = p["push_angle"]
    fx, fy = mag * math.cos(angle), mag * math.sin(angle)
    if spec["sim"] == "pybullet":
        out.append(f"pybullet.friction={p['friction']}")
    out += [
        f"push.force=[{fx:.4f}, {fy:.4f}, 0.0]",
        f"push.start_s={t_push:.4f}",
        f"push.walk_phase={phase:.6f}",
        f"push.duration_s={PUSH_DURATION_S if mag > 0 else 0.0}",
    ]
    return out


TRUNK_KINDS = ("trunk", "trunk_uneven")  # a box strapped on a point-foot robot's trunk


def _check_robot_kind(c: CampaignSpec) -> None:
    """Raise ValueError for cells the config's robot cannot have: a box on the trunk is for point-foot robots (a
    two-foot robot would get the box in its hands, and the cell's name would say otherwise), and placo's baseline
    walks two-foot robots only."""
    trunk = [k for k in c.kinds if k in TRUNK_KINDS]
    placo = [ctl for ctl in c.controllers if ctl.startswith("placo")]
    if not trunk and not placo:
        return
    from .config import load_scenario
    from .robot import is_quadruped

    robot = load_scenario(c.config, list(c.overrides)).robot
    if is_quadruped(robot) and placo:
        raise ValueError(f"--controllers: {placo[0]!r} is placo's LIPM walk for two-foot robots; {robot.name!r} has point feet "
                         f"(allowed for it: {', '.join(k for k in CONTROLLERS if not k.startswith('placo'))})")
    if not is_quadruped(robot) and trunk:
        raise ValueError(f"--kinds: {trunk[0]!r} straps a box on a point-foot robot's trunk; {robot.name!r} walks on two feet "
                         f"(allowed for it: {', '.join(k for k in [*KINDS, *PUSH_KINDS] if k not in TRUNK_KINDS)}; box: in its hands)")


def trial_specs(c: CampaignSpec) -> list[dict]:
    """One dict per trial, ordered trial index first so a campaign cut short stays balanced across cells."""
    if c.sim != "pybullet" and any(ctl.startswith("placo") for ctl in c.controllers):
        raise ValueError("the placo baseline runs in PyBullet only (--sim pybullet)")
    for k in c.kinds:
        if k not in KINDS and k not in PUSH_KINDS:
            raise ValueError(f"unknown kind {k!r}, allowed: {', '.join([*KINDS, *PUSH_KINDS])}")
    for ctl in c.controllers:
        if ctl not in CONTROLLERS:
            raise ValueError(f"unknown controller {ctl!r}, allowed: {', '.join(CONTROLLERS)}")
    _check_robot_kind(c)
    m_body = c.body_mass_kg if c.body_mass_kg is not None else body_mass(c.config, c.overrides)
    push_max = push_max_newtons(c, m_body)
    specs = []
    for i in range(c.trials):
        params = sample_params(c.seed, i)
        params["forward_speed"], lateral = trial_velocity(params, c.speed_range, c.lateral_max)
        if lateral:
            params["lateral_speed"] = lateral
        for kind in c.kinds:
            # payload kinds: one cell per payload fraction; push kinds: a 10 kg box, one cell per push magnitude
            cells = [(float(f), round(float(f) * m_body, 2), None) for f in c.fractions] if kind in KINDS else \
                [(PUSH_PAYLOAD_KG / m_body, PUSH_PAYLOAD_KG, float(level)) for level in c.push_levels]
            for frac, mass, push_n in cells:
                for ctl in c.controllers:
                    specs.append(dict(
                        config=str(c.config), sim=c.sim, kind=kind, fraction=frac, mass_kg=mass, push_N=push_n,
                        controller=ctl, trial=i, seed=c.seed,
                        params=params, overrides=list(c.overrides), jitter_m=c.jitter_m, push_max_N=push_max, timeout_s=c.timeout_s,
                    ))
    return specs


class TrialTimeout(Exception):
    """A trial ran past its wall-clock limit."""


def _on_alarm(signum, frame):  # noqa: ARG001
    raise TrialTimeout("trial exceeded its wall-clock limit")


def run_trial(spec: dict) -> dict:
    """Run one trial; never raises: an exception (or the wall-clock limit ``spec['timeout_s']``,
    SIGALRM in the worker's main thread) becomes a failed trial with its message."""
    import signal
    import threading

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    rec: dict[str, Any] = {k: spec.get(k) for k in RECORD_KEYS}
    t0 = time.perf_counter()
    timeout = spec.get("timeout_s")
    use_alarm = bool(timeout) and threading.current_thread() is threading.main_thread()
    if use_alarm:
        old = signal.signal(signal.SIGALRM, _on_alarm)
        signal.setitimer(signal.ITIMER_REAL, float(timeout))
    try:
        from .config import load_scenario

        sc = load_scenario(spec["config"], trial_overrides(spec))
        if spec["controller"].startswith("placo"):
            from acmpc_sims.placo_baseline import run_placo

            s = run_placo(sc)
        elif sc.sim == "pybullet":
            from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

            s = run_pybullet(build_pybullet(sc), None, video=False)
        else:
            from .centroidal_sim import build_setup, run_centroidal

            s = run_centroidal(build_setup(sc), None)
        rec.update({k: _plain(s.get(k)) for k in SUMMARY_KEYS})
        rec["error"] = None
        rec["success"] = not bool(s.get("fell"))
    except BaseException as exc:  # noqa: BLE001 - a trial's failure must not stop the campaign
        if isinstance(exc, KeyboardInterrupt):
            raise
        rec.update(error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(limit=6), success=False, fell=None)
    finally:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, old)
    rec["trial_wall_s"] = time.perf_counter() - t0
    return rec


RECORD_KEYS = ("sim", "kind", "fraction", "mass_kg", "push_N", "controller", "trial", "seed", "params")


def _key(r: dict) -> tuple:
    return (r["seed"], r["trial"], r["kind"], r["fraction"], r.get("push_N"), r["controller"])


def _plain(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return v


# --------------------------------------------------------------------------- execution


def _failed(spec: dict, message: str) -> dict:
    return {**{k: spec.get(k) for k in RECORD_KEYS}, "error": message, "success": False, "fell": None}


def _run_local(specs: list[dict], workers: int, on_result, deadline: float | None) -> None:
    """Process pool with at most ``workers`` trials in flight, so a worker that dies (segfault,
    OOM kill) breaks the pool with a known set of suspects: each is retried once, alone, in a new
    pool, and a trial that kills its worker twice is recorded as failed."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = list(range(len(specs)))
    strikes: dict[int, int] = {}
    while queue:
        pool = ProcessPoolExecutor(max_workers=workers)
        inflight: dict = {}
        started: dict = {}
        broken = False
        try:
            while (queue or inflight) and not broken:
                while queue and len(inflight) < (1 if strikes.get(queue[0]) or any(strikes.get(j) for j in inflight.values()) else workers) \
                        and (deadline is None or time.time() < deadline):  # a suspect runs alone
                    i = queue.pop(0)
                    try:
                        fut = pool.submit(run_trial, specs[i])
                    except BrokenProcessPool:  # a worker died between two submissions: not this trial's fault
                        queue.insert(0, i)
                        broken = True
                        break
                    inflight[fut] = i
                    started[fut] = time.time()
                if broken:
                    break
                if not inflight:
                    queue.clear()  # past the deadline
                    break
                finished, _ = wait(list(inflight), timeout=2.0, return_when=FIRST_COMPLETED)
                if not finished and _kill_stalled(pool, inflight, started, specs, on_result):
                    broken = True  # the stalled trial is recorded; its pool is gone, the others are retried
                    for i in inflight.values():
                        strikes[i] = strikes.get(i, 0) - 1  # not their fault
                    break
                for fut in finished:
                    i = inflight.pop(fut)
                    try:
                        on_result(fut.result())
                    except BrokenProcessPool:
                        broken = True
                        inflight[fut] = i
                    except Exception as exc:  # noqa: BLE001
                        on_result(_failed(specs[i], f"{type(exc).__name__}: {exc}"))
        except KeyboardInterrupt:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=not broken, cancel_futures=True)
        if broken:
            retry = []
            for i in inflight.values():
                strikes[i] = strikes.get(i, 0) + 1
                if strikes[i] >= 2:
                    on_result(_failed(specs[i], "the worker process died running this trial (twice)"))
                else:
                    retry.append(i)
            print(f"acmpc campaign: a worker died; retrying {len(retry)} trials in a new pool", file=sys.stderr)
            queue = retry + queue


def _kill_stalled(pool, inflight: dict, started: dict, specs: list[dict], on_result) -> bool:
    """A trial stuck in a native call (SIGALRM waits for it to return) past its limit + 15 s:
    record it as failed and kill the pool's workers."""
    now = time.time()
    stalled = [(f, i) for f, i in inflight.items() if specs[i].get("timeout_s") and now - started[f] > specs[i]["timeout_s"] + 15.0]
    if not stalled:
        return False
    for f, i in stalled:
        on_result(_failed(specs[i], f"TrialTimeout: killed after {now - started[f]:.0f} s (stuck inside a native call)"))
        del inflight[f]
    for proc in list(getattr(pool, "_processes", {}).values()):
        try:
            proc.kill()
        except Exception:  # noqa: BLE001
            pass
    return True


def _run_ray(specs: list[dict], workers: int, on_result, deadline: float | None, address: str | None = None) -> None:
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--backend ray needs ray: pip install ray") from exc
    if not ray.is_initialized():
        if address:
            ray.init(address=address)
        else:
            root = str(Path(__file__).resolve().parents[2])
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}})
    remote = ray.remote(num_cpus=1, max_retries=0)(run_trial)
    refs = {}
    queue = list(range(len(specs)))
    while queue or refs:
        while queue and len(refs) < 2 * workers and (deadline is None or time.time() < deadline):
            i = queue.pop(0)
            refs[remote.remote(specs[i])] = i
        if not refs:
            break
        ready, _ = ray.wait(list(refs), num_returns=1)
        for r in ready:
            i = refs.pop(r)
            try:
                rec = ray.get(r)
            except Exception as exc:  # noqa: BLE001 - RayTaskError, worker crash
                rec = _failed(specs[i], f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            on_result(rec)
        if deadline is not None and time.time() > deadline:
            queue.clear()


def run_campaign(c: CampaignSpec, out_dir: Path, workers: int = 1, backend: str = "local", progress: bool = True,
                 max_wall_s: float | None = None, ray_address: str | None = None, max_h_err_m: float | None = None,
                 resume: bool = False) -> list[dict]:
    """Run every trial of ``c`` (results appended to out_dir/trials.jsonl) and write the tables; return the records.

    ``resume``: keep the trials already in out_dir/trials.jsonl and run only the others."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = every_spec = trial_specs(c)  # every_spec: what campaign.json records, also when resuming
    old: list[dict] = []
    if resume and (out_dir / "trials.jsonl").exists():
        old = load_records(out_dir / "trials.jsonl")
        seen = {_key(r) for r in old}
        specs = [s for s in specs if _key(s) not in seen]
    warnings = push_warnings(c, every_spec)
    for w in warnings:
        print(f"acmpc campaign: warning: {w}", file=sys.stderr)
    (out_dir / "campaign.json").write_text(json.dumps(dict(
        config=str(c.config), sim=c.sim, trials=c.trials, seed=c.seed, kinds=list(c.kinds), fractions=list(c.fractions),
        controllers=list(c.controllers), overrides=list(c.overrides), jitter_m=c.jitter_m,
        push_max_N=next((sp["push_max_N"] for sp in every_spec), c.push_max_N), push_max_weight=c.push_max_weight,
        push_levels=list(c.push_levels), speed_range=list(c.speed_range), lateral_max=c.lateral_max,
        body_mass_kg=spec_body_mass(c, every_spec),
        workers=workers, backend=backend, started=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), warnings=warnings,
    ), indent=1) + "\n")
    jsonl = open(out_dir / "trials.jsonl", "a" if resume else "w")
    records: list[dict] = list(old)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs) + len(old), initial=len(old), unit="trial", desc=f"campaign {c.sim}", file=sys.stderr)

    def on_result(rec: dict) -> None:
        records.append(rec)
        jsonl.write(json.dumps(rec, default=_plain) + "\n")
        jsonl.flush()
        if bar is not None:
            ok = sum(r["success"] for r in records)
            bar.set_postfix_str(f"ok {ok}/{len(records)}", refresh=False)
            bar.update(1)

    deadline = time.time() + max_wall_s if max_wall_s else None
    try:
        if backend == "ray":
            _run_ray(specs, workers, on_result, deadline, ray_address)
        elif backend == "local":
            _run_local(specs, workers, on_result, deadline)
        else:
            raise ValueError(f"unknown backend {backend!r}: local or ray")
    finally:
        jsonl.close()
        if bar is not None:
            bar.close()
        if records:
            write_tables(records, out_dir, c.controllers, max_h_err_m)
    return records


# --------------------------------------------------------------------------- tables


def is_success(r: dict, max_h_err_m: float | None = None) -> bool:
    """No fall and no exception; with ``max_h_err_m`` also a final CoM height error within it."""
    if not r["success"]:
        return False
    if max_h_err_m is None:
        return True
    h = r.get("com_height_err_final_m")
    return h is not None and h <= max_h_err_m


def aggregate(records: list[dict], controllers: Iterable[str] | None = None, max_h_err_m: float | None = None) -> list[dict]:
    """Per (kind, fraction, controller): n, successes, success %, CoM height error mean/std over the runs that did not fall, errors.

    ``no_fall_pct`` counts runs that finished standing; ``success_pct`` also needs the
    height criterion when ``max_h_err_m`` is given (the centroidal plant has no
    kinematic limits: a nominal controller sags instead of falling)."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["kind"], r["fraction"], r.get("push_N"), r["controller"]), []).append(r)
    order = {c: i for i, c in enumerate(controllers or CONTROLLERS)}
    rows = []
    for (kind, frac, push_n, ctl), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2] or 0.0, order.get(kv[0][3], 99))):
        standing = [r for r in rs if r["success"]]
        ok = [r for r in rs if is_success(r, max_h_err_m)]
        h = np.array([r["com_height_err_final_m"] for r in standing if r.get("com_height_err_final_m") is not None], float)
        rows.append(dict(
            kind=kind, fraction=frac, mass_kg=rs[0]["mass_kg"], push_N=push_n, controller=ctl, n=len(rs), n_success=len(ok),
            success_pct=100.0 * len(ok) / len(rs), no_fall_pct=100.0 * len(standing) / len(rs), h_err_mean_m=float(h.mean()) if h.size else None,
            h_err_std_m=float(h.std()) if h.size else None, n_errors=sum(1 for r in rs if r.get("error")),
        ))
    return rows


def write_tables(records: list[dict], out_dir: Path, controllers: Iterable[str] | None = None, max_h_err_m: float | None = None) -> list[dict]:
    """table.csv (long form), table.md (Table I form), success.png."""
    out_dir = Path(out_dir)
    rows = aggregate(records, controllers, max_h_err_m)
    with open(out_dir / "table.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    ctls = [c for c in (controllers or CONTROLLERS) if any(r["controller"] == c for r in rows)]
    cells = sorted({(r["kind"], r["fraction"], r["mass_kg"], r["push_N"]) for r in rows}, key=lambda c: (c[0], c[1], c[3] or 0.0))
    by = {(r["kind"], r["fraction"], r["push_N"], r["controller"]): r for r in rows}
    sim = records[0].get("sim", "")
    crit = "no fall" if max_h_err_m is None else f"no fall and final CoM height error <= {1e3 * max_h_err_m:g} mm"
    lines = [f"# Campaign ({sim}): success % ({crit}) and final CoM height error (mean +- std over the trials that did not fall) per cell", ""]
    head = "| payload | mass [kg] (% body) [, push N] | " + " | ".join(f"{c} success % (n)" for c in ctls) + " | " + " | ".join(f"{c} CoM h err [mm]" for c in ctls) + " |"
    lines += [head, "|" + "---|" * (2 + 2 * len(ctls))]
    for kind, frac, mass, push_n in cells:
        succ, herr = [], []
        for c in ctls:
            r = by.get((kind, frac, push_n, c))
            if r is None:
                succ.append("-")
                herr.append("-")
                continue
            extra = f", {r['n_errors']} errors" if r["n_errors"] else ""
            nf = "" if max_h_err_m is None else f", no fall {r['no_fall_pct']:.0f} %"
            succ.append(f"{r['success_pct']:.0f} ({r['n']}{nf}{extra})")
            herr.append("-" if r["h_err_mean_m"] is None else f"{1e3 * r['h_err_mean_m']:.2f} +- {1e3 * r['h_err_std_m']:.2f}")
        load = f"{mass:g} ({100 * frac:.0f} %)" + ("" if push_n is None else f", push {push_n:g} N")
        lines.append(f"| {kind} | {load} | " + " | ".join(succ) + " | " + " | ".join(herr) + " |")
    limits = push_limits(rows, ctls)
    if limits:
        lines += ["", "Push sweep: largest push magnitude [N] with every trial standing, at it and at every smaller level "
                  "(and the first level below 100 %):", "", "| push | " + " | ".join(ctls) + " |", "|" + "---|" * (1 + len(ctls))]
        for kind, per in limits.items():
            lines.append(f"| {kind} | " + " | ".join(per.get(c, "-") for c in ctls) + " |")
    errs = [r for r in records if r.get("error")]
    if errs:
        lines += ["", f"{len(errs)} trials raised; first messages:"]
        for msg in sorted({r["error"] for r in errs})[:10]:
            lines.append(f"- `{msg[:200]}`")
    (out_dir / "table.md").write_text("\n".join(lines) + "\n")
    try:
        _plot(rows, ctls, out_dir / "success.png", sim)
    except Exception as exc:  # noqa: BLE001 - the plot is a convenience
        print(f"acmpc campaign: plot failed: {exc}", file=sys.stderr)
    return rows


def push_limits(rows: list[dict], ctls: list[str]) -> dict[str, dict[str, str]]:
    """Per push kind and controller: "L (falls at M)": L the largest level up to which every level had 100 % success."""
    out: dict[str, dict[str, str]] = {}
    for kind in sorted({r["kind"] for r in rows if r.get("push_N") is not None}):
        for c in ctls:
            rs = sorted((r for r in rows if r["kind"] == kind and r["controller"] == c), key=lambda r: r["push_N"])
            if not rs:
                continue
            ok = None
            first_bad = None
            for r in rs:
                if r["success_pct"] >= 100.0 and first_bad is None:
                    ok = r["push_N"]
                elif first_bad is None:
                    first_bad = r
            text = "none" if ok is None else f"{ok:g}"
            if first_bad is not None:
                text += f" ({first_bad['push_N']:g} N: {first_bad['success_pct']:.0f} %)"
            out.setdefault(kind, {})[c] = text
    return out


def _plot(rows: list[dict], ctls: list[str], path: Path, sim: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = sorted({r["kind"] for r in rows})
    fig, axes = plt.subplots(1, len(kinds), figsize=(4.5 * len(kinds), 3.4), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        push = kind in PUSH_KINDS
        xkey = "push_N" if push else "mass_kg"
        for k, c in enumerate(ctls):
            rs = sorted((r for r in rows if r["kind"] == kind and r["controller"] == c), key=lambda r: r[xkey])
            if rs:
                dx = (2.0 if push else 0.25) * (k - 0.5 * (len(ctls) - 1))  # side by side, so equal values stay visible
                ax.plot([r[xkey] + dx for r in rs], [r["success_pct"] for r in rs], "os^dv"[k % 5] + "-",
                        label=f"{c} (n={min(r['n'] for r in rs)}/cell)")
        ax.set_title(f"{sim}: {kind} ({PUSH_PAYLOAD_KG:g} kg box)" if push else f"{sim}: {kind} payload")
        ax.set_xlabel("push, 0.2 s [N]" if push else "payload [kg]")
        ax.set_ylabel("success [%]")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def load_records(path: Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


# --------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="base scenario TOML (the walk, solver, ...; payload and commands are set per trial)")
    p.add_argument("--trials", type=int, default=10, help="randomized trials per cell and controller")
    p.add_argument("--workers", type=int, default=1, help="worker processes (local) or Ray CPUs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--ray-address", default=None, help="connect to a running Ray cluster instead of starting a local one")
    p.add_argument("--sim", choices=("centroidal", "pybullet"), default=None, help="simulator (default: the config's)")
    p.add_argument("--out", default=None, help="output directory (default out/campaign_<sim>)")
    p.add_argument("--kinds", default="box,front", help="payload kinds: box, front, trunk, trunk_uneven (quadrupeds), putdown (the box put down while walking); push sweeps (10 kg box): push_lateral, push_forward, push_backward")
    p.add_argument("--push-levels", default="50,100,150,175,200", help="push magnitudes of the push kinds' cells [N] (0.2 s)")
    p.add_argument("--fractions", default="0,0.1,0.17,0.25", help="payload masses as fractions of the body mass")
    p.add_argument("--controllers", default=None, help="nominal,adaptive (+ placo with --sim pybullet, the default there)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override for every trial, e.g. walk.n_steps=4")
    p.add_argument("--jitter", type=float, default=0.03, help="front-load point jitter U(-j, j) per axis [m]")
    p.add_argument("--speed-range", default="0.1,0.3", metavar="LO,HI",
                   help="forward speed U(lo, hi) [m/s] per trial (negative: backwards, e.g. -0.2,0.3); the default is the paper's protocol")
    p.add_argument("--lateral-max", type=float, default=0.0, metavar="V",
                   help="lateral speed U(-v, v) [m/s] per trial (0: the config's lateral speed)")
    p.add_argument("--push-max", type=float, default=80.0, help="push magnitude U(0, max) [N] (PyBullet)")
    p.add_argument("--push-max-weight", type=float, default=None, metavar="FRACTION",
                   help="instead of --push-max: the maximum as a fraction of the robot's weight (0.25: a quarter of m g)")
    p.add_argument("--max-wall-s", type=float, default=None, help="stop starting trials after this wall time; tables from what finished")
    p.add_argument("--max-h-err", type=float, default=None, metavar="M", help="success also needs the final CoM height error <= M [m]")
    p.add_argument("--report", action="store_true", help="only rebuild the tables from OUT/trials.jsonl")
    p.add_argument("--merge", action="append", default=[], metavar="DIR", help="with --report: also read DIR/trials.jsonl (another seed)")
    p.add_argument("--trial-timeout", type=float, default=180.0, help="wall-clock limit per trial [s] (0 = none)")
    p.add_argument("--resume", action="store_true", help="keep OUT/trials.jsonl and run only the missing trials")
    p.add_argument("--no-progress", action="store_true")


def main(args: argparse.Namespace) -> int:
    from .config import load_scenario
    from .exceptions import ConfigError

    try:
        sim = args.sim or load_scenario(args.config, list(args.overrides)).sim
    except ConfigError as exc:
        print(f"acmpc: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("out") / f"campaign_{sim}"
    if args.report:
        missing = [str(d / "trials.jsonl") for d in (out, *map(Path, args.merge)) if not (d / "trials.jsonl").is_file()]
        if missing:
            print(f"acmpc: error: --report: no trials in {', '.join(missing)} (a campaign's --out directory)", file=sys.stderr)
            return 2
        recs = load_records(out / "trials.jsonl")
        for extra in args.merge:  # campaigns run with other seeds (e.g. a second process started later)
            recs += load_records(Path(extra) / "trials.jsonl")
        recs = list({_key(r): r for r in recs}.values())  # a trial once
        write_tables(recs, out, None, args.max_h_err)
        print((out / "table.md").read_text())
        return 0
    ctls = ("placo,nominal,adaptive" if sim == "pybullet" else "nominal,adaptive") if args.controllers is None else args.controllers
    try:
        if args.workers < 1:
            raise ValueError(f"--workers: must be an integer >= 1, got {args.workers}")
        for flag, v in (("--max-wall-s", args.max_wall_s), ("--max-h-err", args.max_h_err)):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{flag}: must be a number > 0, got {v}")
        try:  # before any trial: the records must have somewhere to go
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"--out: cannot make the directory {str(out)!r} ({exc.strerror or exc})") from None
        spec = CampaignSpec(
            config=args.config, trials=args.trials, sim=sim, seed=args.seed, kinds=tuple(args.kinds.split(",")),
            fractions=_numbers("--fractions", args.fractions), controllers=tuple(ctls.split(",")),
            overrides=tuple(args.overrides), jitter_m=args.jitter, push_max_N=args.push_max, push_max_weight=args.push_max_weight,
            push_levels=_numbers("--push-levels", args.push_levels),
            speed_range=_numbers("--speed-range", args.speed_range), lateral_max=args.lateral_max,
            timeout_s=args.trial_timeout or None,
        )
    except ValueError as exc:
        print(f"acmpc: error: {exc}", file=sys.stderr)
        return 2
    try:
        load_scenario(args.config, [*args.overrides, f"sim=\"{sim}\""])
        records = run_campaign(spec, out, workers=args.workers, backend=args.backend, progress=not args.no_progress,
                               max_wall_s=args.max_wall_s, ray_address=args.ray_address, max_h_err_m=args.max_h_err, resume=args.resume)
    except (ConfigError, ValueError, RuntimeError) as exc:
        print(f"acmpc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: the finished trials are in trials.jsonl
        from .exceptions import interrupt_status

        print(f"acmpc campaign: stopped; the finished trials are in {out / 'trials.jsonl'} (--resume runs the rest)", file=sys.stderr)
        return interrupt_status(exc)
    print((out / "table.md").read_text() if records else "no trial finished")
    print(f"trials.jsonl, table.md, table.csv, success.png in {out}/")
    return 0
