"""Pre-train the walker's TD-MPC2 agent (`rwm-lab train walker`): encoder, pi0 and F for RWM.

No planning: the agent acts with the policy prior (a sample while training, the mean when
evaluating), one update per agent step after random seed steps. The thresholded action cost
`lambda * sum_i max(0, |a_i| - c)^2` (paper appendix B) is subtracted from the training reward
only; evaluations report the true task return. Run folder (git-ignored, default `runs/walker/`):
`ckpt/step_N/` (learner, replay, loop state; written to a temp folder then renamed),
`latest.json`, `best.safetensors`, `metrics.jsonl`. `--export-only` ships weights + manifest.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from tqdm import tqdm

from rwm_lab.agents.checkpoint import read_safetensors
from rwm_lab.agents.tdmpc2 import TDMPC2, TDMPC2Config
from rwm_lab.core.replay import Replay, action_cost
from rwm_lab.envs.dmc import DMCEnv


@dataclass(frozen=True)
class TrainConfig:
    """The trainer's settings (the model's are a `TDMPC2Config`)."""

    steps: int = 80_000
    """Agent steps in total (2 env steps each)."""
    seed_steps: int = 2_500
    """Uniform random agent steps before updates start."""
    batch_size: int = 128
    """Subsequences per update."""
    eval_every: int = 5_000
    """Agent steps between evaluations (at episode ends)."""
    eval_episodes: int = 5
    """Episodes per evaluation (mean action, no perturbation, no cost)."""
    checkpoint_every: int = 2_500
    """Agent steps between resumable checkpoints (at episode ends)."""
    seed: int = 0
    """Seed of the networks, exploration, replay sampling and episodes."""
    action_cost: float = 0.2
    """lambda of the thresholded action cost."""
    action_threshold: float = 0.5
    """c of the thresholded action cost."""
    target_return: float = 0.0
    """Stop once `target_count` evaluations in a row reach this return (0: never)."""
    target_count: int = 3
    """Consecutive evaluations at `target_return` that end the run."""


def evaluate(learner: TDMPC2, env: DMCEnv, episodes: int, seed: int) -> dict:
    """Mean-action returns (true task reward) and pi0's saturation fractions."""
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


def _atomic_write_json(path: Path, obj) -> None:
    """Write JSON to a temp file, then rename over `path`."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def save_checkpoint(run: Path, learner: TDMPC2, replay: Replay, state: dict) -> None:
    """Learner + replay + loop state into `ckpt/step_N`, then point `latest.json` at it."""
    name = f"step_{state['step']:08d}"
    tmp, final = run / "ckpt" / (name + ".tmp"), run / "ckpt" / name
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    torch.save({**learner.state_dict(), "torch_rng": torch.get_rng_state()}, tmp / "learner.pt")
    np.savez(tmp / "replay.npz", **replay.arrays())
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    _atomic_write_json(run / "latest.json", {"dir": f"ckpt/{name}"})
    for old in (run / "ckpt").iterdir():
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)


def load_checkpoint(run: Path) -> tuple[dict, dict, dict]:
    """(learner state, replay arrays, loop state) of the latest checkpoint; no unpickling."""
    ckpt = run / json.loads((run / "latest.json").read_text())["dir"]
    learner = torch.load(ckpt / "learner.pt", map_location="cpu", weights_only=True)
    with np.load(ckpt / "replay.npz", allow_pickle=False) as f:
        replay = {k: f[k] for k in f.files}
    return learner, replay, json.loads((ckpt / "state.json").read_text())


def _finished(state: dict, cfg: TrainConfig) -> bool:
    """All steps done, or the target return reached `target_count` evaluations in a row."""
    reached = cfg.target_return > 0 and state["streak"] >= cfg.target_count
    return state["step"] >= cfg.steps or reached


def train(run: Path, cfg: TrainConfig, model_cfg: TDMPC2Config, resume: bool, command: list[str]):
    """The training loop; returns the final loop state."""
    env = DMCEnv("walker", "walk", action_repeat=2, action_bound=2.0, seed=cfg.seed)
    eval_env = DMCEnv("walker", "walk", action_repeat=2, action_bound=2.0, seed=cfg.seed + 10_000)
    learner = TDMPC2(env.obs_dim, env.action_dim, model_cfg)
    episodes = cfg.steps // env.episode_steps + 2
    replay = Replay(episodes, env.episode_steps, env.obs_dim, env.action_dim)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    state = {
        "step": 0,
        "episode": 0,
        "wall_time_s": 0.0,
        "update_time_s": 0.0,
        "updates": 0,
        "evals": [],
        "best_return": -1.0,
        "last_eval": 0,
        "last_ckpt": 0,
        "streak": 0,
        "command": command,
        "train_config": dataclasses.asdict(cfg),
        "model_config": dataclasses.asdict(model_cfg),
    }
    if resume:
        lstate, rstate, saved = load_checkpoint(run)
        learner.load_state_dict(lstate)
        torch.set_rng_state(lstate["torch_rng"])
        replay.load_arrays(rstate)
        rng.bit_generator.state = saved.pop("numpy_rng")
        state.update(
            saved, train_config=dataclasses.asdict(cfg), model_config=dataclasses.asdict(model_cfg)
        )
    run.mkdir(parents=True, exist_ok=True)
    log = (run / "metrics.jsonl").open("a")
    t_start, wall0 = time.perf_counter(), state["wall_time_s"]
    bar = tqdm(total=cfg.steps, initial=state["step"], unit="step", mininterval=5, smoothing=0.05)
    metrics: dict = {}
    while not _finished(state, cfg):
        obs = env.reset(seed=cfg.seed * 1_000_003 + state["episode"])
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
            state["step"] += 1
            bar.update(1)
        state["episode"] += 1
        state["wall_time_s"] = wall0 + time.perf_counter() - t_start
        ms = 1000 * state["update_time_s"] / max(state["updates"], 1)
        row = {
            "kind": "episode",
            "step": state["step"],
            "episode": state["episode"],
            "return": ep_return,
            "action_cost": ep_cost,
            "update_ms": ms,
            "wall_time_s": state["wall_time_s"],
            **metrics,
        }
        log.write(json.dumps(row) + "\n")
        bar.set_postfix(
            ret=f"{ep_return:.0f}", upd_ms=f"{ms:.0f}", best=f"{state['best_return']:.0f}"
        )
        if state["step"] - state["last_eval"] >= cfg.eval_every or state["step"] >= cfg.steps:
            ev = evaluate(learner, eval_env, cfg.eval_episodes, seed=cfg.seed + 20_000)
            ev.update(step=state["step"], wall_time_s=state["wall_time_s"])
            state["evals"].append(ev)
            state["last_eval"] = state["step"]
            state["streak"] = state["streak"] + 1 if ev["mean_return"] >= cfg.target_return else 0
            log.write(json.dumps({"kind": "eval", **ev}) + "\n")
            tqdm.write(
                f"eval step {state['step']}: return {ev['mean_return']:.1f} "
                f"{[round(x) for x in ev['returns']]} |a|>0.5 {ev['frac_above_0.5']:.3f} "
                f"|a|>0.95 {ev['frac_above_0.95']:.3f} wall {state['wall_time_s']:.0f}s"
            )
            if ev["mean_return"] > state["best_return"]:
                state["best_return"] = ev["mean_return"]
                learner.export(run / "best.safetensors.tmp", env.obs_dim, env.action_dim)
                os.replace(run / "best.safetensors.tmp", run / "best.safetensors")
                _atomic_write_json(run / "best.json", {**ev, "updates": state["updates"]})
        log.flush()
        if state["step"] - state["last_ckpt"] >= cfg.checkpoint_every or state["step"] >= cfg.steps:
            state["last_ckpt"] = state["step"]
            save_checkpoint(run, learner, replay, {**state, "numpy_rng": rng.bit_generator.state})
    bar.close()
    save_checkpoint(run, learner, replay, {**state, "numpy_rng": rng.bit_generator.state})
    return state


def export(run: Path, dest: Path, which: str = "best") -> dict:
    """Copy the best (or latest) weights to `dest` and write the manifest `dest.json`."""
    _, _, state = load_checkpoint(run)
    if which == "best" and (run / "best.safetensors").exists():
        weights, meta = read_safetensors(run / "best.safetensors")
        ev = json.loads((run / "best.json").read_text())
    else:
        lstate, _, _ = load_checkpoint(run)
        learner = TDMPC2(24, 6, TDMPC2Config(**state["model_config"]))
        learner.load_state_dict(lstate)
        weights, meta = (
            learner.weights(),
            {"config": json.dumps(state["model_config"]), "obs_dim": "24", "action_dim": "6"},
        )
        ev = state["evals"][-1] if state["evals"] else {}
    dest.parent.mkdir(parents=True, exist_ok=True)
    save_file(weights, str(dest), metadata=meta)
    agent_steps = int(ev.get("step", state["step"]))
    ms = 1000 * state["update_time_s"] / max(state["updates"], 1)
    manifest = {
        "command": " ".join(state["command"]),
        "seed": state["train_config"]["seed"],
        "env": "walker-walk",
        "action_repeat": 2,
        "agent_steps": agent_steps,
        "env_steps": 2 * agent_steps,
        "agent_steps_run": state["step"],
        "wall_time_s": ev.get("wall_time_s", state["wall_time_s"]),
        "wall_time_s_run": state["wall_time_s"],
        "update_ms_mean": ms,
        "model_config": state["model_config"],
        "train_config": state["train_config"],
        "evaluation": ev,
        "evaluations": [
            {"step": e["step"], "mean_return": e["mean_return"]} for e in state["evals"]
        ],
        "pi0_frac_abs_action_above_0.5": ev.get("frac_above_0.5"),
        "pi0_frac_abs_action_above_0.95": ev.get("frac_above_0.95"),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }
    _atomic_write_json(dest.with_suffix(".json"), manifest)
    return manifest


def parser() -> argparse.ArgumentParser:
    """Every option of `rwm-lab train walker`."""
    d, m = TrainConfig(), TDMPC2Config()
    p = argparse.ArgumentParser(prog="rwm-lab train walker", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/walker", help="run folder (checkpoints, logs)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the run folder's latest "
        "checkpoint with its stored settings (--steps and --target-* may change)",
    )
    p.add_argument("--steps", type=int, default=None, help=f"agent steps in total ({d.steps})")
    p.add_argument("--seed-steps", type=int, default=d.seed_steps, help="random steps first")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="subsequences per update")
    p.add_argument("--eval-every", type=int, default=d.eval_every, help="agent steps between evals")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, help="episodes per eval")
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=d.checkpoint_every,
        help="agent steps between resumable checkpoints",
    )
    p.add_argument("--seed", type=int, default=d.seed, help="random seed")
    p.add_argument("--action-cost", type=float, default=d.action_cost, help="lambda of the cost")
    p.add_argument("--action-threshold", type=float, default=d.action_threshold, help="c of it")
    p.add_argument(
        "--target-return",
        type=float,
        default=d.target_return,
        help="stop after --target-count evals in a row at this return (0: never)",
    )
    p.add_argument("--target-count", type=int, default=d.target_count, help="see --target-return")
    p.add_argument("--latent-dim", type=int, default=m.latent_dim, help="latent size")
    p.add_argument("--hidden-dim", type=int, default=m.hidden_dim, help="MLP hidden units")
    p.add_argument("--enc-dim", type=int, default=m.enc_dim, help="encoder hidden units")
    p.add_argument("--num-q", type=int, default=m.num_q, help="Q heads")
    p.add_argument("--act", choices=["silu", "mish"], default=m.act, help="hidden activation")
    p.add_argument(
        "--dtype",
        choices=["fp32", "bf16"],
        default=None,
        help="update precision (default bf16; may change on --resume)",
    )
    p.add_argument("--lr", type=float, default=m.lr, help="Adam learning rate")
    # One thread: on 2 shared cores, 2 threads ran 10x slower whenever another job was busy.
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--smoke", action="store_true", help="tiny model and 1 episode (a test)")
    p.add_argument(
        "--export-only", action="store_true", help="export from the run folder, no training"
    )
    p.add_argument(
        "--export-to",
        default=None,
        help="write weights + manifest here after training "
        "or with --export-only (default checkpoints/walker.safetensors with --export-only)",
    )
    p.add_argument(
        "--export-which", choices=["best", "latest"], default="best", help="which weights to export"
    )
    return p


def cli(argv: list[str] | None = None) -> int:
    """Entry point of `rwm-lab train walker`."""
    args = parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    run = Path(args.out)
    if args.export_only:
        dest = Path(args.export_to or "checkpoints/walker.safetensors")
        man = export(run, dest, args.export_which)
        print(
            f"exported {dest} (agent steps {man['agent_steps']}, "
            f"eval {man['evaluation'].get('mean_return')})"
        )
        return 0
    if args.resume:
        _, _, saved = load_checkpoint(run)
        cfg = TrainConfig(**saved["train_config"])
        cfg = dataclasses.replace(
            cfg,
            steps=args.steps or cfg.steps,
            target_return=args.target_return,
            target_count=args.target_count,
        )
        model_cfg = TDMPC2Config(**saved["model_config"])
        model_cfg = dataclasses.replace(model_cfg, dtype=args.dtype or model_cfg.dtype)
    else:
        cfg = TrainConfig(
            **{
                f.name: getattr(args, f.name) if f.name != "steps" else (args.steps or f.default)
                for f in dataclasses.fields(TrainConfig)
            }
        )
        model_cfg = TDMPC2Config(
            latent_dim=args.latent_dim,
            hidden_dim=args.hidden_dim,
            enc_dim=args.enc_dim,
            num_q=args.num_q,
            act=args.act,
            dtype=args.dtype or "bf16",
            lr=args.lr,
        )
        if args.smoke:
            cfg = dataclasses.replace(
                cfg,
                steps=args.steps or 500,
                seed_steps=200,
                batch_size=16,
                eval_every=500,
                eval_episodes=1,
                checkpoint_every=500,
            )
            model_cfg = dataclasses.replace(model_cfg, latent_dim=16, hidden_dim=32, enc_dim=32)
    command = ["rwm-lab", "train", "walker", *(sys.argv[1:] if argv is None else argv)]
    state = train(run, cfg, model_cfg, args.resume, command)
    if args.export_to:
        export(run, Path(args.export_to), args.export_which)
    print(f"done: {state['step']} agent steps, best eval {state['best_return']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
