"""Fit RWM's world model to a base policy's rollouts (`rwm-lab train world-model SCENE`).

Paper section 5.2 and its limitations anticipate it: RWM needs an encoder `z = e(s)` and latent
dynamics `zhat' = F(z, a)`, but any base policy can supply the data. Here the base policy is the
scene's: the LQR stand controller (agent kind `lqr`) or a SAC policy on the state-observation
humanoid (kind `sac`, e.g. humanoid-walk's LQR + residual), run from standing initial states
without perturbation, with Gaussian exploration noise on the action at several levels (white and
temporally correlated).
Two latents (`--latent`):

- `state`: z = the state features normalised by the data's mean and std; F is a residual MLP,
  z' = z + f(z, a), trained on an H-step rollout loss.
- `learned`: TD-MPC2's recipe without the value function: a SimNorm encoder, SimNorm latent
  dynamics and a two-hot reward head (which grounds the latent) trained with TD-MPC2's
  rho-weighted consistency and reward losses over H steps (targets encoded without gradient).

Both read `envs.standing.state_features` (the state relative to the heading-aligned reference pose).
Output: weights-only safetensors (config in its metadata) and a JSON manifest beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from torch import nn

from rwm_lab.agents.checkpoint import CheckpointError
from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.registry import build_agent
from rwm_lab.agents.world_models import (
    FitConfig,
    StateWorldModel,
    build_model,
)
from rwm_lab.config import options
from rwm_lab.config.options import UsageError
from rwm_lab.config.program import guarded
from rwm_lab.config.scene import PROJECT_DIR, load_scene
from rwm_lab.core.world_model import soft_ce, two_hot_inv
from rwm_lab.envs.perturbed import PerturbedEnv
from rwm_lab.envs.registry import build_env
from rwm_lab.envs.seeds import stream
from rwm_lab.training.artefacts import (
    ExportRefused,
    check_destination,
    check_world_model_fit,
    export_checked,
)
from rwm_lab.training.options import add_options, build
from rwm_lab.training.runfolder import git_commit, write_manifest
from rwm_lab.training.world_model_data import (  # noqa: F401 (the trainer's names, kept here)
    EpisodeInterrupted,
    EpisodeStore,
    Rollouts,
    branch,
    branch_for_fit,
    collect_rollouts,
    episode_settings,
    rollout_episode,
    split,
)


def model_loss(
    model: nn.Module,
    feats: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    cfg: FitConfig,
) -> tuple[torch.Tensor, dict]:
    """Loss on (H+1, B, F) features, (H, B, A) actions, (H, B, 1) rewards; returns metrics."""
    H = actions.shape[0]
    if model.kind == "state":
        targets = model.encode(feats[1:])
    else:
        with torch.no_grad():
            targets = model.encode(feats[1:])
    z = model.encode(feats[0])
    zs, consistency = [z], 0.0
    for t in range(H):
        z = model.next(z, actions[t])
        consistency = consistency + F.mse_loss(z, targets[t]) * cfg.rho**t
        zs.append(z)
    consistency = consistency / H
    if model.kind == "state":
        return consistency, {"consistency_loss": float(consistency.detach())}
    rho = (cfg.rho ** torch.arange(H, dtype=torch.float32)).view(H, 1, 1)
    reward_loss = soft_ce(model.reward(torch.stack(zs[:-1]), actions), rewards) * rho
    reward_loss = reward_loss.mean(dim=(1, 2)).sum() / H
    total = cfg.consistency_coef * consistency + cfg.reward_coef * reward_loss
    return total, {
        "consistency_loss": float(consistency.detach()),
        "reward_loss": float(reward_loss.detach()),
    }


def _batch(data: Rollouts, f_idx, a_idx, horizon: int):
    steps_f = f_idx[None, :] + np.arange(horizon + 1)[:, None]
    steps_a = a_idx[None, :] + np.arange(horizon)[:, None]
    return (
        torch.from_numpy(data.features[steps_f]),
        torch.from_numpy(data.actions[steps_a]),
        torch.from_numpy(data.rewards[steps_a])[..., None],
    )


# ---- fitting and validation -----------------------------------------------------------------


def fit(model: nn.Module, train: Rollouts, cfg: FitConfig, progress=None) -> list[dict]:
    """Adam on the H-step loss; the normaliser comes from the training features."""
    with torch.no_grad():
        model.mean.copy_(torch.from_numpy(train.features.mean(0)))
        # A floor keeps near-constant features (e.g. the aligned heading) from blowing up.
        std = torch.from_numpy(train.features.std(0))
        model.std.copy_(std.clamp(min=1e-2 * float(std.max())))
    groups = [{"params": model._dynamics.parameters()}]
    if model.kind == "learned":
        groups += [
            {"params": model._encoder.parameters(), "lr": cfg.lr * cfg.enc_lr_scale},
            {"params": model._reward.parameters()},
        ]
    opt = torch.optim.Adam(groups, lr=cfg.lr)
    f_idx, a_idx = train.starts(cfg.horizon)
    updates = max(1, int(cfg.epochs * len(f_idx) / cfg.batch_size))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, updates, eta_min=cfg.lr * 0.05)
    rng = stream(cfg.seed, "fit")
    history = []
    model.train()
    for i in range(updates):
        pick = rng.integers(0, len(f_idx), cfg.batch_size)
        loss, metrics = model_loss(
            model, *_batch(train, f_idx[pick], a_idx[pick], cfg.horizon), cfg
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        if i % 200 == 0 or i == updates - 1:
            history.append({"update": i, **metrics})
        if progress is not None:
            progress(1)
    model.eval()
    return history


def whiten_actions(
    model: StateWorldModel, train: Rollouts, cfg: FitConfig, samples: int = 2000
) -> list[float]:
    """`set_action_whitening` on training transitions (all episodes: on humanoid-stand's dev
    seeds this beat whitening on the standing episodes only, 4 vs 8 falls in 20); the singular
    values of dF/da before it."""
    f_idx, a_idx = train.starts(1)
    pick = stream(cfg.seed, "whitening").choice(len(a_idx), min(samples, len(a_idx)), replace=False)
    eig = model.set_action_whitening(
        torch.from_numpy(train.features[f_idx[pick]]),
        torch.from_numpy(train.actions[a_idx[pick]]),
        cfg.whiten,
    )
    return [float(x) for x in eig[: model.action_dim].clamp(min=0).sqrt()]


@torch.no_grad()
def validate(
    model: nn.Module, data: Rollouts, horizon: int, max_samples: int = 20_000, seed: int = 0
) -> dict:
    """k-step latent prediction errors (k = 1..horizon), F rolled open-loop with the recorded
    actions: `mse_k` = mean over dimensions of (zhat_{t+k} - z_{t+k})^2 and `nmse_k` = that over
    the persistence baseline's (z_t - z_{t+k})^2, which makes the two latents comparable."""
    f_idx, a_idx = data.starts(horizon)
    if len(f_idx) > max_samples:
        pick = stream(seed, "validation").choice(len(f_idx), max_samples, replace=False)
        f_idx, a_idx = f_idx[pick], a_idx[pick]
    feats, actions, rewards = _batch(data, f_idx, a_idx, horizon)
    z = model.encode(feats)
    out, zhat = {}, z[0]
    for k in range(1, horizon + 1):
        zhat = model.next(zhat, actions[k - 1])
        mse = float(((zhat - z[k]) ** 2).mean())
        base = float(((z[0] - z[k]) ** 2).mean())
        out[f"mse_{k}"], out[f"nmse_{k}"] = mse, mse / max(base, 1e-30)
    if model.kind == "learned":
        r = two_hot_inv(model.reward(z[0], actions[0]))
        out["reward_mae"] = float((r - rewards[0]).abs().mean())
    out["samples"] = len(f_idx)
    return out


# ---- files ------------------------------------------------------------------------------------


def save_world_model(path: Path, model: nn.Module, cfg: FitConfig, q_ref: np.ndarray) -> None:
    """Weights-only safetensors; the config, sizes and the features' reference pose in metadata."""
    meta = {
        "kind": model.kind,
        "config": json.dumps(dataclasses.asdict(cfg)),
        "feature_dim": str(model.feature_dim),
        "action_dim": str(model.action_dim),
        "q_ref": json.dumps([float(x) for x in q_ref]),
    }
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    export_checked(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))


# ---- the command ------------------------------------------------------------------------------


CONFIGS = (FitConfig,)
"""The config dataclasses whose fields are this trainer's options."""


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """The options of `rwm-lab train world-model` besides `FitConfig`'s fields."""

    scene: str = dataclasses.field(metadata={"positional": True, "metavar": "SCENE"})
    """scene name or .toml path (agent kind lqr or sac, state observations)"""
    overrides: tuple[str, ...] = dataclasses.field(
        default=(), metadata={"flag": "--set", "append": True, "metavar": "KEY=VALUE"}
    )
    """override a scene value, e.g. --set agent.checkpoint=runs/x.safetensors (repeatable;
    validated like the scene file)"""
    out: Path | None = dataclasses.field(default=None, metadata={"nonempty": True})
    """weights path (default: the scene's agent.checkpoint for lqr, agent.world_model for
    sac, unless that lies in the lab's checkpoints/ folder: name those with --out); the
    manifest goes to the same path with .json"""
    overwrite: bool = False
    """replace a weights file (and its manifest) that exists"""
    data: Path | None = dataclasses.field(default=None, metadata={"metavar": "DIR"})
    """keep the rollouts in DIR/episodes, one file per episode as it ends: a collection stopped
    (Ctrl-C; SIGTERM or SIGHUP through rwm-lab) keeps every episode, and one run again with the
    same --seed goes on until that seed has --steps; the fit reads every seed's episodes in DIR"""
    collect_only: bool = False
    """with --data: collect, do not fit"""
    no_collect: bool = False
    """with --data: fit on the episodes already in DIR, collect nothing"""
    threads: int = dataclasses.field(default=1, metadata={"range": (1, 1024)})
    """torch intra-op threads"""
    quiet: bool = False
    """no progress output"""


def parser() -> argparse.ArgumentParser:
    """Every option of `rwm-lab train world-model`: `FitOptions`, one per `FitConfig` field."""
    p = options.Parser(
        prog="rwm-lab train world-model",
        description="Fit RWM's encoder and latent dynamics to rollouts of the scene's base policy "
        "(LQR stand controller, or a SAC policy on the state-observation humanoid) with Gaussian "
        "exploration noise, no perturbation, standing initial states. Writes weights "
        "(safetensors) and a manifest (.json) beside them.",
    )
    options.add_options(p, FitOptions, group=False)
    for cls in CONFIGS:
        add_options(p, cls)
    return p


def cli(argv: list[str] | None = None) -> int:
    """Entry point of `rwm-lab train world-model`, inside the command line's error boundary (a
    user error: one line on stderr, exit 2)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    return guarded(lambda: _cli([a for a in argv if a != "--debug"]), debug)


def _inputs(args) -> tuple:
    """(scene, FitConfig, weights path) of the command line; UsageError naming what is wrong."""
    if (args.collect_only or args.no_collect) and args.data is None:
        raise UsageError("--collect-only and --no-collect need --data DIR")
    if args.collect_only and args.no_collect:
        raise UsageError("--collect-only with --no-collect does nothing; accepted: one of them")
    scene = load_scene(args.scene, args.overrides)
    try:
        cfg = build(FitConfig, args)
    except ValueError as exc:
        raise UsageError(options.with_flags(str(exc), FitConfig)) from None
    if scene.agent.kind not in ("lqr", "sac", "mppi", "bc") or scene.env.obs_mode != "state":
        raise UsageError(
            f"scene {scene.name!r} has agent.kind={scene.agent.kind!r}, env.obs_mode="
            f"{scene.env.obs_mode!r}; accepted: an lqr, sac, mppi or bc agent on a "
            "state-observation humanoid"
        )
    wm_key = "checkpoint" if scene.agent.kind == "lqr" else "world_model"
    out = args.out or (
        scene.checkpoint_path() if wm_key == "checkpoint" else scene.world_model_path()
    )
    if not args.out and not getattr(scene.agent, wm_key):
        out = PROJECT_DIR / "checkpoints" / f"{scene.name}-wm.safetensors"
    if not args.collect_only:  # checked first: a refused file costs no rollouts
        check_destination(out, args.overwrite, bool(args.out), "--out")
    return scene, cfg, Path(out)


def _cli(argv: list[str]) -> int:
    cpu0 = time.process_time()
    args = parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    scene, cfg, out = _inputs(args)
    torch.manual_seed(cfg.seed)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    env = PerturbedEnv(build_env(scene, cfg.seed))
    controller = compute_standing_lqr(env)
    try:
        policy, base, reset = _base_policy(scene, env)
    except (CheckpointError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    t0 = time.perf_counter()
    store = None if args.data is None else EpisodeStore(args.data)
    if store is None:
        data = collect_rollouts(
            env,
            controller,
            cfg.steps,
            cfg.noise_levels,
            cfg.noise_corr,
            cfg.seed,
            cfg.episode_steps,
            policy=policy,
            gain_levels=cfg.gain_levels,
            reset=reset,
        )
    else:
        data = _stored_rollouts(args, store, env, controller, cfg, say, policy, reset, base)
        if data is None:  # --collect-only
            return 0
    t_collect = time.perf_counter() - t0
    say(
        f"rollouts: {int(data.lengths.sum())} agent steps, {len(data.lengths)} episodes "
        f"({int(data.fell.sum())} falls) in {t_collect:.0f} s"
    )
    facts = _fit_and_save(env, controller, data, cfg, out, say)
    manifest = {
        "command": ["rwm-lab", "train", "world-model", *argv],
        "scene": scene.name,
        "latent": cfg.latent,
        "seed": cfg.seed,
        "agent_steps": int(data.lengths.sum()),
        "episodes": len(data.lengths),
        "data": None if store is None else str(args.data),
        "collection": None if store is None else store.collection(),
        **facts,
        "config": dataclasses.asdict(cfg),
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "mujoco": mujoco.__version__,
        },
        "cpu_hours": (time.process_time() - cpu0) / 3600,
        "git_commit": git_commit(),
        **base,
    }
    manifest["wall_time_s"]["rollouts"] = round(t_collect, 1)
    say(f"wrote {out} and {write_manifest(out, manifest)}")
    return 0


def _stored_rollouts(args, store, env, controller, cfg, say, policy, reset, base):
    """The episodes in `--data` after collecting the missing ones (None with --collect-only);
    UsageError when the folder cannot be used or holds fewer than 2 episodes."""
    try:
        if not args.no_collect:
            store.collect(env, controller, policy or controller.act, cfg, say, reset, base)
        if args.collect_only:
            return None
        data = store.load()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if data is None or len(data.lengths) < 2:
        raise UsageError(
            f"{str(store.folder)!r} holds {0 if data is None else len(data.lengths)} episodes; "
            "accepted: at least 2 (collect them without --no-collect)"
        )
    return data


def _fit_and_save(env, controller, data, cfg, out: Path, say) -> dict:
    """Fit the model on `data` (with branches when asked), save it at `out`; the manifest's
    entries on the fit, in its order."""
    train, val = split(data, 0.1, cfg.seed)
    n_branch = 0
    if cfg.branches:
        t_b = time.perf_counter()
        extra = branch_for_fit(env, controller, train, cfg)
        n_branch = len(extra.lengths)
        say(
            f"branches: {n_branch} segments of {cfg.horizon} steps in {time.perf_counter() - t_b:.0f} s"
        )
        train = Rollouts.join([train, extra])
    model = build_model(cfg, data.features.shape[1], data.actions.shape[1])
    t1 = time.perf_counter()
    history = fit(model, train, cfg)
    singular_values = None
    if model.kind == "state" and cfg.whiten > 0:
        singular_values = whiten_actions(model, train, cfg)
    t_fit = time.perf_counter() - t1
    metrics = validate(model, val, cfg.horizon)
    say(
        f"fit: {history[-1]['update'] + 1} updates in {t_fit:.0f} s; validation "
        + ", ".join(f"{k} {v:.3g}" for k, v in metrics.items())
    )
    try:  # the sanity floor (training.artefacts): nothing written below it
        check_world_model_fit(history, metrics, model.state_dict(), cfg.horizon)
    except ExportRefused as exc:
        raise ExportRefused(f"{out}: {exc}") from None
    save_world_model(out, model, cfg, controller.q_ref)
    return {
        "branch_segments": n_branch,
        "falls_in_data": int(data.fell.sum()),
        "train_transitions": int(train.lengths.sum()) - n_branch * cfg.horizon,
        "validation_transitions": int(val.lengths.sum()),
        "updates": history[-1]["update"] + 1,
        "wall_time_s": {"rollouts": None, "fit": round(t_fit, 1)},
        "validation": metrics,
        "final_losses": history[-1],
        "action_singular_values": singular_values,
    }


def _base_policy(scene, env) -> tuple:
    """(policy: state obs -> action in NumPy; manifest entries; a reset between episodes or
    None) of the scene's base policy, as `agents.registry.build_agent` builds it alone."""
    pi0 = build_agent(scene, env, world_model=False)
    return pi0.act, pi0.manifest, pi0.reset


if __name__ == "__main__":
    sys.exit(cli())
