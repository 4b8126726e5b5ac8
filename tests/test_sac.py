"""SAC's update, the humanoid-walk trainer (checkpoint, resume, export) and the agent loader."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rwm_lab.agents.sac import SAC, Actor, HumanoidWalkAgent, SACConfig, TwinQ
from rwm_lab.agents.train_humanoid_walk import Replay, action_cost, cli


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def _batch(n=64, obs_dim=5, act_dim=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(n, obs_dim, generator=g),
        torch.rand(n, act_dim, generator=g) * 2 - 1,
        torch.randn(n, generator=g),
        torch.randn(n, obs_dim, generator=g),
        torch.full((n,), 0.9),
    )


def test_actor_actions_are_squashed_and_log_probs_match_a_monte_carlo_check():
    actor = Actor(5, 2, 16, -5.0, 2.0)
    obs = torch.randn(4, 5)
    a, logp = actor.sample(obs)
    assert a.shape == (4, 2) and logp.shape == (4,) and a.abs().max() <= 1
    assert actor.mean_action(obs).abs().max() < 1
    # The tanh correction: log pi(a) = log N(u) - sum log(1 - a^2), checked on the naive form.
    mean, log_std = actor(obs)
    u = torch.atanh(a.clamp(-1 + 1e-6, 1 - 1e-6))
    naive = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1)
    naive = naive - torch.log(1 - a.square() + 1e-12).sum(-1)
    torch.testing.assert_close(logp, naive, atol=2e-3, rtol=1e-3)


def test_twin_q_heads_are_independent():
    q = TwinQ(7, 8)
    out = q(torch.randn(3, 5), torch.randn(3, 2))
    assert out.shape == (2, 3)
    assert not torch.allclose(out[0], out[1])


@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
def test_update_lowers_the_critic_loss_on_a_fixed_batch(dtype):
    sac = SAC(5, 2, SACConfig(hidden_dim=32, lr=1e-3, dtype=dtype))
    batch = _batch()
    first = sac.update(*batch)
    for _ in range(150):
        last = sac.update(*batch)
    assert np.isfinite(list(last.values())).all()
    assert last["critic_loss"] < 0.5 * first["critic_loss"]
    assert set(first) >= {"critic_loss", "actor_loss", "alpha", "entropy", "q_mean"}


def test_terminal_transitions_are_not_bootstrapped():
    sac = SAC(5, 2, SACConfig(hidden_dim=16, lr=3e-3))
    obs, act, _, nxt, _ = _batch(32)
    reward, discount = torch.full((32,), 1.0), torch.zeros(32)
    for _ in range(300):
        sac.update(obs, act, reward, nxt, discount)
    assert sac.critic(obs, act).mean().item() == pytest.approx(1.0, abs=0.1)


def test_action_cost_is_thresholded():
    assert action_cost(np.array([0.5, -0.3]), 0.2, 0.5) == 0.0
    assert action_cost(np.array([1.0, -1.5]), 0.2, 0.5) == pytest.approx(0.2 * (0.25 + 1.0))


def test_replay_chunks_and_tail_round_trip(tmp_path):
    rb = Replay(50, 3, 2, chunk=8)
    for i in range(21):
        rb.add(np.full(3, i), np.full(2, -i), float(i), np.full(3, i + 1), 0.99)
    rb.save(tmp_path / "replay", tmp_path / "tail.npz")
    assert sorted(p.name for p in (tmp_path / "replay").iterdir()) == [
        "chunk_00000.npz",
        "chunk_00001.npz",
    ]
    back = Replay(60, 3, 2, chunk=8)
    back.load(tmp_path / "replay", tmp_path / "tail.npz")
    assert back.size == 21 and back.chunks_saved == 2
    np.testing.assert_array_equal(back.reward[:21], np.arange(21))
    np.testing.assert_array_equal(back.next_obs[20], np.full(3, 21))
    o, _, r, n, _ = back.sample(np.random.default_rng(0), 16)
    assert o.shape == (16, 3) and (r <= 20).all() and torch.equal(n[:, 0], o[:, 0] + 1)


def test_trainer_smoke_resume_export_and_agent(tmp_path):
    run = tmp_path / "run"
    assert cli(["--smoke", "--out", str(run)]) == 0
    first = json.loads((run / "latest.json").read_text())["dir"]
    step1 = json.loads((run / first / "state.json").read_text())["step"]
    assert step1 >= 200 and (run / "best.safetensors").exists()
    assert cli(["--resume", "--steps", "400", "--out", str(run)]) == 0
    latest = run / json.loads((run / "latest.json").read_text())["dir"]
    state = json.loads((latest / "state.json").read_text())
    assert state["step"] >= 400 and len(state["evals"]) == 2
    assert state["updates"] == state["step"] - 100  # one update per step after the seed steps
    dest = tmp_path / "humanoid-walk.safetensors"
    assert cli(["--export-only", "--out", str(run), "--export-to", str(dest)]) == 0
    manifest = json.loads(dest.with_suffix(".json").read_text())
    for key in ("command", "seed", "env_steps", "agent_steps", "wall_time_s", "update_ms_mean",
                "learning_curve", "evaluation", "pi0_frac_abs_action_above_0.95"):  # fmt: skip
        assert key in manifest
    assert len(manifest["learning_curve"]) == 2
    assert {"mean_upright_frac", "mean_forward_speed"} <= set(manifest["evaluation"])

    agent = HumanoidWalkAgent.load(dest)
    assert agent.action_dim == 21 and agent.obs_dim == 67
    obs = torch.randn(3, 67)
    a0 = agent.base_action(obs, None)
    torch.testing.assert_close(a0, agent.base_action(obs, None))  # deterministic
    assert a0.shape == (3, 21) and a0.abs().max() <= 1
    assert all(not p.requires_grad for m in agent.frozen_modules() for p in m.parameters())
    with pytest.raises(NotImplementedError, match="world_model"):
        agent.encode(obs)
    assert np.isfinite(SAC.from_checkpoint(dest).update(*_batch(8, 67, 21))["critic_loss"])
