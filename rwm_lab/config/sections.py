"""The sections of a scene file, each a frozen dataclass: `[env]`, `[agent]` (with its
`[agent.mppi]` table), `[controller]`, `[perturbation]` and `[run]`. Every field carries its
docstring and, where it is a number, its accepted range (`config.check.ranged`), read by
`check()`, the command line and the panel.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from typing import Literal

from rwm_lab.config.check import MAX_STEPS, SEED_MAX, check_fields, ranged

MAX_HIDDEN, MAX_LAYERS = 4096, 8
"""Bounds of the controller network (2 x 4096 is ~17M parameters, already slow per step)."""


@dataclass(frozen=True)
class EnvConfig:
    kind: Literal["pointmass", "dmc"] = "pointmass"
    """Which environment: the lab's point-mass reaching task or a dm_control suite task."""
    domain: str = "walker"
    """dm_control domain (kind = "dmc")."""
    task: str = "walk"
    """dm_control task (kind = "dmc")."""
    action_repeat: int = ranged(2, 1, 100)
    """Control steps per agent step (dm_control tasks; the paper uses 2)."""
    action_bound: float = ranged(2.0, 0.0, 100.0, above=True)
    """Hard bound on each executed action component (the paper's [-2, 2])."""
    obs_mode: Literal["features", "state"] = "features"
    """dm_control observation: the suite's features, or the raw state (qpos, qvel)."""
    trial_steps: int = ranged(160, 10, 100_000)
    """Point mass: agent steps per trial (half out to the target, half back to the centre)."""
    target_radius: float = ranged(0.1, 0.0, 10.0, above=True)
    """Point mass: distance of the 8 targets from the centre, metres."""
    episode_steps: int = ranged(0, 0, MAX_STEPS)
    """Agent steps per episode; 0 keeps the task's own (500 for dm_control, 8 trials here)."""
    fall_height: float = ranged(0.0, 0.0, 10.0)
    """dm_control humanoid: end the episode (a fall) when the head drops below this, metres;
    0 = never."""
    initial_state: Literal["task", "standing"] = "task"
    """dm_control humanoid: the task's random initial pose, or standing (the LQR's pose plus
    small seeded noise)."""

    def check(self) -> None:
        check_fields(self)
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
class MPPIConfig:
    """The MPPI planner of `agent.kind = "mppi"` (the `[agent.mppi]` table of a scene file)."""

    samples: int = ranged(64, 2, 4096)
    """sampled control sequences per iteration (the current plan is one of them)."""
    horizon: int = ranged(10, 1, 200)
    """planning horizon, agent steps."""
    knots: int = ranged(5, 2, 200)
    """spline knots over the horizon; the controls between them are linear, held over
    each agent step (as the environment holds them)."""
    iterations: int = ranged(4, 1, 50)
    """sampling iterations per agent step."""
    noise: float = ranged(0.3, 0.0, 10.0, above=True)
    """standard deviation of the knots' Gaussian perturbations (action units)."""
    temperature: float = ranged(0.3, 0.0, 100.0, above=True)
    """softmin temperature, relative to the samples' median cost less their lowest (robust
    to the few samples that fall)."""
    threads: int = ranged(1, 1, 64)
    """threads of the batched rollouts (`mujoco.rollout`)."""
    timestep: float = ranged(0.01, 0.0, 0.05, above=True)
    """physics timestep of the planning model, s; it must divide the agent step."""
    solver_iterations: int = ranged(4, 1, 1000)
    """constraint-solver iterations of the planning model (the task's model uses 100)."""
    speed: float = ranged(1.0, 0.0, 10.0)
    """target forward (x) speed of the centre of mass, m/s (the walk task's 1 m/s)."""
    head_height: float = ranged(1.4, 0.0, 3.0)
    """head height below which the cost rises, m (the stand reward's 1.4)."""
    w_height: float = ranged(30.0, 0.0, 1e6)
    """Cost: weight of the head's height below `head_height` (per m)."""
    w_upright: float = ranged(10.0, 0.0, 1e6)
    """Cost: weight of the tilt beyond 18 degrees, 0.95 - (torso's z axis)_z where positive."""
    w_speed: float = ranged(3.0, 0.0, 1e6)
    """Cost: weight of the centre-of-mass velocity error |(v_x - speed, v_y)| (per m/s,
    smoothed within 0.1 m/s of zero)."""
    w_heading: float = ranged(1.0, 0.0, 1e6)
    """Cost: weight of 1 - cos(heading), the torso's x axis in the horizontal plane (+x)."""
    w_capture: float = ranged(15.0, 0.0, 1e6)
    """Cost: weight of the horizontal distance of the capture point (CoM + v sqrt(z / g))
    from the centre of the foot capsules (per m, smoothed within 2 cm of zero)."""
    w_feet: float = ranged(10.0, 0.0, 1e6)
    """Cost: weight of the lateral foot separation short of 0.2 m (per m)."""
    w_control: float = ranged(0.01, 0.0, 1e6)
    """Cost: weight of the squared controls."""
    w_joint_velocity: float = ranged(0.001, 0.0, 1e6)
    """Cost: weight of the squared joint velocities (per (rad/s)^2)."""
    w_posture: float = ranged(0.3, 0.0, 1e6)
    """Cost: weight of the squared joint offsets from the standing pose (per rad^2)."""

    def check(self) -> None:
        check_fields(self)
        if self.knots > self.horizon:
            raise ValueError(
                f"knots={self.knots}: accepted: a number in [2, {max(2, self.horizon)}] (at most "
                "the horizon)"
            )


MPPI_WEIGHTS = tuple(f.name for f in dataclasses.fields(MPPIConfig) if f.name[:2] == "w_")
"""The MPPI cost's weights (MPPIConfig fields)."""


@dataclass(frozen=True)
class AgentConfig:
    kind: Literal["pd", "tdmpc2", "lqr", "sac", "mppi", "bc"] = "pd"
    """Base policy and world model: PD reaching controller with a linear F fitted to its
    rollouts, a TD-MPC2 checkpoint, an LQR stand controller with a fitted world model, a SAC
    policy (`rwm-lab train humanoid-walk`) with a fitted world model, a sampling MPC planner
    (MPPI on the nominal humanoid, `[agent.mppi]`) with a fitted world model, or that planner
    distilled into a network (`rwm-lab train humanoid-walk --dagger`) with a fitted world model."""
    checkpoint: str = ""
    """Checkpoint path (relative to the project) for `tdmpc2`, the world model for `lqr`, or
    the SAC policy for `sac`, or the distilled policy for `bc`."""
    world_model: str = ""
    """`sac`, `mppi` and `bc` only: the world model fitted to the humanoid's rollouts (`rwm-lab train
    world-model`), relative to the project."""
    kp: float = ranged(60.0, 0.0, 1e5, above=True)
    """Point mass PD: stiffness, N/m."""
    kd: float = ranged(14.0, 0.0, 1e4)
    """Point mass PD: damping, N s/m."""
    max_action: float = ranged(0.0, 0.0, 1e4)
    """Point mass PD: largest norm of the base action (0: uncapped); under the action bound it
    leaves room for the correction a perturbation needs."""
    fit_steps: int = ranged(6000, 200, 1_000_000)
    """Point mass: agent steps of unperturbed rollouts (with exploration noise) used to fit F."""
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    """`mppi` only: the planner's settings, the scene file's `[agent.mppi]` table."""

    def check(self) -> None:
        check_fields(self)
        self.mppi.check()  # checked as [agent.mppi] first, when the file is read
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


@dataclass(frozen=True)
class ControllerConfig:
    name: Literal["none", "rwm", "jacobian", "identify", "oracle"] = "rwm"
    """Adaptive controller: none (No Adaptation), rwm (the paper's pi_c), jacobian
    (Theorem 1's law a_c = -eta (dF/da)^T e), identify (F's Jacobian identifies a gain per
    actuator by recursive least squares; a_c cancels it) or oracle (told the perturbation: the
    ceiling of any correction within the action bound)."""
    hidden: tuple[int, ...] = (512, 512)
    """RWM: hidden layer widths of pi_c (the paper: 2 x 512, ReLU)."""
    lr: float = ranged(3e-4, 1e-6, 10.0)
    """RWM: learning rate (the paper: 3e-4)."""
    optimizer: Literal["adam", "sgd"] = "adam"
    """RWM: Adam as in the paper, or plain SGD (steps proportional to the error)."""
    horizon: int = ranged(1, 1, 64)
    """RWM: window H of recent transitions; F is rolled H steps from z_{t-H+1} with the
    recorded a0 and every step's error is pushed back into its own a_c (the paper: 3)."""
    rho: float = ranged(0.5, 0.0, 1.0)
    """RWM: weight rho^i of the i-th step of the window."""
    leak: float = ranged(0.0, 0.0, 1000.0)
    """RWM: weight of `leak * |a_c|^2` added to the controller's objective; pulls a_c to 0."""
    init_gain: float = ranged(1e-3, 0.0, 10.0, above=True)
    """RWM: Xavier gain of the last layer (near zero, so a_c starts at ~0)."""
    update_every: int = ranged(1, 1, 100_000)
    """RWM: update every N agent steps (on the last N transitions)."""
    precondition: Literal["none", "gauss-newton"] = "none"
    """RWM: 'gauss-newton' replaces g by (J^T J + damping ||J||^2 I)^-1 g, J = dF/da at the step
    (every action direction then adapts at the same rate; costs a Jacobian per step); 'none' is
    the paper's plain gradient. Needs horizon = 1 and update_every = 1."""
    damping: float = ranged(0.1, 0.0, 1000.0, above=True)
    """Gauss-Newton (RWM and the Jacobian law): Levenberg damping, relative to ||J||^2."""
    eta: float = ranged(0.5, 1e-6, 0.999)
    """Jacobian: step size as a fraction of Theorem 1's bound 1 / ||dF/da||^2 (must be < 1)."""
    jacobian_mode: Literal["proportional", "integral", "gauss-newton", "gain"] = "integral"
    """Jacobian: a_c = -eta J^T e from the last error only, or accumulated over steps; or
    accumulated Gauss-Newton steps a_c <- (1 - leak) a_c - eta (J^T J + damping ||J||^2 I)^-1 J^T e;
    or those steps kept as one gain per actuator, a_c = k * a0 (`gain`)."""
    jacobian_leak: float = ranged(0.01, 0.0, 1.0)
    """Jacobian (integral): fraction of a_c forgotten per step, keeps it bounded."""
    identify_forgetting: float = ranged(0.98, 0.5, 1.0)
    """Identify: the least squares' forgetting factor per agent step (memory ~1 / (1 - f)
    steps: the gains are re-identified that fast when they change)."""
    identify_ridge: float = ranged(0.01, 1e-6, 100.0)
    """Identify: ridge towards gain 1, relative to the mean diagonal of the accumulated normal
    matrix (an actuator the body barely used keeps a gain near 1)."""
    identify_gain_floor: float = ranged(0.15, 0.01, 1.0)
    """Identify: the lowest gain identified (the correction a0 (1 / g - 1) is then at most
    ~5.7 a0 before the usable range caps it)."""
    windup_gain: float = ranged(0.0, 0.0)
    """RWM: optional back-calculation on top of the anti-windup (which always stops a saturated
    component integrating outwards): a raw output beyond the usable correction is pulled back
    by the gradient of `gain / 2 |raw - clip(raw)|^2`. 0 = off (a network's output beyond the
    range in one state may be right in others: the pull fights the adaptation)."""
    max_step: float = ranged(0.0, 0.0)
    """RWM: clip each component of the gradient at a_c (after preconditioning and leak; in
    action units for Gauss-Newton) to [-max_step, max_step]: a trust region against the huge
    errors of a falling body, which no correction can cancel. 0 = off."""
    input_norm: Literal["none", "standardise"] = "none"
    """RWM: what pi_c sees of z. 'none': z as it is; 'standardise': (z - mean) / std with the
    latent's statistics over the base policy's unperturbed rollouts that F was fitted to (the
    point mass, whose z = s mixes metres and metres per second), so that every input dimension
    has a comparable scale, as the paper's normalised latent has."""
    guard: float = ranged(5.0, 1.0)
    """Divergence guard (every controller): a raw |a_c| component beyond `guard` x the action
    bound, or a non-finite one, restores the last good controller state (counted as a reset)."""

    def check(self) -> None:
        check_fields(self)
        if (
            not self.hidden
            or len(self.hidden) > MAX_LAYERS
            or any(not 1 <= h <= MAX_HIDDEN for h in self.hidden)
        ):
            raise ValueError(
                f"hidden={list(self.hidden)}: accepted: a list of 1 to {MAX_LAYERS} layer "
                f"widths, each in [1, {MAX_HIDDEN}]"
            )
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
    gain_low: float = ranged(-0.5, -1.0, 10.0)
    """Step: lower end of p (the gain factor is 1 + p)."""
    gain_high: float = ranged(0.5, -1.0, 10.0)
    """Step: upper end of p."""
    actuators: tuple[str, ...] = ()
    """Actuators the gains act on (names); empty = all."""
    gains: tuple[float, ...] = ()
    """Step: fixed gain factors 1 + p (one per actuator) for every ON period instead of draws."""
    swap: tuple[str, ...] = ()
    """Step: pairs of actuators [a, b, c, d, ...] whose commands are exchanged while ON
    (a_eff = G P a). RWM's update assumes a positive-definite gain; a swap can break that."""
    offset_steps: int = ranged(0, 0, MAX_STEPS)
    """Agent steps OFF before the first ON period."""
    on_steps: int = ranged(2500, 1, MAX_STEPS)
    """Agent steps per ON period (lower end if on_steps_max is set)."""
    on_steps_max: int = ranged(0, 0, MAX_STEPS)
    """If > on_steps, each ON period's length is drawn uniformly from [on_steps, on_steps_max]."""
    off_steps: int = ranged(0, 0, MAX_STEPS)
    """Agent steps per OFF period; 0 = as long as the ON period before it."""
    cycles: int = ranged(0, 0, 1_000_000)
    """Number of ON periods; 0 = repeat forever."""
    rotation_deg: float = ranged(45.0, -180.0, 180.0)
    """Rotation: angle applied while ON, degrees (counter-clockwise)."""
    curl: float = ranged(10.0, -100.0, 100.0)
    """Curl: strength b of the force field f = b (-v_y, v_x), N s/m (positive: counter-clockwise
    of the velocity), while ON (point mass)."""
    clamp_steps: int = ranged(0, 0, MAX_STEPS)
    """Error clamp: agent steps at the start of each OFF period after an ON period in which the
    adaptation update sees zero error (error-clamp trials: retention of what was learned)."""
    drift_mean: float = ranged(0.0, -1.0, 1.0)
    """Drift: mean of p (e.g. -0.4: actuators weaker on average while they drift)."""
    drift_sigma: float = ranged(0.3, 0.0, 10.0)
    """Drift: stationary standard deviation of the filtered noise on p."""
    drift_tau_steps: float = ranged(500.0, 0.01, 1e9)
    """Drift: time constant of the noise's low-pass filter, agent steps (at least 0.01: the
    filter is then white noise already)."""
    drift_sin_amp: float = ranged(0.2, 0.0, 10.0)
    """Drift: amplitude of the sinusoid on p."""
    drift_sin_period_steps: float = ranged(4000.0, 1.0, 1e9)
    """Drift: period of the sinusoid, agent steps (at least one: the gains change once per
    agent step)."""
    gain_min: float = ranged(0.05, 0.0, 1.0)
    """Gains are kept at or above this factor (never zero or negative unless mode allows)."""

    def check(self) -> None:
        check_fields(self)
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
        if len(self.gains) > 64 or len(self.actuators) > 64 or len(self.swap) > 128:
            raise ValueError("gains, actuators and swap: accepted: at most 64 actuators")


@dataclass(frozen=True)
class RunConfig:
    steps: int = ranged(10000, 1, MAX_STEPS)
    """Default number of agent steps for `record` and `experiment`."""
    seed: int = ranged(0, 0, SEED_MAX)
    """Seed of the environment, the perturbation schedule and the controller's init."""
    theory: bool = False
    """Measure Theorem 1's constants every step (`theory/*` in recordings, a panel plot):
    one action Jacobian of F per step, off by default in the fast scenes."""
    density_pair: tuple[int, int] = (0, 1)
    """Observation indices of the trajectory-density heatmap's axes."""
    density_labels: tuple[str, ...] = ()
    """Names of the two density axes with units (e.g. ["x position (m)", "y position (m)"]);
    empty: `obs[i]` (or the latent's principal components)."""
    density_bins: int = ranged(48, 4, 1024)
    """Bins per axis of the trajectory-density heatmap."""
    density_extent: tuple[float, float, float, float] = ranged((-1.0, 1.0, -1.0, 1.0), -1e6, 1e6)
    """Heatmap range (x_min, x_max, y_min, y_max) of the two components (each within +-1e6:
    the bins' width must stay a finite number)."""
    density_every: int = ranged(500, 1, MAX_STEPS)
    """Agent steps between heatmap updates in recordings."""
    density_axes: Literal["obs", "latent-pca"] = "obs"
    """Heatmap axes: 'obs' (density_pair over density_extent) or 'latent-pca' (the latent's
    first two principal components, fitted on the first density_pca_steps steps; their range
    sets the extent)."""
    density_pca_steps: int = ranged(500, 3, 1_000_000)
    """Steps the latent-pca axes are fitted on (they are binned too, once fitted)."""
    serve_schedule: Literal["running", "stopped"] = "running"
    """`rwm-lab serve` only: 'running' starts the scene's perturbation schedule with the panel;
    'stopped' opens the panel with no perturbation and the schedule stopped (`Resume schedule` or
    `Run after-effect demo` starts it), so a class sees none before it is asked for. `record`,
    `experiment` and the studies always run the schedule."""

    def check(self) -> None:
        check_fields(self)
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
        if len(self.density_labels) not in (0, 2) or any(len(x) > 80 for x in self.density_labels):
            raise ValueError(
                f"density_labels={list(self.density_labels)}: accepted: [] or two names of at "
                "most 80 characters"
            )
        x0, x1, y0, y1 = self.density_extent
        if not (x0 < x1 and y0 < y1):
            raise ValueError(
                f"density_extent={list(self.density_extent)}: accepted: [x_min, x_max, y_min, y_max] "
                "with min < max"
            )


CONTROLLERS: tuple[str, ...] = typing.get_args(typing.get_type_hints(ControllerConfig)["name"])
"""The adaptive controllers, as `controller.name` declares them (the one list)."""
PERTURBATION_MODES: tuple[str, ...] = typing.get_args(
    typing.get_type_hints(PerturbationConfig)["mode"]
)
"""The perturbation modes, as `perturbation.mode` declares them (the one list)."""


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
