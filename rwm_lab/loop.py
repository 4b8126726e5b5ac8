"""The simulation loop: a Session runs one scene; each agent step yields a StepRecord.

The step reads in order: observe -> encode -> base action -> controller -> perturbation ->
physics -> latent error -> adaptation update -> StepRecord. Sinks (recorder, panel, metrics)
consume records; with no sink the loop runs at full speed. Other threads (the live panel) never
touch the session directly: they `submit` commands, which the loop applies between steps.
"""

from __future__ import annotations

import queue
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch

from rwm_lab.envs import SimulationDiverged
from rwm_lab.fastmlp import fast_dynamics
from rwm_lab.metrics import Reach, ReachTracker
from rwm_lab.perturb import Perturbation, PerturbationState, apply_perturbation
from rwm_lab.rwm import Controller, JacobianController, NoController, RWMController, Transition
from rwm_lab.scene import ControllerConfig, Scene

CONTROLLERS = ("none", "rwm", "jacobian")
PERTURBATION_MODES = ("off", "step", "drift", "rotation")


@dataclass
class StepRecord:
    step: int
    """Agent steps since the session started."""
    sim_time: float
    """Simulated seconds since the session started."""
    episode: int
    episode_step: int
    obs: np.ndarray
    z: np.ndarray
    a0: np.ndarray
    ac: np.ndarray
    action: np.ndarray
    """Executed action a0 + a_c, clipped to the hard bound."""
    effective_action: np.ndarray
    """What the actuators received after the perturbation."""
    gains: np.ndarray
    angle_deg: float
    perturbation_on: bool
    cycle: int
    zhat: np.ndarray
    latent_error: float
    """Mean over latent dimensions of (z_{t+1} - F(z_t, a0))^2."""
    reward: float
    """Task reward summed over the agent step's action repeats (no training cost)."""
    controller: str
    done: bool = False
    episode_return: float | None = None
    reach: Reach | None = None
    task: dict = field(default_factory=dict)
    """Task-specific values (point mass: position, target; humanoid: head_height)."""
    events: tuple[str, ...] = ()


class Sink(Protocol):
    def __call__(self, record: StepRecord) -> None: ...


def build_env(scene: Scene, seed: int):
    """The scene's environment."""
    cfg = scene.env
    if cfg.kind == "pointmass":
        from rwm_lab.envs.pointmass import PointMassReach

        return PointMassReach(cfg.trial_steps, cfg.target_radius, cfg.action_bound,
                              cfg.episode_steps, seed=seed)
    from rwm_lab.envs.dmc import DMCEnv

    initial_state = None
    if cfg.initial_state == "standing":
        from rwm_lab.agents.lqr import standing_initial_state as initial_state
    return DMCEnv(cfg.domain, cfg.task, cfg.action_repeat, cfg.action_bound, seed=seed,
                  obs_mode=cfg.obs_mode, initial_state=initial_state, fall_height=cfg.fall_height)


def build_agent(scene: Scene, env):
    """The scene's frozen parts: encoder, base policy, latent dynamics."""
    cfg = scene.agent
    if cfg.kind == "pd":
        from rwm_lab.agents.pointmass import PointMassAgent

        return PointMassAgent(cfg.kp, cfg.kd, cfg.fit_steps, scene.run.seed,
                              scene.env.trial_steps, scene.env.target_radius)
    if cfg.kind == "tdmpc2":
        path = load_checked_path(scene)
        from rwm_lab.agents.tdmpc2 import TDMPC2Agent

        try:
            return TDMPC2Agent.load(path)
        except Exception as exc:  # any failure to parse the file is the checkpoint's fault
            raise CheckpointError(
                f"scene {scene.name!r}: checkpoint {str(path)!r} cannot be read "
                f"({type(exc).__name__}: {exc}); re-export it or point agent.checkpoint elsewhere"
            ) from exc
    if cfg.kind == "sac":
        from rwm_lab.agents.sac import load_sac_agent

        return load_sac_agent(scene, env)
    from rwm_lab.agents.lqr import load_lqr_agent

    return load_lqr_agent(scene, env)


class CheckpointError(ValueError):
    """A checkpoint is missing or cannot be read."""


def load_checked_path(scene: Scene):
    path = scene.checkpoint_path()
    if not path.is_file():
        raise CheckpointError(
            f"scene {scene.name!r}: checkpoint {str(path)!r} does not exist; "
            "train it (rwm-lab train ...) or set agent.checkpoint to an existing file"
        )
    return path


def fd_action_jacobian(next_fn, z: torch.Tensor, a0: torch.Tensor, h: float = 1e-2):
    """(D, A) dF/da at (z, a0) by central differences in one batched forward of 2A rows
    (~1e-4 relative error on the walker's F; one forward instead of A backward passes)."""
    n = a0.shape[-1]
    eye = torch.eye(n, dtype=a0.dtype) * h
    with torch.no_grad():
        out = next_fn(z.expand(2 * n, -1), torch.cat([a0 + eye, a0 - eye]))
    return ((out[:n] - out[n:]) / (2 * h)).T


def build_controller(name: str, cfg: ControllerConfig, agent, seed: int) -> Controller:
    if name == "none":
        return NoController(agent.action_dim)
    if name == "jacobian":
        return JacobianController(agent.action_dim, cfg.eta, cfg.jacobian_mode, cfg.jacobian_leak,
                                  cfg.damping)
    if name == "rwm":
        return RWMController(agent.latent_dim, agent.action_dim, agent.next, cfg.hidden, cfg.lr,
                             cfg.optimizer, cfg.horizon, cfg.rho, cfg.leak, cfg.init_gain,
                             cfg.update_every, seed=seed, precondition=cfg.precondition,
                             damping=cfg.damping)
    raise ValueError(f"unknown controller {name!r}; accepted: {', '.join(CONTROLLERS)}")


class Session:
    """Runs one scene step by step. Not thread-safe: other threads use `submit`."""

    def __init__(self, scene: Scene, controller: str | None = None,
                 perturbation: str | None = None, seed: int | None = None, agent=None):
        torch.set_flush_denormal(True)  # Adam's moments decay into denormals when the error is ~0
        torch.set_num_threads(1)  # per-step networks are tiny: more threads only add contention
        if seed is not None:
            scene = scene.replace("run", seed=seed)
        if perturbation not in (None, "scene"):
            scene = scene.replace("perturbation", mode=perturbation)
        self.scene = scene
        self.seed = scene.run.seed
        torch.manual_seed(self.seed)
        self.env = build_env(scene, self.seed)
        self.agent = agent if agent is not None else build_agent(scene, self.env)
        self._fast_F = fast_dynamics(self.agent)  # F and g = dL/da0 in NumPy, where it can
        self.perturbation = Perturbation(scene.perturbation, self.env.actuator_names, self.seed)
        self._drift_base = (scene.perturbation.drift_tau_steps,
                            scene.perturbation.drift_sin_period_steps)
        self._controllers: dict[str, Controller] = {}
        self.controller = self._get_controller(controller or scene.controller.name)
        self._rng = np.random.default_rng([self.seed, 99])
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self.messages: list[str] = []
        self.step_count = 0
        self.sim_time = 0.0
        self.episode = 0
        self.episode_step = 0
        self.episode_return = 0.0
        self.reaches = ReachTracker()
        self.obs = self.env.reset(seed=self.seed)
        self._maybe_begin_reach()

    # ---- commands (thread-safe entry point) ------------------------------------------------
    def submit(self, command: str, /, **kwargs) -> None:
        """Queue a command for the loop; raises ValueError at once if it cannot be valid."""
        if command not in COMMANDS:
            raise ValueError(f"unknown command {command!r}; accepted: {', '.join(COMMANDS)}")
        try:
            COMMANDS[command].validate(self, **kwargs)
        except TypeError as exc:  # wrong or missing keyword
            raise ValueError(f"{command}: {exc}") from None
        self._commands.put((command, kwargs))

    def apply_commands(self) -> None:
        """Apply queued commands; a failing command is reported in `messages`, never raised."""
        while True:
            try:
                name, kwargs = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                COMMANDS[name].apply(self, **kwargs)
            except (ValueError, RuntimeError) as exc:
                self.messages.append(f"{name}: {exc}")

    # ---- state changes (loop thread only) --------------------------------------------------
    def _get_controller(self, name: str) -> Controller:
        if name not in self._controllers:
            self._controllers[name] = build_controller(name, self.scene.controller, self.agent,
                                                       self.seed)
        return self._controllers[name]

    def set_controller(self, name: str) -> None:
        """Switch controller; an adaptive controller keeps what it learned until reset."""
        self.controller = self._get_controller(name)

    def reset_controller(self) -> None:
        for c in self._controllers.values():
            c.reset()

    def set_lr(self, lr: float) -> None:
        rwm = self._get_controller("rwm")
        rwm.set_lr(lr)

    def set_perturbation_mode(self, mode: str) -> None:
        """Switch the schedule's mode; cycle bounds and the drift's state carry on."""
        self.scene = self.scene.replace("perturbation", mode=mode)
        self.perturbation.config = self.scene.perturbation

    def set_drift_speed(self, factor: float) -> None:
        """Scale how fast the drift moves (relative to the scene's), keeping its state."""
        base = self._drift_base
        self.scene = self.scene.replace("perturbation", drift_tau_steps=base[0] / factor,
                                        drift_sin_period_steps=base[1] / factor)
        self.perturbation.config = self.scene.perturbation

    def reset_episode(self) -> None:
        self.obs = self.env.reset()
        self.episode += 1
        self.episode_step = 0
        self.episode_return = 0.0
        self._maybe_begin_reach()

    # ---- the step ---------------------------------------------------------------------------
    def step(self) -> StepRecord:
        # A diverging controller overflows in NumPy; the guards below report it as a message and
        # reset the controller, so NumPy's own warnings would only repeat it on stderr.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return self._step()

    def _step(self) -> StepRecord:
        self.apply_commands()
        agent, env = self.agent, self.env
        obs = self.obs
        with torch.no_grad():
            obs_t = torch.from_numpy(obs)
            z = agent.encode(obs_t)
            a0 = agent.base_action(obs_t, z)
        ac = self.controller.act(z)
        events: list[str] = []
        if not np.isfinite(ac.numpy()).all():  # never hand a NaN to the physics
            self.messages.append(f"{self.controller.name}: non-finite correction a_c; "
                                 "controller reset, a_c = 0 for this step")
            self.controller.reset()
            ac = torch.zeros_like(a0)
            events.append("controller_reset")
        bound = env.action_bound
        action = torch.clamp(a0 + ac, -bound, bound).numpy()
        pert = self.perturbation.state(self.step_count)
        effective = apply_perturbation(action, pert)
        try:
            obs_next, reward, done, info = env.step(effective)
        except SimulationDiverged as exc:
            return self._diverged(exc, obs, z, a0, ac, action, effective, pert)
        learn = getattr(agent, "observe", None)  # an agent that keeps learning (online baseline)
        if learn is not None:
            learn(obs, action, reward, obs_next, done)
        model_obs = info.get("model_obs", obs_next)
        with torch.no_grad():
            z_next = agent.encode(torch.from_numpy(model_obs))
        zhat, grad, jac = self._predict(z, a0, z_next)
        error = z_next - zhat
        e = error.numpy()
        latent_error = float(np.dot(e, e)) / e.size
        if not np.isfinite(latent_error):
            self.messages.append("non-finite latent error: controller reset")
            self.controller.reset()
            events.append("controller_reset")
        elif "controller_reset" not in events:
            boundary = bool(done or info.get("boundary", False))
            self.controller.update(Transition(z, a0, z_next, grad, jac, error, boundary))
        record = self._record(obs, z, a0, ac, action, effective, pert, zhat, latent_error,
                              reward, done, info, events)
        self.obs = obs_next
        self._after_step(record, info)
        return record

    def _predict(self, z, a0, z_next):
        """zhat = F(z, a0) and, when the controller needs them, g = dL/da0 and dF/da."""
        c = self.controller
        fast = self._fast_F
        if fast is not None and not c.needs_jacobian:  # one forward (+ one VJP), no autograd
            zhat = fast.predict(z, a0)
            return zhat, (fast.action_grad(z_next) if c.needs_grad else None), None
        if not (c.needs_grad or c.needs_jacobian):
            with torch.no_grad():
                return self.agent.next(z, a0), None, None
        J = getattr(self.agent, "action_jacobian", None)
        if J is not None:  # linear F: closed form, no autograd
            with torch.no_grad():
                zhat = self.agent.next(z, a0)
                grad = 2.0 * (zhat - z_next) @ J if c.needs_grad else None
            return zhat, grad, J
        if c.needs_jacobian:  # g from the same Jacobian: 2 (zhat - z') J, no autograd
            with torch.no_grad():
                if fast is not None:  # exact, forward mode in NumPy
                    zhat = fast.predict(z, a0)
                    jac = fast.action_jacobian()
                else:
                    zhat = self.agent.next(z, a0)
                    jac = fd_action_jacobian(self.agent.next, z, a0)
                grad = 2.0 * (zhat - z_next) @ jac if c.needs_grad else None
            return zhat, grad, jac
        a = a0.detach().requires_grad_(True)  # g through a torch F
        with torch.enable_grad():
            zhat = self.agent.next(z, a)
            (grad,) = torch.autograd.grad(((zhat - z_next) ** 2).sum(), a)
        return zhat.detach(), grad, None

    def _record(self, obs, z, a0, ac, action, effective, pert: PerturbationState, zhat,
                latent_error, reward, done, info, events) -> StepRecord:
        task = {}
        task_values = getattr(self.env, "task_values", None)
        if task_values is not None:
            task = task_values()
            if "fell" in task and done:
                events.append("fell" if task["fell"] else "stood")
        elif hasattr(self.env, "position"):
            task = {"position": self.env.position, "target": self.env.target.copy()}
        self.episode_return += reward
        return StepRecord(
            step=self.step_count, sim_time=self.sim_time + self.env.control_dt,
            episode=self.episode, episode_step=self.episode_step, obs=obs,
            z=z.numpy(), a0=a0.numpy(), ac=ac.numpy().copy(), action=action,
            effective_action=effective, gains=pert.gains.copy(), angle_deg=pert.angle_deg,
            perturbation_on=pert.on, cycle=pert.cycle, zhat=zhat.numpy(),
            latent_error=latent_error, reward=float(reward), controller=self.controller.name,
            done=bool(done), episode_return=self.episode_return if done else None, task=task,
            events=tuple(events),
        )

    def _after_step(self, record: StepRecord, info: dict) -> None:
        self.step_count += 1
        self.sim_time += self.env.control_dt
        self.episode_step += 1
        if hasattr(self.env, "position"):
            self.reaches.observe(self.env.position, self.obs[2:4])
            if info.get("reach_end"):
                record.reach = self.reaches.end(self.env.position)
        if record.done:
            self.reset_episode()
        elif info.get("reach_start"):
            self._maybe_begin_reach()

    def _maybe_begin_reach(self) -> None:
        env = self.env
        if hasattr(env, "reaching_out") and env.reaching_out:
            self.reaches.begin(env.position, env.target, env.target_index)

    def _diverged(self, exc, obs, z, a0, ac, action, effective, pert) -> StepRecord:
        """A NaN from the simulation: report it, reset the episode and the controllers."""
        self.messages.append(str(exc))
        self.reset_controller()
        nan = np.full_like(z.numpy(), np.nan)
        record = StepRecord(
            step=self.step_count, sim_time=self.sim_time, episode=self.episode,
            episode_step=self.episode_step, obs=obs, z=z.numpy(), a0=a0.numpy(),
            ac=ac.numpy().copy(), action=action, effective_action=effective,
            gains=pert.gains.copy(), angle_deg=pert.angle_deg, perturbation_on=pert.on,
            cycle=pert.cycle, zhat=nan, latent_error=float("nan"), reward=0.0,
            controller=self.controller.name, done=True, episode_return=self.episode_return,
            events=("diverged",),
        )
        self.step_count += 1
        self.reset_episode()
        return record

    def run(self, steps: int, sinks: Iterable[Sink] = (),
            should_stop: Callable[[], bool] | None = None) -> int:
        """Run `steps` agent steps feeding every record to `sinks`; returns steps done."""
        sinks = tuple(sinks)
        for i in range(steps):
            if should_stop is not None and should_stop():
                return i
            record = self.step()
            for sink in sinks:
                sink(record)
        return steps


# ---- the command table: validation happens in the caller's thread, application in the loop's --
@dataclass(frozen=True)
class Command:
    apply: Callable[..., None]
    validate: Callable[..., None]


def _no_check(session, **kwargs) -> None:
    pass


def _check_choice(key: str, choices: tuple[str, ...]):
    def check(session, **kwargs) -> None:
        if kwargs.get(key) not in choices:
            raise ValueError(f"{key}={kwargs.get(key)!r}; accepted: {', '.join(choices)}")
    return check


def _check_number(key: str, low: float, high: float):
    def check(session, **kwargs) -> None:
        v = kwargs.get(key)
        if not isinstance(v, int | float) or not np.isfinite(v) or not low <= v <= high:
            raise ValueError(f"{key}={v!r}; accepted: a number in [{low}, {high}]")
    return check


def _check_gains(session, gains=None) -> None:
    n = len(session.env.actuator_names)
    try:
        g = np.asarray(gains, dtype=np.float64)
    except (TypeError, ValueError):
        g = np.zeros(0)
    if g.shape != (n,) or not np.all(np.isfinite(g)) or g.min() < 0 or g.max() > 5:
        raise ValueError(f"gains={gains!r}; accepted: {n} gain factors in [0, 5]")


def _inject(session: Session, magnitude: float) -> None:
    mode = session.scene.perturbation.mode
    if mode == "rotation":
        session.perturbation.set_manual(angle_deg=magnitude)
    else:
        session.perturbation.inject(magnitude, session._rng)


COMMANDS: dict[str, Command] = {
    "set_controller": Command(lambda s, name: s.set_controller(name),
                              _check_choice("name", CONTROLLERS)),
    "reset_controller": Command(lambda s: s.reset_controller(), _no_check),
    "set_lr": Command(lambda s, lr: s.set_lr(lr), _check_number("lr", 1e-6, 10.0)),
    "set_drift_speed": Command(lambda s, factor: s.set_drift_speed(factor),
                               _check_number("factor", 0.01, 100.0)),
    "set_perturbation_mode": Command(lambda s, mode: s.set_perturbation_mode(mode),
                                     _check_choice("mode", PERTURBATION_MODES)),
    "inject_perturbation": Command(_inject, _check_number("magnitude", -180.0, 180.0)),
    "remove_perturbation": Command(lambda s: s.perturbation.clear_manual(), _no_check),
    "set_gains": Command(lambda s, gains: s.perturbation.set_manual(gains=gains), _check_gains),
    "set_rotation": Command(lambda s, angle_deg: s.perturbation.set_manual(angle_deg=angle_deg),
                            _check_number("angle_deg", -180.0, 180.0)),
    "reset_episode": Command(lambda s: s.reset_episode(), _no_check),
}
