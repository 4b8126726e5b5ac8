"""An LQR standing controller for dm_control's humanoid, computed from the model itself.

Four steps, each from MuJoCo, none hand-tuned per joint (issue 5, humanoid-stand):

1. `standing_pose`: from the model's default pose, a short least-squares fit of root height,
   roll/pitch and the abdomen and leg joints so that both feet are flat, the centre of mass is
   over the support's centre and inverse dynamics leaves no residual force or torque on the free
   root (the default pose leaves 20-170 N m of pitch torque, depending on its height, and LQR
   about it falls within 10-14 agent steps).
2. `holding_controls`: `mj_inverse` at rest, least squares over the actuators' moment arms.
3. `linearise`: `mjd_transitionFD` over one physics substep, composed over the agent step
   (action repeat x control step = 10 substeps of 5 ms with the action held). Linearising the
   25 ms control step and acting every 50 ms instead makes the humanoid fall (measured).
4. The discrete Riccati equation on that agent-step model, after quotienting out the three
   directions the dynamics do not see (horizontal position and heading): `A S = S` for them, so
   no feedback can make those eigenvalues smaller than 1, and the policy stands wherever it is
   and whichever way it faces (`LQRStandController.state_error` aligns the reference).

Everything is deterministic and takes well under a second, so nothing is cached.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import weakref
from dataclasses import dataclass

import mujoco
import numpy as np
import scipy.linalg
import torch
from dm_control.rl.control import PhysicsError
from scipy.optimize import least_squares

from rwm_lab.envs import SimulationDiverged

FALL_HEAD_HEIGHT = 0.8
"""A fall: the head below this height (m). Standing it is at ~1.47; the stand reward wants 1.4."""

FOOT_GEOMS = ("right_right_foot", "left_right_foot", "left_left_foot", "right_left_foot")
"""The humanoid's four foot capsules (two per foot)."""

POSE_JOINTS = ("abdomen_z", "abdomen_y", "abdomen_x") + tuple(
    f"{side}_{j}"
    for side in ("right", "left")
    for j in ("hip_x", "hip_z", "hip_y", "knee", "ankle_y", "ankle_x")
)
"""The joints the pose fit moves (the arms keep the default pose)."""


@dataclass(frozen=True)
class LQRWeights:
    """Quadratic costs of the Riccati problem, in the spirit of MuJoCo's humanoid LQR tutorial."""

    balance: float = 1000.0
    """Weight on the horizontal offset of the centre of mass from the feet's centre (per m^2)."""
    balance_joint: float = 3.0
    """Weight on abdomen and leg joint errors (per rad^2)."""
    other_joint: float = 0.3
    """Weight on the arm joints (per rad^2)."""
    root: float = 1.0
    """Weight on the root's height and tilt errors (per m^2 / rad^2)."""
    velocity: float = 0.0
    """Weight on every velocity (per (m/s)^2 / (rad/s)^2)."""
    control: float = 1.0
    """Weight on each actuator's control (R = control * I)."""


@dataclass(frozen=True)
class LQRStandController:
    """u = clip(u_ref - K dx, -bound, bound), dx the tangent-space error [dq, qvel] (2 nv)."""

    q_ref: np.ndarray
    """(nq,) the standing pose."""
    u_ref: np.ndarray
    """(nu,) the controls that hold it (inverse dynamics)."""
    K: np.ndarray
    """(nu, 2 nv) the feedback gain, blind to the `symmetry` directions."""
    A: np.ndarray
    """(2 nv, 2 nv) the agent-step linearisation in tangent coordinates, dx' = A dx + B du."""
    B: np.ndarray
    """(2 nv, nu)."""
    symmetry: np.ndarray
    """(2 nv, 3) orthonormal basis of the invariant directions (x, y, heading)."""
    action_bound: float = 2.0

    @property
    def nq(self) -> int:
        return int(self.q_ref.shape[0])

    def state_error(self, obs: np.ndarray) -> np.ndarray:
        """(..., nq + nv) obs = [qpos, qvel] -> (..., 2 nv) error from the reference, which is first
        moved to the body's horizontal position and turned to its heading."""
        obs = np.asarray(obs, dtype=np.float64)
        q, v = obs[..., : self.nq], obs[..., self.nq :]
        turn = _heading(q[..., 3:7]) - _heading(self.q_ref[3:7])
        quat_ref = _quat_mul(_yaw_quat(turn), np.broadcast_to(self.q_ref[3:7], q[..., 3:7].shape))
        root_pos = np.zeros_like(q[..., :3])
        root_pos[..., 2] = q[..., 2] - self.q_ref[2]
        root_rot = _quat_to_rotvec(_quat_mul(_quat_conj(quat_ref), q[..., 3:7]))
        joints = q[..., 7:] - self.q_ref[7:]
        lin_vel = _rotate_z(v[..., :3], -turn)  # world frame -> the reference's heading frame
        return np.concatenate([root_pos, root_rot, joints, lin_vel, v[..., 3:]], axis=-1)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """(..., nq + nv) -> (..., nu) the clipped action."""
        u = self.u_ref - self.state_error(obs) @ self.K.T
        return np.clip(u, -self.action_bound, self.action_bound)

    def base_action(self, obs: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """The Agent protocol's a0 = pi0(obs); z is ignored (the controller acts on the state)."""
        a = self.act(obs.detach().cpu().numpy())
        return torch.as_tensor(a, dtype=obs.dtype, device=obs.device)

    def closed_loop(self) -> np.ndarray:
        """The closed-loop agent-step map on the quotient by the invariant directions."""
        T = scipy.linalg.null_space(self.symmetry.T)
        return T.T @ (self.A - self.B @ self.K) @ T

    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of `closed_loop()`; < 1 means locally stable."""
        return float(np.abs(np.linalg.eigvals(self.closed_loop())).max())


def compute_standing_lqr(
    env, weights: LQRWeights = LQRWeights(), n_substeps: int | None = None
) -> LQRStandController:
    """Pose, holding controls, agent-step linearisation and Riccati gain for `env`'s humanoid
    (a `DMCEnv('humanoid', ...)` with `obs_mode='state'`). Reads `env.model`, never `env.data`.

    `n_substeps`: physics steps the linearisation spans; default one agent step (the policy's
    period). Anything else mis-models the sample time (for comparisons only)."""
    model = env.model
    if n_substeps is None:
        n_substeps = round(env.control_dt / model.opt.timestep)
    key = (_model_digest(model), weights, n_substeps, float(env.action_bound))
    if key not in _LQR_CACHE:  # ~0.5 s, and every Session of a scene asks for the same one
        _LQR_CACHE[key] = _compute_standing_lqr(env, model, weights, n_substeps)
    return _LQR_CACHE[key]


_LQR_CACHE: dict = {}


def _model_digest(model: mujoco.MjModel) -> str:
    """A fingerprint of what the pose, the linearisation and the costs read from the model."""
    h = hashlib.sha1()
    for a in (model.qpos0, model.body_mass, model.body_inertia, model.body_pos, model.geom_size,
              model.geom_pos, model.actuator_gear, model.actuator_ctrlrange, model.jnt_range,
              model.dof_damping, model.opt.timestep, model.opt.gravity):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _compute_standing_lqr(env, model, weights: LQRWeights, n_substeps: int):
    q_ref = standing_pose(model)
    u_ref = holding_controls(model, q_ref)
    A, B = linearise(model, q_ref, u_ref, n_substeps)
    S = symmetry_basis(model, q_ref)
    Q, R = cost_matrices(model, q_ref, weights)
    T = scipy.linalg.null_space(S.T)  # (2 nv, 2 nv - 3), orthonormal
    Ar, Br, Qr = T.T @ A @ T, T.T @ B, T.T @ Q @ T
    P = scipy.linalg.solve_discrete_are(Ar, Br, Qr, R)
    Kr = np.linalg.solve(R + Br.T @ P @ Br, Br.T @ P @ Ar)
    return LQRStandController(
        q_ref=q_ref, u_ref=u_ref, K=Kr @ T.T, A=A, B=B, symmetry=S,
        action_bound=float(env.action_bound),
    )  # fmt: skip


def standing_pose(model: mujoco.MjModel) -> np.ndarray:
    """(nq,) a pose with flat feet, the CoM over their centre and no residual root force.

    Parameters: foot penetration depth (which sets the root height), root roll and pitch, and
    `POSE_JOINTS`; a small pull towards the default pose picks one of the many solutions.
    """
    data = mujoco.MjData(model)
    feet = np.array([model.geom(n).id for n in FOOT_GEOMS])
    radius = model.geom_size[feet, 0]
    joints = np.array([model.joint(n).qposadr[0] for n in POSE_JOINTS])
    weight = float(model.body_subtreemass[1] * np.linalg.norm(model.opt.gravity))

    def pose(x: np.ndarray) -> np.ndarray:
        q = model.qpos0.copy()
        quat = np.zeros(4)
        mujoco.mju_euler2Quat(quat, np.array([x[1], x[2], 0.0]), "xyz")
        q[3:7], q[joints] = quat, x[3:]
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        # Root height such that the capsules' mean bottom sits x[0] below the floor.
        q[2] += np.mean(radius - data.geom_xpos[feet, 2]) - x[0]
        return q

    def residual(x: np.ndarray) -> np.ndarray:
        data.qpos[:] = pose(x)
        data.qvel[:] = 0.0
        data.qacc[:] = 0.0
        mujoco.mj_inverse(model, data)
        root = data.qfrc_inverse[:6]
        tilt = data.geom_xmat[feet, 8]  # the capsules' axes' vertical components
        heights = data.geom_xpos[feet, 2]
        com_offset = data.subtree_com[1, :2] - data.geom_xpos[feet, :2].mean(axis=0)
        return np.concatenate([
            root[:3] / weight, root[3:] / (0.1 * weight),  # N and N m at a 10 cm lever
            10.0 * tilt, (heights - heights.mean()) / 1e-3, com_offset / 1e-2,  # rad, mm, cm
            0.1 * x[1:],
        ])  # fmt: skip

    x0 = np.zeros(3 + len(joints))
    x0[0] = 1e-3
    lower, upper = np.full_like(x0, -np.inf), np.full_like(x0, np.inf)
    lower[0], upper[0] = 1e-4, 5e-3  # penetration (m): keep the feet in contact
    lower[3:], upper[3:] = model.jnt_range[_joint_ids(model)].T
    sol = least_squares(residual, x0, bounds=(lower, upper), xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return pose(sol.x)


def holding_controls(model: mujoco.MjModel, q: np.ndarray) -> np.ndarray:
    """(nu,) controls whose actuator forces equal inverse dynamics at rest in pose q."""
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    moment = np.zeros((model.nu, model.nv))
    mujoco.mju_sparse2dense(
        moment, data.actuator_moment, data.moment_rownnz, data.moment_rowadr, data.moment_colind
    )
    data.qvel[:] = 0.0
    data.qacc[:] = 0.0
    mujoco.mj_inverse(model, data)
    return np.linalg.lstsq(moment.T, data.qfrc_inverse, rcond=None)[0]


def linearise(
    model: mujoco.MjModel, q: np.ndarray, u: np.ndarray, n_substeps: int
) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the map over `n_substeps` physics steps with u held, about the rest state (q, u),
    in tangent coordinates: the substep's `mjd_transitionFD` Jacobians composed (the state is a
    fixed point, so every substep has the same Jacobians)."""
    data = mujoco.MjData(model)
    data.qpos[:] = q
    data.ctrl[:] = u
    mujoco.mj_forward(model, data)
    n = 2 * model.nv + model.na
    A1, B1 = np.zeros((n, n)), np.zeros((n, model.nu))
    mujoco.mjd_transitionFD(model, data, 1e-6, True, A1, B1, None, None)
    A, B = np.eye(n), np.zeros_like(B1)
    for _ in range(n_substeps):
        A, B = A1 @ A, A1 @ B + B1
    return A, B


def symmetry_basis(model: mujoco.MjModel, q: np.ndarray) -> np.ndarray:
    """(2 nv, 3) orthonormal tangent directions of moving the body in x, y and turning it about the
    vertical: an infinite flat floor and vertical gravity make the dynamics invariant to them."""
    S = np.zeros((2 * model.nv, 3))
    S[0, 0] = S[1, 1] = 1.0
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q[3:7])
    S[3:6, 2] = R.reshape(3, 3).T @ np.array([0.0, 0.0, 1.0])  # world vertical, in the body frame
    return S


def cost_matrices(
    model: mujoco.MjModel, q: np.ndarray, weights: LQRWeights
) -> tuple[np.ndarray, np.ndarray]:
    """(Q, R): CoM-over-feet balance through the Jacobian difference, plus joint, root and
    velocity costs."""
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    nv = model.nv
    jac_com = np.zeros((3, nv))
    mujoco.mj_jacSubtreeCom(model, data, jac_com, 1)
    jac_feet = np.zeros((3, nv))
    for body in ("right_foot", "left_foot"):
        jac = np.zeros((3, nv))
        mujoco.mj_jacBodyCom(model, data, jac, None, model.body(body).id)
        jac_feet += jac / 2
    balance = (jac_com - jac_feet)[:2]
    joint_cost = np.full(nv, weights.other_joint)
    joint_cost[[model.joint(n).dofadr[0] for n in POSE_JOINTS]] = weights.balance_joint
    joint_cost[:6] = weights.root
    Q = np.zeros((2 * nv, 2 * nv))
    Q[:nv, :nv] = weights.balance * balance.T @ balance + np.diag(joint_cost)
    Q[nv:, nv:] = weights.velocity * np.eye(nv)
    return Q, weights.control * np.eye(model.nu)


def reset_to_standing(
    env,
    seed: int,
    q_ref: np.ndarray | None = None,
    pose_noise: float = 0.01,
    velocity_noise: float = 0.05,
) -> np.ndarray:
    """Start an episode of `env` (a state-obs DMC humanoid) standing: `env.reset(seed)` for the
    task's bookkeeping, then `set_standing_state`. Returns the observation [qpos, qvel].

    dm_control's own initial state is a random, usually fallen, pose from which LQR cannot stand.
    """
    env.reset(seed)  # the task's own bookkeeping (step count), then overwrite its state
    return set_standing_state(env, seed, q_ref, pose_noise, velocity_noise)


def set_standing_state(
    env,
    seed: int,
    q_ref: np.ndarray | None = None,
    pose_noise: float = 0.01,
    velocity_noise: float = 0.05,
) -> np.ndarray:
    """Overwrite `env`'s state (inside `physics.reset_context()`) with the reference pose (default:
    `standing_pose`) plus seeded Gaussian noise on the root's tilt and every joint (rad) and on
    every velocity, lowered or raised so the lowest foot point is where the reference's is.
    Returns the observation [qpos, qvel]."""
    model, physics = env.model, env.physics
    if q_ref is None:
        q_ref = _cached_pose(env)
    rng = np.random.default_rng(seed)
    dq = rng.normal(0.0, pose_noise, model.nv)
    dq[:3] = 0.0
    dq[5] = 0.0  # heading: irrelevant to the controller
    q = q_ref.copy()
    mujoco.mj_integratePos(model, q, dq, 1.0)
    q[2] += _lowest_foot_point(model, q_ref) - _lowest_foot_point(model, q)
    with physics.reset_context():
        physics.data.qpos[:] = q
        physics.data.qvel[:] = rng.normal(0.0, velocity_noise, model.nv)
    return np.concatenate([physics.data.qpos, physics.data.qvel]).astype(np.float32)


def standing_initial_state(env, seed: int) -> None:
    """`DMCEnv`'s initial-state hook (scene `env.initial_state = "standing"`): the standing pose
    with seeded noise, set after the task's own reset (never calls `env.reset`)."""
    set_standing_state(env, seed)


_POSES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _cached_pose(env) -> np.ndarray:
    """`standing_pose(env.model)`, computed once per environment (~50 ms)."""
    if env not in _POSES:
        _POSES[env] = standing_pose(env.model)
    return _POSES[env]


def _lowest_foot_point(model: mujoco.MjModel, q: np.ndarray) -> float:
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    feet = np.array([model.geom(n).id for n in FOOT_GEOMS])
    radius, half_length = model.geom_size[feet, 0], model.geom_size[feet, 1]
    z = data.geom_xpos[feet, 2] - radius - np.abs(data.geom_xmat[feet, 8]) * half_length
    return float(z.min())


def _joint_ids(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.joint(n).id for n in POSE_JOINTS])


# Batched quaternion helpers, (..., 4) as MuJoCo's (w, x, y, z).
def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)  # fmt: skip


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Axis * angle with the angle in [-pi, pi] (as `mju_quat2Vel` with dt = 1)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)  # shortest rotation
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)
    return q[..., 1:] * scale


def _heading(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> (...) yaw of the body's x axis projected on the floor."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def _yaw_quat(angle: np.ndarray) -> np.ndarray:
    angle = np.asarray(angle)
    zero = np.zeros_like(angle)
    return np.stack([np.cos(angle / 2), zero, zero, np.sin(angle / 2)], axis=-1)


def _rotate_z(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], -1)


def stand_episode(
    env,
    controller: LQRStandController,
    seed: int,
    gain: np.ndarray | None = None,
    swap: tuple[int, int] | None = None,
    agent_steps: int | None = None,
) -> dict[str, float]:
    """One episode from `reset_to_standing`, the action perturbed as the session would before
    `env.step`: `a_eff = a * gain` (gain = 1 + p) and/or actuators `swap[0]`, `swap[1]` exchanged.

    Returns reward per agent step (the sum over the action repeat), the agent step of the first
    fall (head below `FALL_HEAD_HEIGHT`; -1 if none), whether the physics diverged (counted as a
    fall there; the episode ends) and the largest |a| the controller asked for.
    """
    obs = reset_to_standing(env, seed, controller.q_ref)
    steps = env.episode_steps if agent_steps is None else agent_steps
    total, fell_at, peak, diverged = 0.0, -1, 0.0, False
    for t in range(steps):
        a = controller.act(obs)
        peak = max(peak, float(np.abs(a).max()))
        if gain is not None:
            a = a * gain
        if swap is not None:
            a[[swap[0], swap[1]]] = a[[swap[1], swap[0]]]
        try:
            obs, reward, done, _ = env.step(a)
        except (PhysicsError, SimulationDiverged):
            diverged, fell_at = True, t if fell_at < 0 else fell_at
            break
        total += reward
        if fell_at < 0 and env.physics.head_height() < FALL_HEAD_HEIGHT:
            fell_at = t
        if done:
            break
    return {
        "reward_per_step": total / (t + 1), "fell_at": fell_at, "diverged": float(diverged),
        "peak_action": peak,
    }  # fmt: skip


# ---- the agent RWM adapts around: LQR base policy + a fitted world model ---------------------


def state_features(controller: LQRStandController, obs: np.ndarray) -> np.ndarray:
    """(..., nq + nv) [qpos, qvel] -> (..., 2 nv - 2) the world model's input: the tangent error
    from the heading-aligned reference without the root's horizontal position (always 0 there).

    The dynamics are invariant to horizontal position and heading; so are these features, so the
    world model never has to learn that invariance from data."""
    return controller.state_error(obs)[..., 2:]


class LQRAgent:
    """The `Agent` protocol for humanoid-stand: a0 = LQR(state); e and F from a fitted model.

    `model` is a `StateWorldModel` (z = normalised features, residual MLP dynamics) or a
    `LatentWorldModel` (TD-MPC2-style SimNorm encoder and latent dynamics); both take the
    `state_features` of the observation, computed about `feature_ref` (the pose it was fitted
    about)."""

    def __init__(self, controller: LQRStandController, model: torch.nn.Module,
                 feature_ref: LQRStandController | None = None):
        from rwm_lab.agents.base import freeze

        self.controller = controller
        self.feature_ref = feature_ref or controller
        self.model = model
        self.latent_dim, self.action_dim = int(model.latent_dim), int(model.action_dim)
        self.latent = str(model.kind)
        freeze(self.model)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """(..., nq + nv) -> (..., 2 nv - 2) invariant state features."""
        f = state_features(self.feature_ref, obs.detach().cpu().numpy())
        return torch.as_tensor(f, dtype=torch.float32, device=obs.device)

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """Observation -> latent z = e(s)."""
        return self.model.encode(self.features(obs))

    def base_action(self, obs: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """a0 = LQR(obs); z is ignored."""
        return self.controller.base_action(obs)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Latent dynamics zhat_{t+1} = F(z_t, a_t)."""
        return self.model.next(z, a)

    def fast_dynamics(self):
        """F in NumPy for one sample (see rwm_lab.fastmlp)."""
        return self.model.fast_dynamics()

    def frozen_modules(self) -> list[torch.nn.Module]:
        """The world model (encoder, dynamics and, if learned, the reward head)."""
        return [self.model]


def load_lqr_agent(scene, env) -> LQRAgent:
    """The scene's LQR base policy (computed from `env`'s model) and its world model, read from
    `scene.agent.checkpoint` (safetensors; no unpickling)."""
    return lqr_world_model_agent(scene, env, scene.checkpoint_path(), "checkpoint")


def lqr_world_model_agent(scene, env, path, key: str) -> LQRAgent:
    """`LQRAgent` with the world model at `path` (the scene's `agent.<key>`), its features
    about the pose the model was fitted about; clear errors if it is missing or does not fit."""
    from rwm_lab.agents.fit_world_model import load_world_model
    from rwm_lab.loop import CheckpointError

    target = scene.name if scene.path.parent == _scenes_dir() else str(scene.path)
    if not getattr(scene.agent, key) or not path.is_file():
        where = repr(str(path)) if getattr(scene.agent, key) else f"(agent.{key} is empty)"
        raise CheckpointError(
            f"scene {scene.name!r}: world model {where} does not exist; create it with "
            f"`rwm-lab train world-model {target}` (a few minutes on a CPU) or point "
            f"agent.{key} at an existing file"
        )
    controller = compute_standing_lqr(env)
    try:
        model, meta = load_world_model(path)
    except Exception as exc:  # any failure to parse the file is the checkpoint's fault
        raise CheckpointError(
            f"scene {scene.name!r}: world model {str(path)!r} cannot be read "
            f"({type(exc).__name__}: {exc}); re-create it with "
            f"`rwm-lab train world-model {target}`"
        ) from exc
    if model.feature_dim != 2 * env.model.nv - 2 or model.action_dim != env.action_dim:
        raise CheckpointError(
            f"scene {scene.name!r}: world model {str(path)!r} has features/actions "
            f"{model.feature_dim}/{model.action_dim}, the environment needs "
            f"{2 * env.model.nv - 2}/{env.action_dim}; re-create it"
        )
    q_ref = np.asarray(json.loads(meta["q_ref"]))
    feature_ref = controller
    if np.abs(q_ref - controller.q_ref).max() > 1e-6:  # e.g. another MuJoCo version
        feature_ref = dataclasses.replace(controller, q_ref=q_ref)
    return LQRAgent(controller, model, feature_ref)


def _scenes_dir():
    from rwm_lab.scene import SCENES_DIR

    return SCENES_DIR
