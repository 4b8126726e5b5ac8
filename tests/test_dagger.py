"""The MPPI planner distilled by DAgger (`rwm-lab train humanoid-walk --dagger`) and the `bc`
base policy it exports."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from rwm_lab.agents.bc import BCPolicy
from rwm_lab.agents.checkpoint import CheckpointError
from rwm_lab.config.scene import load_scene
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session
from rwm_lab.training.dagger import DaggerConfig, Learner
from rwm_lab.training.humanoid_walk import cli

ROOT = Path(__file__).parents[1]


def _state(run_dir: Path) -> dict:
    latest = run_dir / json.loads((run_dir / "latest.json").read_text())["dir"]
    return json.loads((latest / "state.json").read_text())


def _bc_scene(tmp_path: Path, checkpoint: Path) -> Path:
    text = (ROOT / "scenes" / "humanoid-walk.toml").read_text()
    head, rest = text.split("[agent]", 1)
    rest = rest[rest.index("[controller]") :]
    wm = ROOT / "checkpoints" / "humanoid-walk-wm.safetensors"
    agent = f'[agent]\nkind = "bc"\ncheckpoint = "{checkpoint}"\nworld_model = "{wm}"\n\n'
    path = tmp_path / "bc-walk.toml"
    path.write_text(head.replace('name = "humanoid-walk"', 'name = "bc-walk"') + agent + rest)
    return path


@pytest.mark.slow
def test_dagger_trains_resumes_exports_and_the_scene_runs_it(tmp_path):
    run_dir = tmp_path / "run"
    assert cli(["--dagger", "--smoke", "--out", str(run_dir)]) == 0
    state = _state(run_dir)
    assert state["step"] == 40 and state["iteration"] == 2 and len(state["evals"]) == 2
    assert state["label_time_s"] > 0 and state["action_repeat"] == 1  # the planner scene's
    assert cli(["--dagger", "--resume", "--steps", "60", "--out", str(run_dir)]) == 0
    state = _state(run_dir)
    assert state["step"] == 60 and state["iteration"] == 3
    assert [e["labels"] for e in state["evals"]] == [20, 40, 60]  # every label kept on resume

    dest = tmp_path / "walk-bc.safetensors"
    assert cli(["--dagger", "--export-only", "--out", str(run_dir), "--export-to", str(dest)]) == 0
    manifest = json.loads(dest.with_suffix(".json").read_text())
    for key in ("command", "labels", "planner_cpu_s", "cpu_hours_run", "evaluation",
                "learning_curve", "goal_upright_0.95_at_0.5_m_per_s"):  # fmt: skip
        assert key in manifest
    assert manifest["labels"] == 60 and len(manifest["learning_curve"]) == 3
    assert (tmp_path / "walk-bc-learning-curve.png").stat().st_size > 10_000

    policy = BCPolicy.load(dest)
    obs = torch.randn(4, 55)
    a = policy(obs)
    assert a.shape == (4, 21) and a.abs().max() <= 2.0
    torch.testing.assert_close(a, policy(obs))

    # a world model fitted to the distilled policy's own rollouts (tiny), then the lab's loop
    from rwm_lab.training import fit_world_model as fwm

    wm = tmp_path / "wm.safetensors"
    scene_path = str(_bc_scene(tmp_path, dest))
    tiny = ["--steps", "240", "--epochs", "2", "--hidden-dim", "32", "--latent-dim", "16",
            "--batch-size", "32", "--quiet"]  # fmt: skip
    assert fwm.cli([scene_path, "--out", str(wm), *tiny]) == 0
    manifest = json.loads(wm.with_suffix(".json").read_text())
    assert manifest["base_policy"]["kind"] == "bc" and manifest["agent_steps"] == 240
    scene = load_scene(scene_path, [f"agent.world_model={wm}"])
    session = Session(scene, controller="identify", seed=0)
    records = []
    assert run(session, 30, [records.append]) == 30
    assert all(np.isfinite(r.a0).all() and np.abs(r.a0).max() <= 2.0 for r in records)


def test_a_corrupt_distilled_policy_is_named_with_the_command_that_makes_it(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="train humanoid-walk --dagger"):
        Session(load_scene(str(_bc_scene(tmp_path, bad))), seed=0)


def test_the_fit_learns_the_labels():
    """Labels that are a fixed function of the state: the fit's error falls well below the
    labels' own variance, and the policy reproduces unseen states' labels."""
    rng = np.random.default_rng(0)
    W = rng.normal(0, 0.3, (21, 53))
    learner = Learner(DaggerConfig(epochs=60, hidden=(64, 64), seed=0), 55, 21, 2.0)
    obs = rng.normal(0, 1, (2000, 55)).astype(np.float32)
    labels = np.tanh(obs[:, 2:] @ W.T).astype(np.float32)
    learner.obs, learner.labels = list(obs[:1500]), list(labels[:1500])
    mse = learner.fit(rng)
    held_out = ((np.stack([learner.act(o) for o in obs[1500:]]) - labels[1500:]) ** 2).mean()
    assert mse < 0.2 * labels.var() and held_out < 0.4 * labels.var(), (mse, held_out)


def test_an_interrupt_keeps_every_label_taken(tmp_path, monkeypatch):
    """Ctrl-C (or SIGTERM, which the CLI turns into it) in the middle of an episode: the run
    folder holds every label so far, and --resume goes on from them."""
    from rwm_lab.agents.mppi import MPPIPlanner

    act, calls = MPPIPlanner.act, [0]

    def interrupted(self, obs, warm=None):
        calls[0] += 1
        if calls[0] == 13:
            raise KeyboardInterrupt
        return act(self, obs, warm)

    monkeypatch.setattr(MPPIPlanner, "act", interrupted)
    run_dir = tmp_path / "run"
    # the one error boundary says so and exits 128 + SIGINT, as the shell would
    assert cli(["--dagger", "--smoke", "--out", str(run_dir)]) == 130
    assert _state(run_dir)["step"] == 12  # mid-episode (15 steps each), none lost
    monkeypatch.setattr(MPPIPlanner, "act", act)
    assert cli(["--dagger", "--resume", "--out", str(run_dir)]) == 0
    state = _state(run_dir)
    assert state["step"] == 40 and [e["labels"] for e in state["evals"]] == [20, 40]


@pytest.mark.parametrize(
    "option",
    [
        ["--eval-episodes", "0"],
        ["--batch-size", "0"],
        ["--lr", "0"],
        ["--beta", "2"],
        ["--warm-start", "teacher"],
    ],
)
def test_bad_settings_are_refused_before_any_label(tmp_path, option, capsys):
    assert cli(["--dagger", *option, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rwm-lab: error: ") and len(err.strip().splitlines()) == 1, err
    assert option[0][2:].replace("-", "_") in err or option[0] in err, err
    assert not (tmp_path / "run").exists()


def test_the_learner_warm_starts_the_planner_once_it_is_fitted(tmp_path, monkeypatch):
    """--warm-start learner: every label after the first fit starts the planner from the
    learner's own plan (none before it, when there is no learner yet); the curve says so."""
    from rwm_lab.agents.mppi import MPPIPlanner

    policy_knots, act, warmed = MPPIPlanner.policy_knots, MPPIPlanner.act, []

    def counted_knots(self, obs, policy):
        knots = policy_knots(self, obs, policy)
        assert knots.shape == self.knots.shape and np.abs(knots).max() <= self.bound
        return knots

    def counted_act(self, obs, warm=None):
        warmed.append(warm is not None)
        return act(self, obs, warm)

    monkeypatch.setattr(MPPIPlanner, "policy_knots", counted_knots)
    monkeypatch.setattr(MPPIPlanner, "act", counted_act)
    run_dir = tmp_path / "run"
    assert cli(["--dagger", "--smoke", "--warm-start", "learner", "--out", str(run_dir)]) == 0
    assert warmed == [False] * 20 + [True] * 20  # the smoke run: 2 iterations of 20 labels
    state = _state(run_dir)
    assert [e["warm_start"] for e in state["evals"]] == ["learner", "learner"]
    assert [e["p_planner"] for e in state["evals"]] == [1.0, 0.5]
