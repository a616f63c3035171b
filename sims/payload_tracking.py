"""How the estimate follows a load that changes (``payload.profile``), read from run directories.

For every change of the true disturbance (a stretch where theta_true's vertical part moves: a pick-up,
a put-down, a drop, a drain) it prints the change [N], the estimate's largest error from the change's
start to 2 s after its end [N], its median error 1.0-1.5 s after the end [N] and the largest CoM height
error in the first window [mm]; then the run's final figures.  Errors are |theta_hat - theta_true| at
the MPC ticks of ``log.npz``.

    python sims/payload_tracking.py out/putdown [out/other ...] [--json changes.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SETTLE_WINDOW_S = (1.0, 1.5)  # [s] after a change ends: where the settled error is read
PEAK_WINDOW_S = 2.0  # [s] after a change ends: the end of the window of the peak errors


def changes(t: np.ndarray, theta_true_z: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) tick indices of each stretch where ``theta_true_z`` [N] changes between consecutive ticks
    (a step is the pair of ticks around it)."""
    moving = np.abs(np.diff(theta_true_z)) > 1e-9
    out: list[tuple[int, int]] = []
    i = 0
    while i < len(moving):
        if moving[i]:
            j = i
            while j + 1 < len(moving) and moving[j + 1]:
                j += 1
            out.append((i, j + 1))
            i = j + 1
        else:
            i += 1
    return out


def tracking(run: Path) -> dict:
    """The run's final figures and one entry per change of its load (module docstring)."""
    a = np.load(run / "log.npz")
    s = json.loads((run / "summary.json").read_text())
    t, tz = a["t"], a["theta_true"][:, 2]
    err = np.linalg.norm(a["theta_hat"] - a["theta_true"], axis=1)
    h_err = np.abs(a["com"][:, 2] - a["com_ref"][:, 2])
    rows = []
    for i, j in changes(t, tz):
        peak = (t >= t[i]) & (t <= t[j] + PEAK_WINDOW_S)
        settle = (t >= t[j] + SETTLE_WINDOW_S[0]) & (t <= t[j] + SETTLE_WINDOW_S[1])
        rows.append(dict(
            t_start_s=round(float(t[i]), 3), t_end_s=round(float(t[j]), 3), change_N=round(float(tz[j] - tz[i]), 2),
            err_peak_N=round(float(err[peak].max()), 2),
            err_settled_N=round(float(np.median(err[settle])), 2) if settle.any() else None,
            height_err_peak_mm=round(1e3 * float(h_err[peak].max()), 2),
        ))
    return dict(run=run.name, robot=s.get("robot"), fell=s["fell"], theta_err_N=s.get("theta_err_N"),
                com_height_err_final_mm=round(1e3 * s["com_height_err_final_m"], 3), qp_failures=s["qp_failures"],
                wbc_failures=s.get("wbc_failures"), adaptation_held_ticks=s.get("adaptation_held_ticks"), changes=rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run directories (summary.json, log.npz)")
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    args = ap.parse_args(argv)
    out = []
    for run in args.runs:
        if not (run / "log.npz").exists() or not (run / "summary.json").exists():
            print(f"{run}: no log.npz / summary.json", file=sys.stderr)
            return 2
        r = tracking(run)
        out.append(r)
        print(f"{r['run']}: fell {r['fell']}, final theta error {r['theta_err_N']:.2f} N, final height error "
              f"{r['com_height_err_final_mm']:.2f} mm, QP failures {r['qp_failures']}, whole-body failures {r['wbc_failures']}")
        for c in r["changes"]:
            settled = "-" if c["err_settled_N"] is None else f"{c['err_settled_N']:.1f}"
            print(f"    {c['t_start_s']:.2f}-{c['t_end_s']:.2f} s: {c['change_N']:+.0f} N, peak error {c['err_peak_N']:.1f} N, "
                  f"{settled} N 1-1.5 s after, peak height error {c['height_err_peak_mm']:.1f} mm")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
