"""Validated numeric fields of the config objects: every error names the field and what it allows."""

from __future__ import annotations

import numpy as np

from .exceptions import ConfigError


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
