"""The scene's environment, built from its `[env]` section."""

from __future__ import annotations

from rwm_lab.config.scene import Scene


def build_env(scene: Scene, seed: int):
    """The point-mass task or a dm_control task, as the scene says."""
    cfg = scene.env
    if cfg.kind == "pointmass":
        from rwm_lab.envs.pointmass import PointMassReach

        return PointMassReach(
            cfg.trial_steps, cfg.target_radius, cfg.action_bound, cfg.episode_steps, seed=seed
        )
    from rwm_lab.envs.dmc import DMCEnv
    from rwm_lab.envs.standing import standing_initial_state

    initial_state = standing_initial_state if cfg.initial_state == "standing" else None
    return DMCEnv(
        cfg.domain,
        cfg.task,
        cfg.action_repeat,
        cfg.action_bound,
        seed=seed,
        obs_mode=cfg.obs_mode,
        initial_state=initial_state,
        fall_height=cfg.fall_height,
    )
