"""MPC tick time per QP backend, in closed loop on the centroidal payload walk.

The tick is everything the controller does per MPC period: shift the
previous solution, linearise, build the QP, solve it, unpack; a second table
splits it into its parts (`acmpc.runlog.TICK_PARTS`: reference, adaptation,
contact schedule, linearisation, QP fill, backend call, unpack, rest).  Every
installed backend runs the same scenario in this one process, one after the
other, so the figures compare as ratios (the machines here are shared and
noisy: read medians and p99, not single runs).

    python solvers/bench_tick.py [--config configs/walk_payload.toml] [--set key=value ...]
        [--solvers piqp,proxqp,...] [--out solvers/results/tick_bench.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")


from acmpc.centroidal_sim import build_setup, run_centroidal  # noqa: E402
from acmpc.config import load_scenario  # noqa: E402
from acmpc.qp import available_backends  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "walk_payload.toml"))
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--solvers", default=None, help="comma-separated backends (default: every installed one)")
    ap.add_argument("--out", default=str(ROOT / "solvers" / "results" / "tick_bench.json"))
    args = ap.parse_args(argv)
    names = args.solvers.split(",") if args.solvers else available_backends()
    rows = []
    for name in names:
        sc = load_scenario(args.config, ["output.plots=false", "output.progress=false", f"solver.name={name}", *args.overrides])
        setup = build_setup(sc)
        t0 = time.perf_counter()
        s = run_centroidal(setup)
        rows.append(
            dict(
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
                wall_s=time.perf_counter() - t0,
            )
        )
        print(f"{name:10s} tick median {rows[-1]['tick_median_ms']:7.2f} ms  p99 {rows[-1]['tick_p99_ms']:7.2f} ms  "
              f"failures {s['qp_failures']}/{s['mpc_ticks']}  fell {s['fell']}", flush=True)
    ok = [r for r in rows if r["qp_failures"] == 0 and not r["fell"]]
    best = min(ok, key=lambda r: r["tick_median_ms"]) if ok else None
    for r in rows:
        r["median_ratio_to_fastest"] = r["tick_median_ms"] / best["tick_median_ms"] if best else None
    result = dict(
        config=str(Path(args.config).relative_to(ROOT) if Path(args.config).is_relative_to(ROOT) else args.config),
        overrides=args.overrides,
        machine=dict(platform=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(), python=sys.version.split()[0]),
        fastest=best["solver"] if best else None,
        rows=rows,
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print("\n| backend | tick median [ms] | tick p99 [ms] | solve median [ms] | build median [ms] | failures | x fastest |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = f"{r['median_ratio_to_fastest']:.2f}" if r["median_ratio_to_fastest"] else "-"
        print(f"| {r['solver']} | {r['tick_median_ms']:.2f} | {r['tick_p99_ms']:.2f} | {r['solve_median_ms']:.2f} | "
              f"{r['build_median_ms']:.2f} | {r['qp_failures']}/{r['mpc_ticks']} | {ratio} |")
    parts = list(rows[0]["parts_median_ms"]) if rows else []
    if parts:  # where the tick goes, per backend: medians of each part and their share of the summed medians
        print("\n| backend | " + " | ".join(f"{p} [ms]" for p in parts) + " |")
        print("|---|" + "---|" * len(parts))
        for r in rows:
            med = r["parts_median_ms"]
            total = sum(med.values()) or 1.0
            print(f"| {r['solver']} | " + " | ".join(f"{med[p]:.3f} ({100 * med[p] / total:.0f} %)" for p in parts) + " |")
    print(f"\nwritten {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
