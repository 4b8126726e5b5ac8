"""Train the humanoid's walking pi0 with SAC, or with `--dagger` distil the MPPI planner.

dm_control humanoid-walk, action repeat 2 (agent step 50 ms, 500 agent steps per episode). Each
episode starts standing (the LQR module's flat-footed `standing_pose`, facing +x, with seeded
noise on every joint, the root's tilt and every velocity): the suite's own start is a random,
usually fallen, pose. Training ends an episode when the head drops below `fall_height` (no
bootstrap there; time limits are bootstrapped) and uses, per agent step,

    r = alive_bonus * [head >= fall_height] + speed_weight * clip(v_x / 1 m/s, 0, 1)
        - 0.2 * sum_i max(0, |a_i| - 0.5)^2,

where the middle term is the walk reward's speed term (dm_control's linear `tolerance` with
bounds (1, inf) and margin 1) on the forward centre-of-mass velocity v_x instead of the
horizontal speed, so that pi0 walks along +x, and the last is paper appendix B's thresholded
action cost. Evaluations run 500 agent steps (1000 env steps) without early termination with the
mean action and report the true task return (no costs), the upright fraction (head above 1 m;
the torso_upright > 0.9 fraction too) and the mean forward speed (centre-of-mass v_x); an
episode whose physics diverges counts as fallen and still for its remaining steps.

`--residual-lqr`: pi0 = LQR stand + residual (`sac.ResidualLQR`): the env observes the state
[qpos, qvel], the actor sees it without the root's x, y, and the executed action is
clip(LQR(s) + residual_scale * a, -2, 2) with a the actor's action in [-1, 1] (the action cost
above is on a). The LQR is computed from the env's model (`lqr.compute_standing_lqr`). The
actor's output layer starts at zero: the mean residual is 0, so pi0 starts as the LQR stand, and
the exploration std is the same for every actuator (0.22 before tanh).

The run folder (default `runs/humanoid-walk/`) is `training.runfolder`'s, with the replay as
append-only chunks `replay/chunk_N.npz` and each checkpoint's `replay_tail.npz`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from rwm_lab.agents.checkpoint import read_safetensors
from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.sac import ResidualLQR, ResidualLQREnv, SACConfig
from rwm_lab.config.check import MAX_STEPS, SEED_MAX, check_fields, ranged
from rwm_lab.core.replay import action_cost
from rwm_lab.envs import SimulationDiverged
from rwm_lab.envs.dmc import DMCEnv
from rwm_lab.envs.perturbed import PerturbedEnv
from rwm_lab.envs.seeds import episode_seed, evaluation_env_seed
from rwm_lab.envs.standing import set_standing_state
from rwm_lab.training.artefacts import check_return, export_checked
from rwm_lab.training.options import TrainerCommand
from rwm_lab.training.runfolder import (
    Loop,
    RunFolder,
    new_state,
    run_manifest,
    write_manifest,
)
from rwm_lab.training.sac import SAC
from rwm_lab.training.sac_replay import Replay

UPRIGHT_HEAD_HEIGHT = 1.0
"""Evaluation counts a step as upright while the head is above this height (m; ~1.47 standing)."""
WALK_SPEED = 1.0
"""dm_control's humanoid walk speed (m/s)."""


@dataclass(frozen=True)
class TrainConfig:
    """The trainer's settings (the learner's are a `SACConfig`)."""

    steps: int = ranged(1_000_000, 1, MAX_STEPS)
    """Agent steps in total (2 env steps each)."""
    max_wall_s: float = ranged(0.0, 0.0, 1e7)
    """Stop (checkpointed, resumable) after this much training wall time in all (0: no cap)."""
    seed_steps: int = ranged(5_000, 0, MAX_STEPS)
    """Uniform random agent steps in [-1, 1] before updates start."""
    critic_warmup: int = ranged(0, 0, MAX_STEPS)
    """Agent steps after `seed_steps` in which only the critics learn (the policy acts as it
    started: with `residual_lqr`, the LQR stand plus exploration noise)."""
    batch_size: int = ranged(256, 1, 65536)
    """Transitions per update."""
    updates_per_step: int = ranged(1, 1, 1000)
    """Gradient updates per agent step (UTD ratio)."""
    eval_every: int = ranged(10_000, 1, MAX_STEPS)
    """Agent steps between evaluations (at episode ends)."""
    eval_episodes: int = ranged(5, 1, 1000)
    """Episodes per evaluation (seeds fixed across evaluations)."""
    checkpoint_every: int = ranged(5_000, 1, MAX_STEPS)
    """Agent steps between resumable checkpoints (at episode ends)."""
    seed: int = ranged(0, 0, SEED_MAX)
    """Seed of the networks, exploration, replay sampling and episodes."""
    fall_height: float = ranged(1.0, 0.0, 3.0)
    """Training episodes end when the head drops below this height (m)."""
    alive_bonus: float = ranged(1.0, 0.0, 1e3)
    """Reward per agent step while the head is at or above `fall_height`."""
    speed_weight: float = ranged(1.0, 0.0, 1e3)
    """Weight of the walk speed term clip(v_x / 1 m/s, 0, 1)."""
    action_cost: float = ranged(0.2, 0.0, 1e3)
    """lambda of the thresholded action cost."""
    action_threshold: float = ranged(0.5, 0.0, 10.0)
    """c of the thresholded action cost."""
    pose_noise: float = ranged(0.05, 0.0, 3.0)
    """Standard deviation of the initial joint and root-tilt noise (rad)."""
    velocity_noise: float = ranged(0.1, 0.0, 10.0)
    """Standard deviation of the initial velocity noise."""
    residual_lqr: bool = False
    """pi0 = LQR stand + residual_scale * the actor's action, on the state obs (module doc)."""
    residual_scale: float = ranged(0.5, 0.0, 10.0)
    """The residual's largest contribution per actuator (a quarter of the bound). Larger makes
    exploration fall: white noise of std 0.22 (SAC's initial std at scale 1) topples the stand
    within 30-80 agent steps, 0.1 rarely. The LQR is stiff (a 0.3 rad hip error or 0.5 m/s of
    v_x asks for ~2.6, saturated), so this leaves the residual little authority to walk."""

    def __post_init__(self):
        check_fields(self)  # the ranges above: finite, typed, in range
        if self.steps < 1 or self.batch_size < 1 or self.updates_per_step < 1:
            raise ValueError(
                f"steps, batch_size and updates_per_step must be >= 1; got {self.steps}, "
                f"{self.batch_size}, {self.updates_per_step}"
            )
        if self.residual_lqr and not self.residual_scale > 0:
            raise ValueError(
                f"residual_scale={self.residual_scale!r} with residual_lqr: accepted: a number "
                "> 0 (the residual's authority)"
            )

    def policy_metadata(self) -> dict[str, str]:
        """Exported weights' metadata that rebuilds pi0 (`HumanoidWalkAgent.load`)."""
        meta = {"env": "humanoid-walk"}
        if self.residual_lqr:
            meta.update(residual_lqr="1", residual_scale=repr(self.residual_scale),
                        policy_obs="state obs [qpos, qvel] without the root's x, y")  # fmt: skip
        return meta


def training_reward(env: DMCEnv, action: np.ndarray, cfg: TrainConfig) -> float:
    """Alive bonus + walk speed term on v_x - thresholded action cost (module docstring)."""
    alive = cfg.alive_bonus * (not env.fell)
    speed = np.clip(env.physics.center_of_mass_velocity()[0] / WALK_SPEED, 0.0, 1.0)
    return (
        alive
        + cfg.speed_weight * float(speed)
        - action_cost(action, cfg.action_cost, cfg.action_threshold)
    )


def make_env(cfg: TrainConfig, seed: int, fall_height: float) -> PerturbedEnv | ResidualLQREnv:
    """Humanoid-walk, action repeat 2, bound [-2, 2], standing starts (`envs.standing`, with
    this config's noise), through the rollout wrapper; with `residual_lqr` the state-obs env
    behind `ResidualLQREnv`."""
    hook = functools.partial(
        set_standing_state, pose_noise=cfg.pose_noise, velocity_noise=cfg.velocity_noise
    )
    env = PerturbedEnv(DMCEnv("humanoid", "walk", action_repeat=2, action_bound=2.0, seed=seed,
                              initial_state=hook, fall_height=fall_height,
                              obs_mode="state" if cfg.residual_lqr else "features"))  # fmt: skip
    if not cfg.residual_lqr:
        return env
    return ResidualLQREnv(env, ResidualLQR(compute_standing_lqr(env), cfg.residual_scale))


def evaluate(learner: SAC, env: PerturbedEnv | ResidualLQREnv, episodes: int, seed: int) -> dict:
    """Mean-action episodes of full length (episode i from reset seed `seed` + i): task return,
    upright fraction, forward speed."""
    returns, upright, torso_up, speed, hspeed, first_fall, actions = [], [], [], [], [], [], []
    diverged = []
    for i in range(episodes):
        obs, total, done, t = env.reset(seed=seed + i), 0.0, False, 0
        up, tu, vx, vh, fall = [], [], [], [], env.episode_steps
        while not done:
            a = learner.act(obs, deterministic=True)
            actions.append(a)
            try:
                obs, r, done, _ = env.step(a)
            except SimulationDiverged:  # fallen (LQR + residual can shake a body on the floor)
                break
            phys = env.physics
            head, vel = phys.head_height(), phys.center_of_mass_velocity()
            up.append(head > UPRIGHT_HEAD_HEIGHT)
            tu.append(phys.torso_upright() > 0.9)
            vx.append(vel[0])
            vh.append(np.hypot(vel[0], vel[1]))
            if head <= UPRIGHT_HEAD_HEIGHT and fall == env.episode_steps:
                fall = t
            total, t = total + r, t + 1
        rest = env.episode_steps - t  # after a divergence: fallen and still for the rest
        diverged.append(rest > 0)
        fall = min(fall, t)
        up, tu, vx, vh = (
            up + [False] * rest,
            tu + [False] * rest,
            vx + [0.0] * rest,
            vh + [0.0] * rest,
        )
        returns.append(total)
        upright.append(float(np.mean(up)))
        torso_up.append(float(np.mean(tu)))
        speed.append(float(np.mean(vx)))
        hspeed.append(float(np.mean(vh)))
        first_fall.append(fall)
    acts = np.abs(np.stack(actions))
    return {
        "returns": returns,
        "mean_return": float(np.mean(returns)),
        "upright_frac": upright,
        "mean_upright_frac": float(np.mean(upright)),
        "torso_upright_frac": torso_up,
        "forward_speed": speed,
        "mean_forward_speed": float(np.mean(speed)),
        "horizontal_speed": hspeed,
        "first_fall_step": first_fall,
        "diverged": diverged,
        "frac_above_0.5": float((acts > 0.5).mean()),
        "frac_above_0.95": float((acts > 0.95).mean()),
    }


def _eval_row(ev: dict) -> dict:
    """The learning-curve point of one evaluation."""
    keys = ("step", "wall_time_s", "mean_return", "mean_upright_frac", "mean_forward_speed")
    return {k: ev[k] for k in keys}


def train(run: Path, cfg: TrainConfig, sac_cfg: SACConfig, resume: bool, command: list[str]):
    """The training loop; returns the final loop state."""
    folder = RunFolder(run)
    env = make_env(cfg, cfg.seed, cfg.fall_height)
    eval_env = make_env(cfg, evaluation_env_seed(cfg.seed), 0.0)
    torch.manual_seed(cfg.seed)  # the initial weights (torch starts from a random seed)
    learner = SAC(env.obs_dim, env.action_dim, sac_cfg)
    if cfg.residual_lqr:  # mean residual 0 (pi0 starts as the LQR stand), log-std mid-range
        with torch.no_grad():
            learner.actor.net[-1].weight.zero_()
            learner.actor.net[-1].bias.zero_()
    replay = Replay(cfg.steps + env.episode_steps, env.obs_dim, env.action_dim)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    state = new_state(command)
    if resume:
        ckpt = folder.resume(learner, rng, state)
        replay.load(run / "replay", ckpt / "replay_tail.npz")
    state.update(train_config=dataclasses.asdict(cfg), sac_config=dataclasses.asdict(sac_cfg))

    def save_replay(folder: Path) -> None:
        replay.save(run / "replay", folder / "replay_tail.npz")

    loop = Loop(folder, state, cfg.steps, mininterval=30, smoothing=0.02)

    def out_of_time() -> bool:
        return cfg.max_wall_s > 0 and loop.wall_time() >= cfg.max_wall_s

    metrics: dict = {}
    gamma = sac_cfg.gamma
    while state["step"] < cfg.steps and not out_of_time():
        obs = env.reset(seed=episode_seed(cfg.seed, state["episode"]))
        ep_return, ep_train, ep_len, done, fell = 0.0, 0.0, 0, False, False
        while not done:
            if state["step"] < cfg.seed_steps:
                a = rng.uniform(-1.0, 1.0, env.action_dim).astype(np.float32)
            else:
                a = learner.act(obs, deterministic=False)
            try:
                next_obs, r, done, info = env.step(a)
            except SimulationDiverged:  # a fall the physics could not integrate: no transition
                fell = True
                break
            fell = bool(info.get("fell", False))
            r_train = training_reward(env, a, cfg)
            replay.add(obs, a, r_train, next_obs, 0.0 if fell else gamma)
            obs = next_obs
            ep_return, ep_train, ep_len = ep_return + r, ep_train + r_train, ep_len + 1
            if state["step"] >= cfg.seed_steps:
                t0 = time.perf_counter()
                actor = state["step"] >= cfg.seed_steps + cfg.critic_warmup
                for _ in range(cfg.updates_per_step):
                    metrics = learner.update(*replay.sample(rng, cfg.batch_size), actor=actor)
                state["update_time_s"] += time.perf_counter() - t0
                state["updates"] += cfg.updates_per_step
            loop.step()
        ms = loop.end_episode(metrics, **{"return": ep_return, "train_return": ep_train,
                                          "length": ep_len, "fell": fell})  # fmt: skip
        loop.bar.set_postfix(
            len=ep_len, ret=f"{ep_return:.0f}", upd_ms=f"{ms:.1f}",
            best=f"{state['best_return']:.0f}", refresh=False,
        )  # fmt: skip
        last = state["step"] >= cfg.steps or out_of_time()
        if loop.due("last_eval", cfg.eval_every, last):
            first = episode_seed(cfg.seed, 0, "evaluation")
            ev = evaluate(learner, eval_env, cfg.eval_episodes, first)
            loop.evaluated(ev, lambda path: learner.export(path, cfg.policy_metadata()))
            tqdm.write(
                f"eval step {state['step']}: return {ev['mean_return']:.1f} "
                f"{[round(x) for x in ev['returns']]} upright {ev['mean_upright_frac']:.2f} "
                f"v_x {ev['mean_forward_speed']:.2f} m/s |a|>0.95 {ev['frac_above_0.95']:.3f} "
                f"wall {state['wall_time_s']:.0f}s upd {ms:.1f}ms"
            )
        if loop.due("last_ckpt", cfg.checkpoint_every, last):
            loop.checkpoint(learner, rng, save_replay)
    return loop.close(learner, rng, save_replay)


def export(run: Path, dest: Path, which: str = "best") -> dict:
    """Copy the best (or latest) weights to `dest` and write the manifest `dest.json`."""
    folder = RunFolder(run)
    lstate, _, state = folder.load_checkpoint()
    cfg = TrainConfig(**state["train_config"])
    ev = folder.best() if which == "best" else None
    if ev is not None:
        weights, meta = read_safetensors(folder.best_weights)
        learner = SAC(int(meta["obs_dim"]), int(meta["action_dim"]),
                      SACConfig(**json.loads(meta["config"])))  # fmt: skip
        learner.load_weights(weights)
    else:
        w = lstate["weights"]
        layers = sorted(
            int(k.split(".")[2]) for k in w if k.startswith("actor.net.") and k.endswith(".weight")
        )
        obs_dim = w["actor.net.0.weight"].shape[1]
        action_dim = w[f"actor.net.{layers[-1]}.weight"].shape[0] // 2  # mean and log-std
        learner = SAC(obs_dim, action_dim, SACConfig(**state["sac_config"]))
        learner.load_state_dict(lstate)
        ev = state["evals"][-1] if state["evals"] else {}
    base = run_manifest(state, ev, "humanoid-walk")
    steps_meta = {"agent_steps": str(base["agent_steps"])}
    check_return(ev, None, "", run)
    export_checked(dest, lambda tmp: learner.export(tmp, {**cfg.policy_metadata(), **steps_meta}))
    goal = ev.get("mean_upright_frac", 0) >= 0.999 and ev.get("mean_forward_speed", 0) >= 0.5
    # The actor is first updated after the random steps and the critic warm-up.
    trained = base["agent_steps"] > cfg.seed_steps + cfg.critic_warmup
    untrained_note = (
        ""
        if trained
        else (
            "; the exported actor was never updated (pi0 = the LQR stand: zero residual)"
            if cfg.residual_lqr
            else "; the exported actor was never updated"
        )
    )
    manifest = {
        **base,
        "which": which,
        "policy": (
            f"LQR stand + {cfg.residual_scale} * SAC residual, clipped to [-2, 2]; the actor sees "
            "the state obs [qpos, qvel] without the root's x, y"
            if cfg.residual_lqr
            else "SAC on the suite's 67 observation features"
        ),
        "residual_lqr": cfg.residual_lqr,
        "residual_scale": cfg.residual_scale if cfg.residual_lqr else None,
        "goal_upright_whole_episodes_at_0.5_m_per_s": goal,
        "status": (
            "goal reached"
            if goal
            else f"goal not reached: upright {ev.get('mean_upright_frac', 0):.1%} of the steps, "
            f"v_x {ev.get('mean_forward_speed', 0):.2f} m/s (exported by best eval return)"
            + untrained_note
        ),
        "actor_trained": trained,
        "reward_for_training": (
            f"{cfg.alive_bonus} * [head >= {cfg.fall_height} m] + {cfg.speed_weight}"
            f" * clip(v_x / 1 m/s, 0, 1) - {cfg.action_cost} * sum max(0, |a| - "
            f"{cfg.action_threshold})^2 per agent step; episode "
            "ends when the head drops below fall_height"
        ),
        "evaluation_protocol": (
            "500 agent steps (1000 env steps) from a standing start, no early termination, "
            "tanh(mean) action, true task return (no costs); upright = head above "
            f"{UPRIGHT_HEAD_HEIGHT} m; forward speed = mean centre-of-mass v_x"
        ),
        "learning_curve": [_eval_row(e) for e in state["evals"]],
        "sac_config": state["sac_config"],
    }
    write_manifest(dest, manifest)
    if manifest["learning_curve"]:
        plot_learning_curve(manifest, learning_curve_path(dest))
    return manifest


def learning_curve_path(dest: Path) -> Path:
    """Where `export` puts the learning-curve figure: beside the weights."""
    return dest.with_name(dest.stem + "-learning-curve.png")


def plot_learning_curve(manifest: dict, path: Path) -> None:
    """Evaluation return, upright fraction and forward speed vs agent steps (wall time on top)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curve = manifest["learning_curve"]
    steps = np.array([e["step"] for e in curve], float)
    wall_h = np.array([e["wall_time_s"] for e in curve], float) / 3600
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    series = (("mean_return", "evaluation return (500 agent steps)"),
              ("mean_upright_frac", "upright fraction (head > 1 m)"),
              ("mean_forward_speed", "forward speed (m/s)"))  # fmt: skip
    for ax, (key, label) in zip(axes, series, strict=True):
        ax.plot(steps / 1e3, [e[key] for e in curve], marker=".")
        ax.set_xlabel("agent steps (thousands)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if len(steps) < 2:  # one evaluation: no wall-time axis to interpolate
            continue
        top = ax.secondary_xaxis(
            "top", functions=(lambda k: np.interp(k, steps / 1e3, wall_h),
                              lambda h: np.interp(h, wall_h, steps / 1e3)))  # fmt: skip
        top.set_xlabel("training wall time (h)")
    axes[2].axhline(0.5, color="grey", ls="--", lw=1)  # the goal speed
    kind = "LQR stand + SAC residual" if manifest.get("residual_lqr") else "SAC"
    fig.suptitle(
        f"humanoid-walk, {kind}, seed {manifest['seed']} (exported: {manifest['which']} "
        f"at {manifest['agent_steps']} agent steps)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


COMMAND = TrainerCommand(
    prog="rwm-lab train humanoid-walk",
    description=__doc__.split("\n")[0],
    out="runs/humanoid-walk",
    export_to="humanoid-walk.safetensors",
    configs={"train_config": TrainConfig, "sac_config": SACConfig},
    resumable=("steps", "max_wall_s"),
    smoke={
        TrainConfig: {
            "steps": 200,
            "seed_steps": 100,
            "batch_size": 32,
            "eval_every": 200,
            "eval_episodes": 1,
            "checkpoint_every": 100,
        },
        SACConfig: {"hidden_dim": 32},
    },
    smoke_help="tiny networks and ~2 episodes (a test)",
)
"""`rwm-lab train humanoid-walk`'s options and what they build."""
parser = COMMAND.parser


def _exported(m: dict) -> str:
    ev = m["evaluation"]
    return (
        f"agent steps {m['agent_steps']}, return {ev.get('mean_return')}, upright "
        f"{ev.get('mean_upright_frac')}, v_x {ev.get('mean_forward_speed')}"
    )


def cli(argv: list[str] | None = None) -> int:
    """Entry point of `rwm-lab train humanoid-walk`; `--dagger` selects the distillation of the
    MPPI planner (`training.dagger`) instead of SAC."""
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if "--dagger" in argv:
        from rwm_lab.training import dagger

        return dagger.cli([a for a in argv if a != "--dagger"])
    return COMMAND.main(argv, train, export, _exported)


if __name__ == "__main__":
    raise SystemExit(cli())
