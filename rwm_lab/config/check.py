"""Field ranges, declared once as dataclass field metadata and read by every reader: the one
checker (`check_fields`, called by each section's `check()`), the command line's option help
and the panel's number inputs (`field_range`).

    lr: float = ranged(3e-4, 1e-6, 10.0)
    \"\"\"RWM: learning rate.\"\"\"

`ranged(default, low, high)` accepts low <= value <= high; `above=True` makes the low end
strict (`ranged(60.0, 0.0, 1e5, above=True)`: a number > 0 and <= 1e5); either end may be None.
"""

from __future__ import annotations

import dataclasses
import math

from rwm_lab.config.options import SEED_MAX


class SceneError(ValueError):
    """A scene could not be found or did not validate."""


MAX_STEPS = 10**9


def ranged(default, low: float | None = None, high: float | None = None, *, above: bool = False):
    """A dataclass field with its accepted range in its metadata."""
    return dataclasses.field(default=default, metadata={"range": (low, high), "above": above})


def field_range(cls: type, name: str) -> tuple[float, float]:
    """(low, high) of field `name` of dataclass `cls` (-inf / inf for an open end): what a
    panel's number input or a command's check accepts."""
    f = next((f for f in dataclasses.fields(cls) if f.name == name), None)
    if f is None or "range" not in f.metadata:
        raise KeyError(f"{cls.__name__}.{name} declares no range")
    low, high = f.metadata["range"]
    return (-math.inf if low is None else low, math.inf if high is None else high)


def accepted(meta: dict) -> str:
    """The range of a field's metadata in words ("a number in [0, 1]", "a number > 0")."""
    low, high = meta["range"]
    if meta.get("above"):
        upper = "" if high is None else f" and <= {high:g}"
        return f"a number > {low:g}{upper}"
    if low is not None and high is not None:
        return f"a number in [{low:g}, {high:g}]"
    return f"a number >= {low}" if low is not None else f"a number <= {high}"


def in_range(value, meta: dict) -> bool:
    low, high = meta["range"]
    if low is not None and (value <= low if meta.get("above") else value < low):
        return False
    return high is None or value <= high


def check_value(name: str, value, meta: dict) -> None:
    """ValueError naming `name`, `value` and the accepted range unless `value` is in it."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{name}={value!r}: accepted: a finite number")
    if not in_range(value, meta):
        raise ValueError(f"{name}={value!r}: accepted: {accepted(meta)}")


def check_fields(obj) -> None:
    """Every field of dataclass `obj` with a declared range, in the order of the fields."""
    for f in dataclasses.fields(obj):
        if "range" in f.metadata:
            check_value(f.name, getattr(obj, f.name), f.metadata)


def check_seed(seed) -> int:
    """`seed` if it is an integer in 0..2^32-1, else a SceneError saying so."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise SceneError(f"seed={seed!r}: accepted: an integer in [0, {SEED_MAX}] (0..2^32-1)")
    return seed
