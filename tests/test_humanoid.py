"""humanoid-stand: the world-model fit, the LQR agent through the Session, falls (issue 5)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from rwm_lab.agents import fit_world_model as fwm
from rwm_lab.agents import lqr
from rwm_lab.envs.dmc import DMCEnv
from rwm_lab.loop import CheckpointError, Session
from rwm_lab.scene import load_scene

TINY = ["--steps", "240", "--episode-steps", "60", "--epochs", "2", "--hidden-dim", "32",
        "--latent-dim", "16", "--batch-size", "32", "--quiet"]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, str]:
    """Tiny world models of both latents, fitted by the CLI."""
    out = {}
    for latent in fwm.LATENTS:
        path = tmp_path_factory.mktemp(latent) / "wm.safetensors"
        assert fwm.cli(["humanoid-stand", "--latent", latent, "--out", str(path), *TINY]) == 0
        out[latent] = str(path)
    return out


def _scene(checkpoint: str, **perturbation):
    scene = load_scene("humanoid-stand").replace("agent", checkpoint=checkpoint)
    return scene.replace("perturbation", **perturbation) if perturbation else scene


@pytest.mark.parametrize("latent", fwm.LATENTS)
def test_fit_writes_a_loadable_checkpoint_and_manifest(checkpoints, latent) -> None:
    model, meta = fwm.load_world_model(checkpoints[latent])
    assert meta["kind"] == latent == model.kind
    manifest = json.loads(Path(checkpoints[latent]).with_suffix(".json").read_text())
    assert manifest["command"][:3] == ["rwm-lab", "train", "world-model"]
    assert manifest["agent_steps"] == 240 and manifest["seed"] == 0
    for key in ("mse_1", "nmse_1", "mse_3", "nmse_3"):
        assert np.isfinite(manifest["validation"][key])
    assert manifest["wall_time_s"]["fit"] >= 0
    z = model.encode(torch.zeros(3, model.feature_dim))
    assert model.next(z, torch.zeros(3, model.action_dim)).shape == (3, model.latent_dim)
    if latent == "learned":  # SimNorm: each group of 8 sums to 1
        torch.testing.assert_close(z.view(3, -1, 8).sum(-1), torch.ones(3, z.shape[1] // 8))


@pytest.mark.parametrize("controller", ["none", "rwm", "jacobian"])
def test_lqr_agent_through_the_session_records_head_height(checkpoints, controller) -> None:
    session = Session(_scene(checkpoints["state"]), controller=controller, seed=0)
    records = []
    session.run(15, sinks=[records.append])
    assert len(records) == 15
    # A tiny model may well topple it: check what is recorded, not how well it stands.
    assert all(isinstance(r.task["head_height"], float) for r in records)
    assert records[0].task["head_height"] > 1.4 and records[0].task["fell"] is False
    assert all(r.task["fell"] == (r.done and r.task["head_height"] < 0.8) for r in records)
    assert records[0].perturbation_on and records[0].gains.max() < 0.71  # the default: weakened
    assert records[-1].z.shape == (session.agent.latent_dim,)
    assert np.all(np.isfinite([r.latent_error for r in records]))
    if controller != "none":
        assert np.abs(records[-1].ac).max() > 0


def test_learned_latent_agent_runs(checkpoints) -> None:
    session = Session(_scene(checkpoints["learned"]), controller="rwm", seed=1)
    records = []
    session.run(5, sinks=[records.append])
    assert records[-1].z.shape == (16,) and np.isfinite(records[-1].latent_error)


def test_a_fall_ends_the_episode_with_fell(checkpoints) -> None:
    session = Session(_scene(checkpoints["state"], mode="off"), controller="none", seed=0)
    session.submit("set_gains", gains=[0.0] * len(session.env.actuator_names))  # limp
    for _ in range(100):
        record = session.step()
        if record.done:
            break
    assert record.done and record.task["fell"] is True and "fell" in record.events
    assert record.task["head_height"] < 0.8 and record.episode_return is not None
    after = session.step()  # a new episode, standing again
    assert after.episode == record.episode + 1 and after.episode_step == 0
    assert after.task["fell"] is False and after.task["head_height"] > 1.4


def test_missing_checkpoint_tells_how_to_create_it(tmp_path) -> None:
    scene = _scene(str(tmp_path / "nothing.safetensors"))
    with pytest.raises(CheckpointError, match="rwm-lab train world-model humanoid-stand"):
        Session(scene, controller="none")


def test_unreadable_checkpoint_is_a_checkpoint_error(tmp_path) -> None:
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot be read"):
        Session(_scene(str(bad)), controller="none")


def test_frozen_world_model_is_unchanged_by_adaptation(checkpoints) -> None:
    session = Session(_scene(checkpoints["state"]), controller="rwm", seed=2)
    before = {k: v.clone() for k, v in session.agent.model.state_dict().items()}
    session.run(10)
    for k, v in session.agent.model.state_dict().items():
        torch.testing.assert_close(v, before[k], rtol=0, atol=0)
    assert not any(p.requires_grad for p in session.agent.model.parameters())


def test_standing_initial_state_hook_never_calls_reset() -> None:
    env = DMCEnv("humanoid", "stand", obs_mode="state", initial_state=lqr.standing_initial_state)
    a = env.reset(seed=3)
    assert env.head_height() > 1.4
    np.testing.assert_array_equal(a, env.reset(seed=3))
    assert not np.array_equal(a, env.reset(seed=4))

    def no_reset(*args, **kwargs):
        raise AssertionError("the hook must not call env.reset")

    env.reset = no_reset
    lqr.standing_initial_state(env, 5)  # must set the state by itself
    assert env.physics.head_height() > 1.4


def test_features_ignore_position_and_heading() -> None:
    env = DMCEnv("humanoid", "stand", obs_mode="state")
    c = lqr.compute_standing_lqr(env)
    obs = lqr.reset_to_standing(env, 0, c.q_ref).astype(np.float64)
    moved = obs.copy()
    moved[:2] += (2.0, -1.0)
    moved[3:7] = lqr._quat_mul(lqr._yaw_quat(np.array(1.0)), obs[3:7])
    moved[28:31] = lqr._rotate_z(obs[28:31], np.array(1.0))
    np.testing.assert_allclose(lqr.state_features(c, moved), lqr.state_features(c, obs),
                               atol=1e-6)  # float32 observations
    assert lqr.state_features(c, obs).shape == (2 * env.model.nv - 2,)


def test_lqr_cache_matches_a_fresh_computation() -> None:
    env = DMCEnv("humanoid", "stand", obs_mode="state")
    cached = lqr.compute_standing_lqr(env)
    fresh = lqr._compute_standing_lqr(env, env.model, lqr.LQRWeights(),
                                      round(env.control_dt / env.model.opt.timestep))
    np.testing.assert_array_equal(cached.K, fresh.K)
    assert lqr.compute_standing_lqr(env) is cached
