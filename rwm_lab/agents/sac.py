"""The humanoid's SAC locomotion base policy pi0 at run time (Haarnoja et al. 2018).

`Actor` is the tanh-squashed Gaussian policy; `HumanoidWalkAgent` loads shipped weights (its
actor only: safetensors, no unpickling) and exposes the `Agent` protocol's `base_action`; the
encoder `e` and the latent dynamics `F` come from a world model fitted to pi0's rollouts.
`ResidualLQR` is pi0 = LQR stand + residual. The learner (critics, temperature, optimisers,
the update) is `rwm_lab.training.sac.SAC`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rwm_lab.agents.base import BasePolicy, FrozenAgent, freeze
from rwm_lab.agents.checkpoint import CheckpointError, load_checked_path, read_safetensors
from rwm_lab.agents.lqr import LQRStandController, compute_standing_lqr, lqr_world_model_agent
from rwm_lab.agents.tdmpc2 import Precision
from rwm_lab.config.check import check_fields, ranged
from rwm_lab.envs.perturbed import PerturbedEnv


@dataclass(frozen=True)
class SACConfig:
    """Sizes and hyper-parameters of the actor, the critics and the update."""

    hidden_dim: int = ranged(256, 1, 8192)
    """Hidden units of every MLP (two hidden layers, ReLU)."""
    lr: float = ranged(3e-4, 0.0, 1.0, above=True)
    """Adam learning rate of the actor and the critics."""
    alpha_lr: float = ranged(3e-4, 0.0, 1.0, above=True)
    """Adam learning rate of log(alpha)."""
    init_alpha: float = ranged(0.1, 0.0, 1e3, above=True)
    """Initial entropy temperature."""
    target_entropy_scale: float = ranged(1.0, 0.0, 10.0)
    """Target entropy = -scale * action_dim."""
    gamma: float = ranged(0.99, 0.0, 0.9999)
    """Discount per agent step (the trainer passes gamma * (1 - terminal))."""
    tau: float = ranged(0.005, 0.0, 1.0, above=True)
    """Polyak rate of the target critics."""
    log_std_min: float = ranged(-5.0, -20.0, 5.0)
    """Lower bound of the actor's log standard deviation."""
    log_std_max: float = ranged(2.0, -20.0, 5.0)
    """Upper bound of the actor's log standard deviation."""
    dtype: Precision = "fp32"
    """Update precision: 'fp32', or 'bf16' (CPU autocast of the hidden layers, AMX; every
    network's output layer, the losses and the optimiser state stay fp32)."""

    def __post_init__(self):
        check_fields(self)  # the ranges above: finite, typed, in range
        if self.dtype not in ("fp32", "bf16"):
            raise ValueError(f"dtype must be 'fp32' or 'bf16', got {self.dtype!r}")
        if self.log_std_min >= self.log_std_max:
            raise ValueError(
                f"log_std_min={self.log_std_min}, log_std_max={self.log_std_max}: accepted: "
                "log_std_min < log_std_max"
            )
        if self.hidden_dim < 1 or not 0 < self.tau <= 1 or not 0 <= self.gamma < 1:
            raise ValueError(
                f"need hidden_dim >= 1, 0 < tau <= 1, 0 <= gamma < 1; got {self.hidden_dim}, "
                f"{self.tau}, {self.gamma}"
            )


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """in -> hidden -> hidden -> out with ReLU."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
        nn.Linear(hidden, out_dim),
    )  # fmt: skip


class Actor(nn.Module):
    """pi(a | s): a Gaussian in pre-tanh space, squashed into [-1, 1]."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: int, log_std_min: float,
                 log_std_max: float):  # fmt: skip
        super().__init__()
        self.net = mlp(obs_dim, hidden, 2 * action_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log_std) of the pre-tanh Gaussian; log_std squashed into its bounds."""
        mean, log_std = _fp32_output(self.net[:-1](obs), self.net[-1]).chunk(2, dim=-1)
        lo, hi = self.log_std_min, self.log_std_max
        return mean, lo + 0.5 * (hi - lo) * (torch.tanh(log_std) + 1)

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        """tanh(mean): the deterministic action."""
        return torch.tanh(self(obs)[0])

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(a, log pi(a | s)) with the reparameterisation trick and tanh's change of variables."""
        mean, log_std = self(obs)
        eps = torch.randn_like(mean)
        u = mean + log_std.exp() * eps
        a = torch.tanh(u)
        # log N(u) - sum log(1 - tanh(u)^2), the latter in a stable form.
        log_prob = (-0.5 * eps.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, log_prob


def _fp32_output(x: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    """The output layer in fp32, also under bf16 autocast."""
    with torch.autocast("cpu", enabled=False):
        return layer(x.float())


@dataclass(frozen=True)
class ResidualLQR:
    """pi0 = LQR + residual: the executed action is clip(LQR(s) + scale * r, -bound, bound), r in
    [-1, 1] the actor's action, which sees the state obs [qpos, qvel] without the root's x and y
    (they grow without bound as the body walks; nothing else in the dynamics depends on them)."""

    controller: LQRStandController
    scale: float
    """The residual's largest contribution to each actuator (the action bound is 2)."""

    DROPPED = 2
    """Leading state-obs entries the actor does not see (the root's x, y)."""

    def __post_init__(self):
        if not self.scale > 0:
            raise ValueError(f"residual scale must be > 0, got {self.scale!r}")

    def policy_obs(self, obs):
        """(..., nq + nv) state obs -> (..., nq + nv - 2) the actor's input."""
        return obs[..., self.DROPPED :]

    def action(self, obs: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """The executed action for the state obs and the actor's residual in [-1, 1] (NumPy)."""
        bound = self.controller.action_bound
        return np.clip(self.controller.act(obs) + self.scale * residual, -bound, bound)

    @classmethod
    def from_metadata(cls, meta: dict[str, str], env) -> ResidualLQR | None:
        """The residual of an exported policy (metadata from `TrainConfig.policy_metadata`; the
        LQR computed from `env`'s model), or None."""
        if meta.get("residual_lqr") != "1":
            return None
        return cls(compute_standing_lqr(env), float(meta["residual_scale"]))


class ResidualLQREnv:
    """A state-obs `DMCEnv` seen through `ResidualLQR`: `step` takes the residual in [-1, 1] and
    observations are the actor's input; every other attribute is the wrapped env's. The body is
    stepped through the rollout wrapper (`envs.perturbed.PerturbedEnv`; a bare env is wrapped),
    so a perturbation acts on the executed LQR + residual action."""

    def __init__(self, env, residual: ResidualLQR):
        if env.obs_mode != "state":
            raise ValueError(f"ResidualLQREnv needs obs_mode='state', got {env.obs_mode!r}")
        self.env = env if isinstance(env, PerturbedEnv) else PerturbedEnv(env)
        self.residual = residual
        self.obs_dim = env.obs_dim - ResidualLQR.DROPPED
        self._state: np.ndarray | None = None

    def __getattr__(self, name: str):
        return getattr(self.env, name)

    def reset(self, seed: int | None = None) -> np.ndarray:
        self._state = self.env.reset(seed)
        return self.residual.policy_obs(self._state)

    def step(self, residual: np.ndarray) -> tuple[np.ndarray, float, bool, dict]:
        self._state, r, done, info = self.env.step(self.residual.action(self._state, residual))
        return self.residual.policy_obs(self._state), r, done, info


def load_actor(path: str | Path, device="cpu") -> Actor:
    """The actor of exported SAC weights (`training.sac.SAC.export`), frozen by the agent."""
    weights, meta = read_safetensors(path)
    cfg = SACConfig(**json.loads(meta["config"]))
    actor = Actor(int(meta["obs_dim"]), int(meta["action_dim"]), cfg.hidden_dim,
                  cfg.log_std_min, cfg.log_std_max).to(device)  # fmt: skip
    actor.load_state_dict({k[6:]: v for k, v in weights.items() if k.startswith("actor.")})
    return actor


class HumanoidWalkAgent(FrozenAgent):
    """The frozen SAC walking policy pi0: on the humanoid's 67 observation features, or, with
    `residual`, LQR + the actor's residual on the state obs (`ResidualLQR`).

    pi0 acts on the observation, so `base_action` ignores z. The encoder and the latent dynamics
    RWM needs are not part of SAC: pass a world model (anything with `encode`, `next` and
    `latent_dim`, e.g. one fitted to pi0's rollouts by `rwm-lab train world-model`).
    """

    def __init__(self, actor: Actor, world_model=None, residual: ResidualLQR | None = None):
        self.actor, self.world_model, self.residual = actor, world_model, residual
        self.action_dim = actor.net[-1].out_features // 2
        self.obs_dim = actor.net[0].in_features + (ResidualLQR.DROPPED if residual else 0)
        self.latent_dim = int(getattr(world_model, "latent_dim", self.obs_dim))
        freeze(self.actor)

    @classmethod
    def load(cls, path: str | Path, world_model=None, env=None, device="cpu") -> HumanoidWalkAgent:
        """Load exported safetensors weights (only the actor is used); a residual policy's LQR is
        computed from `env` (a state-obs humanoid `DMCEnv`), which it then needs."""
        _, meta = read_safetensors(path)
        residual = None
        if meta.get("residual_lqr") == "1":
            if env is None or getattr(env, "obs_mode", None) != "state":
                raise ValueError(
                    f"{str(path)!r} is a residual-LQR policy: pass env= (a "
                    "state-obs humanoid DMCEnv) to compute its LQR"
                )
            residual = ResidualLQR.from_metadata(meta, env)
        actor = load_actor(path, device=device)
        return cls(actor, world_model, residual)

    def _need_world_model(self, what: str):
        if self.world_model is None:
            raise NotImplementedError(
                f"HumanoidWalkAgent.{what}: the SAC policy has no encoder or latent dynamics; "
                "pass world_model= (fitted to this policy's rollouts) to use it with RWM"
            )
        return self.world_model

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """Observation -> latent z = e(s), from the attached world model."""
        return self._need_world_model("encode").encode(obs)

    def base_action(self, obs: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """a0 = pi0(s): tanh of the actor's mean, in [-1, 1], or with `residual` the clipped
        LQR(s) + scale * that (z is not used)."""
        if self.residual is None:
            return self.actor.mean_action(obs)
        r = self.actor.mean_action(self.residual.policy_obs(obs))
        a = self.residual.action(obs.detach().cpu().numpy(), r.detach().cpu().numpy())
        return torch.as_tensor(a, dtype=obs.dtype, device=obs.device)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Latent dynamics zhat_{t+1} = F(z_t, a_t), from the attached world model."""
        return self._need_world_model("next").next(z, a)

    def fast_dynamics(self):
        """F in NumPy for one sample, from the attached world model (see rwm_lab.core.fastmlp)."""
        return self._need_world_model("fast_dynamics").fast_dynamics()

    def frozen_modules(self) -> list[nn.Module]:
        """The actor, plus the world model's modules when attached."""
        extra = self.world_model.frozen_modules() if self.world_model is not None else []
        return [self.actor, *extra]


def load_sac_agent(scene, env) -> HumanoidWalkAgent:
    """The scene's SAC policy (`agent.checkpoint`) with the world model fitted to its rollouts
    (`agent.world_model`, read as `lqr.LQRAgent` reads it: features about the standing pose);
    both safetensors, no unpickling. A residual-LQR policy needs a state-obs scene."""
    path = load_checked_path(scene)
    try:
        pi0 = HumanoidWalkAgent.load(path, env=env)
    except Exception as exc:  # any failure to parse the file is the checkpoint's fault
        raise CheckpointError(
            f"scene {scene.name!r}: SAC policy {str(path)!r} cannot be used here "
            f"({type(exc).__name__}: {exc})"
        ) from exc
    if pi0.obs_dim != env.obs_dim or pi0.action_dim != env.action_dim:
        raise CheckpointError(
            f"scene {scene.name!r}: SAC policy {str(path)!r} takes {pi0.obs_dim} observations and "
            f"{pi0.action_dim} actions, the environment has {env.obs_dim}/{env.action_dim}"
        )
    wm = lqr_world_model_agent(scene, env, scene.world_model_path(), "world_model")
    return HumanoidWalkAgent(pi0.actor, wm, pi0.residual)


def sac_base_policy(path, env, checkpoint: str) -> BasePolicy:
    """The SAC policy at `path` alone, on the state obs of `env` (`build_agent(world_model=
    False)`); only a residual-LQR policy acts on the state."""
    agent = HumanoidWalkAgent.load(path, env=env)
    if agent.obs_dim != env.obs_dim:
        raise ValueError(
            f"SAC policy {str(path)!r} takes {agent.obs_dim} observations, the "
            f"scene's state has {env.obs_dim}; accepted: a --residual-lqr policy"
        )

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        return agent.base_action(torch.from_numpy(obs)).numpy()

    scale = agent.residual.scale if agent.residual else None
    entry = {"kind": "sac", "checkpoint": checkpoint, "residual_scale": scale}
    return BasePolicy(policy, None, {"base_policy": entry})
