"""Every configuration key is documented in the README's key table, and every documented key is accepted."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from acmpc.config import config_keys, load_scenario
from acmpc.exceptions import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def documented_keys() -> set[str]:
    """Keys named in the first column of the README's "Configuration keys" table.

    A cell lists keys separated by commas; a name without a dot takes the section of the key
    before it (``pybullet.terrain``, ``terrain_height_m``); ``section.*`` stands for the section.
    """
    text = (ROOT / "README.md").read_text()
    section = text.split("## Configuration keys", 1)[1].split("\n## ", 1)[0]
    keys: set[str] = set()
    for line in section.splitlines():
        if not line.startswith("| `"):
            continue
        prefix = ""
        for name in re.findall(r"`([^`]+)`", line.split("|")[1]):
            if "." in name:
                prefix = name.rsplit(".", 1)[0]
                keys.add(name)
            elif prefix:
                keys.add(f"{prefix}.{name}")
            else:
                keys.add(name)
    return keys


def test_every_key_is_documented_and_every_documented_key_exists() -> None:
    schema = set(config_keys())
    doc = documented_keys()
    wild = {k[:-2] for k in doc if k.endswith(".*")}
    covered = {k for k in schema if k in doc or k.rsplit(".", 1)[0] in wild}
    assert not schema - covered, f"accepted but not in the README key table: {sorted(schema - covered)}"
    named = {k for k in doc if not k.endswith(".*")}
    assert not named - schema, f"in the README key table but not accepted: {sorted(named - schema)}"
    for w in wild:
        assert any(k.startswith(w + ".") for k in schema), f"{w}.* names no section"


def test_internal_fields_are_not_keys() -> None:
    with pytest.raises(ConfigError, match="adaptation.enabled.*controller.adaptive"):
        load_scenario(ROOT / "configs" / "walk.toml", ["adaptation.enabled=false"])


def test_an_unknown_solver_names_its_key() -> None:
    from acmpc.setup import build_setup

    with pytest.raises(ConfigError, match=r"^solver\.name: .*available backends"):
        build_setup(load_scenario(ROOT / "configs" / "walk.toml", ["solver.name=nope"]))


def test_a_robot_of_your_own_from_the_config() -> None:
    """Every RobotSpec field is a robot.* key; a name that is not a preset needs the URDF and frames."""
    from acmpc.config import RobotConfig
    from acmpc.robot import robot_preset, robot_spec

    assert robot_spec(RobotConfig()) == robot_preset("talos")
    spec = robot_spec(RobotConfig(name="talos", joint_overrides={"leg_left_4_joint": 0.3}, sole_half_extents=(0.1, 0.06)))
    assert spec.joint_overrides == (("leg_left_4_joint", 0.3),) and spec.sole_half_extents == (0.1, 0.06)
    with pytest.raises(ConfigError, match=r"robot.name: 'mybot' is not a preset.*robot.urdf, robot.left_sole_frame"):
        robot_spec(RobotConfig(name="mybot"))
    with pytest.raises(ConfigError, match="robot.joint_overrides: expected a table"):
        load_scenario(ROOT / "configs" / "walk.toml", ["robot.joint_overrides=[1, 2]"])
    with pytest.raises(ConfigError, match="robot.sole_half_extents"):
        load_scenario(ROOT / "configs" / "walk.toml", ["robot.sole_half_extents=[0.1, 0.0]"])


@pytest.mark.slow
def test_the_non_preset_humanoid_walks_with_its_payload() -> None:
    """configs/romeo_walk_payload.toml: Romeo from example-robot-data, defined in the config alone, 10 steps
    with an unknown 4 kg (10 %) payload on the exact centroidal dynamics."""
    from acmpc.centroidal_sim import build_setup, run_centroidal

    setup = build_setup(load_scenario(ROOT / "configs" / "romeo_walk_payload.toml", ["output.plots=false"]))
    assert setup.robot.name == "romeo" and 40.0 < setup.robot.mass < 41.0
    s = run_centroidal(setup)
    assert not s["fell"] and s["qp_failures"] == 0
    assert s["theta_rel_err"] < 0.01 and s["com_height_err_final_m"] < 0.005 and s["friction_violation_max_N"] < 1e-6


# values of every kind a user can mistype: a word, negatives and zero, non-finite numbers, a list
# of the wrong length, a boolean, an empty string, a huge number, an empty list, a table
BAD_VALUES = ['"abc"', "-1", "0", "nan", "inf", "-inf", "[1,2,3,4,5]", "true", '""', "1e12", "[]", "{a=1}"]


@pytest.mark.parametrize("config", ["walk_payload.toml", "pybullet/walk_payload.toml"])
def test_every_key_takes_any_value_or_names_itself(config: str) -> None:
    """Every key, given any of BAD_VALUES: the scenario loads, or a ConfigError names that key; never
    another exception (a TypeError from deep inside, a walk plan too long to allocate)."""
    others = []
    for key in config_keys():
        for value in BAD_VALUES:
            try:
                load_scenario(ROOT / "configs" / config, [f"{key}={value}"])
            except ConfigError as exc:
                if exc.field.split(".")[0].split("[")[0] != key.split(".")[0]:  # another section's key
                    others.append(f"{key}={value}: names {exc.field!r}: {exc}")
            except Exception as exc:  # noqa: BLE001 - what this test looks for
                others.append(f"{key}={value}: {type(exc).__name__}: {exc}")
    assert not others, "\n".join(others)
