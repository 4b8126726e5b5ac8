"""What every component of the panel shares: the page, the loop, and a few small rules.

`Page` holds the viser server and the loop thread (`LabRunner`); a component changes what the
page shows through `show` (which tells the frame that something changed: viser sends nothing
for a frame that changes nothing), says things through `note` and sends session commands
through `submit`, which refuses bad ones with a message instead of raising in a callback.
`Columns` is the rolling window every plot reads: named columns, never column numbers.
"""

from __future__ import annotations

import math
import threading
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
        self.settle = Settle()
        """Number fields' handlers, run once the typing stops (see `SETTLE_S`)."""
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


STATUS_MIN_EM = 9.0
"""The status line's box keeps at least this height (five lines of the panel's text), so that
the controls below it stay where they are while its numbers change every frame."""


def steady_box(markdown: str, min_em: float) -> str:
    """`markdown` in a box of at least `min_em` height: text whose line count changes from
    frame to frame (a number's width wraps a line) no longer moves what lies below it."""
    return f'<div style="min-height: {min_em:g}em">\n\n{markdown}\n\n</div>'


def user(fn: Callable) -> Callable:
    """A widget callback run only for a user's change: programmatic assignments (client None)
    only mirror state."""

    def cb(event) -> None:
        if event.client is not None:
            fn(event)

    return cb


SETTLE_S = 1.5
"""A number field sends every keystroke ("0", "0.", "0.0", "0.0003"): its value is checked and
used once it has been quiet this long, so a half-typed number is neither refused nor used."""


class Settle:
    """Run a field's handler once the field has been quiet for `delay` seconds (each new
    value restarts the wait; the handler sees the last one). Thread-safe."""

    def __init__(self, delay: float = SETTLE_S):
        self.delay = delay
        self._timers: dict[str, threading.Timer] = {}
        self._lock = threading.Lock()

    def __call__(self, key: str, fn: Callable[[], None]) -> None:
        with self._lock:
            old = self._timers.pop(key, None)
            if old is not None:
                old.cancel()
            timer = threading.Timer(self.delay, fn)
            timer.daemon = True
            self._timers[key] = timer
            timer.start()

    def cancel(self) -> None:
        with self._lock:
            for timer in self._timers.values():
                timer.cancel()
            self._timers.clear()


class CheckedNumber:
    """A number field whose value the loop uses only once it is checked.

    The browser's field clamps a value typed outside [low, high] when it loses focus (its
    min / max), and the panel never writes into a field while someone may be typing. A value
    typed outside the range is said in the messages with what it became; once the field has
    been quiet for `SETTLE_S`, `apply` gets the value clamped into the range (a half-typed
    number is neither refused nor used)."""

    def __init__(self, page: Page, handle, low: float, high: float, what: str, apply):
        self.page, self.handle, self.what, self.apply = page, handle, what, apply
        self._outside: float | None = None
        """A value typed outside the range, not said yet."""
        self.set_range(low, high)
        handle.on_update(user(lambda _: self._typed()))

    def set_range(self, low: float, high: float) -> None:
        self.low, self.high = float(low), float(high)
        if self.handle.min != self.low:
            self.handle.min = self.low
        if self.handle.max != self.high:
            self.handle.max = self.high

    def _typed(self) -> None:
        v = self.handle.value
        inside = isinstance(v, int | float) and self.low <= v <= self.high
        if not inside:
            self._outside = v
        elif self._outside is not None:
            if v in (self.low, self.high):  # the browser clamped it as the field lost focus
                self._say(self._outside, v)
            self._outside = None
        self.page.settle(self.what, self._settled)

    def _say(self, typed, used: float) -> None:
        self.page.note(
            f"{self.what}={typed!r} is outside [{self.low:g}, {self.high:g}]; clamped to {used:g}",
            warning=True,
        )

    def _settled(self) -> None:
        value, _ = clamp(self.handle.value, self.low, self.high, self.what)
        if self._outside is not None:  # quiet, still outside (the field not left yet)
            self._say(self._outside, value)
            self._outside = None
        self.apply(value)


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
