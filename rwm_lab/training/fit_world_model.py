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
    states: np.ndarray | None = None
    """(sum T_i + 1, nq + nv) the observed states [qpos, qvel] beside the features (branches
    start from them), or None."""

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
            None if self.states is None else pick(self.states, f_off, 1),
        )

    @staticmethod
    def join(parts: list[Rollouts]) -> Rollouts:
        """One set of episodes from several (states kept only if every part has them)."""
        states = [p.states for p in parts]
        return Rollouts(
            np.concatenate([p.features for p in parts]),
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.rewards for p in parts]),
            np.concatenate([p.lengths for p in parts]),
            np.concatenate([p.fell for p in parts]),
            None if any(x is None for x in states) else np.concatenate(states),
        )


def episode_settings(cfg: FitConfig, episode: int) -> tuple[float, float, float]:
    """(noise std, noise correlation, gain level) of an episode: episodes cycle through
    noise_levels, then noise_corr, then gain_levels."""
    L, C = len(cfg.noise_levels), len(cfg.noise_corr)
    return (
        cfg.noise_levels[episode % L],
        cfg.noise_corr[(episode // L) % C],
        cfg.gain_levels[(episode // (L * C)) % len(cfg.gain_levels)],
    )


class EpisodeInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM / SIGHUP, which `rwm-lab` turns into it) during an episode: `part` is
    the episode up to its last whole step."""

    def __init__(self, part: Rollouts):
        super().__init__()
        self.part = part


def rollout_episode(
    env, controller, policy, cfg: FitConfig, episode: int, rng, steps: int, reset=None
) -> Rollouts:
    """One base-policy episode (at most `steps` agent steps) from the standing state of seed
    `cfg.seed` and this episode index, with `episode_settings`' action noise and gains;
    `reset()`, if given, starts the policy afresh (the planner's plan). An interrupt raises
    `EpisodeInterrupted` with the steps done (not a fall)."""
    sigma, corr, level = episode_settings(cfg, episode)
    obs = reset_to_standing(env, cfg.seed * 100_003 + episode, controller.q_ref)
    if reset is not None:
        reset()
    gains = rng.uniform(level, 1.0, env.action_dim) if level < 1.0 else None
    ep_s, ep_a, ep_r = [obs], [], []
    noise = rng.normal(0.0, sigma, env.action_dim)
    done, limit, bound = False, min(cfg.episode_steps or env.episode_steps, steps), env.action_bound
    try:
        while not done and len(ep_a) < limit:
            a = np.clip(policy(obs) + noise, -bound, bound)
            if gains is not None:
                a = gains * a
            obs, r, done, _ = env.step(a)
            ep_s.append(obs)
            ep_a.append(a)
            ep_r.append(r)
            noise = corr * noise + np.sqrt(1 - corr**2) * rng.normal(0.0, sigma, env.action_dim)
    except KeyboardInterrupt as exc:
        n = min(len(ep_a), len(ep_r), len(ep_s) - 1)  # the steps recorded whole
        part = _episode(controller, ep_s[: n + 1], ep_a[:n], ep_r[:n], False, env.action_dim)
        raise EpisodeInterrupted(part) from exc
    return _episode(controller, ep_s, ep_a, ep_r, bool(getattr(env, "fell", False)), env.action_dim)


def _episode(controller, states, actions, rewards, fell: bool, action_dim: int) -> Rollouts:
    states = np.asarray(states)
    return Rollouts(
        state_features(controller, states).astype(np.float32),
        np.asarray(actions, dtype=np.float32).reshape(-1, action_dim),
        np.asarray(rewards, dtype=np.float32),
        np.asarray([len(actions)]),
        np.asarray([fell]),
        states.astype(np.float32),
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
    gain_levels=(1.0,),
    reset=None,
) -> Rollouts:
    """Base-policy episodes from standing initial states with AR(1) Gaussian action noise; the
    episodes cycle through noise_levels x noise_corr (x gain_levels). No perturbation.

    `controller` (an `LQRStandController`) gives the standing pose and the features' reference;
    `policy` (state obs -> action, NumPy) is the base policy, by default `controller.act`. One
    random stream runs through every episode (`EpisodeStore` gives each its own)."""
    cfg = FitConfig(  # the episodes' settings (rollout_episode reads no `steps`)
        noise_levels=tuple(noise_levels),
        noise_corr=tuple(noise_corr),
        gain_levels=tuple(gain_levels),
        episode_steps=episode_steps,
        seed=seed,
    )
    policy = policy or controller.act
    rng = np.random.default_rng([seed, 17])
    parts, done_steps = [], 0
    while done_steps < steps:
        part = rollout_episode(
            env, controller, policy, cfg, len(parts), rng, steps - done_steps, reset=reset
        )
        parts.append(part)
        done_steps += int(part.lengths[0])
        if progress is not None:
            progress(int(part.lengths[0]))
    return Rollouts.join(parts)


class EpisodeStore:
    """Rollout episodes kept one file each in a folder (`--data DIR`): `DIR/episodes/
    s{seed}-e{episode}.npz`, each written whole (atomically) as it ends, so that a collection
    stopped at any time keeps every finished episode, and a new one with the same seed goes on
    from the next episode. Each episode draws its noise and gains from its own random stream."""

    def __init__(self, folder: Path):
        self.folder = Path(folder) / "episodes"

    def files(self, seed: int | None = None) -> list[Path]:
        pattern = "s*-e*.npz" if seed is None else f"s{seed}-e*.npz"
        return sorted(self.folder.glob(pattern))

    def collection(self) -> dict:
        """How the stored episodes were collected: episodes and agent steps per (seed, noise,
        correlation, gain level), the base policy, and the collection's seconds in all."""
        groups: dict[str, dict] = {}
        wall, policies = 0.0, set()
        for path in self.files():
            with np.load(path, allow_pickle=False) as f:
                info = json.loads(str(f["info"])) if "info" in f.files else {}
                steps = int(f["lengths"].sum())
            key = json.dumps({k: info.get(k) for k in ("seed", "noise", "corr", "gain_level")})
            g = groups.setdefault(key, {**json.loads(key), "episodes": 0, "agent_steps": 0})
            g["episodes"] += 1
            g["agent_steps"] += steps
            wall += info.get("wall_s", 0.0)
            policies.add(json.dumps(info.get("base_policy")))
        return {
            "settings": list(groups.values()),
            "base_policy": [json.loads(x) for x in sorted(policies)],
            "wall_s": round(wall, 1),
        }

    def load(self, seed: int | None = None) -> Rollouts | None:
        """Every stored episode (of one seed), or None if there is none."""
        parts = []
        for path in self.files(seed):
            try:
                with np.load(path, allow_pickle=False) as f:
                    parts.append(
                        Rollouts(
                            f["features"],
                            f["actions"],
                            f["rewards"],
                            f["lengths"],
                            f["fell"],
                            f["states"],
                        )
                    )
            except (OSError, KeyError, ValueError) as exc:
                raise ValueError(
                    f"episode file {str(path)!r} is unreadable ({exc}); accepted: files that "
                    "`rwm-lab train world-model --data` wrote (delete this one to go on)"
                ) from exc
        return Rollouts.join(parts) if parts else None

    def collect(self, env, controller, policy, cfg: FitConfig, say, reset=None, base=None) -> None:
        """Episodes of seed `cfg.seed` until this seed has `cfg.steps` agent steps stored; each
        file keeps how it was collected (`info`: seed, episode, noise, gain level, seconds, and
        the manifest entries `base` of the base policy). An interrupt keeps the episode it cut,
        then goes on up (`rwm-lab` exits 128 + the signal's number)."""
        base = base or {}
        done = self.load(cfg.seed)
        steps = 0 if done is None else int(done.lengths.sum())
        episode = len(self.files(cfg.seed))
        if steps:
            say(f"data: {steps} agent steps of seed {cfg.seed} stored in {episode} episodes")
        pending = None  # an episode ended or cut and not yet in its file
        try:
            while steps < cfg.steps:
                t0 = time.perf_counter()
                rng = np.random.default_rng([cfg.seed, 17, episode])
                try:
                    pending = rollout_episode(
                        env, controller, policy, cfg, episode, rng, cfg.steps - steps, reset
                    )
                except EpisodeInterrupted as stopped:
                    pending = stopped.part
                    raise
                self._save(pending, cfg, episode, base, time.perf_counter() - t0)
                part, pending = pending, None
                episode += 1
                steps += int(part.lengths[0])
                say(
                    f"episode {episode}: {int(part.lengths[0])} steps"
                    f"{' (fell)' if part.fell[0] else ''} in {time.perf_counter() - t0:.0f} s; "
                    f"{steps}/{cfg.steps} steps stored"
                )
        except KeyboardInterrupt:
            if pending is not None and pending.lengths[0] > 0:
                self._save(pending, cfg, episode, base, time.perf_counter() - t0)
            say(f"stopped: every finished episode is in {self.folder}")
            raise

    def _save(self, part: Rollouts, cfg: FitConfig, episode: int, base: dict, wall: float):
        sigma, corr, level = episode_settings(cfg, episode)
        info = {"seed": cfg.seed, "episode": episode, "noise": sigma, "corr": corr,
                "gain_level": level, "wall_s": round(wall, 1), **base}  # fmt: skip
        path = self.folder / f"s{cfg.seed}-e{episode:05d}.npz"
        atomic_write(path, lambda tmp: _save_npz(tmp, part, info))


def branch_for_fit(env, controller, data: Rollouts, cfg: FitConfig) -> Rollouts:
    """The fit's `branch`es: `cfg.branches` per transition, `cfg.horizon` steps, noise
    `cfg.branch_noise`, gains U[`cfg.branch_gain_low`, 1]."""
    return branch(env, controller, data, cfg.branches, cfg.horizon, cfg.branch_noise,
                  (cfg.branch_gain_low, 1.0), cfg.seed)  # fmt: skip


def _save_npz(tmp: Path, part: Rollouts, info: dict) -> None:
    with open(tmp, "wb") as f:
        np.savez(
            f,
            info=np.array(json.dumps(info)),
            features=part.features,
            actions=part.actions,
            rewards=part.rewards,
            lengths=part.lengths,
            fell=part.fell,
            states=part.states,
        )


def branch(
    env,
    controller,
    data: Rollouts,
    per_step: int,
    horizon: int,
    noise: float,
    gains: tuple[float, float],
    seed: int,
) -> Rollouts:
    """`per_step` segments of `horizon` steps per transition of `data`, simulated on the nominal
    body (raw MuJoCo, the env's own model and steps per agent step) from the recorded state,
    with the recorded actions times per-actuator gains drawn from U[gains] (one draw per
    segment) plus N(0, noise); segments that diverge are dropped. Rewards are 0 (not
    simulated). `fit`'s branches: `cfg.branches`, `cfg.horizon`, `cfg.branch_noise`,
    U[`cfg.branch_gain_low`, 1]."""
    if data.states is None:
        raise ValueError(
            "branches need the rollouts' states; accepted: data collected by this "
            "version of `rwm-lab train world-model`"
        )
    model, H = env.model, horizon
    sim = mujoco.MjData(model)
    substeps = env._env._n_sub_steps * env.action_repeat
    nq, bound = model.nq, env.action_bound
    rng = np.random.default_rng([seed, 47])
    f_idx, a_idx = data.starts(H)
    states, actions = [], []
    for fi, ai in zip(np.repeat(f_idx, per_step), np.repeat(a_idx, per_step)):
        s0 = data.states[fi].astype(np.float64)
        sim.qpos[:], sim.qvel[:] = s0[:nq], s0[nq:]
        sim.qacc_warmstart[:] = 0.0
        g = rng.uniform(*gains, model.nu)
        seg_s, seg_a = [s0], []
        for k in range(H):
            a = np.clip(
                g * data.actions[ai + k] + rng.normal(0, noise, model.nu),
                -bound,
                bound,
            )
            sim.ctrl[:] = a
            for _ in range(substeps):
                mujoco.mj_step(model, sim)
            seg_s.append(np.concatenate([sim.qpos, sim.qvel]))
            seg_a.append(a)
        seg_s = np.asarray(seg_s)
        if np.isfinite(seg_s).all() and np.abs(seg_s).max() < 1e4:
            states.append(seg_s)
            actions.append(np.asarray(seg_a))
    n = len(states)
    states = np.concatenate(states) if n else np.zeros((0, data.states.shape[1]))
    return Rollouts(
        state_features(controller, states).astype(np.float32),
        np.concatenate(actions).astype(np.float32) if n else np.zeros((0, model.nu), np.float32),
        np.zeros(n * H, np.float32),
        np.full(n, H),
        np.zeros(n, bool),
        states.astype(np.float32),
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
    p.add_argument(
        "--data",
        type=Path,
        default=None,
        metavar="DIR",
        help="keep the rollouts in DIR/episodes, one file per episode as it ends: a collection "
        "stopped (Ctrl-C; SIGTERM or SIGHUP through rwm-lab) keeps every episode, and one run again with the same --seed "
        "goes on until that seed has --steps; the fit reads every seed's episodes in DIR",
    )
    p.add_argument("--collect-only", action="store_true", help="with --data: collect, do not fit")
    p.add_argument(
        "--no-collect",
        action="store_true",
        help="with --data: fit on the episodes already in DIR, collect nothing",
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
    if (args.collect_only or args.no_collect) and args.data is None:
        print("rwm-lab train world-model: error: --collect-only and --no-collect need --data DIR",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.collect_only and args.no_collect:
        print("rwm-lab train world-model: error: --collect-only with --no-collect does nothing; "
              "accepted: one of them", file=sys.stderr)  # fmt: skip
        return 2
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
        policy, base, reset = _base_policy(scene, env)
    except (CheckpointError, ValueError) as exc:
        print(f"rwm-lab train world-model: error: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    if args.data is None:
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
        store = EpisodeStore(args.data)
        try:
            if not args.no_collect:
                store.collect(env, controller, policy or controller.act, cfg, say, reset, base)
            if args.collect_only:
                return 0
            data = store.load()
        except ValueError as exc:
            print(f"rwm-lab train world-model: error: {exc}", file=sys.stderr)
            return 2
        if data is None or len(data.lengths) < 2:
            print(
                f"rwm-lab train world-model: error: {str(store.folder)!r} holds "
                f"{0 if data is None else len(data.lengths)} episodes; accepted: at least 2 "
                "(collect them without --no-collect)",
                file=sys.stderr,
            )
            return 2
    t_collect = time.perf_counter() - t0
    train, val = split(data, 0.1, cfg.seed)
    say(
        f"rollouts: {int(data.lengths.sum())} agent steps, {len(data.lengths)} episodes "
        f"({int(data.fell.sum())} falls) in {t_collect:.0f} s"
    )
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
    save_world_model(Path(out), model, cfg, controller.q_ref)
    manifest = {
        "command": ["rwm-lab", "train", "world-model", *(sys.argv[1:] if argv is None else argv)],
        "scene": scene.name,
        "latent": cfg.latent,
        "seed": cfg.seed,
        "agent_steps": int(data.lengths.sum()),
        "episodes": len(data.lengths),
        "data": None if args.data is None else str(args.data),
        "collection": None if args.data is None else store.collection(),
        "branch_segments": n_branch,
        "falls_in_data": int(data.fell.sum()),
        "train_transitions": int(train.lengths.sum()) - n_branch * cfg.horizon,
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
    """(policy: state obs -> action in NumPy, or None for the LQR's own; manifest entries; a
    reset between episodes or None) of the scene's base policy (no manifest entries for lqr, so
    humanoid-stand's manifest is unchanged)."""
    if scene.agent.kind == "lqr":
        return None, {}, None
    if scene.agent.kind == "mppi":  # the planner (slow: ~0.1-0.3 s an agent step)
        from rwm_lab.agents.mppi import MPPIPlanner

        ref = compute_standing_lqr(env)
        planner = MPPIPlanner(scene.agent, env, ref.q_ref, ref.u_ref, scene.run.seed)
        return planner.act, {"base_policy": {"kind": "mppi"}}, planner.reset
    path = load_checked_path(scene)
    if scene.agent.kind == "bc":
        from rwm_lab.agents.bc import BCPolicy

        bc = BCPolicy.load(path)

        @torch.no_grad()
        def distilled(obs: np.ndarray) -> np.ndarray:
            return bc(torch.from_numpy(obs).float()).numpy().astype(np.float64)

        return (
            distilled,
            {"base_policy": {"kind": "bc", "checkpoint": scene.agent.checkpoint}},
            None,
        )
    agent = HumanoidWalkAgent.load(path, env=env)
    if agent.obs_dim != env.obs_dim:
        raise ValueError(
            f"SAC policy {str(path)!r} takes {agent.obs_dim} observations, the "
            f"scene's state has {env.obs_dim}; accepted: a --residual-lqr policy"
        )

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        return agent.base_action(torch.from_numpy(obs)).numpy()

    return (
        policy,
        {
            "base_policy": {
                "kind": "sac",
                "checkpoint": scene.agent.checkpoint,
                "residual_scale": agent.residual.scale if agent.residual else None,
            }
        },
        None,
    )


if __name__ == "__main__":
    sys.exit(cli())
