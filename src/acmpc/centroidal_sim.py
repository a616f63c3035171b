"""Closed loop on the exact centroidal dynamics: RK4 plant at ``plant.rate_hz``, MPC at ``mpc.rate_hz``.

Forces are held between MPC ticks; a corner whose contact is not active at
the plant's current time applies nothing.  The disturbance (payload weight
plus explicit force) is unknown to the controller: it only sees the state.
`CentroidalPlant` is this plant for `acmpc.runner.run_closed_loop`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .model import ContactForces, Disturbance, contact_moments, held_rate_terms, rk4_affine, rot_z
from .runlog import RunLog
from .runner import MpcInputs, run_closed_loop
from .setup import Setup, build_setup, payload_offset, robot_contacts, run_meta, true_disturbance

__all__ = ["CentroidalPlant", "Setup", "build_setup", "payload_offset", "robot_contacts", "run_centroidal", "run_meta", "true_disturbance"]


class CentroidalPlant:
    """The exact centroidal dynamics (RK4 at ``plant.rate_hz``) with the scenario's payload and push."""

    sim = "centroidal"

    def __init__(self, setup: Setup):
        self.setup = setup
        sc, ctrl = setup.scenario, setup.controller
        self.dt = 1.0 / sc.plant.rate_hz
        self.mpc_every = max(1, int(round(sc.plant.rate_hz / ctrl.settings.rate_hz)))
        self.n_steps = int(round(setup.duration_s * sc.plant.rate_hz))
        self.x = setup.x0.copy()
        self.forces = np.zeros((ctrl.contacts.n_points, 3))
        self.t = 0.0
        self._theta = np.zeros(3)
        self._offset_w = np.zeros(3)
        self._advance_s = 0.0  # [s] wall time integrating the plant
        self._held: tuple | None = None  # (forces, active, points, contact_moments): the contacts held over plant steps
        self._terms: tuple | None = None  # (moments, theta, offset, `held_rate_terms`): the rate held over plant steps
        self._ramp: float | None = None  # the payload fraction `_theta` was computed for
        self._heading: tuple | None = None  # (heading [rad], body-frame offset) `_offset_w` was computed for
        self._next_reach_t = 0.0  # [s] when the reach test (`_reach_due`) runs next
        self.fall_reason: str | None = None  # why the plant called a fall: height, rise, reach, non_finite
        self._pushes = bool(np.any(sc.push.force)) and sc.push.duration_s > 0

    def meta(self) -> dict[str, Any]:
        return dict(plant_rate_hz=self.setup.scenario.plant.rate_hz)

    def start(self, log: RunLog) -> None:
        pass

    def sense(self, i: int) -> float:
        ctrl = self.setup.controller
        self.t = t = i * self.dt
        ctrl.commit_touchdowns(t)
        sc = self.setup.scenario
        ramp = sc.payload.fraction_at(t)
        if ramp != self._ramp:  # the payload (the log adds the push); the same array while it is unchanged
            self._ramp, self._theta = ramp, true_disturbance(sc, t)
        key = (float(ctrl.reference.heading(t)), ctrl.payload_offset)
        if self._heading is None or key[0] != self._heading[0] or key[1] is not self._heading[1]:
            self._heading, self._offset_w = key, rot_z(key[0]) @ key[1]
        return t

    def mpc_inputs(self, t: float) -> MpcInputs:
        return MpcInputs(x=self.x, payload_point=self.x[0:3] + self._offset_w)

    def on_mpc(self, t: float, out: Any, log: RunLog) -> None:
        self.forces = out.forces

    def advance(self, i: int, t: float) -> bool:
        t0 = time.perf_counter()
        fell = self._advance(t)
        self._advance_s += time.perf_counter() - t0
        return fell

    def wall_parts(self) -> dict[str, float]:
        """Wall time [s] so far integrating the plant (contacts, push, RK4)."""
        return {"plant": self._advance_s}

    def _advance(self, t: float) -> bool:
        setup, sc = self.setup, self.setup.scenario
        x = self.x
        active, points = setup.controller.current_contacts(t)
        push = sc.push.force_at(t, setup.push_start_s) if self._pushes else None
        if push is not None and np.any(push):  # at the CoM, held over the plant step like the contact forces
            points, forces_all, active = np.vstack([points, x[0:3]]), np.vstack([self.forces, push]), np.append(active, True)
            moments = contact_moments(ContactForces(points=points, forces=forces_all, active=active))
            terms = held_rate_terms(setup.robot.mass, moments, Disturbance(self._theta, x[0:3] + self._offset_w),
                                    disturbance_offset=self._offset_w)
        else:  # the same forces on the same contacts as the last step (until the next MPC tick or contact event)
            held = self._held
            if held is None or held[0] is not self.forces or held[1] is not active or held[2] is not points:
                held = self._held = (self.forces, active, points,
                                     contact_moments(ContactForces(points=points, forces=self.forces, active=active)))
            cached = self._terms
            if cached is None or cached[0] is not held[3] or cached[1] is not self._theta or cached[2] is not self._offset_w:
                # with the offset given, the disturbance's point is not used: its moment is offset x theta
                cached = self._terms = (held[3], self._theta, self._offset_w,
                                        held_rate_terms(setup.robot.mass, held[3], Disturbance(self._theta, x[0:3] + self._offset_w),
                                                        disturbance_offset=self._offset_w))
            terms = cached[3]
        self.x = x = rk4_affine(x, self.dt, terms)
        z0 = setup.robot.com_height
        if not np.isfinite(x).all():
            self.fall_reason = "non_finite"
        elif x[2] < sc.plant.fall_height_ratio * z0:
            self.fall_reason = "height"
        elif x[2] > (2.0 - sc.plant.fall_height_ratio) * z0:
            self.fall_reason = "rise"
        elif self._reach_due(t) and active.any() and \
                float(np.min(np.hypot(points[active, 0] - x[0], points[active, 1] - x[1]))) > sc.plant.fall_reach_ratio * z0:
            self.fall_reason = "reach"
        else:
            return False
        return True

    def _reach_due(self, t: float) -> bool:
        """Whether the reach test runs at this step: once per MPC period (the contacts change no faster)."""
        if t + 1e-12 < self._next_reach_t:
            return False
        self._next_reach_t = t + 1.0 / self.setup.controller.settings.rate_hz
        return True

    def elapsed(self) -> float:
        return (self.t + self.dt) if self.n_steps else 0.0

    def finish(self, summary: dict[str, Any], wall_s: float, out_dir: Path | None) -> None:
        summary["fall_reason"] = self.fall_reason  # None, or height, rise, reach, non_finite (`PlantConfig`)

    def close(self) -> None:
        pass


def run_centroidal(setup: Setup, out_dir: Path | None = None, progress: bool = False) -> dict[str, Any]:
    """Run the closed loop; write log.npz, summary.json (and plots) to out_dir; return the summary.

    On an exception or Ctrl-C the log so far is written with ``partial: true``
    and the exception is re-raised.
    """
    return run_closed_loop(setup, CentroidalPlant(setup), out_dir, progress)
