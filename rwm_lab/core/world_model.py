"""TD-MPC2's world model: layers, math and networks (Hansen et al. 2024), pure and I/O-free.

The pieces RWM reuses frozen (paper section 3): the encoder `z = e(s)`, whose output is
SimNorm-normalised, the latent dynamics `zhat' = F(z, a)` and the policy prior `pi0(z)`. The reward
head and the Q ensemble predict two-hot distributions over symlog values and only serve training.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from rwm_lab.core.simnorm import SIMNORM_DIM, SimNorm

NUM_BINS = 101
VMIN, VMAX = -10.0, 10.0
LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0


# --- math -----------------------------------------------------------------------------------


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) log(1 + |x|)."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    """sign(x) (exp(|x|) - 1), the inverse of `symlog`."""
    return torch.sign(x) * torch.expm1(x.abs())


def bin_values(device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32):
    """The 101 bin centres over symlog [-10, 10]."""
    return torch.linspace(VMIN, VMAX, NUM_BINS, device=device, dtype=dtype)


def two_hot(x: torch.Tensor) -> torch.Tensor:
    """Scalars (..., 1) -> soft two-hot vectors (..., 101) over symlog bins."""
    bin_size = (VMAX - VMIN) / (NUM_BINS - 1)
    x = symlog(x.float()).clamp(VMIN, VMAX)
    pos = (x - VMIN) / bin_size
    idx = pos.floor().clamp(max=NUM_BINS - 1)
    offset = (pos - idx).clamp(0.0, 1.0)
    out = torch.zeros(*x.shape[:-1], NUM_BINS, device=x.device, dtype=torch.float32)
    idx = idx.long()
    out.scatter_(-1, idx, 1.0 - offset)
    out.scatter_add_(-1, (idx + 1).clamp(max=NUM_BINS - 1), offset)
    return out


def two_hot_inv(logits: torch.Tensor) -> torch.Tensor:
    """Logits (..., 101) -> expected scalar (..., 1), back through symexp."""
    probs = F.softmax(logits.float(), dim=-1)
    bins = bin_values(logits.device)
    return symexp((probs * bins).sum(-1, keepdim=True))


def soft_ce(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy between predicted logits (..., 101) and two-hot targets of (..., 1)."""
    return -(two_hot(target) * F.log_softmax(logits.float(), dim=-1)).sum(-1, keepdim=True)


def gaussian_logprob(eps: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Log-density of a diagonal Gaussian sample given its standardised noise."""
    residual = -0.5 * eps.pow(2) - log_std
    return (residual - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)


def squash(mu: torch.Tensor, pi: torch.Tensor, log_pi: torch.Tensor):
    """tanh-squash mean and sample; correct the log-density for the change of variables."""
    mu, pi = torch.tanh(mu), torch.tanh(pi)
    log_pi = log_pi - torch.log(F.relu(1 - pi.pow(2)) + 1e-6).sum(-1, keepdim=True)
    return mu, pi, log_pi


# --- layers ---------------------------------------------------------------------------------


def activation(name: str) -> nn.Module:
    """'mish' (TD-MPC2's) or 'silu' (cheaper on a CPU)."""
    if name == "mish":
        return nn.Mish()
    if name == "silu":
        return nn.SiLU()
    raise ValueError(f"activation must be 'mish' or 'silu', got {name!r}")


class NormedLinear(nn.Linear):
    """Linear -> (dropout) -> LayerNorm -> activation."""

    def __init__(self, in_dim: int, out_dim: int, act: nn.Module, dropout: float = 0.0, **kw):
        super().__init__(in_dim, out_dim, **kw)
        self.ln = nn.LayerNorm(out_dim, **kw)
        self.act = act
        self.dropout = nn.Dropout(dropout) if dropout else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """One normalised hidden layer."""
        x = super().forward(x)
        if self.dropout is not None:
            x = self.dropout(x)
        return self.act(self.ln(x))


def mlp(
    in_dim: int,
    hidden: list[int],
    out_dim: int,
    act: str,
    out_act: nn.Module | None = None,
    dropout: float = 0.0,
    **kw,
) -> nn.Sequential:
    """NormedLinear hidden layers (dropout on the first) and a plain or normalised output."""
    dims = [in_dim, *hidden]
    layers: list[nn.Module] = [
        NormedLinear(dims[i], dims[i + 1], activation(act), dropout * (i == 0), **kw)
        for i in range(len(hidden))
    ]
    if out_act is None:
        layers.append(nn.Linear(dims[-1], out_dim, **kw))
    else:
        layers.append(NormedLinear(dims[-1], out_dim, out_act, **kw))
    return nn.Sequential(*layers)


def weight_init(m: nn.Module) -> None:
    """TD-MPC2's init: truncated normal (std 0.02) weights, zero biases."""
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


# --- the world model ------------------------------------------------------------------------


class WorldModel(nn.Module):
    """Encoder, latent dynamics, reward head, policy prior and an ensemble of Q heads."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        latent_dim: int = 128,
        hidden_dim: int = 256,
        enc_dim: int = 256,
        num_q: int = 2,
        act: str = "silu",
        dropout: float = 0.01,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        if latent_dim % SIMNORM_DIM:
            raise ValueError(f"latent_dim must be a multiple of {SIMNORM_DIM}, got {latent_dim}")
        if num_q < 2:
            raise ValueError(f"num_q must be >= 2 (TD targets take the min of two), got {num_q}")
        kw = {"device": device, "dtype": dtype}
        self.obs_dim, self.action_dim, self.latent_dim = obs_dim, action_dim, latent_dim
        za, h2 = latent_dim + action_dim, [hidden_dim, hidden_dim]
        self._encoder = mlp(obs_dim, [enc_dim], latent_dim, act, SimNorm(), **kw)
        self._dynamics = mlp(za, h2, latent_dim, act, SimNorm(), **kw)
        self._reward = mlp(za, h2, NUM_BINS, act, **kw)
        self._pi = mlp(latent_dim, h2, 2 * action_dim, act, **kw)
        self._Qs = nn.ModuleList(
            [mlp(za, h2, NUM_BINS, act, dropout=dropout, **kw) for _ in range(num_q)]
        )
        self.apply(weight_init)
        for head in [self._reward, *self._Qs]:
            nn.init.zeros_(head[-1].weight)
        self._target_Qs = copy.deepcopy(self._Qs).requires_grad_(False)

    @property
    def num_q(self) -> int:
        """Number of Q heads in the ensemble."""
        return len(self._Qs)

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """Observation -> SimNorm latent z = e(s)."""
        return self._encoder(obs)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Latent dynamics zhat_{t+1} = F(z_t, a_t)."""
        return self._dynamics(torch.cat([z, a], dim=-1))

    def dynamics_parts(self) -> dict:
        """F's structure for `rwm_lab.core.fastmlp.FastDynamics.from_model`: F = mlp([z, a])."""
        return {"net": self._dynamics, "latent_dim": self.latent_dim, "action_dim": self.action_dim}

    def reward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Reward logits (..., 101)."""
        return self._reward(torch.cat([z, a], dim=-1))

    def pi_mean(self, z: torch.Tensor) -> torch.Tensor:
        """Deterministic policy prior action tanh(mu(z)) in [-1, 1]."""
        mu, _ = self._pi(z).chunk(2, dim=-1)
        return torch.tanh(mu)

    def pi(self, z: torch.Tensor):
        """Sample the squashed Gaussian prior: (mean, action, log_prob, scaled_entropy)."""
        # float32 here: bf16 autocast ruins the entropy's ratio of log-densities.
        mu, log_std = self._pi(z).float().chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        eps = torch.randn_like(mu)
        log_prob = gaussian_logprob(eps, log_std)
        scaled_log_prob = log_prob * mu.shape[-1]
        # The entropy bonus is scaled by the action dimension, as in TD-MPC2.
        mean, action, log_prob = squash(mu, mu + eps * log_std.exp(), log_prob)
        entropy_scale = scaled_log_prob / (log_prob + 1e-8)
        return mean, action, log_prob, -log_prob * entropy_scale

    def Q_logits(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """All heads' logits (num_q, ..., 101)."""
        za = torch.cat([z, a], dim=-1)
        return torch.stack([q(za) for q in self._Qs])

    def Q(self, z: torch.Tensor, a: torch.Tensor, reduce: str = "min", target: bool = False):
        """Min or mean of two randomly chosen (target) Q heads, as scalars (..., 1)."""
        heads = self._target_Qs if target else self._Qs
        i, j = torch.randperm(self.num_q)[:2].tolist()
        za = torch.cat([z, a], dim=-1)
        q1, q2 = two_hot_inv(heads[i](za)), two_hot_inv(heads[j](za))
        if reduce == "min":
            return torch.min(q1, q2)
        if reduce == "avg":
            return 0.5 * (q1 + q2)
        raise ValueError(f"reduce must be 'min' or 'avg', got {reduce!r}")

    @torch.no_grad()
    def soft_update_target_Q(self, tau: float) -> None:
        """Polyak average: target <- (1 - tau) target + tau online."""
        src = [p.detach() for p in self._Qs.parameters()]
        torch._foreach_lerp_(list(self._target_Qs.parameters()), src, tau)
