"""Soft Actor-Critic (Haarnoja et al. 2018): the learner that trains the humanoid's pi0.

`SAC` owns a tanh-squashed Gaussian actor (`agents.sac.Actor`, what the runtime agent keeps),
twin Q critics with Polyak targets, the entropy temperature alpha (tuned towards
`-action_dim`) and their Adam optimisers; `update` takes one batch of transitions and returns a
dict of metrics (no I/O); `export` writes the weights the runtime agent loads.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from torch import nn

from rwm_lab.agents.checkpoint import read_safetensors
from rwm_lab.agents.sac import Actor, SACConfig


class TwinQ(nn.Module):
    """Two Q(s, a) MLPs evaluated together with batched matmuls (one kernel per layer)."""

    def __init__(self, in_dim: int, hidden: int, num_q: int = 2):
        super().__init__()
        sizes = [(in_dim, hidden), (hidden, hidden), (hidden, 1)]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in sizes:
            bound = 1 / math.sqrt(fan_in)  # nn.Linear's default initialisation
            self.weights.append(
                nn.Parameter(torch.empty(num_q, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(nn.Parameter(torch.empty(num_q, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, obs), (B, act) -> (num_q, B)."""
        x = torch.cat([obs, action], dim=-1).unsqueeze(0).expand(len(self.weights[0]), -1, -1)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            x = F.relu(torch.baddbmm(b, x, w))
        with torch.autocast("cpu", enabled=False):  # Q values need fp32's resolution
            return torch.baddbmm(self.biases[-1], x.float(), self.weights[-1]).squeeze(-1)


class SAC:
    """Actor, twin critics, targets, temperature and optimisers; `update` is one SAC step."""

    def __init__(self, obs_dim: int, action_dim: int, cfg: SACConfig | None = None, device="cpu"):
        cfg = SACConfig() if cfg is None else cfg
        self.cfg, self.device = cfg, torch.device(device)
        self.obs_dim, self.action_dim = obs_dim, action_dim
        h = cfg.hidden_dim
        self.actor = Actor(obs_dim, action_dim, h, cfg.log_std_min, cfg.log_std_max).to(device)
        self.critic = TwinQ(obs_dim + action_dim, h).to(device)
        self.target_critic = TwinQ(obs_dim + action_dim, h).to(device)
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.target_critic.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=device, requires_grad=True)
        self.target_entropy = -cfg.target_entropy_scale * action_dim
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.alpha_optim = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """One action in [-1, 1]: tanh of the mean, or a sample (exploration)."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        a = self.actor.mean_action(o) if deterministic else self.actor.sample(o)[0]
        return a[0].cpu().numpy()

    def update(self, obs, action, reward, next_obs, discount, actor: bool = True) -> dict:
        """One critic, actor and temperature step on (B, obs), (B, act), (B,), (B, obs), (B,);
        with `actor=False` the critic's only (a warm-up: the policy stays as it is).

        `discount` is gamma for transitions that continue (time limits included) and 0 where
        the episode terminated, so a fall is not bootstrapped.
        """
        with self._autocast():
            return self._update(obs, action, reward, next_obs, discount, actor)

    def _autocast(self):
        """bf16 autocast on the CPU when asked for, else nothing."""
        if self.cfg.dtype == "bf16":
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _update(self, obs, action, reward, next_obs, discount, actor: bool) -> dict:
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_a, next_logp = self.actor.sample(next_obs)
            target_q = self.target_critic(next_obs, next_a).min(0).values - alpha * next_logp
            y = reward + discount * target_q
        q = self.critic(obs, action)
        critic_loss = (q - y).square().mean(1).sum()  # sum over the two heads
        self.critic_optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optim.step()
        if not actor:
            self._polyak()
            return {"critic_loss": float(critic_loss.detach()), "q_mean": float(q.detach().mean())}

        self.critic.requires_grad_(False)  # the actor's gradient flows through Q's input only
        a, logp = self.actor.sample(obs)
        q_pi = self.critic(obs, a).min(0).values
        actor_loss = (alpha * logp - q_pi).mean()
        self.actor_optim.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optim.step()
        self.critic.requires_grad_(True)

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_optim.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_optim.step()

        self._polyak()
        return {
            "critic_loss": float(critic_loss.detach()),
            "actor_loss": float(actor_loss.detach()),
            "alpha": float(alpha),
            "entropy": float(-logp.detach().mean()),
            "q_mean": float(q.detach().mean()),
        }

    @torch.no_grad()
    def _polyak(self) -> None:
        for p, tp in zip(self.critic.parameters(), self.target_critic.parameters()):
            tp.lerp_(p, self.cfg.tau)

    def weights(self) -> dict[str, torch.Tensor]:
        """Actor, critics, targets and log(alpha), detached and contiguous."""
        sd = {f"actor.{k}": v for k, v in self.actor.state_dict().items()}
        sd.update({f"critic.{k}": v for k, v in self.critic.state_dict().items()})
        sd.update({f"target_critic.{k}": v for k, v in self.target_critic.state_dict().items()})
        sd["log_alpha"] = self.log_alpha.detach().reshape(1)
        return {k: v.detach().cpu().contiguous().clone() for k, v in sd.items()}

    def load_weights(self, weights: dict[str, torch.Tensor]) -> None:
        """Inverse of `weights`."""
        for name, module in (("actor", self.actor), ("critic", self.critic),
                             ("target_critic", self.target_critic)):  # fmt: skip
            n = len(name) + 1
            module.load_state_dict({k[n:]: v for k, v in weights.items() if k[:n] == name + "."})
        with torch.no_grad():
            self.log_alpha.copy_(weights["log_alpha"].reshape(()))

    def state_dict(self) -> dict:
        """Weights and optimiser states (plain tensors and numbers: safe to load)."""
        return {
            "weights": self.weights(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "alpha_optim": self.alpha_optim.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Inverse of `state_dict`."""
        self.load_weights(state["weights"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.alpha_optim.load_state_dict(state["alpha_optim"])

    def export(self, path: str | Path, extra_metadata: dict[str, str] | None = None) -> None:
        """Weights-only safetensors with the config and sizes in its metadata."""
        meta = {
            "config": json.dumps(dataclasses.asdict(self.cfg)),
            "obs_dim": str(self.obs_dim),
            "action_dim": str(self.action_dim),
            **(extra_metadata or {}),
        }
        save_file(self.weights(), str(path), metadata=meta)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device="cpu") -> SAC:
        """A trainable learner from exported weights (fresh optimisers)."""
        weights, meta = read_safetensors(path)
        cfg = SACConfig(**json.loads(meta["config"]))
        learner = cls(int(meta["obs_dim"]), int(meta["action_dim"]), cfg, device)
        learner.load_weights(weights)
        return learner
