"""A sampling model-predictive controller (MPPI) for dm_control's humanoid: a walking pi0.

`MPPIPlanner` plans on its own copy of the nominal humanoid (the body as it was before any
perturbation: that is the frozen base policy RWM corrects). Every agent step it puts the observed
state [qpos, qvel] into the copy, perturbs the plan's spline knots with Gaussian noise, rolls all
samples out at once with `mujoco.rollout` and moves the knots to the samples' softmin-weighted
mean (model predictive path integral control, Williams et al. 2017); the first control is the
action, and the plan, shifted by one agent step, warm-starts the next call. The cost reads sensors
added to the planning model (head, centre of mass, torso axes, feet) and the rolled-out state.
`MPPIAgent` is the `Agent` protocol: `base_action` is the planner, the encoder and the latent
dynamics are a fitted humanoid world model's (`lqr.lqr_world_model_agent`).
"""

from __future__ import annotations

import logging
import weakref

import mujoco
import numpy as np
import torch
from dm_control.suite import humanoid
from mujoco import rollout

from rwm_lab.agents.base import FrozenAgent
from rwm_lab.agents.lqr import LQRAgent, lqr_world_model_agent
from rwm_lab.config.scene import MPPI_WEIGHTS, AgentConfig
from rwm_lab.envs.standing import FOOT_GEOMS


class _UnstableRollouts(logging.Filter):
    """Drops MuJoCo's "simulation is unstable" warnings (logged through absl) while the planner
    rolls out its samples: a diverged sample gets an infinite cost and is never chosen."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "simulation is unstable" not in record.getMessage()


_UNSTABLE = _UnstableRollouts()

_S, _O = mujoco.mjtSensor, mujoco.mjtObj
SENSORS = {
    "head": (_S.mjSENS_FRAMEPOS, "head"),
    "com": (_S.mjSENS_SUBTREECOM, "torso"),
    "com_vel": (_S.mjSENS_SUBTREELINVEL, "torso"),
    "torso_z": (_S.mjSENS_FRAMEZAXIS, "torso"),
    "torso_x": (_S.mjSENS_FRAMEXAXIS, "torso"),
    **{geom: (_S.mjSENS_FRAMEPOS, geom) for geom in FOOT_GEOMS},
}
"""The planning model's sensors (3 values each, world frame; bodies, and the foot capsules'
centres), in this order; the task's own sensors (touch, force) are removed."""

UPRIGHT = 0.95
"""The torso's z axis' vertical component above which tilt costs nothing (standing: 0.997,
pitched forward by 5 degrees; the stand reward's bound is 0.9)."""

FEET_APART = 0.2
"""Lateral foot separation (m) below which the feet cost rises (standing: 0.2 m)."""

JUMP = 0.3
"""A root displacement (m) between calls beyond which the plan restarts (a new episode)."""


def planning_model(env, timestep: float, solver_iterations: int) -> mujoco.MjModel:
    """dm_control's humanoid with `SENSORS` only, `timestep` and `solver_iterations`, and the
    actuator ranges of `env`'s (nominal) model; the sizes are checked against it."""
    xml, assets = humanoid.get_model_and_assets()
    spec = mujoco.MjSpec.from_string(xml, assets)
    for sensor in list(spec.sensors):
        spec.delete(sensor)
    for kind, name in SENSORS.values():
        objtype = _O.mjOBJ_GEOM if name in FOOT_GEOMS else _O.mjOBJ_BODY
        spec.add_sensor(type=kind, objtype=objtype, objname=name)
    model = spec.compile()
    nominal = env.model
    if (model.nq, model.nv, model.nu) != (nominal.nq, nominal.nv, nominal.nu) or not np.allclose(
        model.body_mass, nominal.body_mass
    ):
        raise ValueError(f"{env.name}: the planning model does not match the environment's")
    model.actuator_ctrlrange[:] = nominal.actuator_ctrlrange
    model.actuator_ctrllimited[:] = nominal.actuator_ctrllimited
    model.opt.timestep = timestep
    model.opt.iterations = solver_iterations
    model.opt.ls_iterations = min(solver_iterations, int(nominal.opt.ls_iterations))
    return model


def interpolation(times: np.ndarray, knot_times: np.ndarray) -> np.ndarray:
    """(len(times), K) weights of the linear spline through K knots at `times` (held beyond)."""
    eye = np.eye(len(knot_times))
    return np.stack([np.interp(times, knot_times, eye[k]) for k in range(len(knot_times))], -1)


def smooth_abs(x: np.ndarray, p: float) -> np.ndarray:
    """sqrt(x^2 + p^2) - p: quadratic within p of 0, linear beyond (small errors still count)."""
    return np.sqrt(x**2 + p**2) - p


class MPPIPlanner:
    """MPPI over linear-spline controls on the nominal humanoid; `act(obs)` plans one step."""

    def __init__(self, cfg: AgentConfig, env, q_ref: np.ndarray, u_ref: np.ndarray, seed: int):
        self.cfg = cfg = cfg.mppi  # the [agent.mppi] table
        self.model = planning_model(env, cfg.timestep, cfg.solver_iterations)
        self.substeps = round(env.control_dt / cfg.timestep)
        if abs(self.substeps * cfg.timestep - env.control_dt) > 1e-9:
            raise ValueError(
                f"agent.mppi.timestep={cfg.timestep}: accepted: a divisor of the agent step "
                f"({env.control_dt:g} s)"
            )
        self.bound = float(env.action_bound)
        self.q_ref, self.u_ref = np.asarray(q_ref, float), np.asarray(u_ref, float)
        self.rng = np.random.default_rng(seed)
        nq, H, K = self.model.nq, cfg.horizon, cfg.knots
        knot_times = np.linspace(0.0, H - 1, K)
        self.spline = interpolation(np.arange(H, dtype=float), knot_times)  # (H, K)
        self.shift = interpolation(knot_times + 1.0, knot_times)  # (K, K): one step on
        self.slices = {
            name: slice(int(self.model.sensor_adr[i]), int(self.model.sensor_adr[i]) + 3)
            for i, name in enumerate(SENSORS)
        }
        self.qpos_slice, self.qvel_slice = slice(1, 1 + nq), slice(1 + nq, 1 + nq + self.model.nv)
        self.weights = {name[2:]: getattr(cfg, name) for name in MPPI_WEIGHTS}
        n = max(cfg.threads, 1)
        self.datas = [mujoco.MjData(self.model) for _ in range(n)]
        self.pool = rollout.Rollout(nthread=n if n > 1 else 0)
        weakref.finalize(self, self.pool.close)
        steps, S = H * self.substeps, cfg.samples
        nstate = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self._state = np.empty((S, steps, nstate))
        self._sensors = np.empty((S, steps, self.model.nsensordata))
        self._initial = np.empty(nstate)
        self.knots = np.tile(self.u_ref, (K, 1))
        self._root: np.ndarray | None = None
        self._policy_data = mujoco.MjData(self.model)
        self._spline_fit = np.linalg.pinv(self.spline)  # (K, H): least-squares knots

    def reset(self) -> None:
        """Forget the plan: the next call starts from the holding controls."""
        self.knots = np.tile(self.u_ref, (self.cfg.knots, 1))
        self._root = None

    def act(self, obs: np.ndarray, warm: np.ndarray | None = None) -> np.ndarray:
        """(nq + nv,) state obs -> (nu,) the planned action, within the action bound. `warm`
        (K, nu) knots replace the plan's own warm start (see `policy_knots`)."""
        obs = np.asarray(obs, dtype=np.float64)
        model, data = self.model, self.datas[0]
        root = obs[:3]
        if self._root is not None and np.abs(root - self._root).max() > JUMP:
            self.reset()
        self._root = root.copy()
        if warm is not None:
            if np.shape(warm) != self.knots.shape:
                raise ValueError(f"warm: knots of shape {self.knots.shape}, got {np.shape(warm)}")
            self.knots = np.asarray(warm, dtype=float).copy()
        data.qpos[:], data.qvel[:] = obs[: model.nq], obs[model.nq :]
        data.time = 0.0
        mujoco.mj_getState(model, data, self._initial, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        cfg = self.cfg
        for _ in range(cfg.iterations):
            noise = self.rng.standard_normal((cfg.samples, *self.knots.shape))
            noise[0] = 0.0  # the current plan is always a candidate
            knots = np.clip(self.knots + cfg.noise * noise, -self.bound, self.bound)
            cost = self.cost(knots)
            ok = np.isfinite(cost)
            if not ok.any():  # every rollout diverged: keep the plan
                break
            cost, knots = cost[ok], knots[ok]
            spread = cfg.temperature * (np.median(cost) - cost.min()) + 1e-12
            w = np.exp(-(cost - cost.min()) / spread)
            self.knots = np.tensordot(w / w.sum(), knots, axes=1)
        action = self.knots[0].copy()
        self.knots = self.shift @ self.knots  # warm start of the next call
        return action

    def policy_knots(self, obs: np.ndarray, policy) -> np.ndarray | None:
        """(K, nu) knots of `policy`'s own plan from the state obs: `policy` (state obs -> action)
        acts in closed loop on the planning model over the horizon and the spline is fitted to
        its actions by least squares; None if that rollout diverges."""
        model, data = self.model, self._policy_data
        data.qpos[:], data.qvel[:] = obs[: model.nq], obs[model.nq :]
        data.time = 0.0
        actions = np.empty((self.cfg.horizon, model.nu))
        for h in range(len(actions)):
            actions[h] = policy(np.concatenate([data.qpos, data.qvel]))
            data.ctrl[:] = actions[h]
            for _ in range(self.substeps):
                mujoco.mj_step(model, data)
        if not (np.isfinite(actions).all() and np.isfinite(data.qpos).all()):
            return None
        return np.clip(self._spline_fit @ actions, -self.bound, self.bound)

    def controls(self, knots: np.ndarray) -> np.ndarray:
        """(S, K, nu) knots -> (S, H * substeps, nu) per physics step, held over agent steps."""
        per_step = np.einsum("hk,sku->shu", self.spline, knots)
        return np.repeat(per_step, self.substeps, axis=1)

    def cost(self, knots: np.ndarray) -> np.ndarray:
        """(S, K, nu) knots -> (S,) mean running cost of their rollouts from the set state."""
        ctrl = self.controls(knots)
        absl = logging.getLogger("absl")
        absl.addFilter(_UNSTABLE)  # a sample that diverges is dropped below, not a warning
        try:
            self.pool.rollout(
                self.model, self.datas, self._initial, ctrl,
                state=self._state, sensordata=self._sensors,
            )  # fmt: skip
        finally:
            absl.removeFilter(_UNSTABLE)
        cost = self.running_cost(self._sensors, self._state, ctrl).mean(axis=1)
        # MuJoCo resets a diverged rollout's data, so its clock falls behind: never pick it
        dt = self.model.opt.timestep
        cost[np.abs(self._state[:, -1, 0] - ctrl.shape[1] * dt) > 0.5 * dt] = np.inf
        return cost

    def running_cost(self, sensors: np.ndarray, state: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """(S, T) cost of every rolled-out step (see the `w_*` fields of `MPPIConfig`)."""
        cfg, w = self.cfg, self.weights

        def sensor(name: str) -> np.ndarray:
            return sensors[..., self.slices[name]]

        com, vel = sensor("com"), sensor("com_vel")
        right = 0.5 * (sensor(FOOT_GEOMS[0]) + sensor(FOOT_GEOMS[1]))
        left = 0.5 * (sensor(FOOT_GEOMS[2]) + sensor(FOOT_GEOMS[3]))
        feet = 0.5 * (left + right)
        g = -self.model.opt.gravity[2]
        capture = com[..., :2] + vel[..., :2] * np.sqrt(np.maximum(com[..., 2:], 0.0) / g)
        qpos, qvel = state[..., self.qpos_slice], state[..., self.qvel_slice]
        apart = np.abs(left[..., 1] - right[..., 1])
        forward = sensor("torso_x")[..., :2]
        terms = {
            "height": np.maximum(cfg.head_height - sensor("head")[..., 2], 0.0),
            "upright": np.maximum(UPRIGHT - sensor("torso_z")[..., 2], 0.0),
            "speed": smooth_abs(np.hypot(vel[..., 0] - cfg.speed, vel[..., 1]), 0.1),
            "heading": 1.0 - forward[..., 0] / (np.linalg.norm(forward, axis=-1) + 1e-9),
            "capture": smooth_abs(np.linalg.norm(capture - feet[..., :2], axis=-1), 0.02),
            "feet": np.maximum(FEET_APART - apart, 0.0),
            "control": (ctrl**2).sum(-1),
            "joint_velocity": (qvel[..., 6:] ** 2).sum(-1),
            "posture": ((qpos[..., 7:] - self.q_ref[7:]) ** 2).sum(-1),
        }
        return sum(w[name] * term for name, term in terms.items())


class MPPIAgent(FrozenAgent):
    """The `Agent` protocol for the humanoid with an MPPI pi0: `base_action` plans from the
    observed state (z is not used); `encode`, `next` and the rest are the world model's."""

    def __init__(self, planner: MPPIPlanner, world_model: LQRAgent):
        self.planner, self.world_model = planner, world_model
        self.latent_dim, self.action_dim = world_model.latent_dim, world_model.action_dim
        self.action_jacobian = world_model.action_jacobian

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """Observation -> latent z = e(s), from the world model."""
        return self.world_model.encode(obs)

    def base_action(self, obs: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """a0 = the planner's action for the state obs (one observation, no batch)."""
        a = self.planner.act(obs.detach().cpu().numpy())
        return torch.as_tensor(a, dtype=obs.dtype, device=obs.device)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Latent dynamics zhat_{t+1} = F(z_t, a_t), from the world model."""
        return self.world_model.next(z, a)

    def fast_dynamics(self):
        """F in NumPy for one sample, from the world model (see rwm_lab.core.fastmlp)."""
        return self.world_model.fast_dynamics()

    def frozen_modules(self) -> list[torch.nn.Module]:
        """The world model's modules (the planner has no weights)."""
        return self.world_model.frozen_modules()


def load_mppi_agent(scene, env) -> MPPIAgent:
    """The scene's MPPI planner (`[agent.mppi]`, seeded from `run.seed`) on `env`'s nominal
    humanoid, with the world model at `agent.world_model` (safetensors, no unpickling)."""
    wm = lqr_world_model_agent(scene, env, scene.world_model_path(), "world_model")
    ref = wm.controller
    return MPPIAgent(MPPIPlanner(scene.agent, env, ref.q_ref, ref.u_ref, scene.run.seed), wm)
