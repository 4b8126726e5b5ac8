"""The point mass's agent: a PD reaching controller as pi0 and a linear forward model F.

The PD action is capped in norm (`max_action`, the scene's `agent.max_action`): a reach starts
with a push of that size straight at the target, and the PD law takes over near it. The cap
keeps the base action inside the action bound, so that any correction a perturbation of
its direction needs (a rotation's exact cancellation `R^-1 a0` has the norm of `a0`) is
available to the controller at every step, the reach's onset included.

`z = s` (no encoder). F is `z' = A z + B a + c`, fitted by least squares to the PD
controller's unperturbed trajectories with exploration noise on the action (so that B is
identifiable). The fit is deterministic and takes well under a second.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import nn

from rwm_lab.agents.base import FrozenAgent, freeze
from rwm_lab.envs.perturbed import PerturbedEnv
from rwm_lab.envs.pointmass import GEAR, PointMassReach


def pd_action(obs: np.ndarray | torch.Tensor, kp: float, kd: float, max_action: float = 0.0):
    """Observation (pos, vel, goal - pos) -> action driving the puck to the goal, its norm
    capped at `max_action` (0: uncapped)."""
    a = (kp * obs[..., 4:6] - kd * obs[..., 2:4]) / GEAR
    if not max_action:
        return a
    if isinstance(a, torch.Tensor):
        norm = torch.linalg.vector_norm(a, dim=-1, keepdim=True)
        return a * torch.clamp(max_action / norm.clamp_min(1e-12), max=1.0)
    norm = np.linalg.norm(a, axis=-1, keepdims=True)
    return a * np.minimum(1.0, max_action / np.maximum(norm, 1e-12))


def collect_transitions(
    kp: float,
    kd: float,
    steps: int,
    noise: float,
    seed: int,
    max_action: float = 0.0,
    **env_kwargs,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unperturbed PD rollouts with Gaussian action noise -> (z, a, z') arrays."""
    env = PerturbedEnv(PointMassReach(seed=seed, **env_kwargs))  # no perturbation: the nominal body
    rng = np.random.default_rng(seed)
    obs = env.reset()
    zs, acts, nexts = [], [], []
    for _ in range(steps):
        a = pd_action(obs, kp, kd, max_action) + noise * rng.standard_normal(2)
        nxt, _, done, info = env.step(a)
        zs.append(obs)
        acts.append(a)
        nexts.append(info.get("model_obs", nxt))
        obs = env.reset() if done else nxt
    return np.array(zs), np.array(acts), np.array(nexts)


FIT_NOISE = 0.3
"""Standard deviation of the exploration noise on the action in F's fitting rollouts."""


@functools.lru_cache(maxsize=8)
def _fit_rollouts(
    kp: float,
    kd: float,
    steps: int,
    seed: int,
    trial_steps: int,
    target_radius: float,
    max_action: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The noisy PD rollouts F is fitted to (cached; callers must not modify them)."""
    return collect_transitions(
        kp,
        kd,
        steps,
        noise=FIT_NOISE,
        seed=seed,
        max_action=max_action,
        trial_steps=trial_steps,
        target_radius=target_radius,
    )


@functools.lru_cache(maxsize=8)
def fit_linear_dynamics(
    kp: float,
    kd: float,
    steps: int,
    seed: int,
    trial_steps: int,
    target_radius: float,
    max_action: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares (A, B, c) of z' = A z + B a + c on noisy PD rollouts (cached)."""
    z, a, z1 = _fit_rollouts(kp, kd, steps, seed, trial_steps, target_radius, max_action)
    X = np.concatenate([z, a, np.ones((len(z), 1))], axis=1).astype(np.float64)
    W, *_ = np.linalg.lstsq(X, z1.astype(np.float64), rcond=None)
    d = z.shape[1]
    return W[:d].T.copy(), W[d : d + 2].T.copy(), W[-1].copy()


def latent_statistics(
    kp: float,
    kd: float,
    steps: int,
    seed: int,
    trial_steps: int,
    target_radius: float,
    max_action: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and standard deviation of z over F's fitting rollouts (the base
    policy's unperturbed movements): what `controller.input_norm = "standardise"` uses."""
    z = _fit_rollouts(kp, kd, steps, seed, trial_steps, target_radius, max_action)[0]
    z = z.astype(np.float64)
    return z.mean(axis=0), np.maximum(z.std(axis=0), 1e-8)


class LinearDynamics(nn.Module):
    """F(z, a) = A z + B a + c."""

    def __init__(self, A: np.ndarray, B: np.ndarray, c: np.ndarray):
        super().__init__()
        self.A = nn.Parameter(torch.tensor(A, dtype=torch.float32))
        self.B = nn.Parameter(torch.tensor(B, dtype=torch.float32))
        self.c = nn.Parameter(torch.tensor(c, dtype=torch.float32))

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return z @ self.A.T + a @ self.B.T + self.c


class PointMassAgent(FrozenAgent):
    """PD base policy (its norm capped at `max_action`), identity encoder, fitted linear F (all
    frozen)."""

    def __init__(
        self,
        kp: float,
        kd: float,
        fit_steps: int,
        seed: int,
        trial_steps: int,
        target_radius: float,
        max_action: float = 0.0,
    ):
        self.kp, self.kd, self.max_action = kp, kd, max_action
        self.latent_dim, self.action_dim = PointMassReach.obs_dim, PointMassReach.action_dim
        A, B, c = fit_linear_dynamics(
            kp, kd, fit_steps, seed, trial_steps, target_radius, max_action
        )
        self.dynamics = LinearDynamics(A, B, c)
        freeze(self.dynamics)
        self.latent_stats = latent_statistics(
            kp, kd, fit_steps, seed, trial_steps, target_radius, max_action
        )
        """(mean, std) of z over F's fitting rollouts: pi_c's input standardisation."""

    @property
    def action_jacobian(self) -> torch.Tensor:
        """dF/da (constant for a linear F): lets the session skip autograd."""
        return self.dynamics.B

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return obs

    def base_action(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return pd_action(obs, self.kp, self.kd, self.max_action)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.dynamics(z, a)

    def frozen_modules(self) -> list[nn.Module]:
        return [self.dynamics]
