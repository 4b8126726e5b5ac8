"""A push with the mouse: a damped spring from a grabbed point on a body to a target point.

The force is `m * (STIFFNESS * (target - p) - DAMPING * v)`, where `p` is the grabbed point
(it moves with the grabbed part's centre of mass, at the offset it was grabbed at), `v` that
centre's velocity and `m` the mass the grabbed part carries (its subtree: the whole walker or
humanoid for the torso, the foot alone for a foot, the puck), so the same drag accelerates a
light and a heavy part alike; its size is capped at `m * MAX_ACCEL`. It acts at the part's
centre of mass (MuJoCo's `xfrc_applied`, no torque), held for one agent step and computed
again before the next, for as long as the push lasts: a force at the grabbed point itself
would spin a part whose rotational inertia is far below its carried mass, and a spring held
over a 50 ms agent step on that inertia runs away.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

STIFFNESS = 60.0
"""1/s^2: the spring's pull per kilogram per metre between the grabbed point and the target."""
DAMPING = 4.0
"""1/s: the spring's damping per kilogram on the grabbed point's velocity."""
MAX_ACCEL = 20.0
"""m/s^2: the force is capped at the body's mass times this (about 2 g)."""


def tree_mass(model: mujoco.MjModel, body: int) -> float:
    """kg: the mass `body` carries (its own and its descendants', MuJoCo's subtree mass)."""
    return float(model.body_subtreemass[body])


def to_local(data: mujoco.MjData, body: int, point: np.ndarray) -> np.ndarray:
    """A world point -> its offset (world axes) from `body`'s centre of mass now."""
    return np.asarray(point, np.float64) - data.xipos[body]


def to_world(data: mujoco.MjData, body: int, local: np.ndarray) -> np.ndarray:
    """The grabbed point now: `body`'s centre of mass plus the offset it was grabbed at."""
    return np.asarray(data.xipos[body], np.float64) + local


def point_velocity(model: mujoco.MjModel, data: mujoco.MjData, body: int, point) -> np.ndarray:
    """World velocity of `body`'s centre of mass (`point` moves with it)."""
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)
    return vel[3:]


def spring_force(mass: float, point, target, velocity) -> np.ndarray:
    """N: the push's force on the grabbed point (module docstring), capped."""
    f = mass * (STIFFNESS * (np.asarray(target) - point) - DAMPING * np.asarray(velocity))
    size, cap = float(np.linalg.norm(f)), mass * MAX_ACCEL
    return f * (cap / size) if size > cap else f


def apply_body_force(model, data, body: int, force, point) -> None:
    """Hold `force` (N, world) at world `point` on `body` (`xfrc_applied`: the force and its
    torque about the body's centre of mass); ValueError for a force or point not finite."""
    force, point = np.asarray(force, np.float64), np.asarray(point, np.float64)
    if force.shape != (3,) or not np.all(np.isfinite(force)):
        raise ValueError(f"force={force.tolist()!r}; accepted: 3 finite numbers (newtons)")
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        raise ValueError(f"point={point.tolist()!r}; accepted: 3 finite numbers (metres)")
    if not 0 < body < model.nbody:
        raise ValueError(f"body={body}; accepted: a moving body, 1 to {model.nbody - 1}")
    torque = np.cross(point - data.xipos[body], force)
    data.xfrc_applied[body] = np.concatenate([force, torque])


@dataclass(frozen=True)
class PushSummary:
    """One finished push, as the recording keeps it."""

    body: str
    start_step: int
    start_time: float
    """Simulated seconds at the push's first step."""
    steps: int
    duration_s: float
    peak_force: float
    """N: the largest force of the push."""
    mean_force: tuple[float, float, float]
    """N: the mean force vector (world x, y, z)."""

    def text(self) -> str:
        fx, fy, fz = self.mean_force
        return (
            f"{self.body}: {self.duration_s:.2f} s, peak {self.peak_force:.1f} N, mean force "
            f"({fx:.1f}, {fy:.1f}, {fz:.1f}) N"
        )


@dataclass
class Push:
    """A push in progress: the grabbed body, the grabbed point's offset from its centre of
    mass, the target."""

    body: int
    body_name: str
    local: np.ndarray
    target: np.ndarray
    start_step: int
    start_time: float
    forces: list = field(default_factory=list)

    def force(self, model, data) -> tuple[np.ndarray, np.ndarray]:
        """(force, world point: the part's centre of mass) to hold over the next agent step."""
        p = to_world(data, self.body, self.local)
        v = point_velocity(model, data, self.body, p)
        f = spring_force(tree_mass(model, self.body), p, self.target, v)
        if not np.all(np.isfinite(f)):
            raise ValueError("push: the spring's force is not finite; the push is released")
        self.forces.append(f)
        return f, np.array(data.xipos[self.body])

    def summary(self, control_dt: float) -> PushSummary:
        forces = np.asarray(self.forces, np.float64).reshape(-1, 3)
        peak = float(np.linalg.norm(forces, axis=1).max()) if len(forces) else 0.0
        mean = forces.mean(axis=0) if len(forces) else np.zeros(3)
        return PushSummary(
            self.body_name,
            self.start_step,
            self.start_time,
            len(forces),
            len(forces) * control_dt,
            peak,
            tuple(float(x) for x in mean),
        )


def finite_point(value, name: str) -> np.ndarray:
    """3 finite numbers, or ValueError naming `name`."""
    try:
        p = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        p = np.zeros(0)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name}={value!r}; accepted: 3 finite numbers (metres)")
    return p


__all__ = [
    "DAMPING",
    "MAX_ACCEL",
    "STIFFNESS",
    "Push",
    "PushSummary",
    "apply_body_force",
    "finite_point",
    "spring_force",
    "to_local",
    "to_world",
    "tree_mass",
]
