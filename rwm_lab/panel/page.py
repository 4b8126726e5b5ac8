"""What every component of the panel shares: the page, the loop, and a few small rules.

`Page` holds the viser server and the loop thread (`LabRunner`); a component changes what the
page shows through `show` (which tells the frame that something changed: viser sends nothing
for a frame that changes nothing), says things through `note` and sends session commands
through `submit`, which refuses bad ones with a message instead of raising in a callback.
`Columns` is the rolling window every plot reads: named columns, never column numbers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import viser

from rwm_lab.panel.runner import LabRunner


class Page:
    """The server and loop that the panel's components share."""

    def __init__(self, server: viser.ViserServer, runner: LabRunner, window: int):
        self.server = server
        self.runner = runner
        self.window = window
        """Rows of the live plots' rolling windows."""
        self.changed = False
        """Whether the frame being drawn changed what the page shows."""

    @property
    def gui(self):
        return self.server.gui

    def show(self, handle, text: str) -> None:
        """Set a markdown's text (nothing is sent when it is unchanged)."""
        if handle.content != text:
            handle.content = text
            self.changed = True

    def note(self, text: str, warning: bool = False) -> None:
        self.runner.note(text, warning=warning)

    def submit(self, command: str, /, **kwargs) -> bool:
        """Send a session command; a refused one is said in the messages (False)."""
        try:
            self.runner.submit(command, **kwargs)
            return True
        except ValueError as exc:
            self.note(f"refused: {exc}", warning=True)
            return False


def user(fn: Callable) -> Callable:
    """A widget callback run only for a user's change: programmatic assignments (client None)
    only mirror state."""

    def cb(event) -> None:
        if event.client is not None:
            fn(event)

    return cb


def clamp(value, low: float, high: float, what: str) -> tuple[float, str | None]:
    """(value clamped to [low, high], a message if it had to be changed or was refused)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return (
            low,
            f"{what}={value!r} is not a number; set to {low:g} (accepted: [{low:g}, {high:g}])",
        )
    if not math.isfinite(v):
        return (
            low,
            f"{what}={value!r} is not finite; set to {low:g} (accepted: [{low:g}, {high:g}])",
        )
    if v < low or v > high:
        c = min(max(v, low), high)
        return c, f"{what}={v:g} is out of range; clamped to {c:g} (accepted: [{low:g}, {high:g}])"
    return v, None


class Columns:
    """The last `n` rows of a table of named float columns (a plot's rolling window).

    `append(step=..., reward=...)` adds a row (every column named); `cols["reward"]` is that
    column, oldest first; `cols.table(*names)` several side by side; `len(cols)` the rows kept,
    `count` the rows ever appended."""

    def __init__(self, n: int, names: Sequence[str]):
        self.names = tuple(names)
        self._index = {name: i for i, name in enumerate(self.names)}
        if len(self._index) != len(self.names):
            raise ValueError(f"column names repeat: {self.names}")
        self._data = np.zeros((n, len(self.names)))
        self.count = 0

    def append(self, **values: float) -> None:
        if values.keys() != self._index.keys():
            raise KeyError(f"a row needs the columns {self.names}; got {tuple(values)}")
        row = self._data[self.count % len(self._data)]
        for name, v in values.items():
            row[self._index[name]] = v
        self.count += 1

    def _ordered(self) -> np.ndarray:
        """(len, width), oldest first."""
        n = len(self._data)
        if self.count <= n:
            return self._data[: self.count]
        i = self.count % n
        return np.concatenate([self._data[i:], self._data[:i]])

    def __getitem__(self, name: str) -> np.ndarray:
        return self._ordered()[:, self._index[name]]

    def table(self, *names: str) -> np.ndarray:
        """(len, len(names)): the named columns side by side (all of them without names)."""
        data = self._ordered()
        return data if not names else data[:, [self._index[k] for k in names]]

    def __len__(self) -> int:
        return min(self.count, len(self._data))

    def clear(self) -> None:
        self.count = 0
