"""A walking pi0 distilled from the MPPI planner (`rwm-lab train humanoid-walk --dagger`).

`BCPolicy` maps the humanoid's state obs [qpos, qvel] (without the root's x, y, which the
planner's cost does not read either) to an action within the bound: an ELU MLP on normalised
inputs, `bound * tanh` on its output. `BCAgent` is the `Agent` protocol: `base_action` is the
policy, the encoder and the latent dynamics are a fitted humanoid world model's, as for the
planner it imitates (`mppi.MPPIAgent`). Weights are safetensors with the sizes in the metadata.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from rwm_lab.agents.base import BasePolicy, FrozenAgent, freeze
from rwm_lab.agents.checkpoint import CheckpointError, load_checked_path, read_safetensors
from rwm_lab.agents.lqr import LQRAgent, lqr_world_model_agent

DROPPED = 2
"""The state obs' first entries the policy does not see: the root's x, y."""


class BCPolicy(nn.Module):
    """(nq + nv,) state obs -> (nu,) action in [-bound, bound]."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...], bound: float):
        super().__init__()
        self.obs_dim, self.action_dim, self.hidden, self.bound = obs_dim, action_dim, hidden, bound
        layers: list[nn.Module] = []
        width = obs_dim - DROPPED
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ELU()]
            width = h
        self.net = nn.Sequential(*layers, nn.Linear(width, action_dim))
        self.register_buffer("obs_mean", torch.zeros(obs_dim - DROPPED))
        self.register_buffer("obs_std", torch.ones(obs_dim - DROPPED))

    def set_normaliser(self, obs: torch.Tensor) -> None:
        """The input normalisation from (N, obs_dim) observations."""
        x = obs[:, DROPPED:]
        self.obs_mean.copy_(x.mean(0))
        self.obs_std.copy_(x.std(0).clamp_min(1e-3))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs[..., DROPPED:] - self.obs_mean) / self.obs_std
        return self.bound * torch.tanh(self.net(x))

    def export(self, path: str | Path, extra: dict[str, str] | None = None) -> None:
        meta = {
            "kind": "bc",
            "obs_dim": str(self.obs_dim),
            "action_dim": str(self.action_dim),
            "hidden": ",".join(map(str, self.hidden)),
            "bound": repr(self.bound),
            **(extra or {}),
        }
        weights = {k: v.detach().contiguous() for k, v in self.state_dict().items()}
        save_file(weights, str(path), metadata=meta)

    @classmethod
    def load(cls, path: str | Path) -> BCPolicy:
        weights, meta = read_safetensors(path)
        if meta.get("kind") != "bc":
            raise ValueError(f"not a distilled policy (metadata kind={meta.get('kind')!r})")
        hidden = tuple(int(h) for h in meta["hidden"].split(",") if h)
        policy = cls(int(meta["obs_dim"]), int(meta["action_dim"]), hidden, float(meta["bound"]))
        policy.load_state_dict(weights)
        return policy


class BCAgent(FrozenAgent):
    """The `Agent` protocol for the humanoid with a distilled pi0: `base_action` is the policy
    on the observed state (z is not used); `encode`, `next` and the rest are the world model's."""

    def __init__(self, policy: BCPolicy, world_model: LQRAgent):
        self.policy, self.world_model = policy, world_model
        freeze(policy)
        self.latent_dim, self.action_dim = world_model.latent_dim, world_model.action_dim
        self.action_jacobian = world_model.action_jacobian

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.world_model.encode(obs)

    def base_action(self, obs: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        with torch.no_grad():
            return self.policy(obs.float()).to(obs.dtype)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.world_model.next(z, a)

    def fast_dynamics(self):
        return self.world_model.fast_dynamics()

    def frozen_modules(self) -> list[nn.Module]:
        return [self.policy, *self.world_model.frozen_modules()]


def load_bc_agent(scene, env) -> BCAgent:
    """The scene's distilled policy (`agent.checkpoint`) with the world model at
    `agent.world_model`; both safetensors, no unpickling."""
    path = load_checked_path(scene)
    try:
        policy = BCPolicy.load(path)
    except Exception as exc:  # any failure to parse the file is the checkpoint's fault
        raise CheckpointError(
            f"scene {scene.name!r}: distilled policy {str(path)!r} cannot be used here "
            f"({type(exc).__name__}: {exc}); re-train it with `rwm-lab train humanoid-walk "
            "--dagger`"
        ) from exc
    if policy.obs_dim != env.obs_dim or policy.action_dim != env.action_dim:
        raise CheckpointError(
            f"scene {scene.name!r}: distilled policy {str(path)!r} takes {policy.obs_dim} "
            f"observations and {policy.action_dim} actions, the environment has "
            f"{env.obs_dim}/{env.action_dim}"
        )
    wm = lqr_world_model_agent(scene, env, scene.world_model_path(), "world_model")
    return BCAgent(policy, wm)


def bc_base_policy(path, checkpoint: str) -> BasePolicy:
    """The distilled policy at `path` alone, on NumPy states (`build_agent(world_model=False)`)."""
    bc = BCPolicy.load(path)

    @torch.no_grad()
    def distilled(obs: np.ndarray) -> np.ndarray:
        return bc(torch.from_numpy(obs).float()).numpy().astype(np.float64)

    return BasePolicy(distilled, None, {"base_policy": {"kind": "bc", "checkpoint": checkpoint}})
