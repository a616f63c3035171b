"""The off-the-shelf baseline: placo's LIPM walk + DynamicsSolver driving Talos in PyBullet.

placo's `HumanoidRobot` + `FootstepsPlannerRepetitive` + `WalkPatternGenerator`
(LIPM / ZMP preview) plan the CoM, feet and trunk; a `DynamicsSolver`
(torque cost 1e-6, planar foot contacts, CoM / feet / trunk / posture tasks)
turns them into joint torques every 1 ms on the measured PyBullet state
(`acmpc_sims.pybullet_env.HumanoidEnv`, torque control).  The payload (a box held
by the hands, or a force on a link ahead of the CoM) and the pushes are those
of the MPC runs (`acmpc_sims.pybullet_loop.build_pybullet`) and unknown to placo.

    python sims/placo_baseline.py configs/pybullet/walk_front_load.toml [--set payload.mass=20]

`run_placo(scenario)` returns a summary with the MPC runs' keys (`fell`,
`com_height_err_final_m`, `distance_m`, `duration_s`, `qp_failures`, ...).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from acmpc.exceptions import ConfigError

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

def placo_frames(spec, torso: str) -> dict[str, tuple[str, tuple[float, float, float]]]:
    """The fixed frames placo's HumanoidRobot needs ({name: (parent link, origin [m] in it)}): its feet at the
    robot's sole frames (plus `sole_offset`, the sole plane's centre), its trunk at the torso link."""
    off = tuple(float(x) for x in spec.sole_offset)
    return {"left_foot": (spec.left_sole_frame, off), "right_foot": (spec.right_sole_frame, off), "trunk": (torso, (0.0, 0.0, 0.0))}


def placo_urdf_text(urdf_path: str, frames: dict[str, tuple[str, tuple[float, float, float]]]) -> str:
    """The URDF with absolute mesh paths (`acmpc_sims.pybullet_env.resolve_meshes`) and the fixed frames placo's
    HumanoidRobot needs (`placo_frames`)."""
    import xml.etree.ElementTree as ET

    from acmpc_sims.pybullet_env import resolve_meshes

    root = ET.parse(urdf_path).getroot()
    resolve_meshes(root, urdf_path)
    text = ET.tostring(root, encoding="unicode")
    extra = []
    for name, (parent, xyz) in frames.items():
        if re.search(rf'<link\s+name="{name}"', text):
            continue
        if not re.search(rf'<link\s+name="{re.escape(parent)}"', text):
            raise ConfigError("robot", f"the placo baseline attaches its frame {name!r} to the link {parent!r}, which "
                                       f"{Path(urdf_path).name} does not have (a sole or torso frame that is not a link)")
        extra.append(
            f'<link name="{name}"><inertial><origin xyz="0 0 0"/><mass value="0"/>'
            f'<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>'
            f'<joint name="{name}_fixed" type="fixed"><parent link="{parent}"/><child link="{name}"/>'
            f'<origin xyz="{xyz[0]:.6g} {xyz[1]:.6g} {xyz[2]:.6g}" rpy="0 0 0"/></joint>'
        )
    i = text.rindex("</robot>")
    return text[:i] + "\n".join(extra) + "\n" + text[i:]


class PlacoWalker:
    """placo's walk pattern + dynamics solver for one scenario on a `HumanoidEnv`."""

    def __init__(self, sc, env, params):
        import placo

        from acmpc.robot import resolve_robot_path, torso_link

        self.sc, self.env, self.params = sc, env, params
        urdf = resolve_robot_path(env.spec.urdf)
        text = placo_urdf_text(urdf, placo_frames(env.spec, torso_link(env.model, env.spec)))
        self.robot = placo.HumanoidRobot(str(Path(urdf).parent), 0, text)
        q, v = env.state()
        names_placo = list(self.robot.joint_names())
        if len(q) != self.robot.model.nq:
            raise RuntimeError(f"placo model nq {self.robot.model.nq} != PyBullet/Pinocchio {len(q)}")
        env_names = list(env.joint_names)
        # joint order maps (Pinocchio model of the env vs placo's model of the same URDF)
        self.q_idx = np.array([7 + env_names.index(n) for n in names_placo])  # placo joint k <- env q index
        self.v_idx = np.array([6 + env_names.index(n) for n in names_placo])
        self.tau_to_env = np.array([names_placo.index(n) for n in env_names])
        self._set_state(q, v)
        self.robot.update_kinematics()

        w = sc.walk
        p = placo.HumanoidParameters()
        T_step = w.single_support_s + w.double_support_s
        p.single_support_duration = w.single_support_s
        p.single_support_timesteps = 12
        p.double_support_ratio = w.double_support_s / w.single_support_s
        p.startend_double_support_ratio = 1.5
        p.planned_timesteps = 60
        com0 = self.robot.com_world()
        sole_z = 0.5 * (self.robot.get_T_world_left()[2, 3] + self.robot.get_T_world_right()[2, 3])
        p.walk_com_height = float(com0[2] - sole_z)
        p.walk_foot_height = 0.05
        p.walk_trunk_pitch = 0.0
        p.walk_foot_rise_ratio = 0.2
        half = params.left.half_extents
        p.foot_length = 2 * half[0]
        p.foot_width = 2 * half[1]
        p.feet_spacing = float(params.foot_spacing)
        p.zmp_margin = 0.02
        p.foot_zmp_target_x = 0.0
        p.foot_zmp_target_y = 0.0
        p.walk_max_dtheta = 0.5
        p.walk_dtheta_spacing = 0.05
        p.walk_max_dx_forward = 0.3
        p.walk_max_dx_backward = 0.1
        p.walk_max_dy = 0.1
        self.hp = p
        self.t0 = w.initial_stand_s
        self.com_height = p.walk_com_height + sole_z

        planner = placo.FootstepsPlannerRepetitive(p)
        # one step = one foot moving; the repetitive planner's (dx, dy, dtheta) is per step
        planner.configure(w.forward_speed * T_step, w.lateral_speed * T_step, w.yaw_rate * T_step, int(w.n_steps))
        T_left = placo.flatten_on_floor(self.robot.get_T_world_left())
        T_right = placo.flatten_on_floor(self.robot.get_T_world_right())
        first = placo.HumanoidRobot_Side.left if w.first_foot == "left" else placo.HumanoidRobot_Side.right
        footsteps = planner.plan(first, T_left, T_right)
        supports = placo.FootstepsPlanner.make_supports(footsteps, 0.0, True, p.has_double_support(), True)
        self.wpg = placo.WalkPatternGenerator(self.robot, p)
        c = com0.copy()
        c[2] = p.walk_com_height
        self.traj = self.wpg.plan(supports, com0, 0.0)

        s = placo.DynamicsSolver(self.robot)
        s.dt = env.dt
        s.torque_cost = 1e-6
        s.mask_fbase(False)
        s.enable_torque_limits(True)
        if sc.placo.joint_limits:  # off in placo by default (and in the baseline as first shipped)
            s.enable_joint_limits(True)
            s.enable_velocity_limits(True)
            for name in self.robot.joint_names():
                s.set_qdd_safe(name, float(sc.placo.qdd_safe))
        self.solver = s
        self.left = s.add_frame_task("left_foot", self.robot.get_T_world_left())
        self.left.configure("left_foot", "soft", 1.0, 1.0)
        self.right = s.add_frame_task("right_foot", self.robot.get_T_world_right())
        self.right.configure("right_foot", "soft", 1.0, 1.0)
        self.contacts = {}
        for side, task in (("left", self.left), ("right", self.right)):
            ct = s.add_planar_contact(task)
            ct.length = p.foot_length
            ct.width = p.foot_width
            ct.mu = 0.5
            self.contacts[side] = ct
        self.com = s.add_com_task(com0)
        self.com.configure("com", "soft", 10.0)
        self.trunk = s.add_orientation_task("trunk", np.eye(3))
        self.trunk.configure("trunk", "soft", 1.0)
        self.posture = s.add_joints_task()
        q_ref = np.asarray(params.q_ref, float)
        self.posture.set_joints({n: float(q_ref[7 + env_names.index(n)]) for n in names_placo})
        self.posture.configure("posture", "soft", 1e-3)
        for t in (self.left.position(), self.right.position(), self.com):
            t.kp, t.kd = 400.0, 40.0
        for t in (self.left.orientation(), self.right.orientation(), self.trunk):
            t.kp, t.kd = 400.0, 40.0
        self.failures = 0
        self.last_tau = np.zeros(self.robot.model.nv - 6)

    def _set_state(self, q, v):
        qp = np.zeros(self.robot.model.nq)
        qp[:7] = q[:7]
        qp[7:] = q[self.q_idx]
        vp = np.zeros(self.robot.model.nv)
        vp[:6] = v[:6]
        vp[6:] = v[self.v_idx]
        self.robot.state.q = qp
        self.robot.state.qd = vp

    def stepping_interval(self) -> tuple[float, float]:
        """(first lift-off, last touchdown) [s] on the simulation clock: placo's walk adds long double supports at both ends."""
        ts = np.arange(0.0, self.traj.t_end, 0.005)
        single = np.array([not self.traj.support_is_both(float(t)) for t in ts])
        if not single.any():
            return self.t0, self.t0
        return self.t0 + float(ts[single][0]), self.t0 + float(ts[single][-1])

    def push_start_s(self) -> float:
        """When the scenario's push starts on placo's clock (same gait phase as the MPC's with ``push.walk_phase``)."""
        return self.sc.push.start_time(self.stepping_interval())

    def traj_time(self, t: float) -> float:
        return min(max(t - self.t0, 0.0), self.traj.t_end)

    def walking_done(self, t: float) -> bool:
        return t - self.t0 >= self.traj.t_end

    def step(self, t: float, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Joint torques (env order) for the measured (q, v) at time t."""
        import placo

        self._set_state(q, v)
        self.robot.update_kinematics()
        tt = self.traj_time(t)
        tr = self.traj
        both = bool(tr.support_is_both(tt))
        side = None if both else tr.support_side(tt)
        for name, task, get_T in (("left", self.left, tr.get_T_world_left), ("right", self.right, tr.get_T_world_right)):
            T = get_T(tt)
            task.T_world_frame = T
            is_support = both or (side == (placo.HumanoidRobot_Side.left if name == "left" else placo.HumanoidRobot_Side.right))
            self.contacts[name].active = bool(is_support)
            vel = np.asarray(tr.get_v_world_foot(placo.HumanoidRobot_Side.left if name == "left" else placo.HumanoidRobot_Side.right, tt), float) if not is_support else np.zeros(3)
            task.position().dtarget_world = vel
        self.com.target_world = np.asarray(tr.get_p_world_CoM(tt), float)
        self.com.dtarget_world = np.asarray(tr.get_v_world_CoM(tt), float) if 0 < t - self.t0 < tr.t_end else np.zeros(3)
        self.com.ddtarget_world = np.asarray(tr.get_a_world_CoM(tt), float) if 0 < t - self.t0 < tr.t_end else np.zeros(3)
        self.trunk.R_world_frame = np.asarray(tr.get_R_world_trunk(tt), float)
        res = self.solver.solve(False)
        tau = np.asarray(res.tau, float)
        if not res.success or tau.size != self.robot.model.nv:
            self.failures += 1  # hold the last torques (as acmpc's whole-body layer does)
            return self.last_tau
        self.last_tau = tau[6:][self.tau_to_env]
        return self.last_tau


def run_placo(sc, out_dir: Path | None = None) -> dict[str, Any]:
    """Run the placo baseline on scenario ``sc`` (PyBullet); the summary keys of the MPC runs."""
    from acmpc.robot import load_robot, robot_spec

    from acmpc_sims.pybullet_env import HumanoidEnv
    from acmpc_sims.pybullet_loop import add_disturbances

    from acmpc.setup import with_default_links

    params = load_robot(robot_spec(sc.robot))
    sc = with_default_links(sc, params)  # the same payload and push links as the MPC runs'
    env = HumanoidEnv(params.spec, gui=sc.pybullet.gui, lateral_friction=sc.pybullet.friction, params=params,
                      leg_collisions=sc.pybullet.leg_collisions)  # the same world as the MPC runs'
    wall0 = time.perf_counter()
    walker = PlacoWalker(sc, env, params)
    add_disturbances(env, sc, push_start_s=walker.push_start_s())
    duration = sc.duration_s if sc.duration_s > 0 else walker.t0 + walker.traj.t_end + sc.walk.final_stand_s
    n = int(round(duration / env.dt))
    c0 = env.com().copy()
    fell = False
    err_t, err_z = [], []
    solve_ms = []
    error = None
    try:
        for i in range(n):
            t = env.time
            q, v = env.state()
            t1 = time.perf_counter()
            tau = walker.step(t, q, v)
            solve_ms.append(1e3 * (time.perf_counter() - t1))
            if not np.all(np.isfinite(tau)):
                raise RuntimeError("placo returned non-finite torques")
            env.set_torques(tau)
            env.step()
            if i % 20 == 0:
                com = env.com()
                err_t.append(t)
                err_z.append(abs(com[2] - walker.com_height))
                if env.fallen():
                    fell = True
                    break
    except Exception as exc:  # noqa: BLE001 - a run that raises is a failed run; keep what we have
        error = f"{type(exc).__name__}: {exc}"
        fell = True
    c1 = env.com().copy()
    t_end = env.time
    err_t, err_z = np.asarray(err_t), np.asarray(err_z)
    last = err_z[err_t >= err_t[-1] - 1.0] if err_z.size else np.array([np.nan])
    wall = time.perf_counter() - wall0
    summary = dict(
        sim="pybullet", controller="placo", robot=sc.robot.name, adaptive=False, stability_constraints=False,
        duration_s=float(t_end), wall_time_s=wall, real_time_factor=float(t_end / wall) if wall > 0 else None,
        fell=bool(fell), distance_m=float(np.linalg.norm((c1 - c0)[:2])), com_height_err_final_m=float(np.mean(last)),
        com_height_ref_m=float(walker.com_height), theta_true=None, theta_hat_final=None, theta_rel_err=None,
        qp_failures=int(walker.failures), mpc_ticks=len(solve_ms),
        mpc_tick_ms=dict(median=float(np.median(solve_ms)) if solve_ms else None, p99=float(np.percentile(solve_ms, 99)) if solve_ms else None,
                         max=float(np.max(solve_ms)) if solve_ms else None),
        error=error, partial=error is not None,
    )
    try:
        import pybullet as pb

        pb.disconnect(env.client)
    except Exception:  # noqa: BLE001
        pass
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    from acmpc.config import load_scenario
    from acmpc.exceptions import ConfigError

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    try:
        sc = load_scenario(args.config, [*args.overrides, 'sim="pybullet"', "output.video=false"])
    except ConfigError as exc:
        ap.error(str(exc))
    s = run_placo(sc, Path(args.out) if args.out else None)
    print(json.dumps({k: s[k] for k in ("fell", "duration_s", "distance_m", "com_height_err_final_m", "qp_failures", "real_time_factor", "mpc_tick_ms", "error")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
