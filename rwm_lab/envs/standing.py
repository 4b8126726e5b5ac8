"""The humanoid's standing start: a pose with flat feet and the CoM over them, and seeded noise.

`standing_pose` fits the pose from the MuJoCo model alone (feet flat, CoM over the support, no
residual root force); `set_standing_state` puts a body there with seeded noise. dm_control's own
initial state is a random, usually fallen, pose from which no base policy here can stand, so the
humanoid scenes start here (`env.initial_state = "standing"`). Also the heading-invariant state
features the humanoid's world models read, and batched quaternion helpers.
"""

from __future__ import annotations

import weakref

import mujoco
import numpy as np
from scipy.optimize import least_squares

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


def state_features(controller, obs: np.ndarray) -> np.ndarray:
    """(..., nq + nv) [qpos, qvel] -> (..., 2 nv - 2) the world model's input: the tangent error
    from the heading-aligned reference without the root's horizontal position (always 0 there).

    The dynamics are invariant to horizontal position and heading; so are these features, so the
    world model never has to learn that invariance from data."""
    return controller.state_error(obs)[..., 2:]
