"""TD-MPC2's update (Hansen et al. 2024) and the frozen agent that RWM adapts around.

`TDMPC2` owns the world model, its optimisers and the running value scale; `update` takes one
batch of length-(H+1) subsequences and returns a dict of metrics. `TDMPC2Agent` loads shipped
weights (safetensors, no unpickling) and exposes the `Agent` protocol: `e`, `pi0` and `F`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from torch import nn

from rwm_lab.agents.base import FrozenAgent, freeze, mirror
from rwm_lab.agents.checkpoint import read_safetensors
from rwm_lab.config.check import MAX_STEPS, check_fields, ranged
from rwm_lab.core.fastmlp import MLPMirror
from rwm_lab.core.world_model import WorldModel, soft_ce

Precision = Literal["fp32", "bf16"]
Activation = Literal["silu", "mish"]


@dataclass(frozen=True)
class TDMPC2Config:
    """Sizes and hyper-parameters of the world model and its update."""

    latent_dim: int = ranged(128, 8, 4096, multiple_of=8)
    """Latent size (a multiple of SimNorm's 8)."""
    hidden_dim: int = ranged(256, 1, 8192)
    """Hidden units of the dynamics, reward, policy and Q MLPs (two layers each)."""
    enc_dim: int = ranged(256, 1, 8192)
    """Hidden units of the encoder."""
    num_q: int = ranged(2, 2, 16)
    """Q heads in the ensemble (TD-MPC2 uses 5; 2 on a CPU)."""
    act: Activation = "silu"
    """Hidden activation: 'mish' (TD-MPC2's) or 'silu' (cheaper)."""
    dropout: float = ranged(0.01, 0.0, 0.9)
    """Dropout on the first layer of each Q head."""
    lr: float = ranged(3e-4, 0.0, 1.0, above=True)
    """Adam learning rate."""
    enc_lr_scale: float = ranged(0.3, 0.0, 10.0)
    """Encoder learning rate as a fraction of `lr`."""
    grad_clip: float = ranged(20.0, 0.0, 1e6, above=True)
    """Gradient-norm clip."""
    horizon: int = ranged(3, 1, 64)
    """Latent rollout length H of the consistency, reward and value losses."""
    rho: float = ranged(0.5, 0.0, 1.0)
    """Temporal weight rho^t of the losses over the horizon."""
    consistency_coef: float = ranged(20.0, 0.0, 1e6)
    """Weight of the latent consistency loss."""
    reward_coef: float = ranged(0.1, 0.0, 1e6)
    """Weight of the reward loss."""
    value_coef: float = ranged(0.1, 0.0, 1e6)
    """Weight of the value loss."""
    entropy_coef: float = ranged(1e-4, 0.0, 1e3)
    """Entropy bonus of the policy prior."""
    tau: float = ranged(0.01, 0.0, 1.0, above=True)
    """Polyak rate of the target Q heads."""
    episode_length: int = ranged(500, 1, MAX_STEPS)
    """Agent steps per episode; sets the discount (TD-MPC2's heuristic)."""
    dtype: Precision = "fp32"
    """Update precision: 'fp32' or 'bf16' (CPU autocast, AMX)."""

    def __post_init__(self):
        check_fields(self)  # the ranges above: finite, typed, in range
        if self.dtype not in get_args(Precision):
            raise ValueError(f"dtype must be 'fp32' or 'bf16', got {self.dtype!r}")
        if self.act not in get_args(Activation):
            raise ValueError(f"act must be 'mish' or 'silu', got {self.act!r}")

    @property
    def discount(self) -> float:
        """TD-MPC2's heuristic: (L/5 - 1) / (L/5), clipped to [0.95, 0.995]."""
        frac = self.episode_length / 5
        return min(max((frac - 1) / frac, 0.95), 0.995)


class RunningScale(nn.Module):
    """Running 5-95 percentile range of Q values (at least 1) that scales the policy loss."""

    def __init__(self, tau: float = 0.01):
        super().__init__()
        self.tau = tau
        self.register_buffer("value", torch.ones(1))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Move the scale towards the batch's percentile range."""
        q = torch.quantile(x.detach().float().flatten(), torch.tensor([0.05, 0.95]))
        self.value.lerp_((q[1] - q[0]).clamp(min=1.0).view(1), self.tau)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x / scale."""
        return x / self.value


def world_model_kwargs(cfg: TDMPC2Config) -> dict:
    """The config fields that size the networks."""
    keys = ("latent_dim", "hidden_dim", "enc_dim", "num_q", "act", "dropout")
    return {k: getattr(cfg, k) for k in keys}


class TDMPC2:
    """World model + optimisers + value scale; `update` is one TD-MPC2 gradient step."""

    def __init__(self, obs_dim: int, action_dim: int, cfg: TDMPC2Config, device="cpu"):
        self.cfg, self.device = cfg, torch.device(device)
        self.model = WorldModel(obs_dim, action_dim, device=device, **world_model_kwargs(cfg))
        self.scale = RunningScale(cfg.tau).to(device)
        m = self.model
        self.optim = torch.optim.Adam(
            [
                {"params": m._encoder.parameters(), "lr": cfg.lr * cfg.enc_lr_scale},
                {"params": m._dynamics.parameters()},
                {"params": m._reward.parameters()},
                {"params": m._Qs.parameters()},
            ],
            lr=cfg.lr,
        )
        self.pi_optim = torch.optim.Adam(m._pi.parameters(), lr=cfg.lr, eps=1e-5)
        self.rho_pows = cfg.rho ** torch.arange(cfg.horizon + 1, device=device, dtype=torch.float32)

    def _autocast(self):
        """bf16 autocast on the CPU when asked for, else nothing."""
        if self.cfg.dtype == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @torch.no_grad()
    def act(self, obs: np.ndarray, eval_mode: bool) -> np.ndarray:
        """Policy prior action: its mean (evaluation) or a sample (exploration)."""
        z = self.model.encode(torch.as_tensor(obs, device=self.device).unsqueeze(0))
        a = self.model.pi_mean(z) if eval_mode else self.model.pi(z)[1]
        return a[0].cpu().numpy()

    @torch.no_grad()
    def _td_target(self, next_z: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
        """r + gamma * min of two random target Qs at the prior's sampled action."""
        action = self.model.pi(next_z)[1]
        return reward + self.cfg.discount * self.model.Q(next_z, action, "min", target=True)

    def _model_loss(self, obs, action, reward):
        """Consistency, reward and value losses over the horizon; returns latents too."""
        m, H = self.model, self.cfg.horizon
        with torch.no_grad():
            next_z = m.encode(obs[1:])
            td_targets = self._td_target(next_z, reward)
        z = m.encode(obs[0])
        zs, consistency = [z], 0.0
        for t in range(H):
            z = m.next(z, action[t])
            consistency = consistency + F.mse_loss(z.float(), next_z[t].float()) * self.rho_pows[t]
            zs.append(z)
        _zs = torch.stack(zs[:-1])
        rho = self.rho_pows[:H].view(H, 1, 1)
        reward_loss = (soft_ce(m.reward(_zs, action), reward) * rho).mean(dim=(1, 2)).sum()
        qs = m.Q_logits(_zs, action)
        value_loss = (soft_ce(qs, td_targets.unsqueeze(0)) * rho).mean(dim=(2, 3)).sum()
        losses = {
            "consistency_loss": consistency / H,
            "reward_loss": reward_loss / H,
            "value_loss": value_loss / (H * m.num_q),
        }
        return losses, torch.stack(zs)

    def _pi_loss(self, zs: torch.Tensor) -> torch.Tensor:
        """Maximise scaled Q of the prior's action plus a small entropy bonus."""
        m = self.model
        m._Qs.requires_grad_(False)  # the gradient goes to the policy only
        _, action, _, entropy = m.pi(zs)
        qs = m.Q(zs, action, "avg")
        self.scale.update(qs[0])
        qs = self.scale(qs)
        rho = self.rho_pows.view(-1, 1, 1)
        loss = (-(self.cfg.entropy_coef * entropy + qs).mean(dim=(1, 2)) * rho[:, 0, 0]).mean()
        m._Qs.requires_grad_(True)
        return loss, entropy.mean()

    def update(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor) -> dict:
        """One gradient step on (H+1, B, obs), (H, B, act), (H, B, 1); returns metrics."""
        cfg = self.cfg
        self.model.train()
        with self._autocast():
            losses, zs = self._model_loss(obs, action, reward)
            total = (
                cfg.consistency_coef * losses["consistency_loss"]
                + cfg.reward_coef * losses["reward_loss"]
                + cfg.value_coef * losses["value_loss"]
            )
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.optim.step()
        with self._autocast():
            pi_loss, entropy = self._pi_loss(zs.detach())
        self.pi_optim.zero_grad(set_to_none=True)
        pi_loss.backward()
        pi_grad_norm = nn.utils.clip_grad_norm_(self.model._pi.parameters(), cfg.grad_clip)
        self.pi_optim.step()
        self.model.soft_update_target_Q(cfg.tau)
        out = {k: float(v.detach()) for k, v in losses.items()}
        out.update(total_loss=float(total.detach()), pi_loss=float(pi_loss.detach()))
        out["entropy"] = float(entropy.detach())
        out.update(grad_norm=float(grad_norm), pi_grad_norm=float(pi_grad_norm))
        out["pi_scale"] = float(self.scale.value)
        return out

    def weights(self) -> dict[str, torch.Tensor]:
        """Network weights (target Qs and the value scale included), detached and contiguous."""
        sd = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        sd["scale.value"] = self.scale.value
        return {k: v.detach().cpu().contiguous().clone() for k, v in sd.items()}

    def load_weights(self, weights: dict[str, torch.Tensor]) -> None:
        """Inverse of `weights`; target Qs default to the online ones when absent."""
        sd = {k[6:]: v for k, v in weights.items() if k.startswith("model.")}
        if not any(k.startswith("_target_Qs.") for k in sd):
            sd.update({"_target_Qs." + k[4:]: v for k, v in sd.items() if k.startswith("_Qs.")})
        self.model.load_state_dict(sd)
        if "scale.value" in weights:
            self.scale.value.copy_(weights["scale.value"])

    def state_dict(self) -> dict:
        """Weights and optimiser states (plain tensors and numbers: safe to load)."""
        return {
            "weights": self.weights(),
            "optim": self.optim.state_dict(),
            "pi_optim": self.pi_optim.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Inverse of `state_dict`; optimiser states are optional."""
        self.load_weights(state["weights"])
        if "optim" in state:
            self.optim.load_state_dict(state["optim"])
            self.pi_optim.load_state_dict(state["pi_optim"])

    def export(self, path: str | Path, obs_dim: int, action_dim: int) -> None:
        """Write weights-only safetensors with the config in its metadata."""
        meta = {
            "config": json.dumps(dataclasses.asdict(self.cfg)),
            "obs_dim": str(obs_dim),
            "action_dim": str(action_dim),
        }
        save_file(self.weights(), str(path), metadata=meta)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device="cpu", **overrides) -> TDMPC2:
        """A trainable learner from exported weights (fresh optimisers)."""
        weights, meta = read_safetensors(path)
        cfg = dataclasses.replace(TDMPC2Config(**json.loads(meta["config"])), **overrides)
        learner = cls(int(meta["obs_dim"]), int(meta["action_dim"]), cfg, device)
        learner.load_weights(weights)
        return learner


class TDMPC2Agent(FrozenAgent):
    """The frozen encoder, policy prior mean and latent dynamics of a shipped checkpoint."""

    _encoder_np: MLPMirror | None = None
    _pi_np: MLPMirror | None = None

    def __init__(self, model: WorldModel, cfg: TDMPC2Config):
        self.model, self.cfg = model, cfg
        self.latent_dim, self.action_dim = model.latent_dim, model.action_dim
        freeze(self.model)
        # One sample per step through the frozen encoder and policy prior: their NumPy mirrors
        # (the same weights, no copy) skip torch's per-operator dispatch, as F's does.
        try:
            self._encoder_np, self._pi_np = MLPMirror(model._encoder), MLPMirror(model._pi)
        except ValueError:  # not CPU float32: torch only
            pass

    @classmethod
    def load(cls, path: str | Path, device="cpu") -> TDMPC2Agent:
        """Load exported safetensors weights onto `device`."""
        learner = TDMPC2.from_checkpoint(path, device=device)
        return cls(learner.model, learner.cfg)

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """Observation -> latent z = e(s)."""
        if self._encoder_np is not None and obs.ndim == 1 and not obs.requires_grad:
            return torch.from_numpy(self._encoder_np.forward(obs.numpy()))
        return self.model.encode(obs)

    def base_action(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """a0 = pi0(z): tanh of the policy prior's mean."""
        if self._pi_np is not None and z.ndim == 1 and not z.requires_grad:
            mu = self._pi_np.forward(z.numpy())[: self.action_dim]
            return torch.from_numpy(np.tanh(mu))
        return self.model.pi_mean(z)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Latent dynamics zhat_{t+1} = F(z_t, a_t)."""
        return self.model.next(z, a)

    def fast_dynamics(self):
        """F in NumPy for one sample (see rwm_lab.core.fastmlp)."""
        return mirror(self.model)

    def frozen_modules(self) -> list[nn.Module]:
        """The world model (all of e, pi0, F and the heads)."""
        return [self.model]
