"""No Adaptation: the controller every other is compared with."""

from __future__ import annotations

import torch

from rwm_lab.core.controllers.base import Stateless


class NoController(Stateless):
    """No Adaptation: a_c = 0."""

    name = "none"
    needs_grad = False
    needs_jacobian = False

    def __init__(self, action_dim: int):
        self._zero = torch.zeros(action_dim)

    def act(self, z: torch.Tensor) -> torch.Tensor:
        return self._zero
