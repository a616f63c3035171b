"""The scripts under sims/ and solvers/ refuse a bad flag before running anything: exit 2, the flag named."""

from __future__ import annotations

import argparse
import importlib

import pytest

from acmpc.validation import cli_names, cli_number, cli_numbers

CASES = [
    ("acmpc_sims.payload_sweep", ["--masses", "0,x"], "--masses"),
    ("acmpc_sims.payload_sweep", ["--masses", "-5"], "--masses"),
    ("acmpc_sims.payload_sweep", ["--kinds", "bogus"], "--kinds"),
    ("acmpc_sims.payload_sweep", ["--workers", "0"], "--workers"),
    ("acmpc_sims.push_limits", ["--levels", "1,x"], "--levels"),
    ("acmpc_sims.push_limits", ["--directions", "up"], "--directions"),
    ("acmpc_sims.push_limits", ["--controllers", "bogus"], "--controllers"),
    ("acmpc_sims.push_limits", ["--set", "payload.mass=-1"], "payload.mass"),
    ("acmpc_sims.push_limits", ["--config", "/no/such.toml"], "/no/such.toml"),
    ("acmpc_sims.push_limits", ["--push-at", "0.1"], "--push-at"),  # before the first lift-off
    ("acmpc_sims.payload_sweep", ["--scenario", "boxx=configs/pybullet/walk.toml"], "--scenario"),
    ("acmpc_sims.payload_sweep", ["--scenario", "box"], "--scenario"),
    ("acmpc_sims.payload_sweep", ["--set", "walk.bogus=1"], "walk.bogus"),
    ("acmpc_sims.soak", ["--minutes", "-1"], "--minutes"),
    ("acmpc_sims.soak", ["--mass", "-1"], "--mass"),
    ("acmpc_sims.soak", ["--minutes", "100"], "walk.n_steps"),  # a plan longer than an hour
    ("acmpc_sims.push_bound", ["/no/such/run"], "runs"),
    ("acmpc_sims.wbc_replay", ["configs/pybullet/walk_push.toml", "--window", "6,5"], "--window"),
    ("acmpc_sims.wbc_replay", ["configs/pybullet/walk_push.toml", "--every-ms", "0"], "--every-ms"),
    ("acmpc_sims.wbc_replay", ["configs/pybullet/walk_push.toml", "--axis", "5"], "--axis"),
    ("acmpc_solvers.bench_tick", ["--solvers", "bogus"], "--solvers"),
    ("acmpc_solvers.bench_tick", ["--profile", "-1"], "--profile"),
    ("acmpc_solvers.bench_wbc", ["--calls", "0"], "--calls"),
    ("acmpc_solvers.bench_wbc", ["--passes", "x"], "--passes"),
    ("acmpc_solvers.nlp_reference", ["--stride", "0"], "--stride"),
    ("acmpc_solvers.nlp_reference", ["--eps", "-1"], "--eps"),
    ("acmpc_solvers.wrench_timing", ["--stride", "0"], "--stride"),
    ("acmpc_sims.placo_baseline", ["configs/pybullet/walk.toml", "--set", "payload.mass=-1"], "payload.mass"),
]


@pytest.mark.parametrize("module,flags,needle", CASES)
def test_a_bad_flag_exits_2_naming_it(module: str, flags: list[str], needle: str, capsys) -> None:
    if module in ("acmpc_sims.push_bound", "acmpc_sims.wbc_replay", "acmpc_sims.push_limits", "acmpc_sims.payload_sweep",
                  "acmpc_sims.placo_baseline"):
        pytest.importorskip("pybullet")
    if module == "acmpc_sims.placo_baseline":
        pytest.importorskip("placo")
    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as info:
        main(flags)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err


def test_the_flag_parsers() -> None:
    assert cli_numbers(lo=0.0)("0, 5,10") == (0.0, 5.0, 10.0)
    assert cli_numbers(integer=True)("5,10") == (5, 10)
    assert cli_names(("a", "b"))("b,a") == ("b", "a")
    assert cli_number(lo=1, integer=True)("3") == 3
    for parse, text in [(cli_numbers(), ""), (cli_numbers(), "1,nan"), (cli_numbers(lo=0.0), "-1"), (cli_numbers(integer=True), "1.5"),
                        (cli_names(("a",)), "c"), (cli_names(("a",)), ""), (cli_number(lo=0.0, strict=True), "0"),
                        (cli_number(), "inf"), (cli_number(integer=True), "x")]:
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)


def test_a_stopped_soak_writes_what_ran(tmp_path, monkeypatch) -> None:
    """Ctrl-C or SIGTERM (a KeyboardInterrupt) in the middle of the soak: soak.json has the run so far."""
    import json

    import acmpc.model
    from acmpc.exceptions import Terminated

    soak = importlib.import_module("acmpc_sims.soak")
    step, calls = acmpc.model.rk4_step, [0]

    def stop_after_2000(*args, **kwargs):
        calls[0] += 1
        if calls[0] > 2000:  # 2 s of the 1 kHz plant
            raise Terminated
        return step(*args, **kwargs)

    monkeypatch.setattr(acmpc.model, "rk4_step", stop_after_2000)
    assert soak.main(["--minutes", "0.5", "--out", str(tmp_path)]) == 143
    result = json.loads((tmp_path / "soak.json").read_text())
    assert result["partial"] is True and not result["fell"]
    assert 1.9 < result["simulated_s"] < 2.1 and result["mpc_ticks"] > 90
