"""The Session: one scene's environment, agent, controller and perturbation, one step at a time.

A step reads in order: observe -> encode -> base action -> controller -> perturbation ->
physics -> latent error -> adaptation update -> StepRecord. `rwm_lab.sim.run.run` is the only
loop that steps a Session; sinks (recorder, panel, statistics) consume the records.

The episode-end rule, decided here once for every caller (record, panel, studies all step
through `rwm_lab.sim.run.run`): the environment is reset and the episode counters restart; the
controllers keep what they learned (the adapted weights, the Jacobian law's a_c: under a
persistent perturbation that is the point), and only their transient state (the update window,
a pending batch, the proportional law's last a_c) is cleared, through the transition's
`boundary` flag. Nothing else happens at an episode end.

Every controller is used through `BoundedController` (bounded by construction: a_c within what
the executed action can use, anti-windup, a divergence guard). A guard event (a non-finite or
runaway correction, a non-finite latent error, a diverged simulation) restores the controller's
last good state, never zeros; `Session.resets` and `StepRecord.resets` count them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from rwm_lab.agents.registry import build_agent
from rwm_lab.config.scene import ControllerConfig, Scene
from rwm_lab.core.controllers import (
    BoundedController,
    Controller,
    IdentifyController,
    JacobianController,
    NoController,
    OracleController,
    RWMConfig,
    RWMController,
    Transition,
)
from rwm_lab.core.dynamics import dynamics_adapter
from rwm_lab.core.metrics import Reach
from rwm_lab.core.perturb import Perturbation, PerturbationState
from rwm_lab.envs import SimulationDiverged
from rwm_lab.envs.perturbed import PerturbedEnv
from rwm_lab.envs.push import Push, PushSummary, finite_point, to_local
from rwm_lab.envs.registry import build_env
from rwm_lab.sim.commands import COMMANDS, CONTROLLERS, PERTURBATION_MODES

__all__ = ["CONTROLLERS", "PERTURBATION_MODES", "Session", "StepRecord", "build_controller"]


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
    """Executed action clip(a0, -b, b) + a_c (a_c keeps it within the hard bound b)."""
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
    resets: int = 0
    """Divergence-guard events of the session's controllers so far (a running count)."""
    z_next: np.ndarray | None = None
    """The observed latent z_{t+1} that F's prediction `zhat` is compared with."""
    theory: dict = field(default_factory=dict)
    """Theorem 1's gauge at this step, when a `TheorySink` (`run.theory`) filled it in."""
    clamp: bool = False
    """An error-clamp step: the adaptation update saw zero error."""
    state: np.ndarray | None = None
    """The env's physics state after the step (`env.get_state()`: dm_control qpos then qvel,
    the point mass x, y, vx, vy), before an episode end resets it; what replay draws."""
    push_force: np.ndarray | None = None
    """N (world x, y, z): the push with the mouse held over this step, None when none."""
    push: PushSummary | None = None
    """A push that ended before this step (its body, duration and force), once."""


def build_controller(
    name: str, cfg: ControllerConfig, agent, seed: int, bound: float, perturbation_now=None
) -> BoundedController:
    """The named controller, bounded by construction for the action bound `bound`
    (`perturbation_now`: the oracle's view of the perturbation in force)."""
    inner = _inner_controller(name, cfg, agent, seed, bound, perturbation_now)
    return BoundedController(inner, bound, cfg.guard)


def _inner_controller(
    name: str, cfg: ControllerConfig, agent, seed: int, bound: float, perturbation_now=None
) -> Controller:
    if name == "none":
        return NoController(agent.action_dim)
    if name == "identify":
        return IdentifyController(
            agent.action_dim,
            bound,
            cfg.identify_forgetting,
            cfg.identify_ridge,
            cfg.identify_gain_floor,
        )
    if name == "oracle":
        if perturbation_now is None:
            raise ValueError("the oracle controller needs the session's perturbation")
        return OracleController(agent.action_dim, bound, perturbation_now)
    if name == "jacobian":
        return JacobianController(
            agent.action_dim, cfg.eta, cfg.jacobian_mode, cfg.jacobian_leak, cfg.damping
        )
    if name == "rwm":
        rwm = rwm_config(cfg, agent.latent_dim, agent.action_dim, seed)
        return RWMController(rwm_input_norm(rwm, cfg, agent), agent.next)
    raise ValueError(f"unknown controller {name!r}; accepted: {', '.join(CONTROLLERS)}")


def rwm_config(cfg: ControllerConfig, latent_dim: int, action_dim: int, seed: int) -> RWMConfig:
    """pi_c's `RWMConfig` from a scene's `[controller]` (the fields both name alike)."""
    shared = {f.name for f in dataclasses.fields(RWMConfig)} & {
        f.name for f in dataclasses.fields(ControllerConfig)
    }
    values = {k: getattr(cfg, k) for k in shared if k not in ("latent_dim", "action_dim", "seed")}
    return RWMConfig(latent_dim=latent_dim, action_dim=action_dim, seed=seed, **values)


def rwm_input_norm(rwm: RWMConfig, cfg: ControllerConfig, agent) -> RWMConfig:
    """`rwm` with pi_c's input standardised by the agent's latent statistics when the scene's
    `controller.input_norm` is "standardise" (an agent without them: a one-line error)."""
    if cfg.input_norm == "none":
        return rwm
    stats = getattr(agent, "latent_stats", None)
    if stats is None:
        raise ValueError(
            f"controller.input_norm={cfg.input_norm!r} needs the agent's latent statistics, "
            f"which {type(agent).__name__} does not keep; accepted here: 'none'"
        )
    mean, std = (tuple(float(x) for x in v) for v in stats)
    return dataclasses.replace(rwm, input_mean=mean, input_std=std)


class Session:
    """Runs one scene step by step. Not thread-safe: other threads queue commands."""

    def __init__(
        self,
        scene: Scene,
        controller: str | None = None,
        perturbation: str | None = None,
        seed: int | None = None,
        agent=None,
    ):
        if seed is not None:
            scene = scene.replace("run", seed=seed)
        if perturbation not in (None, "scene"):
            scene = scene.replace("perturbation", mode=perturbation)
        self.scene = scene
        self.seed = scene.run.seed
        torch.manual_seed(self.seed)
        self.env = build_env(scene, self.seed)
        self.agent = agent if agent is not None else build_agent(scene, self.env)
        self.dynamics = dynamics_adapter(
            self.agent.next, self.agent.fast_dynamics(), self.agent.action_jacobian
        )
        self.perturbation = Perturbation(scene.perturbation, self.env.actuator_names, self.seed)
        self.body = PerturbedEnv(self.env, self.perturbation)
        self._get_state = getattr(self.env, "get_state", None)
        """The env as every step executes on it: the action through the perturbation."""
        self._drift_base = (
            scene.perturbation.drift_tau_steps,
            scene.perturbation.drift_sin_period_steps,
        )
        self._controllers: dict[str, BoundedController] = {}
        self.guard_storm: tuple[int, int] | None = None
        """(events, steps) that pause adaptation (`BoundedController.storm`); the panel's."""
        self.controller = self._get_controller(controller or scene.controller.name)
        self.rng = np.random.default_rng([self.seed, 99])
        """Draws of the panel's injected perturbations."""
        self.messages: list[str] = []
        self.step_count = 0
        self.sim_time = 0.0
        self.episode = 0
        self.episode_step = 0
        self.episode_return = 0.0
        self.obs = self.env.reset(seed=self.seed)
        self._pert: PerturbationState | None = None
        """The perturbation in force at the step being made (set before the controller acts)."""
        self._encoded: tuple[np.ndarray, torch.Tensor] | None = None
        """(observation, its latent) of the last step's z_{t+1}: encoded once, used twice."""
        self.push: Push | None = None
        """The push with the mouse in progress (`start_push` ... `end_push`), or None."""
        self._push_done: PushSummary | None = None

    # ---- commands ------------------------------------------------------------------------------
    def apply(self, command: str, /, **kwargs) -> None:
        """Validate and apply a command of `COMMANDS` now (the loop's thread only; other threads
        queue theirs in a `rwm_lab.sim.commands.CommandQueue`). ValueError if it is invalid."""
        COMMANDS.check(self, command, kwargs)
        COMMANDS[command].apply(self, **kwargs)

    # ---- state changes (loop thread only) --------------------------------------------------
    def _get_controller(self, name: str) -> BoundedController:
        if name not in self._controllers:
            self._controllers[name] = build_controller(
                name,
                self.scene.controller,
                self.agent,
                self.seed,
                self.env.action_bound,
                lambda: self._pert,
            )
            self._controllers[name].storm = self.guard_storm
        return self._controllers[name]

    @property
    def resets(self) -> int:
        """Divergence-guard events of all this session's controllers so far."""
        return sum(c.resets for c in self._controllers.values())

    def set_controller(self, name: str) -> None:
        """Switch controller; an adaptive controller keeps what it learned until reset."""
        self.controller = self._get_controller(name)

    def reset_controller(self) -> None:
        for c in self._controllers.values():
            c.reset()

    def set_guard_storm(self, storm: tuple[int, int] | None) -> None:
        """Pause adaptation after `storm` = (events, steps) guard events (None: never)."""
        self.guard_storm = storm
        for c in self._controllers.values():
            c.storm = storm

    def set_lr(self, lr: float) -> None:
        rwm = self._get_controller("rwm")
        rwm.set_lr(lr)

    def set_perturbation_mode(self, mode: str) -> None:
        """Switch the schedule's mode; cycle bounds and the drift's state carry on."""
        self.scene = self.scene.replace("perturbation", mode=mode)
        self.perturbation.reconfigure(self.scene.perturbation)

    def set_drift_speed(self, factor: float) -> None:
        """Scale how fast the drift moves (relative to the scene's), keeping its state."""
        base = self._drift_base
        self.scene = self.scene.replace(
            "perturbation",
            drift_tau_steps=base[0] / factor,
            drift_sin_period_steps=base[1] / factor,
        )
        self.perturbation.reconfigure(self.scene.perturbation)

    def start_push(self, body: int, point, target) -> None:
        """Grab `body` at world `point` and pull it towards world `target` (a damped spring,
        `rwm_lab.envs.push`) at every step until `end_push`; a push in progress ends first."""
        model, data = self.env.model, self.env.data
        if not isinstance(body, int) or not 0 < body < model.nbody:
            raise ValueError(f"body={body!r}; accepted: a moving body, 1 to {model.nbody - 1}")
        self.end_push()
        local = to_local(data, body, finite_point(point, "point"))
        name = model.body(body).name or f"body{body}"
        target = finite_point(target, "target")
        self.push = Push(body, name, local, target, self.step_count, self.sim_time)

    def move_push(self, target) -> None:
        """The pointer moved: the push pulls towards world `target` from now on."""
        if self.push is not None:
            self.push.target = finite_point(target, "target")

    def end_push(self) -> None:
        """Release the push in progress (its summary goes with the next step's record)."""
        push, self.push = self.push, None
        self.env.clear_forces()
        if push is not None and push.forces:
            self._push_done = push.summary(self.env.control_dt)

    def _push_force(self) -> np.ndarray | None:
        """Set the push's force for the coming step; None without a push."""
        if self.push is None:
            return None
        try:
            force, point = self.push.force(self.env.model, self.env.data)
            self.env.apply_force(self.push.body, force, point)
        except ValueError as exc:
            self.messages.append(str(exc))
            self.end_push()
            return None
        return force

    def reset_episode(self) -> None:
        self.obs = self.env.reset()
        self.episode += 1
        self.episode_step = 0
        self.episode_return = 0.0

    # ---- the step ---------------------------------------------------------------------------
    def step(self) -> StepRecord:
        # A diverging controller overflows in NumPy; the guards below report it as a message and
        # reset the controller, so NumPy's own warnings would only repeat it on stderr.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return self._step()

    def _step(self) -> StepRecord:
        agent, env = self.agent, self.env
        obs = self.obs
        with torch.no_grad():
            obs_t = torch.from_numpy(obs)
            cached = self._encoded
            z = cached[1] if cached is not None and cached[0] is obs else agent.encode(obs_t)
            a0 = agent.base_action(obs_t, z)
        # the perturbation in force does not depend on the action: drawn first, so that the
        # oracle controller (told it) acts on this step's
        self._pert = pert = self.perturbation.state(self.step_count)
        ac = self.controller.act(z, a0)  # within the usable range, guarded
        events: list[str] = []
        if self.controller.event is not None:
            self._guard_event(self.controller.event, events, restore=False)
        bound = env.action_bound
        # a_c corrects the base action as executed (a0 clipped to the bound); the outer clamp
        # only guards rounding, since a_c lies in usable_range(a0, bound)
        action = np.clip(np.clip(a0.numpy(), -bound, bound) + ac.numpy(), -bound, bound)
        pushed = self._push_force()
        try:  # the state drawn above, so the step applies what the oracle was told
            obs_next, reward, done, info = self.body.step(action, pert)
        except SimulationDiverged as exc:
            return self._diverged(exc, obs, z, a0, ac, action, self.body.effective_action, pert)
        effective = self.body.effective_action
        agent.observe(obs, action, reward, obs_next, done)  # the online baseline learns here
        model_obs = info.get("model_obs", obs_next)
        with torch.no_grad():
            z_next = agent.encode(torch.from_numpy(model_obs))
        # The next step starts from obs_next: its latent is this one, unless F was asked to
        # predict another observation (the point mass's old goal).
        self._encoded = (obs_next, z_next) if model_obs is obs_next else None
        c = self.controller
        zhat, grad, jac = self.dynamics.evaluate(z, a0, z_next, c.needs_grad, c.needs_jacobian)
        e = z_next.numpy() - zhat.numpy()  # NumPy: torch's dispatch costs more at this size
        error = torch.from_numpy(e)
        latent_error = float(np.dot(e, e)) / e.size
        if not np.isfinite(latent_error):
            self._guard_event("non-finite latent error", events)
        elif "controller_reset" not in events:
            boundary = bool(done or info.get("boundary", False))
            seen = z_next
            if pert.clamp:  # error-clamp trial: the update sees zero error
                seen, error = zhat, torch.zeros_like(error)
                grad = None if grad is None else torch.zeros_like(grad)
            self.controller.update(Transition(z, a0, seen, grad, jac, error, boundary))
        record = self._record(
            obs, z, a0, ac, action, effective, pert, zhat, latent_error, reward, done, info, events
        )
        record.z_next = z_next.numpy()
        record.push_force, record.push, self._push_done = pushed, self._push_done, None
        self.obs = obs_next
        self._after_step(record, info)
        return record

    def _record(
        self,
        obs,
        z,
        a0,
        ac,
        action,
        effective,
        pert: PerturbationState,
        zhat,
        latent_error,
        reward,
        done,
        info,
        events,
    ) -> StepRecord:
        task = self.env.task_values()
        if "fell" in task and done:
            events.append("fell" if task["fell"] else "stood")
        self.episode_return += reward
        return StepRecord(
            step=self.step_count,
            sim_time=self.sim_time + self.env.control_dt,
            episode=self.episode,
            episode_step=self.episode_step,
            obs=obs,
            z=z.numpy(),
            a0=a0.numpy(),
            ac=ac.numpy().copy(),
            action=action,
            effective_action=effective,
            gains=pert.gains.copy(),
            angle_deg=pert.angle_deg,
            perturbation_on=pert.on,
            cycle=pert.cycle,
            clamp=pert.clamp,
            zhat=zhat.numpy(),
            latent_error=latent_error,
            reward=float(reward),
            controller=self.controller.name,
            done=bool(done),
            episode_return=self.episode_return if done else None,
            reach=info.get("reach"),
            task=task,
            events=tuple(events),
            resets=self.resets,
            state=self._get_state() if self._get_state is not None else None,
        )

    def _guard_event(self, reason: str, events: list[str], restore: bool = True) -> None:
        """A divergence-guard event: said, marked on the step, the last good state restored
        (`restore=False`: the controller's own guard did that already)."""
        c = self.controller
        if restore:
            c.restore(reason)
        events.append("controller_reset")
        if c.paused and c.paused_events:  # paused already: counted in `resets`, not said again
            return
        self.messages.append(
            f"{c.name}: {reason}; divergence guard restored the last good "
            f"controller state (event {self.resets})"
        )
        if c.paused:
            self.messages.append(
                f"{c.name}: {c.paused}: adaptation paused, the controller acts from its last "
                "good state and learns nothing (Reset controller, or a lower RWM learning "
                "rate, resumes it)"
            )

    def _after_step(self, record: StepRecord, info: dict) -> None:
        self.step_count += 1
        self.sim_time += self.env.control_dt
        self.episode_step += 1
        if record.done:
            self.reset_episode()

    def _diverged(self, exc, obs, z, a0, ac, action, effective, pert) -> StepRecord:
        """A NaN from the simulation: report it, reset the episode, restore the controller's
        last good state (a guard event)."""
        self.messages.append(str(exc))
        self.controller.restore("the simulation diverged")
        nan = np.full_like(z.numpy(), np.nan)
        record = StepRecord(
            step=self.step_count,
            sim_time=self.sim_time,
            episode=self.episode,
            episode_step=self.episode_step,
            obs=obs,
            z=z.numpy(),
            a0=a0.numpy(),
            ac=ac.numpy().copy(),
            action=action,
            effective_action=effective,
            gains=pert.gains.copy(),
            angle_deg=pert.angle_deg,
            perturbation_on=pert.on,
            cycle=pert.cycle,
            zhat=nan,
            latent_error=float("nan"),
            reward=0.0,
            controller=self.controller.name,
            done=True,
            episode_return=self.episode_return,
            events=("diverged",),
            resets=self.resets,
            state=self._get_state() if self._get_state is not None else None,
        )
        self.step_count += 1
        self.reset_episode()
        return record
