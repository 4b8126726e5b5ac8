"""World models fitted to a base policy's rollouts: the state latent and the learned latent.

`rwm-lab train world-model SCENE` (rwm_lab.training.fit_world_model) fits them; the runtime
agents (`LQRAgent`, `HumanoidWalkAgent`) read them with `load_world_model`. Pure networks plus
the weights-only file reader; no simulator.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import torch
from torch import nn

from rwm_lab.agents.checkpoint import CheckpointError, read_safetensors
from rwm_lab.config.check import MAX_STEPS, SEED_MAX, check_fields, ranged
from rwm_lab.core.simnorm import SimNorm
from rwm_lab.core.world_model import NUM_BINS, mlp, weight_init

Latent = Literal["state", "learned"]
LATENTS = get_args(Latent)


@dataclass(frozen=True)
class FitConfig:
    """Rollouts, network sizes and optimisation of the world-model fit."""

    latent: Latent = "state"
    """'state' (z = normalised state features) or 'learned' (TD-MPC2-style SimNorm encoder)."""
    steps: int = ranged(40_000, 1, MAX_STEPS)
    """Agent steps of base-policy rollouts (10% of the episodes are held out for validation)."""
    epochs: float = ranged(30.0, 0.0, 1e4, above=True)
    """Passes over the training transitions (updates = epochs * transitions / batch_size)."""
    noise_levels: tuple[float, ...] = ranged((0.0, 0.05, 0.1, 0.2, 0.3), 0.0, 10.0)
    """Standard deviations of the Gaussian exploration noise on the action (one per episode)."""
    noise_corr: tuple[float, ...] = ranged((0.0, 0.9), 0.0, 0.999)
    """Per-step correlation of the noise (AR(1)); episodes cycle through levels x correlations."""
    episode_steps: int = ranged(0, 0, MAX_STEPS)
    """Agent steps per rollout episode at most; 0 = the task's (500) or a fall."""
    gain_levels: tuple[float, ...] = ranged((1.0,), 0.0, 1.0, above=True)
    """Episodes cycle through these too (after the levels and correlations): at a level g < 1
    each actuator's executed action is scaled by a gain drawn from U[g, 1] for the episode, as
    a weakened body's would be; the data record the executed action (1 = no scaling)."""
    branches: int = ranged(0, 0, 1000)
    """State latent only: extra `horizon`-step segments per training transition, simulated on
    the nominal body from its recorded state with the recorded actions times per-actuator gains
    from U[`branch_gain_low`, 1] plus Gaussian noise `branch_noise` (cheap data around an
    expensive base policy's states)."""
    branch_noise: float = ranged(0.2, 0.0, 10.0)
    """Standard deviation of the branches' action noise."""
    branch_gain_low: float = ranged(0.3, 0.0, 1.0, above=True)
    """Lowest per-actuator gain of a branch's actions."""
    hidden_dim: int = ranged(256, 1, 8192)
    """Hidden units of the dynamics (and reward) MLPs, two layers each."""
    whiten: float = ranged(0.01, 0.0, 1e3)
    """State latent only: > 0 stretches the weakly actuated directions of z (regulariser of
    `StateWorldModel.set_action_whitening`); 0 = plain normalised state."""
    latent_dim: int = ranged(64, 8, 4096, multiple_of=8)
    """Learned latent only: size (a multiple of SimNorm's 8)."""
    enc_dim: int = ranged(256, 1, 8192)
    """Learned latent only: hidden units of the encoder."""
    horizon: int = ranged(3, 1, 64)
    """Rollout length H of the training loss."""
    rho: float = ranged(0.5, 0.0, 1.0)
    """Weight rho^t of the loss's t-th step."""
    lr: float = ranged(1e-3, 0.0, 1.0, above=True)
    """Adam learning rate."""
    enc_lr_scale: float = ranged(0.3, 0.0, 10.0)
    """Learned latent only: encoder learning rate as a fraction of `lr` (TD-MPC2's)."""
    consistency_coef: float = ranged(20.0, 0.0, 1e6)
    """Learned latent only: weight of the consistency loss (TD-MPC2's)."""
    reward_coef: float = ranged(0.1, 0.0, 1e6)
    """Learned latent only: weight of the reward loss (TD-MPC2's)."""
    batch_size: int = ranged(256, 1, 65536)
    """Subsequences per update."""
    grad_clip: float = ranged(20.0, 0.0, 1e6, above=True)
    """Gradient-norm clip."""
    seed: int = ranged(0, 0, SEED_MAX)
    """Seed of the rollouts (initial states, noise) and of the networks."""

    def __post_init__(self):
        check_fields(self)  # the ranges above: finite, typed, in range
        if self.latent not in LATENTS:
            raise ValueError(f"latent={self.latent!r}; accepted: {', '.join(LATENTS)}")
        if self.latent_dim % 8:
            raise ValueError(f"latent_dim={self.latent_dim}; accepted: a multiple of 8")
        if not all(0.0 < g <= 1.0 for g in self.gain_levels):
            raise ValueError(f"gain_levels={self.gain_levels}; accepted: levels in (0, 1]")
        if self.branches < 0 or self.branch_noise < 0 or not 0.0 < self.branch_gain_low <= 1.0:
            raise ValueError(
                f"branches={self.branches}, branch_noise={self.branch_noise}, branch_gain_low="
                f"{self.branch_gain_low}; accepted: branches >= 0, noise >= 0, gain in (0, 1]"
            )
        if self.branches and self.latent != "state":
            raise ValueError(
                f"branches={self.branches} with latent={self.latent!r}; accepted: "
                "branches with the state latent only (branches have no reward)"
            )
        if self.steps < 2 * (self.horizon + 1) or self.epochs <= 0:
            raise ValueError(
                f"steps={self.steps}, epochs={self.epochs}: need steps > 2 (H+1), epochs > 0"
            )


# ---- the networks (pure) --------------------------------------------------------------------


class StateWorldModel(nn.Module):
    """z = W (features - mean) / std; F(z, a) = W (u + f(u, a)) with u = W^-1 z, f an MLP whose
    last layer starts at zero (persistence).

    W is the identity (plain normalised state) or, after `set_action_whitening`, a symmetric map
    that stretches the directions in which the actuators act weakly so that every actuator moves
    z about as much as the strongest one does: the latent error's gradient w.r.t. the action,
    which RWM and the Jacobian law follow, is then close to the Gauss-Newton direction."""

    kind = "state"

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.feature_dim, self.action_dim, self.latent_dim = feature_dim, action_dim, feature_dim
        self.register_buffer("mean", torch.zeros(feature_dim))
        self.register_buffer("std", torch.ones(feature_dim))
        self.register_buffer("whiten", torch.eye(feature_dim))
        self.register_buffer("unwhiten", torch.eye(feature_dim))
        self._dynamics = mlp(feature_dim + action_dim, [hidden_dim] * 2, feature_dim, "silu")
        self.apply(weight_init)
        nn.init.zeros_(self._dynamics[-1].weight)  # starts as persistence, z' = z

    def encode(self, features: torch.Tensor) -> torch.Tensor:
        """Features -> z = W (features - mean) / std."""
        return ((features - self.mean) / self.std) @ self.whiten

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """zhat_{t+1} = W (u + f(u, a_t)), u = W^-1 z_t."""
        u = z @ self.unwhiten
        return (u + self._dynamics(torch.cat([u, a], dim=-1))) @ self.whiten

    def dynamics_parts(self) -> dict:
        """F's structure for `FastDynamics.from_model`: W_out (u + mlp([u, a])), u = W_in z."""
        return {
            "net": self._dynamics,
            "latent_dim": self.feature_dim,
            "action_dim": self.action_dim,
            "w_in": self.unwhiten,
            "w_out": self.whiten,
            "residual": True,
        }

    @torch.no_grad()
    def set_action_whitening(
        self, features: torch.Tensor, actions: torch.Tensor, reg: float
    ) -> torch.Tensor:
        """W from M = mean J J^T (J = dF/da at the given states, plain normalised latent):
        M's top `action_dim` eigen-directions, eigenvalues s_i^2, are scaled by
        sqrt(s_max^2 / (s_i^2 + reg s_max^2)) (1 for the strongest, at most 1/sqrt(reg)); the
        directions no actuator reaches stay as they are. Returns the eigenvalues."""
        self.whiten.copy_(torch.eye(self.feature_dim))
        self.unwhiten.copy_(torch.eye(self.feature_dim))
        z = self.encode(features)
        jac = torch.func.vmap(torch.func.jacrev(self.next, argnums=1))(z, actions)  # (N, D, A)
        M = torch.einsum("nda,nea->de", jac, jac) / len(z)
        eig, U = torch.linalg.eigh(M.double())  # ascending
        scale = torch.ones_like(eig)
        top = slice(self.feature_dim - self.action_dim, None)
        scale[top] = torch.sqrt(eig[-1] / (eig[top].clamp(min=0) + reg * eig[-1]))
        W = U @ torch.diag(scale) @ U.T
        self.whiten.copy_(W.float())
        self.unwhiten.copy_((U @ torch.diag(1 / scale) @ U.T).float())
        return eig.flip(0)


class LatentWorldModel(nn.Module):
    """TD-MPC2-style: SimNorm encoder of the normalised features, SimNorm latent dynamics and a
    two-hot reward head (training only)."""

    kind = "learned"

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        latent_dim: int = 64,
        hidden_dim: int = 256,
        enc_dim: int = 256,
    ):
        super().__init__()
        self.feature_dim, self.action_dim, self.latent_dim = feature_dim, action_dim, latent_dim
        self.register_buffer("mean", torch.zeros(feature_dim))
        self.register_buffer("std", torch.ones(feature_dim))
        za = latent_dim + action_dim
        self._encoder = mlp(feature_dim, [enc_dim], latent_dim, "silu", SimNorm())
        self._dynamics = mlp(za, [hidden_dim] * 2, latent_dim, "silu", SimNorm())
        self._reward = mlp(za, [hidden_dim] * 2, NUM_BINS, "silu")
        self.apply(weight_init)
        nn.init.zeros_(self._reward[-1].weight)

    def encode(self, features: torch.Tensor) -> torch.Tensor:
        """Features -> SimNorm latent z = e(s)."""
        return self._encoder((features - self.mean) / self.std)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Latent dynamics zhat_{t+1} = F(z_t, a_t)."""
        return self._dynamics(torch.cat([z, a], dim=-1))

    def dynamics_parts(self) -> dict:
        """F's structure for `FastDynamics.from_model`: F = mlp([z, a])."""
        return {"net": self._dynamics, "latent_dim": self.latent_dim, "action_dim": self.action_dim}

    def reward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Reward logits (..., 101)."""
        return self._reward(torch.cat([z, a], dim=-1))


def build_model(cfg: FitConfig, feature_dim: int, action_dim: int) -> nn.Module:
    if cfg.latent == "state":
        return StateWorldModel(feature_dim, action_dim, cfg.hidden_dim)
    return LatentWorldModel(feature_dim, action_dim, cfg.latent_dim, cfg.hidden_dim, cfg.enc_dim)


def load_world_model(path: str | Path) -> tuple[nn.Module, dict]:
    """(model in eval mode, metadata) from `save_world_model`'s file; no unpickling."""
    tensors, meta = read_safetensors(path)
    raw = json.loads(meta["config"])
    cfg = FitConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
    model = build_model(cfg, int(meta["feature_dim"]), int(meta["action_dim"]))
    for key in ("whiten", "unwhiten"):  # files from before the whitening option: identity
        if model.kind == "state" and key not in tensors:
            tensors[key] = torch.eye(model.feature_dim)
    model.load_state_dict(tensors)
    model.eval()
    check_predictions(model, path)
    return model, meta


@torch.no_grad()
def check_predictions(model: nn.Module, path: str | Path = "the world model") -> None:
    """CheckpointError naming `path` if `model` predicts NaN or inf one step from the fitted
    data's mean state and a few states about it (0, +-1, +-3 std per feature), with a zero
    and a unit action: finite weights that overflow would feed the controller NaN."""
    scales = torch.tensor([0.0, 1.0, -1.0, 3.0, -3.0])[:, None]
    feats = model.mean[None] + scales * model.std[None]
    feats = torch.cat([feats, feats])
    actions = torch.zeros(len(feats), model.action_dim)
    actions[len(scales) :] = 1.0
    z = model.encode(feats)
    z_next = model.next(z, actions)
    if not (bool(z.isfinite().all()) and bool(z_next.isfinite().all())):
        raise CheckpointError(
            f"{path}: the world model predicts NaN or inf from its data's mean state; "
            "accepted: a world model whose predictions are finite (fit it again with "
            "`rwm-lab train world-model`)"
        )
