"""A QP backend stand-in for the failure-mode tests."""

from __future__ import annotations

from acmpc.qp import QPResult, QPStatus


class StatusBackend:
    """Reports a fixed failure status on every solve (the controller must fall back, never raise)."""

    def __init__(self, status: QPStatus = QPStatus.FAILED):
        self.status = status
        self.name = f"fake-{status.value}"

    def solve(self, problem, initvals=None) -> QPResult:
        return QPResult(status=self.status, x=None, y=None, z=None, solve_time_s=0.0, setup_time_s=0.0,
                        iterations=None, primal_residual=float("inf"), message="injected")

    def reset(self) -> None:
        pass
