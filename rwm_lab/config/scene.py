"""Scene files -> typed, frozen configuration. The one place that validates user input.

A scene is a TOML file in `scenes/` (or any path) with the sections `[env]`, `[agent]`,
`[controller]`, `[perturbation]` and `[run]`; each loads into the frozen dataclass of the same
name below. `--set section.key=value` overrides from the CLI go through the same checks, so a
bad value gets the same message wherever it comes from: the file, the key, the value, and what
is accepted.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args, get_origin

SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"
PROJECT_DIR = SCENES_DIR.parent


class SceneError(ValueError):
    """A scene could not be found or did not validate."""


SEED_MAX = 2**32 - 1
"""Seeds are 0..2^32-1 (NumPy's and torch's seeding accept that range everywhere)."""
NAME_RULE = "1 to 64 characters from A-Z a-z 0-9 . _ -, starting with a letter or digit"
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
MAX_SCENE_BYTES = 1 << 20
"""A scene file is a small text file; anything larger is refused unread."""
MAX_HIDDEN, MAX_LAYERS = 4096, 8
"""Bounds of the controller network (2 x 4096 is ~17M parameters, already slow per step)."""
MAX_STEPS = 10**9


def check_seed(seed) -> int:
    """`seed` if it is an integer in 0..2^32-1, else a SceneError saying so."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise SceneError(f"seed={seed!r}: accepted: an integer in [0, {SEED_MAX}] (0..2^32-1)")
    return seed


def check_scene_name(name: str, where: str = "name") -> str:
    """`name` if it keeps to the safe character set (it names recording files), else SceneError."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or name in (".", ".."):
        raise SceneError(f"{where} = {name!r}; accepted: {NAME_RULE}")
    return name


def safe_name(text: str) -> str:
    """`text` reduced to the safe character set (for default names taken from file names)."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "-", str(text)).strip(".-_")[:64]
    return cleaned or "scene"


@dataclass(frozen=True)
class EnvConfig:
    kind: Literal["pointmass", "dmc"] = "pointmass"
    """Which environment: the lab's point-mass reaching task or a dm_control suite task."""
    domain: str = "walker"
    """dm_control domain (kind = "dmc")."""
    task: str = "walk"
    """dm_control task (kind = "dmc")."""
    action_repeat: int = 2
    """Control steps per agent step (dm_control tasks; the paper uses 2)."""
    action_bound: float = 2.0
    """Hard bound on each executed action component (the paper's [-2, 2])."""
    obs_mode: Literal["features", "state"] = "features"
    """dm_control observation: the suite's features, or the raw state (qpos, qvel)."""
    trial_steps: int = 160
    """Point mass: agent steps per trial (half out to the target, half back to the centre)."""
    target_radius: float = 0.1
    """Point mass: distance of the 8 targets from the centre, metres."""
    episode_steps: int = 0
    """Agent steps per episode; 0 keeps the task's own (500 for dm_control, 8 trials here)."""
    fall_height: float = 0.0
    """dm_control humanoid: end the episode (a fall) when the head drops below this, metres;
    0 = never."""
    initial_state: Literal["task", "standing"] = "task"
    """dm_control humanoid: the task's random initial pose, or standing (the LQR's pose plus
    small seeded noise)."""

    def check(self) -> None:
        _in_range(self, "action_repeat", 1, 100)
        _in_range(self, "trial_steps", 10, 100_000)
        _positive(self, "action_bound", 100.0)
        _positive(self, "target_radius", 10.0)
        _in_range(self, "episode_steps", 0, MAX_STEPS)
        _in_range(self, "fall_height", 0.0, 10.0)
        if self.kind == "dmc":
            tasks = dmc_tasks()
            if tasks and self.domain not in {d for d, _ in tasks}:
                raise ValueError(
                    f"domain={self.domain!r}: accepted dm_control domains: "
                    + ", ".join(sorted({d for d, _ in tasks}))
                )
            if tasks and (self.domain, self.task) not in tasks:
                raise ValueError(
                    f"task={self.task!r} for domain {self.domain!r}: accepted: "
                    + ", ".join(t for d, t in tasks if d == self.domain)
                )
        if self.initial_state == "standing" and not (
            self.kind == "dmc" and self.domain == "humanoid"
        ):
            raise ValueError(
                "initial_state='standing' needs kind='dmc' and domain='humanoid'; "
                f"got kind={self.kind!r}, domain={self.domain!r}"
            )


@dataclass(frozen=True)
class AgentConfig:
    kind: Literal["pd", "tdmpc2", "lqr", "sac", "mppi", "bc"] = "pd"
    """Base policy and world model: PD reaching controller with a linear F fitted to its
    rollouts, a TD-MPC2 checkpoint, an LQR stand controller with a fitted world model, a SAC
    policy (`rwm-lab train humanoid-walk`) with a fitted world model, a sampling MPC planner
    (MPPI on the nominal humanoid, `mppi_*` below) with a fitted world model, or that planner
    distilled into a network (`rwm-lab train humanoid-walk --dagger`) with a fitted world model."""
    checkpoint: str = ""
    """Checkpoint path (relative to the project) for `tdmpc2`, the world model for `lqr`, or
    the SAC policy for `sac`, or the distilled policy for `bc`."""
    world_model: str = ""
    """`sac`, `mppi` and `bc` only: the world model fitted to the humanoid's rollouts (`rwm-lab train
    world-model`), relative to the project."""
    kp: float = 60.0
    """Point mass PD: stiffness, N/m."""
    kd: float = 14.0
    """Point mass PD: damping, N s/m."""
    max_action: float = 0.0
    """Point mass PD: largest norm of the base action (0: uncapped); under the action bound it
    leaves room for the correction a perturbation needs."""
    fit_steps: int = 6000
    """Point mass: agent steps of unperturbed rollouts (with exploration noise) used to fit F."""
    mppi_samples: int = 64
    """MPPI: sampled control sequences per iteration (the current plan is one of them)."""
    mppi_horizon: int = 10
    """MPPI: planning horizon, agent steps."""
    mppi_knots: int = 5
    """MPPI: spline knots over the horizon; the controls between them are linear, held over
    each agent step (as the environment holds them)."""
    mppi_iterations: int = 4
    """MPPI: sampling iterations per agent step."""
    mppi_noise: float = 0.3
    """MPPI: standard deviation of the knots' Gaussian perturbations (action units)."""
    mppi_temperature: float = 0.3
    """MPPI: softmin temperature, relative to the samples' median cost less their lowest (robust
    to the few samples that fall)."""
    mppi_threads: int = 1
    """MPPI: threads of the batched rollouts (`mujoco.rollout`)."""
    mppi_timestep: float = 0.01
    """MPPI: physics timestep of the planning model, s; it must divide the agent step."""
    mppi_solver_iterations: int = 4
    """MPPI: constraint-solver iterations of the planning model (the task's model uses 100)."""
    mppi_speed: float = 1.0
    """MPPI: target forward (x) speed of the centre of mass, m/s (the walk task's 1 m/s)."""
    mppi_head_height: float = 1.4
    """MPPI: head height below which the cost rises, m (the stand reward's 1.4)."""
    mppi_w_height: float = 30.0
    """MPPI cost: weight of the head's height below `mppi_head_height` (per m)."""
    mppi_w_upright: float = 10.0
    """MPPI cost: weight of the tilt beyond 18 degrees, 0.95 - (torso's z axis)_z where positive."""
    mppi_w_speed: float = 3.0
    """MPPI cost: weight of the centre-of-mass velocity error |(v_x - speed, v_y)| (per m/s,
    smoothed within 0.1 m/s of zero)."""
    mppi_w_heading: float = 1.0
    """MPPI cost: weight of 1 - cos(heading), the torso's x axis in the horizontal plane (+x)."""
    mppi_w_capture: float = 15.0
    """MPPI cost: weight of the horizontal distance of the capture point (CoM + v sqrt(z / g))
    from the centre of the foot capsules (per m, smoothed within 2 cm of zero)."""
    mppi_w_feet: float = 10.0
    """MPPI cost: weight of the lateral foot separation short of 0.2 m (per m)."""
    mppi_w_control: float = 0.01
    """MPPI cost: weight of the squared controls."""
    mppi_w_joint_velocity: float = 0.001
    """MPPI cost: weight of the squared joint velocities (per (rad/s)^2)."""
    mppi_w_posture: float = 0.3
    """MPPI cost: weight of the squared joint offsets from the standing pose (per rad^2)."""

    def check(self) -> None:
        _positive(self, "kp", 1e5)
        _in_range(self, "kd", 0.0, 1e4)
        _in_range(self, "max_action", 0.0, 1e4)
        _in_range(self, "fit_steps", 200, 1_000_000)
        _in_range(self, "mppi_samples", 2, 4096)
        _in_range(self, "mppi_horizon", 1, 200)
        _in_range(self, "mppi_knots", 2, max(2, self.mppi_horizon))
        _in_range(self, "mppi_iterations", 1, 50)
        _positive(self, "mppi_noise", 10.0)
        _positive(self, "mppi_temperature", 100.0)
        _in_range(self, "mppi_threads", 1, 64)
        _positive(self, "mppi_timestep", 0.05)
        _in_range(self, "mppi_solver_iterations", 1, 1000)
        _in_range(self, "mppi_speed", 0.0, 10.0)
        _in_range(self, "mppi_head_height", 0.0, 3.0)
        for name in MPPI_WEIGHTS:
            _in_range(self, name, 0.0, 1e6)
        if self.kind == "sac" and not (self.checkpoint and self.world_model):
            raise ValueError(
                f"kind='sac' needs checkpoint (the policy) and world_model; got checkpoint="
                f"{self.checkpoint!r}, world_model={self.world_model!r}"
            )
        if self.kind == "bc" and not (self.checkpoint and self.world_model):
            raise ValueError(
                f"kind='bc' needs checkpoint (the distilled policy) and world_model; got "
                f"checkpoint={self.checkpoint!r}, world_model={self.world_model!r}"
            )
        if self.kind == "mppi" and not self.world_model:
            raise ValueError("kind='mppi' needs world_model (its encoder and F); got ''")
        if self.world_model and self.kind not in ("sac", "mppi", "bc"):
            raise ValueError(
                f"world_model={self.world_model!r} with kind={self.kind!r}: accepted only with "
                "kind='sac', 'mppi' or 'bc' (other kinds keep their world model in checkpoint)"
            )


MPPI_WEIGHTS = tuple(f.name for f in dataclasses.fields(AgentConfig) if f.name[:7] == "mppi_w_")
"""The MPPI cost's weights (AgentConfig fields)."""


@dataclass(frozen=True)
class ControllerConfig:
    name: Literal["none", "rwm", "jacobian", "identify", "oracle"] = "rwm"
    """Adaptive controller: none (No Adaptation), rwm (the paper's pi_c), jacobian
    (Theorem 1's law a_c = -eta (dF/da)^T e), identify (F's Jacobian identifies a gain per
    actuator by recursive least squares; a_c cancels it) or oracle (told the perturbation: the
    ceiling of any correction within the action bound)."""
    hidden: tuple[int, ...] = (512, 512)
    """RWM: hidden layer widths of pi_c (the paper: 2 x 512, ReLU)."""
    lr: float = 3e-4
    """RWM: learning rate (the paper: 3e-4)."""
    optimizer: Literal["adam", "sgd"] = "adam"
    """RWM: Adam as in the paper, or plain SGD (steps proportional to the error)."""
    horizon: int = 1
    """RWM: window H of recent transitions; F is rolled H steps from z_{t-H+1} with the
    recorded a0 and every step's error is pushed back into its own a_c (the paper: 3)."""
    rho: float = 0.5
    """RWM: weight rho^i of the i-th step of the window."""
    leak: float = 0.0
    """RWM: weight of `leak * |a_c|^2` added to the controller's objective; pulls a_c to 0."""
    init_gain: float = 1e-3
    """RWM: Xavier gain of the last layer (near zero, so a_c starts at ~0)."""
    update_every: int = 1
    """RWM: update every N agent steps (on the last N transitions)."""
    precondition: Literal["none", "gauss-newton"] = "none"
    """RWM: 'gauss-newton' replaces g by (J^T J + damping ||J||^2 I)^-1 g, J = dF/da at the step
    (every action direction then adapts at the same rate; costs a Jacobian per step); 'none' is
    the paper's plain gradient. Needs horizon = 1 and update_every = 1."""
    damping: float = 0.1
    """Gauss-Newton (RWM and the Jacobian law): Levenberg damping, relative to ||J||^2."""
    eta: float = 0.5
    """Jacobian: step size as a fraction of Theorem 1's bound 1 / ||dF/da||^2 (must be < 1)."""
    jacobian_mode: Literal["proportional", "integral", "gauss-newton", "gain"] = "integral"
    """Jacobian: a_c = -eta J^T e from the last error only, or accumulated over steps; or
    accumulated Gauss-Newton steps a_c <- (1 - leak) a_c - eta (J^T J + damping ||J||^2 I)^-1 J^T e;
    or those steps kept as one gain per actuator, a_c = k * a0 (`gain`)."""
    jacobian_leak: float = 0.01
    """Jacobian (integral): fraction of a_c forgotten per step, keeps it bounded."""
    identify_forgetting: float = 0.98
    """Identify: the least squares' forgetting factor per agent step (memory ~1 / (1 - f)
    steps: the gains are re-identified that fast when they change)."""
    identify_ridge: float = 0.01
    """Identify: ridge towards gain 1, relative to the mean diagonal of the accumulated normal
    matrix (an actuator the body barely used keeps a gain near 1)."""
    identify_gain_floor: float = 0.15
    """Identify: the lowest gain identified (the correction a0 (1 / g - 1) is then at most
    ~5.7 a0 before the usable range caps it)."""
    windup_gain: float = 0.0
    """RWM: optional back-calculation on top of the anti-windup (which always stops a saturated
    component integrating outwards): a raw output beyond the usable correction is pulled back
    by the gradient of `gain / 2 |raw - clip(raw)|^2`. 0 = off (a network's output beyond the
    range in one state may be right in others: the pull fights the adaptation)."""
    max_step: float = 0.0
    """RWM: clip each component of the gradient at a_c (after preconditioning and leak; in
    action units for Gauss-Newton) to [-max_step, max_step]: a trust region against the huge
    errors of a falling body, which no correction can cancel. 0 = off."""
    guard: float = 5.0
    """Divergence guard (every controller): a raw |a_c| component beyond `guard` x the action
    bound, or a non-finite one, restores the last good controller state (counted as a reset)."""

    def check(self) -> None:
        if (
            not self.hidden
            or len(self.hidden) > MAX_LAYERS
            or any(not 1 <= h <= MAX_HIDDEN for h in self.hidden)
        ):
            raise ValueError(
                f"hidden={list(self.hidden)}: accepted: a list of 1 to {MAX_LAYERS} layer "
                f"widths, each in [1, {MAX_HIDDEN}]"
            )
        _positive(self, "lr", 10.0)
        _in_range(self, "horizon", 1, 64)
        _in_range(self, "rho", 0.0, 1.0)
        _in_range(self, "leak", 0.0, 1000.0)
        _positive(self, "init_gain", 10.0)
        _in_range(self, "update_every", 1, 100_000)
        _in_range(self, "eta", 1e-6, 0.999)
        _in_range(self, "jacobian_leak", 0.0, 1.0)
        _in_range(self, "identify_forgetting", 0.5, 1.0)
        _in_range(self, "identify_ridge", 1e-6, 100.0)
        _in_range(self, "identify_gain_floor", 0.01, 1.0)
        _at_least(self, "windup_gain", 0.0)
        _at_least(self, "guard", 1.0)
        _at_least(self, "max_step", 0.0)
        _positive(self, "damping", 1000.0)
        if self.precondition != "none" and (self.horizon != 1 or self.update_every != 1):
            raise ValueError(
                f"precondition={self.precondition!r} needs horizon = 1 and "
                f"update_every = 1, got {self.horizon} and {self.update_every}"
            )


@dataclass(frozen=True)
class PerturbationConfig:
    mode: Literal["off", "step", "drift", "rotation", "curl"] = "off"
    """off; step: per-actuator gains 1+p, p ~ U[gain_low, gain_high] drawn per ON period;
    drift: low-pass filtered noise plus a sinusoid on the gains; rotation: the 2-D action
    rotated by rotation_deg while ON (point mass); curl: a force field perpendicular to the
    velocity, strength `curl`, while ON (point mass)."""
    gain_low: float = -0.5
    """Step: lower end of p (the gain factor is 1 + p)."""
    gain_high: float = 0.5
    """Step: upper end of p."""
    actuators: tuple[str, ...] = ()
    """Actuators the gains act on (names); empty = all."""
    gains: tuple[float, ...] = ()
    """Step: fixed gain factors 1 + p (one per actuator) for every ON period instead of draws."""
    swap: tuple[str, ...] = ()
    """Step: pairs of actuators [a, b, c, d, ...] whose commands are exchanged while ON
    (a_eff = G P a). RWM's update assumes a positive-definite gain; a swap can break that."""
    offset_steps: int = 0
    """Agent steps OFF before the first ON period."""
    on_steps: int = 2500
    """Agent steps per ON period (lower end if on_steps_max is set)."""
    on_steps_max: int = 0
    """If > on_steps, each ON period's length is drawn uniformly from [on_steps, on_steps_max]."""
    off_steps: int = 0
    """Agent steps per OFF period; 0 = as long as the ON period before it."""
    cycles: int = 0
    """Number of ON periods; 0 = repeat forever."""
    rotation_deg: float = 45.0
    """Rotation: angle applied while ON, degrees (counter-clockwise)."""
    curl: float = 10.0
    """Curl: strength b of the force field f = b (-v_y, v_x), N s/m (positive: counter-clockwise
    of the velocity), while ON (point mass)."""
    clamp_steps: int = 0
    """Error clamp: agent steps at the start of each OFF period after an ON period in which the
    adaptation update sees zero error (error-clamp trials: retention of what was learned)."""
    drift_mean: float = 0.0
    """Drift: mean of p (e.g. -0.4: actuators weaker on average while they drift)."""
    drift_sigma: float = 0.3
    """Drift: stationary standard deviation of the filtered noise on p."""
    drift_tau_steps: float = 500.0
    """Drift: time constant of the noise's low-pass filter, agent steps."""
    drift_sin_amp: float = 0.2
    """Drift: amplitude of the sinusoid on p."""
    drift_sin_period_steps: float = 4000.0
    """Drift: period of the sinusoid, agent steps."""
    gain_min: float = 0.05
    """Gains are kept at or above this factor (never zero or negative unless mode allows)."""

    def check(self) -> None:
        if self.gain_low > self.gain_high:
            raise ValueError(
                f"gain_low={self.gain_low} > gain_high={self.gain_high}: accepted: gain_low <= gain_high"
            )
        if len(self.swap) % 2:
            raise ValueError(
                f"swap={list(self.swap)}: accepted: an even number of actuator names (pairs)"
            )
        if any(not 0.0 <= g <= 5.0 for g in self.gains):
            raise ValueError(f"gains={list(self.gains)}: accepted: factors in [0, 5]")
        _in_range(self, "gain_low", -1.0, 10.0)
        _in_range(self, "gain_high", -1.0, 10.0)
        _in_range(self, "offset_steps", 0, MAX_STEPS)
        _in_range(self, "on_steps", 1, MAX_STEPS)
        _in_range(self, "on_steps_max", 0, MAX_STEPS)
        _in_range(self, "off_steps", 0, MAX_STEPS)
        _in_range(self, "cycles", 0, 1_000_000)
        _in_range(self, "rotation_deg", -180.0, 180.0)
        _in_range(self, "curl", -100.0, 100.0)
        _in_range(self, "clamp_steps", 0, MAX_STEPS)
        _in_range(self, "drift_mean", -1.0, 1.0)
        _in_range(self, "drift_sigma", 0.0, 10.0)
        _positive(self, "drift_tau_steps", 1e9)
        _in_range(self, "drift_sin_amp", 0.0, 10.0)
        _positive(self, "drift_sin_period_steps", 1e9)
        _in_range(self, "gain_min", 0.0, 1.0)
        if len(self.gains) > 64 or len(self.actuators) > 64 or len(self.swap) > 128:
            raise ValueError("gains, actuators and swap: accepted: at most 64 actuators")


@dataclass(frozen=True)
class RunConfig:
    steps: int = 10000
    """Default number of agent steps for `record` and `experiment`."""
    seed: int = 0
    """Seed of the environment, the perturbation schedule and the controller's init."""
    theory: bool = False
    """Measure Theorem 1's constants every step (`theory/*` in recordings, a panel plot):
    one action Jacobian of F per step, off by default in the fast scenes."""
    density_pair: tuple[int, int] = (0, 1)
    """Observation indices of the trajectory-density heatmap's axes."""
    density_labels: tuple[str, ...] = ()
    """Names of the two density axes with units (e.g. ["x position (m)", "y position (m)"]);
    empty: `obs[i]` (or the latent's principal components)."""
    density_bins: int = 48
    """Bins per axis of the trajectory-density heatmap."""
    density_extent: tuple[float, float, float, float] = (-1.0, 1.0, -1.0, 1.0)
    """Heatmap range (x_min, x_max, y_min, y_max) of the two components."""
    density_every: int = 500
    """Agent steps between heatmap updates in recordings."""
    density_axes: Literal["obs", "latent-pca"] = "obs"
    """Heatmap axes: 'obs' (density_pair over density_extent) or 'latent-pca' (the latent's
    first two principal components, fitted on the first density_pca_steps steps; their range
    sets the extent)."""
    density_pca_steps: int = 500
    """Steps the latent-pca axes are fitted on (they are binned too, once fitted)."""
    serve_schedule: Literal["running", "stopped"] = "running"
    """`rwm-lab serve` only: 'running' starts the scene's perturbation schedule with the panel;
    'stopped' opens the panel with no perturbation and the schedule stopped (`Resume schedule` or
    `Run after-effect demo` starts it), so a class sees none before it is asked for. `record`,
    `experiment` and the studies always run the schedule."""

    def check(self) -> None:
        _in_range(self, "steps", 1, MAX_STEPS)
        if not 0 <= self.seed <= SEED_MAX:
            raise ValueError(f"seed={self.seed!r}: accepted: an integer in [0, {SEED_MAX}]")
        if (
            self.density_pair[0] == self.density_pair[1]
            or min(self.density_pair) < 0
            or max(self.density_pair) > 10_000
        ):
            raise ValueError(
                f"density_pair={list(self.density_pair)}: accepted: two different observation "
                "indices in [0, 10000] (checked against the observation size when the session "
                "is built)"
            )
        _in_range(self, "density_bins", 4, 1024)
        if len(self.density_labels) not in (0, 2) or any(len(x) > 80 for x in self.density_labels):
            raise ValueError(
                f"density_labels={list(self.density_labels)}: accepted: [] or two names of at "
                "most 80 characters"
            )
        _in_range(self, "density_every", 1, MAX_STEPS)
        _in_range(self, "density_pca_steps", 3, 1_000_000)
        x0, x1, y0, y1 = self.density_extent
        if not (x0 < x1 and y0 < y1):
            raise ValueError(
                f"density_extent={list(self.density_extent)}: accepted: [x_min, x_max, y_min, y_max] "
                "with min < max"
            )


@dataclass(frozen=True)
class Scene:
    name: str
    description: str
    path: Path
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def checkpoint_path(self) -> Path:
        """The agent's checkpoint, resolved against the project directory."""
        p = Path(self.agent.checkpoint)
        return p if p.is_absolute() else PROJECT_DIR / p

    def world_model_path(self) -> Path:
        """The `sac` or `mppi` agent's world model, resolved against the project directory."""
        p = Path(self.agent.world_model)
        return p if p.is_absolute() else PROJECT_DIR / p

    def replace(self, section: str, **changes) -> Scene:
        """A copy with fields of one section changed (validated again)."""
        sub = dataclasses.replace(getattr(self, section), **changes)
        _check(sub, section, self.path)
        return dataclasses.replace(self, **{section: sub})


SECTIONS: dict[str, type] = {
    "env": EnvConfig,
    "agent": AgentConfig,
    "controller": ControllerConfig,
    "perturbation": PerturbationConfig,
    "run": RunConfig,
}


def available_scenes() -> dict[str, Path]:
    """Scene name -> file, for the files shipped in `scenes/`."""
    return {p.stem: p for p in sorted(SCENES_DIR.glob("*.toml"))}


def resolve_scene_path(scene: str | Path) -> Path:
    """A scene name or a path to a scene file -> the file, or a SceneError listing the names."""
    p = Path(scene)
    if str(scene) == "":
        raise SceneError(
            "empty scene name; accepted: a scene name (see `rwm-lab scenes`) or a path"
        )
    if p.suffix == ".toml" or p.exists():
        if p.is_dir():
            raise SceneError(f"scene file {str(p)!r} is a directory; accepted: a .toml file")
        if not p.exists():
            raise SceneError(f"scene file {str(p)!r} does not exist")
        if not p.is_file():
            raise SceneError(f"scene file {str(p)!r} is not a regular file; accepted: a .toml file")
        return p
    scenes = available_scenes()
    if str(scene) not in scenes:
        raise SceneError(
            f"unknown scene {str(scene)!r}; available scenes: {', '.join(scenes)} "
            "(or pass a path to a .toml scene file)"
        )
    return scenes[str(scene)]


def load_scene(scene: str | Path, overrides: typing.Sequence[str] = ()) -> Scene:
    """Load and validate a scene by name or path; `overrides` are "section.key=value" strings."""
    path = resolve_scene_path(scene)
    data = _read_scene_file(path)
    for item in overrides:
        section, key, value = _parse_override(item, path)
        data.setdefault(section, {})[key] = value
    return scene_from_dict(data, path)


def _read_scene_file(path: Path) -> dict:
    """The parsed scene file, or a SceneError saying what the file is instead."""
    try:
        size = path.stat().st_size
        if size > MAX_SCENE_BYTES:
            raise SceneError(
                f"{path}: {size} bytes; accepted: a scene file of at most {MAX_SCENE_BYTES} bytes"
            )
        raw = path.read_bytes()
    except OSError as exc:
        raise SceneError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if b"\0" in raw:
        raise SceneError(f"{path}: is a binary file, not a TOML scene file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SceneError(
            f"{path}: is not UTF-8 text (a binary file?); accepted: a TOML file"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML: {exc}") from None
    if not data:
        raise SceneError(
            f"{path}: is empty; accepted: a TOML file with the sections "
            f"{', '.join(f'[{k}]' for k in SECTIONS)} (see scenes/)"
        )
    return data


def scene_from_dict(data: dict, path: Path) -> Scene:
    """Validate a parsed scene table into a Scene."""
    known = set(SECTIONS) | {"name", "description"}
    for key in data:
        if key not in known:
            raise SceneError(f"{path}: unknown key {key!r}; accepted: {', '.join(sorted(known))}")
    sections = {}
    for section, cls in SECTIONS.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise SceneError(f"{path}: [{section}] must be a table, got {table!r}")
        sections[section] = _build(cls, table, section, path)
    try:
        _check_kinds(sections["env"], sections["agent"])
    except ValueError as exc:
        raise SceneError(f"{path}: {exc}") from None
    name = data.get("name", safe_name(path.stem))
    description = data.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        raise SceneError(f"{path}: 'name' and 'description' must be strings")
    check_scene_name(name, f"{path}: name")
    if len(description) > 10_000:
        raise SceneError(f"{path}: description: accepted: at most 10000 characters")
    return Scene(name=name, description=description, path=path, **sections)


def _parse_override(item: str, path: Path) -> tuple[str, str, object]:
    if "=" not in item or "." not in item.split("=", 1)[0]:
        raise SceneError(
            f"--set {item!r}: accepted form is section.key=value, e.g. controller.lr=1e-3 "
            f"(sections: {', '.join(SECTIONS)})"
        )
    lhs, raw = item.split("=", 1)
    section, key = lhs.strip().split(".", 1)
    if section not in SECTIONS:
        raise SceneError(
            f"--set {item!r}: unknown section {section!r}; accepted: {', '.join(SECTIONS)}"
        )
    try:  # a TOML value (number, bool, array, quoted string) or else a bare string
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def _build(cls: type, table: dict, section: str, path: Path):
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in table.items():
        if key not in names:
            raise SceneError(
                f"{path}: [{section}] unknown key {key!r}; accepted keys: {', '.join(names)}"
            )
        kwargs[key] = _coerce(value, hints[key], f"{path}: [{section}] {key}")
    obj = cls(**kwargs)
    _check(obj, section, path)
    return obj


def _check(obj, section: str, path: Path) -> None:
    try:
        obj.check()
    except ValueError as exc:
        raise SceneError(f"{path}: [{section}] {exc}") from None


def _coerce(value, hint, where: str):
    """Check `value` against a field's type hint; ints are accepted where floats are."""
    origin = get_origin(hint)
    if origin is Literal:
        choices = get_args(hint)
        if value not in choices:
            raise SceneError(f"{where} = {value!r}; accepted: {', '.join(map(repr, choices))}")
        return value
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, list | tuple):
            raise SceneError(f"{where} = {value!r}; accepted: a list of {_type_name(args[0])}")
        if args[-1] is not Ellipsis and len(value) != len(args):
            raise SceneError(f"{where} = {value!r}; accepted: a list of {len(args)} values")
        item = args[0]
        return tuple(_coerce(v, item, where) for v in value)
    if origin in (typing.Union, types.UnionType):
        raise TypeError(f"unsupported field type {hint}")
    if hint is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if (
        hint in (int, str, bool)
        and isinstance(value, hint)
        and not (hint is int and isinstance(value, bool))
    ):
        return value
    raise SceneError(f"{where} = {value!r}; accepted: {_type_name(hint)}")


def _type_name(hint) -> str:
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(
        hint, str(hint)
    )


def _value(obj, name: str):
    v = getattr(obj, name)
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"{name}={v!r}: accepted: a finite number")
    return v


def _positive(obj, name: str, high: float = math.inf) -> None:
    v = _value(obj, name)
    if not 0 < v <= high:
        upper = "" if math.isinf(high) else f" and <= {high:g}"
        raise ValueError(f"{name}={v!r}: accepted: a number > 0{upper}")


def _at_least(obj, name: str, low: float) -> None:
    v = _value(obj, name)
    if not v >= low:
        raise ValueError(f"{name}={v!r}: accepted: a number >= {low}")


def _in_range(obj, name: str, low: float, high: float) -> None:
    v = _value(obj, name)
    if not low <= v <= high:
        raise ValueError(f"{name}={v!r}: accepted: a number in [{low:g}, {high:g}]")


_DMC_TASKS: tuple[tuple[str, str], ...] | None = None


def dmc_tasks() -> tuple[tuple[str, str], ...]:
    """dm_control's (domain, task) pairs (read once; empty if dm_control is not installed)."""
    global _DMC_TASKS
    if _DMC_TASKS is None:
        os.environ.setdefault("MUJOCO_GL", "disable")  # no renderer: see rwm_lab.envs.dmc
        try:
            from dm_control import suite
        except ImportError:  # pragma: no cover - a dm_control scene fails later with its import
            return ()
        _DMC_TASKS = tuple(suite.ALL_TASKS)
    return _DMC_TASKS


AGENT_ENVS = {
    "pd": ("pointmass",), "tdmpc2": ("dmc",), "lqr": ("dmc",), "sac": ("dmc",), "mppi": ("dmc",),
    "bc": ("dmc",),
}  # fmt: skip
"""Which environments each agent kind can drive."""


def _check_kinds(env: EnvConfig, agent: AgentConfig) -> None:
    """Env and agent kinds that fit together (checked once all sections are built)."""
    if env.kind not in AGENT_ENVS[agent.kind]:
        fits = ", ".join(f"{a} -> {'/'.join(e)}" for a, e in AGENT_ENVS.items())
        raise ValueError(
            f"agent.kind={agent.kind!r} cannot drive env.kind={env.kind!r}; accepted: {fits}"
        )
    if agent.kind in ("lqr", "sac", "mppi", "bc") and (
        env.domain != "humanoid" or env.obs_mode != "state"
    ):
        raise ValueError(
            f"agent.kind={agent.kind!r} needs env.domain='humanoid' and env.obs_mode='state'; "
            f"got {env.domain!r} and {env.obs_mode!r}"
        )


def check_fits(scene: Scene, obs_dim: int, actuator_names: typing.Sequence[str]) -> None:
    """The scene's lists and indices against the environment it runs on (known only once the
    environment is built): one gain per actuator, actuator names that exist, density indices
    inside the observation. SceneError naming the key otherwise."""
    p, run = scene.perturbation, scene.run
    n = len(actuator_names)
    where = f"{scene.path}:"
    if p.gains and len(p.gains) != n:
        raise SceneError(
            f"{where} [perturbation] gains has {len(p.gains)} factors; accepted: exactly one "
            f"per actuator, {n} ({', '.join(actuator_names)})"
        )
    for key in ("actuators", "swap"):
        unknown = [a for a in getattr(p, key) if a not in actuator_names]
        if unknown:
            raise SceneError(
                f"{where} [perturbation] {key}: unknown actuator(s) {unknown}; accepted: "
                + ", ".join(actuator_names)
            )
    if run.density_axes == "obs" and max(run.density_pair) >= obs_dim:
        raise SceneError(
            f"{where} [run] density_pair={list(run.density_pair)}: accepted: indices in "
            f"[0, {obs_dim - 1}] (the observation has {obs_dim} components)"
        )
