"""Field checks for the frozen config dataclasses, and a TOML reader whose errors name the file.

A leaf module: it imports nothing of boxplan's, so every stage (kinematics and perception included)
may use it. Each check raises ValueError naming `Owner.field`, what was expected and what it got;
TOML files give numbers and strings as they are written, so `"1e-3"` stays text and is refused.
"""

from __future__ import annotations

import math
import numbers
from pathlib import Path
from typing import Any

import tomllib


def _name(obj: Any, name: str) -> str:
    return f"{type(obj).__name__}.{name}"


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)  # frozen dataclasses: normalise in __post_init__


def int_field(obj: Any, name: str, low: int | None = None, error: type[Exception] = ValueError) -> int:
    """`obj.name` must be an integer (not a bool, not 8.0) of at least `low`."""
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or (low is not None and value < low):
        bound = f" >= {low}" if low is not None else ""
        raise error(f"{_name(obj, name)} must be an integer{bound}, got {value!r}")
    _set(obj, name, int(value))
    return int(value)


def float_field(
    obj: Any,
    name: str,
    low: float | None = None,
    high: float | None = None,
    *,
    above: float | None = None,
    below: float | None = None,
    error: type[Exception] = ValueError,
) -> float:
    """`obj.name` must be a finite real number (int or float, not a bool or text) within the bounds:
    `low` <= value <= `high`, `above` < value < `below`. Stored back as a float."""
    value = getattr(obj, name)
    ok = not isinstance(value, bool) and isinstance(value, numbers.Real) and math.isfinite(value)
    if ok:
        ok = (low is None or value >= low) and (high is None or value <= high)
        ok = ok and (above is None or value > above) and (below is None or value < below)
    if not ok:
        raise error(f"{_name(obj, name)} must be a finite number{_bounds(low, high, above, below)}, got {value!r}")
    _set(obj, name, float(value))
    return float(value)


def _bounds(low: float | None, high: float | None, above: float | None, below: float | None) -> str:
    parts = [f">= {low:g}" if low is not None else None, f"> {above:g}" if above is not None else None,
             f"<= {high:g}" if high is not None else None, f"< {below:g}" if below is not None else None]
    text = " and ".join(p for p in parts if p)
    return f" {text}" if text else ""


def choice_field(obj: Any, name: str, choices: tuple, error: type[Exception] = ValueError) -> Any:
    """`obj.name` must be one of `choices` (compared by type and value: True is not 1)."""
    value = getattr(obj, name)
    if not any(type(value) is type(c) and value == c for c in choices):
        raise error(f"{_name(obj, name)} must be one of {choices}, got {value!r}")
    return value


def bool_field(obj: Any, name: str, error: type[Exception] = ValueError) -> bool:
    value = getattr(obj, name)
    if not isinstance(value, bool):
        raise error(f"{_name(obj, name)} must be true or false, got {value!r}")
    return value


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; a missing file, unreadable text or a syntax error names the file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{path}: no such config file") from e
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from e
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: not UTF-8 text ({e.reason} at byte {e.start})") from e
