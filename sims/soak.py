"""Soak benchmark: 10 minutes of simulated walking in the centroidal closed loop.

One long walk plan (the planner takes one constant command per plan): forward
at 0.2 m/s while turning at 0.1 rad/s, i.e. a circle of 2 m radius walked
about 9.5 times, so the robot goes forward, turns and comes back along every
heading.  A box payload of 10 kg (its weight at the hands) is picked up and put
down twice (0 -> 10 kg over 1 s at t = 120 s and 420 s, 10 -> 0 kg at 300 s and
540 s), unknown to the controller.  Every simulated minute it prints falls, QP
failures, theta_hat error, the CoM height error, the process RSS, ru_maxrss and
(with --tracemalloc) the Python heap, and at the end whether memory is flat.
Nothing is logged per tick (the run log of `run_centroidal` grows by design).

    python sims/soak.py [--minutes 10] [--mass 10] [--tracemalloc] [--out out/soak]

A benchmark, not a CI test.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from acmpc.exceptions import interrupt_status, stop_on_sigterm  # noqa: E402
from acmpc.validation import cli_number  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def rss_mb() -> float:
    """Current resident set size [MB] (/proc/self/statm)."""
    try:
        pages = int(open("/proc/self/statm").read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


def maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def payload_profile(events: list[tuple[float, float]], ramp_s: float = 1.0) -> str:
    """``payload.profile`` (TOML) of ``events`` = [(t_pickup, t_putdown), ...] in time order, linear ramps of ``ramp_s``."""
    pts = []
    for t_up, t_down in events:
        pts += [(t_up, 0.0), (t_up + ramp_s, 1.0), (t_down, 1.0), (t_down + ramp_s, 0.0)]
    return "[" + ", ".join(f"[{t:.6g}, {f:g}]" for t, f in pts) + "]"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=cli_number(lo=0.0, strict=True), default=10.0, help="simulated minutes")
    ap.add_argument("--mass", type=cli_number(lo=0.0), default=10.0, help="payload [kg] picked up and put down")
    ap.add_argument("--speed", type=cli_number(), default=0.2, help="[m/s] (walk.forward_speed)")
    ap.add_argument("--yaw-rate", type=cli_number(), default=0.1, help="[rad/s] (walk.yaw_rate)")
    ap.add_argument("--solver", default="piqp")
    ap.add_argument("--tracemalloc", action="store_true", help="also track the Python heap (slower)")
    ap.add_argument("--out", default=str(ROOT / "out" / "soak"))
    args = ap.parse_args(argv)

    if args.tracemalloc:
        import tracemalloc

        tracemalloc.start()
    from acmpc.centroidal_sim import build_setup
    from acmpc.config import load_scenario
    from acmpc.exceptions import ConfigError
    from acmpc.model import GRAVITY, ContactForces, Disturbance, rk4_step, rot_z

    total_s = 60.0 * args.minutes
    T_step = 0.8
    n_steps = max(1, int((total_s - 3.0) / T_step))
    frac = total_s / 600.0
    events = [(120.0 * frac, 300.0 * frac), (420.0 * frac, 540.0 * frac)]
    try:
        sc = load_scenario(ROOT / "configs" / "walk.toml", [
            f"walk.n_steps={n_steps}", f"walk.forward_speed={args.speed}", f"walk.yaw_rate={args.yaw_rate}",
            "payload.kind=\"box\"", f"payload.mass={args.mass}", f"payload.profile={payload_profile(events)}",
            f"solver.name=\"{args.solver}\"", "output.plots=false", "output.progress=false",
        ])
    except ConfigError as exc:
        ap.error(f"{exc} (from --minutes, --mass, --speed, --yaw-rate or --solver)")

    def payload_mass(t: float) -> float:
        """[kg] carried at t (the scenario's `payload.profile`)."""
        return sc.payload.mass * sc.payload.fraction_at(t)

    wall_build = time.perf_counter()
    try:
        setup = build_setup(sc)
    except ConfigError as exc:  # e.g. --solver
        ap.error(f"{exc} (from --solver)")
    wall_build = time.perf_counter() - wall_build
    ctrl = setup.controller
    m = setup.robot.mass
    dt = 1.0 / sc.plant.rate_hz
    every = max(1, int(round(sc.plant.rate_hz / ctrl.settings.rate_hz)))
    n = int(round(min(total_s, setup.duration_s) * sc.plant.rate_hz))
    x = setup.x0.copy()
    forces = np.zeros((ctrl.contacts.n_points, 3))
    fell = False
    samples = []
    qp_fail = 0
    ticks = 0
    tick_ms: list[float] = []
    h_err: list[float] = []
    th_err: list[float] = []
    wall0 = time.perf_counter()
    next_sample = 0.0
    t = 0.0
    print(f"soak: {total_s:.0f} s simulated, {n_steps} steps, payload {args.mass} kg at the hands picked up at "
          f"{[e[0] for e in events]} s, put down at {[e[1] for e in events]} s; plan built in {wall_build:.1f} s", flush=True)
    stopped: KeyboardInterrupt | None = None  # Ctrl-C or SIGTERM: soak.json gets what ran, marked partial
    try:
        for i in range(n + 1):
            t = i * dt
            if t >= next_sample - 1e-9:
                s = dict(t_s=round(t, 3), wall_s=round(time.perf_counter() - wall0, 1), rss_mb=round(rss_mb(), 1), maxrss_mb=round(maxrss_mb(), 1),
                         payload_kg=payload_mass(t), qp_failures=qp_fail, ticks=ticks,
                         com_h_err_max_mm=round(1e3 * max(h_err), 1) if h_err else None,
                         theta_err_N=round(float(np.median(th_err)), 2) if th_err else None,
                         tick_ms_median=round(float(np.median(tick_ms)), 2) if tick_ms else None,
                         distance_from_start_m=round(float(np.linalg.norm(x[0:2] - setup.x0[0:2])), 2))
                if args.tracemalloc:
                    import tracemalloc

                    s["py_heap_mb"] = round(tracemalloc.get_traced_memory()[0] / 2**20, 2)
                samples.append(s)
                print(json.dumps(s), flush=True)
                next_sample += 60.0
                h_err.clear()
                th_err.clear()
                tick_ms.clear()
            if i == n:
                break
            ctrl.commit_touchdowns(t)
            mass_t = payload_mass(t)
            theta = mass_t * GRAVITY
            heading = float(ctrl.reference.heading(t))
            offset_w = rot_z(heading) @ ctrl.payload_offset
            if i % every == 0:
                t1 = time.perf_counter()
                out = ctrl.step(t, x, payload_point=x[0:3] + offset_w)
                tick_ms.append(1e3 * (time.perf_counter() - t1))
                forces = out.forces
                ticks += 1
                if getattr(out.info, "fallback", False):
                    qp_fail += 1
                com_ref, _, _ = ctrl.reference.sample(t)
                h_err.append(abs(x[2] - com_ref[2]))
                th_err.append(float(np.linalg.norm(np.asarray(out.info.theta_hat) - theta)))
            active, points = ctrl.current_contacts(t)
            x = rk4_step(x, dt, m, ContactForces(points=points, forces=forces, active=active), Disturbance(theta, x[0:3] + offset_w), disturbance_offset=offset_w)
            if not np.all(np.isfinite(x)) or x[2] < sc.plant.fall_height_ratio * setup.robot.com_height:
                fell = True
                print(f"FELL at t = {t:.2f} s", flush=True)
                break
    except KeyboardInterrupt as exc:
        stopped = exc
        print(f"stopped at t = {t:.2f} s", flush=True)
    wall = time.perf_counter() - wall0
    samples.append(dict(t_s=round(t, 3), wall_s=round(wall, 1), rss_mb=round(rss_mb(), 1), maxrss_mb=round(maxrss_mb(), 1),
                        payload_kg=payload_mass(t), qp_failures=qp_fail, ticks=ticks, final=True,
                        **({"py_heap_mb": round(__import__("tracemalloc").get_traced_memory()[0] / 2**20, 2)} if args.tracemalloc else {})))
    print(json.dumps(samples[-1]), flush=True)
    rss = np.array([s["rss_mb"] for s in samples[1:]])  # after the first minute (warm-up: imports, caches)
    result = dict(
        simulated_s=round(t, 2), wall_s=round(wall, 1), real_time_factor=round(t / wall, 2), fell=fell, qp_failures=qp_fail, mpc_ticks=ticks,
        rss_first_min_mb=float(rss[0]) if rss.size else None, rss_last_mb=float(rss[-1]) if rss.size else None,
        rss_growth_after_1min_mb=float(rss[-1] - rss[0]) if rss.size else None, maxrss_mb=maxrss_mb(),
        samples=samples, partial=stopped is not None,
    )
    if args.tracemalloc and len(samples) > 2:
        heap = [s["py_heap_mb"] for s in samples[1:]]
        result["py_heap_growth_after_1min_mb"] = round(heap[-1] - heap[0], 3)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "soak.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=1))
    print(f"soak.json in {out}/")
    if stopped is not None:
        return interrupt_status(stopped)
    return 1 if fell else 0


if __name__ == "__main__":
    stop_on_sigterm()
    sys.exit(main())
