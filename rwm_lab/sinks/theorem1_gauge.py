"""Theorem 1's gauge as a sink: per step, L, alpha, epsilon, P, the bound and the measured error.

It evaluates F's action Jacobian at each record's (z_t, a0) on its own copy of the session's F
(the NumPy mirror's forward mode, the constant Jacobian of a linear F, or central differences),
so the session's hot path is untouched and a run without the gauge pays nothing for it.
"""

from __future__ import annotations

import numpy as np
import torch

from rwm_lab.core.dynamics import fd_action_jacobian
from rwm_lab.core.theorem1 import KEYS, TheoryGauge
from rwm_lab.sim.session import Session, StepRecord


class TheorySink:
    """`run(session, steps, [TheorySink(session), recorder, ...])`: fills in each record's
    `theory` (so the sinks after it, the recorder and the panel, show it); `columns` keeps every
    step's values (for figures)."""

    def __init__(self, session: Session, quantile: float = 0.95, window: int = 5000):
        agent = session.agent
        self._fast = agent.fast_dynamics()  # a mirror of its own: its caches are not the session's
        self._const = agent.action_jacobian
        self._next = agent.next
        self.gauge = TheoryGauge(quantile, window)
        self.latest: dict[str, float] = {}
        self.columns: dict[str, list[float]] = {k: [] for k in ("step", *KEYS)}

    def jacobian(self, z: np.ndarray, a0: np.ndarray) -> np.ndarray:
        """(D, A) dF/da at (z, a0)."""
        if self._const is not None:
            return self._const.detach().numpy()
        zt, at = torch.from_numpy(z), torch.from_numpy(a0)
        if self._fast is not None:
            self._fast.predict(zt, at)
            return self._fast.action_jacobian().numpy()
        return fd_action_jacobian(self._next, zt, at).numpy()

    def __call__(self, r: StepRecord) -> None:
        if not np.isfinite(r.latent_error):
            return  # a diverged step: nothing to measure
        J = self.jacobian(r.z, r.a0)
        self.latest = self.gauge.update(J, r.z_next - r.zhat, r.action, r.effective_action)
        r.theory = self.latest
        self.columns["step"].append(r.step)
        for k in KEYS:
            self.columns[k].append(self.latest[k])
