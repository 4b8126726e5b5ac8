"""The live lab: a viser page over a running Session (`rwm-lab serve`).

The page draws the scene's MuJoCo model, live plots and a status line, and offers the controls
of the README (labels are a public interface: tests and docs refer to them). Callbacks only
enqueue: session commands go through `LabRunner.submit` (validated at once, applied by the
loop), everything else through `LabRunner.call`, which the loop thread runs between steps.
Slow work (building a scene) happens in a worker thread and is swapped in by the loop, so a
scene that fails to build leaves the old one running.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import errno
import ipaddress
import math
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import replace as dc_replace
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import viser

from rwm_lab.config.scene import PROJECT_DIR, Scene, available_scenes, load_scene
from rwm_lab.core.metrics import TrajectoryDensity
from rwm_lab.core.two_state import fit_two_state
from rwm_lab.panel.geometry import BodyNodes, GeomSpec, PoseBlend, follow_body, geom_specs
from rwm_lab.panel.plots import (
    LARGE_PLOT_ASPECT,
    LOG_FLOOR,
    PLOT_ASPECT,
    PlotVariants,
)
from rwm_lab.panel.plots import series as _plot_series
from rwm_lab.panel.runner import MIN_MEASURED_S, LabRunner
from rwm_lab.panel.text import (
    SPEED_CHOICES,
    SPEED_HINT,
    messages_text,
    perturbation_text,
    speed_from_choice,
    speed_text,
    theory_text,
)
from rwm_lab.sim.commands import gain_span
from rwm_lab.sim.conditions import (
    CONDITIONS,
    Condition,
    condition_names,
    condition_scene,
    parse_condition,
)
from rwm_lab.sim.session import CONTROLLERS, PERTURBATION_MODES, Session, StepRecord
from rwm_lab.sinks.reaches import ReachSeries, reach_phase, summarise

RECORDINGS_DIR = PROJECT_DIR / "recordings"
LR_RANGE = (1e-6, 1.0)
"""The learning-rate field's range (SGD controllers use ~0.3); the core may accept less."""
GAIN_RANGE = (0.0, 2.0)
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
ROTATION_MAGNITUDE, GAIN_MAGNITUDE, CURL_MAGNITUDE = 45.0, 0.5, 10.0
"""Defaults of the magnitude field: degrees for a rotation, the spread p of the gains, the curl
field's strength (N s/m)."""
DEMO_SCHEDULE = {
    "mode": "rotation",
    "rotation_deg": 45.0,
    "offset_steps": 2560,
    "on_steps": 10240,
    "off_steps": 5120,
    "cycles": 1,
}
"""After-effect demo schedule for point-mass scenes whose own schedule is not a rotation."""
TWIN_LABEL = "No-Adaptation twin"
"""The checkbox that runs a second body (same seed and perturbation, controller none)."""
TWIN_OPACITY = 0.3
TWIN_OFFSET = np.array([0.0, 1.2, 0.0])
"""Where a dm_control body's ghost walks: beside the adapted one (behind it, seen from the
side camera), each followed on its own so that both stay in view however far apart they walk
(the View folder says how far); the point mass's ghost shares the workspace (its path is what
differs)."""
ADAPTIVE = ("rwm", "jacobian", "identify")
"""Controllers that learn (or estimate) something: `Reset controller` applies to them."""
TWIN_COLOUR = "rgba(90, 90, 90, 0.7)"
"""The twin's series: grey, as its ghost (the reach plot's rotation is orange)."""


THEORY_LABEL = "Theory gauge"
THEORY_OFF_TEXT = "off: tick the gauge to measure Theorem 1's quantities on every step"


class Rolling:
    """The last `n` rows of a (n, width) table of floats (the plots' rolling window)."""

    def __init__(self, n: int, width: int):
        self.data = np.zeros((n, width))
        self.count = 0

    def append(self, row: Sequence[float]) -> None:
        self.data[self.count % len(self.data)] = row
        self.count += 1

    def view(self) -> np.ndarray:
        """(min(count, n), width), oldest first."""
        n = len(self.data)
        if self.count <= n:
            return self.data[: self.count]
        i = self.count % n
        return np.concatenate([self.data[i:], self.data[:i]])

    def clear(self) -> None:
        self.count = 0


def clamp(value, low: float, high: float, what: str) -> tuple[float, str | None]:
    """(value clamped to [low, high], a message if it had to be changed or was refused)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return (
            low,
            f"{what}={value!r} is not a number; set to {low:g} (accepted: [{low:g}, {high:g}])",
        )
    if not math.isfinite(v):
        return (
            low,
            f"{what}={value!r} is not finite; set to {low:g} (accepted: [{low:g}, {high:g}])",
        )
    if v < low or v > high:
        c = min(max(v, low), high)
        return c, f"{what}={v:g} is out of range; clamped to {c:g} (accepted: [{low:g}, {high:g}])"
    return v, None


@dataclass
class _Recording:
    recorder: object
    path: Path
    sink: object = None


COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2")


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
        self.seed = seed
        self.recordings_dir = Path(recordings_dir)
        self.window = window
        self.scene_sources = dict(scene_sources or available_scenes())
        self.scene_sources.setdefault(scene.name, scene.path)
        self._initial_scene = scene
        self.recording: _Recording | None = None
        self.last_recording: Path | None = None
        self._loading = threading.Lock()
        self._scene_gui: list = []
        self._task_nodes: dict = {}
        self._frame_costs: list[float] = []
        self.frames_with_news = 0
        """Frames drawn that changed what the page shows (new steps or new text): viser sends
        nothing for a frame that changes nothing (at 1x on a dm_control scene, a third of the
        30 frames a second fall between two 50 ms agent steps)."""
        self._changed = False
        self._demo_end: int | None = None
        self._node_serial = 0
        server.scene.set_up_direction("+z")
        session = Session(scene, seed=seed)
        self.runner = LabRunner(session, self._on_frame, frame_hz=frame_hz, playing=playing)
        self._twin_shown = False
        self._demo_controller = "rwm"
        self._theory_sink = None
        self._condition = condition or session.controller.name
        """The condition in force, as named (`rwm-paper`, `rwm[lr=0.01]`, ...)."""
        self._removed_mode: str | None = None
        self._build_gui(session)
        self._install_scene(session, geom_specs(session.env.model))
        self._sync_widgets(session)
        self.magnitude.value = self._default_magnitude(session.scene.perturbation.mode)
        self._stop_schedule_at_start(session.scene)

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
        self._stop_recording("server stopped")
        self.server.stop()

    @property
    def frame_cost_ms(self) -> list[float]:
        """Python-side cost of each recent frame update, milliseconds."""
        return list(self._frame_costs)

    # ---- GUI -------------------------------------------------------------------------------------
    def _build_gui(self, session: Session) -> None:
        gui = self.server.gui
        self.status = gui.add_markdown("starting...")
        self.result_md = gui.add_markdown("")
        """The last demo's result, at the top where the eye is when it ends (this scene's run
        only: a switch clears it)."""
        self.message_md = gui.add_markdown("")
        with gui.add_folder("Simulation"):
            self.scene_dd = gui.add_dropdown(
                "Scene", tuple(self.scene_sources), initial_value=session.scene.name
            )
            self.play_btn = gui.add_button("Play")
            self.pause_btn = gui.add_button("Pause")
            self.step_btn = gui.add_button("Single step")
            self.speed = gui.add_dropdown(
                "Speed", SPEED_CHOICES, initial_value="1x", hint=SPEED_HINT
            )
            self.reset_episode_btn = gui.add_button("Reset episode")
        with gui.add_folder("View", expand_by_default=True):
            self.large_plots = gui.add_checkbox("Large plots (projector)", False)
            self.follow = gui.add_checkbox("Follow agent", True)
            self.pred_gain = gui.add_slider("Prediction error scale", 1.0, 1000.0, 1.0, 100.0)
            self.legend_md = gui.add_markdown(
                "Point mass: blue = actual path; orange = the positions F predicted one step "
                "ahead, their error to the actual path magnified by the scale above; grey = "
                "the No-Adaptation twin's path (when ticked)."
            )
            self.twin_view_md = gui.add_markdown("", visible=False)
            """Walker / humanoid with a twin: where the ghost is drawn and how far apart the
            two bodies really are."""
        with gui.add_folder("Controller"):
            self.controller_dd = gui.add_dropdown(
                "Controller",
                self._condition_names(session),
                initial_value=session.controller.name,
                hint="A condition of the lab's registry (the same names as `rwm-lab record "
                "--controller`). none: No Adaptation. rwm: the paper's pi_c with the scene's "
                "settings. jacobian: Theorem 1's law. identify: F's Jacobian identifies each "
                "actuator's gain and the correction cancels it. oracle: told the perturbation, "
                "the best any correction within the action bound can do. A condition with its "
                "own settings (rwm-paper, ...) restarts the scene.",
            )
            self.condition_txt = gui.add_text(
                "Condition",
                session.controller.name,
                hint="A condition with fields, e.g. rwm[lr=0.01;leak=0.1] (Enter applies it; "
                "fields other than the scene's restart the scene).",
            )
            self.controller_md = gui.add_markdown("")
            """What the selected condition is (the registry's help line)."""
            self.rwm_cb = gui.add_checkbox("RWM", session.controller.name == "rwm")
            self.twin_cb = gui.add_checkbox(
                TWIN_LABEL,
                False,
                hint="Run a second body with the same seed and perturbation and no controller, "
                "drawn as a grey ghost; ticking it restarts the scene with its twin (the "
                "controller and a stopped schedule are kept).",
            )
            self.lr = gui.add_number(
                "RWM learning rate",
                _in_lr_range(session.scene.controller.lr),
                min=LR_RANGE[0],
                max=LR_RANGE[1],
                step=1e-6,
            )
            self.reset_ctrl_btn = gui.add_button("Reset controller")
        with gui.add_folder("Perturbation"):
            self.mode_dd = gui.add_dropdown(
                "Perturbation mode",
                PERTURBATION_MODES,
                initial_value=session.scene.perturbation.mode,
                hint="The kind in force; choosing one sets the scene's schedule to it (off: "
                "no schedule).",
            )
            self.in_force_md = gui.add_markdown("")
            """In words: what acts on the body now, and whether the schedule runs."""
            self.magnitude = gui.add_number(
                "Magnitude", self._default_magnitude(session.scene.perturbation.mode), step=0.01
            )
            self.inject_btn = gui.add_button("Inject perturbation")
            self.remove_btn = gui.add_button("Remove perturbation")
            self.resume_btn = gui.add_button("Resume schedule", visible=False)
            """Shown after `Remove perturbation`, which stops the schedule too."""
            self.drift_speed = gui.add_slider("Drift speed", 0.1, 10.0, 0.1, 1.0)
            self.gains_folder = gui.add_folder("Actuator gains", expand_by_default=False)
        with gui.add_folder("After-effect demo") as self.demo_folder:
            self.demo_btn = gui.add_button("Run after-effect demo")
            self.demo_md = gui.add_markdown(DEMO_IDLE_TEXT)
            self._reach_plots = PlotVariants(
                gui, self.demo_folder, "reach error (deg)", "reach", "error (deg)", order=1e4
            )
        with gui.add_folder("Recording"):
            self.rec_start_btn = gui.add_button("Start recording")
            self.rec_stop_btn = gui.add_button("Stop recording")
            self.rec_md = gui.add_markdown("not recording")
        with gui.add_folder("Trajectory density", expand_by_default=False):
            self.density_md = gui.add_markdown("no steps yet")
            self.density_img = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="density")
        with gui.add_folder(
            "Theorem 1 (live)", expand_by_default=session.scene.run.theory
        ) as self.theory_folder:
            self.theory_cb = gui.add_checkbox(
                THEORY_LABEL,
                session.scene.run.theory,
                hint="Per step: L = ||dF/da||, alpha = sigma_min(dF/da), the bound "
                "sqrt(eps^2 + P^2/alpha^2) on the latent error and whether alpha > L P holds "
                "(one action Jacobian of F per step: slower on the walker).",
            )
            self.theory_md = gui.add_markdown(THEORY_OFF_TEXT)
            self._theory_plots = PlotVariants(
                gui,
                self.theory_folder,
                "Theorem 1: measured error vs bound",
                "step",
                "log10 ||e||",
                order=2e4,
            )
        with gui.add_folder("Live plots") as self.plots_folder:
            # One chart per series layout, never re-configured (see rwm_lab.panel.plots).
            # y_soft: the axis reaches at least this far (0 for quantities >= 0, so a steady
            # value is seen against 0, not zoomed into its rounding noise)
            self._plot_variants = {
                key: PlotVariants(
                    gui, self.plots_folder, title, "step", y_label, order=3e4 + i, y_soft=soft
                )
                for i, (key, title, y_label, soft) in enumerate(
                    (
                        ("reward", "reward", "reward / step", (0.0, None)),
                        ("latent_error", "latent error (log10)", "log10 mean sq.", (None, None)),
                        ("ac", "|a_c|", "action units", (0.0, 0.01)),
                        ("gains", "gains (1 + p)", "gain", (0.0, 1.2)),
                        ("rotation", "rotation (deg)", "degrees", (None, None)),
                    )
                )
            }
        self._wire_callbacks()

    def _wire_callbacks(self) -> None:
        r = self.runner

        def user(fn):  # programmatic assignments (client None) only mirror state: ignore them
            def cb(event) -> None:
                if event.client is not None:
                    fn(event)

            return cb

        self.play_btn.on_click(lambda _: r.play())
        self.pause_btn.on_click(lambda _: r.pause())
        self.step_btn.on_click(lambda _: r.single_step())
        self.speed.on_update(user(lambda _: r.set_speed(speed_from_choice(self.speed.value))))
        self.reset_episode_btn.on_click(lambda _: self._submit("reset_episode"))
        self.scene_dd.on_update(user(lambda _: self.switch_scene(self.scene_dd.value)))
        self.controller_dd.on_update(user(lambda _: self.set_condition(self.controller_dd.value)))
        self.condition_txt.on_update(user(lambda _: self.set_condition(self.condition_txt.value)))
        self.rwm_cb.on_update(
            user(lambda _: self._set_controller("rwm" if self.rwm_cb.value else "none"))
        )
        self.lr.on_update(user(lambda _: self._set_lr()))
        self.reset_ctrl_btn.on_click(lambda _: self._submit("reset_controller"))
        self.mode_dd.on_update(user(lambda _: self._set_mode(self.mode_dd.value)))
        self.inject_btn.on_click(lambda _: self._inject())
        self.remove_btn.on_click(lambda _: self._remove_perturbation())
        self.resume_btn.on_click(lambda _: self._resume_schedule())
        self.twin_cb.on_update(user(lambda _: self._set_twin(bool(self.twin_cb.value))))
        self.theory_cb.on_update(
            user(lambda _: r.call(lambda _: self._set_theory(bool(self.theory_cb.value))))
        )
        self.large_plots.on_update(lambda _: self._set_plot_size())
        self.drift_speed.on_update(user(lambda _: self._set_drift_speed()))
        self.demo_btn.on_click(lambda _: self.run_aftereffect_demo())
        self.rec_start_btn.on_click(lambda _: r.call(lambda _: self._start_recording()))
        self.rec_stop_btn.on_click(lambda _: r.call(lambda _: self._stop_recording("stopped")))

    def _submit(self, command: str, /, **kwargs) -> bool:
        try:
            self.runner.submit(command, **kwargs)
            return True
        except ValueError as exc:
            self.runner.note(f"refused: {exc}", warning=True)
            return False

    def _set_controller(self, name: str) -> None:
        if self._submit("set_controller", name=name):
            self._condition = name
            self._show_controller(name, name)

    @staticmethod
    def _condition_names(session: Session) -> tuple[str, ...]:
        """The registry's conditions this scene can run (`online` needs a TD-MPC2 agent)."""
        return condition_names(session.scene)

    def set_condition(self, text: str) -> None:
        """A condition of the registry, `name` or `name[field=value;...]`: a plain controller is
        switched live (it keeps what it learned); one with its own settings restarts the scene
        with them (said in the messages). Bad text is refused with what is accepted."""
        text = str(text).strip()
        try:
            cond, label = parse_condition(text)
            if cond.fields:
                condition_scene(self.session.scene, cond)  # validated now, not in the thread
        except ValueError as exc:
            self.runner.note(f"refused: {exc}", warning=True)
            self._show_controller(self._condition, self.session.controller.name)
            return
        if cond.controller == "online" and self.session.scene.agent.kind != "tdmpc2":
            self.runner.note(
                f"refused: condition 'online' needs a TD-MPC2 agent; scene "
                f"{self.session.scene.name!r} has agent.kind = "
                f"{self.session.scene.agent.kind!r}",
                warning=True,
            )
            self._show_controller(self._condition, self.session.controller.name)
            return
        if not cond.fields and cond.controller in CONTROLLERS:
            self._set_controller(cond.controller)
            self._condition = label
            return
        self.runner.note(
            f"restarting {self.session.scene.name} with condition {label} (its controller "
            "settings differ from the scene's)"
        )
        self.switch_scene(self.session.scene.name, condition=label)

    def _show_controller(self, condition: str, controller: str) -> None:
        """Mirror the condition in force in the widgets; show only the controls that apply."""
        name = condition.partition("[")[0]
        if name in self.controller_dd.options and self.controller_dd.value != name:
            self.controller_dd.value = name
        if self.condition_txt.value != condition:
            self.condition_txt.value = condition
        self.rwm_cb.value = controller == "rwm"
        self.lr.visible = controller == "rwm"
        self.reset_ctrl_btn.visible = controller in ADAPTIVE
        cond = CONDITIONS.get(name)
        help_ = cond.help if cond is not None else ""
        fields = condition[len(name) :]
        self.controller_md.content = (
            f"**{condition}**: {help_}" + (f" (with {fields})" if fields else "")
            if help_
            else f"**{condition}**"
        )

    def _set_lr(self) -> None:
        lr, msg = clamp(self.lr.value, *LR_RANGE, "RWM learning rate")
        if msg:
            self.runner.note(msg, warning=True)
            self.lr.value = lr
        self._submit("set_lr", lr=lr)

    def _default_magnitude(self, mode: str) -> float:
        """Degrees for a rotation, N s/m for a curl; for gains the scene's own damaging range
        (max |gain_low|, |gain_high|: `Inject` then draws p ~ U[gain_low, gain_high])."""
        if mode == "curl":
            return CURL_MAGNITUDE
        if mode == "rotation":
            return ROTATION_MAGNITUDE
        base = getattr(self, "_base_perturbation", None)
        span = gain_span(base) if base is not None else GAIN_MAGNITUDE
        return round(span, 3) if span > 0 else GAIN_MAGNITUDE

    def _remove_perturbation(self) -> None:
        """All of it: the manual override and the scene's schedule (mode off), until `Resume
        schedule`."""
        mode = self.session.scene.perturbation.mode
        if self._submit("remove_perturbation") and mode != "off":
            self._removed_mode = mode
            if self._submit("set_perturbation_mode", mode="off"):
                self._schedule_mode = "off"
                self.mode_dd.value = "off"
                self.resume_btn.visible = True
                self.runner.note(f"perturbation removed, schedule ({mode}) stopped")
        elif mode == "off":
            self.mode_dd.value = "off"  # a manual one removed, the schedule already stopped
            base = self._base_perturbation.mode
            if base != "off" and not self._removed_mode:  # stopped at start: still resumable
                self._removed_mode = base
            self.resume_btn.visible = bool(self._removed_mode)

    def _stop_schedule_at_start(self, scene: Scene) -> None:
        """A scene with `run.serve_schedule = "stopped"` opens as if `Remove perturbation` had
        been clicked: nothing acts until the user injects one or resumes the schedule."""
        mode = scene.perturbation.mode
        if scene.run.serve_schedule != "stopped" or mode == "off":
            return
        if self._submit("set_perturbation_mode", mode="off"):
            self._removed_mode = mode
            self._schedule_mode = "off"
            self.mode_dd.value = "off"
            self.resume_btn.visible = True
            self.runner.note(
                f"the scene's schedule ({mode}) is stopped at start: nothing perturbs the "
                "body until Inject perturbation, or Resume schedule runs the scene's"
            )

    def _resume_schedule(self) -> None:
        mode = getattr(self, "_removed_mode", None) or self._base_perturbation.mode
        if self._submit("remove_perturbation") and self._submit("set_perturbation_mode", mode=mode):
            self.mode_dd.value = mode
            self.resume_btn.visible = False
            self.runner.note(f"schedule ({mode}) resumed")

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
        self._remove_ghost()

    def _set_plot_size(self) -> None:
        large = bool(self.large_plots.value)
        aspect = LARGE_PLOT_ASPECT if large else PLOT_ASPECT
        self.server.gui.configure_theme(control_width="large" if large else "medium")
        for variants in self._all_variants():
            variants.set_aspect(aspect)

    def _all_variants(self) -> list[PlotVariants]:
        return [*self._plot_variants.values(), self._reach_plots, self._theory_plots]

    @property
    def plots(self) -> dict:
        """The live plots shown now: reward, latent_error, ac, gains (and rotation)."""
        return {
            k: v.active for k, v in self._plot_variants.items() if v.key is not None and v.visible
        }

    @property
    def reach_plot(self):
        return self._reach_plots.active

    @property
    def theory_plot(self):
        return self._theory_plots.active

    def _set_theory(self, on: bool, session: Session | None = None) -> None:
        """Loop thread: attach Theorem 1's gauge to the loop (first among the sinks, so that an
        open recording gets `theory/*` too), or detach it."""
        session = session or self.session
        if self._theory_sink is not None and self._theory_sink in self.runner.sinks:
            self.runner.sinks.remove(self._theory_sink)
        self._theory_sink = None
        if on:
            from rwm_lab.sinks.theory import TheorySink

            try:
                self._theory_sink = TheorySink(session)
            except Exception as exc:  # noqa: BLE001 - said; the loop goes on without it
                self.runner.note(
                    f"theory gauge unavailable: {type(exc).__name__}: {exc}", warning=True
                )
                on = False
            else:
                self.runner.sinks.insert(0, self._theory_sink)
        if self.theory_cb.value != on:
            self.theory_cb.value = on
        self._theory.clear()
        self._show(self.theory_md, theory_text(None) if on else THEORY_OFF_TEXT)

    def _update_theory(self, s: Session) -> None:
        sink = self._theory_sink
        if sink is None or not sink.latest or not self._theory.count:
            return
        t = self._theory.view()
        err = np.log10(np.maximum(np.nan_to_num(t[:, 1], nan=LOG_FLOOR), LOG_FLOOR))
        # A bound not known yet (epsilon before any unperturbed step) or infinite (alpha = 0) is
        # not drawn at all (the text says why), never as a value at the floor; the chart shows
        # the steps since the bound became known.
        known = np.isfinite(t[:, 2]) & (t[:, 2] > 0)
        if not known[-1]:
            plot = self._theory_plots.use(("measured",), THEORY_SERIES[:1])
            plot.data = (t[:, 0], err)
        else:
            k = int(np.flatnonzero(~known)[-1]) + 1 if not known.all() else 0
            plot = self._theory_plots.use((), THEORY_SERIES)
            plot.data = (t[k:, 0], err[k:], np.log10(t[k:, 2]))
        self._show(self.theory_md, theory_text(sink.latest))

    def _set_mode(self, mode: str) -> None:
        # Degrees for a rotation, a spread p in [0, 1] for gains: reset the field when it changes.
        unit_changed = (mode in ("rotation", "curl")) != (abs(self.magnitude.value) > 1.0)
        if self._submit("set_perturbation_mode", mode=mode):
            self._schedule_mode = mode
            self.resume_btn.visible = mode == "off" and self._base_perturbation.mode != "off"
            if unit_changed:
                self.magnitude.value = self._default_magnitude(mode)

    def _inject(self) -> None:
        """A manual perturbation of the current mode's kind, `Magnitude` strong. With the
        schedule removed (mode off), the kind the scene's schedule used: a point mass's
        rotation stays a rotation (`set_rotation`), gains are drawn from the scene's range."""
        mode = self._schedule_mode
        if mode == "off":
            mode = getattr(self, "_removed_mode", None) or self._base_perturbation.mode
            if mode == "rotation":
                value, msg = clamp(self.magnitude.value, -180.0, 180.0, "rotation (deg)")
                if msg:
                    self.runner.note(msg, warning=True)
                    self.magnitude.value = value
                if self._submit("set_rotation", angle_deg=value):
                    self.mode_dd.value = "rotation"  # the kind in force (the schedule stays off)
                return
            mode = "off" if mode == "curl" else mode
        rotation = mode == "rotation"
        low, high = (-180.0, 180.0) if rotation else (0.0, max(1.0, self._default_magnitude(mode)))
        what = "rotation magnitude (deg)" if rotation else "gain magnitude p"
        if mode == "curl":
            low, high, what = -100.0, 100.0, "curl strength (N s/m)"
        value, msg = clamp(self.magnitude.value, low, high, what)
        if msg:
            self.runner.note(msg, warning=True)
            self.magnitude.value = value
        if self._submit("inject_perturbation", magnitude=value) and mode != self.mode_dd.value:
            self.mode_dd.value = mode if mode != "off" else "step"  # the kind in force

    def _set_gains(self) -> None:
        gains = []
        for slider in self._gain_sliders:
            g, msg = clamp(slider.value, *GAIN_RANGE, slider.label)
            if msg:
                self.runner.note(msg, warning=True)
                slider.value = g
            gains.append(g)
        self._submit("set_gains", gains=gains)

    def _set_drift_speed(self) -> None:
        speed, msg = clamp(self.drift_speed.value, 0.1, 10.0, "drift speed")
        if msg:
            self.runner.note(msg, warning=True)

        self._submit("set_drift_speed", factor=speed)

    # ---- scenes ----------------------------------------------------------------------------------
    def switch_scene(
        self, name: str, demo: bool = False, condition: str | None = None, keep: bool = False
    ) -> None:
        """Build scene `name` in a worker thread; the loop swaps it in, or the old one stays.
        `condition`: run it with that condition of the registry; `keep`: a restart of the
        running scene that keeps its controller and its schedule as they are now."""
        if name not in self.scene_sources:
            self.runner.note(
                f"refused: unknown scene {name!r}; accepted: {', '.join(self.scene_sources)}",
                warning=True,
            )
            return
        if not self._loading.acquire(blocking=False):
            self.runner.note(f"still loading a scene; {name!r} ignored", warning=True)
            self.scene_dd.value = self.session.scene.name
            return
        if keep:
            s = self.session
            condition = self._condition
            keep_scene = s.scene  # with the schedule mode and drift speed in force now
        else:
            keep_scene = None
        threading.Thread(
            target=self._build_scene,
            args=(name, demo, condition, keep_scene),
            daemon=True,
            name=f"rwm-lab-build-{name}",
        ).start()

    def run_aftereffect_demo(self, controller: str = "rwm") -> None:
        """Restart the point-mass scene on its baseline -> rotation -> washout schedule, with
        `controller` (the button: RWM; benchmarks also time No Adaptation)."""
        if self.session.scene.env.kind != "pointmass":
            self.runner.note(
                "refused: the after-effect demo needs a point-mass scene", warning=True
            )
            return
        self._demo_controller = controller
        self.switch_scene(self.session.scene.name, demo=True)

    def _build_scene(
        self, name: str, demo: bool, condition: str | None = None, keep_scene: Scene | None = None
    ) -> None:
        old = self.session.scene.name
        try:
            try:
                if keep_scene is not None:
                    scene = keep_scene
                elif name == self._initial_scene.name:
                    scene = self._initial_scene
                else:
                    scene = load_scene(self.scene_sources[name])
                cond: Condition | None = None
                if condition is not None:
                    cond = parse_condition(condition)[0]
                    scene = condition_scene(scene, cond)
                controller = cond.controller if cond is not None else None
                if demo:
                    p = scene.perturbation
                    if p.mode != "rotation" or p.cycles < 1:
                        scene = scene.replace("perturbation", **DEMO_SCHEDULE)
                    controller, condition = self._demo_controller, self._demo_controller
                if demo:
                    self.demo_md.content = "building the demo..."
                twin = None
                if self.twin_cb.value:  # first: the session then starts from the same torch seed
                    twin = Session(scene, controller="none", seed=self.seed)
                if controller == "online":
                    from rwm_lab.sim.conditions import condition_session

                    session = condition_session(scene, "online", self.seed or scene.run.seed)
                else:
                    session = Session(scene, controller=controller, seed=self.seed)
                specs = geom_specs(session.env.model)
            except Exception as exc:  # noqa: BLE001 - any failure keeps the old scene running
                self.runner.note(
                    f"scene {name!r} failed to load, still running {old!r}: "
                    f"{type(exc).__name__}: {exc}",
                    warning=True,
                )
                self.scene_dd.value = old
                return
            label = condition or session.controller.name
            done = threading.Event()
            self.runner.call(
                lambda r: self._swap(session, specs, demo, done, twin, label, keep_scene)
            )
            done.wait(30.0)
        finally:
            self._loading.release()

    def _swap(
        self,
        session: Session,
        specs,
        demo: bool,
        done: threading.Event,
        twin=None,
        condition: str | None = None,
        keep_scene: Scene | None = None,
    ) -> None:
        """Loop thread: put the built session in place, or keep the old one if it cannot be drawn."""
        old = self.runner.session
        try:
            removed = getattr(self, "_removed_mode", None)
            base = self._base_perturbation
            self._stop_recording("scene switched")
            try:
                self._install_scene(session, specs)
            except Exception as exc:  # noqa: BLE001 - redraw the old scene and keep running it
                self.runner.note(
                    f"scene {session.scene.name!r} could not be drawn, still running "
                    f"{old.scene.name!r}: {type(exc).__name__}: {exc}",
                    warning=True,
                )
                self._install_scene(old, geom_specs(old.env.model))
                self.scene_dd.value = old.scene.name
                return
            if keep_scene is not None:
                self._base_perturbation = base  # the scene's own schedule, not the one in force
            else:
                self._removed_mode = None
            self._condition = condition or session.controller.name
            self._sync_widgets(session)  # first: whoever sees the new session sees its widgets
            if demo:  # pace first: whoever sees the new session sees the demo's speed with it
                p = session.scene.perturbation
                self._demo_end = p.offset_steps + p.on_steps + (p.off_steps or p.on_steps)
                self.demo_md.content = "demo running: baseline"
                self.speed.value = "max"
                self.runner.set_speed_now(math.inf)
                self.runner.set_playing_now(True)
            if twin is not None:
                self._add_ghost(session, specs)
            self.runner.replace_session(session, twin)
            if keep_scene is not None:  # noted after the swap: the new run's first message
                mode = session.scene.perturbation.mode
                if mode == "off" and not removed and base.mode != "off":
                    removed = base.mode  # stopped at start or by hand: the scene's is resumable
                schedule = (
                    f"schedule stopped ({removed} removed)"
                    if mode == "off" and removed
                    else f"schedule {mode}"
                )
                self.runner.note(
                    ("restarted with its No-Adaptation twin" if twin is not None else "restarted")
                    + f"; kept: the {self._condition} controller, {schedule}"
                )
                if mode == "off" and removed:
                    self._removed_mode = removed
                    self.resume_btn.visible = True
            elif condition and condition != session.scene.controller.name and not demo:
                self.runner.note(f"running condition {condition}")
            if keep_scene is None and not demo:
                self._stop_schedule_at_start(session.scene)
        finally:
            done.set()

    def _install_scene(self, session: Session, specs) -> None:
        """Replace the 3D nodes and the scene-dependent GUI in one atomic update."""
        model = session.env.model
        self._node_serial += 1
        old_nodes = getattr(self, "nodes", None)
        with self.server.atomic():
            nodes = BodyNodes(self.server.scene, model, f"/mujoco{self._node_serial}", specs)
            if old_nodes is not None:
                old_nodes.remove()
            self.nodes = nodes
            self._add_task_nodes(session)
            self._rebuild_scene_gui(session)
        self._follow_body = follow_body(model)
        self._blend, self._ghost_blend = PoseBlend(), PoseBlend()
        self._blend_session: Session | None = None
        self._drawn: dict[str, tuple] = {}
        self._follow = None
        self._pos = Rolling(self.window, 2)
        self._pred = Rolling(self.window, 2)
        self._metrics = Rolling(self.window, 5 + len(session.env.actuator_names))
        self._reaches = Rolling(2000, 3)
        self._reach_phases: list[str] = []
        self._demo_frozen = False
        """After a demo: its reach curve stays as it ended (later reaches are not added)."""
        self._remove_ghost()
        self._twin_metrics = Rolling(self.window, 3)
        self._theory = Rolling(self.window, 3)
        self._set_theory(self.theory_cb.value or session.scene.run.theory, session)
        self._twin_pos = Rolling(self.window, 2)
        self._twin_reaches = Rolling(2000, 2)
        self._twin_phases: list[str] = []
        self._demo_end = None
        self._base_perturbation = session.scene.perturbation
        self._schedule_mode = session.scene.perturbation.mode
        run = session.scene.run
        self._density = TrajectoryDensity.from_config(run)
        self._density_labels = _density_labels(run, self._density)
        self._density_job: threading.Thread | None = None
        self._density_next = 0.0
        self._last_gains = None
        self._last_record: StepRecord | None = None
        # this run's texts only: no result, message or demo line from another scene or run
        self.result_md.content = ""
        self.demo_md.content = DEMO_IDLE_TEXT
        self.density_md.content = "no steps yet"
        self.twin_view_md.visible = False
        self._place_camera(session)

    def _add_ghost(self, session: Session, specs: list[GeomSpec]) -> None:
        """The twin's body, translucent grey (moving bodies only), and its path (point mass)."""
        self._remove_ghost()
        ghost = [
            dc_replace(g, rgba=np.array([0.55, 0.55, 0.55, TWIN_OPACITY], np.float32))
            for g in specs
            if g.body_id != 0
        ]
        root = f"{self.nodes.root_name}_twin"
        self._ghost_blend = PoseBlend()
        self._drawn.pop("ghost", None)
        with self.server.atomic():
            self._ghost = BodyNodes(self.server.scene, session.env.model, root, ghost)
            if "trail" in self._task_nodes:
                self._ghost_trail = self.server.scene.add_line_segments(
                    f"{root}/trail",
                    np.zeros((1, 2, 3), np.float32),
                    (150, 150, 150),
                    thickness=3.0,
                    thickness_units="screen",
                )

    def _remove_ghost(self) -> None:
        ghost = getattr(self, "_ghost", None)
        self._ghost = self._ghost_trail = None
        if ghost is not None:
            ghost.remove()  # its trail hangs under its root

    def _place_camera(self, session: Session) -> None:
        if session.scene.env.kind == "pointmass":  # from above and in front of the targets
            look, pos = np.array([0.0, 0.0, 0.0]), np.array([0.0, -0.22, 0.3])
        else:  # from the side, as dm_control's "side" camera
            look, pos = np.array([0.0, 0.0, 1.0]), np.array([0.5, -4.0, 1.6])
        self.server.initial_camera.look_at = look
        self.server.initial_camera.position = pos
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.position = pos
                client.camera.look_at = look

    def _add_task_nodes(self, session: Session) -> None:
        scene, root = self.server.scene, self.nodes.root_name
        self._task_nodes = {}
        env = session.env
        if not hasattr(env, "targets"):
            return
        for i, (x, y) in enumerate(env.targets):
            self._task_nodes[f"target{i}"] = scene.add_cylinder(
                f"{root}/task/target{i}",
                radius=0.008,
                height=0.001,
                color=(200, 200, 200),
                position=(float(x), float(y), 0.0005),
                cast_shadow=False,
            )
        zero = np.zeros((1, 2, 3), np.float32)
        self._task_nodes["trail"] = scene.add_line_segments(
            f"{root}/task/trail", zero, (40, 90, 220), thickness=3.0, thickness_units="screen"
        )
        self._task_nodes["predicted"] = scene.add_line_segments(
            f"{root}/task/predicted", zero, (240, 140, 20), thickness=2.0, thickness_units="screen"
        )
        self._target_shown = None

    def _rebuild_scene_gui(self, session: Session) -> None:
        for handle in self._scene_gui:
            handle.remove()
        gui = self.server.gui
        names = session.env.actuator_names
        with self.gains_folder:
            self._gain_sliders = [
                gui.add_slider(f"gain {n}", *GAIN_RANGE, 0.01, 1.0) for n in names
            ]
        for s in self._gain_sliders:
            s.on_update(lambda e: self._set_gains() if e.client is not None else None)
        self._scene_gui = list(self._gain_sliders)
        self._gain_labels = tuple(
            [f"gain {n}" for n in names]
            if len(names) <= 6
            else ["gain min", "gain mean", "gain max"]
        )
        planar = session.scene.env.kind == "pointmass"
        for variants in self._all_variants():  # charts the page mounts afresh (no x range kept)
            variants.renew()
        self._plot_variants["rotation"].set_visible(planar)
        self.demo_folder.visible = planar
        self.pred_gain.visible = self.legend_md.visible = planar
        self._twin_shown = False
        self._rotation_range: tuple[float, float] | None = None
        self._show_plots(session, twin=False)
        options = self._condition_names(session)
        if tuple(self.controller_dd.options) != options:
            self.controller_dd.options = options

    def _show_plots(self, session: Session, twin: bool) -> None:
        """Show the charts for this scene (its actuators) and for the twin on or off."""
        v = self._plot_variants
        tw = (_plot_series("No-Adaptation twin", TWIN_COLOUR),) if twin else ()
        v["reward"].use(("twin",) if twin else (), (_plot_series("reward", "#2ca02c"), *tw))
        v["latent_error"].use(
            ("twin",) if twin else (), (_plot_series("latent error", "#d62728"), *tw)
        )
        v["ac"].use((), (_plot_series("|a_c|", "#1f77b4"),))
        v["gains"].use(
            self._gain_labels,
            tuple(_plot_series(lb, c) for lb, c in zip(self._gain_labels, COLOURS * 3)),
        )
        if session.scene.env.kind == "pointmass":
            self._use_rotation_plot(0.0, 0.0)
        self._reach_plots.use(("twin",) if twin else (), _reach_series(twin))
        self._theory_plots.use(("measured",), THEORY_SERIES[:1])
        self._twin_shown = twin

    def _use_rotation_plot(self, low: float, high: float):
        """The rotation plot with a y range that holds [low, high] and 0 (several ticks even
        while the rotation is constant): a new range only when the data leave the old one."""
        r = self._rotation_range
        if r is None or low < r[0] or high > r[1]:
            span = max(abs(low), abs(high), 45.0)
            top = 10.0 * math.ceil(1.1 * span / 10.0)
            r = (-top if low < 0 else -5.0, top if high >= 0 else 5.0)
            self._rotation_range = r
        return self._plot_variants["rotation"].use(
            ("range", *r), (_plot_series("rotation", "#ff7f0e"),), y_range=r
        )

    def _sync_widgets(self, session: Session) -> None:
        """Mirror a new session's settings in the widgets (programmatic: no commands sent)."""
        self.scene_dd.value = session.scene.name
        self._show_controller(self._condition, session.controller.name)
        self.lr.value = _in_lr_range(session.scene.controller.lr)
        self.mode_dd.value = session.scene.perturbation.mode
        self._schedule_mode = session.scene.perturbation.mode
        self.magnitude.value = self._default_magnitude(session.scene.perturbation.mode)
        self.drift_speed.value = 1.0
        self.resume_btn.visible = False

    # ---- recording -----------------------------------------------------------------------------
    def _start_recording(self) -> None:
        """Loop thread: open recordings/<scene>-<time>.rrd and feed it every record."""
        from rwm_lab.sinks.record import RerunRecorder

        if self.recording is not None:
            self.runner.note(f"already recording to {self.recording.path.name}")
            return
        from rwm_lab.sinks.record import check_destination, default_recording_path

        s = self.session
        try:  # a sanitised scene name, always inside the recordings folder
            path = check_destination(default_recording_path(self.recordings_dir, s.scene.name))
            recorder = RerunRecorder(path, s.scene, s.env.actuator_names)
        except (OSError, ValueError) as exc:
            self.runner.note(f"recording refused: {exc}")
            return
        self.recording = _Recording(recorder, path)

        def sink(record: StepRecord) -> None:  # a failed write closes the file at once
            try:
                recorder(record)
            except Exception as exc:  # noqa: BLE001 - reported; the loop goes on
                self._stop_recording(f"write failed: {exc}")

        self.recording.sink = sink
        self.runner.sinks.append(sink)

    def _stop_recording(self, reason: str) -> None:
        rec = self.recording
        if rec is None:
            return
        for sink in (rec.recorder, rec.sink):
            if sink in self.runner.sinks:
                self.runner.sinks.remove(sink)
        try:
            rec.recorder.close()
        except Exception as exc:  # noqa: BLE001 - report it; the panel goes on
            self.runner.note(f"closing {rec.path.name} failed: {exc}")
        self.last_recording = rec.path
        self.recording = None
        if reason != "stopped":
            self.runner.note(f"recording {rec.path.name} closed: {reason}")

    def _recording_text(self) -> str:
        def size(p: Path) -> str:
            n = p.stat().st_size if p.exists() else 0
            return f"{n / 1024:.1f} kB" if n < 1 << 20 else f"{n / (1 << 20):.2f} MB"

        if self.recording is not None:
            p = self.recording.path
            return f"recording `{p.name}` ({size(p)}) in `{p.parent}`"
        if self.last_recording is not None:
            p = self.last_recording
            return f"saved `{p.name}` ({size(p)}) in `{p.parent}`"
        return "not recording"

    # ---- frames (loop thread) ----------------------------------------------------------------------
    def _on_frame(self, runner: LabRunner, records: list[StepRecord]) -> None:
        """Draw a frame on viser's own event loop (viser's asyncio objects are touched from
        one thread only), the loop thread waiting for it; directly if that loop is not up."""
        loop = getattr(
            getattr(self.server, "_websock_server", None), "_background_event_loop", None
        )
        if loop is None or not loop.is_running():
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
        s = runner.session
        self._changed = bool(records)
        with self.server.atomic():
            if records:
                for r in records:
                    self._add_record(r)
                for r in runner.twin_records:
                    self._add_twin_record(r)
                restart = any(r.done for r in records) or s is not self._blend_session
                self._blend_session = s
                self._blend.push(s.sim_time, s.env.data.xpos, s.env.data.xquat, restart)
                if self._ghost is not None and runner.twin is not None:
                    twin = runner.twin.env.data
                    self._ghost_blend.push(s.sim_time, twin.xpos, twin.xquat, restart)
                self._update_follow(s, records)
                self._update_task_nodes(s, records[-1])
                self._update_plots(s)
                self._sync_gain_sliders(records[-1].gains)
                self._update_demo(s)
            self._draw_bodies(runner)
            self._show(self.status, self._status_text(runner))
            self._show(self.message_md, self._messages_text(runner))
            if runner.frames % 10 == 0:
                self._show(self.rec_md, self._recording_text())
            if runner.frames % 30 == 0 and self._density.counts:
                self._update_density(s)
        self.server.flush()
        self.frames_with_news += self._changed
        self._frame_costs.append((time.perf_counter() - t0) * 1e3)
        del self._frame_costs[:-300]

    def _draw_bodies(self, runner: LabRunner) -> None:
        """The bodies at the paced display time, blended between the last two agent steps:
        every frame of paced play moves them, not only frames that follow a step."""
        t = runner.display_time(time.perf_counter())
        for blend, nodes, key in (
            (self._blend, self.nodes, "main"),
            (self._ghost_blend, self._ghost, "ghost"),
        ):
            pose = blend.at(t) if nodes is not None else None
            if pose is None:
                continue
            xpos, xquat, w = pose
            drawn = (blend.pushes, w)
            if self._drawn.get(key) == drawn:
                continue  # the same pose as last frame: nothing to send
            self._drawn[key] = drawn
            nodes.pose(xpos, xquat)
            self._changed = True

    def _show(self, handle, text: str) -> None:
        if handle.content != text:
            handle.content = text
            self._changed = True

    def _update_density(self, s: Session) -> None:
        """Heatmaps (log occupancy) of every condition seen so far, with axes, titles and a
        colour scale: drawn by matplotlib in a worker thread (a figure takes ~0.1 s), shown
        by the frame after it is ready."""
        job = self._density_job
        if job is not None and job.is_alive():
            return
        now = time.perf_counter()
        if now < self._density_next:
            return
        # unpaced, the figure's time is time not spent stepping: drawn less often
        self._density_next = now + DENSITY_EVERY_S * (4 if math.isinf(self.runner.speed) else 1)
        density, labels = self._density, self._density_labels
        counts = {c: v.copy() for c, v in density.counts.items()}
        extent = tuple(density.extent) if len(density.extent or ()) == 4 else None
        if density.axes != "obs":
            labels = density.axis_labels()

        def draw() -> None:
            from rwm_lab.panel.density import density_image

            image = density_image(counts, labels, extent, DENSITY_ORDER)
            self.runner.call(lambda r: self._show_density(density, image, counts, labels))

        self._density_job = threading.Thread(target=draw, daemon=True, name="rwm-lab-density")
        self._density_job.start()

    def _show_density(self, density, image, counts, labels) -> None:
        """Loop thread: publish a drawn density image (unless the scene changed meanwhile)."""
        if density is not self._density:
            return
        self.density_img.image = image
        order = [c for c in DENSITY_ORDER if c in counts] + [
            c for c in counts if c not in DENSITY_ORDER
        ]
        steps = ", ".join(f"{c}: {int(counts[c].sum())} steps" for c in order)
        self.density_md.content = (
            f"x: {labels[0]}, y: {labels[1]}; colour: log(1 + steps per bin); {steps}"
        )

    def _add_record(self, r: StepRecord) -> None:
        self._last_record = r
        self._density.add(r.obs, TrajectoryDensity.condition(r.perturbation_on, r.controller), r.z)
        gains = np.asarray(r.gains, np.float64)
        ac = float(np.linalg.norm(r.ac))
        self._metrics.append([r.step, r.reward, r.latent_error, ac, r.angle_deg, *gains])
        self._add_theory(r)
        if "position" in r.task:
            pos = np.asarray(r.task["position"], np.float64)
            self._pos.append(pos)
            self._pred.append(np.asarray(r.zhat[:2], np.float64))
        # A frame at max speed holds many steps: reaches that end after the demo's schedule
        # (in the frame that finishes it) are not the demo's; after the demo its curve stays.
        past_demo = self._demo_end is not None and r.step >= self._demo_end
        if r.reach is not None and not past_demo and not self._demo_frozen:
            self._reaches.append([r.reach.index, r.reach.directional_error_deg, r.angle_deg])
            self._reach_phases.append(reach_phase(r))

    def _add_theory(self, r: StepRecord) -> None:
        t = r.theory
        if t:
            self._theory.append([r.step, t["error_norm"], t["bound"]])

    def _add_twin_record(self, r: StepRecord) -> None:
        self._twin_metrics.append([r.step, r.reward, r.latent_error])
        if "position" in r.task:
            self._twin_pos.append(np.asarray(r.task["position"], np.float64))
        past_demo = self._demo_end is not None and r.step >= self._demo_end
        if r.reach is not None and not past_demo and not self._demo_frozen:
            self._twin_reaches.append([r.reach.index, r.reach.directional_error_deg])
            self._twin_phases.append(reach_phase(r))

    def _update_follow(self, s: Session, records: list[StepRecord]) -> None:
        target = np.array(s.env.data.xpos[self._follow_body][:2], np.float64)
        if self._follow is None or not self.follow.value:
            self._follow = target if self.follow.value else np.zeros(2)
        else:  # low-pass over simulated time, so the view glides at any speed
            dt = len(records) * s.env.control_dt
            alpha = 1.0 - math.exp(-dt / 0.4)
            self._follow = self._follow + alpha * (target - self._follow)
        offset = np.array([-self._follow[0], -self._follow[1], 0.0])
        self.nodes.set_offset(offset)
        twin = self.runner.twin
        if self._ghost is None or twin is None:
            return
        if s.scene.env.kind == "pointmass":  # one workspace: the paths are what differ
            self._ghost.set_offset(offset)
            return
        # Beside the body, at most TWIN_SHOWN_GAP ahead or behind it: both stay in view
        # however far apart they walk; the View folder gives the real distance.
        own = np.array(s.env.data.xpos[self._follow_body][:2], np.float64)
        other = np.array(twin.env.data.xpos[self._follow_body][:2], np.float64)
        gap = float(other[0] - own[0])
        shown = float(np.clip(gap, -TWIN_SHOWN_GAP, TWIN_SHOWN_GAP))
        shift = np.array([own[0] - other[0] + shown, own[1] - other[1], 0.0])
        self._ghost.set_offset(offset + shift + TWIN_OFFSET)
        self._twin_gap = gap
        if self.runner.frames % 10 == 0 or not self.twin_view_md.visible:
            where = "ahead of" if gap > 0 else "behind"
            drawn = (
                f"drawn {abs(shown):.1f} m {where} it to stay in view"
                if abs(gap) > TWIN_SHOWN_GAP
                else "drawn where it is"
            )
            self._show(
                self.twin_view_md,
                f"No-Adaptation twin (grey ghost, beside the body): {abs(gap):.1f} m {where} "
                f"the adapted body ({drawn}).",
            )
            self.twin_view_md.visible = True

    def _update_task_nodes(self, s: Session, last: StepRecord) -> None:
        if "trail" not in self._task_nodes:
            return
        pos, pred = self._pos.view(), self._pred.view()
        if len(pos) >= 2:
            z = 0.012  # the puck's centre height: the trail runs through it
            k = float(self.pred_gain.value)
            shown_pred = pos + k * (pred - pos)  # one-step prediction error, magnified
            self._task_nodes["trail"].points = _polyline(pos, z)
            self._task_nodes["predicted"].points = _polyline(shown_pred, z + 0.0005)
        twin_pos = self._twin_pos.view()
        if self._ghost_trail is not None and len(twin_pos) >= 2:
            self._ghost_trail.points = _polyline(twin_pos, 0.0115)
        i = s.env.target_index if s.env.reaching_out else -1
        if i != self._target_shown:
            for j in range(len(s.env.targets)):
                self._task_nodes[f"target{j}"].color = (230, 60, 60) if j == i else (200, 200, 200)
            self._target_shown = i

    def _update_plots(self, s: Session) -> None:
        m = self._metrics.view()
        finite = np.nan_to_num(m, nan=0.0, posinf=0.0, neginf=0.0)
        twin_on = self.runner.twin is not None and self._twin_metrics.count > 0
        if twin_on != self._twin_shown:
            self._show_plots(s, twin_on)
        v = self._plot_variants
        step = finite[:, 0]
        # log10 on a linear axis: uPlot's own log axis labels 1e-5 as "0"
        log = lambda x: np.log10(np.maximum(x, LOG_FLOOR))
        if twin_on:
            t = np.nan_to_num(self._twin_metrics.view(), nan=0.0, posinf=0.0, neginf=0.0)
            n = min(len(t), len(finite))
            finite, t, step = finite[-n:], t[-n:], finite[-n:, 0]
            v["reward"].active.data = (step, finite[:, 1], t[:, 1])
            v["latent_error"].active.data = (step, log(finite[:, 2]), log(t[:, 2]))
        else:
            v["reward"].active.data = (step, finite[:, 1])
            v["latent_error"].active.data = (step, log(finite[:, 2]))
        v["ac"].active.data = (step, finite[:, 3])
        n = len(s.env.actuator_names)
        gains = finite[:, 5 : 5 + n]
        if n <= 6:
            v["gains"].active.data = (step, *gains.T)
        else:
            v["gains"].active.data = (step, gains.min(1), gains.mean(1), gains.max(1))
        if s.scene.env.kind == "pointmass":
            angle = finite[:, 4]
            plot = self._use_rotation_plot(float(angle.min()), float(angle.max()))
            plot.data = (step, angle)
        self._update_theory(s)
        reaches = self._reaches.view()
        # series: reach, rotation (a line, behind), [twin,] error (points, drawn last: on top)
        if twin_on:
            twin = self._twin_reaches.view()
            n = min(len(reaches), len(twin))
            if n:
                r = reaches[:n]
                self.reach_plot.data = (r[:, 0], r[:, 2], twin[:n, 1], r[:, 1])
        elif len(reaches):
            self.reach_plot.data = (reaches[:, 0], reaches[:, 2], reaches[:, 1])

    def _sync_gain_sliders(self, gains: np.ndarray) -> None:
        if self._last_gains is not None and np.array_equal(gains, self._last_gains):
            return
        self._last_gains = np.array(gains)
        for slider, g in zip(self._gain_sliders, gains):
            value = float(np.clip(round(float(g), 2), *GAIN_RANGE))
            if slider.value != value:  # no message for an unchanged slider
                slider.value = value

    def _update_demo(self, s: Session) -> None:
        if self._demo_end is None:
            return
        phase = self._reach_phases[-1] if self._reach_phases else "baseline"
        if s.step_count < self._demo_end:
            self._show(
                self.demo_md,
                f"demo running: {phase}, step {s.step_count} of "
                f"{self._demo_end}, {len(self._reach_phases)} reaches",
            )
            return
        self._demo_end = None
        self._demo_frozen = True
        self.speed.value = "1x"
        self.runner.set_speed_now(1.0)
        reaches = self._reaches.view()
        series = ReachSeries(s.controller.name, reaches[:, 1], np.array(self._reach_phases))
        try:
            m = summarise(series)
            self.demo_md.content = (
                f"demo done ({len(reaches)} reaches). First rotated reach "
                f"{m['first_perturbed']:+.1f} deg, last 8 rotated {m['last8_perturbed']:+.1f} deg, "
                f"first washout reach {m['first_washout']:+.1f} deg (the after-effect), "
                f"last 8 washout {m['last8_washout']:+.1f} deg. The plot keeps the demo's "
                "reaches (later ones are not added)."
            )
            half = m["reaches_to_half"]
            fit = fit_two_state(series.errors, series.phases, n_boot=0)
            rates = (
                f" Two-state fit: A_f {fit['Af']:.2f}, B_f {fit['Bf']:.3f}, A_s {fit['As']:.3f}, "
                f"B_s {fit['Bs']:.4f} (humans 0.92, 0.03, 0.996, 0.004), RMSE "
                f"{fit['rmse_deg']:.1f} deg."
                if "Af" in fit
                else ""
            )
            self.result_md.content = (
                f"**Demo result** ({s.controller.name}): first rotated reach "
                f"**{m['first_perturbed']:+.1f} deg**, last 8 **{m['last8_perturbed']:+.1f} deg**, "
                f"after-effect **{m['first_washout']:+.1f} deg**; half adapted after "
                f"{'never' if half is None else f'{half:.0f} reaches'}.{rates}"
                f"{self._twin_result()}"
            )
        except (IndexError, ValueError, ZeroDivisionError) as exc:
            self.demo_md.content = f"demo done; no summary ({exc})"

    def _twin_result(self) -> str:
        """The No-Adaptation twin's demo numbers (empty without a twin)."""
        if not self._twin_phases:
            return ""
        twin = self._twin_reaches.view()
        series = ReachSeries("none", twin[:, 1], np.array(self._twin_phases))
        try:
            t = summarise(series)
        except (IndexError, ValueError, ZeroDivisionError):
            return ""
        return (
            f" **No-Adaptation twin**: last 8 rotated **{t['last8_perturbed']:+.1f} deg**, "
            f"after-effect **{t['first_washout']:+.1f} deg**."
        )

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
        self._update_in_force(s, in_force)
        return (
            f"**{s.scene.name}** ({state}) | step {s.step_count} | episode {s.episode} | "
            f"return {s.episode_return:.1f} | controller {self._condition} | "
            f"perturbation {in_force} | {speed}{fps}"
            + (
                f" | No-Adaptation twin: return {runner.twin.episode_return:.1f}"
                if runner.twin is not None
                else ""
            )
        )

    def _update_in_force(self, s: Session, in_force: str) -> None:
        schedule = s.scene.perturbation.mode
        manual = in_force.endswith(" (manual)")
        in_force = in_force.removesuffix(" (manual)") + (", set by hand" if manual else "")
        text = f"in force: **{in_force}**; schedule: " + (
            "stopped (`Resume schedule` restarts it)"
            if schedule == "off" and self.resume_btn.visible
            else ("none" if schedule == "off" else schedule)
        )
        self._show(self.in_force_md, text)

    def _messages_text(self, runner: LabRunner) -> str:
        return messages_text(runner.current_messages(), runner.session.scene.name)


DEMO_IDLE_TEXT = "baseline -> rotation -> washout, RWM on"
DENSITY_EVERY_S = 3.0
"""Wall seconds between two density images (each is a matplotlib figure, ~0.1 s to draw)."""
TWIN_SHOWN_GAP = 1.5
"""metres: a walker / humanoid twin further ahead or behind than this is drawn this far."""
THEORY_SERIES = (
    _plot_series("measured ||e||", "#d62728"),
    _plot_series("bound", "#7f7f7f"),
)


def _reach_series(twin: bool) -> tuple:
    """reach plot: the rotation as a thin line behind, the twin's and RWM's errors as points
    (RWM's last, so drawn on top)."""
    out = [_plot_series("rotation (deg)", "rgba(255, 127, 14, 0.8)", width=1.0)]
    if twin:
        out.append(_plot_series("No-Adaptation twin", TWIN_COLOUR, points=True))
    out.append(_plot_series("error", "#d62728", points=True))
    return tuple(out)


def _density_labels(run, density: TrajectoryDensity) -> tuple[str, str]:
    """The scene's names for the density axes (run.density_labels), else the generic ones."""
    if run.density_axes == "obs" and len(run.density_labels) == 2:
        return tuple(run.density_labels)
    return density.axis_labels()


DENSITY_ORDER = ("unperturbed", "perturbed-none", "perturbed-rwm", "perturbed-jacobian")


def _in_lr_range(lr: float) -> float:
    return min(max(lr, LR_RANGE[0]), LR_RANGE[1])


def _polyline(xy: np.ndarray, z: float) -> np.ndarray:
    """(N, 2) points -> (N - 1, 2, 3) float32 segments at height z."""
    p = np.concatenate([xy, np.full((len(xy), 1), z)], axis=1).astype(np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


ANY_HOSTS = ("0.0.0.0", "::")
_SERVE_LOCK = threading.Lock()


def check_bind(host: str, port: int) -> None:
    """ValueError for an empty or unknown host or a port outside 0..65535; OSError (EADDRINUSE
    and friends) if (host, port) cannot be bound right now. Never moves to another port."""
    if not isinstance(host, str) or not host.strip():
        raise ValueError(
            "host is empty (that would bind every interface); accepted: an address or name, "
            "e.g. 127.0.0.1, or 0.0.0.0 to expose the panel on purpose"
        )
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port={port!r}; accepted: 0..65535 (0 picks a free port)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise ValueError(
            f"host {host!r} cannot be resolved ({exc}); accepted: an address of this machine "
            "or a name resolving to one, e.g. 127.0.0.1"
        ) from None
    if port == 0:
        infos = infos[:1]
    for family, kind, proto, _, addr in infos:
        with socket.socket(family, kind, proto) as sock:
            if hasattr(socket, "SO_REUSEADDR"):  # as the server itself binds
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(addr)
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    raise OSError(
                        errno.EADDRINUSE,
                        f"port {port} on {host} is in use; choose another --port, or --port 0 "
                        "for a free one",
                    ) from None
                raise OSError(
                    exc.errno, f"cannot listen on {host}:{port}: {exc.strerror}"
                ) from None


def _origin_allowed(origin: str | None, request_host: str | None, bound_host: str) -> bool:
    """A WebSocket handshake's Origin must be the panel's own page: same host and port as the
    request's Host header, and (unless the panel is bound to every interface or to a name) a
    host that is this panel's address, so a page of another site - or one that rebinds its
    name to 127.0.0.1 - cannot drive the lab. No Origin (not a browser) is allowed."""
    if origin is None:
        return True
    try:
        o = urlsplit(origin)
    except ValueError:
        return False
    if o.scheme not in ("http", "https") or not o.hostname or not request_host:
        return False
    own = f"{o.hostname}:{o.port or (443 if o.scheme == 'https' else 80)}"
    req = urlsplit(f"//{request_host}")
    if not req.hostname or own.lower() != f"{req.hostname}:{req.port or 80}".lower():
        return False
    if bound_host in ANY_HOSTS:
        return True
    allowed = {bound_host.strip("[]").lower(), "localhost", "127.0.0.1", "::1"}
    return o.hostname.lower() in allowed or _is_this_machine(o.hostname, bound_host)


def _is_this_machine(hostname: str, bound_host: str) -> bool:
    try:
        ipaddress.ip_address(hostname)
    except ValueError:
        return hostname.lower() in (socket.gethostname().lower(), socket.getfqdn().lower())
    return hostname == bound_host


@contextlib.contextmanager
def _origin_checked_websockets(host: str):
    """While a ViserServer starts, its websockets server gets a handshake check that refuses
    (403) a WebSocket upgrade whose Origin is not the panel's own page."""
    import websockets.asyncio.server as ws_server
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    original = ws_server.serve

    def serve_checked(*args, process_request=None, **kwargs):
        def check(connection, request):
            headers = request.headers
            if headers.get("Upgrade", "").lower() == "websocket" and not _origin_allowed(
                headers.get("Origin"), headers.get("Host"), host
            ):
                return Response(403, "Forbidden", Headers(), b"cross-origin WebSocket refused\n")
            return process_request(connection, request) if process_request else None

        return original(*args, process_request=check, **kwargs)

    with _SERVE_LOCK:
        ws_server.serve = serve_checked
        try:
            yield
        finally:
            ws_server.serve = original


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
) -> LabApp:
    """Start the live lab on `scene` and print its URL.

    Binds 127.0.0.1 unless `host` says otherwise (then a warning is printed). The port must be
    free (ValueError for a bad host or port, OSError for a port in use; `port=0` picks a free
    one); WebSocket handshakes from another page's Origin are refused. With `block=True` it
    runs until Ctrl-C (or SIGTERM/SIGHUP, which the command line turns into the same), then
    stops the loop, closes any open recording and stops the server; otherwise it returns the
    running LabApp (call `.stop()`). Raises SceneError for a scene that does not load,
    CheckpointError for a checkpoint that does not fit. `condition` names the condition that
    `overrides` came from (`rwm-paper`), for the status line.
    """
    from rwm_lab.sim.preflight import check_agent, check_env

    loaded = load_scene(scene, overrides)
    check_bind(host, port)
    check_env(loaded, seed)
    if host not in LOCAL_HOSTS:
        print(
            f"rwm-lab: WARNING: serving on {host}: anyone who can reach this machine on port "
            f"{port} can watch and control the lab (there is no authentication)"
        )
    with _origin_checked_websockets(host):
        server = viser.ViserServer(host=host, port=port, verbose=False)
    if port != 0 and server.get_port() != port:  # taken between the check and the bind
        server.stop()
        raise OSError(errno.EADDRINUSE, f"port {port} on {host} is in use; choose another --port")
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
        check_agent(app.session)
    except BaseException:
        server.stop()
        raise
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{server.get_port()}"
    if not block:
        app.start()
        print(f"rwm-lab: serving scene {loaded.name!r} at {url} (Ctrl-C to stop)", flush=True)
        return app
    try:  # from the loop's start: a Ctrl-C at any moment closes what is open
        app.start()
        print(f"rwm-lab: serving scene {loaded.name!r} at {url} (Ctrl-C to stop)", flush=True)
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
    return app
