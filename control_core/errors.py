"""Validation helpers: every bad parameter becomes a ValueError that names the field and its range."""

from __future__ import annotations

import math
from collections.abc import Iterable


def check_range(name: str, value: float, lo: float, hi: float, unit: str = "") -> float:
    """Return ``value`` as float if finite and within ``[lo, hi]``; otherwise raise ``ValueError``.

    >>> check_range("mass_kg", 0.5, 0.0, 10.0)
    0.5
    >>> check_range("mass_kg", -1, 0.0, 10.0)
    Traceback (most recent call last):
    ...
    ValueError: mass_kg=-1 is outside the allowed range [0, 10]
    """
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name}={value!r} is not a number (allowed range [{lo:g}, {hi:g}]{_u(unit)})"
        ) from None
    if not math.isfinite(v) or v < lo or v > hi:
        raise ValueError(f"{name}={value!r} is outside the allowed range [{lo:g}, {hi:g}]{_u(unit)}")
    return v


def check_int(name: str, value: int, lo: int, hi: int) -> int:
    """Like :func:`check_range` for whole numbers (booleans and floats with a fraction are refused)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
        raise ValueError(f"{name}={value!r} must be a whole number in [{lo}, {hi}]")
    iv = int(value)
    if iv < lo or iv > hi:
        raise ValueError(f"{name}={value!r} is outside the allowed range [{lo}, {hi}]")
    return iv


def check_all(name: str, values: Iterable[float], lo: float, hi: float, unit: str = "") -> tuple[float, ...]:
    """Validate every element of a sequence; the message names the element index."""
    return tuple(check_range(f"{name}[{i}]", v, lo, hi, unit) for i, v in enumerate(values))


def _u(unit: str) -> str:
    return f" {unit}" if unit else ""
