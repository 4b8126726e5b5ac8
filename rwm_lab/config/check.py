"""Field ranges, declared once as dataclass field metadata and read by every reader: the one
checker (`check_fields`, called by each section's `check()` and each trainer config's
`__post_init__`), the command line's option types (`config.options`) and the panel's number
inputs (`field_range`).

    lr: float = ranged(3e-4, 1e-6, 10.0)
    \"\"\"RWM: learning rate.\"\"\"

`ranged(default, low, high)` accepts low <= value <= high; `above=True` makes the low end
strict (`ranged(60.0, 0.0, 1e5, above=True)`: a number > 0 and <= 1e5); either end may be None;
`multiple_of=8` adds a divisibility constraint (a latent of SimNorm groups of 8). A tuple field
(`ranged((64, 64), 1, 4096)`) has the range checked on each of its items. Every number must be
finite, and is checked for what it becomes in this process: a float below the smallest normal
number (2.2e-308) is flushed to 0 by the lab's process settings, so it is checked as 0.
"""

from __future__ import annotations

import dataclasses
import math

SEED_MAX = 2**32 - 1
"""Seeds are 0..2^32-1 (NumPy's and torch's seeding accept that range everywhere)."""
MAX_STEPS = 10**9
"""The most agent steps any run, study or trainer takes."""
SEED = {"range": (0, SEED_MAX)}
"""The metadata of a seed field."""
STEPS = {"range": (1, MAX_STEPS)}
"""The metadata of a field counting agent steps (at least one)."""


class SceneError(ValueError):
    """A scene could not be found or did not validate."""


def ranged(
    default,
    low: float | None = None,
    high: float | None = None,
    *,
    above: bool = False,
    multiple_of: int | None = None,
    **extra,
):
    """A dataclass field with its accepted range in its metadata (`extra`: more metadata, e.g.
    `flag`)."""
    meta = {"range": (low, high), "above": above, **extra}
    if multiple_of:
        meta["multiple_of"] = multiple_of
    if isinstance(default, tuple | list):
        return dataclasses.field(default_factory=lambda: tuple(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def field_range(cls: type, name: str) -> tuple[float, float]:
    """(low, high) of field `name` of dataclass `cls` (-inf / inf for an open end): what a
    panel's number input or a command's check accepts."""
    f = next((f for f in dataclasses.fields(cls) if f.name == name), None)
    if f is None or "range" not in f.metadata:
        raise KeyError(f"{cls.__name__}.{name} declares no range")
    low, high = f.metadata["range"]
    return (-math.inf if low is None else low, math.inf if high is None else high)


def _g(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def accepted(meta: dict, kind: str = "a number") -> str:
    """The range of a field's metadata in words ("a number in [0, 1]", "an integer > 0",
    "a multiple of 8 in [8, 4096]")."""
    low, high = meta.get("range", (None, None))
    if meta.get("multiple_of"):
        kind = f"a multiple of {meta['multiple_of']}"
    if meta.get("above"):
        upper = "" if high is None else f" and <= {_g(high)}"
        return f"{kind} > {_g(low)}{upper}"
    if low is not None and high is not None:
        return f"{kind} in [{_g(low)}, {_g(high)}]"
    if low is None and high is None:
        return f"a finite {kind.removeprefix('a ').removeprefix('an ')}"
    return f"{kind} >= {_g(low)}" if low is not None else f"{kind} <= {_g(high)}"


def effective(value):
    """`value` as this process computes with it: a subnormal float is flushed to 0
    (`configure_process` sets torch's flush-denormal; NumPy's results then round the same way
    in the lab's divisions)."""
    # read from the bits: with denormals flushed, comparing a subnormal with 0 says equal
    if (
        isinstance(value, float)
        and abs(value).hex().startswith("0x0.")
        and value.hex()
        not in (
            "0x0.0p+0",
            "-0x0.0p+0",
        )
    ):
        return 0.0
    return value


def in_range(value, meta: dict) -> bool:
    low, high = meta.get("range", (None, None))
    value = effective(value)
    if low is not None and (value <= low if meta.get("above") else value < low):
        return False
    if high is not None and value > high:
        return False
    step = meta.get("multiple_of")
    return not step or value % step == 0


def value_problem(value, meta: dict, integer: bool | None = None) -> str | None:
    """Why `value` is refused by field metadata `meta` ("accepted: ..."), or None. `integer`:
    the field is an int (None: judged from the value)."""
    integer = isinstance(value, int) if integer is None else integer
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, int | float):
        return f"accepted: {accepted(meta, kind)}"
    if integer and not isinstance(value, int):
        return f"accepted: {accepted(meta, kind)}"
    if isinstance(value, float) and not math.isfinite(value):
        return f"accepted: a finite number ({accepted(meta, kind)})"
    if not in_range(value, meta):
        flushed = " (below the smallest normal number 2.2e-308, it is flushed to 0)"
        note = flushed if effective(value) is not value else ""
        return f"accepted: {accepted(meta, kind)}{note}"
    return None


def check_value(name: str, value, meta: dict, integer: bool | None = None) -> None:
    """ValueError naming `name`, `value` and what is accepted unless `value` (each item of a
    tuple) meets `meta`."""
    items = value if isinstance(value, tuple | list) else (value,)
    for item in items:
        why = value_problem(item, meta, integer)
        if why:
            shown = list(value) if isinstance(value, tuple | list) else value
            each = "each item: " if isinstance(value, tuple | list) else ""
            raise ValueError(f"{name}={shown!r}: {each}{why}")


def _is_int_field(f: dataclasses.Field) -> bool | None:
    """True for an int field (or a tuple of ints), False for a float one, None otherwise."""
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
    kind = kind.split("|")[0].strip().replace(" ", "")
    if kind in ("int", "tuple[int,...]"):
        return True
    if kind.startswith("tuple[float") or kind == "float":
        return False
    return None


def check_fields(obj) -> None:
    """Every field of dataclass `obj` with a declared range, in the order of the fields; every
    float field is finite."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if "range" in f.metadata:
            check_value(f.name, value, f.metadata, _is_int_field(f))
        elif isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{f.name}={value!r}: accepted: a finite number")


def check_seed(seed) -> int:
    """`seed` if it is an integer in 0..2^32-1, else a SceneError saying so."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise SceneError(f"seed={seed!r}: accepted: an integer in [0, {SEED_MAX}] (0..2^32-1)")
    return seed
