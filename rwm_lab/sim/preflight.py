"""Checks made before a session runs, where the environment and the agent are known.

`build_session` is what the command line and the panel call: the scene's lists and indices are
checked against the environment (cheap, before an agent is fitted or loaded), the session is
built, and the agent (its checkpoint) is tried once on the environment's first observation, so
a checkpoint of the wrong sizes is refused with a message instead of failing inside a step.
Any other failure while building is reported as `SessionBuildError`, naming the scene.
"""

from __future__ import annotations

import torch

from rwm_lab.agents.checkpoint import CheckpointError
from rwm_lab.config.scene import Scene, SceneError, check_fits, check_seed
from rwm_lab.envs.registry import build_env
from rwm_lab.sim.session import Session


class SessionBuildError(ValueError):
    """A scene that validated could still not be built into a session (its values blew up)."""


def check_env(scene: Scene, seed: int | None = None) -> None:
    """SceneError unless the scene's per-actuator lists and observation indices fit its env."""
    env = build_env(scene, scene.run.seed if seed is None else seed)
    try:
        check_fits(scene, env.obs_dim, env.actuator_names)
    finally:
        close = getattr(env, "close", None)
        if callable(close):
            close()


def check_agent(session: Session) -> None:
    """CheckpointError unless the agent takes the env's observation and acts with its actuators."""
    env, agent, scene = session.env, session.agent, session.scene
    what = f"checkpoint {str(scene.checkpoint_path())!r}" if scene.agent.checkpoint else "agent"
    sizes = f"the environment has {env.obs_dim} observations and {env.action_dim} actions"
    if agent.action_dim != env.action_dim:
        raise CheckpointError(
            f"scene {scene.name!r}: {what} acts with {agent.action_dim} actions, {sizes}; "
            "use the checkpoint trained for this task"
        )
    try:
        with torch.no_grad():
            obs = torch.from_numpy(session.obs)
            z = agent.encode(obs)
            a0 = agent.base_action(obs, z)
            zhat = agent.next(z, a0)
    except Exception as exc:
        raise CheckpointError(
            f"scene {scene.name!r}: {what} does not fit the environment ({sizes}): "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    if tuple(a0.shape) != (env.action_dim,) or tuple(zhat.shape) != tuple(z.shape):
        raise CheckpointError(
            f"scene {scene.name!r}: {what} gives actions {tuple(a0.shape)} and predictions "
            f"{tuple(zhat.shape)} for latents {tuple(z.shape)}; {sizes}"
        )


def build_session(
    scene: Scene,
    controller: str | None = None,
    perturbation: str | None = None,
    seed: int | None = None,
) -> Session:
    """A checked Session of `scene` (see the module's docstring)."""
    if seed is not None:
        check_seed(seed)
    check_env(scene, seed)
    try:
        session = Session(scene, controller=controller, perturbation=perturbation, seed=seed)
    except (SceneError, CheckpointError, KeyboardInterrupt):
        raise
    except MemoryError:
        raise SessionBuildError(f"scene {scene.name!r}: out of memory while building it") from None
    except Exception as exc:
        raise SessionBuildError(
            f"scene {scene.name!r} could not be built: {type(exc).__name__}: {exc}"
        ) from exc
    check_agent(session)
    return session


def build_condition_session(
    scene: Scene,
    condition: str | None = None,
    perturbation: str | None = None,
    seed: int | None = None,
) -> Session:
    """A checked Session of `scene` running the registry's `condition` (`rwm-paper`,
    `rwm[lr=0.01]`, ...; None: the scene's own controller), checked as `build_session` checks."""
    from rwm_lab.sim.conditions import condition_scene, condition_session, parse_condition

    if condition is None:
        return build_session(scene, perturbation=perturbation, seed=seed)
    cond = parse_condition(condition)[0]
    if cond.controller != "online":
        return build_session(
            condition_scene(scene, cond), cond.controller, perturbation=perturbation, seed=seed
        )
    if perturbation not in (None, "scene"):
        scene = scene.replace("perturbation", mode=perturbation)
    if seed is not None:
        check_seed(seed)
    check_env(scene, seed)
    session = condition_session(scene, cond, scene.run.seed if seed is None else seed)
    check_agent(session)
    return session
