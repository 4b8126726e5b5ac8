"""Environments of the lab: the point-mass reaching task and a dm_control wrapper.

Every environment follows the same small interface (`Env`): `reset(seed) -> obs`,
`step(action) -> (obs, reward, done, info)`, plus the raw MuJoCo `model` / `data` that the
viewer draws. Perturbations are applied to the action *before* `step` by the one rollout
wrapper, `rwm_lab.envs.perturbed.PerturbedEnv`, so an environment never knows about them and a
controller never sees them; `rwm_lab.envs.seeds` states every rollout's seeds.
"""

from __future__ import annotations

from typing import Protocol

import mujoco
import numpy as np


class SimulationDiverged(RuntimeError):
    """The physics produced a non-finite state (NaN/inf)."""


class Env(Protocol):
    name: str
    obs_dim: int
    action_dim: int
    actuator_names: tuple[str, ...]
    control_dt: float
    """Seconds of simulated time per agent step (action repeat included)."""
    action_bound: float
    """Hard bound on the executed action, per component."""
    model: mujoco.MjModel
    data: mujoco.MjData

    def reset(self, seed: int | None = None) -> np.ndarray: ...

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, dict]:
        """`info` may hold `boundary` (the next transition does not follow this one),
        `model_obs` (the observation F should have predicted, where it differs) and `reach`
        (a finished reach of the point mass)."""
        ...

    def task_values(self) -> dict:
        """Task-specific values recorded every step (point mass: position and target;
        humanoid: head height and whether it fell)."""
        ...

    @property
    def sim_time(self) -> float: ...


def check_finite(obs: np.ndarray, env_name: str) -> np.ndarray:
    """Raise `SimulationDiverged` if the observation holds a NaN or inf."""
    if not np.all(np.isfinite(obs)):
        bad = np.flatnonzero(~np.isfinite(obs))[:5].tolist()
        raise SimulationDiverged(
            f"{env_name}: the simulation produced a non-finite observation at indices {bad}; "
            "the episode is reset (reduce the perturbation or the controller's learning rate)"
        )
    return obs
