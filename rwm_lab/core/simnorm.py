"""SimNorm: TD-MPC2's simplicial normalisation of latents (softmax over groups of 8)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

SIMNORM_DIM = 8


class SimNorm(nn.Module):
    """Simplicial normalisation: softmax over consecutive groups of `dim` (8) features."""

    def __init__(self, dim: int = SIMNORM_DIM):
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., n) -> (..., n), each group of `dim` summing to 1."""
        shape = x.shape
        x = x.view(*shape[:-1], -1, self.dim)
        return F.softmax(x, dim=-1).view(shape)
