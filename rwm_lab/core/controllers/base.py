"""What every controller shares: the transition it adapts on, its protocol, and the action
bound's usable range with the anti-windup rule. Pure math: arrays and tensors in and out."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

Dynamics = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class Transition:
    z: torch.Tensor
    """(D,) latent z_t."""
    a0: torch.Tensor
    """(A,) base action a0 = pi0(z_t)."""
    z_next: torch.Tensor
    """(D,) observed latent z_{t+1} (what F could have predicted; see PointMassReach.step)."""
    grad: torch.Tensor | None
    """(A,) g = dL/da0 at this transition, when the controller asked for it."""
    jacobian: torch.Tensor | None
    """(D, A) dF/da at (z_t, a0), when the controller asked for it."""
    error: torch.Tensor
    """(D,) e_t = z_{t+1} - zhat_{t+1}."""
    boundary: bool
    """The episode ended or the goal switched: the next transition does not follow this one."""
    low: np.ndarray | None = None
    """(A,) lowest usable a_c at this step (`usable_range`); None: unbounded."""
    high: np.ndarray | None = None
    """(A,) highest usable a_c at this step; None: unbounded."""


def usable_range(a0: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """The corrections the executed action `clip(a0, -bound, bound) + a_c` can use: those that
    keep it within the bound. Each component's range lies within [-2 bound, 2 bound], and every
    a_c in it gives a different executed action (no dead zone where a_c moves but nothing
    does)."""
    a0c = np.clip(a0, -bound, bound)
    return -bound - a0c, bound - a0c


def anti_windup(
    v: np.ndarray, raw: np.ndarray, low: np.ndarray | None, high: np.ndarray | None, gain: float
) -> np.ndarray:
    """The gradient `v` back-propagated from a_c (a_c moves along -v), made windup-free: where
    the raw output is at or beyond the usable range (the executed action saturates, or a_c is at
    its cap) the component does not integrate further outwards (the saturated action cannot
    correct that error), and a raw output beyond the range is pulled back to it
    (back-calculation: the gradient of `gain / 2 * |raw - clip(raw)|^2`). v, raw: (A,) or (N, A)."""
    if low is None or high is None:
        return v
    outward = ((raw >= high) & (v < 0)) | ((raw <= low) & (v > 0))
    v = np.where(outward, np.zeros_like(v), v)
    if gain:
        v = v + gain * (raw - np.clip(raw, low, high)).astype(v.dtype, copy=False)
    return v


def gauss_newton(J: np.ndarray, g: np.ndarray, damping: float) -> np.ndarray:
    """(J^T J + damping ||J||_2^2 I)^-1 g for J (D, A): the action step that would cancel the
    error if F were linear, damped in the directions the actuators barely move."""
    JtJ = J.T @ J
    scale = float(np.linalg.eigvalsh(JtJ)[-1])
    x = np.linalg.solve(JtJ + damping * max(scale, 1e-12) * np.eye(len(g), dtype=J.dtype), g)
    return x.astype(J.dtype, copy=False)


class Controller(Protocol):
    name: str
    needs_grad: bool
    """Whether the session must compute g = dL/da0 for `update`."""
    needs_jacobian: bool

    def act(self, z: torch.Tensor) -> torch.Tensor:
        """(D,) latent -> (A,) correction a_c."""
        ...

    def update(self, tr: Transition) -> None:
        """Adapt after a step."""
        ...

    def reset(self) -> None:
        """Back to the initial state (weights, a_c = 0)."""
        ...


class Stateless:
    """A controller that learns nothing: no update, no state to keep or restore."""

    def update(self, tr: Transition) -> None:
        pass

    def reset(self) -> None:
        pass

    def state(self) -> None:
        return None

    def load_state(self, state) -> None:
        pass
