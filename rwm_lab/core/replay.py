"""Episode replay for TD-MPC2-style training (pre-training and the online baseline), and the
paper's thresholded action cost."""

from __future__ import annotations

import numpy as np
import torch


def action_cost(a: np.ndarray, lam: float, c: float) -> float:
    """lambda * sum_i max(0, |a_i| - c)^2."""
    return float(lam * np.sum(np.maximum(0.0, np.abs(a) - c) ** 2))


class Replay:
    """Whole episodes in numpy arrays; samples length-(H+1) subsequences within an episode."""

    def __init__(self, episodes: int, length: int, obs_dim: int, action_dim: int):
        self.obs = np.zeros((episodes, length + 1, obs_dim), np.float32)
        self.action = np.zeros((episodes, length, action_dim), np.float32)
        self.reward = np.zeros((episodes, length), np.float32)
        self.length = np.zeros(episodes, np.int64)
        self.started = 0

    def start_episode(self, obs: np.ndarray) -> None:
        """Begin an episode at `obs` (overwrites the oldest when full)."""
        ep = self.started % len(self.length)
        self.length[ep], self.obs[ep, 0] = 0, obs
        self.started += 1

    def add(self, action: np.ndarray, reward: float, next_obs: np.ndarray) -> None:
        """Append one transition to the current episode."""
        ep = (self.started - 1) % len(self.length)
        t = self.length[ep]
        self.action[ep, t], self.reward[ep, t], self.obs[ep, t + 1] = action, reward, next_obs
        self.length[ep] = t + 1

    def sample(self, rng: np.random.Generator, batch: int, horizon: int):
        """(H+1, B, obs), (H, B, act), (H, B, 1) float32 tensors."""
        starts = np.maximum(self.length - horizon + 1, 0).astype(np.float64)
        eps = rng.choice(len(starts), size=batch, p=starts / starts.sum())
        t0 = (rng.random(batch) * starts[eps]).astype(np.int64)
        idx = t0[:, None] + np.arange(horizon + 1)
        obs = self.obs[eps[:, None], idx].swapaxes(0, 1)
        act = self.action[eps[:, None], idx[:, :-1]].swapaxes(0, 1)
        rew = self.reward[eps[:, None], idx[:, :-1]].swapaxes(0, 1)[..., None]
        return tuple(torch.from_numpy(np.ascontiguousarray(x)) for x in (obs, act, rew))

    def num_steps(self) -> int:
        """Transitions held."""
        return int(self.length.sum())

    def arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for `np.savez`."""
        n = min(self.started, len(self.length))
        return {
            "obs": self.obs[:n],
            "action": self.action[:n],
            "reward": self.reward[:n],
            "length": self.length[:n],
            "started": np.array(self.started),
        }

    def load_arrays(self, d) -> None:
        """Inverse of `arrays`."""
        n = len(d["length"])
        self.obs[:n], self.action[:n], self.reward[:n] = d["obs"], d["action"], d["reward"]
        self.length[:n], self.started = d["length"], int(d["started"])
