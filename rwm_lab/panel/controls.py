"""The Simulation and Controller folders: scene, play / pause / step, speed; the condition in
force, the RWM switch and learning rate, the No-Adaptation twin."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from rwm_lab.config.scene import ControllerConfig, field_range
from rwm_lab.panel.page import CheckedNumber, Page, clamp, user
from rwm_lab.panel.text import SPEED_CHOICES, SPEED_HINT, speed_from_choice
from rwm_lab.sim.conditions import CONDITIONS, condition_names, condition_scene, parse_condition
from rwm_lab.sim.session import CONTROLLERS, Session

LR_RANGE = field_range(ControllerConfig, "lr")
"""The learning-rate field's range: the one `controller.lr` declares (config.sections)."""
ADAPTIVE = ("rwm", "jacobian", "identify")
"""Controllers that learn (or estimate) something: `Reset controller` applies to them."""
TWIN_LABEL = "No-Adaptation twin"
"""The checkbox that runs a second body (same seed and perturbation, controller none)."""
CONTROLLER_HINT = (
    "A condition of the lab's registry (the same names as `rwm-lab record --controller`). "
    "none: No Adaptation. rwm: the paper's pi_c with the scene's settings. jacobian: Theorem "
    "1's law. identify: F's Jacobian identifies each actuator's gain and the correction "
    "cancels it. oracle: told the perturbation, the best any correction within the action "
    "bound can do. A condition with its own settings (rwm-paper, ...) restarts the scene."
)


LR_HINT = (
    f"Adam's step size for pi_c, accepted: [{LR_RANGE[0]:g}, {LR_RANGE[1]:g}]; a value outside "
    "is clamped (when the field loses focus) and said in the messages. Type a plain decimal "
    "(0.0003): the field keeps only "
    "digits, '.' and '-', so 3e-4 would read 34."
)


def in_lr_range(lr: float) -> float:
    return min(max(lr, LR_RANGE[0]), LR_RANGE[1])


class SimulationControls:
    """The Simulation folder: which scene runs, and how fast."""

    def __init__(
        self, page: Page, scenes: Sequence[str], scene: str, on_scene: Callable[[str], None]
    ):
        self.page = page
        gui, r = page.gui, page.runner
        with gui.add_folder("Simulation"):
            self.scene_dd = gui.add_dropdown("Scene", tuple(scenes), initial_value=scene)
            self.play_btn = gui.add_button("Play")
            self.pause_btn = gui.add_button("Pause")
            self.step_btn = gui.add_button("Single step")
            self.speed = gui.add_dropdown(
                "Speed", SPEED_CHOICES, initial_value="1x", hint=SPEED_HINT
            )
            self.reset_episode_btn = gui.add_button("Reset episode")
        self.play_btn.on_click(lambda _: r.play())
        self.pause_btn.on_click(lambda _: r.pause())
        self.step_btn.on_click(lambda _: r.single_step())
        self.speed.on_update(user(lambda _: r.set_speed(speed_from_choice(self.speed.value))))
        self.reset_episode_btn.on_click(lambda _: page.submit("reset_episode"))
        self.scene_dd.on_update(user(lambda _: on_scene(self.scene_dd.value)))

    def set_speed_now(self, choice: str) -> None:
        """Loop thread: run at `choice` ("1x", "max", ...), the box saying so."""
        self.speed.value = choice
        self.page.runner.set_speed_now(speed_from_choice(choice))


class ControllerControls:
    """The Controller folder: the condition in force (as named, `rwm-paper`, `rwm[lr=0.01]`)."""

    def __init__(
        self,
        page: Page,
        session: Session,
        condition: str,
        on_restart: Callable[[str], None],
        on_twin: Callable[[bool], None],
    ):
        self.page = page
        self.condition = condition
        """The condition in force, as named."""
        self._on_restart = on_restart
        gui, name = page.gui, session.controller.name
        with gui.add_folder("Controller"):
            self.controller_dd = gui.add_dropdown(
                "Controller",
                condition_names(session.scene),
                initial_value=name,
                hint=CONTROLLER_HINT,
            )
            self.condition_txt = gui.add_text(
                "Condition",
                name,
                hint="A condition with fields, e.g. rwm[lr=0.01;leak=0.1] (Enter applies it; "
                "fields other than the scene's restart the scene).",
            )
            self.controller_md = gui.add_markdown("")
            """What the selected condition is (the registry's help line)."""
            self.rwm_cb = gui.add_checkbox("RWM", name == "rwm")
            self.twin_cb = gui.add_checkbox(
                TWIN_LABEL,
                False,
                hint="Run a second body with the same seed and perturbation and no controller, "
                "drawn as a grey ghost; ticking it restarts the scene with its twin (the "
                "controller and a stopped schedule are kept).",
            )
            self.lr = gui.add_number(
                "RWM learning rate",
                in_lr_range(session.scene.controller.lr),
                min=LR_RANGE[0],
                max=LR_RANGE[1],
                step=1e-6,
                hint=LR_HINT,
            )
            self.paused_md = gui.add_markdown("")
            """Said while a guard storm has paused the adaptation (else empty)."""
            self.reset_ctrl_btn = gui.add_button("Reset controller")
        self.controller_dd.on_update(user(lambda _: self.set_condition(self.controller_dd.value)))
        self.condition_txt.on_update(user(lambda _: self.set_condition(self.condition_txt.value)))
        self.rwm_cb.on_update(
            user(lambda _: self.set_controller("rwm" if self.rwm_cb.value else "none"))
        )
        self.lr_field = CheckedNumber(
            page, self.lr, *LR_RANGE, "RWM learning rate", lambda lr: page.submit("set_lr", lr=lr)
        )
        self.reset_ctrl_btn.on_click(lambda _: page.submit("reset_controller"))
        self.twin_cb.on_update(user(lambda _: on_twin(bool(self.twin_cb.value))))

    def set_controller(self, name: str) -> None:
        """Switch the controller live (it keeps what it learned)."""
        if self.page.submit("set_controller", name=name):
            self.condition = name
            self.show(name, name)

    def set_condition(self, text: str) -> None:
        """A condition of the registry, `name` or `name[field=value;...]`: a plain controller is
        switched live (it keeps what it learned); one with its own settings restarts the scene
        with them (said in the messages). Bad text is refused with what is accepted."""
        text = str(text).strip()
        session = self.page.runner.session
        try:
            cond, label = parse_condition(text)
            if cond.fields:
                condition_scene(session.scene, cond)  # validated now, not in the thread
            if cond.controller == "online" and session.scene.agent.kind != "tdmpc2":
                raise ValueError(
                    f"condition 'online' needs a TD-MPC2 agent; scene {session.scene.name!r} "
                    f"has agent.kind = {session.scene.agent.kind!r}"
                )
        except ValueError as exc:
            self.page.note(f"refused: {exc}", warning=True)
            self.show(self.condition, session.controller.name)
            return
        if not cond.fields and cond.controller in CONTROLLERS:
            self.set_controller(cond.controller)
            self.condition = label
            return
        self.page.note(
            f"restarting {session.scene.name} with condition {label} (its controller "
            "settings differ from the scene's)"
        )
        self._on_restart(label)

    def show(self, condition: str, controller: str) -> None:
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

    def set_lr(self) -> None:
        lr, msg = clamp(self.lr.value, *LR_RANGE, "RWM learning rate")
        if msg:
            self.page.note(msg, warning=True)
            self.lr.value = lr
        self.page.submit("set_lr", lr=lr)

    def show_paused(self, session: Session) -> None:
        """A guard storm paused the adaptation: say why, and what resumes it (each frame)."""
        c = session.controller
        text = ""
        if c.paused:
            more = f", {c.paused_events} more since" if c.paused_events else ""
            text = (
                f"⚠ **adaptation paused**: {c.paused}{more}. The controller acts from its "
                "last good state and learns nothing; `Reset controller`, or a lower RWM "
                "learning rate, resumes it."
            )
        self.page.show(self.paused_md, text)

    def install(self, session: Session) -> None:
        """The conditions this scene can run (`online` needs a TD-MPC2 agent)."""
        options = condition_names(session.scene)
        if tuple(self.controller_dd.options) != options:
            self.controller_dd.options = options

    def sync(self, session: Session) -> None:
        """Mirror a new session's settings (programmatic: no commands sent)."""
        self.show(self.condition, session.controller.name)
        self.lr.value = in_lr_range(session.scene.controller.lr)
