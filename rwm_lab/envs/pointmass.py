"""Planar point-mass reaching: centre-out reaches to 8 targets and back, as in human
motor-adaptation experiments.

A 1 kg puck slides on two frictionless slide joints driven by two motors (x, y). Each trial has
a fixed length: `trial_steps // 2` agent steps reaching to one of 8 targets on a circle, then
the rest returning to the centre. Fixed trial timing keeps the perturbation schedule (counted
in agent steps) independent of the controller. Observation: position (2), velocity (2) and the
target relative to the position (2); the latent is the observation itself (z = s).

A curl force field (the motor-learning literature's velocity-dependent perturbation) is applied
here, at every physics step, when `curl` is set: f = curl * (-v_y, v_x) newtons, perpendicular
to the puck's velocity (counter-clockwise for a positive strength).
"""

from __future__ import annotations

import mujoco
import numpy as np

from rwm_lab.core.metrics import ReachTracker
from rwm_lab.envs import check_finite
from rwm_lab.envs.push import apply_body_force

GEAR = 2.0  # newtons per unit of action

MJCF = f"""
<mujoco model="pointmass_reach">
  <option timestep="0.002" integrator="implicitfast"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 1"/>
    <geom name="floor" type="plane" size="0.3 0.3 0.01" rgba="0.85 0.85 0.85 1"/>
    <body name="puck" pos="0 0 0.01">
      <joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.5"/>
      <geom name="puck" type="sphere" size="0.01" mass="1" rgba="0.2 0.4 0.9 1"
            contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="x" joint="x" gear="{GEAR}" ctrlrange="-2 2" ctrllimited="true"/>
    <motor name="y" joint="y" gear="{GEAR}" ctrlrange="-2 2" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def target_positions(radius: float, n: int = 8) -> np.ndarray:
    """(n, 2) targets on a circle, counter-clockwise from +x."""
    ang = np.arange(n) * 2 * np.pi / n
    return radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)


class PointMassReach:
    """Centre-out reaching with fixed-length trials; one agent step = 5 physics steps (10 ms)."""

    obs_dim = 6
    action_dim = 2
    actuator_names = ("x", "y")
    n_substeps = 5

    def __init__(
        self,
        trial_steps: int = 160,
        target_radius: float = 0.1,
        action_bound: float = 2.0,
        episode_steps: int = 0,
        seed: int = 0,
    ):
        self.name = "pointmass-reach"
        self.model = mujoco.MjModel.from_xml_string(MJCF)
        self.model.actuator_ctrlrange[:] = (-action_bound, action_bound)
        self.data = mujoco.MjData(self.model)
        self.action_bound = action_bound
        self.trial_steps = trial_steps
        self.out_steps = trial_steps // 2
        self.targets = target_positions(target_radius)
        self.episode_steps = episode_steps or 8 * trial_steps
        self.control_dt = self.model.opt.timestep * self.n_substeps
        self.seed = seed
        self.t = 0  # agent steps since reset
        self.trial = 0  # trials since the env was created (keeps counting across episodes)
        self._order = self._target_order(0)
        self.reaches = ReachTracker()
        """Measures each outward reach; its index counts on across episodes."""
        self.curl = 0.0
        """Strength of the curl force field, N s/m (0: none); set per step by the session."""
        self._curl_applied = False

    def _target_order(self, block: int) -> np.ndarray:
        """A seeded permutation of the 8 targets for each block of 8 trials."""
        return np.random.default_rng([self.seed, block]).permutation(len(self.targets))

    @property
    def sim_time(self) -> float:
        return float(self.data.time)

    @property
    def position(self) -> np.ndarray:
        return self.data.qpos[:2].copy()

    @property
    def target_index(self) -> int:
        return int(self._order[self.trial % len(self.targets)])

    @property
    def reaching_out(self) -> bool:
        """True during the outward half of a trial."""
        return (self.t % self.trial_steps) < self.out_steps

    @property
    def target(self) -> np.ndarray:
        """The current goal: the trial's target while reaching out, else the centre."""
        return self.targets[self.target_index] if self.reaching_out else np.zeros(2)

    def task_values(self) -> dict:
        """Per-step task values for the records: the puck's position and the current goal."""
        return {"position": self.position, "target": self.target.copy()}

    def get_state(self) -> np.ndarray:
        """The puck's physics state [x, y, vx, vy] (float64, a copy): what a recording keeps."""
        data = self.data
        return np.concatenate([data.qpos[:2], data.qvel[:2]])

    def apply_force(self, body: int, force: np.ndarray, point: np.ndarray) -> None:
        """Hold an external `force` (N, world frame) at world `point` on `body` until changed
        or `clear_forces` (a push with the mouse; `rwm_lab.envs.push`)."""
        apply_body_force(self.model, self.data, body, force, point)

    def clear_forces(self) -> None:
        """No external force on any body (`apply_force` undone)."""
        self.data.xfrc_applied[:] = 0.0

    def set_state(self, state: np.ndarray) -> None:
        """Put the puck at a `get_state()` state (positions computed, `mj_forward`); the trial
        counters are not told: `reset` before stepping the env again."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (4,):
            raise ValueError(f"state of shape {state.shape}; accepted: (4,) = x, y, vx, vy")
        data = self.data
        data.qpos[:2], data.qvel[:2] = state[:2], state[2:]
        data.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, data)

    def observe(self) -> np.ndarray:
        pos, vel = self.data.qpos[:2], self.data.qvel[:2]
        return check_finite(
            np.concatenate([pos, vel, self.target - pos]).astype(np.float32), self.name
        )

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Puck at rest at the centre; the trial counter keeps counting across episodes."""
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self.t = 0
        self.reaches.begin(self.position, self.target, self.target_index)
        return self.observe()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, dict]:
        """Apply the effective action for one agent step.

        `info` holds `boundary` (the goal changed at this step, so the transition is not one the
        dynamics model can predict), `trial`, `reach_start`/`reach_end` events, the finished
        reach (`reach`, a `Reach`, at `reach_end`) and at a boundary `model_obs`: the observation
        relative to the goal that was in force *before* the switch (what F could predict).
        """
        self.data.ctrl[:] = np.clip(action, -self.action_bound, self.action_bound)
        curl = float(self.curl)
        for _ in range(self.n_substeps):
            if curl or self._curl_applied:  # f = b (-v_y, v_x), from this physics step's velocity
                vx, vy = self.data.qvel[0], self.data.qvel[1]
                self.data.qfrc_applied[:2] = (-curl * vy, curl * vx)
                self._curl_applied = bool(curl)
            mujoco.mj_step(self.model, self.data)
        goal_before = self.target
        self.t += 1
        info: dict = {"trial": self.trial, "target_index": self.target_index}
        phase = self.t % self.trial_steps
        if phase == self.out_steps:
            info["reach_end"] = True
        if phase == 0:
            self.trial += 1
            if self.trial % len(self.targets) == 0:
                self._order = self._target_order(self.trial // len(self.targets))
            info["reach_start"] = True
        boundary = phase in (0, self.out_steps)
        info["boundary"] = boundary
        obs = self.observe()
        self.reaches.observe(self.position, obs[2:4])
        if phase == self.out_steps:
            info["reach"] = self.reaches.end(self.position)
        elif phase == 0:
            self.reaches.begin(self.position, self.target, self.target_index)
        if (
            boundary
        ):  # what the model could have predicted: the old goal, relative to the new position
            info["model_obs"] = np.concatenate(
                [obs[:4], (goal_before - obs[:2]).astype(np.float32)]
            )
        dist = float(np.linalg.norm(obs[4:6]))
        reward = float(np.exp(-((dist / 0.02) ** 2)))  # ~1 on the goal, ~0 beyond 4 cm
        done = self.t >= self.episode_steps
        return obs, reward, done, info
