"""dm_control suite tasks behind the lab's `Env` interface.

Flat observation (the suite's dict concatenated in order), action repeat (2 by default, as in
the paper), and the actuators' ctrlrange widened so that the executed action's hard bound is
[-action_bound, action_bound] = [-2, 2] (paper appendix A).
"""

from __future__ import annotations

import os
from collections.abc import Callable

# The lab draws MuJoCo scenes itself and never renders with dm_control: without this default,
# importing dm_control on a headless machine tries GLFW and warns about a missing DISPLAY.
os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco
import numpy as np
from dm_control import suite
from dm_control.rl.control import PhysicsError

from rwm_lab.envs import SimulationDiverged, check_finite
from rwm_lab.envs.push import apply_body_force


def flatten_observation(obs: dict) -> np.ndarray:
    """dm_control's OrderedDict of arrays -> one float32 vector."""
    return np.concatenate(
        [np.ravel(v) for v in obs.values()], dtype=np.float32, casting="same_kind"
    )


class DMCEnv:
    """A dm_control suite task with flat observations and action repeat."""

    def __init__(
        self,
        domain: str,
        task: str,
        action_repeat: int = 2,
        action_bound: float = 2.0,
        seed: int = 0,
        obs_mode: str = "features",
        initial_state: Callable[[DMCEnv, int], None] | None = None,
        fall_height: float = 0.0,
    ):
        if obs_mode not in ("features", "state"):
            raise ValueError(f"obs_mode must be 'features' or 'state', got {obs_mode!r}")
        self.obs_mode = obs_mode
        self.initial_state = initial_state
        """Optional hook (env, seed) that overwrites the task's random initial state."""
        self._episode_seed = seed
        self.fall_height = fall_height
        """Humanoid: an episode ends early when the head drops below this height (0 = never)."""
        self.fell = False
        self.name = f"{domain}-{task}"
        self.domain, self.task = domain, task
        self.action_repeat = action_repeat
        self.action_bound = action_bound
        self._env = suite.load(domain, task, task_kwargs={"random": seed})
        self._widen_ctrlrange()
        spec = self._env.action_spec()
        self.action_dim = int(spec.shape[0])
        self.obs_dim = int(
            sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
        )
        if obs_mode == "state":
            self.obs_dim = int(self.model.nq + self.model.nv)
        self.control_dt = float(self._env.control_timestep()) * action_repeat
        phys = self._env.physics
        self.actuator_names = tuple(phys.model.id2name(i, "actuator") for i in range(phys.model.nu))
        # The body whose height `head_height` reads (the task's own accessor names it), by index:
        # dm_control's named indexing costs microseconds a call, the same read by index does not.
        body = "head" if hasattr(phys, "head_height") else "torso"
        self._height_body = (
            phys.model.name2id(body, "body") if hasattr(phys, f"{body}_height") else -1
        )
        self.episode_steps = round(self._env._step_limit) // action_repeat  # agent steps

    def _widen_ctrlrange(self) -> None:
        model = self._env.physics.model
        model.actuator_ctrlrange[:] = (-self.action_bound, self.action_bound)
        model.actuator_ctrllimited[:] = 1

    @property
    def physics(self):
        """The dm_control Physics (named accessors such as `torso_height()`)."""
        return self._env.physics

    @property
    def model(self):
        return self._env.physics.model.ptr

    @property
    def data(self):
        return self._env.physics.data.ptr

    @property
    def sim_time(self) -> float:
        return float(self._env.physics.data.time)

    @property
    def n_substeps(self) -> int:
        """MuJoCo steps per agent step: the suite's per control step times the action repeat."""
        return int(self._env._n_sub_steps) * self.action_repeat

    def get_state(self) -> np.ndarray:
        """The physics state [qpos, qvel] (float64, a copy): what a recording keeps per step."""
        data = self.data
        return np.concatenate([data.qpos, data.qvel])

    def apply_force(self, body: int, force: np.ndarray, point: np.ndarray) -> None:
        """Hold an external `force` (N, world frame) at world `point` on `body` until changed
        or `clear_forces` (a push with the mouse; `rwm_lab.envs.push`)."""
        apply_body_force(self.model, self.data, body, force, point)

    def clear_forces(self) -> None:
        """No external force on any body (`apply_force` undone)."""
        self.data.xfrc_applied[:] = 0.0

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray | None = None) -> None:
        """Put the body at (qpos, qvel) with a cold solver warm start, for `physics_step`. The
        task's episode is not told: `reset` before stepping the env again.

        `set_state(state)` with one `get_state()` vector also runs `mj_forward`, so that body
        positions (`data.xpos`, `head_height()`) are those of the state, e.g. to draw a
        recorded step."""
        data = self.data
        if qvel is None:
            state = np.asarray(qpos, dtype=np.float64)
            nq, nv = self.model.nq, self.model.nv
            if state.shape != (nq + nv,):
                raise ValueError(
                    f"state of shape {state.shape}; accepted: ({nq + nv},) = qpos, qvel"
                )
            data.qpos[:], data.qvel[:] = state[:nq], state[nq:]
            data.qacc_warmstart[:] = 0.0
            mujoco.mj_forward(self.model, data)
            return
        data.qpos[:], data.qvel[:] = qpos, qvel
        data.qacc_warmstart[:] = 0.0

    def physics_step(self, ctrl: np.ndarray) -> np.ndarray:
        """One agent step of raw MuJoCo with `ctrl` held (`n_substeps` `mj_step`s; no task, no
        reward, no episode count, no bound applied): the state [qpos, qvel] after it."""
        model, data = self.model, self.data
        data.ctrl[:] = ctrl
        for _ in range(self.n_substeps):
            mujoco.mj_step(model, data)
        return np.concatenate([data.qpos, data.qvel])

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode; a seed reseeds the task's initial-state randomness."""
        if seed is not None:
            self._env.task._random = np.random.RandomState(seed)
            self._episode_seed = seed
        else:
            self._episode_seed += 1
        self.fell = False
        ts = self._env.reset()
        if self.initial_state is not None:
            self.initial_state(self, self._episode_seed)  # sets the state in a reset_context
            ts = ts._replace(observation=self._env.task.get_observation(self._env.physics))
        return check_finite(self._observe(ts.observation), self.name)

    def _observe(self, observation: dict | None) -> np.ndarray:
        if self.obs_mode == "state":
            d = self.data
            return np.concatenate([d.qpos, d.qvel]).astype(np.float32)
        return flatten_observation(observation)

    def _control_step(self, action: np.ndarray, observe: bool) -> tuple[float, dict | None, bool]:
        """dm_control's `Environment.step`, the same calls in the same order, without building
        an observation nobody reads (the first `action_repeat - 1` of each agent step) or a
        TimeStep: (reward, observation or None, episode over). `tests/test_envs.py` checks it
        against `Environment.step` bit for bit."""
        env = self._env
        task, physics = env._task, env._physics
        task.before_step(action, physics)
        physics.step(env._n_sub_steps)
        task.after_step(physics)
        reward = task.get_reward(physics)
        env._step_count += 1
        if env._step_count >= env._step_limit:
            discount = 1.0
        else:
            discount = task.get_termination(physics)
        over = discount is not None
        if over:
            env._reset_next_step = True
        observation = task.get_observation(physics) if observe or over else None
        return reward, observation, over

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, dict]:
        """Apply `action` for `action_repeat` control steps; reward is summed over them."""
        action = np.clip(
            np.asarray(action, dtype=np.float64), -self.action_bound, self.action_bound
        )
        reward = 0.0
        for i in range(self.action_repeat):
            try:
                r, observation, done = self._control_step(action, i == self.action_repeat - 1)
            except PhysicsError as exc:
                raise SimulationDiverged(f"{self.name}: {exc}") from exc
            reward += float(r or 0.0)
            if done:
                break
        obs = check_finite(self._observe(observation), self.name)
        if self.fall_height > 0 and self.head_height() < self.fall_height:
            self.fell = done = True
        return obs, reward, done, {"fell": self.fell} if self.fall_height > 0 else {}

    def head_height(self) -> float:
        """Height of the head (humanoid) or torso (walker), metres."""
        phys = self._env.physics
        if self._height_body >= 0:  # = phys.head_height() / phys.torso_height(), bit for bit
            return float(phys.data.xpos[self._height_body, 2])
        return float(phys.torso_height())  # no such body: the task's accessor says what is wrong

    def forward_speed(self) -> float:
        """x velocity of the body's centre of mass (the subtree of its root body), m/s."""
        return float(self._env.physics.data.subtree_linvel[1, 0])

    def task_values(self) -> dict:
        """Per-step task values for the records: head height, forward speed and, if falls
        count, `fell`."""
        values = {"head_height": self.head_height(), "forward_speed": self.forward_speed()}
        if self.fall_height > 0:
            values["fell"] = self.fell
        return values
