"""SAC's update, the humanoid-walk trainer (checkpoint, resume, export) and the agent loader."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.sac import (
    Actor,
    HumanoidWalkAgent,
    ResidualLQR,
    ResidualLQREnv,
    SACConfig,
)
from rwm_lab.envs.dmc import DMCEnv
from rwm_lab.training.humanoid_walk import Replay, action_cost, cli
from rwm_lab.training.sac import SAC, TwinQ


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


def test_critic_warmup_update_leaves_the_policy_and_temperature_alone():
    sac = SAC(5, 2, SACConfig(hidden_dim=16))
    actor = {k: v.clone() for k, v in sac.actor.state_dict().items()}
    alpha, target = sac.log_alpha.item(), sac.target_critic.weights[0].clone()
    metrics = sac.update(*_batch(), actor=False)
    assert set(metrics) == {"critic_loss", "q_mean"}
    for k, v in sac.actor.state_dict().items():
        torch.testing.assert_close(v, actor[k], rtol=0, atol=0)
    assert sac.log_alpha.item() == alpha
    assert not torch.equal(sac.target_critic.weights[0], target)  # the targets still track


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
    assert (tmp_path / "humanoid-walk-learning-curve.png").stat().st_size > 10_000
    assert {"mean_upright_frac", "mean_forward_speed"} <= set(manifest["evaluation"])

    latest_dest = tmp_path / "latest.safetensors"  # the last checkpoint's weights, not the best
    assert cli(["--export-only", "--out", str(run), "--export-to", str(latest_dest),
                "--export-which", "latest"]) == 0  # fmt: skip
    assert json.loads(latest_dest.with_suffix(".json").read_text())["which"] == "latest"
    assert HumanoidWalkAgent.load(latest_dest).action_dim == 21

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


def _state_env() -> DMCEnv:
    return DMCEnv("humanoid", "walk", obs_mode="state")


def test_residual_action_is_the_clipped_sum_of_lqr_and_the_scaled_residual():
    env = _state_env()
    lqr = compute_standing_lqr(env)
    res = ResidualLQR(lqr, 0.5)
    obs = env.reset(seed=0)
    r = np.random.default_rng(0).uniform(-1, 1, 21)
    np.testing.assert_allclose(res.action(obs, r), np.clip(lqr.act(obs) + 0.5 * r, -2, 2))
    np.testing.assert_allclose(res.action(obs, np.zeros(21)), lqr.act(obs))
    assert np.abs(res.action(obs, np.full(21, 1e3))).max() == 2.0  # clipped to the bound
    np.testing.assert_array_equal(res.policy_obs(obs), obs[2:])  # no root x, y
    with pytest.raises(ValueError, match="scale must be > 0"):
        ResidualLQR(lqr, 0.0)


def test_residual_env_executes_lqr_plus_residual():
    wrapped, plain = (
        ResidualLQREnv(_state_env(), ResidualLQR(compute_standing_lqr(_state_env()), 0.5)),
        _state_env(),
    )
    assert wrapped.obs_dim == plain.obs_dim - 2 == 53 and wrapped.action_dim == 21
    obs, state = wrapped.reset(seed=1), plain.reset(seed=1)
    np.testing.assert_array_equal(obs, state[2:])
    r = np.full(21, 0.3)
    nxt, *_ = wrapped.step(r)
    expect, *_ = plain.step(wrapped.residual.action(state, r))
    np.testing.assert_array_equal(nxt, expect[2:])
    with pytest.raises(ValueError, match="obs_mode='state'"):
        ResidualLQREnv(DMCEnv("humanoid", "walk"), wrapped.residual)


def test_residual_trainer_exports_a_policy_the_agent_rebuilds(tmp_path):
    run, dest = tmp_path / "run", tmp_path / "walk.safetensors"
    assert cli(["--smoke", "--residual-lqr", "--residual-scale", "0.4", "--steps", "120",
                "--pose-noise", "0.02", "--critic-warmup", "10", "--out", str(run),
                "--export-to", str(dest)]) == 0  # fmt: skip
    manifest = json.loads(dest.with_suffix(".json").read_text())
    assert manifest["residual_lqr"] is True and manifest["residual_scale"] == 0.4
    # The mean residual starts at 0: the untrained policy is the LQR stand, upright throughout.
    assert manifest["learning_curve"][0]["mean_upright_frac"] == 1.0
    with pytest.raises(ValueError, match="pass env="):
        HumanoidWalkAgent.load(dest)
    env = _state_env()
    agent = HumanoidWalkAgent.load(dest, env=env)
    assert agent.obs_dim == 55 and agent.residual.scale == 0.4
    obs = env.reset(seed=2)
    r = agent.actor.mean_action(torch.from_numpy(obs[2:])).numpy()
    np.testing.assert_allclose(
        agent.base_action(torch.from_numpy(obs)).numpy(),
        agent.residual.action(obs, r),
        rtol=1e-6,
        atol=1e-6,
    )
    with pytest.raises(NotImplementedError, match="world_model"):
        agent.fast_dynamics()
