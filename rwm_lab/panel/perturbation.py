"""The Perturbation folder: the schedule's kind, a manual perturbation (inject / remove), the
schedule stopped and resumed, the drift's speed and one gain slider per actuator."""

from __future__ import annotations

import numpy as np

from rwm_lab.config.scene import PerturbationConfig, Scene
from rwm_lab.panel.page import CheckedNumber, Page, clamp, user
from rwm_lab.sim.commands import gain_span
from rwm_lab.sim.session import PERTURBATION_MODES, Session

GAIN_RANGE = (0.0, 2.0)
ROTATION_MAGNITUDE, GAIN_MAGNITUDE, CURL_MAGNITUDE = 45.0, 0.5, 10.0
"""Defaults of the magnitude field: degrees for a rotation, the spread p of the gains, the curl
field's strength (N s/m)."""
MAGNITUDE_HINT = (
    "What `Inject perturbation` applies: degrees for a rotation ([-180, 180]), N s/m for a curl "
    "([-100, 100]), the gains' spread p otherwise ([0, 1] or the scene's range). A value outside "
    "is clamped and said in the messages. Type a plain decimal: the field keeps only digits, "
    "'.' and '-'."
)


class PerturbationControls:
    """What perturbs the body: the scene's schedule, or one set by hand."""

    def __init__(self, page: Page, session: Session):
        self.page = page
        gui = page.gui
        mode = session.scene.perturbation.mode
        self.base: PerturbationConfig = session.scene.perturbation
        """The scene's own schedule (what `Resume schedule` and `Inject` go back to)."""
        self.schedule_mode = mode
        """The schedule's kind in force ("off": stopped or none)."""
        self.removed_mode: str | None = None
        """The kind `Remove perturbation` stopped (what `Resume schedule` restarts)."""
        with gui.add_folder("Perturbation"):
            self.mode_dd = gui.add_dropdown(
                "Perturbation mode",
                PERTURBATION_MODES,
                initial_value=mode,
                hint="The kind in force; choosing one sets the scene's schedule to it (off: "
                "no schedule).",
            )
            self.in_force_md = gui.add_markdown("")
            """In words: what acts on the body now, and whether the schedule runs."""
            self.magnitude = gui.add_number(
                "Magnitude", self.default_magnitude(mode), step=0.01, hint=MAGNITUDE_HINT
            )
            self.inject_btn = gui.add_button("Inject perturbation")
            self.remove_btn = gui.add_button("Remove perturbation")
            self.resume_btn = gui.add_button("Resume schedule", visible=False)
            """Shown after `Remove perturbation`, which stops the schedule too."""
            self.drift_speed = gui.add_slider("Drift speed", 0.1, 10.0, 0.1, 1.0)
            self.gains_folder = gui.add_folder("Actuator gains", expand_by_default=False)
        self.gain_sliders: list = []
        self._last_gains = None
        self.mode_dd.on_update(user(lambda _: self.set_mode(self.mode_dd.value)))
        self.inject_btn.on_click(lambda _: self.inject())
        self.remove_btn.on_click(lambda _: self.remove())
        self.resume_btn.on_click(lambda _: self.resume())
        self.drift_speed.on_update(user(lambda _: self.set_drift_speed()))
        self.magnitude_field = CheckedNumber(
            page, self.magnitude, *self._magnitude_range(mode)[:2], "Magnitude", lambda _: None
        )

    def default_magnitude(self, mode: str) -> float:
        """Degrees for a rotation, N s/m for a curl; for gains the scene's own damaging range
        (max |gain_low|, |gain_high|: `Inject` then draws p ~ U[gain_low, gain_high])."""
        if mode == "curl":
            return CURL_MAGNITUDE
        if mode == "rotation":
            return ROTATION_MAGNITUDE
        span = gain_span(self.base)
        return round(span, 3) if span > 0 else GAIN_MAGNITUDE

    # ---- a new session -------------------------------------------------------------------------
    def install(self, session: Session) -> None:
        """One gain slider per actuator of the new session (call inside `server.atomic()`)."""
        for handle in self.gain_sliders:
            handle.remove()
        gui = self.page.gui
        with self.gains_folder:
            self.gain_sliders = [
                gui.add_slider(f"gain {n}", *GAIN_RANGE, 0.01, 1.0)
                for n in session.env.actuator_names
            ]
        for s in self.gain_sliders:
            s.on_update(user(lambda _: self.set_gains()))
        self._last_gains = None
        self.base = session.scene.perturbation
        self.schedule_mode = session.scene.perturbation.mode

    def sync(self, session: Session) -> None:
        """Mirror a new session's settings (programmatic: no commands sent)."""
        mode = session.scene.perturbation.mode
        self.mode_dd.value = mode
        self.schedule_mode = mode
        self._range_for_mode()
        self.magnitude.value = self.default_magnitude(mode)
        self.drift_speed.value = 1.0
        self.resume_btn.visible = False

    def stop_schedule_at_start(self, scene: Scene) -> None:
        """A scene with `run.serve_schedule = "stopped"` opens as if `Remove perturbation` had
        been clicked: nothing acts until the user injects one or resumes the schedule."""
        mode = scene.perturbation.mode
        if scene.run.serve_schedule != "stopped" or mode == "off":
            return
        if self.page.submit("set_perturbation_mode", mode="off"):
            self._stopped(mode)
            self.page.note(
                f"the scene's schedule ({mode}) is stopped at start: nothing perturbs the "
                "body until Inject perturbation, or Resume schedule runs the scene's"
            )

    def _stopped(self, mode: str) -> None:
        self.removed_mode = mode
        self.schedule_mode = "off"
        self.mode_dd.value = "off"
        self.resume_btn.visible = True

    # ---- the buttons ---------------------------------------------------------------------------
    def remove(self) -> None:
        """All of it: the manual override and the scene's schedule (mode off), until `Resume
        schedule`."""
        mode = self.page.runner.session.scene.perturbation.mode
        submit = self.page.submit
        if submit("remove_perturbation") and mode != "off":
            if submit("set_perturbation_mode", mode="off"):
                self._stopped(mode)
                self.page.note(f"perturbation removed, schedule ({mode}) stopped")
            else:
                self.removed_mode = mode
        elif mode == "off":
            self.mode_dd.value = "off"  # a manual one removed, the schedule already stopped
            if self.base.mode != "off" and not self.removed_mode:  # stopped at start: resumable
                self.removed_mode = self.base.mode
            self.resume_btn.visible = bool(self.removed_mode)

    def resume(self) -> None:
        mode = self.removed_mode or self.base.mode
        submit = self.page.submit
        if submit("remove_perturbation") and submit("set_perturbation_mode", mode=mode):
            self.mode_dd.value = mode
            self.resume_btn.visible = False
            self.page.note(f"schedule ({mode}) resumed")

    def set_mode(self, mode: str) -> None:
        # Degrees for a rotation, a spread p in [0, 1] for gains: reset the field when it changes.
        unit_changed = (mode in ("rotation", "curl")) != (abs(self.magnitude.value) > 1.0)
        if self.page.submit("set_perturbation_mode", mode=mode):
            self.schedule_mode = mode
            self.resume_btn.visible = mode == "off" and self.base.mode != "off"
            self._range_for_mode()
            if unit_changed:
                self.magnitude.value = self.default_magnitude(mode)

    def _magnitude_range(self, mode: str) -> tuple[float, float, str]:
        """(low, high, what) of `Magnitude` for a perturbation of kind `mode`."""
        if mode == "rotation":
            return -180.0, 180.0, "rotation magnitude (deg)"
        if mode == "curl":
            return -100.0, 100.0, "curl strength (N s/m)"
        return 0.0, max(1.0, self.default_magnitude(mode)), "gain magnitude p"

    def _range_for_mode(self) -> None:
        """The Magnitude field's range: that of the kind `Inject` applies now."""
        mode = self.schedule_mode
        if mode == "off":
            mode = self.removed_mode or self.base.mode
        self.magnitude_field.set_range(*self._magnitude_range(mode)[:2])

    def _clamped_magnitude(self, low: float, high: float, what: str) -> float:
        value, msg = clamp(self.magnitude.value, low, high, what)
        if msg:
            self.page.note(msg, warning=True)
            self.magnitude.value = value
        return value

    def inject(self) -> None:
        """A manual perturbation of the current mode's kind, `Magnitude` strong. With the
        schedule removed (mode off), the kind the scene's schedule used: a point mass's
        rotation stays a rotation (`set_rotation`), gains are drawn from the scene's range."""
        mode = self.schedule_mode
        if mode == "off":
            mode = self.removed_mode or self.base.mode
            if mode == "rotation":
                value = self._clamped_magnitude(-180.0, 180.0, "rotation (deg)")
                if self.page.submit("set_rotation", angle_deg=value):
                    self.mode_dd.value = "rotation"  # the kind in force (the schedule stays off)
                return
            mode = "off" if mode == "curl" else mode
        value = self._clamped_magnitude(*self._magnitude_range(mode))
        if self.page.submit("inject_perturbation", magnitude=value) and mode != self.mode_dd.value:
            self.mode_dd.value = mode if mode != "off" else "step"  # the kind in force

    def set_gains(self) -> None:
        gains = []
        for slider in self.gain_sliders:
            g, msg = clamp(slider.value, *GAIN_RANGE, slider.label)
            if msg:
                self.page.note(msg, warning=True)
                slider.value = g
            gains.append(g)
        self.page.submit("set_gains", gains=gains)

    def set_drift_speed(self) -> None:
        speed, msg = clamp(self.drift_speed.value, 0.1, 10.0, "drift speed")
        if msg:
            self.page.note(msg, warning=True)
        self.page.submit("set_drift_speed", factor=speed)

    # ---- frames (loop thread) ------------------------------------------------------------------
    def sync_gain_sliders(self, gains: np.ndarray) -> None:
        if self._last_gains is not None and np.array_equal(gains, self._last_gains):
            return
        self._last_gains = np.array(gains)
        for slider, g in zip(self.gain_sliders, gains):
            value = float(np.clip(round(float(g), 2), *GAIN_RANGE))
            if slider.value != value:  # no message for an unchanged slider
                slider.value = value

    def show_in_force(self, session: Session, in_force: str) -> None:
        """In words: what acts on the body now, and whether the schedule runs."""
        schedule = session.scene.perturbation.mode
        manual = in_force.endswith(" (manual)")
        in_force = in_force.removesuffix(" (manual)") + (", set by hand" if manual else "")
        text = f"in force: **{in_force}**; schedule: " + (
            "stopped (`Resume schedule` restarts it)"
            if schedule == "off" and self.resume_btn.visible
            else ("none" if schedule == "off" else schedule)
        )
        self.page.show(self.in_force_md, text)
