"""Theorem 1's law a_c = -eta (dF/da)^T e and its variants (integral, proportional,
Gauss-Newton, per-actuator gain)."""

from __future__ import annotations

import numpy as np
import torch

from rwm_lab.core.controllers.base import Transition, gauss_newton

MODES = ("integral", "proportional", "gauss-newton", "gain")
"""The Jacobian controller's laws (see `JacobianController`)."""
GAIN_FLOOR = 0.1
"""`gain` mode: |a0| below this explains little of a step (normalised least squares)."""
GAIN_LIMIT = 9.0
"""`gain` mode: |k| at most this (a gain of 0.1 needs k = 9)."""


class JacobianController:
    """Theorem 1's law a_c = -eta (dF/da)^T e, with eta = eta_frac / ||dF/da||_2^2.

    The theorem needs eta < 1/L^2 (L bounds ||dF/da||); the bound is taken at each step from
    the current Jacobian. `integral` accumulates the law over steps, `a_c <- (1 - leak) a_c -
    eta J^T e` (a discrete gradient flow on ||e||^2 that cancels a persistent perturbation);
    `proportional` applies it to the last error only (partial compensation, no memory);
    `gauss-newton` accumulates `-eta (J^T J + damping ||J||^2 I)^-1 J^T e` instead, which moves
    every action direction at the same rate (the plain law corrects a direction in proportion to
    its squared singular value, so weak actuators adapt slowly); `gain` takes the same
    Gauss-Newton step in action space but keeps it as one gain per actuator, `a_c = k * a0`,
    moving `k_i` by the normalised least-squares share of the step that `a0_i` explains
    (`eta dA_i a0_i / (a0_i^2 + gain_floor^2)`): a weakened actuator's `1 / g - 1` is learned
    once and applies to every action the base policy takes, large or small.
    """

    name = "jacobian"
    needs_grad = False
    needs_jacobian = True

    def __init__(
        self,
        action_dim: int,
        eta: float = 0.5,
        mode: str = "integral",
        leak: float = 0.01,
        damping: float = 0.1,
    ):
        if mode not in MODES:
            raise ValueError(f"mode={mode!r}; accepted: {', '.join(map(repr, MODES))}")
        self.eta_frac, self.mode, self.leak, self.damping = eta, mode, leak, damping
        self.acts_on_a0 = mode == "gain"
        """`act` is given a0 (BoundedController passes it)."""
        self.ac = torch.zeros(action_dim)
        self.k = torch.zeros(action_dim)
        """`gain` mode: a_c = k * a0."""
        self._a0: torch.Tensor | None = None

    def act(self, z: torch.Tensor, a0: torch.Tensor | None = None) -> torch.Tensor:
        """`a0`: the base action as executed (`BoundedController` clips it to the bound)."""
        if self.mode == "gain":
            self._a0 = a0 if a0 is not None else torch.zeros_like(self.k)
            return self.k * self._a0
        return self.ac

    def _update_gain(self, tr: Transition) -> None:
        """One Gauss-Newton step in action space, kept as per-actuator gains (anti-windup: a
        gain does not grow where its correction is already at the usable range's end)."""
        J = tr.jacobian.numpy()
        step = -self.eta_frac * gauss_newton(J, J.T @ tr.error.numpy(), self.damping)
        a0 = (self._a0 if self._a0 is not None else tr.a0).numpy()  # what the gain multiplied
        dk = step * a0 / (a0 * a0 + GAIN_FLOOR**2)
        k = self.k.numpy()
        if tr.low is not None:
            ac = k * a0
            outward = ((ac >= tr.high) & (dk * a0 > 0)) | ((ac <= tr.low) & (dk * a0 < 0))
            dk = np.where(outward, 0.0, dk)
        k = (1.0 - self.leak) * k + dk
        self.k = torch.from_numpy(np.clip(k, -GAIN_LIMIT, GAIN_LIMIT).astype(np.float32))

    def update(self, tr: Transition) -> None:
        if self.mode == "gain":
            self._update_gain(tr)
            return
        J = tr.jacobian
        if self.mode == "gauss-newton":
            Jn, gte = J.numpy(), (J.T @ tr.error).numpy()
            step = torch.from_numpy(-self.eta_frac * gauss_newton(Jn, gte, self.damping))
        else:
            norm2 = float(torch.linalg.matrix_norm(J, ord=2)) ** 2
            step = -(self.eta_frac / max(norm2, 1e-12)) * (J.T @ tr.error)
        if tr.low is not None:  # anti-windup: the state is the usable a_c, and it does not
            # integrate outwards where that is at the range's end (the action saturates)
            low, high = torch.from_numpy(tr.low), torch.from_numpy(tr.high)
            ac = torch.minimum(torch.maximum(self.ac, low), high)
            outward = ((ac >= high) & (step > 0)) | ((ac <= low) & (step < 0))
            step = torch.where(outward, torch.zeros_like(step), step)
        else:
            ac = self.ac
        if self.mode in ("integral", "gauss-newton"):
            self.ac = (1.0 - self.leak) * ac + step
        else:
            self.ac = step
        if tr.low is not None:  # the state never leaves the usable range (a tiny dF/da makes
            self.ac = torch.minimum(torch.maximum(self.ac, low), high)  # eta / |J|^2 huge)
        if tr.boundary and self.mode == "proportional":
            self.ac = torch.zeros_like(self.ac)

    def reset(self) -> None:
        self.ac = torch.zeros_like(self.ac)
        self.k = torch.zeros_like(self.k)

    def state(self) -> torch.Tensor:
        return torch.cat([self.ac, self.k])

    def load_state(self, state: torch.Tensor) -> None:
        n = len(self.ac)
        self.ac, self.k = state[:n].clone(), state[n:].clone()
