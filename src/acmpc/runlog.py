"""Run log: time series at the MPC rate, the summary.json contract, written even on failure."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .controller import TickOutput
from .model import rot_z

SLACK_TOL = 1e-6  # a slack above this counts as used [same units as the constraint]
ETA_VIOLATION_TOL = 1e-3  # [kg m^2/s] a planned eta(1) this far outside the exact ball counts (summary `eta_violation_ticks`)


#: Where an MPC tick's time goes (`TickInfo.parts_ms`): the reference and payload arm, the adaptive
#: laws, the contact schedule over the horizon, the shifted linearisation, the QP fill, the backend
#: call split into its setup (our conversion + the solver's setup or in-place update), the solver's
#: own solve and the rest of the call (result check and packaging), unpacking the solution, and the
#: rest of the tick (step timing, recovery, fallback, bookkeeping).
TICK_PARTS = ("reference", "adaptation", "contacts", "linearise", "build", "solver_setup", "solve", "backend", "unpack", "rest")


def friction_violation(forces: np.ndarray, active: np.ndarray, yaw: np.ndarray, mu_bar: float, f_min: float) -> float:
    """Largest violation [N] of the friction pyramids (and f_z >= f_min) by active corner forces (world)."""
    worst = 0.0
    for j in np.flatnonzero(active):
        f = rot_z(float(yaw[j])).T @ forces[j]
        worst = max(worst, abs(f[0]) - mu_bar * f[2], abs(f[1]) - mu_bar * f[2], f_min - f[2])
    inactive = ~np.asarray(active, bool)
    if np.any(inactive):
        worst = max(worst, float(np.abs(forces[inactive]).max()))
    return max(worst, 0.0)


@dataclass
class RunLog:
    """Per-tick records; `save` writes ``log.npz`` and ``summary.json``."""

    meta: dict[str, Any]
    rows: dict[str, list] = field(default_factory=dict)
    # the keys one `record_tick` writes: a signal can stop a run between two of its appends, so `arrays` cuts them to
    # their common length (the last tick is then dropped whole rather than half written)
    _tick_keys: tuple[str, ...] = field(default=(), repr=False)

    def record(self, **values: Any) -> None:
        for key, v in values.items():
            self.rows.setdefault(key, []).append(np.asarray(v, dtype=float) if not isinstance(v, str) else v)

    def record_tick(self, out: TickOutput, x: np.ndarray, com_plan: np.ndarray, theta_true: np.ndarray, friction_viol: float) -> None:
        """One MPC tick; ``com_plan`` is the planner's CoM reference (the tracked one, with the payload shift, is in ``out``)."""
        i = out.info
        values = dict(
            t=i.t,
            com=x[0:3],
            h_lin=x[3:6],
            h_ang=x[6:9],
            com_ref=i.com_ref,
            com_plan=com_plan,
            forces=out.forces,
            active=out.active.astype(float),
            theta_hat=i.theta_hat,
            theta_true=theta_true,
            u_t=i.u_t,
            u_s=i.u_s,
            z1=i.z1,
            z2=i.z2,
            lyapunov_rate=i.lyapunov_rate,
            lyapunov_slack=i.lyapunov_slack,
            eta_slack=i.eta_slack,
            eta_margin=i.eta_margin,
            eta_norm=float(np.linalg.norm(x[6:9] - i.hw_ref)),
            hw_ref=i.hw_ref,
            moment_hat=i.moment_hat,
            attitude_err=i.attitude_err,
            z2_deficit=i.z2_deficit,
            solve_ms=i.solve_ms,
            build_ms=i.build_ms,
            tick_ms=i.tick_ms,
            fallback=float(i.fallback),
            friction_violation=friction_viol,
            adapted=float(i.adapted),
            **{f"tick_{k}_ms": i.parts_ms.get(k, float("nan")) for k in TICK_PARTS},
            status=i.status,
            eta_form=i.eta_form,
        )
        if not self._tick_keys:
            self._tick_keys = tuple(values)
        self.record(**values)

    def arrays(self) -> dict[str, np.ndarray]:
        rows = self.rows
        if self._tick_keys:
            n = min(len(rows.get(k, ())) for k in self._tick_keys)
            rows = {k: (v[:n] if k in self._tick_keys else v) for k, v in rows.items()}
        out = {}
        for key, vals in rows.items():
            if vals and isinstance(vals[0], str):
                out[key] = np.array(vals, dtype=str)
            else:
                out[key] = np.array(vals, dtype=float) if vals else np.zeros(0)
        return out

    def summary(self, fell: bool, wall_time_s: float, duration_s: float, partial: bool, error: str | None = None) -> dict[str, Any]:
        a = self.arrays()
        n = len(a.get("t", []))
        theta_true = a["theta_true"][-1] if n else np.zeros(3)
        theta_hat = a["theta_hat"][-1] if n else np.zeros(3)
        norm_true = float(np.linalg.norm(theta_true))
        if n:
            err = np.linalg.norm(a["com"] - a["com_ref"], axis=1)
            t = a["t"]
            last = t >= t[-1] - 1.0 + 1e-9
            height_err = float(np.mean(np.abs(a["com"][last, 2] - a["com_ref"][last, 2])))
            lag_xy = float(np.mean(np.linalg.norm(a["com"][last, :2] - a["com_ref"][last, :2], axis=1)))
            tick_ms = a["tick_ms"]
            distance = float(np.linalg.norm(a["com"][-1, :2] - a["com"][0, :2]))
        else:
            err = np.zeros(1)
            height_err = float("nan")
            lag_xy = float("nan")
            tick_ms = np.zeros(1)
            distance = 0.0
        summary = dict(self.meta)
        summary.update(
            duration_s=float(duration_s),
            wall_time_s=float(wall_time_s),
            real_time_factor=float(duration_s / wall_time_s) if wall_time_s > 0 else None,
            fell=bool(fell),
            partial=bool(partial),
            distance_m=distance,
            theta_true=theta_true.tolist(),
            theta_hat_final=theta_hat.tolist(),
            theta_rel_err=(float(np.linalg.norm(theta_hat - theta_true)) / norm_true) if norm_true > 0 else None,
            theta_err_N=float(np.linalg.norm(theta_hat - theta_true)),  # [N] also when nothing is carried at the end
            com_err_rms_m=float(np.sqrt(np.mean(err**2))),
            com_err_max_m=float(np.max(err)),
            com_height_err_final_m=height_err,
            com_err_final_xy_m=lag_xy,  # [m] horizontal CoM - reference, mean over the last second
            friction_violation_max_N=float(np.max(a["friction_violation"])) if n else 0.0,
            lyapunov_slack_ticks=int(np.sum(a["lyapunov_slack"] > SLACK_TOL)) if n else 0,
            eta_slack_ticks=int(np.sum(a["eta_slack"] > SLACK_TOL)) if n else 0,
            lyapunov_slack_max=float(np.max(a["lyapunov_slack"])) if n else 0.0,
            eta_slack_max=float(np.max(a["eta_slack"])) if n else 0.0,
            # the plan's own eta(1) outside the exact ball max(|eta0|, alpha_bar) [kg m^2/s]: what the linearised
            # plane(s) let through (`mpc.eta_memory`); NaN margins (fallback ticks) do not count
            eta_violation_ticks=int(np.sum(np.nan_to_num(a["eta_margin"], nan=0.0) < -ETA_VIOLATION_TOL)) if n else 0,
            eta_violation_max=float(max(0.0, -np.nanmin(a["eta_margin"]))) if n and np.any(np.isfinite(a["eta_margin"])) else 0.0,
            lyapunov_rate_max=float(np.max(a["lyapunov_rate"])) if n else None,
            qp_failures=int(np.sum(a["fallback"])) if n else 0,
            fallback_by_status=(
                {str(k): int(np.sum((a["status"] == k) & (a["fallback"] > 0))) for k in sorted(set(a["status"][a["fallback"] > 0]))} if n else {}
            ),
            mpc_ticks=int(n),
            mpc_tick_ms={
                "median": float(np.median(tick_ms)),
                "p99": float(np.percentile(tick_ms, 99)),
                "max": float(np.max(tick_ms)),
            },
            mpc_tick_parts_ms={k: float(np.nanmedian(a[f"tick_{k}_ms"])) for k in TICK_PARTS if f"tick_{k}_ms" in a and np.any(np.isfinite(a[f"tick_{k}_ms"]))} if n else {},
            solve_ms_median=float(np.median(a["solve_ms"])) if n else None,
            build_ms_median=float(np.median(a["build_ms"])) if n else None,
            eta_form_ticks={form: int(np.sum(a["eta_form"] == form)) for form in sorted(set(a["eta_form"]))} if n else {},
        )
        if error:
            summary["error"] = error
        return summary

    def save(self, out_dir: Path, summary: dict[str, Any]) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out_dir / "log.npz", **self.arrays())
        (out_dir / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2) + "\n")

    def save_with_plots(self, out_dir: Path, summary: dict[str, Any], plots: bool) -> None:
        """`save`, then the PNG plots; a plotting error is noted in the summary, never loses the run."""
        self.save(out_dir, summary)
        if plots and self.rows:
            try:
                from .plots import write_plots

                write_plots(out_dir, self.arrays())
            except Exception as exc:  # noqa: BLE001 - plots are a convenience
                summary["plot_error"] = str(exc)
                self.save(out_dir, summary)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


__all__ = ["RunLog", "friction_violation"]
