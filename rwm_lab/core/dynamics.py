"""Ways of evaluating the frozen F for one sample: zhat = F(z, a0), g = dL/da0, dF/da.

RWM needs `zhat` every step and, depending on the controller, `g = d||F(z, a0) - z'||^2 / da0`
(the plain gradient) or the action Jacobian `J = dF/da` (Theorem 1's law, Gauss-Newton). Which
way is cheapest depends on the agent, not on the step, so the session picks one adapter when it
is built (`dynamics_adapter`):

- `NumpyF`: the NumPy mirror of an MLP F (`rwm_lab.core.fastmlp`): one forward, one VJP or the
  exact forward-mode Jacobian, no autograd;
- `LinearF`: a linear F with a constant Jacobian (the point mass): closed forms;
- `TorchF`: any differentiable torch F: autograd for g, central differences for J.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import torch

from rwm_lab.core.fastmlp import FastDynamics

Dynamics = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class DynamicsAdapter(Protocol):
    def evaluate(
        self,
        z: torch.Tensor,
        a0: torch.Tensor,
        z_next: torch.Tensor,
        need_grad: bool,
        need_jacobian: bool,
    ):
        """(zhat, g or None, J or None) at (z, a0), with L = ||zhat - z_next||^2."""
        ...


def fd_action_jacobian(next_fn: Dynamics, z: torch.Tensor, a0: torch.Tensor, h: float = 1e-2):
    """(D, A) dF/da at (z, a0) by central differences in one batched forward of 2A rows
    (~1e-4 relative error on the walker's F; one forward instead of A backward passes)."""
    n = a0.shape[-1]
    eye = torch.eye(n, dtype=a0.dtype) * h
    with torch.no_grad():
        out = next_fn(z.expand(2 * n, -1), torch.cat([a0 + eye, a0 - eye]))
    return ((out[:n] - out[n:]) / (2 * h)).T


class NumpyF:
    """F's NumPy mirror: g by one VJP, or from the exact Jacobian when that is needed too."""

    def __init__(self, fast: FastDynamics):
        self.fast = fast

    def evaluate(self, z, a0, z_next, need_grad, need_jacobian):
        fast = self.fast
        zhat = fast.predict(z, a0)
        if not need_jacobian:
            return zhat, (fast.action_grad(z_next) if need_grad else None), None
        jac = fast.action_jacobian()
        grad = 2.0 * (zhat - z_next) @ jac if need_grad else None
        return zhat, grad, jac


class LinearF:
    """A linear F whose Jacobian `J` is constant: g = 2 (zhat - z') J."""

    def __init__(self, next_fn: Dynamics, jacobian: torch.Tensor):
        self.next_fn, self.J = next_fn, jacobian

    def evaluate(self, z, a0, z_next, need_grad, need_jacobian):
        with torch.no_grad():
            zhat = self.next_fn(z, a0)
            if not (need_grad or need_jacobian):
                return zhat, None, None
            grad = 2.0 * (zhat - z_next) @ self.J if need_grad else None
        return zhat, grad, self.J


class TorchF:
    """Any torch F: autograd for g alone; central differences for J (and g from it)."""

    def __init__(self, next_fn: Dynamics):
        self.next_fn = next_fn

    def evaluate(self, z, a0, z_next, need_grad, need_jacobian):
        if not (need_grad or need_jacobian):
            with torch.no_grad():
                return self.next_fn(z, a0), None, None
        if need_jacobian:
            with torch.no_grad():
                zhat = self.next_fn(z, a0)
                jac = fd_action_jacobian(self.next_fn, z, a0)
                grad = 2.0 * (zhat - z_next) @ jac if need_grad else None
            return zhat, grad, jac
        a = a0.detach().requires_grad_(True)
        with torch.enable_grad():
            zhat = self.next_fn(z, a)
            (grad,) = torch.autograd.grad(((zhat - z_next) ** 2).sum(), a)
        return zhat.detach(), grad, None


def dynamics_adapter(
    next_fn: Dynamics, fast: FastDynamics | None, jacobian: torch.Tensor | None
) -> DynamicsAdapter:
    """The cheapest exact adapter for an agent: its NumPy mirror, its constant Jacobian, or torch."""
    if fast is not None:
        return NumpyF(fast)
    if jacobian is not None:
        return LinearF(next_fn, jacobian)
    return TorchF(next_fn)
