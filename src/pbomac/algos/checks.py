"""Validators of the algorithms' configs: each raises a one-line :class:`ConfigError` naming the field."""

from __future__ import annotations

import math
import numbers

from pbomac.errors import ConfigError

MAX_SEED = 2**31 - 1  # seeds are 31-bit: every stream's key and NumPy generator takes one


def is_int(value) -> bool:
    """Whether ``value`` is an integer (not a bool)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_int(name: str, value, low: int, why: str, high: int | None = None) -> None:
    """Raise :class:`ConfigError` unless ``value`` is an int ``>= low`` (and ``<= high`` if given;
    ``why``: what it is)."""
    if not is_int(value):
        raise ConfigError(f"{name} must be an integer ({why}), got {value!r}")
    if value < low:
        raise ConfigError(f"{name} must be >= {low} ({why}), got {value!r}")
    if high is not None and value > high:
        raise ConfigError(f"{name} must be <= {high} ({why}), got {value!r}")


def check_number(
    name: str,
    value,
    low: float | None = None,
    high: float | None = None,
    why: str = "",
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Raise :class:`ConfigError` unless ``value`` is a finite number in the range from ``low``
    to ``high`` (either may be ``None``; ``*_open``: the end itself is excluded)."""
    ok = not isinstance(value, bool) and isinstance(value, numbers.Real) and math.isfinite(value)
    ok = ok and (low is None or (value > low if low_open else value >= low))
    ok = ok and (high is None or (value < high if high_open else value <= high))
    if not ok:
        if low is not None and high is not None:
            span = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        elif low is not None:
            span = f"{'>' if low_open else '>='} {low:g}"
        elif high is not None:
            span = f"{'<' if high_open else '<='} {high:g}"
        else:
            span = ""
        words = " ".join(w for w in ("must be a finite number", span, f"({why})" if why else "") if w)
        raise ConfigError(f"{name} {words}, got {value!r}")


def check_widths(name: str, widths) -> None:
    """Raise :class:`ConfigError` unless ``widths`` is a non-empty list of positive ints."""
    if not isinstance(widths, (tuple, list)) or not widths or not all(is_int(w) and w >= 1 for w in widths):
        raise ConfigError(f"{name} must be a non-empty list of positive widths, got {widths}")
