"""The interface between the session and an agent's frozen parts (paper section 3).

An agent provides the encoder `z = e(s)`, the base policy `a0 = pi0(.)` and the latent
dynamics `zhat' = F(z, a)`. All three take and return torch tensors with an optional leading
batch dimension; `next` must be differentiable w.r.t. its action input (RWM's gradient flows
through it), while the agent's own parameters stay frozen. Three capabilities are optional and
have defaults in `FrozenAgent`: a NumPy mirror of F, a constant action Jacobian (a linear F), and
`observe`, which a learning baseline uses to keep training.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch
from torch import nn

from rwm_lab.core.fastmlp import FastDynamics


class Agent(Protocol):
    latent_dim: int
    action_dim: int
    action_jacobian: torch.Tensor | None
    """(D, A) dF/da when it is constant (a linear F), else None."""

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """Observation -> latent z = e(s)."""
        ...

    def base_action(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Base policy a0 = pi0 (acting on the latent, or on the observation for classic
        controllers such as PD or LQR). Deterministic (the policy's mean)."""
        ...

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Latent dynamics zhat_{t+1} = F(z_t, a_t)."""
        ...

    def fast_dynamics(self) -> FastDynamics | None:
        """F in NumPy for one sample (the per-step hot path), or None."""
        ...

    def observe(
        self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool
    ) -> None:
        """Called after every step with the executed action (a learning agent trains here)."""
        ...

    def frozen_modules(self) -> list[nn.Module]:
        """The modules whose weights RWM must leave untouched."""
        ...


class FrozenAgent:
    """Defaults of the optional capabilities: no NumPy mirror, no constant Jacobian, no learning."""

    action_jacobian: torch.Tensor | None = None

    def fast_dynamics(self) -> FastDynamics | None:
        return None

    def observe(self, obs, action, reward, next_obs, done) -> None:
        pass


@dataclass(frozen=True)
class BasePolicy:
    """The base policy pi0 alone, on NumPy states: what a world model's data is collected with
    (`agents.registry.build_agent(scene, env, world_model=False)`)."""

    act: Callable[[np.ndarray], np.ndarray]
    """One observation -> the base action (the same as the agent's `base_action`)."""
    reset: Callable[[], None] | None = None
    """Starts the policy afresh between episodes (the planner's plan), or None."""
    manifest: dict = field(default_factory=dict)
    """What a world model's manifest records about the policy (nothing for the LQR stand)."""


def mirror(model: nn.Module) -> FastDynamics | None:
    """`FastDynamics.from_model(model)`, or None where its weights cannot be mirrored."""
    try:
        return FastDynamics.from_model(model)
    except ValueError:
        return None


def freeze(*modules: nn.Module) -> None:
    """Stop gradients into `modules` and put them in eval mode."""
    for m in modules:
        m.eval()
        for p in m.parameters():
            p.requires_grad_(False)
