"""`rwm-lab train world-model --data`: rollouts kept one episode per file (resumable, kept on a
signal), per-episode actuator gains, and branches simulated from the recorded states."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.world_models import FitConfig
from rwm_lab.config.scene import load_scene
from rwm_lab.envs.registry import build_env
from rwm_lab.training import fit_world_model as fwm

SMALL = ["--episode-steps", "10", "--epochs", "1", "--hidden-dim", "16", "--batch-size", "16",
         "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def stand():
    env = build_env(load_scene("humanoid-stand"), 0)
    return env, compute_standing_lqr(env)


def _episodes(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for path in fwm.EpisodeStore(folder).files():
        with np.load(path) as f:
            out[path.name] = {k: f[k] for k in f.files}
    return out


def test_a_collection_resumed_is_the_collection_made_at_once(tmp_path) -> None:
    once, twice = tmp_path / "once", tmp_path / "twice"
    common = ["humanoid-stand", "--collect-only", "--gain-levels", "1,0.5", *SMALL]
    assert fwm.cli([*common, "--data", str(once), "--steps", "35"]) == 0
    assert fwm.cli([*common, "--data", str(twice), "--steps", "15"]) == 0
    assert len(_episodes(twice)) == 2  # 10 + 5 steps: the last one cut at --steps
    assert fwm.cli([*common, "--data", str(twice), "--steps", "35"]) == 0
    a, b = _episodes(once), _episodes(twice)
    assert sorted(a) == ["s0-e00000.npz", "s0-e00001.npz", "s0-e00002.npz", "s0-e00003.npz"]
    assert sum(len(x["actions"]) for x in a.values()) == 35
    # A resumed episode starts afresh: only the cut one differs from the collection at once.
    for name in ("s0-e00000.npz", "s0-e00002.npz"):
        for key in a[name].keys() - {"info"}:  # info: the seconds it took differ
            np.testing.assert_array_equal(a[name][key], b[name][key])
    assert len(b["s0-e00001.npz"]["actions"]) == 5


def _ones(obs: np.ndarray) -> np.ndarray:
    return np.ones(21)


def test_gain_levels_scale_each_actuator_for_an_episode(stand) -> None:
    env, controller = stand
    cfg = FitConfig(steps=20, noise_levels=(0.0,), noise_corr=(0.0,), gain_levels=(1.0, 0.4))
    rng = np.random.default_rng(0)
    resets = []
    full = fwm.rollout_episode(
        env, controller, _ones, cfg, 0, rng, 6, reset=lambda: resets.append(0)
    )
    weak = fwm.rollout_episode(
        env, controller, _ones, cfg, 1, rng, 6, reset=lambda: resets.append(1)
    )
    assert resets == [0, 1]  # the policy starts each episode afresh
    np.testing.assert_array_equal(full.actions, 1.0)
    gains = weak.actions[0]
    np.testing.assert_array_equal(weak.actions, np.tile(gains, (6, 1)))  # one gain per episode
    assert gains.min() >= 0.4 and gains.max() <= 1.0 and gains.std() > 0.05
    assert fwm.episode_settings(cfg, 1) == (0.0, 0.0, 0.4)


def test_branches_at_unit_gain_reproduce_the_recorded_steps(stand) -> None:
    env, controller = stand
    data = fwm.collect_rollouts(env, controller, 30, (0.1,), (0.0,), seed=3, episode_steps=15)
    exact = fwm.branch(env, controller, data, 1, 2, 0.0, (1.0, 1.0), seed=0)
    f_idx, _ = data.starts(2)
    recorded = np.stack([data.features[f_idx + k] for k in range(3)], 1)
    simulated = exact.features.reshape(len(f_idx), 3, -1)
    assert np.abs(simulated - recorded).max() < 1e-3
    step = np.abs(recorded[:, 1] - recorded[:, 0]).mean()
    varied = fwm.branch_for_fit(env, controller, data, FitConfig(branches=2, horizon=2))
    assert len(varied.lengths) == 2 * len(f_idx) and (varied.lengths == 2).all()
    moved = varied.features.reshape(len(f_idx), 2, 3, -1)
    np.testing.assert_array_equal(moved[:, :, 0], recorded[:, None, 0].repeat(2, 1))
    assert np.abs(moved[:, :, 2] - recorded[:, None, 2]).mean() > 0.05 * step


def test_the_fit_reads_every_seed_and_says_what_it_used(tmp_path) -> None:
    data, out = tmp_path / "data", tmp_path / "wm.safetensors"
    for seed in ("0", "1"):
        args = ["humanoid-stand", "--data", str(data), "--steps", "20", "--seed", seed]
        assert fwm.cli([*args, "--collect-only", *SMALL]) == 0
    args = ["humanoid-stand", "--data", str(data), "--no-collect", "--out", str(out)]
    assert fwm.cli([*args, "--branches", "2", *SMALL]) == 0
    manifest = json.loads(out.with_suffix(".json").read_text())
    assert manifest["agent_steps"] == 40 and manifest["episodes"] == 4
    assert manifest["branch_segments"] == 2 * 8 * 3  # 2 per start of 3 training episodes
    assert manifest["train_transitions"] == 30 and manifest["data"] == str(data)
    settings = manifest["collection"]["settings"]  # what each episode was collected with
    assert sorted((s["seed"], s["noise"], s["episodes"]) for s in settings) == [
        (0, 0.0, 1), (0, 0.05, 1), (1, 0.0, 1), (1, 0.05, 1)]  # fmt: skip
    assert sum(s["agent_steps"] for s in settings) == 40


def test_bad_data_is_refused_naming_it(tmp_path, capsys) -> None:
    assert fwm.cli(["humanoid-stand", "--no-collect", *SMALL]) == 2
    assert "need --data DIR" in capsys.readouterr().err
    both = ["humanoid-stand", "--data", str(tmp_path), "--collect-only", "--no-collect"]
    assert fwm.cli([*both, *SMALL]) == 2
    assert "accepted: one of them" in capsys.readouterr().err
    out = ["--out", str(tmp_path / "wm.safetensors")]  # not the shipped default: refused first
    empty = ["humanoid-stand", "--data", str(tmp_path / "none"), "--no-collect", *out, *SMALL]
    assert fwm.cli(empty) == 2
    assert "holds 0 episodes; accepted: at least 2" in capsys.readouterr().err
    bad = tmp_path / "bad" / "episodes" / "s0-e00000.npz"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not an npz")
    assert fwm.cli(["humanoid-stand", "--data", str(tmp_path / "bad"), *out, *SMALL]) == 2
    err = capsys.readouterr().err
    assert "s0-e00000.npz" in err and "delete this one to go on" in err
    with pytest.raises(ValueError, match="branches with the state latent only"):
        FitConfig(branches=1, latent="learned")
    with pytest.raises(ValueError, match="gain_levels"):
        FitConfig(gain_levels=(0.0,))


def test_a_signal_keeps_every_finished_episode(tmp_path) -> None:
    data = tmp_path / "data"
    cmd = [sys.executable, "-m", "rwm_lab.cli", "train", "world-model", "humanoid-stand",
           "--data", str(data), "--steps", "100000", "--episode-steps", "5",
           "--out", str(tmp_path / "wm.safetensors")]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    store = fwm.EpisodeStore(data)
    deadline = time.monotonic() + 120
    while len(store.files()) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err  # the lab's rule for every command
    assert "stopped: every finished episode is in" in out and "interrupted (SIGTERM)" in err
    kept = store.load()
    assert kept is not None and len(kept.lengths) >= 2 and (kept.lengths <= 5).all()
    assert not list(store.folder.glob("*.tmp"))


def test_the_planner_is_reset_between_collected_episodes() -> None:
    scene = load_scene("humanoid-walk-mppi")
    policy, base, reset = fwm._base_policy(scene, build_env(scene, 0))
    assert base == {"base_policy": {"kind": "mppi"}}
    assert reset.__func__.__qualname__ == "MPPIPlanner.reset" and reset.__self__ is policy.__self__


def test_an_interrupted_episode_keeps_its_whole_steps(stand) -> None:
    env, controller = stand
    calls = []

    def policy(obs: np.ndarray) -> np.ndarray:
        calls.append(0)
        if len(calls) == 4:
            raise KeyboardInterrupt  # as SIGTERM arrives through rwm-lab
        return controller.act(obs)

    with pytest.raises(fwm.EpisodeInterrupted) as stopped:
        fwm.rollout_episode(env, controller, policy, FitConfig(), 0, np.random.default_rng(0), 50)
    part = stopped.value.part
    assert part.lengths.tolist() == [3] and len(part.features) == 4 and not part.fell[0]
