"""TD-MPC2 world model, its update, the walker trainer and the shipped-agent loader."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rwm_lab.agents.tdmpc2 import TDMPC2, TDMPC2Agent, TDMPC2Config
from rwm_lab.core.world_model import (
    NUM_BINS,
    SimNorm,
    WorldModel,
    soft_ce,
    symexp,
    symlog,
    two_hot,
    two_hot_inv,
)
from rwm_lab.training.walker import Replay, action_cost, cli

SMALL = {"latent_dim": 16, "hidden_dim": 32, "enc_dim": 32}


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def test_simnorm_groups_sum_to_one():
    x = torch.randn(5, 3, 32)
    y = SimNorm(8)(x)
    assert y.shape == x.shape
    groups = y.view(5, 3, 4, 8)
    torch.testing.assert_close(groups.sum(-1), torch.ones(5, 3, 4))
    assert (y >= 0).all()


def test_symlog_symexp_inverse():
    x = torch.tensor([-1e4, -3.0, -1e-3, 0.0, 0.5, 7.0, 2e3])
    torch.testing.assert_close(symexp(symlog(x)), x, rtol=1e-5, atol=1e-6)
    assert symlog(torch.tensor(1.0)) == pytest.approx(np.log(2.0))


def test_two_hot_round_trip():
    x = torch.tensor([[-500.0], [-2.5], [0.0], [0.3], [1.9], [40.0], [1000.0]])
    th = two_hot(x)
    assert th.shape == (7, NUM_BINS)
    torch.testing.assert_close(th.sum(-1), torch.ones(7))
    assert ((th > 0).sum(-1) <= 2).all()
    torch.testing.assert_close(two_hot_inv(torch.log(th)), x, rtol=1e-4, atol=1e-4)


def test_soft_ce_is_smallest_at_the_target():
    target = torch.tensor([[1.5]])
    good = torch.log(two_hot(target) + 1e-9)
    bad = torch.log(two_hot(torch.tensor([[-3.0]])) + 1e-9)
    assert soft_ce(good, target) < soft_ce(bad, target)


def test_world_model_shapes_and_ranges():
    m = WorldModel(24, 6, num_q=3, **SMALL)
    obs, a = torch.randn(7, 24), torch.rand(7, 6) * 2 - 1
    z = m.encode(obs)
    assert z.shape == (7, 16)
    torch.testing.assert_close(z.view(7, 2, 8).sum(-1), torch.ones(7, 2))
    assert m.next(z, a).shape == (7, 16)
    assert m.reward(z, a).shape == (7, NUM_BINS)
    assert m.Q_logits(z, a).shape == (3, 7, NUM_BINS)
    assert m.Q(z, a, "min").shape == (7, 1)
    mean, action, log_prob, entropy = m.pi(z)
    assert mean.shape == action.shape == (7, 6) and log_prob.shape == entropy.shape == (7, 1)
    assert action.abs().max() <= 1.0 and m.pi_mean(z).abs().max() <= 1.0
    assert m.encode(obs[0]).shape == (16,)  # no batch dimension
    with pytest.raises(ValueError):
        WorldModel(24, 6, latent_dim=12)


def test_discount_heuristic():
    assert TDMPC2Config(episode_length=500).discount == pytest.approx(0.99)
    assert TDMPC2Config(episode_length=10).discount == pytest.approx(0.95)
    with pytest.raises(ValueError):
        TDMPC2Config(dtype="fp16")


def _fixed_batch(batch=32, horizon=3):
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(horizon + 1, batch, 24, generator=g)
    action = torch.rand(horizon, batch, 6, generator=g) * 2 - 1
    reward = obs[:-1, :, :1].abs() + action[..., :1]  # learnable from (z, a)
    return obs, action, reward


@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
def test_updates_lower_the_losses_on_a_fixed_batch(dtype):
    learner = TDMPC2(24, 6, TDMPC2Config(dtype=dtype, lr=3e-3, **SMALL))
    batch = _fixed_batch()
    first = learner.update(*batch)
    for _ in range(60):
        last = learner.update(*batch)
    assert last["reward_loss"] < 0.7 * first["reward_loss"]
    assert last["value_loss"] < first["value_loss"]
    assert last["total_loss"] < first["total_loss"]
    assert all(np.isfinite(v) for v in last.values())


def test_target_q_follows_online_q_by_polyak():
    m = WorldModel(24, 6, **SMALL)
    with torch.no_grad():
        for p in m._Qs.parameters():
            p.add_(1.0)
    before = [p.clone() for p in m._target_Qs.parameters()]
    m.soft_update_target_Q(0.01)
    for b, t, q in zip(before, m._target_Qs.parameters(), m._Qs.parameters()):
        torch.testing.assert_close(t, 0.99 * b + 0.01 * q)


def test_action_cost_is_thresholded():
    assert action_cost(np.array([0.5, -0.4, 0.0]), 0.2, 0.5) == 0.0
    assert action_cost(np.array([1.0, -1.5]), 0.2, 0.5) == pytest.approx(0.2 * (0.25 + 1.0))


def test_replay_samples_consecutive_steps_within_an_episode():
    replay = Replay(3, 10, 1, 1)
    for ep in range(4):  # wraps: episode 3 overwrites episode 0
        replay.start_episode(np.array([100.0 * ep]))
        for t in range(10 if ep < 3 else 5):
            replay.add(np.array([t]), float(t), np.array([100.0 * ep + t + 1]))
    obs, act, rew = replay.sample(np.random.default_rng(0), 256, 3)
    assert obs.shape == (4, 256, 1) and act.shape == (3, 256, 1) and rew.shape == (3, 256, 1)
    torch.testing.assert_close(obs[1:] - obs[:-1], torch.ones(3, 256, 1))
    torch.testing.assert_close(obs[:-1] % 100, act)  # action t follows obs t
    assert obs.max() <= 305 and replay.num_steps() == 25


def test_trainer_smoke_resume_export_and_agent(tmp_path):
    run = tmp_path / "run"
    assert cli(["--smoke", "--dtype", "fp32", "--out", str(run)]) == 0
    first = json.loads((run / "latest.json").read_text())["dir"]
    assert first.endswith("500") and (run / "best.safetensors").exists()
    assert cli(["--resume", "--steps", "1000", "--out", str(run)]) == 0
    state = json.loads(
        (run / json.loads((run / "latest.json").read_text())["dir"] / "state.json").read_text()
    )
    assert state["step"] == 1000 and state["episode"] == 2 and len(state["evals"]) == 2
    dest = tmp_path / "walker.safetensors"
    assert cli(["--export-only", "--out", str(run), "--export-to", str(dest)]) == 0
    manifest = json.loads(dest.with_suffix(".json").read_text())
    for key in (
        "command",
        "seed",
        "env_steps",
        "agent_steps",
        "wall_time_s",
        "update_ms_mean",
        "model_config",
        "evaluation",
        "pi0_frac_abs_action_above_0.95",
    ):
        assert key in manifest
    agent = TDMPC2Agent.load(dest)
    assert agent.latent_dim == 16 and agent.action_dim == 6
    obs = torch.randn(3, 24)
    z = agent.encode(obs)
    a0 = agent.base_action(obs, z)
    torch.testing.assert_close(a0, agent.base_action(obs, z))  # deterministic
    a = a0.clone().requires_grad_(True)
    agent.next(z, a).square().sum().backward()  # differentiable w.r.t. the action only
    assert a.grad is not None and a.grad.abs().sum() > 0
    assert all(not p.requires_grad for m in agent.frozen_modules() for p in m.parameters())
    learner = TDMPC2.from_checkpoint(dest)  # the online baseline keeps training it
    assert np.isfinite(learner.update(*_fixed_batch())["total_loss"])
