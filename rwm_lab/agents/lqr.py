"""An LQR standing controller for dm_control's humanoid, computed from the model itself.

Four steps, each from MuJoCo, none hand-tuned per joint:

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
from dataclasses import dataclass

import mujoco
import numpy as np
import scipy.linalg
import torch

from rwm_lab.agents.base import FrozenAgent, freeze, mirror
from rwm_lab.agents.checkpoint import CheckpointError, unreadable
from rwm_lab.agents.world_models import load_world_model
from rwm_lab.config.scene import SCENES_DIR
from rwm_lab.envs.standing import (
    POSE_JOINTS,
    _heading,
    _quat_conj,
    _quat_mul,
    _quat_to_rotvec,
    _rotate_z,
    _yaw_quat,
    holding_controls,
    standing_pose,
    state_features,
)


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
    _last: list = dataclasses.field(default_factory=list, init=False, repr=False, compare=False)
    """[(obs, its state error)] of the last single observation: the session encodes each
    observation (the world model's features) and then acts on it, the same error twice."""

    @property
    def nq(self) -> int:
        return int(self.q_ref.shape[0])

    def state_error(self, obs: np.ndarray) -> np.ndarray:
        """(..., nq + nv) obs = [qpos, qvel] -> (..., 2 nv) error from the reference, which is first
        moved to the body's horizontal position and turned to its heading."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim == 1:
            if self._last and np.array_equal(self._last[0][0], obs):
                return self._last[0][1].copy()
            error = self._state_error(obs)
            self._last[:] = [(obs.copy(), error.copy())]
            return error
        return self._state_error(obs)

    def _state_error(self, obs: np.ndarray) -> np.ndarray:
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
    for a in (
        model.qpos0,
        model.body_mass,
        model.body_inertia,
        model.body_pos,
        model.geom_size,
        model.geom_pos,
        model.actuator_gear,
        model.actuator_ctrlrange,
        model.jnt_range,
        model.dof_damping,
        model.opt.timestep,
        model.opt.gravity,
    ):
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


# ---- the agent RWM adapts around: LQR base policy + a fitted world model ---------------------


class LQRAgent(FrozenAgent):
    """The `Agent` protocol for humanoid-stand: a0 = LQR(state); e and F from a fitted model.

    `model` is a `StateWorldModel` (z = normalised features, residual MLP dynamics) or a
    `LatentWorldModel` (TD-MPC2-style SimNorm encoder and latent dynamics); both take the
    `state_features` of the observation, computed about `feature_ref` (the pose it was fitted
    about)."""

    def __init__(
        self,
        controller: LQRStandController,
        model: torch.nn.Module,
        feature_ref: LQRStandController | None = None,
    ):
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
        """F in NumPy for one sample (see rwm_lab.core.fastmlp)."""
        return mirror(self.model)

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
    target = scene.name if scene.path.parent == SCENES_DIR else str(scene.path)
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
        raise unreadable(
            scene,
            "world model",
            path,
            exc,
            f"re-create it with `rwm-lab train world-model {target}`",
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
