"""Scene switches and restarts: a new session is built in a worker thread through the same
preflight as `rwm-lab record` (`rwm_lab.sim.preflight`), then swapped in by the loop thread; a
scene that fails to build or to draw is refused with the reason and the old one keeps running."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

from rwm_lab.config.scene import Scene, load_scene
from rwm_lab.panel.geometry import geom_specs
from rwm_lab.panel.page import Page
from rwm_lab.sim.preflight import build_condition_session, build_session
from rwm_lab.sim.session import Session

SWAP_TIMEOUT_S = 30.0


@dataclass
class Switch:
    """One switch asked for: which scene, how, and what it keeps."""

    name: str
    demo: bool = False
    """Run the after-effect demo (the scene file's schedule, the demo's controller)."""
    condition: str | None = None
    """Run this condition of the registry (None: the scene's own controller)."""
    keep: Scene | None = None
    """A restart of the running scene that keeps this scene (its controller, the schedule
    mode and drift speed in force)."""


class SceneSwitcher:
    """Builds the sessions that the panel swaps in."""

    def __init__(self, page: Page, app, initial: Scene, sources: dict[str, str | Path], seed):
        self.page = page
        self.app = app
        """The LabApp whose components a swap installs the new session in."""
        self.initial = initial
        self.sources = sources
        self.seed = seed
        self.loading = threading.Lock()
        """Held while a scene is being built and swapped in (a switch asked for meanwhile is
        queued: the newest one loads next)."""
        self.queued: Switch | None = None
        """The switch asked for while another loads (the newest wins), or None."""
        self._queue_lock = threading.Lock()

    def scene_file(self, name: str) -> Scene:
        """Scene `name` as its file says (the scene served first: with its overrides)."""
        return self.initial if name == self.initial.name else load_scene(self.sources[name])

    def switch(self, switch: Switch) -> None:
        """Build the scene in a worker thread; the loop swaps it in, or the old one stays."""
        name = switch.name
        if name not in self.sources:
            self.page.note(
                f"refused: unknown scene {name!r}; accepted: {', '.join(self.sources)}",
                warning=True,
            )
            return
        with self._queue_lock:
            if not self.loading.acquire(blocking=False):
                # the newest request waits for the load in progress (the dropdown keeps showing
                # it; nothing is written back to a widget the user may be clicking)
                replaced = self.queued is not None
                self.queued = switch
                self.page.note(
                    f"a scene is loading; {name} loads next"
                    + (" (instead of the one asked for before)" if replaced else "")
                )
                return
        threading.Thread(
            target=self._build, args=(switch,), daemon=True, name=f"rwm-lab-build-{name}"
        ).start()

    def _build(self, switch: Switch) -> None:
        """Worker thread: a checked session (and twin), handed to the loop to swap in."""
        app, old = self.app, self.page.runner.session.scene.name
        try:
            try:
                scene = switch.keep or self.scene_file(switch.name)
                condition = switch.condition
                if switch.demo:
                    app.demo.md.content = "building the demo..."
                    condition = app.demo.controller
                twin = None
                if (
                    app.controller.twin_cb.value
                ):  # first: the session then starts from the same torch seed
                    twin = build_session(scene, controller="none", seed=self.seed)
                session = build_condition_session(scene, condition, seed=self.seed)
                specs = geom_specs(session.env.model)
            except Exception as exc:  # noqa: BLE001 - any failure keeps the old scene running
                self.page.note(
                    f"scene {switch.name!r} failed to load, still running {old!r}: "
                    f"{type(exc).__name__}: {exc}",
                    warning=True,
                )
                app.simulation.scene_dd.value = old
                return
            label = condition or session.controller.name
            done = threading.Event()
            self.page.runner.call(lambda r: self._swap(session, specs, switch, done, twin, label))
            done.wait(SWAP_TIMEOUT_S)
        finally:
            with self._queue_lock:
                self.loading.release()
                queued, self.queued = self.queued, None
            if queued is not None:
                self.switch(queued)

    def _swap(self, session: Session, specs, switch: Switch, done, twin, label: str) -> None:
        """Loop thread: put the built session in place, or keep the old one if it cannot be
        drawn."""
        app, runner = self.app, self.page.runner
        old = runner.session
        try:
            perturbation = app.perturbation
            removed, base = perturbation.removed_mode, perturbation.base
            app.recorder.stop("scene switched")
            try:
                app.install(session, specs)
            except Exception as exc:  # noqa: BLE001 - redraw the old scene and keep running it
                self.page.note(
                    f"scene {session.scene.name!r} could not be drawn, still running "
                    f"{old.scene.name!r}: {type(exc).__name__}: {exc}",
                    warning=True,
                )
                app.install(old, geom_specs(old.env.model))
                app.simulation.scene_dd.value = old.scene.name
                return
            if switch.keep is not None:
                perturbation.base = base  # the scene's own schedule, not the one in force
            else:
                perturbation.removed_mode = None
            app.controller.condition = label
            app.sync(session)  # first: whoever sees the new session sees its widgets
            if switch.demo:  # pace first: whoever sees the new session sees the demo's speed
                app.demo.start(session)
                app.simulation.set_speed_now("max")
                runner.set_playing_now(True)
            if twin is not None:
                app.view.add_ghost(session, specs)
            runner.replace_session(session, twin)
            if switch.keep is not None:  # noted after the swap: the new run's first message
                self._say_kept(session, twin is not None, removed, base.mode)
            elif label != session.scene.controller.name and not switch.demo:
                self.page.note(f"running condition {label}")
            if switch.keep is None and not switch.demo:
                perturbation.stop_schedule_at_start(session.scene)
        finally:
            done.set()

    def _say_kept(self, session: Session, twin: bool, removed: str | None, base: str) -> None:
        """A restart keeps the controller and the schedule as they were: say so."""
        perturbation = self.app.perturbation
        mode = session.scene.perturbation.mode
        if mode == "off" and not removed and base != "off":
            removed = base  # stopped at start or by hand: the scene's is resumable
        schedule = (
            f"schedule stopped ({removed} removed)"
            if mode == "off" and removed
            else f"schedule {mode}"
        )
        self.page.note(
            ("restarted with its No-Adaptation twin" if twin else "restarted")
            + f"; kept: the {self.app.controller.condition} controller, {schedule}"
        )
        if mode == "off" and removed:
            perturbation.removed_mode = removed
            perturbation.resume_btn.visible = True
