"""The command table (what the panel may ask of a session) and the one queue that carries it.

Commands are validated in the caller's thread, at once, so a bad value from the panel is refused
with a message before it is queued; they are applied by the loop's thread between steps.
`CommandQueue` carries them, and also plain calls (the panel runner's own play, pause, speed and
session swaps), so everything another thread asks for happens in order, in one place.
"""

from __future__ import annotations

import math
import queue
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rwm_lab.config.scene import ControllerConfig, field_range
from rwm_lab.config.sections import CONTROLLERS, PERTURBATION_MODES
from rwm_lab.envs.push import finite_point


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
        if not isinstance(v, int | float) or not math.isfinite(v) or not low <= v <= high:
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


def inject_range(config, magnitude: float) -> tuple[float, float]:
    """The range of p an `inject_perturbation(magnitude)` draws from in a gain mode: the
    scene's own damaging range [gain_low, gain_high] scaled so that its larger end (in absolute
    value) is `magnitude`; `magnitude = gain_span(config)` is the scene's range itself (the
    paper's default U[-0.5, 0.5] at 0.5; humanoid-stand's U[-0.8, -0.3] at 0.8)."""
    span = gain_span(config)
    if span <= 0.0:
        return -magnitude, magnitude
    k = magnitude / span
    return config.gain_low * k, config.gain_high * k


def gain_span(config) -> float:
    """max(|gain_low|, |gain_high|): the default magnitude of an injected gain step."""
    return max(abs(config.gain_low), abs(config.gain_high))


def _inject(session, magnitude: float) -> None:
    cfg = session.scene.perturbation
    if cfg.mode == "rotation":
        session.perturbation.set_manual(angle_deg=magnitude)
    elif cfg.mode == "curl":
        session.perturbation.set_manual(curl=magnitude)
    else:
        session.perturbation.inject_range(*inject_range(cfg, magnitude), session.rng)


def _check_mode(session, mode=None) -> None:
    _check_choice("mode", PERTURBATION_MODES)(session, mode=mode)
    if mode == "curl" and not hasattr(session.env, "curl"):
        raise ValueError("mode='curl' needs a point-mass scene (a planar body with a velocity)")


PUSH_PHASES = ("start", "update", "end")


def _push(session, phase: str, body: int | None = None, point=None, target=None) -> None:
    if phase == "start":
        session.start_push(body, point, target)
    elif phase == "update":
        session.move_push(target)
    else:
        session.end_push()


def _check_push(session, phase=None, body=None, point=None, target=None) -> None:
    """A push with the mouse (`Session.start_push`): the phase, the moving body grabbed, the
    grabbed point and the pointer's target, finite world coordinates in metres."""
    _check_choice("phase", PUSH_PHASES)(session, phase=phase)
    if phase == "end":
        return
    nbody = session.env.model.nbody
    if phase == "start" and not (isinstance(body, int) and 0 < body < nbody):
        raise ValueError(f"body={body!r}; accepted: a moving body, 1 to {nbody - 1}")
    for name, value in (("point", point), ("target", target)):
        if phase == "start" or name == "target":
            finite_point(value, name)


class CommandTable(dict):
    """name -> Command, with the one check every entry point uses."""

    def check(self, session, command: str, kwargs: dict) -> None:
        """ValueError unless `command(**kwargs)` is valid for `session`."""
        if command not in self:
            raise ValueError(f"unknown command {command!r}; accepted: {', '.join(self)}")
        try:
            self[command].validate(session, **kwargs)
        except TypeError as exc:  # a wrong or missing keyword
            raise ValueError(f"{command}: {exc}") from None


COMMANDS = CommandTable(
    {
        "set_controller": Command(
            lambda s, name: s.set_controller(name), _check_choice("name", CONTROLLERS)
        ),
        "reset_controller": Command(lambda s: s.reset_controller(), _no_check),
        "set_lr": Command(
            lambda s, lr: s.set_lr(lr), _check_number("lr", *field_range(ControllerConfig, "lr"))
        ),
        "set_drift_speed": Command(
            lambda s, factor: s.set_drift_speed(factor), _check_number("factor", 0.01, 100.0)
        ),
        "set_perturbation_mode": Command(
            lambda s, mode: s.set_perturbation_mode(mode), _check_mode
        ),
        "inject_perturbation": Command(_inject, _check_number("magnitude", -180.0, 180.0)),
        "remove_perturbation": Command(lambda s: s.perturbation.clear_manual(), _no_check),
        "set_gains": Command(lambda s, gains: s.perturbation.set_manual(gains=gains), _check_gains),
        "set_rotation": Command(
            lambda s, angle_deg: s.perturbation.set_manual(angle_deg=angle_deg),
            _check_number("angle_deg", -180.0, 180.0),
        ),
        "reset_episode": Command(lambda s: s.reset_episode(), _no_check),
        "push": Command(_push, _check_push),
    }
)


TWIN_COMMANDS = frozenset(
    {
        "set_perturbation_mode",
        "set_drift_speed",
        "inject_perturbation",
        "remove_perturbation",
        "set_gains",
        "set_rotation",
        "reset_episode",
    }
)
"""Commands a No-Adaptation twin receives too: all but the controller's (it keeps `none`)."""

_MANUAL_COMMANDS = frozenset(
    {"inject_perturbation", "remove_perturbation", "set_gains", "set_rotation"}
)


def mirror(session, twin, command: str, kwargs: dict) -> None:
    """After `command(**kwargs)` was applied to `session`, give its twin the same (commands
    outside TWIN_COMMANDS are not mirrored). A manual perturbation is copied from the session,
    not drawn again, so an injected random step meets both bodies with the same gains."""
    if command not in TWIN_COMMANDS:
        return
    if command in _MANUAL_COMMANDS:
        pert = session.perturbation
        if pert.manual:
            m = pert.state(session.step_count)
            twin.perturbation.set_manual(gains=m.gains, angle_deg=m.angle_deg, curl=m.curl)
        else:
            twin.perturbation.clear_manual()
        return
    COMMANDS[command].apply(twin, **kwargs)


class CommandQueue:
    """Thread-safe: `submit` (a session command, validated now against `target()`) and `call`
    (any function of the loop's owner) from any thread; `drain` in the loop's thread applies
    them in order. A command that fails when applied is reported to `report`, never raised.
    With `twin` (a function returning the twin session or None) every applied command of
    TWIN_COMMANDS is mirrored on the twin (`mirror`)."""

    def __init__(
        self,
        target: Callable[[], object],
        report: Callable[[str], None],
        twin: Callable[[], object | None] | None = None,
    ):
        self._target, self._report, self._twin = target, report, twin
        self._queue: queue.SimpleQueue = queue.SimpleQueue()

    def submit(self, command: str, /, **kwargs) -> None:
        COMMANDS.check(self._target(), command, kwargs)
        self._queue.put((command, kwargs))

    def call(self, fn: Callable[[], None]) -> None:
        self._queue.put((None, fn))

    def drain(self, guard: Callable[[Callable[[], None]], None]) -> int:
        """Apply everything queued; each item runs inside `guard` (which reports what escapes
        a call). Returns the number of items applied."""
        n = 0
        while True:
            try:
                command, arg = self._queue.get_nowait()
            except queue.Empty:
                return n
            n += 1
            if command is None:
                guard(arg)
            else:
                guard(lambda c=command, kw=arg: self._apply(c, kw))

    def _apply(self, command: str, kwargs: dict) -> None:
        try:
            session = self._target()
            COMMANDS[command].apply(session, **kwargs)
            twin = self._twin() if self._twin is not None else None
            if twin is not None:
                mirror(session, twin, command, kwargs)
        except (ValueError, RuntimeError) as exc:
            self._report(f"{command}: {exc}")
