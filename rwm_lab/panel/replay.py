"""The Replay folder: a recording the lab wrote played back in the panel.

`Open replay` reads the chosen file of `recordings/` (`sinks.readback.load_recording`), pauses
the live loop and draws the recorded body from the physics state of each agent step (the twin's
grey ghost where it was recorded) while the Live plots show the recording's window up to the
time cursor. The `Step` slider is the timeline (drag it to any step); `Play replay` /
`Pause replay`, `Step back` / `Step forward` (one agent step), `Replay speed` (0.1x-10x of the
recorded simulated time) and `Previous event` / `Next event` (a perturbation on or off, a fall,
an episode start, a guard event, a push) move it. `Close replay` goes back to the live scene.
A file that cannot be replayed is refused with one line in the folder; the live loop goes on.

`ReplayCursor` is the clock (pure, no viser); `ReplayControls` the widgets and the drawing.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np

from rwm_lab.panel.geometry import PoseBlend, follow_body, geom_specs
from rwm_lab.panel.page import Page, user

SPEEDS = ("0.1x", "0.25x", "0.5x", "1x", "2x", "5x", "10x")
"""Replay speeds, x the recorded simulated time."""
NO_FILE = "(no recordings)"


def speed_of(label: str) -> float:
    return float(label.rstrip("x"))


def put_state(env, state: np.ndarray) -> None:
    """Pose `env`'s body from one recorded state row ([qpos, qvel]: dm_control's and the
    point mass's alike): positions and orientations only (`mj_kinematics`), nothing stepped."""
    model, data = env.model, env.data
    nq, nv = int(model.nq), int(model.nv)
    state = np.asarray(state, np.float64)
    if state.shape[-1] < nq:
        raise ValueError(f"a state row of {state.shape[-1]} values; this body needs {nq} + {nv}")
    data.qpos[:] = state[:nq]
    if state.shape[-1] >= nq + nv:
        data.qvel[:] = state[nq : nq + nv]
    mujoco.mj_kinematics(model, data)


def check_replayable(path: str | Path):
    """(recording, body, twin's body or None) for a file the panel can replay; ValueError, one
    line, naming what is wrong: no such file, not a recording or of another version, no state
    per step (`RecordingError`), a checkpoint that made it missing, a body that does not build
    or does not take the recorded state."""
    from rwm_lab.envs.registry import build_env
    from rwm_lab.sinks.readback import load_recording

    path = Path(path)
    if not path.is_file():
        raise ValueError(
            f"{path}: no such recording; accepted: an .rrd file `rwm-lab record` wrote"
        )
    rec = load_recording(path)
    scene = rec.scene
    for name, where in (
        (scene.agent.checkpoint, scene.checkpoint_path),
        (scene.agent.world_model, scene.world_model_path),
    ):
        if name and name in rec.checkpoints and not where().is_file():
            raise ValueError(
                f"{path}: the model it was recorded with is missing: {name} ({where()}); "
                "accepted: a recording whose checkpoints are present (see `rwm-lab train`)"
            )
    try:
        env = build_env(scene, rec.seed)
        twin_env = build_env(scene, rec.seed) if rec.twin_state is not None else None
        put_state(env, rec.state[0])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise ValueError(
            f"{path}: its body ({scene.name}) cannot be drawn: {_one_line(exc)}"
        ) from None
    return rec, env, twin_env


def list_recordings(folder: Path) -> tuple[str, ...]:
    """The .rrd files under `folder` (relative paths, newest first)."""
    folder = Path(folder)
    if not folder.is_dir():
        return ()
    files = sorted(folder.rglob("*.rrd"), key=lambda p: p.stat().st_mtime, reverse=True)
    return tuple(str(p.relative_to(folder)) for p in files)


class ReplayCursor:
    """Where a replay stands: a fractional row of the recording, advanced at `speed` x the
    recorded simulated time (one row per agent step of `control_dt` seconds)."""

    def __init__(self, steps: np.ndarray, control_dt: float, events=()):
        self.steps = np.asarray(steps, np.int64)
        self.control_dt = float(control_dt)
        self.events = sorted(events, key=lambda e: e.step)
        self.position = 0.0
        self.playing = False
        self.speed = 1.0

    @property
    def rows(self) -> int:
        return len(self.steps)

    @property
    def row(self) -> int:
        return int(min(max(math.floor(self.position), 0), self.rows - 1))

    @property
    def step(self) -> int:
        return int(self.steps[self.row])

    def advance(self, wall_dt: float) -> None:
        """Move on by `wall_dt` wall seconds of play; stops at the last row."""
        if not self.playing:
            return
        self.position += self.speed * wall_dt / self.control_dt
        if self.position >= self.rows - 1:
            self.position, self.playing = float(self.rows - 1), False

    def seek_row(self, row: int) -> None:
        self.position = float(min(max(int(row), 0), self.rows - 1))

    def seek_step(self, step: int) -> None:
        """The row of agent step `step` (the last row at or before it)."""
        i = int(np.searchsorted(self.steps, int(step), side="right")) - 1
        self.seek_row(max(i, 0))

    def single(self, delta: int) -> None:
        """Pause and move `delta` agent steps."""
        self.playing = False
        self.seek_row(self.row + delta)

    def jump(self, forward: bool):
        """Pause at the next (previous) event's step; the event, or None when there is none."""
        self.playing = False
        now = self.step
        later = [e for e in self.events if (e.step > now if forward else e.step < now)]
        if not later:
            return None
        event = later[0] if forward else later[-1]
        self.seek_step(event.step)
        return event


class ReplayControls:
    """The Replay folder and the drawing of a replayed recording in the live page."""

    def __init__(self, page: Page, app, recordings_dir: Path, order: float | None = None):
        self.page, self.app = page, app
        self.recordings_dir = Path(recordings_dir)
        self.rec = None
        self.cursor: ReplayCursor | None = None
        self.env = self.twin_env = None
        self._last_wall: float | None = None
        self._drawn: tuple | None = None
        self._was_playing = True
        gui = page.gui
        self.folder = gui.add_folder("Replay", expand_by_default=False, order=order)
        with self.folder:
            files = list_recordings(self.recordings_dir) or (NO_FILE,)
            self.file_dd = gui.add_dropdown("Recording", files, initial_value=files[0])
            self.refresh_btn = gui.add_button("Refresh list")
            self.open_btn = gui.add_button("Open replay")
            self.close_btn = gui.add_button("Close replay", visible=False)
            self.slider = gui.add_slider("Step", 0, 1, 1, 0, disabled=True)
            self.play_btn = gui.add_button("Play replay", disabled=True)
            self.pause_btn = gui.add_button("Pause replay", disabled=True)
            self.back_btn = gui.add_button("Step back", disabled=True)
            self.forward_btn = gui.add_button("Step forward", disabled=True)
            self.prev_btn = gui.add_button("Previous event", disabled=True)
            self.next_btn = gui.add_button("Next event", disabled=True)
            self.speed_dd = gui.add_dropdown("Replay speed", SPEEDS, initial_value="1x")
            self.md = gui.add_markdown("no replay open")
        call = page.runner.call
        self.refresh_btn.on_click(lambda _: self.refresh())
        self.open_btn.on_click(lambda _: self.open(self.recordings_dir / self.file_dd.value))
        self.close_btn.on_click(lambda _: call(lambda _: self.close()))
        self.play_btn.on_click(lambda _: call(lambda _: self._set_playing(True)))
        self.pause_btn.on_click(lambda _: call(lambda _: self._set_playing(False)))
        self.back_btn.on_click(lambda _: call(lambda _: self._move(lambda c: c.single(-1))))
        self.forward_btn.on_click(lambda _: call(lambda _: self._move(lambda c: c.single(1))))
        self.prev_btn.on_click(lambda _: call(lambda _: self._jump(False)))
        self.next_btn.on_click(lambda _: call(lambda _: self._jump(True)))
        self.slider.on_update(
            user(lambda e: call(lambda _, v=e.target.value: self._move(lambda c: c.seek_step(v))))
        )
        self.speed_dd.on_update(lambda _: call(lambda _: self._set_speed()))

    @property
    def active(self) -> bool:
        return self.rec is not None

    # ---- opening and closing ---------------------------------------------------------------
    def refresh(self) -> None:
        self._list(None)

    def _list(self, opened: Path | None) -> None:
        """The dropdown: recordings/ (and the file opened, when it lies elsewhere)."""
        files = list_recordings(self.recordings_dir)
        shown = None
        if opened is not None:
            folder = self.recordings_dir.resolve()
            full = opened.resolve()
            shown = str(full.relative_to(folder)) if full.is_relative_to(folder) else str(full)
            files = files if shown in files else (shown, *files)
        files = files or (NO_FILE,)
        self.file_dd.options = files
        if shown is not None:
            self.file_dd.value = shown
        elif self.file_dd.value not in files:
            self.file_dd.value = files[0]

    def open(self, path: Path) -> bool:
        """Read `path` and build its body (this thread); the loop swaps the replay in. A file
        that cannot be replayed is refused with a message; the live loop goes on."""
        try:
            rec, env, twin_env = check_replayable(path)
        except Exception as exc:  # noqa: BLE001 - any file at all: refused, the loop goes on
            self.page.show(self.md, f"refused: {_one_line(exc)}")
            self.page.note(f"replay refused: {_one_line(exc)}", warning=True)
            return False
        self.page.runner.call(lambda r: self._enter(Path(path), rec, env, twin_env))
        return True

    def _enter(self, path: Path, rec, env, twin_env) -> None:
        """Loop thread: pause the live loop, draw the recording's body and windows."""
        runner, app = self.page.runner, self.app
        if not self.active:
            self._was_playing = runner.playing
        runner.set_playing_now(False)
        self.rec, self.env, self.twin_env, self.path = rec, env, twin_env, path
        self._live = runner.session
        self.cursor = ReplayCursor(rec.steps, env.control_dt, rec.events)
        self.cursor.speed = speed_of(self.speed_dd.value)
        shown = SimpleNamespace(env=env, scene=rec.scene)
        specs = geom_specs(env.model)
        with self.page.server.atomic():
            app.view.install(shown, specs)
            app.live.install(shown)
            if twin_env is not None:
                app.view.add_ghost(shown, specs)
            app._show_charts(twin=self._twin_scalars() is not None)
        app.view.place_camera(shown)
        self.follow = follow_body(env.model)
        self.blend, self.ghost_blend = PoseBlend(), PoseBlend()
        self.slider.min, self.slider.max = int(rec.steps[0]), int(rec.steps[-1])
        self.slider.value = int(rec.steps[0])
        for h in self._moving_widgets():
            h.disabled = False
        self.close_btn.visible = True
        self.folder.expand_by_default = True  # (pages that connect from now on)
        self._list(path)
        self._drawn, self._last_wall = None, None
        self.page.show(self.md, self.summary())
        self.page.note(f"replaying {path.name}")

    def close(self, why: str = "no replay open") -> None:
        """Loop thread: back to the live scene, as it was when the replay opened (a scene
        switched in meanwhile has drawn itself already)."""
        if not self.active:
            return
        app, runner = self.app, self.page.runner
        switched = runner.session is not self._live
        self.rec = self.cursor = self.env = self.twin_env = self._live = None
        for h in self._moving_widgets():
            h.disabled = True
        self.close_btn.visible = False
        if not switched:
            s = runner.session
            app.install(s, geom_specs(s.env.model))
            runner.set_playing_now(self._was_playing)
        self.page.show(self.md, why)

    def _moving_widgets(self):
        return (
            self.slider,
            self.play_btn,
            self.pause_btn,
            self.back_btn,
            self.forward_btn,
            self.prev_btn,
            self.next_btn,
        )

    # ---- moving the cursor (loop thread) ---------------------------------------------------
    def _set_playing(self, on: bool) -> None:
        if self.cursor is not None:
            if on and self.cursor.row >= self.cursor.rows - 1:
                self.cursor.seek_row(0)  # played to the end: from the start again
            self.cursor.playing = on

    def _set_speed(self) -> None:
        if self.cursor is not None:
            self.cursor.speed = speed_of(self.speed_dd.value)

    def _move(self, fn) -> None:
        if self.cursor is not None:
            fn(self.cursor)

    def _jump(self, forward: bool) -> None:
        if self.cursor is None:
            return
        event = self.cursor.jump(forward)
        if event is None:
            self.page.note(f"no {'later' if forward else 'earlier'} event in the recording")
        else:
            self.page.note(f"step {event.step}: {event.kind} {event.text}".rstrip())

    # ---- frames ------------------------------------------------------------------------------
    def draw(self, now: float) -> None:
        """One frame (inside `server.atomic()`): the cursor moved on, the body, the plots."""
        c = self.cursor
        if c is None:
            return
        if self.page.runner.session is not self._live:  # a scene switch took the page
            self.close("replay closed: the live scene was switched")
            return
        dt = 0.0 if self._last_wall is None else now - self._last_wall
        self._last_wall = now
        c.advance(dt)
        frac = c.position - c.row
        key = (c.row, round(frac, 3))
        if key == self._drawn:
            return
        row_changed = self._drawn is None or self._drawn[0] != c.row
        self._drawn = key
        self._pose(self.env, self.rec.state, self.app.view.nodes, self.blend, frac)
        if self.twin_env is not None and self.app.view.ghost is not None:
            self._pose(
                self.twin_env, self.rec.twin_state, self.app.view.ghost, self.ghost_blend, frac
            )
        if row_changed:
            self._fill_plots()
            self.slider.value = c.step
        self.page.changed = True

    def _pose(self, env, states, nodes, blend, frac) -> None:
        """Body poses between the cursor's row and the next, from the recorded states."""
        c = self.cursor
        i, j = c.row, min(c.row + 1, c.rows - 1)
        put_state(env, states[i])
        blend.push(0.0, env.data.xpos, env.data.xquat, snap=True)
        if j != i and frac > 0:
            put_state(env, states[j])
            blend.push(1.0, env.data.xpos, env.data.xquat)
            xpos, xquat, _ = blend.at(frac)
            put_state(env, states[i])
        else:
            xpos, xquat = env.data.xpos, env.data.xquat
        nodes.pose(xpos, xquat)
        if nodes is self.app.view.nodes:
            follow = self.app.view.follow.value
            here = np.array(xpos[self.follow][:2], np.float64) if follow else np.zeros(2)
            self._offset = np.array([-here[0], -here[1], 0.0])
            nodes.set_offset(self._offset)
        else:
            from rwm_lab.panel.view import TWIN_OFFSET

            own = getattr(self, "_offset", np.zeros(3))
            nodes.set_offset(own if self.app.view.reaching else own + TWIN_OFFSET)

    def _twin_scalars(self):
        s = self.rec.scalars
        if "twin/metrics/reward" in s and "twin/metrics/latent_error" in s:
            return s["twin/metrics/reward"], s["twin/metrics/latent_error"]
        return None

    def _fill_plots(self) -> None:
        """The Live plots' windows: the recording's rows up to the cursor."""
        live, rec, c = self.app.live, self.rec, self.cursor
        hi = c.row + 1
        lo = max(0, hi - self.page.window)
        s = rec.scalars
        nan = np.full(rec.steps.shape, np.nan)
        cols = {
            "step": rec.steps.astype(np.float64),
            "reward": s.get("metrics/reward", nan),
            "latent_error": s.get("metrics/latent_error", nan),
            "ac": s.get("controller/ac_norm", nan),
            "rotation": s.get("perturbation/rotation_deg", np.zeros(rec.steps.shape)),
        }
        live.steps.clear()
        live.gains.clear()
        live.twin.clear()
        gains = {n: s.get(f"perturbation/gain/{n}", nan) for n in live.gains.names}
        twin = self._twin_scalars()
        for k in range(lo, hi):
            live.steps.append(**{n: float(v[k]) for n, v in cols.items()})
            live.gains.append(**{n: float(v[k]) for n, v in gains.items()})
            if twin is not None:
                live.twin.append(
                    step=float(rec.steps[k]), reward=twin[0][k], latent_error=twin[1][k]
                )
        live.draw(twin is not None)
        self._draw_trail(lo, hi)

    def _draw_trail(self, lo: int, hi: int) -> None:
        """Point mass: the recorded path up to the cursor, and the target it reached for."""
        from rwm_lab.panel.view import PUCK_Z, polyline

        nodes, points = self.app.view.task_nodes, self.rec.points
        pos = points.get("task/position")
        if "trail" not in nodes or pos is None:
            return
        xy = pos[lo:hi]
        xy = xy[np.isfinite(xy).all(axis=1)]
        if len(xy) >= 2:
            nodes["trail"].points = polyline(xy, PUCK_Z)
        ghost_trail, twin = self.app.view.ghost_trail, points.get("twin/task/position")
        if ghost_trail is not None and twin is not None:
            txy = twin[lo:hi]
            txy = txy[np.isfinite(txy).all(axis=1)]
            if len(txy) >= 2:
                ghost_trail.points = polyline(txy, PUCK_Z - 0.0005)
        target = points.get("task/target")
        env = self.env
        if target is None or not hasattr(env, "targets") or not np.isfinite(target[hi - 1]).all():
            return
        d = np.linalg.norm(np.asarray(env.targets) - target[hi - 1][None, :], axis=1)
        i = int(np.argmin(d)) if d.min() < 1e-6 else -1
        for j in range(len(env.targets)):
            nodes[f"target{j}"].color = (230, 60, 60) if j == i else (200, 200, 200)

    def text(self) -> str:
        c, rec = self.cursor, self.rec
        state = "playing" if c.playing else "paused"
        t = float(rec.sim_time[c.row])
        near = [e for e in c.events if e.step <= c.step]
        last = f" | last event: step {near[-1].step} {near[-1].kind}" if near else ""
        return (
            f"replaying **{self.path.name}** ({rec.scene.name}, {rec.condition}, seed "
            f"{rec.seed}) ({state}, {self.speed_dd.value}) | step {c.step} "
            f"(row {c.row + 1} of {c.rows}) | sim time {t:.2f} s | {len(c.events)} "
            f"event{'' if len(c.events) == 1 else 's'}{last}"
        )

    def summary(self) -> str:
        """The folder's text: what was opened and the events the jumps stop at."""
        rec, c = self.rec, self.cursor
        kinds: dict[str, int] = {}
        for e in c.events:
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
        events = ", ".join(f"{n} {k}" for k, n in kinds.items()) or "none"
        span = float(rec.sim_time[-1] - rec.sim_time[0]) + self.env.control_dt
        return (
            f"**{self.path.name}**: {rec.scene.name}, controller {rec.condition}, seed "
            f"{rec.seed}; steps {c.steps[0]}-{c.steps[-1]} ({span:.1f} s simulated)"
            f"{'; the grey ghost is the No-Adaptation twin' if self.twin_env else ''}. "
            f"Events: {events}."
        )

    def status_text(self) -> str:
        return self.text() if self.cursor is not None else ""


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__
