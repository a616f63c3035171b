"""The whole-body QP's tick by parts: quadprog's solve, Pinocchio's kinematics, and the assembly around them.

Runs a short PyBullet closed loop per scenario and records the whole-body controller's calls: the state, the
command, and the last torques (which choose the torque-limit rows of its first attempt).  It then replays each
recorded call alone, ``--passes`` times, with timers around the solve (`WholeBodyController._solve`) and the
kinematics (`WholeBodyController._kinematics`).  The assembly is the rest of the call: the constraint rows, the
tasks, the Hessian, the checks.  The first pass must give the torques the loop applied bit for bit, or the replay
would not be measuring the loop; ``replay_max_dtau_Nm`` in the output says how close it came.

Default scenarios: the Talos payload walk (4 steps), the A1 trot with its box (8 steps), and Talos carrying the
box in both hands as a closed loop (`wbc.hand_loop`, 6 s).  Every scenario runs in this one process, so the
figures compare as ratios; the machines here are shared and noisy, so read the best pass, not single calls.

    python solvers/bench_wbc.py [--config CFG ...] [--set key=value ...] [--calls N] [--passes K]
        [--solvers quadprog,daqp] [--out solvers/results/wbc_bench.json]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from acmpc.config import load_scenario  # noqa: E402
from acmpc.exceptions import ConfigError, interrupt_status, stop_on_sigterm  # noqa: E402
from acmpc.validation import cli_number  # noqa: E402
from acmpc.wbc import WbcSettings  # noqa: E402
from acmpc_solvers.bench_tick import repo_relative, write_bench_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

#: (name, config, overrides): what `make bench-wbc` measures
DEFAULT_SCENARIOS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("talos_walk_payload", "configs/pybullet/walk_payload.toml", ("walk.n_steps=4",)),
    ("a1_trot_payload", "configs/pybullet/a1_trot_payload.toml", ("walk.n_steps=8",)),
    ("talos_box_in_both_hands", "configs/pybullet/walk_carry.toml", ("wbc.hand_loop=true", "duration_s=6")),
)


def record_calls(config: str, overrides: list[str], max_calls: int) -> tuple[Any, list[tuple], dict[str, Any]]:
    """Run the PyBullet loop of ``config`` and keep its first ``max_calls`` whole-body calls:
    (q, v, command, last torques before the call, torques returned).  -> (the whole-body controller, calls, summary)."""
    from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

    sc = load_scenario(config, [*overrides, "output.video=false", "output.plots=false", "output.progress=false"])
    run = build_pybullet(sc)
    wbc = run.wbc
    calls: list[tuple] = []
    compute = wbc.compute

    def recording(q: np.ndarray, v: np.ndarray, cmd: Any):
        last_tau = wbc.last_tau.copy()
        out = compute(q, v, cmd)
        if len(calls) < max_calls:
            calls.append((q.copy(), v.copy(), copy.deepcopy(cmd), last_tau, out.tau.copy()))
        return out

    wbc.compute = recording
    try:
        summary = run_pybullet(run, None, progress=False, video=False)
    finally:
        del wbc.compute  # the class's method again
    return wbc, calls, summary


def replay(wbc: Any, calls: list[tuple], passes: int) -> dict[str, Any]:
    """Time each recorded call alone, ``passes`` times: per call [us], the best pass's mean of the total, the solve,
    the kinematics and the rest (the assembly); the first pass's largest torque difference from the loop."""
    timers = {"solve": 0.0, "kinematics": 0.0}

    def timed(key: str, fn):
        def call(*a):
            t = time.perf_counter()
            try:
                return fn(*a)
            finally:
                timers[key] += time.perf_counter() - t
        return call

    wbc._solve, wbc._kinematics = timed("solve", wbc._solve), timed("kinematics", wbc._kinematics)
    best: dict[str, Any] | None = None
    max_dtau = 0.0
    try:
        for k in range(passes):
            timers["solve"] = timers["kinematics"] = 0.0
            per_call = np.empty(len(calls))
            for i, (q, v, cmd, last_tau, tau) in enumerate(calls):
                wbc.last_tau = last_tau.copy()
                t0 = time.perf_counter()
                out = wbc.compute(q, v, cmd)
                per_call[i] = time.perf_counter() - t0
                if k == 0:
                    max_dtau = max(max_dtau, float(np.max(np.abs(out.tau - tau))))
            n = max(len(calls), 1)
            row = dict(
                total_us=1e6 * float(per_call.sum()) / n,
                solve_us=1e6 * timers["solve"] / n,
                kinematics_us=1e6 * timers["kinematics"] / n,
                call_median_us=1e6 * float(np.median(per_call)) if len(calls) else float("nan"),
                call_p99_us=1e6 * float(np.percentile(per_call, 99)) if len(calls) else float("nan"),
            )
            row["assembly_us"] = row["total_us"] - row["solve_us"] - row["kinematics_us"]
            if best is None or row["total_us"] < best["total_us"]:
                best = row
    finally:
        del wbc._solve, wbc._kinematics
    assert best is not None
    return dict(best, replay_max_dtau_Nm=max_dtau)


def _write(args: argparse.Namespace, rows: list[dict], partial: bool) -> Path:
    return write_bench_json(args.out, rows, partial, passes=args.passes, max_calls=args.calls)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", action="append", default=None,
                    help="PyBullet scenario TOML (repeatable; default: the three scenarios of the module docstring)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override a.b=value (every scenario)")
    ap.add_argument("--calls", type=cli_number(lo=1, integer=True), default=3000, help="whole-body calls recorded per scenario")
    ap.add_argument("--passes", type=cli_number(lo=1, integer=True), default=3, help="replays of the recorded calls (the best counts)")
    ap.add_argument("--solvers", default=None,
                    help="comma-separated wbc.solver names to replay the same recorded calls with, alternating pass by pass "
                         "(e.g. quadprog,daqp; default: the config's); the calls are recorded with the config's")
    ap.add_argument("--out", default=str(ROOT / "solvers" / "results" / "wbc_bench.json"))
    args = ap.parse_args(argv)
    solvers: list[str | None] = [None]
    if args.solvers:
        try:  # each as `WbcSettings` spells it (so the rows' names compare with the recorded one's)
            solvers = list(dict.fromkeys(WbcSettings(solver=x).solver for x in args.solvers.split(",") if x.strip()))
        except ConfigError as exc:
            ap.error(f"--solvers: {exc}")
        if not solvers:
            ap.error(f"--solvers: expected comma-separated wbc.solver names, got {args.solvers!r}")
    if args.config:
        scenarios = [(Path(c).stem, c, tuple(args.overrides)) for c in args.config]
    else:
        scenarios = [(name, str(ROOT / cfg), (*sets, *args.overrides)) for name, cfg, sets in DEFAULT_SCENARIOS]
    rows: list[dict] = []
    try:
        for name, config, overrides in scenarios:
            wbc, calls, summary = record_calls(config, list(overrides), args.calls)
            recorded_with = wbc.settings.solver
            best: dict[str | None, dict] = {}
            dtau: dict[str | None, float] = {}
            for _ in range(args.passes):  # the solvers alternate pass by pass: host drift hits them alike
                for solver in solvers:
                    if solver is not None:
                        wbc.settings = dataclasses.replace(wbc.settings, solver=solver)
                    r = replay(wbc, calls, 1)
                    dtau[solver] = max(dtau.get(solver, 0.0), r["replay_max_dtau_Nm"])
                    if solver not in best or r["total_us"] < best[solver]["total_us"]:
                        best[solver] = r
            for solver in solvers:
                best[solver]["replay_max_dtau_Nm"] = dtau[solver]
            wbc.settings = dataclasses.replace(wbc.settings, solver=recorded_with)
            for solver in solvers:
                row = dict(scenario=name, config=repo_relative(config), overrides=list(overrides), calls=len(calls), nv=int(wbc.nv),
                           fell=bool(summary.get("fell")), solver=solver or recorded_with, recorded_with=recorded_with, **best[solver])
                rows.append(row)
                print(f"{name:26s} {row['solver']:9s} {row['calls']:5d} calls  {row['total_us']:7.1f} us/call  (solve {row['solve_us']:6.1f}, "
                      f"kinematics {row['kinematics_us']:5.1f}, assembly {row['assembly_us']:6.1f})  replay max |dtau| "
                      f"{row['replay_max_dtau_Nm']:.1e} N m", flush=True)
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: keep the rows measured so far
        _write(args, rows, partial=True)
        print(f"bench_wbc: stopped after {len(rows)} of {len(scenarios)} scenarios; those are in {args.out} (\"partial\": true)",
              file=sys.stderr)
        return interrupt_status(exc)
    out = _write(args, rows, partial=False)
    print("\n| scenario | solver | calls | per call [us] | solve | Pinocchio kinematics | assembly | call median / p99 [us] |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scenario']} | {r['solver']} | {r['calls']} | {r['total_us']:.0f} | {r['solve_us']:.0f} | {r['kinematics_us']:.0f} | "
              f"{r['assembly_us']:.0f} | {r['call_median_us']:.0f} / {r['call_p99_us']:.0f} |")
    inexact = [f"{r['scenario']} ({r['solver']})" for r in rows if r["replay_max_dtau_Nm"] != 0.0 and r["solver"] == r["recorded_with"]]
    if inexact:
        print(f"\nnote: the replay of {', '.join(inexact)} did not reproduce the loop's torques bit for bit "
              "(see replay_max_dtau_Nm): its timings are of slightly different calls")
    print(f"\nwritten {out}")
    return 0


if __name__ == "__main__":
    stop_on_sigterm()
    sys.exit(main())
