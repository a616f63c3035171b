"""Validated numeric fields of the config objects: every error names the field and what it allows."""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np

from .exceptions import ConfigError


def is_number(v: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def vector(value, n: int, name: str, lo: float | None = None, allow_lo: bool = True) -> np.ndarray:
    """``value`` as an (n,) float array: a number (broadcast) or a list of n finite numbers.

    ``lo``: every entry must be >= lo (``allow_lo``) or > lo (not ``allow_lo``).
    Raises `ConfigError` naming ``name``.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(name, f"expected a number or a list of {n} finite numbers, got {value!r}") from None
    if arr.shape == ():
        arr = np.full(n, float(arr))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ConfigError(name, f"expected a number or a list of {n} finite numbers, got {value!r}")
    if lo is not None and (np.any(arr < lo) or (not allow_lo and np.any(arr == lo))):
        raise ConfigError(name, f"must be {'>=' if allow_lo else '>'} {lo:g}, got {arr.tolist()}")
    return arr


# command-line flags (argparse ``type=`` functions: a bad value exits 2 with the flag named)


def cli_numbers(lo: float | None = None, integer: bool = False):
    """A comma-separated list of finite numbers (integers if ``integer``), each >= ``lo`` if given."""

    def parse(text: str) -> tuple:
        kind = "integers" if integer else "numbers"
        try:
            values = tuple((int if integer else float)(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {kind}, got {text!r}") from None
        if not values or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected comma-separated finite {kind}, got {text!r}")
        if lo is not None and min(values) < lo:
            raise argparse.ArgumentTypeError(f"every value must be >= {lo:g}, got {text!r}")
        return values

    return parse


def cli_names(allowed: "tuple[str, ...] | list[str]"):
    """A comma-separated list of names, each one of ``allowed``."""

    def parse(text: str) -> tuple[str, ...]:
        names = tuple(x.strip() for x in text.split(",") if x.strip())
        bad = [n for n in names if n not in allowed]
        if not names or bad:
            raise argparse.ArgumentTypeError(f"unknown {', '.join(map(repr, bad)) or 'empty list'}; allowed: {', '.join(allowed)}")
        return names

    return parse


def cli_number(lo: float | None = None, strict: bool = False, integer: bool = False):
    """One finite number (an integer if ``integer``), >= ``lo`` (> ``lo`` if ``strict``) if given."""

    def parse(text: str):
        try:
            v = (int if integer else float)(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if integer else 'a number'}, got {text!r}") from None
        if not math.isfinite(v) or (lo is not None and (v < lo or (strict and v == lo))):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {lo:g}, got {text!r}" if lo is not None
                                             else f"must be finite, got {text!r}")
        return v

    return parse
