"""Every controller bounded by construction: the form in which the session uses them."""

from __future__ import annotations

import numpy as np
import torch

from rwm_lab.core.controllers.base import Controller, Transition, usable_range
from rwm_lab.core.controllers.none import NoController


class BoundedController:
    """Any controller, bounded by construction: the one form in which the session uses them.

    - `act(z, a0)` projects the inner controller's raw output onto `usable_range(a0, bound)`:
      every component of a_c stays within `2 bound`, and none leaves what the executed action
      `clip(a0, -bound, bound) + a_c` can use.
    - `update` hands the inner controller that range (`Transition.low/high`), which its own
      update uses against windup (`anti_windup`; the Jacobian law clips its state to it).
    - The divergence guard: a raw output that is non-finite or beyond `guard * bound` restores
      the last good state (one that ran `good_after` updates without an event since it was
      taken; the initial state at first), never zeros, and counts the event in `resets`.

    What an episode end does is the session's rule (see `rwm_lab.sim.session`): nothing here
    but the inner controller's transient state, through `Transition.boundary`.
    """

    def __init__(self, inner: Controller, bound: float, guard: float = 5.0, good_after: int = 200):
        self.inner, self.bound = inner, float(bound)
        self.limit = guard * self.bound
        self.good_after = good_after
        self.resets = 0
        """Divergence-guard events so far."""
        self.event: str | None = None
        """Why the guard acted in the last `act` or `restore`, else None."""
        self._good = self._candidate = inner.state()
        self._clean = 0
        self._low = self._high = None
        self._zero = inner.act(None) if isinstance(inner, NoController) else None
        """No Adaptation's a_c (a constant zero: nothing to bound, nothing to guard)."""
        self.storm: tuple[int, int] | None = None
        """(events, updates): that many guard events within that many updates pause the
        adaptation (None: never; the panel sets it, see `paused`)."""
        self.paused: str | None = None
        """Why adaptation is paused (a guard storm), else None: the controller then acts from
        its last good state and learns nothing until `reset` or `set_lr`."""
        self.paused_events = 0
        """Guard events since the adaptation was paused (counted, not said again)."""
        self._updates = 0
        self._event_updates: list[int] = []

    def __getattr__(self, name: str):  # the inner controller's own attributes (net, set_lr, ...)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def needs_grad(self) -> bool:
        return self.inner.needs_grad

    @property
    def needs_jacobian(self) -> bool:
        return self.inner.needs_jacobian

    def _healthy(self, raw: np.ndarray) -> bool:
        return bool(np.abs(raw).max(initial=0.0) <= self.limit)  # False for a NaN or inf

    def act(self, z: torch.Tensor, a0: torch.Tensor | None = None) -> torch.Tensor:
        self.event = None
        if self._zero is not None:  # No Adaptation: a_c = 0 lies in every usable range
            return self._zero
        args = (z,)
        if getattr(self.inner, "acts_on_a0", False):  # a correction proportional to a0
            args = (z, None if a0 is None else a0.clamp(-self.bound, self.bound))
        raw = self.inner.act(*args).numpy()
        if not self._healthy(raw):
            what = "non-finite" if not np.isfinite(raw).all() else "runaway"
            self.restore(f"{what} correction a_c (max |a_c| {np.abs(raw).max():.3g})")
            raw = self.inner.act(*args).numpy()
            if not self._healthy(raw):  # the saved state fails too: back to the initial one
                self.inner.reset()
                self._good = self._candidate = self.inner.state()
                raw = self.inner.act(*args).numpy()
        a0n = np.zeros_like(raw) if a0 is None else a0.numpy()
        self._low, self._high = usable_range(a0n, self.bound)
        ac = np.clip(raw, self._low, self._high).astype(raw.dtype, copy=False)
        return torch.from_numpy(ac)

    def update(self, tr: Transition) -> None:
        self._updates += 1
        if self.paused:
            return
        if self._low is not None:
            tr.low, tr.high = self._low, self._high
        self.inner.update(tr)
        self._clean += 1
        if self._clean >= self.good_after:  # the candidate ran clean: it is the last good one
            self._good, self._candidate, self._clean = self._candidate, self.inner.state(), 0

    def restore(self, reason: str) -> None:
        """The divergence guard: the last good state back, the event counted."""
        self.inner.load_state(self._good)
        self._candidate, self._clean = self._good, 0
        self.resets += 1
        self.event = reason
        if self.paused:
            self.paused_events += 1
        elif self.storm is not None:
            n, within = self.storm
            recent = [u for u in self._event_updates if u > self._updates - within]
            self._event_updates = recent + [self._updates]
            if len(self._event_updates) >= n:
                span = self._updates - self._event_updates[0] + 1
                self.paused = f"{n} divergence-guard events in {span} steps"

    def resume(self) -> None:
        """Adaptation on again after a guard storm (`reset` and `set_lr` call it)."""
        self.paused = None
        self.paused_events = 0
        self._event_updates = []

    def set_lr(self, lr: float) -> None:
        self.resume()
        self.inner.set_lr(lr)

    def reset(self) -> None:
        """Back to the initial state (a user's reset: not a guard event)."""
        self.resume()
        self.inner.reset()
        self._good = self._candidate = self.inner.state()
        self._clean = 0
