"""Pre-train the walker's TD-MPC2 agent (`rwm-lab train walker`): encoder, pi0 and F for RWM.

No planning: the agent acts with the policy prior (a sample while training, the mean when
evaluating), one update per agent step after random seed steps. The thresholded action cost
`lambda * sum_i max(0, |a_i| - c)^2` (paper appendix B) is subtracted from the training reward
only; evaluations report the true task return. The run folder (default `runs/walker/`) is
`training.runfolder`'s, the replay in each checkpoint's `replay.npz`; `--export-only` ships
weights + manifest.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from tqdm import tqdm

from rwm_lab.agents.checkpoint import read_safetensors
from rwm_lab.agents.tdmpc2 import TDMPC2, TDMPC2Config
from rwm_lab.config.check import MAX_STEPS, SEED_MAX, check_fields, ranged
from rwm_lab.core.replay import Replay, action_cost
from rwm_lab.envs.dmc import DMCEnv
from rwm_lab.envs.perturbed import PerturbedEnv
from rwm_lab.envs.seeds import episode_seed, evaluation_env_seed, stream
from rwm_lab.training.artefacts import check_return, export_checked
from rwm_lab.training.options import TrainerCommand
from rwm_lab.training.runfolder import (
    Loop,
    RunFolder,
    new_state,
    run_manifest,
    write_manifest,
)


@dataclass(frozen=True)
class TrainConfig:
    """The trainer's settings (the model's are a `TDMPC2Config`)."""

    steps: int = ranged(80_000, 1, MAX_STEPS)
    """Agent steps in total (2 env steps each)."""
    seed_steps: int = ranged(2_500, 0, MAX_STEPS)
    """Uniform random agent steps before updates start."""
    batch_size: int = ranged(128, 1, 65536)
    """Subsequences per update."""
    eval_every: int = ranged(5_000, 1, MAX_STEPS)
    """Agent steps between evaluations (at episode ends)."""
    eval_episodes: int = ranged(5, 1, 1000)
    """Episodes per evaluation (mean action, no perturbation, no cost)."""
    checkpoint_every: int = ranged(2_500, 1, MAX_STEPS)
    """Agent steps between resumable checkpoints (at episode ends)."""
    seed: int = ranged(0, 0, SEED_MAX)
    """Seed of the networks, exploration, replay sampling and episodes."""
    action_cost: float = ranged(0.2, 0.0, 1e3)
    """lambda of the thresholded action cost."""
    action_threshold: float = ranged(0.5, 0.0, 10.0)
    """c of the thresholded action cost."""
    target_return: float = ranged(0.0, 0.0, 1e4)
    """Stop once `target_count` evaluations in a row reach this return (0: never)."""
    target_count: int = ranged(3, 1, 1000)
    """Consecutive evaluations at `target_return` that end the run."""
    gain_low: float = ranged(0.0, -1.0, 1.0)
    """Domain randomisation: each training episode's actuator gains are 1 + p, p ~ U[gain_low,
    gain_high] per actuator, drawn from (seed, episode) (0 and 0: none, the shipped agent)."""
    gain_high: float = ranged(0.0, -1.0, 1.0)
    """The upper end of the randomised gains' p (see `gain_low`)."""

    def __post_init__(self):
        check_fields(self)  # the ranges above: finite, typed, in range
        if not -1.0 < self.gain_low <= self.gain_high <= 1.0:
            raise ValueError(
                f"gain_low {self.gain_low}, gain_high {self.gain_high}: accepted "
                "-1 < gain_low <= gain_high <= 1 (gains 1 + p between 0 and 2)"
            )


def episode_gains(cfg: TrainConfig, episode: int, n: int) -> np.ndarray:
    """The actuator gains of training episode `episode` (all 1 without domain randomisation)."""
    if cfg.gain_low == cfg.gain_high == 0.0:
        return np.ones(n)
    p = stream(cfg.seed, "episode-gains", episode).uniform(cfg.gain_low, cfg.gain_high, n)
    return 1.0 + p


def evaluate(learner: TDMPC2, env: PerturbedEnv, episodes: int, seed: int) -> dict:
    """Mean-action returns (true task reward) and pi0's saturation fractions; episode i starts
    from reset seed `seed` + i."""
    returns, actions = [], []
    for i in range(episodes):
        obs, total, done = env.reset(seed=seed + i), 0.0, False
        while not done:
            a = learner.act(obs, eval_mode=True)
            actions.append(a)
            obs, r, done, _ = env.step(a)
            total += r
        returns.append(total)
    acts = np.abs(np.stack(actions))
    return {
        "returns": returns,
        "mean_return": float(np.mean(returns)),
        "frac_above_0.5": float((acts > 0.5).mean()),
        "frac_above_0.95": float((acts > 0.95).mean()),
    }


def _finished(state: dict, cfg: TrainConfig) -> bool:
    """All steps done, or the target return reached `target_count` evaluations in a row."""
    reached = cfg.target_return > 0 and state["streak"] >= cfg.target_count
    return state["step"] >= cfg.steps or reached


def train(run: Path, cfg: TrainConfig, model_cfg: TDMPC2Config, resume: bool, command: list[str]):
    """The training loop; returns the final loop state."""
    folder = RunFolder(run)
    env = PerturbedEnv(DMCEnv("walker", "walk", action_repeat=2, action_bound=2.0, seed=cfg.seed))
    eval_seed = evaluation_env_seed(cfg.seed)
    eval_env = PerturbedEnv(DMCEnv("walker", "walk", action_repeat=2, seed=eval_seed))
    torch.manual_seed(cfg.seed)  # the initial weights (torch starts from a random seed)
    learner = TDMPC2(env.obs_dim, env.action_dim, model_cfg)
    episodes = cfg.steps // env.episode_steps + 2
    replay = Replay(episodes, env.episode_steps, env.obs_dim, env.action_dim)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    state = new_state(command, streak=0)
    if resume:
        ckpt = folder.resume(learner, rng, state)
        with np.load(ckpt / "replay.npz", allow_pickle=False) as f:
            replay.load_arrays({k: f[k] for k in f.files})
    state.update(train_config=dataclasses.asdict(cfg), model_config=dataclasses.asdict(model_cfg))

    def save_replay(folder: Path) -> None:
        np.savez(folder / "replay.npz", **replay.arrays())

    loop = Loop(folder, state, cfg.steps, mininterval=5, smoothing=0.05)
    metrics: dict = {}
    while not _finished(state, cfg):
        obs = env.reset(seed=episode_seed(cfg.seed, state["episode"]))
        env.set_gains(episode_gains(cfg, state["episode"], env.action_dim))  # the body's, a as is
        replay.start_episode(obs)
        ep_return, ep_cost, done = 0.0, 0.0, False
        while not done:
            if state["step"] < cfg.seed_steps:
                a = rng.uniform(-1.0, 1.0, env.action_dim).astype(np.float32)
            else:
                a = learner.act(obs, eval_mode=False)
            obs, r, done, _ = env.step(a)
            cost = action_cost(a, cfg.action_cost, cfg.action_threshold)
            replay.add(a, r - cost, obs)
            ep_return, ep_cost = ep_return + r, ep_cost + cost
            if state["step"] >= cfg.seed_steps:
                t0 = time.perf_counter()
                metrics = learner.update(*replay.sample(rng, cfg.batch_size, model_cfg.horizon))
                state["update_time_s"] += time.perf_counter() - t0
                state["updates"] += 1
            loop.step()
        ms = loop.end_episode(metrics, **{"return": ep_return, "action_cost": ep_cost})
        loop.bar.set_postfix(
            ret=f"{ep_return:.0f}", upd_ms=f"{ms:.0f}", best=f"{state['best_return']:.0f}"
        )
        last = state["step"] >= cfg.steps
        if loop.due("last_eval", cfg.eval_every, last):
            first = episode_seed(cfg.seed, 0, "evaluation")
            ev = evaluate(learner, eval_env, cfg.eval_episodes, first)
            state["streak"] = state["streak"] + 1 if ev["mean_return"] >= cfg.target_return else 0
            loop.evaluated(ev, lambda path: learner.export(path, env.obs_dim, env.action_dim))
            tqdm.write(
                f"eval step {state['step']}: return {ev['mean_return']:.1f} "
                f"{[round(x) for x in ev['returns']]} |a|>0.5 {ev['frac_above_0.5']:.3f} "
                f"|a|>0.95 {ev['frac_above_0.95']:.3f} wall {state['wall_time_s']:.0f}s"
            )
        if loop.due("last_ckpt", cfg.checkpoint_every, last):
            loop.checkpoint(learner, rng, save_replay)
    return loop.close(learner, rng, save_replay)


def untrained_return(state: dict) -> float:
    """The mean evaluation return of the run's initial weights (its seed, before any update) on
    the run's evaluation episodes: the floor an exported policy must reach."""
    cfg = TrainConfig(**state["train_config"])
    eval_env = PerturbedEnv(
        DMCEnv("walker", "walk", action_repeat=2, seed=evaluation_env_seed(cfg.seed))
    )
    with torch.random.fork_rng():
        torch.manual_seed(cfg.seed)  # as `train` draws the initial weights
        learner = TDMPC2(
            eval_env.obs_dim, eval_env.action_dim, TDMPC2Config(**state["model_config"])
        )
    first = episode_seed(cfg.seed, 0, "evaluation")
    return evaluate(learner, eval_env, cfg.eval_episodes, first)["mean_return"]


def export(run: Path, dest: Path, which: str = "best") -> dict:
    """Copy the best (or latest) weights to `dest` and write the manifest `dest.json`;
    ExportRefused (nothing written) if the evaluation return is not finite or below the
    untrained policy's, or a weight is not finite."""
    folder = RunFolder(run)
    lstate, _, state = folder.load_checkpoint()
    ev = folder.best() if which == "best" else None
    if ev is not None:
        weights, meta = read_safetensors(folder.best_weights)
    else:
        learner = TDMPC2(24, 6, TDMPC2Config(**state["model_config"]))
        learner.load_state_dict(lstate)
        weights, meta = (
            learner.weights(),
            {"config": json.dumps(state["model_config"]), "obs_dim": "24", "action_dim": "6"},
        )
        ev = state["evals"][-1] if state["evals"] else {}
    floor = untrained_return(state)
    check_return(ev, floor, "the untrained policy's", run)
    export_checked(dest, lambda tmp: save_file(weights, str(tmp), metadata=meta))
    manifest = {
        **run_manifest(state, ev, "walker-walk"),
        "untrained_return": floor,
        "model_config": state["model_config"],
        "evaluations": [
            {"step": e["step"], "mean_return": e["mean_return"]} for e in state["evals"]
        ],
    }
    write_manifest(dest, manifest)
    return manifest


COMMAND = TrainerCommand(
    prog="rwm-lab train walker",
    description=__doc__.split("\n")[0],
    out="runs/walker",
    export_to="walker.safetensors",
    configs={"train_config": TrainConfig, "model_config": TDMPC2Config},
    resumable=("steps", "target_return", "target_count", "dtype"),
    smoke={
        TrainConfig: {
            "steps": 500,
            "seed_steps": 200,
            "batch_size": 16,
            "eval_every": 500,
            "eval_episodes": 1,
            "checkpoint_every": 500,
        },
        TDMPC2Config: {"latent_dim": 16, "hidden_dim": 32, "enc_dim": 32},
    },
    smoke_help="tiny model and 1 episode (a test)",
    defaults={"dtype": "bf16"},
)
"""`rwm-lab train walker`'s options and what they build."""
parser = COMMAND.parser


def cli(argv: list[str] | None = None) -> int:
    """Entry point of `rwm-lab train walker`."""
    return COMMAND.main(
        argv,
        train,
        export,
        lambda m: f"agent steps {m['agent_steps']}, eval {m['evaluation'].get('mean_return')}",
    )


if __name__ == "__main__":
    raise SystemExit(cli())
