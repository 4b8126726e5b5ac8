"""The scene's frozen parts (encoder, base policy, latent dynamics), built from `[agent]`."""

from __future__ import annotations

from rwm_lab.agents.checkpoint import load_checked_path, unreadable
from rwm_lab.config.scene import Scene


def build_agent(scene: Scene, env):
    """The agent the scene names, its checkpoint read and checked against `env`."""
    cfg = scene.agent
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
