"""Distil the MPPI planner into a fast walking policy (`rwm-lab train humanoid-walk --dagger`).

DAgger (Ross et al. 2011): the planner of the scene `scene` (its `[agent.mppi]` settings, on
the nominal body, no perturbation) labels every state the rollouts visit with its action; the
rollouts of iteration k execute the planner's action with probability `beta ** k` per step and
the learner's otherwise, so iteration 0 is behaviour cloning and later iterations visit the
states the learner itself reaches. After each iteration (`iteration_steps` labels) the policy
(`agents.bc.BCPolicy`) is fitted to every label so far (mean squared action error, Adam) and
evaluated alone: `eval_episodes` episodes of `eval_steps` agent steps from the scene's standing
starts (seeds fixed), reporting the task return, the upright fraction (head above 1 m; a fall
ends the episode and counts its remaining steps as not upright) and the mean forward speed.

The planner's action depends on its warm start (its own plan of the step before) as much as on
the state, which the policy cannot see. `--warm-start learner` starts every label after the
first fit from the learner's own plan instead, so that the labels are a function of the state
(and the learner), as the policy is.

The planner costs ~100-350 ms a label on one CPU thread, so runs are long: they go in the
background in chunks (`--max-wall-s`, then `--resume`), checkpointed at episode ends with the
labels (`data.npz`) in the run folder (default `runs/humanoid-walk-dagger/`), laid out as
`training.runfolder` says.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from rwm_lab.agents.bc import BCPolicy
from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.mppi import MPPIPlanner
from rwm_lab.config.check import MAX_STEPS, SEED_MAX, SceneError, check_fields, ranged
from rwm_lab.config.scene import load_scene
from rwm_lab.envs import SimulationDiverged
from rwm_lab.envs.perturbed import PerturbedEnv
from rwm_lab.envs.registry import build_env
from rwm_lab.envs.seeds import episode_seed, evaluation_env_seed
from rwm_lab.training.artefacts import check_return, export_checked
from rwm_lab.training.options import TrainerCommand
from rwm_lab.training.runfolder import (
    Loop,
    RunFolder,
    new_state,
    run_manifest,
    write_manifest,
)

UPRIGHT_HEAD_HEIGHT = 1.0
"""An evaluation step counts as upright while the head is above this height (m)."""
EVAL_START = episode_seed(0, 0, "evaluation")
"""Reset seed of the first evaluation episode: the same starts for every run seed."""
WARM_STARTS = ("planner", "learner")
"""`DaggerConfig.warm_start`'s choices."""
CURVE_KEYS = ("iteration", "labels", "mean_return", "mean_upright_frac", "mean_forward_speed",
              "falls", "wall_time_s", "p_planner", "warm_start")  # fmt: skip
"""An evaluation's entries in the manifest's learning curve (evaluations from before
`warm_start` existed lack the last two)."""


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger's settings: the teacher scene, the iterations, the policy and its fit."""

    scene: str = "humanoid-walk-mppi"
    """The scene whose planner teaches (`agent.kind = "mppi"`) and whose env is used."""
    steps: int = ranged(20_000, 1, MAX_STEPS)
    """Labelled agent steps in total."""
    iteration_steps: int = ranged(2_000, 1, MAX_STEPS)
    """Labelled agent steps per DAgger iteration (a fit and an evaluation after each)."""
    beta: float = ranged(0.5, 0.0, 1.0)
    """Iteration k executes the planner's action with probability `beta` ** k (else the
    learner's)."""
    warm_start: str = "planner"
    """The planner's warm start for each label: "planner", its own plan of the step before,
    shifted (the scene's planner); "learner", once a policy is fitted, the policy's own plan
    from the labelled state (`MPPIPlanner.policy_knots`), so that a label is a function of the
    state and the learner, not of the planner's history."""
    episode_steps: int = ranged(500, 1, MAX_STEPS)
    """Agent steps per rollout episode at most (a fall ends it sooner)."""
    hidden: tuple[int, ...] = ranged((256, 256), 1, 4096)
    """The policy's hidden layer widths."""
    epochs: int = ranged(40, 1, 10_000)
    """Passes over all labels per fit."""
    batch_size: int = ranged(256, 1, 65536)
    """Labels per gradient step."""
    lr: float = ranged(1e-3, 0.0, 1.0, above=True)
    """Adam's learning rate."""
    eval_episodes: int = ranged(3, 1, 1000)
    """Evaluation episodes after each fit (the policy alone)."""
    eval_steps: int = ranged(500, 1, MAX_STEPS)
    """Agent steps per evaluation episode."""
    max_wall_s: float = ranged(0.0, 0.0, 1e7)
    """Stop (checkpointed, resumable) after this much wall time in all (0: no cap)."""
    seed: int = ranged(0, 0, SEED_MAX)
    """Seed of the planner, the rollouts' starts and mixing, and the fits."""

    def __post_init__(self):
        check_fields(self)  # the ranges above: finite, typed, in range
        counts = ("steps", "iteration_steps", "episode_steps", "epochs", "batch_size",
                  "eval_episodes", "eval_steps")  # fmt: skip
        low = [f"{name}={getattr(self, name)}" for name in counts if getattr(self, name) < 1]
        if low:
            raise ValueError(f"{', '.join(low)}: accepted: integers >= 1")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden={self.hidden!r}: accepted: one or more widths >= 1")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if self.warm_start not in WARM_STARTS:
            raise ValueError(
                f"warm_start={self.warm_start!r}: accepted: {', '.join(map(repr, WARM_STARTS))}"
            )
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {self.beta!r}")


class Learner:
    """The policy, its optimiser and the labels: what a checkpoint holds."""

    def __init__(self, cfg: DaggerConfig, obs_dim: int, action_dim: int, bound: float):
        torch.manual_seed(cfg.seed)
        self.cfg = cfg
        self.policy = BCPolicy(obs_dim, action_dim, cfg.hidden, bound)
        self.opt = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr)
        self.obs: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.policy(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    def fit(self, rng: np.random.Generator) -> float:
        """`epochs` passes of Adam over every label; returns the last epoch's mean squared
        action error."""
        obs = torch.as_tensor(np.stack(self.obs), dtype=torch.float32)
        target = torch.as_tensor(np.stack(self.labels), dtype=torch.float32)
        self.policy.set_normaliser(obs)
        n, loss_sum = len(obs), 0.0
        for _ in range(self.cfg.epochs):
            order, loss_sum = torch.from_numpy(rng.permutation(n)), 0.0
            for lo in range(0, n, self.cfg.batch_size):
                idx = order[lo : lo + self.cfg.batch_size]
                loss = ((self.policy(obs[idx]) - target[idx]) ** 2).mean()
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                loss_sum += loss.item() * len(idx)
        return loss_sum / n

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(),
            "opt": self.opt.state_dict(),
            "obs": torch.as_tensor(np.stack(self.obs)) if self.obs else torch.zeros(0),
            "labels": torch.as_tensor(np.stack(self.labels)) if self.labels else torch.zeros(0),
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.opt.load_state_dict(state["opt"])
        self.obs = list(state["obs"].numpy()) if state["obs"].numel() else []
        self.labels = list(state["labels"].numpy()) if state["labels"].numel() else []


def evaluate(learner: Learner, env: PerturbedEnv, episodes: int, steps: int, seed: int) -> dict:
    """The policy alone from standing starts (module docstring); episode i from reset seed
    `seed` + i."""
    returns, upright, speeds, falls = [], [], [], 0
    for ep in range(episodes):
        obs, ret, up, speed = env.reset(seed=seed + ep), 0.0, 0, []
        for _ in range(steps):
            try:
                obs, r, done, info = env.step(learner.act(obs))
            except SimulationDiverged:
                falls += 1
                break
            ret += r
            up += env.head_height() > UPRIGHT_HEAD_HEIGHT
            speed.append(env.forward_speed())
            if done:
                falls += bool(info.get("fell"))
                break
        returns.append(ret)
        upright.append(up / steps)
        speeds.append(float(np.mean(speed)) if speed else 0.0)
    return {
        "mean_return": float(np.mean(returns)),
        "returns": returns,
        "mean_upright_frac": float(np.mean(upright)),
        "mean_forward_speed": float(np.mean(speeds)),
        "falls": falls,
        "episodes": episodes,
    }


def _fit_and_evaluate(
    learner, eval_env, cfg: DaggerConfig, loop, rng, iteration, p_planner, export
):
    """After iteration `iteration`'s labels: fit the policy to every label, evaluate it alone."""
    state = loop.state
    t0 = time.perf_counter()
    mse = learner.fit(rng)
    state["update_time_s"] += time.perf_counter() - t0
    state["updates"] += 1
    state["iteration"] = iteration + 1
    ev = evaluate(learner, eval_env, cfg.eval_episodes, cfg.eval_steps, EVAL_START)
    ev.update(iteration=iteration + 1, labels=len(learner.labels), fit_mse=mse,
              p_planner=p_planner, warm_start=cfg.warm_start)  # fmt: skip
    loop.evaluated(ev, export)
    tqdm.write(
        f"iteration {iteration + 1}: {len(learner.labels)} labels, fit mse "
        f"{mse:.4f}; alone: return {ev['mean_return']:.1f}, upright "
        f"{ev['mean_upright_frac']:.2f}, v_x {ev['mean_forward_speed']:.2f} m/s, "
        f"falls {ev['falls']}/{ev['episodes']}"
    )


def train(run: Path, cfg: DaggerConfig, resume: bool, command: list[str]) -> dict:
    """The DAgger loop; returns the final loop state."""
    scene = load_scene(cfg.scene, ["perturbation.mode=off"])
    if scene.agent.kind != "mppi":
        raise SceneError(
            f"--scene {cfg.scene}: agent.kind is {scene.agent.kind!r}; accepted: a scene with "
            "agent.kind = 'mppi' (e.g. humanoid-walk-mppi)"
        )
    folder = RunFolder(run)
    env = PerturbedEnv(build_env(scene, cfg.seed))
    eval_env = PerturbedEnv(build_env(scene, evaluation_env_seed(cfg.seed)))
    lqr = compute_standing_lqr(env)
    planner = MPPIPlanner(scene.agent, env, lqr.q_ref, lqr.u_ref, cfg.seed)
    learner = Learner(cfg, env.obs_dim, env.action_dim, float(env.action_bound))
    rng = np.random.default_rng(cfg.seed)
    state = new_state(command, label_time_s=0.0, iteration=0)
    if resume:
        folder.resume(learner, rng, state)
        planner.rng = np.random.default_rng([cfg.seed, state["step"]])
    state.update(train_config=dataclasses.asdict(cfg), action_repeat=scene.env.action_repeat,
                 sizes=[env.obs_dim, env.action_dim, float(env.action_bound)])  # fmt: skip
    loop = Loop(folder, state, cfg.steps, mininterval=30, smoothing=0.05)

    def out_of_time() -> bool:
        return cfg.max_wall_s > 0 and loop.wall_time() >= cfg.max_wall_s

    def export(path: Path) -> None:
        learner.policy.export(path, {"teacher_scene": cfg.scene})

    try:
        while state["step"] < cfg.steps and not out_of_time():
            iteration = state["step"] // cfg.iteration_steps
            p_planner = cfg.beta**iteration
            end = min((iteration + 1) * cfg.iteration_steps, cfg.steps)
            obs = env.reset(seed=episode_seed(cfg.seed, state["episode"]))
            planner.reset()
            ret, length, fell, upright, speed = 0.0, 0, False, 0, 0.0
            while length < cfg.episode_steps and state["step"] < end:
                t0 = time.perf_counter()
                warm = None
                if cfg.warm_start == "learner" and state["iteration"] > 0:
                    warm = planner.policy_knots(obs, learner.act)
                label = planner.act(obs, warm)
                state["label_time_s"] += time.perf_counter() - t0
                learner.obs.append(obs.copy())
                learner.labels.append(label.astype(np.float32))
                a = label if rng.random() < p_planner else learner.act(obs)
                loop.step()
                length += 1
                try:
                    obs, r, done, info = env.step(a)
                except SimulationDiverged:
                    fell = True
                    break
                ret += r
                upright += env.head_height() > UPRIGHT_HEAD_HEIGHT
                speed += env.forward_speed()
                if done:
                    fell = bool(info.get("fell"))
                    break
            loop.end_episode(
                {},
                **{"return": ret, "length": length, "fell": fell, "iteration": iteration,
                   "p_planner": p_planner, "upright_frac": upright / max(length, 1),
                   "mean_forward_speed": speed / max(length, 1)},
            )  # fmt: skip
            if state["step"] >= end:  # an iteration's labels are in: fit and evaluate
                _fit_and_evaluate(learner, eval_env, cfg, loop, rng, iteration, p_planner, export)
            loop.checkpoint(learner, rng, lambda _: None)  # every episode end: labels are dear
    except KeyboardInterrupt:  # Ctrl-C, SIGTERM, SIGHUP: keep every label taken so far
        loop.checkpoint(learner, rng, lambda _: None)
        raise
    return loop.close(learner, rng, lambda _: None)


def export(run: Path, dest: Path, which: str = "best") -> dict:
    """Copy the best (or latest) policy to `dest` with its manifest `dest.json`."""
    folder = RunFolder(run)
    lstate, _, state = folder.load_checkpoint()
    cfg = DaggerConfig(
        **{**state["train_config"], "hidden": tuple(state["train_config"]["hidden"])}
    )
    if which == "best" and folder.best() is not None:
        policy, ev = BCPolicy.load(folder.best_weights), folder.best()
    else:
        learner = Learner(cfg, *state["sizes"])
        learner.load_state_dict(lstate)
        policy, ev = learner.policy, (state["evals"][-1] if state["evals"] else {})
    base = run_manifest(state, ev, "humanoid-walk", state.get("action_repeat", 1))
    check_return(ev, None, "", run)
    export_checked(dest, lambda tmp: policy.export(tmp, {"teacher_scene": cfg.scene}))
    goal = ev.get("mean_upright_frac", 0) >= 0.95 and ev.get("mean_forward_speed", 0) >= 0.5
    manifest = {
        **base,
        "which": which,
        "policy": "MPPI planner distilled by DAgger: ELU MLP on [qpos without x, y; qvel], "
        "bound * tanh output",
        "teacher_scene": cfg.scene,
        "labels": state["step"],
        "planner_cpu_s": state["label_time_s"],
        "goal_upright_0.95_at_0.5_m_per_s": goal,
        "evaluation_protocol": (
            f"{cfg.eval_episodes} episodes of {cfg.eval_steps} agent steps from standing starts, "
            f"the policy alone; upright = head above {UPRIGHT_HEAD_HEIGHT} m, a fall counts "
            "the episode's remaining steps as not upright; forward speed = mean CoM v_x"
        ),
        "learning_curve": [{k: e[k] for k in CURVE_KEYS if k in e} for e in state["evals"]],
    }
    write_manifest(dest, manifest)
    if manifest["learning_curve"]:
        plot_learning_curve(manifest, dest.with_name(dest.stem + "-learning-curve.png"))
    return manifest


def plot_learning_curve(manifest: dict, path: Path) -> None:
    """The policy alone after each iteration: upright fraction, forward speed and falls per
    evaluation episode against the labels so far."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curve = manifest["learning_curve"]
    labels = [e["labels"] / 1e3 for e in curve]
    episodes = manifest["evaluation"].get("episodes", 1) or 1
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    series = (("mean_upright_frac", "upright fraction (head > 1 m)", 0.95),
              ("mean_forward_speed", "forward speed (m/s)", 0.5),
              ("falls", "falls per evaluation episode", None))  # fmt: skip
    for ax, (key, label, aim) in zip(axes, series, strict=True):
        values = [e[key] / episodes if key == "falls" else e[key] for e in curve]
        ax.plot(labels, values, marker="o")
        if aim is not None:
            ax.axhline(aim, color="grey", ls="--", lw=1, label=f"aim {aim:g}")
            ax.legend(loc="best", fontsize=8)
        ax.set_xlabel("planner labels (thousands)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"humanoid walk: MPPI distilled by DAgger ({manifest['teacher_scene']}), the policy alone "
        f"from standing starts, {episodes} episode{'s' * (episodes != 1)} of "
        f"{manifest['train_config']['eval_steps']} steps per point",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


COMMAND = TrainerCommand(
    prog="rwm-lab train humanoid-walk --dagger",
    description=__doc__.split("\n")[0],
    out="runs/humanoid-walk-dagger",
    export_to="humanoid-walk-bc.safetensors",
    configs={"train_config": DaggerConfig},
    resumable=("steps", "max_wall_s", "eval_episodes", "beta", "warm_start"),
    smoke={
        DaggerConfig: {
            "steps": 40,
            "iteration_steps": 20,
            "episode_steps": 15,
            "epochs": 2,
            "hidden": (16,),
            "eval_episodes": 1,
            "eval_steps": 10,
        }
    },
    smoke_help="a tiny run (a test): 2 iterations of 20 labels",
)


def _exported(m: dict) -> str:
    ev = m["evaluation"]
    return (
        f"{m['labels']} labels, upright {ev.get('mean_upright_frac')}, v_x "
        f"{ev.get('mean_forward_speed')}"
    )


def cli(argv: list[str] | None = None) -> int:
    """Entry point of `rwm-lab train humanoid-walk --dagger`."""
    return COMMAND.main(argv, train, export, _exported)
