"""The interface between the session and an agent's frozen parts (paper section 3).

An agent provides the encoder `z = e(s)`, the base policy `a0 = pi0(.)` and the latent
dynamics `zhat' = F(z, a)`. All three take and return torch tensors with an optional leading
batch dimension; `next` must be differentiable w.r.t. its action input (RWM's gradient flows
through it), while the agent's own parameters stay frozen.
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import nn


class Agent(Protocol):
    latent_dim: int
    action_dim: int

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

    def frozen_modules(self) -> list[nn.Module]:
        """The modules whose weights RWM must leave untouched."""
        ...


def freeze(*modules: nn.Module) -> None:
    """Stop gradients into `modules` and put them in eval mode."""
    for m in modules:
        m.eval()
        for p in m.parameters():
            p.requires_grad_(False)
