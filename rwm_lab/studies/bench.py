"""`rwm-lab bench`: agent steps per second per controller, side by side in one run.

Controllers are measured in interleaved rounds (none, rwm, ..., none, rwm, ...) so that the
machine's drift affects them alike; the best round of each is reported with its time per step
relative to none (the paper's online overhead: 1.8 h vs 1.4 h per 1M steps, 1.29x; TD-MPC2
online 16.5 h, 11.8x).
"""

from __future__ import annotations

import time

import numpy as np

from rwm_lab.agents.tdmpc2 import TDMPC2, TDMPC2Agent, TDMPC2Config, world_model_kwargs
from rwm_lab.config.scene import load_scene
from rwm_lab.core.world_model import WorldModel
from rwm_lab.sim.conditions import condition_scene, condition_session, parse_condition
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session

GENERIC = {
    "none": "none",
    "rwm (paper: 2x512 Adam, H=1)": "rwm-paper",
    "rwm (2x64 SGD leak)": "rwm-leaky",
    "jacobian": "jacobian",
}
TRAINED_WALKER = {
    "none": "none",
    "rwm (scene: 2x64 SGD leak)": "rwm",
    "rwm (paper: 2x512 Adam, H=1)": "rwm-paper",
    "online TD-MPC2 (no planning)": "online",
}
SCENE_CONTROLLER = {
    "none": "none",
    "rwm (the scene's controller)": "rwm",
    "rwm (plain gradient, 2x64 SGD)": "rwm-plain",
    "rwm (paper: 2x512 Adam, H=1)": "rwm-paper",
    "jacobian": "jacobian",
}
"""Bench label -> condition (rwm_lab.sim.conditions), per kind of scene."""


def variants(scene_name: str, conditions: list[str] | None = None) -> dict[str, str]:
    """Bench label -> condition: the default set of the scene's kind, or `conditions` (each its
    own label) beside none."""
    if conditions is not None:
        return {"none": "none", **{c: c for c in conditions if c != "none"}}
    if scene_name == "walker-step":
        return TRAINED_WALKER
    if scene_name.startswith("humanoid"):
        return SCENE_CONTROLLER
    return GENERIC


def _session(scene_name: str, condition: str) -> Session:
    if scene_name == "walker-untrained":
        cond = parse_condition(condition)[0]
        scene = condition_scene(load_scene("walker-step"), cond)
        cfg = TDMPC2Config()
        agent = TDMPC2Agent(WorldModel(24, 6, **world_model_kwargs(cfg)), cfg)
        return Session(scene, controller=cond.controller, agent=agent)
    scene = load_scene(scene_name)
    return condition_session(scene, condition, scene.run.seed)


def steps_per_second(session: Session, steps: int) -> float:
    """Agent steps per second of `run` with no sink (after a warm-up: first calls allocate)."""
    run(session, 50)
    t = time.perf_counter()
    run(session, steps)
    return steps / (time.perf_counter() - t)


BARE = "bare dm_control loop, the lab's actions"
"""The scene's dm_control task stepped directly (action repeat included, no agent, no lab) with
the actions No Adaptation executed, replayed in order: the same physics as the lab's loop, and
the ceiling its No Adaptation loop is compared with."""
BARE_ZERO = "bare dm_control loop, zero action"
"""The same with a zero action: the body lies still, whose contacts cost the physics less than a
walking body's (shown beside it, so the two ceilings can be compared)."""


class BareDMCLoop:
    """`suite.load(domain, task)` stepped `action_repeat` times per agent step, reset at its
    episode ends: what a user's own loop costs before any network runs. `actions` (steps, A):
    replayed in order (cycled); None: a zero action."""

    def __init__(self, scene, actions: np.ndarray | None = None):
        from dm_control import suite

        self.env = suite.load(scene.env.domain, scene.env.task, task_kwargs={"random": 0})
        model = self.env.physics.model  # the lab's action bound (as `DMCEnv` widens it)
        model.actuator_ctrlrange[:] = (-scene.env.action_bound, scene.env.action_bound)
        self.repeat = scene.env.action_repeat
        shape = self.env.action_spec().shape
        self.actions = np.zeros((1, *shape)) if actions is None else np.asarray(actions, float)
        self.env.reset()

    def steps_per_second(self, steps: int) -> float:
        env, actions = self.env, self.actions
        n = len(actions)
        t = time.perf_counter()
        for i in range(steps):
            a = actions[i % n]
            for _ in range(self.repeat):
                ts = env.step(a)
            if ts.last():
                env.reset()
        return steps / (time.perf_counter() - t)


def executed_actions(session: Session, steps: int) -> np.ndarray:
    """The actions `session` executes (after the perturbation) over `steps` agent steps."""
    actions: list[np.ndarray] = []
    run(session, steps, [lambda r: actions.append(r.effective_action.copy())])
    return np.array(actions)


def run_bench(
    scenes: list[str], steps: int, repeats: int, conditions: list[str] | None = None
) -> dict[str, dict[str, float]]:
    """Steps/s of each of `variants(scene, conditions)` per scene, printed with ratios to none."""
    results: dict[str, dict[str, float]] = {}
    for scene_name in scenes:
        table = variants(scene_name, conditions)
        sessions = {name: _session(scene_name, c) for name, c in table.items()}
        measures = {name: (lambda n, s=s: steps_per_second(s, n)) for name, s in sessions.items()}
        scene = sessions["none"].scene
        if scene.env.kind == "dmc" and scene_name != "walker-untrained":
            replay = executed_actions(_session(scene_name, "none"), steps)
            measures[BARE] = BareDMCLoop(scene, replay).steps_per_second
            measures[BARE_ZERO] = BareDMCLoop(scene).steps_per_second
        best = dict.fromkeys(measures, 0.0)
        for _ in range(repeats):
            for name, measure in measures.items():
                n = max(steps // 20, 50) if "online" in name else steps  # ~70 ms per step
                best[name] = max(best[name], measure(n))
        results[scene_name] = best
        print(f"\n{scene_name}: agent steps/s (best of {repeats} interleaved rounds of {steps})")
        for name, sps in best.items():
            if name in (BARE, BARE_ZERO):
                print(
                    f"  {name:32s} {sps:9.1f} steps/s   none runs at "
                    f"{best['none'] / sps:5.0%} of it"
                )
            else:
                print(
                    f"  {name:32s} {sps:9.1f} steps/s   {best['none'] / sps:5.2f}x the time of none"
                )
    return results


STAGES = {
    "environment step": ("env", "step"),
    "encoder e(s')": ("agent", "encode"),
    "policy prior pi0(z)": ("agent", "base_action"),
    "F(z, a0) (+ its gradient)": ("dynamics", "evaluate"),
    "controller act": ("controller", "act"),
    "controller update": ("controller", "update"),
    "perturbation": ("perturbation", "state"),
    "step record": (None, "_record"),
}
"""Breakdown stage -> (the session's attribute holding it, or None: the session; its method)."""


def breakdown(session: Session, steps: int) -> dict[str, float]:
    """Microseconds per agent step spent in each of `STAGES` while `run(session, steps)` steps
    it, each stage's call timed in place (a timer wraps the method on this session's own
    objects; its own cost lands in "the loop's own"), and "the loop's own" for the rest (the
    session's glue, `run`)."""
    run(session, 50)
    spent = dict.fromkeys(STAGES, 0.0)
    wrapped = []
    for stage, (owner, method) in STAGES.items():
        obj = session if owner is None else getattr(session, owner)
        inner = getattr(obj, method)

        def timed(*args, _inner=inner, _stage=stage, **kwargs):
            t = time.perf_counter()
            try:
                return _inner(*args, **kwargs)
            finally:
                spent[_stage] += time.perf_counter() - t

        setattr(obj, method, timed)  # an instance attribute shadows the method
        wrapped.append((obj, method))
    try:
        t = time.perf_counter()
        run(session, steps)
        total = time.perf_counter() - t
    finally:
        for obj, method in wrapped:
            delattr(obj, method)
    per_step = {stage: s / steps * 1e6 for stage, s in spent.items()}
    per_step["the loop's own"] = total / steps * 1e6 - sum(per_step.values())
    per_step["total"] = total / steps * 1e6
    return per_step


def run_breakdown(scenes: list[str], steps: int, repeats: int) -> dict[str, dict]:
    """`breakdown` of none and the scene's rwm on each scene (the round with the shortest
    total of `repeats` interleaved rounds), printed as a table beside the bare loop's time."""
    results: dict[str, dict] = {}
    for scene_name in scenes:
        sessions = {c: _session(scene_name, c) for c in ("none", "rwm")}
        best: dict[str, dict] = {}
        for _ in range(repeats):
            for c, session in sessions.items():
                b = breakdown(session, steps)
                if c not in best or b["total"] < best[c]["total"]:
                    best[c] = b
        scene = sessions["none"].scene
        bare = None
        if scene.env.kind == "dmc" and scene_name != "walker-untrained":
            replay = executed_actions(_session(scene_name, "none"), steps)
            loop = BareDMCLoop(scene, replay)
            bare = 1e6 / max(loop.steps_per_second(steps) for _ in range(repeats))
        results[scene_name] = {**best, "bare dm_control loop": bare}
        print(f"\n{scene_name}: microseconds per agent step (the best of {repeats} rounds)")
        print(f"  {'stage':28s} {'none':>8s} {'rwm':>8s}")
        for stage in [*STAGES, "the loop's own", "total"]:
            print(f"  {stage:28s} {best['none'][stage]:8.1f} {best['rwm'][stage]:8.1f}")
        if bare is not None:
            print(f"  {'bare dm_control loop':28s} {bare:8.1f}")
    return results


def update_times(repeats: int, updates: int = 20, batch: int = 128) -> dict[str, float]:
    """ms per TD-MPC2 update of the walker's size (random data: the cost does not depend on
    it), for fp32/bf16 x SiLU/Mish, measured in interleaved rounds (best round reported)."""
    import dataclasses

    import torch

    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    base = TDMPC2Config()
    H = base.horizon
    obs = torch.randn(H + 1, batch, 24, generator=gen)
    action = torch.rand(H, batch, 6, generator=gen) * 2 - 1
    reward = torch.rand(H, batch, 1, generator=gen)
    learners = {
        f"{dtype} {act}": TDMPC2(24, 6, dataclasses.replace(base, dtype=dtype, act=act))
        for dtype in ("fp32", "bf16")
        for act in ("silu", "mish")
    }
    best = dict.fromkeys(learners, float("inf"))
    for learner in learners.values():  # warm-up: first calls allocate
        for _ in range(3):
            learner.update(obs, action, reward)
    for _ in range(repeats):
        for name, learner in learners.items():
            t = time.perf_counter()
            for _ in range(updates):
                learner.update(obs, action, reward)
            best[name] = min(best[name], (time.perf_counter() - t) / updates * 1e3)
    print(
        f"\nTD-MPC2 update, walker sizes, batch {batch}, horizon {H}, 1 thread "
        f"(best of {repeats} interleaved rounds of {updates}):"
    )
    for name, ms in best.items():
        print(f"  {name:12s} {ms:7.1f} ms per update")
    return best
