"""Indirect adaptation: identify the actuator gains by least squares, then cancel them."""

from __future__ import annotations

import numpy as np
import torch

from rwm_lab.core.controllers.base import Transition


class IdentifyController:
    """Indirect adaptation: the world model identifies the weakness, the correction cancels it.

    Under per-actuator gains G the body receives `G a` for the executed action `a = clip(a0) +
    a_c`, so to first order `z' - F(z, a0) = J (G a - clip(a0))` with `J = dF/da`. Each step adds
    that equation, `(J diag(a)) G = e + J clip(a0)`, to a least squares over the steps so far,
    forgetting older ones by `forgetting` per step and pulled towards G = 1 by `ridge`; the
    identified gains (at least `gain_floor`) give `a_c = clip(a0) (1 / G - 1)`, which the usable
    range then caps. Nothing integrates the error, so nothing winds up; the identified gains are
    the adapted state and carry across episodes."""

    name = "identify"
    needs_grad = False
    needs_jacobian = True
    acts_on_a0 = True

    def __init__(
        self,
        action_dim: int,
        bound: float,
        forgetting: float = 0.98,
        ridge: float = 0.01,
        gain_floor: float = 0.15,
    ):
        self.n, self.bound = action_dim, float(bound)
        self.forgetting, self.ridge, self.gain_floor = forgetting, ridge, gain_floor
        self.reset()

    @property
    def gains(self) -> np.ndarray:
        """The identified gains, (A,)."""
        return self._g.copy()

    def act(self, z: torch.Tensor, a0: torch.Tensor | None = None) -> torch.Tensor:
        a0c = np.zeros(self.n) if a0 is None else a0.numpy().astype(np.float64)
        executed = np.clip(a0c / self._g, -self.bound, self.bound)  # within the usable range
        self._acted = (a0c, executed)
        return torch.from_numpy((executed - a0c).astype(np.float32))

    def update(self, tr: Transition) -> None:
        if self._acted is None:
            return
        a0c, a = self._acted
        self._acted = None
        J = tr.jacobian.numpy().astype(np.float64)
        M = J * a[None, :]
        y = tr.error.numpy().astype(np.float64) + J @ a0c
        f = self.forgetting
        self._A = f * self._A + M.T @ M
        self._b = f * self._b + M.T @ y
        d = self.ridge * float(np.trace(self._A)) / self.n + 1e-12
        g = np.linalg.solve(self._A + d * np.eye(self.n), self._b + d)
        if np.all(np.isfinite(g)):
            self._g = np.clip(g, self.gain_floor, 1.0 / self.gain_floor)

    def reset(self) -> None:
        self._A = np.zeros((self.n, self.n))
        self._b = np.zeros(self.n)
        self._g = np.ones(self.n)
        self._acted: tuple[np.ndarray, np.ndarray] | None = None

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._A.copy(), self._b.copy(), self._g.copy()

    def load_state(self, state) -> None:
        A, b, g = state
        self._A, self._b, self._g = A.copy(), b.copy(), g.copy()
        self._acted = None
