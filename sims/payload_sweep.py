"""Payload sweep in PyBullet: the largest payload each controller carries over 10 steps.

For each payload kind (a box in the hands, a front load on the pelvis 0.35 m
ahead of the CoM; for quadrupeds a box on the trunk, `laikago_trunk`,
`go2_trunk`, 10 s of trotting) and each controller (adaptive stable MPC, nominal MPC,
placo's LIPM walk as shipped or with its joint limits on), masses 0, 5,
10, ... kg are walked until the first fall.  Runs go to worker
processes (default 2: this machine has 2 cores).

    python sims/payload_sweep.py [--masses 0,5,...] [--kinds box,front] [--scenario box=CFG] [--set k=v] [--workers 2]
        [--out out/sweep]
"""

from __future__ import annotations

import argparse
import csv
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

KINDS = {
    "box": ROOT / "configs" / "pybullet" / "walk_payload.toml",
    "front": ROOT / "configs" / "pybullet" / "walk_front_load.toml",
    # quadrupeds: 10 s of trotting at 0.2 m/s with a box strapped on the trunk (adaptive and nominal only)
    "laikago_trunk": ROOT / "configs" / "pybullet" / "laikago_trot_payload.toml",
    "go2_trunk": ROOT / "configs" / "pybullet" / "go2_trot_payload.toml",
}
QUADRUPED_KINDS = ("laikago_trunk", "go2_trunk")
CONTROLLERS = {
    "adaptive": ["controller.adaptive=true", "controller.stability_constraints=true"],
    "nominal": ["controller.adaptive=false", "controller.stability_constraints=false"],
    "placo": [],  # placo's LIPM walk + DynamicsSolver (sims/placo_baseline.py), the same payload
    "placo_limits": ["placo.joint_limits=true"],
}


def one_run(scenarios: tuple[tuple[str, str], ...], overrides: tuple[str, ...], kind: str, controller: str, mass: float) -> dict:
    """One walk of ``kind``'s scenario (``scenarios``: (kind, path) pairs) with ``overrides`` and ``mass`` [kg]."""
    from acmpc.config import load_scenario
    from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet

    sc = load_scenario(dict(scenarios)[kind], [*overrides, *CONTROLLERS[controller], f"payload.mass={mass}", "output.plots=false",
                                               "output.progress=false", "output.video=false"])
    if controller.startswith("placo"):
        from acmpc_sims.placo_baseline import run_placo

        s = run_placo(sc)
    else:
        s = run_pybullet(build_pybullet(sc), None, video=False)
    return dict(
        kind=kind, controller=controller, mass_kg=mass, fell=s["fell"], duration_s=s["duration_s"], distance_m=s["distance_m"],
        com_height_err_final_m=s["com_height_err_final_m"], theta_rel_err=s["theta_rel_err"], qp_failures=s["qp_failures"],
        saturated=s.get("torque_saturated_ticks", {}), at_position_limit=s.get("position_limit_ticks", {}),
        real_time_factor=s["real_time_factor"],
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--masses", type=cli_numbers(lo=0.0), default="0,5,10,15,20,25,30,35,40,45,50", help="payloads [kg], raised in order")
    ap.add_argument("--kinds", type=cli_names(tuple(KINDS)), default="box,front")
    ap.add_argument("--controllers", type=cli_names(tuple(CONTROLLERS)), default="adaptive,nominal,placo")
    ap.add_argument("--workers", type=cli_number(lo=1, integer=True), default=2)
    ap.add_argument("--scenario", action="append", default=[], metavar="KIND=PATH",
                    help="walk this config for a kind instead of the shipped one, e.g. box=configs/pybullet/g1_walk_payload.toml "
                         "(repeatable)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override for every run, e.g. walk.forward_speed=0.1 (repeatable)")
    ap.add_argument("--out", default=str(ROOT / "out" / "sweep"))
    args = ap.parse_args(argv)
    masses = list(args.masses)
    scenarios = {k: str(v) for k, v in KINDS.items()}
    for item in args.scenario:
        kind, sep, path = item.partition("=")
        if not sep or kind not in KINDS or not path:
            ap.error(f"--scenario: expected KIND=PATH with KIND one of {', '.join(KINDS)}, got {item!r}")
        scenarios[kind] = path
    try:  # a bad config or override: one line naming it, before any worker starts
        from acmpc.config import load_scenario

        for kind in args.kinds:
            load_scenario(scenarios[kind], list(args.overrides))
    except (ConfigError, ValueError, OSError) as exc:
        ap.error(str(exc))
    run = functools.partial(one_run, tuple(scenarios.items()), tuple(args.overrides))
    # placo's LIPM walk is a biped walker: no quadruped lines for it
    lines = [(k, c) for k in args.kinds for c in args.controllers if not (k in QUADRUPED_KINDS and c.startswith("placo"))]
    out_dir = Path(args.out)
    rows = run_ladders(lines, masses, run, out_dir / "sweep.jsonl", args.workers, describe=lambda r: (
        f"{r['kind']:5s} {r['controller']:8s} {r['mass_kg']:5.1f} kg fell={r['fell']} t={r['duration_s']:.2f}s "
        f"h_err={r['com_height_err_final_m']:.4f} theta_err={r['theta_rel_err']} sat={r['saturated']}"),
        error_row=lambda line, mass: dict(kind=line[0], controller=line[1], mass_kg=mass, duration_s=None, distance_m=None,
                                          com_height_err_final_m=None, theta_rel_err=None, qp_failures=None, saturated={},
                                          at_position_limit={}, real_time_factor=None))
    (out_dir / "sweep.json").write_text(json.dumps(rows, indent=2) + "\n")
    with open(out_dir / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        w.writeheader()
        for r in rows:
            w.writerow({**r, "saturated": json.dumps(r["saturated"]), "at_position_limit": json.dumps(r["at_position_limit"])})
    print("\n| payload | controller | largest carried [kg] | first fall [kg] |")
    print("|---|---|---|---|")
    for k, c in lines:
        line = [r for r in rows if r["kind"] == k and r["controller"] == c]
        ok = [r["mass_kg"] for r in line if not r["fell"]]
        fall = [r["mass_kg"] for r in line if r["fell"]]
        print(f"| {k} | {c} | {max(ok) if ok else '-'} | {fall[0] if fall else 'none up to ' + str(masses[-1])} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
