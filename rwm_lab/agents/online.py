"""The paper's baseline: the pre-trained TD-MPC2 agent keeps training online under the
perturbation (model, Q and policy), acting with its policy prior's mean (no MPPI planning).

One gradient update per agent step, on a replay of its own experience since deployment (the
pre-training buffer is not shipped), with the pre-training reward (task reward minus the
thresholded action cost), so the only change is that the world keeps changing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from torch import nn

from rwm_lab.agents.tdmpc2 import TDMPC2, TDMPC2Agent
from rwm_lab.core.replay import Replay, action_cost


class OnlineTDMPC2Agent(TDMPC2Agent):
    """TDMPC2Agent's encode / base_action / next, not frozen, plus `observe(...)`: the session
    calls it after every step."""

    def __init__(
        self,
        path: str | Path,
        episode_steps: int = 500,
        capacity_episodes: int = 40,
        batch_size: int = 128,
        warmup_steps: int = 64,
        seed: int = 0,
    ):
        self.learner = TDMPC2.from_checkpoint(path)
        m = self.learner.model  # TDMPC2Agent.__init__ would freeze it: set the fields here
        self.model, self.cfg = m, self.learner.cfg
        self.latent_dim, self.action_dim = m.latent_dim, m.action_dim
        self.replay = Replay(capacity_episodes, episode_steps, m.obs_dim, m.action_dim)
        self.batch_size, self.warmup_steps = batch_size, warmup_steps
        self.rng = np.random.default_rng(seed)
        self._started = False
        self.updates = 0

    def frozen_modules(self) -> list[nn.Module]:
        return []  # nothing is frozen: this is the learning baseline

    def observe(
        self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool
    ) -> None:
        """Store the transition (its own action; it never sees the perturbation) and update."""
        if not self._started:
            self.replay.start_episode(obs)
            self._started = True
        self.replay.add(action, reward - action_cost(action, 0.2, 0.5), next_obs)
        if done:
            self._started = False
        if self.replay.num_steps() >= self.warmup_steps:
            obs_b, act_b, rew_b = self.replay.sample(
                self.rng, self.batch_size, self.learner.cfg.horizon
            )
            self.learner.update(obs_b, act_b, rew_b)
            self.model.eval()
            self.updates += 1
