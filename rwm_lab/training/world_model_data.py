"""The rollouts a world model is fitted to: the base policy's episodes and their branches.

`collect_rollouts` and `EpisodeStore.collect` run the scene's base policy (`agents.registry.
build_agent(scene, env, world_model=False)`) from standing initial states with Gaussian action
noise (white and temporally correlated) and, per episode, optional weakened actuator gains,
stepping the body through `envs.perturbed.PerturbedEnv`; the recorded action is what the
actuators received. `branch` adds short segments simulated from recorded states with perturbed
recorded actions (the env's raw `physics_step`, no task). Seeds follow `envs.seeds`.
"""

from __future__ import annotations

import json
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rwm_lab.agents.world_models import FitConfig
from rwm_lab.core.perturb import apply_perturbation
from rwm_lab.envs.perturbed import as_perturbed, fixed_state
from rwm_lab.envs.seeds import episode_seed, stream
from rwm_lab.envs.standing import reset_to_standing, state_features
from rwm_lab.training.runfolder import atomic_write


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
    `reset()`, if given, starts the policy afresh (the planner's plan). The recorded action is
    the one the actuators received. An interrupt raises `EpisodeInterrupted` with the steps
    done (not a fall)."""
    env = as_perturbed(env)
    sigma, corr, level = episode_settings(cfg, episode)
    obs = reset_to_standing(env, episode_seed(cfg.seed, episode, "world-model"), controller.q_ref)
    if reset is not None:
        reset()
    env.set_gains(rng.uniform(level, 1.0, env.action_dim) if level < 1.0 else None)
    ep_s, ep_a, ep_r = [obs], [], []
    noise = rng.normal(0.0, sigma, env.action_dim)
    done, limit, bound = False, min(cfg.episode_steps or env.episode_steps, steps), env.action_bound
    try:
        while not done and len(ep_a) < limit:
            obs, r, done, _ = env.step(np.clip(policy(obs) + noise, -bound, bound))
            ep_s.append(obs)
            ep_a.append(env.effective_action)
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
    rng = stream(seed, "collection")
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


def episode_problem(r: Rollouts) -> str | None:
    """What is wrong with an episode file's arrays (lengths >= 1 that match the rows of the
    features and actions, every number finite), or None: a fit never reads a lying file."""
    lengths = np.asarray(r.lengths)
    if lengths.ndim != 1 or not lengths.size or not np.issubdtype(lengths.dtype, np.integer):
        return f"has lengths of shape {lengths.shape}, {lengths.dtype}; accepted: integers"
    if (lengths < 1).any():
        return f"has an episode length {int(lengths.min())}; accepted: lengths >= 1"
    steps = int(lengths.sum())
    rows = {"features": (len(r.features), steps + len(lengths)), "actions": (len(r.actions), steps)}
    for name, (got, want) in rows.items():
        if got != want:
            return f"has {got} rows of {name} for lengths summing to {steps}; accepted: {want}"
    for name in ("features", "actions", "rewards", "states"):
        values = np.asarray(getattr(r, name))
        if np.issubdtype(values.dtype, np.number) and not np.isfinite(values).all():
            return f"holds a non-finite value in {name}; accepted: finite numbers"
    return None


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
                    part = Rollouts(
                        f["features"],
                        f["actions"],
                        f["rewards"],
                        f["lengths"],
                        f["fell"],
                        f["states"],
                    )
                why = episode_problem(part)
            except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                why = f"is unreadable ({type(exc).__name__}: {exc})"
            if why:
                raise ValueError(
                    f"episode file {str(path)!r} {why}; accepted: files that "
                    "`rwm-lab train world-model --data` wrote (delete this one to go on)"
                )
            parts.append(part)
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
                rng = stream(cfg.seed, "collection-episode", episode)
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
    body from the recorded state (the env's `physics_step`: raw MuJoCo, the env's own model and
    steps per agent step; the env's episode is left where the last segment put the body), with
    the recorded actions perturbed by per-actuator gains drawn from U[gains] (one draw per
    segment) plus N(0, noise), clipped to the bound; segments that diverge are dropped. Rewards
    are 0 (not simulated). `fit`'s branches: `cfg.branches`, `cfg.horizon`, `cfg.branch_noise`,
    U[`cfg.branch_gain_low`, 1]."""
    if data.states is None:
        raise ValueError(
            "branches need the rollouts' states; accepted: data collected by this "
            "version of `rwm-lab train world-model`"
        )
    env = as_perturbed(env)
    env.hold(None)  # the segment's gains act on the recorded action, before the noise
    nu = env.action_dim
    rng = stream(seed, "branches")
    f_idx, a_idx = data.starts(horizon)
    states, actions = [], []
    for fi, ai in zip(np.repeat(f_idx, per_step), np.repeat(a_idx, per_step)):
        s0 = data.states[fi].astype(np.float64)
        env.set_state(s0[: env.model.nq], s0[env.model.nq :])
        g = fixed_state(rng.uniform(*gains, nu))
        seg_s, seg_a = [s0], []
        for k in range(horizon):
            recorded = apply_perturbation(data.actions[ai + k], g)
            a = np.clip(recorded + rng.normal(0, noise, nu), -env.action_bound, env.action_bound)
            seg_s.append(env.physics_step(a))
            seg_a.append(a)
        seg_s = np.asarray(seg_s)
        if np.isfinite(seg_s).all() and np.abs(seg_s).max() < 1e4:
            states.append(seg_s)
            actions.append(np.asarray(seg_a))
    n = len(states)
    states = np.concatenate(states) if n else np.zeros((0, data.states.shape[1]))
    return Rollouts(
        state_features(controller, states).astype(np.float32),
        np.concatenate(actions).astype(np.float32) if n else np.zeros((0, nu), np.float32),
        np.zeros(n * horizon, np.float32),
        np.full(n, horizon),
        np.zeros(n, bool),
        states.astype(np.float32),
    )


def split(data: Rollouts, val_fraction: float, seed: int) -> tuple[Rollouts, Rollouts]:
    """Whole episodes held out for validation (at least one)."""
    n = len(data.lengths)
    order = stream(seed, "split").permutation(n)
    n_val = max(1, round(val_fraction * n)) if n > 1 else 0
    return data.subset(np.sort(order[n_val:])), data.subset(np.sort(order[:n_val]))
