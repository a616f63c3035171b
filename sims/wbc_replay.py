"""Replay the whole-body QP: which of its settings keep it from realising the MPC's contact forces.

Runs a PyBullet scenario, records the whole-body controller's calls (state and command) in a time
window, then solves each recorded call again with changed `wbc.*` settings and prints, per call, the
force the MPC asked of each foot and the force the whole-body QP settled on (world axis ``--axis``):

    python sims/wbc_replay.py configs/pybullet/walk_push.toml --set 'push.force=[0,-125,0]' \\
        --window 5.0,5.8 --variant notorso:w_torso=0,w_pelvis=0 --variant torque10:torque_limits_scale=10

``torque_limits_scale`` scales the torque limits the QP may use (not a `wbc` key); every other key of a
variant is a `WbcSettings` field.  The first column replays the shipped settings (it must equal the
logged run: the replay checks it).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import sys

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from acmpc.config import load_scenario  # noqa: E402
from acmpc.validation import cli_number, cli_numbers  # noqa: E402
from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet  # noqa: E402


def _variant(text: str) -> tuple[str, dict[str, float]]:
    name, _, body = text.partition(":")
    if not name or not body:
        raise SystemExit(f"--variant: expected name:key=value[,key=value], got {text!r}")
    out = {}
    for item in body.split(","):
        key, _, value = item.partition("=")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            raise SystemExit(f"--variant {name}: {key}: expected a number, got {value!r}") from None
    return name, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--set", action="append", default=[], dest="sets", help="config override a.b=value")
    ap.add_argument("--window", type=cli_numbers(lo=0.0), default="5.0,5.8", help="t0,t1 [s]: record the calls in this window")
    ap.add_argument("--every-ms", type=cli_number(lo=1, integer=True), default=40, help="record one call every this many ms")
    ap.add_argument("--axis", type=int, choices=(0, 1, 2), default=1, help="world force axis to print (0 x, 1 y, 2 z)")
    ap.add_argument("--variant", action="append", default=[], type=_variant)
    args = ap.parse_args(argv)
    if len(args.window) != 2 or args.window[0] > args.window[1]:
        ap.error(f"--window: expected t0,t1 [s] with t0 <= t1, got {','.join(map(str, args.window))}")
    t0, t1 = args.window
    sc = load_scenario(args.config, [*args.sets, "output.video=false", "output.plots=false", "output.progress=false"])
    run = build_pybullet(sc)
    wbc, env = run.wbc, run.env
    solve = wbc.compute
    calls = []

    def recording(q, v, cmd):
        res = solve(q, v, cmd)
        ms = int(round(env.time * 1000))
        if t0 <= env.time <= t1 and ms % args.every_ms == 0:
            calls.append((env.time, q.copy(), v.copy(), copy.deepcopy(cmd), res.forces.copy()))
        return res

    wbc.compute = recording
    summary = run_pybullet(run, None, video=False)
    wbc.compute = solve
    print(f"run: fell={summary['fell']} at {summary['duration_s']:.2f} s; {len(calls)} calls recorded in [{t0}, {t1}] s")
    feet = [(name, sl) for name, sl in zip(env.foot_names, (wbc.contacts.slice(k) for k in range(wbc.contacts.n_surfaces)))]
    base, tau0 = wbc.settings, wbc.tau_max.copy()
    variants = [("shipped", {}), *args.variant]
    head = ["t [s]", *[f"MPC {n}" for n, _ in feet]] + [f"{v} {n}" for v, _ in variants for n, _ in feet]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for t, q, v, cmd, logged in calls:
        row = [f"{t:.2f}"] + [f"{np.asarray(cmd.forces)[sl, args.axis].sum():.0f}" for _, sl in feet]
        for name, changes in variants:
            scale = changes.get("torque_limits_scale", 1.0)
            fields = {k: val for k, val in changes.items() if k != "torque_limits_scale"}
            try:
                wbc.settings = dataclasses.replace(base, **{k: (bool(val) if isinstance(getattr(base, k), bool) else val) for k, val in fields.items()})
            except TypeError as exc:
                raise SystemExit(f"--variant {name}: {exc}") from None
            wbc.tau_max = tau0 * scale
            res = wbc.compute(q, v, cmd)
            if name == "shipped" and not np.allclose(res.forces, logged, atol=1e-6):
                raise SystemExit(f"replay at t = {t:.3f} s differs from the run (the whole-body QP keeps state?)")
            row += [f"{res.forces[sl, args.axis].sum():.0f}" for _, sl in feet]
        wbc.settings, wbc.tau_max = base, tau0.copy()
        print("| " + " | ".join(row) + " |")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
