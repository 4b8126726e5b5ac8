"""The paced loop thread behind the live panel: play / pause / single step, speed, commands.

One rule: other threads never touch the session. They `submit` session commands (validated at
once) or `call` a function, and both travel in one `CommandQueue`, applied in order by the loop
thread between steps. Steps are made by `rwm_lab.sim.run.run`, as in every other run of the lab.
The runner knows nothing about viser: every `1 / frame_hz` seconds it hands the records stepped
since the last frame to `on_frame`, which the panel turns into 3D poses, plots and status text.

A No-Adaptation twin (`twin`: the same scene and seed with controller `none`) is stepped in
lockstep with the session by `rwm_lab.sim.run.run_lockstep`, one twin step after each step;
the session's perturbation commands are mirrored on it (`rwm_lab.sim.commands.TWIN_COMMANDS`),
and its records since the last frame are `twin_records` while `on_frame` runs.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable

from rwm_lab.sim.commands import CommandQueue
from rwm_lab.sim.run import run, run_lockstep
from rwm_lab.sim.session import Session, StepRecord

MIN_SPEED = 0.1
"""Slowest pace, times real time."""
GUARD_STORM = (5, 200)
"""A guard storm: this many divergence-guard events within this many steps pause the
adaptation in the panel (said, with `Reset controller` to resume it); recordings and studies
keep adapting, as the scene says."""
SPEED_WINDOW_S = 3.0
"""Wall seconds over which the speed and frame rate are measured: long enough to hold several
steps of a scene that takes hundreds of milliseconds per step (the planner's)."""
MIN_MEASURED_S = 1.0
"""Until this much wall time has been measured since a start or a swap, no speed is shown."""
MAX_SPEED_FRAME_HZ = 10.0
"""Frames per second drawn while unpaced (max speed): a frame there holds hundreds of steps,
and every frame drawn (here, and by each browser's WebGL) is time not spent stepping."""

FrameCallback = Callable[["LabRunner", list[StepRecord]], None]


class LabRunner:
    """Steps a Session at `speed` x real time (math.inf: as fast as possible) in its own thread."""

    def __init__(
        self,
        session: Session,
        on_frame: FrameCallback | None = None,
        frame_hz: float = 30.0,
        speed: float = 1.0,
        playing: bool = True,
    ):
        session.set_guard_storm(GUARD_STORM)
        self.session = session
        self.twin: Session | None = None
        """The No-Adaptation twin stepped in lockstep, or None."""
        self.twin_records: list[StepRecord] = []
        """The twin's records of the frame being drawn (read them in `on_frame`)."""
        self.on_frame = on_frame
        self.frame_dt = 1.0 / frame_hz
        self.speed = speed
        self.playing = playing
        self.sinks: list[Callable[[StepRecord], None]] = []
        """Called with each record in the loop thread (e.g. an open recording)."""
        self.messages: deque[str] = deque(maxlen=50)
        """What was done, clamped or went wrong, newest last (panel actions, session messages),
        each `HH:MM:SS [scene] text`, tagged with the scene that produced it."""
        self._scoped: deque[tuple[int, str, str, bool, str, int]] = deque(maxlen=200)
        """(epoch, scene, `HH:MM:SS text`, warning, text, repeats) per message (a message said
        again at once is counted on its line, not repeated)."""
        self.epoch = 0
        """Counts session swaps: the panel shows the messages of the running session only."""
        self.frames = 0
        self.sim_speed = 0.0
        """Measured simulated seconds per wall second over the last SPEED_WINDOW_S."""
        self.fps = 0.0
        """Frames handed to `on_frame` per wall second over the last SPEED_WINDOW_S."""
        self.measured_s = 0.0
        """Wall seconds the speeds above were measured over (short just after a start/swap)."""
        self.step_ms: float | None = None
        """Wall milliseconds one agent step takes to compute (a running mean), None before one."""
        self.commands = CommandQueue(
            lambda: self.session, lambda m: self.note(m, warning=True), twin=lambda: self.twin
        )
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pending_steps = 0
        self._records: list[StepRecord] = []
        self._twin_pending: list[StepRecord] = []
        self._history: deque[tuple[float, float, int]] = deque()
        self._seen_session_messages = 0
        self._thread: threading.Thread | None = None
        self._anchor()

    # ---- thread-safe entry points --------------------------------------------------------
    def submit(self, command: str, /, **kwargs) -> None:
        """Queue a session command (rwm_lab.sim.commands.COMMANDS); ValueError at once if invalid."""
        self.commands.submit(command, **kwargs)
        self._wake.set()

    def call(self, fn: Callable[[LabRunner], None]) -> None:
        """Run `fn(runner)` in the loop thread before the next step."""
        self.commands.call(lambda: fn(self))
        self._wake.set()

    def play(self) -> None:
        self.call(lambda r: r.set_playing_now(True))

    def pause(self) -> None:
        self.call(lambda r: r.set_playing_now(False))

    def single_step(self) -> None:
        """Pause and advance one agent step."""

        def step(r: LabRunner) -> None:
            r.set_playing_now(False)
            r._pending_steps += 1

        self.call(step)

    def set_speed(self, speed: float) -> None:
        """Pace in x real time, clamped to >= MIN_SPEED; math.inf runs unpaced."""
        if not (isinstance(speed, int | float) and (speed > 0 or math.isinf(speed))):
            raise ValueError(f"speed={speed!r}; accepted: a number >= {MIN_SPEED} or inf")
        speed = max(float(speed), MIN_SPEED)
        self.call(lambda r: r.set_speed_now(speed))

    def note(self, message: str, scene: str | None = None, warning: bool = False) -> None:
        """Show a message in the panel, time-stamped and tagged with `scene` (default: the
        running one); `warning`: something was refused, clamped or went wrong (thread-safe:
        deque appends are atomic)."""
        scene = self.session.scene.name if scene is None else scene
        stamp = time.strftime("%H:%M:%S")
        last = self._scoped[-1] if self._scoped else None
        if last is not None and last[:2] == (self.epoch, scene) and last[4] == message:
            # the same again (a double click): one line, counted
            n = last[5] + 1
            self._scoped[-1] = (*last[:2], f"{stamp} {message} (x{n})", warning, message, n)
            return
        self._scoped.append((self.epoch, scene, f"{stamp} {message}", warning, message, 1))
        self.messages.append(f"{stamp} [{scene}] {message}")

    def messages_for(self, scene: str) -> list[str]:
        """The messages `scene` produced, oldest first."""
        return [f"[{s}] {text}" for _, s, text, *_ in list(self._scoped) if s == scene]

    def current_messages(self) -> list[tuple[str, bool]]:
        """(text, warning) of the running session's messages, oldest first: none from another
        scene, nor from this scene's earlier runs."""
        return [(t, w) for e, _, t, w, *_ in list(self._scoped) if e == self.epoch]

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self) -> LabRunner:
        self._thread = threading.Thread(target=self._run, name="rwm-lab-loop", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ---- loop-thread state changes -----------------------------------------------------------
    def set_playing_now(self, playing: bool) -> None:
        """Loop thread only (from a `call` function)."""
        self.playing = playing
        self._anchor()

    def set_speed_now(self, speed: float) -> None:
        """Loop thread only (from a `call` function); math.inf runs unpaced."""
        self.speed = speed
        self._anchor()

    def replace_session(self, session: Session, twin: Session | None = None) -> None:
        """Swap in another session and its twin, if any (loop thread only: call it from a
        `call` function). The measured speeds restart: the old session's clock is not the
        new one's, so speeds measured across the swap would be meaningless (negative)."""
        session.set_guard_storm(GUARD_STORM)
        self.session = session
        self.twin = twin
        self.epoch += 1
        self.step_ms = None
        self._records.clear()
        self._twin_pending.clear()
        self._seen_session_messages = 0
        self._pending_steps = 0
        self._history.clear()
        self.sim_speed = self.fps = self.measured_s = 0.0
        self._anchor()

    def set_twin_now(self, twin: Session | None) -> None:
        """Drop the twin (None) or attach one that is at the session's step (loop thread only)."""
        if twin is not None and twin.step_count != self.session.step_count:
            raise ValueError(
                f"a twin at step {twin.step_count} cannot follow a session at step "
                f"{self.session.step_count}; restart the scene with its twin"
            )
        self.twin = twin
        self._twin_pending.clear()

    def _anchor(self) -> None:
        """Pace from here: the sim time due is anchor_sim + speed * (wall - anchor_wall)."""
        self._anchor_wall = time.perf_counter()
        self._anchor_sim = self.session.sim_time

    # ---- the loop ------------------------------------------------------------------------------
    def _run(self) -> None:
        next_frame = time.perf_counter()
        while not self._stop.is_set():
            self.commands.drain(self._guard)  # applied even while paused
            self._collect_session_messages()
            now = time.perf_counter()
            while now < next_frame and self._step_due(now):
                self._guard(self._step_once)
                now = time.perf_counter()
            if now >= next_frame:
                self._frame(now)
                dt = self.frame_dt
                if self.playing and math.isinf(self.speed):
                    dt = max(dt, 1.0 / MAX_SPEED_FRAME_HZ)
                next_frame = max(next_frame + dt, now)
            wait = next_frame - time.perf_counter()
            if self.playing and math.isfinite(self.speed):  # until the next step is due
                ahead = self.session.sim_time - self._anchor_sim
                wait = min(wait, self._anchor_wall + ahead / self.speed - time.perf_counter())
            if wait > 0 and not self._step_due(time.perf_counter()):
                self._wake.wait(wait)
                self._wake.clear()

    def display_time(self, now: float) -> float | None:
        """The simulated time the page should show at wall time `now` while paced play runs
        (the loop steps up to one agent step ahead of it); None when paused or unpaced (show
        the latest state)."""
        if not self.playing or math.isinf(self.speed):
            return None
        return self._anchor_sim + self.speed * (now - self._anchor_wall)

    def _step_due(self, now: float) -> bool:
        if self._pending_steps > 0:
            return True
        if not self.playing:
            return False
        if math.isinf(self.speed):
            return True
        due = self._anchor_sim + self.speed * (now - self._anchor_wall)
        if due - self.session.sim_time > 0.25 * self.speed:
            self._anchor()  # too slow to keep up: drop the backlog, the status shows the real pace
            return True
        return self.session.sim_time < due

    def _step_once(self) -> None:
        if self._pending_steps > 0:
            self._pending_steps -= 1
        t0 = time.perf_counter()
        self._step_records()
        ms = 1e3 * (time.perf_counter() - t0)
        self.step_ms = ms if self.step_ms is None else 0.9 * self.step_ms + 0.1 * ms

    def _step_records(self) -> None:
        if self.twin is None:
            run(self.session, 1, [self._records.append, self._feed_sinks])
        else:
            run_lockstep(
                self.session,
                self.twin,
                1,
                [self._records.append, self._feed_sinks],
                [self._twin_pending.append],
            )

    def _feed_sinks(self, record: StepRecord) -> None:
        for sink in list(self.sinks):
            try:
                sink(record)
            except Exception as exc:  # noqa: BLE001 - a failing sink is dropped, the loop goes on
                self.sinks.remove(sink)
                self.note(f"{type(sink).__name__} stopped: {exc}", warning=True)

    def _frame(self, now: float) -> None:
        self.frames += 1
        self._history.append((now, self.session.sim_time, self.frames))
        while len(self._history) > 2 and now - self._history[1][0] > SPEED_WINDOW_S:
            self._history.popleft()
        t0, s0, f0 = self._history[0]
        if now > t0:
            self.sim_speed = (self.session.sim_time - s0) / (now - t0)
            self.fps = (self.frames - f0) / (now - t0)
            self.measured_s = now - t0
        records, self._records = self._records, []
        self.twin_records, self._twin_pending = self._twin_pending, []
        if self.on_frame is not None:
            self._display_guard(lambda: self.on_frame(self, records))

    def _display_guard(self, fn: Callable[[], None]) -> None:
        """A failed frame (drawing only) is reported; the loop goes on playing. A race inside
        the display must never pause the simulation."""
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - the frame is redrawn next time
            self.note(f"frame not drawn: {type(exc).__name__}: {exc}", warning=True)

    def _collect_session_messages(self) -> None:
        msgs = self.session.messages
        for m in msgs[self._seen_session_messages :]:
            self.note(m, self.session.scene.name, warning=True)
        self._seen_session_messages = len(msgs)
        if self.twin is not None and self.twin.messages:
            for m in self.twin.messages:
                self.note(f"No-Adaptation twin: {m}", self.session.scene.name, warning=True)
            self.twin.messages.clear()

    def _guard(self, fn: Callable[[], None]) -> None:
        """Run fn; an exception is reported and pauses the loop instead of killing it."""
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - the one place the loop catches everything
            self.playing = False
            self._pending_steps = 0
            self.note(f"paused after an error: {type(exc).__name__}: {exc}", warning=True)
            traceback.print_exc()
