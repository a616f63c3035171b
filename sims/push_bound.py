"""The stance-sole bound of a recorded push: the largest push the sole could have taken without a step.

For each run directory (a PyBullet humanoid run's ``log.npz`` and ``summary.json``, made with the
given config and overrides), the capture point along the push when it starts, the stance sole's outer
edge along the push, and `acmpc.push_bound.ankle_push_limit` with the body upright (the push's
moment about the CoM cancelled by the ground) and free to rotate.  The push link's height above the
CoM is taken at the robot's reference configuration; the mass is the robot's plus a box payload's.

    python sims/push_bound.py RUN_DIR [RUN_DIR ...] [--config configs/pybullet/walk_push.toml] [--set key=value ...]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin

from acmpc.config import Scenario, load_scenario
from acmpc.exceptions import ConfigError
from acmpc.push_bound import ankle_push_limit
from acmpc.robot import load_pinocchio_model, load_robot, robot_spec
from acmpc.setup import with_default_links

ROOT = Path(__file__).resolve().parents[1]
_G = 9.81


def push_height(sc: Scenario) -> float:
    """Height [m] of the push link's centre of mass (where PyBullet applies the push) above the robot's
    CoM, at the reference configuration."""
    robot = load_robot(robot_spec(sc.robot))
    sc = with_default_links(sc, robot)
    model = load_pinocchio_model(robot.spec)
    data = model.createData()
    if not model.existBodyName(sc.push.link):
        raise SystemExit(f"push.link: {sc.push.link!r} is not a link of {robot.name}")
    fid = model.getBodyId(sc.push.link)
    pin.forwardKinematics(model, data, robot.q_ref)
    pin.updateFramePlacements(model, data)
    com = pin.centerOfMass(model, data, robot.q_ref)
    point = data.oMf[fid].act(model.frames[fid].inertia.lever)
    return float(point[2] - com[2])


def bound_of_run(run: Path, sc: Scenario, h: float, half: tuple[float, float]) -> dict:
    """The push's start read from ``run``'s log, and the bound there.  The support's outer edge along the
    push is the furthest of the soles on the ground then (meant for pushes towards the stance foot)."""
    d = np.load(run / "log.npz")
    s = json.loads((run / "summary.json").read_text())
    force = np.asarray(sc.push.force, float)
    F = float(np.linalg.norm(force[:2]))
    if F <= 0 or sc.push.duration_s <= 0:
        raise SystemExit("push.force / push.duration_s: the scenario has no horizontal push")
    u = force[:2] / F
    t = d["t"]
    i = int(np.searchsorted(t, sc.push.start_s - 1e-9))
    if i >= t.size:
        raise SystemExit(f"{run}: the log ends at {t[-1]:.2f} s, before the push at {sc.push.start_s} s")
    com = d["com"]
    vel = np.gradient(com[:, :2], t, axis=0)
    z = float(com[i, 2])
    omega = math.sqrt(_G / z)
    xi = com[i, :2] + vel[i] / omega
    feet = d["foot_xy"][i]  # (feet, 2) sole centres
    touching = d["foot_z"][i] < 0.01
    yaw = float(d["base_rpy"][i, 2])
    c, sn = math.cos(yaw), math.sin(yaw)
    ux, uy = c * u[0] + sn * u[1], -sn * u[0] + c * u[1]  # push direction in the heading frame
    reach = half[0] * abs(ux) + half[1] * abs(uy)  # the sole rectangle's support along u
    edges = [float(feet[f] @ u) + reach for f in range(feet.shape[0]) if touching[f]]
    if not edges:
        raise SystemExit(f"{run}: no foot on the ground at {t[i]:.2f} s")
    edge = max(edges)  # the support's outer edge along the push
    margin = edge - float(xi @ u)
    mass = float(s["mass_kg"]) + (float(s.get("payload_mass_kg", 0.0)) if s.get("payload_kind") == "box" else 0.0)
    return dict(run=str(run), t_s=float(t[i]), push_N=F, fell=bool(s["fell"]), feet_down=int(touching.sum()),
                margin_m=margin, com_height_m=z, mass_kg=mass, push_height_m=h,
                limit_upright_N=ankle_push_limit(mass, z, margin, sc.push.duration_s, h),
                limit_free_N=ankle_push_limit(mass, z, margin, sc.push.duration_s, 0.0))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--config", default=str(ROOT / "configs" / "pybullet" / "walk_push.toml"))
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args(argv)
    missing = [str(r) for r in args.runs if not (r / "log.npz").is_file() or not (r / "summary.json").is_file()]
    if missing:
        ap.error(f"runs: no log.npz and summary.json in {', '.join(missing)} (run directories of `acmpc run`)")
    try:
        sc = load_scenario(args.config, args.overrides)
    except ConfigError as exc:
        ap.error(str(exc))
    robot = load_robot(robot_spec(sc.robot))
    h = push_height(sc)
    half = tuple(robot.right.half_extents)
    print("| run | t [s] | push [N] | fell | feet down | capture point inside the edge [cm] | CoM height [m] | "
          "mass [kg] | push above CoM [m] | limit, upright body [N] | limit, free rotation [N] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for run in args.runs:
        r = bound_of_run(run, sc, h, half)
        print(f"| {run.name} | {r['t_s']:.2f} | {r['push_N']:.0f} | {r['fell']} | {r['feet_down']} | {100 * r['margin_m']:.1f} | "
              f"{r['com_height_m']:.3f} | {r['mass_kg']:.1f} | {r['push_height_m']:.2f} | {r['limit_upright_N']:.0f} | "
              f"{r['limit_free_N']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
