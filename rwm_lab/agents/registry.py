"""The scene's frozen parts (encoder, base policy, latent dynamics), built from `[agent]`."""

from __future__ import annotations

from rwm_lab.agents.base import BasePolicy
from rwm_lab.agents.checkpoint import load_checked_path, unreadable
from rwm_lab.config.scene import Scene

BASE_POLICY_KINDS = ("lqr", "sac", "bc", "mppi")
"""Agent kinds whose base policy runs without a world model (`build_agent(world_model=False)`)."""


def build_agent(scene: Scene, env, world_model: bool = True):
    """The agent the scene names, its checkpoint read and checked against `env`; with
    `world_model=False` its base policy alone (a `BasePolicy`: the data a world model is
    fitted to is collected with it, so no world model is read)."""
    cfg = scene.agent
    if not world_model:
        return _base_policy(scene, env)
    if cfg.kind == "pd":
        from rwm_lab.agents.pointmass import PointMassAgent

        return PointMassAgent(
            cfg.kp,
            cfg.kd,
            cfg.fit_steps,
            scene.run.seed,
            scene.env.trial_steps,
            scene.env.target_radius,
            cfg.max_action,
        )
    if cfg.kind == "tdmpc2":
        from rwm_lab.agents.tdmpc2 import TDMPC2Agent

        path = load_checked_path(scene)
        try:
            return TDMPC2Agent.load(path)
        except Exception as exc:  # any failure to parse the file is the checkpoint's fault
            raise unreadable(
                scene, "checkpoint", path, exc, "re-export it or point agent.checkpoint elsewhere"
            ) from exc
    if cfg.kind == "sac":
        from rwm_lab.agents.sac import load_sac_agent

        return load_sac_agent(scene, env)
    if cfg.kind == "bc":
        from rwm_lab.agents.bc import load_bc_agent

        return load_bc_agent(scene, env)
    if cfg.kind == "mppi":
        from rwm_lab.agents.mppi import load_mppi_agent

        return load_mppi_agent(scene, env)
    from rwm_lab.agents.lqr import load_lqr_agent

    return load_lqr_agent(scene, env)


def _base_policy(scene: Scene, env) -> BasePolicy:
    """The scene's pi0 on NumPy states, built as its agent builds it."""
    kind = scene.agent.kind
    if kind not in BASE_POLICY_KINDS:
        raise ValueError(
            f"scene {scene.name!r}: agent.kind {kind!r} has no base policy apart from its "
            f"agent; accepted: {', '.join(BASE_POLICY_KINDS)}"
        )
    from rwm_lab.agents.lqr import compute_standing_lqr

    if kind == "lqr":  # no manifest entries: humanoid-stand's manifest stays as it was
        return BasePolicy(compute_standing_lqr(env).act)
    if kind == "mppi":  # the planner (slow: ~0.1-0.3 s an agent step)
        from rwm_lab.agents.mppi import MPPIPlanner

        ref = compute_standing_lqr(env)
        planner = MPPIPlanner(scene.agent, env, ref.q_ref, ref.u_ref, scene.run.seed)
        return BasePolicy(planner.act, planner.reset, {"base_policy": {"kind": "mppi"}})
    path = load_checked_path(scene)
    if kind == "bc":
        from rwm_lab.agents.bc import bc_base_policy

        return bc_base_policy(path, scene.agent.checkpoint)
    from rwm_lab.agents.sac import sac_base_policy

    return sac_base_policy(path, env, scene.agent.checkpoint)
