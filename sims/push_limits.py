"""Push limits at a fixed instant: the largest 0.2 s push each controller survives, per direction.

The walk of `configs/pybullet/walk_push.toml` (10 steps at 0.2 m/s with a 10 kg box in the hands)
is pushed at the torso at t = 5 s on the MPC's clock, in the same gait phase on placo's
(`push.walk_phase`), to the left, to the right, forwards and backwards; each (controller,
direction) line raises the magnitude until the first fall.  Runs go to worker processes.

    python sims/push_limits.py [--levels 100,125,...] [--controllers adaptive,nominal,placo] [--config CFG] [--set k=v]
        [--push-at 5.0] [--out out/push_limits]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]

from acmpc.exceptions import ConfigError  # noqa: E402
from acmpc.validation import cli_names, cli_number, cli_numbers  # noqa: E402
from acmpc_sims.ladder import run_ladders  # noqa: E402
CONFIG = ROOT / "configs" / "pybullet" / "walk_push.toml"
DIRECTIONS = {"left": (0.0, 1.0), "right": (0.0, -1.0), "forward": (1.0, 0.0), "backward": (-1.0, 0.0)}
CONTROLLERS = {
    "adaptive": ["controller.adaptive=true", "controller.stability_constraints=true"],
    "nominal": ["controller.adaptive=false", "controller.stability_constraints=false"],
    "placo": [],
}
PUSH_AT_S = 5.0
PUSH_DURATION_S = 0.2  # [s] (walk_push.toml's own)


def one_run(config: str, overrides: tuple[str, ...], push_at_s: float, controller: str, direction: str, magnitude: float) -> dict:
    """One walk of ``config`` (with ``overrides``) pushed at ``push_at_s`` [s] on the MPC's clock (the same gait phase on
    placo's) with ``magnitude`` [N] in ``direction``."""
    from acmpc.config import load_scenario
    from acmpc.planning import stepping_interval

    base = load_scenario(config, list(overrides))
    t0, t1 = stepping_interval(base.walk)
    dx, dy = DIRECTIONS[direction]
    sc = load_scenario(config, [*overrides, *CONTROLLERS[controller], f"push.force=[{magnitude * dx}, {magnitude * dy}, 0.0]",
                                f"push.start_s={push_at_s}", f"push.duration_s={PUSH_DURATION_S}",
                                f"push.walk_phase={(push_at_s - t0) / (t1 - t0):.6f}",
                                "output.plots=false", "output.progress=false", "output.video=false"])
    if controller == "placo":
        from acmpc_sims.placo_baseline import run_placo

        s = run_placo(sc)
    else:
        from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

        s = run_pybullet(build_pybullet(sc), None, video=False)
    return dict(controller=controller, direction=direction, push_N=magnitude, fell=bool(s["fell"]), duration_s=s["duration_s"],
                com_height_err_final_m=s["com_height_err_final_m"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", type=cli_numbers(lo=0.0), default="100,125,150,175,200,225,250", help="push magnitudes [N], raised in order")
    ap.add_argument("--controllers", type=cli_names(tuple(CONTROLLERS)), default="adaptive,nominal,placo")
    ap.add_argument("--directions", type=cli_names(tuple(DIRECTIONS)), default=",".join(DIRECTIONS))
    ap.add_argument("--workers", type=cli_number(lo=1, integer=True), default=2)
    ap.add_argument("--config", default=str(CONFIG), help="the pushed walk (default: Talos, configs/pybullet/walk_push.toml)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override for every run, e.g. payload.mass=20 (repeatable)")
    ap.add_argument("--push-at", type=cli_number(lo=0.0), default=PUSH_AT_S, help="push start [s] on the MPC's clock")
    ap.add_argument("--out", default=str(ROOT / "out" / "push_limits"))
    args = ap.parse_args(argv)
    levels = list(args.levels)
    try:  # a bad config or override: one line naming it, before any worker starts
        from acmpc.config import load_scenario
        from acmpc.planning import stepping_interval

        t0, t1 = stepping_interval(load_scenario(args.config, list(args.overrides)).walk)
    except (ConfigError, ValueError, OSError) as exc:
        ap.error(str(exc))
    if not t0 <= args.push_at <= t1:
        ap.error(f"--push-at: {args.push_at} s is outside the walk's stepping part, {t0:.2f}-{t1:.2f} s")
    lines = [(c, d) for c in args.controllers for d in args.directions]
    run = functools.partial(one_run, str(args.config), tuple(args.overrides), float(args.push_at))
    rows = run_ladders(lines, levels, run, Path(args.out) / "push_limits.jsonl", args.workers,
                       describe=lambda r: f"{r['controller']:8s} {r['direction']:8s} {r['push_N']:5.0f} N fell={r['fell']}",
                       error_row=lambda line, level: dict(controller=line[0], direction=line[1], push_N=level,
                                                          duration_s=None, com_height_err_final_m=None))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "push_limits.json").write_text(json.dumps(rows, indent=1) + "\n")
    ctls = args.controllers
    table = [f"| push at t = {args.push_at:g} s, 0.2 s | " + " | ".join(f"{c}: largest survived [N] (first fall)" for c in ctls) + " |", "|" + "---|" * (1 + len(ctls))]
    for d in args.directions:
        cells = []
        for c in ctls:
            line = [r for r in rows if r["controller"] == c and r["direction"] == d]
            ok = [r["push_N"] for r in line if not r["fell"]]
            fall = [r["push_N"] for r in line if r["fell"]]
            best = f"{max(ok):g}" if ok else "none"
            crashed = any(r.get("error") for r in line)
            cells.append(best + (f" ({fall[0]:g}{': the run failed' if crashed else ''})" if fall else f" (no fall up to {levels[-1]:g})"))
        table.append(f"| {d} | " + " | ".join(cells) + " |")
    (out_dir / "push_limits.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
