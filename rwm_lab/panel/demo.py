"""The After-effect demo folder: the scene file's own schedule (baseline -> perturbation ->
washout) run at full speed with RWM on, every reach's error plotted, and when it ends the
numbers of the after-effect study (`rwm_lab.sinks.reaches`: the same reach collector, summary
and two-state fit as `rwm-lab experiment`)."""

from __future__ import annotations

from rwm_lab.config.scene import PerturbationConfig, Scene
from rwm_lab.panel.charts import PlotVariants, series
from rwm_lab.panel.page import Columns, Page
from rwm_lab.panel.plots import TWIN_COLOUR
from rwm_lab.sim.families import family_of
from rwm_lab.sim.session import Session, StepRecord
from rwm_lab.sinks.reaches import ReachCollector, motor_summary, summarise

DEMO_KINDS = {"rotation": "rotation", "curl": "curl field", "step": "gains"}
"""Schedules a demo can run (the scene's [perturbation] mode) and their name in the text."""
DEMO_IDLE_TEXT = "baseline -> rotation -> washout, RWM on"
MAX_REACHES = 2000
"""Reaches the reach plot keeps."""


def demo_schedule(scene: Scene) -> PerturbationConfig:
    """The scene file's schedule, which the demo runs; ValueError if it has none to run."""
    p = scene.perturbation
    if p.mode not in DEMO_KINDS or p.on_steps < 1 or p.cycles < 1:
        raise ValueError(
            f"the after-effect demo runs the scene's own schedule; scene {scene.name!r} has "
            f"perturbation mode {p.mode!r}, on_steps {p.on_steps}, cycles {p.cycles} "
            f"(accepted: mode {', '.join(DEMO_KINDS)} with on_steps >= 1 and cycles >= 1)"
        )
    return p


def demo_steps(p: PerturbationConfig) -> int:
    """Agent steps of the schedule's baseline, its cycles and their washouts (the longest ON
    periods where their length is drawn)."""
    on = max(p.on_steps, p.on_steps_max)
    return p.offset_steps + p.cycles * (on + (p.off_steps or on))


def idle_text(scene: Scene) -> str:
    """What the button runs on this scene."""
    kind = DEMO_KINDS.get(scene.perturbation.mode, "rotation")
    return DEMO_IDLE_TEXT.replace("rotation", kind)


def reach_series(twin: bool) -> tuple:
    """reach plot: the rotation as a thin line behind, the twin's and RWM's errors as points
    (RWM's last, so drawn on top)."""
    out = [series("rotation (deg)", "rgba(255, 127, 14, 0.8)", width=1.0)]
    if twin:
        out.append(series("No-Adaptation twin", TWIN_COLOUR, points=True))
    out.append(series("error", "#d62728", points=True))
    return tuple(out)


class AfterEffectDemo:
    """The demo's button, progress, reach plot and result."""

    def __init__(self, page: Page, result_md, on_run):
        self.page = page
        self.result_md = result_md
        """At the top of the panel, where the eye is when the demo ends (this run only)."""
        gui = page.gui
        with gui.add_folder("After-effect demo") as self.folder:
            self.button = gui.add_button("Run after-effect demo")
            self.md = gui.add_markdown(DEMO_IDLE_TEXT)
            self.variants = PlotVariants(
                gui, self.folder, "reach error (deg)", "reach", "error (deg)", order=1e4
            )
        self.button.on_click(lambda _: on_run())
        self.controller = "rwm"
        """The demo's condition (the button: RWM; benchmarks also time No Adaptation)."""
        self.end: int | None = None
        """The step the running demo's schedule ends at (None: no demo running)."""
        self.perturbed = "rotated"
        """What the result calls the reaches under the schedule's perturbation."""
        self.frozen = False
        """After a demo: its reach curve stays as it ended (later reaches are not added)."""
        self._new_columns()

    def _new_columns(self) -> None:
        self.reaches = Columns(MAX_REACHES, ("reach", "error", "rotation"))
        self.twin_reaches = Columns(MAX_REACHES, ("reach", "error"))
        self.collector, self.twin_collector = ReachCollector(), ReachCollector()

    @property
    def plot(self):
        return self.variants.active

    def install(self, session: Session) -> None:
        """A new session: no reaches, no demo, no result from another run."""
        self._new_columns()
        self.end, self.frozen = None, False
        self.folder.visible = family_of(session.scene).reaching
        self.variants.renew()
        self.md.content = idle_text(session.scene)
        self.result_md.content = ""

    def start(self, session: Session) -> None:
        """The new session runs the demo's schedule from step 0."""
        self.end = demo_steps(session.scene.perturbation)
        rotation = session.scene.perturbation.mode == "rotation"
        self.perturbed = "rotated" if rotation else "perturbed"
        self.md.content = "demo running: baseline"

    def _counts(self, r: StepRecord) -> bool:
        # A frame at max speed holds many steps: reaches that end after the demo's schedule
        # (in the frame that finishes it) are not the demo's; after the demo its curve stays.
        past_demo = self.end is not None and r.step >= self.end
        return r.reach is not None and not past_demo and not self.frozen

    def add(self, r: StepRecord) -> None:
        if self._counts(r):
            self.reaches.append(
                reach=r.reach.index, error=r.reach.directional_error_deg, rotation=r.angle_deg
            )
            self.collector(r)

    def add_twin(self, r: StepRecord) -> None:
        if self._counts(r):
            self.twin_reaches.append(reach=r.reach.index, error=r.reach.directional_error_deg)
            self.twin_collector(r)

    def show(self, twin: bool) -> None:
        self.variants.use(("twin",) if twin else (), reach_series(twin))

    def draw(self, twin: bool) -> None:
        """The reach plot: reach, rotation (a line, behind), [twin,] error (points, on top)."""
        reaches = self.reaches
        if twin:
            n = min(len(reaches), len(self.twin_reaches))
            if n:
                r = reaches.table("reach", "rotation", "error")[:n]
                self.plot.data = (r[:, 0], r[:, 1], self.twin_reaches["error"][:n], r[:, 2])
        elif len(reaches):
            self.plot.data = (reaches["reach"], reaches["rotation"], reaches["error"])

    def progress(self, session: Session) -> bool:
        """Loop thread: say how far the demo is; True once it has just ended (its reach curve
        frozen; `finish` then shows its result)."""
        if self.end is None:
            return False
        phases = self.collector.phases
        if session.step_count < self.end:
            self.page.show(
                self.md,
                f"demo running: {phases[-1] if phases else 'baseline'}, step "
                f"{session.step_count} of {self.end}, {len(phases)} reaches",
            )
            return False
        self.end, self.frozen = None, True
        return True

    def finish(self, controller: str) -> None:
        """The demo's numbers: in its folder, and the result at the top of the panel."""
        n = len(self.collector.errors)
        try:
            m = motor_summary(self.collector.series(controller), n_boot=0)
        except (IndexError, ValueError, ZeroDivisionError) as exc:
            self.md.content = f"demo done; no summary ({exc})"
            return
        word = self.perturbed
        self.md.content = (
            f"demo done ({n} reaches). First {word} reach {m['first_perturbed']:+.1f} deg, "
            f"last 8 {word} {m['last8_perturbed']:+.1f} deg, first washout reach "
            f"{m['first_washout']:+.1f} deg (the after-effect), last 8 washout "
            f"{m['last8_washout']:+.1f} deg. The plot keeps the demo's reaches (later ones are "
            "not added)."
        )
        half = m["reaches_to_half"]
        self.result_md.content = (
            f"**Demo result** ({controller}): first {word} reach "
            f"**{m['first_perturbed']:+.1f} deg**, last 8 **{m['last8_perturbed']:+.1f} deg**, "
            f"after-effect **{m['first_washout']:+.1f} deg**; half adapted after "
            f"{'never' if half is None else f'{half:.0f} reaches'}.{two_state_text(m)}"
            f"{self._twin_result()}"
        )

    def _twin_result(self) -> str:
        """The No-Adaptation twin's demo numbers (empty without a twin)."""
        if not self.twin_collector.errors:
            return ""
        try:
            t = summarise(self.twin_collector.series("none"))
        except (IndexError, ValueError, ZeroDivisionError):
            return ""
        return (
            f" **No-Adaptation twin**: last 8 {self.perturbed} "
            f"**{t['last8_perturbed']:+.1f} deg**, after-effect **{t['first_washout']:+.1f} deg**."
        )


def two_state_text(m: dict) -> str:
    """The two-state model's rates fitted to the demo's reaches, beside the human values."""
    fit = m["two_state"]
    if "Af" not in fit:
        return ""
    h = fit["human"]
    return (
        f" Two-state fit: A_f {fit['Af']:.2f}, B_f {fit['Bf']:.3f}, A_s {fit['As']:.3f}, "
        f"B_s {fit['Bs']:.4f} (humans {h['Af']:.2f}, {h['Bf']:.2f}, {h['As']:.3f}, "
        f"{h['Bs']:.3f}), RMSE {fit['rmse_deg']:.1f} deg."
    )
