"""Command line: ``acmpc run CONFIG [--set key=value ...] [--out DIR] [--solver NAME]``.

Exit status: 0 done, 1 the run raised (its partial log is written),
2 bad configuration or arguments, 130 interrupted by Ctrl-C, 143 terminated by
SIGTERM (what ``timeout``, schedulers and ``kill`` send): in both cases the log
so far is written with ``partial: true`` (a campaign keeps its finished trials
in ``trials.jsonl``; ``--resume`` runs the rest).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .exceptions import ConfigError, SolverUnavailableError, Terminated, interrupt_status, stop_on_sigterm


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="acmpc", description="Adaptive stable centroidal MPC")
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a closed-loop scenario from a TOML config")
    run.add_argument("config", help="scenario TOML file (see configs/)")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override a config field, e.g. --set payload.mass=10")
    run.add_argument("--out", default=None, help="output directory (default out/<config name>)")
    run.add_argument("--solver", default=None, help="QP backend name (overrides solver.name)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    run.add_argument("--no-video", action="store_true", help="PyBullet: no video")
    run.add_argument("--gui", action="store_true", help="PyBullet: open the GUI (needs a display)")
    run.add_argument("--record-qps", default=None, metavar="DIR", help="save every tick's QP (mpc_qpbenchmark .npz format) to DIR")
    sub.add_parser("solvers", help="list the QP backends installed here")
    sub.add_parser("bench", help="QP backend comparison (solvers/bench.py; `acmpc bench --help`)", add_help=False)
    from .campaign import add_arguments as _campaign_arguments  # numpy only: the trials import their simulator

    _campaign_arguments(sub.add_parser("campaign", help="randomized trials per payload cell and controller (Table I form)"))
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small QPs: one BLAS thread is faster and steadier
    stop_on_sigterm()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:  # its own arguments, passed through
        from acmpc_solvers.bench import main as bench_main

        return int(bench_main(argv[1:]) or 0)
    args = _parser().parse_args(_join_negative_values(argv))
    if args.command == "solvers":
        from .qp import available_backends

        print("\n".join(available_backends()))
        return 0
    if args.command == "campaign":
        from .campaign import main as campaign_main

        return campaign_main(args)
    return _run(args)


# flags whose value may start with a minus sign: argparse takes "-0.2,0.3" for a flag, so it is joined to its flag
_SIGNED_VALUE_FLAGS = ("--speed-range",)


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--speed-range -0.2,0.3`` -> ``--speed-range=-0.2,0.3`` (what argparse can read)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in _SIGNED_VALUE_FLAGS and i + 1 < len(argv) and argv[i + 1].startswith("-") and argv[i + 1][1:2] in "0123456789.":
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def _run(args: argparse.Namespace) -> int:
    from .config import load_scenario

    overrides = list(args.overrides)
    for flag, value in (("--out", args.out), ("--solver", args.solver), ("--record-qps", args.record_qps)):
        if value is not None and not value.strip():
            print(f"acmpc: error: {flag}: an empty value (leave the flag out for its default)", file=sys.stderr)
            return 2
    if args.solver:
        overrides.append(f"solver.name={args.solver}")
    if args.no_plots:
        overrides.append("output.plots=false")
    if args.no_progress:
        overrides.append("output.progress=false")
    if args.gui:
        overrides.append("pybullet.gui=true")
    if args.no_video:
        overrides.append("output.video=false")
    out = Path(args.out) if args.out else Path("out") / Path(args.config).stem
    try:
        sc = load_scenario(args.config, overrides)
        for flag, directory in (("--out", out), ("--record-qps", Path(args.record_qps) if args.record_qps else None)):
            try:  # before the (long) set-up and run: the log must have somewhere to go
                if directory is not None:
                    directory.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ConfigError(flag, f"cannot make the directory {str(directory)!r} ({exc.strerror or exc})") from None
        if sc.sim == "pybullet":
            from acmpc_sims.pybullet_loop import build_pybullet, run_pybullet  # imports pybullet

            built = build_pybullet(sc)
            setup = built.setup
            controller = setup.controller
            runner = lambda out, progress: run_pybullet(built, out, progress=progress, video=sc.output.video)  # noqa: E731
        else:
            from .centroidal_sim import build_setup, run_centroidal

            setup = build_setup(sc)
            controller = setup.controller
            runner = lambda out, progress: run_centroidal(setup, out, progress=progress)  # noqa: E731
        if args.record_qps:
            from .record import QPRecorder

            controller.recorder = QPRecorder(Path(args.record_qps))
    except (ConfigError, SolverUnavailableError) as exc:
        print(f"acmpc: error: {exc}", file=sys.stderr)
        return 2
    for text in setup.warnings:
        print(f"acmpc: warning: {text}", file=sys.stderr)
    try:
        summary = runner(out, sc.output.progress and sys.stderr.isatty())
    except KeyboardInterrupt as exc:
        print(f"acmpc: {'terminated' if isinstance(exc, Terminated) else 'interrupted'}; partial log in {out}", file=sys.stderr)
        return interrupt_status(exc)
    except Exception as exc:  # noqa: BLE001
        print(f"acmpc: run failed ({type(exc).__name__}: {exc}); partial log in {out}", file=sys.stderr)
        return 1
    keys = [
        "fell", "distance_m", "theta_true", "theta_hat_final", "theta_rel_err", "theta_err_N", "com_err_rms_m", "com_height_err_final_m",
        "friction_violation_max_N", "qp_failures", "lyapunov_slack_ticks", "eta_slack_ticks",
        "mpc_tick_ms", "real_time_factor", "real_time_factor_without_video", "wbc_failures", "stance_force_err_N",
    ]
    print(json.dumps({k: summary.get(k) for k in keys}, indent=1))
    for text in summary.get("warnings", []):
        if text not in setup.warnings:  # what the run itself found (those of the scenario were printed before it)
            print(f"acmpc: warning: {text}", file=sys.stderr)
    if summary.get("video"):
        print(f"video: {summary['video']}")
    print(f"summary, log and plots in {out}/")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
