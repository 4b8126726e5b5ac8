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
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from torch import nn

from rwm_lab.agents.checkpoint import CheckpointError, load_checked_path
from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.sac import HumanoidWalkAgent
from rwm_lab.agents.world_models import (
    FitConfig,
    StateWorldModel,
    build_model,
)
from rwm_lab.config.scene import PROJECT_DIR, SceneError, load_scene
from rwm_lab.core.world_model import soft_ce, two_hot_inv
from rwm_lab.envs.registry import build_env
from rwm_lab.envs.standing import reset_to_standing, state_features
from rwm_lab.training.options import add_options, build
from rwm_lab.training.runfolder import atomic_write, git_commit, write_manifest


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


# ---- data ---------------------------------------------------------------------------------


@dataclass
class Rollouts:
    """Episodes of the base policy, flattened: features (sum T_i + 1, F), actions (sum T_i, A)."""

    features: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    lengths: np.ndarray
    """(E,) agent steps per episode."""
    fell: np.ndarray
    """(E,) whether the episode ended in a fall."""

    def starts(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """(feature index, action index) of every subsequence of `horizon` steps in an episode."""
        f_idx, a_idx = [], []
        f0 = a0 = 0
        for T in self.lengths:
            n = max(int(T) - horizon + 1, 0)
            f_idx.append(f0 + np.arange(n))
            a_idx.append(a0 + np.arange(n))
            f0, a0 = f0 + int(T) + 1, a0 + int(T)
        return np.concatenate(f_idx), np.concatenate(a_idx)

    def subset(self, episodes: np.ndarray) -> Rollouts:
        """The given episodes only."""
        f_off = np.concatenate([[0], np.cumsum(self.lengths + 1)])
        a_off = np.concatenate([[0], np.cumsum(self.lengths)])

        def pick(x: np.ndarray, off: np.ndarray, extra: int) -> np.ndarray:
            return np.concatenate([x[off[e] : off[e] + self.lengths[e] + extra] for e in episodes])

        return Rollouts(
            pick(self.features, f_off, 1),
            pick(self.actions, a_off, 0),
            pick(self.rewards, a_off, 0),
            self.lengths[episodes],
            self.fell[episodes],
        )


def collect_rollouts(
    env,
    controller,
    steps: int,
    noise_levels,
    noise_corr,
    seed: int,
    episode_steps: int = 0,
    progress=None,
    policy=None,
) -> Rollouts:
    """Base-policy episodes from standing initial states with AR(1) Gaussian action noise; the
    episodes cycle through noise_levels x noise_corr. No perturbation.

    `controller` (an `LQRStandController`) gives the standing pose and the features' reference;
    `policy` (state obs -> action, NumPy) is the base policy, by default `controller.act`."""
    policy = policy or controller.act
    rng = np.random.default_rng([seed, 17])
    feats, acts, rews, lengths, fell = [], [], [], [], []
    done_steps, episode = 0, 0
    bound = env.action_bound
    while done_steps < steps:
        sigma = noise_levels[episode % len(noise_levels)]
        corr = noise_corr[(episode // len(noise_levels)) % len(noise_corr)]
        obs = reset_to_standing(env, seed * 100_003 + episode, controller.q_ref)
        ep_f, ep_a, ep_r = [state_features(controller, obs)], [], []
        noise = rng.normal(0.0, sigma, env.action_dim)
        done, limit = False, episode_steps or env.episode_steps
        while not done and done_steps < steps and len(ep_a) < limit:
            a = np.clip(policy(obs) + noise, -bound, bound)
            obs, r, done, _ = env.step(a)
            ep_f.append(state_features(controller, obs))
            ep_a.append(a)
            ep_r.append(r)
            noise = corr * noise + np.sqrt(1 - corr**2) * rng.normal(0.0, sigma, env.action_dim)
            done_steps += 1
            if progress is not None:
                progress(1)
        feats.append(np.asarray(ep_f))
        acts.append(np.asarray(ep_a))
        rews.append(np.asarray(ep_r))
        lengths.append(len(ep_a))
        fell.append(bool(getattr(env, "fell", False)))
        episode += 1
    return Rollouts(
        np.concatenate(feats).astype(np.float32),
        np.concatenate(acts).astype(np.float32),
        np.concatenate(rews).astype(np.float32),
        np.asarray(lengths),
        np.asarray(fell),
    )


def split(data: Rollouts, val_fraction: float, seed: int) -> tuple[Rollouts, Rollouts]:
    """Whole episodes held out for validation (at least one)."""
    n = len(data.lengths)
    order = np.random.default_rng([seed, 23]).permutation(n)
    n_val = max(1, round(val_fraction * n)) if n > 1 else 0
    return data.subset(np.sort(order[n_val:])), data.subset(np.sort(order[:n_val]))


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
    rng = np.random.default_rng([cfg.seed, 31])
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
    pick = np.random.default_rng([cfg.seed, 43]).choice(
        len(a_idx), min(samples, len(a_idx)), replace=False
    )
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
        pick = np.random.default_rng([seed, 41]).choice(len(f_idx), max_samples, replace=False)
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
    atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))


# ---- the command ------------------------------------------------------------------------------


CONFIGS = (FitConfig,)
"""The config dataclasses whose fields are this trainer's options."""


def parser() -> argparse.ArgumentParser:
    """Every option of `rwm-lab train world-model`: the scene, the output, one per `FitConfig`
    field."""
    p = argparse.ArgumentParser(
        prog="rwm-lab train world-model",
        description="Fit RWM's encoder and latent dynamics to rollouts of the scene's base policy "
        "(LQR stand controller, or a SAC policy on the state-observation humanoid) with Gaussian "
        "exploration noise, no perturbation, standing initial states. Writes weights "
        "(safetensors) and a manifest (.json) beside them.",
    )
    p.add_argument(
        "scene",
        metavar="SCENE",
        help="scene name or .toml path (agent kind lqr or sac, state observations)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene value, e.g. --set agent.checkpoint=runs/x.safetensors "
        "(repeatable; validated like the scene file)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="weights path (default: the scene's agent.checkpoint for lqr, "
        "agent.world_model for sac); the manifest goes to the same path with .json",
    )
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    for cls in CONFIGS:
        add_options(p, cls)
    return p


def cli(argv: list[str] | None = None) -> int:
    """Entry point of `rwm-lab train world-model`."""
    cpu0 = time.process_time()
    args = parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    try:
        scene = load_scene(args.scene, args.overrides)
        cfg = build(FitConfig, args)
    except (SceneError, ValueError) as exc:
        print(f"rwm-lab train world-model: error: {exc}", file=sys.stderr)
        return 2
    if scene.agent.kind not in ("lqr", "sac", "mppi", "bc") or scene.env.obs_mode != "state":
        print(
            f"rwm-lab train world-model: error: scene {scene.name!r} has agent.kind="
            f"{scene.agent.kind!r}, env.obs_mode={scene.env.obs_mode!r}; accepted: an lqr, "
            "sac, mppi or bc agent on a state-observation humanoid",
            file=sys.stderr,
        )
        return 2
    wm_key = "checkpoint" if scene.agent.kind == "lqr" else "world_model"
    out = args.out or (
        scene.checkpoint_path() if wm_key == "checkpoint" else scene.world_model_path()
    )
    if not args.out and not getattr(scene.agent, wm_key):
        out = PROJECT_DIR / "checkpoints" / f"{scene.name}-wm.safetensors"
    torch.manual_seed(cfg.seed)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    env = build_env(scene, cfg.seed)
    controller = compute_standing_lqr(env)
    try:
        policy, base = _base_policy(scene, env)
    except (CheckpointError, ValueError) as exc:
        print(f"rwm-lab train world-model: error: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    data = collect_rollouts(
        env,
        controller,
        cfg.steps,
        cfg.noise_levels,
        cfg.noise_corr,
        cfg.seed,
        cfg.episode_steps,
        policy=policy,
    )
    t_collect = time.perf_counter() - t0
    train, val = split(data, 0.1, cfg.seed)
    say(
        f"rollouts: {cfg.steps} agent steps, {len(data.lengths)} episodes "
        f"({int(data.fell.sum())} falls) in {t_collect:.0f} s"
    )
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
    save_world_model(Path(out), model, cfg, controller.q_ref)
    manifest = {
        "command": ["rwm-lab", "train", "world-model", *(sys.argv[1:] if argv is None else argv)],
        "scene": scene.name,
        "latent": cfg.latent,
        "seed": cfg.seed,
        "agent_steps": cfg.steps,
        "episodes": len(data.lengths),
        "falls_in_data": int(data.fell.sum()),
        "train_transitions": int(train.lengths.sum()),
        "validation_transitions": int(val.lengths.sum()),
        "updates": history[-1]["update"] + 1,
        "wall_time_s": {"rollouts": round(t_collect, 1), "fit": round(t_fit, 1)},
        "validation": metrics,
        "final_losses": history[-1],
        "action_singular_values": singular_values,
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
    say(f"wrote {out} and {write_manifest(Path(out), manifest)}")
    return 0


def _base_policy(scene, env) -> tuple:
    """(policy: state obs -> action in NumPy, or None for the LQR's own; manifest entries) of
    the scene's base policy (none for lqr, so humanoid-stand's manifest is unchanged)."""
    if scene.agent.kind == "lqr":
        return None, {}
    if scene.agent.kind == "mppi":  # the planner (slow: ~0.1-0.3 s an agent step)
        from rwm_lab.agents.mppi import MPPIPlanner

        ref = compute_standing_lqr(env)
        planner = MPPIPlanner(scene.agent, env, ref.q_ref, ref.u_ref, scene.run.seed)
        return planner.act, {"base_policy": {"kind": "mppi"}}
    path = load_checked_path(scene)
    if scene.agent.kind == "bc":
        from rwm_lab.agents.bc import BCPolicy

        bc = BCPolicy.load(path)

        @torch.no_grad()
        def distilled(obs: np.ndarray) -> np.ndarray:
            return bc(torch.from_numpy(obs).float()).numpy().astype(np.float64)

        return distilled, {"base_policy": {"kind": "bc", "checkpoint": scene.agent.checkpoint}}
    agent = HumanoidWalkAgent.load(path, env=env)
    if agent.obs_dim != env.obs_dim:
        raise ValueError(
            f"SAC policy {str(path)!r} takes {agent.obs_dim} observations, the "
            f"scene's state has {env.obs_dim}; accepted: a --residual-lqr policy"
        )

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        return agent.base_action(torch.from_numpy(obs)).numpy()

    return policy, {
        "base_policy": {
            "kind": "sac",
            "checkpoint": scene.agent.checkpoint,
            "residual_scale": agent.residual.scale if agent.residual else None,
        }
    }


if __name__ == "__main__":
    sys.exit(cli())
