"""humanoid-stand: the world-model fit, the LQR agent through the Session, falls."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from rwm_lab.agents import lqr
from rwm_lab.agents.checkpoint import CheckpointError
from rwm_lab.agents.world_models import LATENTS, load_world_model
from rwm_lab.config.scene import load_scene
from rwm_lab.core.dynamics import NumpyF
from rwm_lab.envs import standing
from rwm_lab.envs.dmc import DMCEnv
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session
from rwm_lab.training import fit_world_model as fwm

TINY = [
    "--steps",
    "240",
    "--episode-steps",
    "60",
    "--epochs",
    "2",
    "--hidden-dim",
    "32",
    "--latent-dim",
    "16",
    "--batch-size",
    "32",
    "--quiet",
]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, str]:
    """Tiny world models of both latents, fitted by the CLI."""
    out = {}
    for latent in LATENTS:
        path = tmp_path_factory.mktemp(latent) / "wm.safetensors"
        assert fwm.cli(["humanoid-stand", "--latent", latent, "--out", str(path), *TINY]) == 0
        out[latent] = str(path)
    return out


def _scene(checkpoint: str, **perturbation):
    scene = load_scene("humanoid-stand").replace("agent", checkpoint=checkpoint)
    return scene.replace("perturbation", **perturbation) if perturbation else scene


@pytest.mark.parametrize("latent", LATENTS)
def test_fit_writes_a_loadable_checkpoint_and_manifest(checkpoints, latent) -> None:
    model, meta = load_world_model(checkpoints[latent])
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
    run(session, 15, [records.append])
    assert len(records) == 15
    # A tiny model may well topple it: check what is recorded, not how well it stands.
    assert all(isinstance(r.task["head_height"], float) for r in records)
    assert records[0].task["head_height"] > 1.4 and records[0].task["fell"] is False
    assert all(r.task["fell"] == (r.done and r.task["head_height"] < 0.8) for r in records)
    assert records[0].perturbation_on and records[0].gains.max() < 0.71  # the default: weakened
    assert records[-1].z.shape == (session.agent.latent_dim,)
    assert np.all(np.isfinite([r.latent_error for r in records]))
    if controller != "none":  # it acts (a tiny F can make it diverge: then it is reset, said)
        assert max(np.abs(r.ac).max() for r in records) > 0
        resets = sum("controller_reset" in r.events for r in records)
        assert resets == sum("non-finite" in m for m in session.messages)


def test_learned_latent_agent_runs(checkpoints) -> None:
    session = Session(_scene(checkpoints["learned"]), controller="rwm", seed=1)
    records = []
    run(session, 5, [records.append])
    assert records[-1].z.shape == (16,) and np.isfinite(records[-1].latent_error)


def test_a_fall_ends_the_episode_with_fell(checkpoints) -> None:
    session = Session(_scene(checkpoints["state"], mode="off"), controller="none", seed=0)
    session.apply("set_gains", gains=[0.0] * len(session.env.actuator_names))  # limp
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
    run(session, 10)
    for k, v in session.agent.model.state_dict().items():
        torch.testing.assert_close(v, before[k], rtol=0, atol=0)
    assert not any(p.requires_grad for p in session.agent.model.parameters())


def test_standing_initial_state_hook_never_calls_reset() -> None:
    env = DMCEnv(
        "humanoid", "stand", obs_mode="state", initial_state=standing.standing_initial_state
    )
    a = env.reset(seed=3)
    assert env.head_height() > 1.4
    np.testing.assert_array_equal(a, env.reset(seed=3))
    assert not np.array_equal(a, env.reset(seed=4))

    def no_reset(*args, **kwargs):
        raise AssertionError("the hook must not call env.reset")

    env.reset = no_reset
    standing.standing_initial_state(env, 5)  # must set the state by itself
    assert env.physics.head_height() > 1.4


def test_features_ignore_position_and_heading() -> None:
    env = DMCEnv("humanoid", "stand", obs_mode="state")
    c = lqr.compute_standing_lqr(env)
    obs = standing.reset_to_standing(env, 0, c.q_ref).astype(np.float64)
    moved = obs.copy()
    moved[:2] += (2.0, -1.0)
    moved[3:7] = lqr._quat_mul(lqr._yaw_quat(np.array(1.0)), obs[3:7])
    moved[28:31] = lqr._rotate_z(obs[28:31], np.array(1.0))
    np.testing.assert_allclose(
        standing.state_features(c, moved), standing.state_features(c, obs), atol=1e-6
    )  # float32 observations
    assert standing.state_features(c, obs).shape == (2 * env.model.nv - 2,)


def test_lqr_cache_matches_a_fresh_computation() -> None:
    env = DMCEnv("humanoid", "stand", obs_mode="state")
    cached = lqr.compute_standing_lqr(env)
    fresh = lqr._compute_standing_lqr(
        env, env.model, lqr.LQRWeights(), round(env.control_dt / env.model.opt.timestep)
    )
    np.testing.assert_array_equal(cached.K, fresh.K)
    assert lqr.compute_standing_lqr(env) is cached


# ---- humanoid-walk: a SAC residual-LQR policy with its own world model ------------------------


@pytest.fixture(scope="module")
def walk_scene(tmp_path_factory) -> Path:
    """humanoid-walk's scene file pointed at a smoke-trained residual policy and a tiny world
    model fitted to it by the CLI."""
    from rwm_lab.training.humanoid_walk import cli as train_cli

    tmp = tmp_path_factory.mktemp("walk")
    policy, wm = tmp / "walk.safetensors", tmp / "walk-wm.safetensors"
    assert train_cli(["--smoke", "--residual-lqr", "--steps", "120", "--out", str(tmp / "run"),
                      "--export-to", str(policy)]) == 0  # fmt: skip
    text = (Path(__file__).parent.parent / "scenes" / "humanoid-walk.toml").read_text()
    text = text.replace('"checkpoints/humanoid-walk.safetensors"', json.dumps(str(policy)))
    text = text.replace('"checkpoints/humanoid-walk-wm.safetensors"', json.dumps(str(wm)))
    path = tmp / "humanoid-walk.toml"
    path.write_text(text)
    assert fwm.cli([str(path), *TINY]) == 0  # default output: the scene's agent.world_model
    return path


def test_walk_world_model_is_fitted_to_the_sac_policy(walk_scene) -> None:
    scene = load_scene(walk_scene)
    manifest = json.loads(scene.world_model_path().with_suffix(".json").read_text())
    assert manifest["base_policy"]["kind"] == "sac" and manifest["agent_steps"] == 240
    assert manifest["base_policy"]["residual_scale"] == 0.5
    model, _ = load_world_model(scene.world_model_path())
    assert model.feature_dim == 2 * 27 - 2 and model.action_dim == 21


@pytest.mark.parametrize("controller", ["rwm", "jacobian"])
def test_walk_scene_session_adapts_around_the_residual_policy(walk_scene, controller) -> None:
    session = Session(
        load_scene(walk_scene, ["perturbation.offset_steps=0"]),  # ON at once
        controller=controller,
        seed=0,
    )
    assert session.agent.residual is not None and isinstance(session.dynamics, NumpyF)
    records = []
    run(session, 8, [records.append])
    assert records[0].task["head_height"] > 1.4 and records[0].perturbation_on
    assert records[-1].z.shape == (session.agent.latent_dim,)
    assert np.all(np.isfinite([r.latent_error for r in records]))
    assert np.abs(records[-1].ac).max() > 0
    # a0 is pi0 = clip(LQR + scale * residual) on the observed state.
    obs = records[-1].obs
    r = session.agent.actor.mean_action(torch.from_numpy(obs[2:])).numpy()
    np.testing.assert_allclose(
        records[-1].a0, session.agent.residual.action(obs, r), rtol=1e-5, atol=1e-5
    )


def test_walk_scene_validation_names_the_bad_agent_fields(walk_scene, tmp_path) -> None:
    from rwm_lab.config.scene import SceneError

    with pytest.raises(SceneError, match="kind='sac' needs checkpoint"):
        load_scene("humanoid-walk", ["agent.world_model="])
    with pytest.raises(SceneError, match="world_model='x.safetensors' with kind='lqr'"):
        load_scene("humanoid-stand", ["agent.world_model='x.safetensors'"])
    scene = load_scene(walk_scene)
    missing = scene.replace("agent", world_model=str(tmp_path / "none.safetensors"))
    with pytest.raises(CheckpointError, match="agent.world_model at an existing file"):
        Session(missing, controller="none")
    stand_policy = scene.replace("agent", checkpoint=load_scene("humanoid-stand").agent.checkpoint)
    with pytest.raises(CheckpointError, match="SAC policy"):  # a world model, not a policy
        Session(stand_policy, controller="none")
