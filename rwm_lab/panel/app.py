"""The live lab: a viser page over a running Session (`rwm-lab serve`).

`LabApp` assembles the page from its components, top to bottom: the status line, the demo's
result and the messages; the Simulation and Controller folders (`controls`), the View folder
and the 3D scene (`view`), the Perturbation folder (`perturbation`), the After-effect demo
(`demo`), Recording (`recording`), Trajectory density (`density`), Theorem 1 (`gauge`) and the
Live plots (`plots`). The labels are a public interface: tests and docs refer to them.

Callbacks only enqueue: session commands go through `LabRunner.submit` (validated at once,
applied by the loop), everything else through `LabRunner.call`, which the loop thread runs
between steps. Scene switches are built in a worker thread through the command line's preflight
(`scenes`), so a scene that fails to build leaves the old one running. Each frame hands the new
records to every component and draws on viser's event loop. `serve` binds the server
(`security`: the address checked, other pages' WebSockets refused) and starts the loop.
"""

from __future__ import annotations

import concurrent.futures
import time
from collections.abc import Sequence
from pathlib import Path

import viser

from rwm_lab.config.scene import PROJECT_DIR, Scene, available_scenes, load_scene
from rwm_lab.panel.charts import LARGE_PLOT_ASPECT, PLOT_ASPECT
from rwm_lab.panel.controls import ControllerControls, SimulationControls
from rwm_lab.panel.demo import AfterEffectDemo, demo_schedule
from rwm_lab.panel.density import DensityView
from rwm_lab.panel.gauge import TheoryGauge
from rwm_lab.panel.geometry import geom_specs
from rwm_lab.panel.page import STATUS_MIN_EM, Columns, Page, clamp, steady_box
from rwm_lab.panel.perturbation import PerturbationControls
from rwm_lab.panel.plots import LivePlots
from rwm_lab.panel.push import MousePush
from rwm_lab.panel.recording import RecordingControls
from rwm_lab.panel.replay import ReplayControls
from rwm_lab.panel.runner import MIN_MEASURED_S, LabRunner
from rwm_lab.panel.scenes import SceneSwitcher, Switch
from rwm_lab.panel.security import LOCAL_HOSTS, check_bind, start_server
from rwm_lab.panel.text import messages_text, perturbation_text, speed_text
from rwm_lab.panel.view import SceneView
from rwm_lab.sim.families import family_of
from rwm_lab.sim.preflight import build_session
from rwm_lab.sim.session import Session, StepRecord

__all__ = ["RECORDINGS_DIR", "Columns", "LabApp", "check_bind", "clamp", "serve"]

RECORDINGS_DIR = PROJECT_DIR / "recordings"
FRAME_COSTS_KEPT = 300


class LabApp:
    """The viser page and the loop behind it. Build with `serve` (or directly, in tests)."""

    def __init__(
        self,
        server: viser.ViserServer,
        scene: Scene,
        seed: int | None = None,
        recordings_dir: Path = RECORDINGS_DIR,
        window: int = 300,
        frame_hz: float = 30.0,
        playing: bool = True,
        scene_sources: dict[str, str | Path] | None = None,
        condition: str | None = None,
    ):
        self.server = server
        self.window = window
        sources = dict(scene_sources or available_scenes())
        sources.setdefault(scene.name, scene.path)
        self._frame_costs: list[float] = []
        self.frames_with_news = 0
        """Frames drawn that changed what the page shows (new steps or new text): viser sends
        nothing for a frame that changes nothing (at 1x on a dm_control scene, a third of the
        30 frames a second fall between two 50 ms agent steps)."""
        self._last_record: StepRecord | None = None
        self.twin_shown = False
        """Whether the charts show the twin's series."""
        session = build_session(scene, seed=seed)
        self.runner = LabRunner(session, self._on_frame, frame_hz=frame_hz, playing=playing)
        page = self.page = Page(server, self.runner, window)
        self.scenes = SceneSwitcher(page, self, scene, sources, seed)
        gui = server.gui
        self.status = gui.add_markdown("starting...")
        self.result_md = gui.add_markdown("")
        """The last demo's result, at the top where the eye is when it ends."""
        self.message_md = gui.add_markdown("")
        self.simulation = SimulationControls(page, tuple(sources), scene.name, self.switch_scene)
        self.view = SceneView(page, self._set_plot_size)
        self.controller = ControllerControls(
            page,
            session,
            condition or session.controller.name,
            on_restart=lambda label: self.switch_scene(self.session.scene.name, condition=label),
            on_twin=self._set_twin,
        )
        self.perturbation = PerturbationControls(page, session)
        self.demo = AfterEffectDemo(page, self.result_md, lambda: self.run_aftereffect_demo())
        self.recorder = RecordingControls(page, recordings_dir)
        self.replay = ReplayControls(page, self, recordings_dir, order=self.message_md.order + 0.5)
        self.density = DensityView(page)
        self.theory = TheoryGauge(page, session)
        self.live = LivePlots(page)
        self.push = MousePush(page)
        """Push with the mouse: dragging a body part in the 3D view."""
        self.install(session, geom_specs(session.env.model))
        self.sync(session)
        self.perturbation.stop_schedule_at_start(session.scene)

    # ---- public ------------------------------------------------------------------------------
    @property
    def session(self) -> Session:
        return self.runner.session

    def start(self) -> LabApp:
        self.runner.start()
        return self

    def stop(self) -> None:
        """Stop the loop, close any open recording, stop the server."""
        self.runner.stop()
        self.recorder.stop("server stopped")
        self.server.stop()

    @property
    def frame_cost_ms(self) -> list[float]:
        """Python-side cost of each recent frame update, milliseconds."""
        return list(self._frame_costs)

    @property
    def recording(self):
        """The open recording (its `path`), or None."""
        return self.recorder.recording

    def _start_recording(self) -> None:
        """Loop thread: what `Start recording` does."""
        self.recorder.start()

    @property
    def plots(self) -> dict:
        """The live plots shown now: reward, latent_error, ac, gains (and rotation)."""
        return self.live.active

    @property
    def reach_plot(self):
        return self.demo.plot

    @property
    def theory_plot(self):
        return self.theory.plot

    def switch_scene(
        self, name: str, demo: bool = False, condition: str | None = None, keep: bool = False
    ) -> None:
        """Build scene `name` in a worker thread; the loop swaps it in, or the old one stays.
        `condition`: run it with that condition of the registry; `keep`: a restart of the
        running scene that keeps its controller and its schedule as they are now."""
        if keep:
            condition = self.controller.condition
        self.scenes.switch(Switch(name, demo, condition, self.session.scene if keep else None))

    def set_condition(self, text: str) -> None:
        """A condition of the registry, `name` or `name[field=value;...]` (see `controls`)."""
        self.controller.set_condition(text)

    def run_aftereffect_demo(self, controller: str = "rwm") -> None:
        """Restart the point-mass scene on its scene file's baseline -> perturbation -> washout
        schedule, with `controller` (the button: RWM; benchmarks also time No Adaptation)."""
        s = self.session
        if not family_of(s.scene).reaching:
            self.page.note("refused: the after-effect demo needs a point-mass scene", warning=True)
            return
        try:
            demo_schedule(self.scenes.scene_file(s.scene.name))
        except (OSError, ValueError) as exc:
            self.page.note(f"refused: {exc}", warning=True)
            return
        self.demo.controller = controller
        self.switch_scene(s.scene.name, demo=True)

    # ---- sessions --------------------------------------------------------------------------------
    def install(self, session: Session, specs) -> None:
        """Loop thread: the new session's 3D nodes and scene-dependent widgets in one atomic
        update, every component's windows empty, this run's texts only."""
        with self.server.atomic():
            self.view.install(session, specs)
            self.push.install(session, self.view.nodes, specs)
            self.perturbation.install(session)
            self.controller.install(session)
            self.live.install(session)
            self.demo.install(session)
            self.theory.install(session)
            self.density.install(session)
            self._show_charts(twin=False)
        self._last_record = None
        self.view.place_camera(session)

    def sync(self, session: Session) -> None:
        """Mirror a new session's settings in the widgets (programmatic: no commands sent)."""
        self.simulation.scene_dd.value = session.scene.name
        self.controller.sync(session)
        self.perturbation.sync(session)

    def _set_twin(self, on: bool) -> None:
        """Ticked: restart the scene with its twin (both from step 0, so they meet the same
        schedule), keeping the controller in force and the schedule as it is (stopped stays
        stopped); unticked: drop the twin, the scene goes on."""
        if on:
            self.switch_scene(self.session.scene.name, keep=True)
        else:
            self.runner.call(lambda r: self._drop_twin())

    def _drop_twin(self) -> None:
        """Loop thread."""
        self.runner.set_twin_now(None)
        self.view.remove_ghost()

    def _set_plot_size(self, large: bool) -> None:
        aspect = LARGE_PLOT_ASPECT if large else PLOT_ASPECT
        self.server.gui.configure_theme(control_width="large" if large else "medium")
        for component in (self.live, self.demo.variants, self.theory):
            component.set_aspect(aspect)

    def _show_charts(self, twin: bool) -> None:
        """The charts with the twin's series, or without."""
        self.live.show(twin)
        self.demo.show(twin)
        self.twin_shown = twin

    # ---- frames (loop thread) --------------------------------------------------------------------
    def _on_frame(self, runner: LabRunner, records: list[StepRecord]) -> None:
        """Draw a frame on viser's own event loop (viser's asyncio objects are touched from
        one thread only), the loop thread waiting for it; directly if that loop is not up."""
        loop = self.server.get_event_loop()
        if not loop.is_running():
            self._draw_frame(runner, records)
            return
        done: concurrent.futures.Future = concurrent.futures.Future()

        def draw() -> None:
            try:
                self._draw_frame(runner, records)
                done.set_result(None)
            except BaseException as exc:  # noqa: BLE001 - handed back to the loop thread
                done.set_exception(exc)

        try:
            loop.call_soon_threadsafe(draw)
        except RuntimeError:  # the event loop closed meanwhile (server stopping)
            return
        done.result(timeout=10.0)

    def _draw_frame(self, runner: LabRunner, records: list[StepRecord]) -> None:
        t0 = time.perf_counter()
        s, page = runner.session, self.page
        page.changed = bool(records)
        if self.replay.active:  # the live loop is paused; the recording is drawn
            with self.server.atomic():
                self.replay.draw(t0)
                page.show(self.status, steady_box(self.replay.status_text(), STATUS_MIN_EM))
                page.show(self.message_md, messages_text(runner.current_messages(), s.scene.name))
            self.server.flush()
            self.frames_with_news += page.changed
            self._frame_costs.append((time.perf_counter() - t0) * 1e3)
            del self._frame_costs[:-FRAME_COSTS_KEPT]
            return
        with self.server.atomic():
            if records:
                self._add_records(runner, records)
                self.view.push_poses(runner, records)
                self._draw_charts()
                self.perturbation.sync_gain_sliders(records[-1].gains)
                if self.demo.progress(s):  # the demo ended: back to real time, then its result
                    self.simulation.set_speed_now("1x")
                    self.demo.finish(s.controller.name)
            self.view.draw_bodies(runner)
            page.show(self.status, steady_box(self._status_text(runner), STATUS_MIN_EM))
            page.show(self.message_md, messages_text(runner.current_messages(), s.scene.name))
            if runner.frames % 10 == 0:
                self.recorder.draw()
            if runner.frames % 30 == 0:
                self.density.draw()
        self.server.flush()
        self.frames_with_news += page.changed
        self._frame_costs.append((time.perf_counter() - t0) * 1e3)
        del self._frame_costs[:-FRAME_COSTS_KEPT]

    def _add_records(self, runner: LabRunner, records: list[StepRecord]) -> None:
        """Every step's record to the components that keep a window of it."""
        for r in records:
            self.density.add(r)
            self.live.add(r)
            self.theory.add(r)
            self.view.add(r)
            self.push.add(r)
            self.demo.add(r)
        for r in runner.twin_records:
            self.live.add_twin(r)
            self.view.add_twin(r)
            self.demo.add_twin(r)
        self._last_record = records[-1]

    def _draw_charts(self) -> None:
        twin = self.runner.twin is not None and self.live.twin.count > 0
        if twin != self.twin_shown:
            self._show_charts(twin)
        self.live.draw(twin)
        self.theory.draw()
        self.demo.draw(twin)

    def _status_text(self, runner: LabRunner) -> str:
        s = runner.session
        state = "playing" if runner.playing else "paused"
        last = self._last_record  # what the last step met (the schedule is not asked again)
        in_force = (
            "off"
            if last is None
            else perturbation_text(
                float(last.angle_deg),
                [float(g) for g in last.gains],
                float(getattr(s.env, "curl", 0.0) or 0.0),
                s.perturbation.manual,
            )
        )
        measured = runner.sim_speed if runner.measured_s >= MIN_MEASURED_S else None
        speed = speed_text(runner.speed, measured, runner.step_ms, s.env.control_dt)
        fps = f" | page {runner.fps:.0f} fps" if measured is not None else ""
        self.perturbation.show_in_force(s, in_force)
        self.controller.show_paused(s)
        paused = " | adaptation paused (guard storm)" if s.controller.paused else ""
        twin = runner.twin
        return (
            f"**{s.scene.name}** ({state}) | step {s.step_count} | episode {s.episode} | "
            f"return {s.episode_return:.1f} | controller {self.controller.condition} | "
            f"perturbation {in_force}{paused} | {speed}{fps}"
            + (f" | No-Adaptation twin: return {twin.episode_return:.1f}" if twin else "")
        )


def serve(
    scene: str | Path = "pointmass-aftereffect",
    host: str = "127.0.0.1",
    port: int = 8080,
    overrides: Sequence[str] = (),
    seed: int | None = None,
    block: bool = True,
    environment_map: bool = True,
    recordings_dir: Path = RECORDINGS_DIR,
    playing: bool = True,
    condition: str | None = None,
    replay: Path | None = None,
) -> LabApp:
    """Start the live lab on `scene` and print its URL.

    Binds 127.0.0.1 unless `host` says otherwise (then a warning is printed). The port must be
    free (ValueError for a bad host or port, OSError for a port in use; `port=0` picks a free
    one); WebSocket handshakes from another page's Origin are refused. With `block=True` it
    runs until Ctrl-C (or SIGTERM/SIGHUP, which the command line turns into the same), then
    stops the loop, closes any open recording and stops the server; otherwise it returns the
    running LabApp (call `.stop()`). Raises SceneError for a scene that does not load,
    CheckpointError for a checkpoint that does not fit. `condition` names the condition that
    `overrides` came from (`rwm-paper`), for the status line. `replay`: a recording to open
    in the Replay folder at once, on its own scene (RecordingError when it cannot be replayed).
    """
    from rwm_lab.sim.preflight import check_env

    if replay is not None:
        from rwm_lab.sinks.readback import load_recording

        loaded = load_recording(replay).scene
    else:
        loaded = load_scene(scene, overrides)
    check_bind(host, port)
    check_env(loaded, seed)  # before the port is taken: a scene that does not fit costs nothing
    if host not in LOCAL_HOSTS:
        print(
            f"rwm-lab: WARNING: serving on {host}: anyone who can reach this machine on port "
            f"{port} can watch and control the lab (there is no authentication)"
        )
    server = start_server(host, port)
    if not environment_map:
        server.scene.configure_environment_map(hdri=None)
    try:
        app = LabApp(
            server,
            loaded,
            seed=seed,
            recordings_dir=recordings_dir,
            playing=playing,
            condition=condition,
        )
    except BaseException:
        server.stop()
        raise
    if replay is not None and not app.replay.open(Path(replay)):
        app.stop()
        raise ValueError(app.replay.md.content.removeprefix("refused: "))
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{server.get_port()}"
    if not block:
        app.start()
        print(f"rwm-lab: serving scene {loaded.name!r} at {url} (Ctrl-C to stop)", flush=True)
        return app
    _run_until_interrupted(app, f"rwm-lab: serving scene {loaded.name!r} at {url} (Ctrl-C to stop)")
    return app


def _run_until_interrupted(app: LabApp, banner: str) -> None:
    """Run the loop until Ctrl-C (or the loop stops), then close what is open and say where
    an open recording went."""
    try:  # from the loop's start: a Ctrl-C at any moment closes what is open
        app.start()
        print(banner, flush=True)
        while app.runner.running:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("rwm-lab: stopping", flush=True)
    finally:
        app.runner.stop()  # the loop is still: what is open now is what stop() closes
        open_recording = app.recording.path if app.recording is not None else None
        app.stop()
        if open_recording is not None:
            print(f"rwm-lab: recording saved to {open_recording}", flush=True)
