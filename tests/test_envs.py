"""The lab's dm_control step is dm_control's own, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from rwm_lab.envs.dmc import DMCEnv, flatten_observation


def _reference_step(env: DMCEnv, action: np.ndarray):
    """What `DMCEnv.step` did with `Environment.step` called `action_repeat` times."""
    action = np.clip(np.asarray(action, dtype=np.float64), -env.action_bound, env.action_bound)
    reward = 0.0
    for _ in range(env.action_repeat):
        ts = env._env.step(action)
        reward += float(ts.reward or 0.0)
        if ts.last():
            break
    return flatten_observation(ts.observation), reward, bool(ts.last())


@pytest.mark.parametrize(
    ("domain", "task", "steps"), [("walker", "walk", 1100), ("humanoid", "stand", 300)]
)
def test_the_fast_step_is_dm_controls_step(domain, task, steps):
    fast, ref = DMCEnv(domain, task, seed=3), DMCEnv(domain, task, seed=3)
    assert np.array_equal(fast.reset(seed=5), ref.reset(seed=5))
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(steps):
        a = rng.uniform(-2.5, 2.5, fast.action_dim)  # beyond the bound too: both clip
        obs, reward, done, _ = fast.step(a)
        obs_r, reward_r, done_r = _reference_step(ref, a)
        assert np.array_equal(obs, obs_r) and reward == reward_r and done == done_r
        if done:
            ends += 1
            assert np.array_equal(fast.reset(), ref.reset())
    assert ends == steps // fast.episode_steps  # the time limit ends each episode
