"""PNG plots of a run log (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_plots(out_dir: Path, a: dict[str, np.ndarray]) -> list[Path]:
    """CoM vs reference, theta_hat vs theta, corner normal forces, margins, solve times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = a["t"]
    paths: list[Path] = []

    def save(fig, name: str) -> None:
        p = out_dir / name
        fig.tight_layout()
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, (ax, lab) in enumerate(zip(axes, "xyz")):
        ax.plot(t, a["com"][:, i], label=f"CoM {lab}")
        ax.plot(t, a["com_ref"][:, i], "--", label=f"reference {lab}")
        ax.set_ylabel(f"{lab} [m]")
        ax.legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    save(fig, "com.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    for i, lab in enumerate("xyz"):
        ax.plot(t, a["theta_hat"][:, i], label=f"theta_hat {lab}")
        ax.plot(t, a["theta_true"][:, i], "--", label=f"theta {lab}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.legend(loc="best", fontsize=8, ncol=2)
    save(fig, "theta.png")

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for foot, ax in enumerate(axes):
        for j in range(4):
            ax.plot(t, a["forces"][:, 4 * foot + j, 2], label=f"corner {j}")
        ax.set_ylabel(f"{'left' if foot == 0 else 'right'} f_z [N]")
        ax.legend(loc="best", fontsize=8, ncol=4)
    axes[-1].set_xlabel("time [s]")
    save(fig, "normal_forces.png")

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    axes[0].plot(t, a["lyapunov_rate"], label="V_dot with applied u_s")
    axes[0].axhline(0.0, color="k", lw=0.5)
    axes[0].set_ylabel("V_dot")
    axes[0].legend(loc="best", fontsize=8)
    axes[1].plot(t, a["eta_margin"], label="eta margin (>= 0 holds)")
    axes[1].plot(t, a["eta_norm"], label="|eta| [kg m^2/s]")
    axes[1].axhline(0.0, color="k", lw=0.5)
    axes[1].legend(loc="best", fontsize=8)
    axes[1].set_xlabel("time [s]")
    save(fig, "margins.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.hist(a["tick_ms"], bins=50, label="tick (linearise, build, solve)")
    ax.hist(a["solve_ms"], bins=50, alpha=0.6, label="backend solve")
    ax.set_xlabel("time [ms]")
    ax.set_ylabel("ticks")
    ax.legend(loc="best", fontsize=8)
    save(fig, "solve_times.png")
    return paths
