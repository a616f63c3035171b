"""MPC tick time per QP backend, in closed loop on the centroidal payload walks (Talos, Laikago).

The tick is everything the controller does per MPC period: shift the
previous solution, linearise, build the QP, solve it, unpack; a second table
splits it into its parts (`acmpc.runlog.TICK_PARTS`: reference, adaptation,
contact schedule, linearisation, QP fill, solver setup/update, solve, the rest
of the backend call, unpack, rest).  Every installed backend runs the same
scenarios in this one process, one after the other, so the figures compare as
ratios (the machines here are shared and noisy: read medians and p99, not
single runs).  Default scenarios: the humanoid (`configs/walk_payload.toml`)
and the quadruped (`configs/laikago_trot_payload.toml`).

    python solvers/bench_tick.py [--config configs/walk_payload.toml ...] [--set key=value ...]
        [--solvers piqp,proxqp,...] [--out solvers/results/tick_bench.json] [--profile K]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")


from acmpc.centroidal_sim import build_setup, run_centroidal  # noqa: E402
from acmpc.config import load_scenario  # noqa: E402
from acmpc.exceptions import interrupt_status, stop_on_sigterm  # noqa: E402
from acmpc.qp import available_backends  # noqa: E402
from acmpc.validation import cli_number  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def repo_relative(path: str) -> str:
    """``path`` relative to the repository when inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(path)


def write_bench_json(out: str | Path, rows: list[dict], partial: bool, **fields: Any) -> Path:
    """``fields``, the machine, ``rows`` and ``partial`` (a run stopped before its end) as JSON at ``out``."""
    result = dict(
        **fields,
        machine=dict(platform=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(), python=sys.version.split()[0]),
        rows=rows,
        partial=partial,
    )
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    return path


def _run_rows(configs: list[str], names: list[str], overrides: list[str], rows: list[dict]) -> None:
    """One closed loop per scenario and backend; each row appended to ``rows`` as it finishes."""
    for config in configs:
        for name in names:
            sc = load_scenario(config, ["output.plots=false", "output.progress=false", f"solver.name={name}", *overrides])
            setup = build_setup(sc)
            t0 = time.perf_counter()
            s = run_centroidal(setup)
            rows.append(
                dict(
                    config=repo_relative(config),
                    solver=name,
                    tick_median_ms=s["mpc_tick_ms"]["median"],
                    tick_p99_ms=s["mpc_tick_ms"]["p99"],
                    tick_max_ms=s["mpc_tick_ms"]["max"],
                    solve_median_ms=s["solve_ms_median"],
                    build_median_ms=s["build_ms_median"],
                    qp_failures=s["qp_failures"],
                    mpc_ticks=s["mpc_ticks"],
                    fell=s["fell"],
                    com_err_rms_m=s["com_err_rms_m"],
                    parts_median_ms=s.get("mpc_tick_parts_ms", {}),
                    wall_s_per_sim_s=s.get("wall_s_per_sim_s", {}),
                    solver_setups=getattr(setup.controller.backend, "n_setups", None),
                    solver_pattern_reuses=getattr(setup.controller.backend, "n_pool_hits", None),
                    solver_prepared=s.get("solver_prepared"),  # set up before the loop (`solver.prepare`)
                    wall_s=time.perf_counter() - t0,
                )
            )
            print(f"{Path(config).stem:22s} {name:10s} tick median {rows[-1]['tick_median_ms']:7.2f} ms  p99 {rows[-1]['tick_p99_ms']:7.2f} ms  "
                  f"failures {s['qp_failures']}/{s['mpc_ticks']}  fell {s['fell']}", flush=True)


def _write(args: argparse.Namespace, configs: list[str], rows: list[dict], partial: bool) -> Path:
    """The rows with their ratio to the fastest backend of each scenario, written to ``args.out``."""
    for config in configs:  # ratios within one scenario
        mine = [r for r in rows if r["config"] == repo_relative(config)]
        ok = [r for r in mine if r["qp_failures"] == 0 and not r["fell"]]
        best = min(ok, key=lambda r: r["tick_median_ms"]) if ok else None
        for r in mine:
            r["median_ratio_to_fastest"] = r["tick_median_ms"] / best["tick_median_ms"] if best else None
    return write_bench_json(args.out, rows, partial, configs=[repo_relative(c) for c in configs], overrides=args.overrides)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", action="append", default=None,
                    help="scenario TOML (repeatable; default: the Talos and the Laikago payload walks)")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--solvers", default=None, help="comma-separated backends (default: every installed one)")
    ap.add_argument("--out", default=str(ROOT / "solvers" / "results" / "tick_bench.json"))
    ap.add_argument("--profile", type=cli_number(lo=0, integer=True), default=0, metavar="K",
                    help="after the table: cProfile of the controller tick (first scenario, first backend), its K "
                         "functions with the most time of their own (the Python around the solve, function by function)")
    args = ap.parse_args(argv)
    configs = args.config or [str(ROOT / "configs" / "walk_payload.toml"), str(ROOT / "configs" / "laikago_trot_payload.toml")]
    names = args.solvers.split(",") if args.solvers else available_backends()
    unknown = [n for n in names if n.strip().lower().split(":", 1)[-1] not in available_backends()]  # as make_backend reads them
    if unknown:
        ap.error(f"--solvers: {', '.join(map(repr, unknown))} not installed; available: {', '.join(available_backends())}")
    rows = []
    try:
        _run_rows(configs, names, args.overrides, rows)
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: keep the rows measured so far
        _write(args, configs, rows, partial=True)
        print(f"bench_tick: stopped after {len(rows)} of {len(configs) * len(names)} runs; those are in {args.out} (\"partial\": true)",
              file=sys.stderr)
        return interrupt_status(exc)
    out = _write(args, configs, rows, partial=False)
    print("\n| scenario | backend | tick median [ms] | tick p99 [ms] | solve median [ms] | build median [ms] | failures | x fastest | real time |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = f"{r['median_ratio_to_fastest']:.2f}" if r["median_ratio_to_fastest"] else "-"
        total = r["wall_s_per_sim_s"].get("total")
        rt = f"{1.0 / total:.1f}x" if total else "-"
        print(f"| {Path(r['config']).stem} | {r['solver']} | {r['tick_median_ms']:.2f} | {r['tick_p99_ms']:.2f} | {r['solve_median_ms']:.2f} | "
              f"{r['build_median_ms']:.2f} | {r['qp_failures']}/{r['mpc_ticks']} | {ratio} | {rt} |")
    parts = list(rows[0]["parts_median_ms"]) if rows else []
    if parts:  # where the tick goes: medians of each part and their share of the summed medians
        print("\n| scenario | backend | " + " | ".join(f"{p} [ms]" for p in parts) + " |")
        print("|---|---|" + "---|" * len(parts))
        for r in rows:
            med = r["parts_median_ms"]
            total = sum(med.values()) or 1.0
            print(f"| {Path(r['config']).stem} | {r['solver']} | " + " | ".join(f"{med.get(p, float('nan')):.3f} ({100 * med.get(p, 0.0) / total:.0f} %)" for p in parts) + " |")
    print(f"\nwritten {out}")
    if args.profile > 0:
        profile_tick(configs[0], names[0], args.overrides, args.profile)
    return 0


def profile_tick(config: str, solver: str, overrides: list[str], top: int) -> None:
    """Print the ``top`` functions by own time inside the controller's tick (cProfile; its overhead
    inflates small functions, so read the order and the call counts, not the absolute times)."""
    import cProfile
    import pstats

    sc = load_scenario(config, ["output.plots=false", "output.progress=false", f"solver.name={solver}", *overrides])
    setup = build_setup(sc)
    ctrl = setup.controller
    prof = cProfile.Profile()
    step = ctrl.step

    def profiled(*a, **kw):
        prof.enable()
        try:
            return step(*a, **kw)
        finally:
            prof.disable()

    ctrl.step = profiled
    s = run_centroidal(setup)
    ticks = max(int(s["mpc_ticks"]), 1)
    stats = pstats.Stats(prof)
    rows = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]  # (cc, nc, tottime, cumtime, callers)
    total = sum(v[2] for v in stats.stats.values())
    print(f"\nprofile of the tick, {Path(config).stem}, {solver}: {1e3 * total / ticks:.2f} ms per tick under cProfile; "
          f"own time per tick [us], calls per tick")
    print("| function | own [us / tick] | share | calls / tick |")
    print("|---|---|---|---|")
    for (file, line, func), (_, ncalls, tottime, _, _) in rows:
        where = f"{repo_relative(file)}:{line}" if file != "~" else "built-in"
        print(f"| `{func}` ({where}) | {1e6 * tottime / ticks:.1f} | {100 * tottime / total:.0f} % | {ncalls / ticks:.1f} |")


if __name__ == "__main__":
    stop_on_sigterm()
    sys.exit(main())
