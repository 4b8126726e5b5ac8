"""The Theorem 1 (live) folder: the gauge's checkbox, its text and the measured error against
the bound, over the gauge's own columns."""

from __future__ import annotations

import numpy as np

from rwm_lab.panel.charts import LOG_FLOOR, PlotVariants, series
from rwm_lab.panel.page import Columns, Page, user
from rwm_lab.panel.text import theory_text
from rwm_lab.sim.session import Session, StepRecord

THEORY_LABEL = "Theory gauge"
THEORY_OFF_TEXT = "off: tick the gauge to measure Theorem 1's quantities on every step"
THEORY_SERIES = (series("measured ||e||", "#d62728"), series("bound", "#7f7f7f"))


class TheoryGauge:
    """Theorem 1's gauge: a sink on the loop while ticked, its latest values in words and a
    chart of log10 ||e|| against the bound."""

    def __init__(self, page: Page, session: Session):
        self.page = page
        gui = page.gui
        on = session.scene.run.theory
        with gui.add_folder("Theorem 1 (live)", expand_by_default=on) as self.folder:
            self.checkbox = gui.add_checkbox(
                THEORY_LABEL,
                on,
                hint="Per step: L = ||dF/da||, alpha = sigma_min(dF/da), the bound "
                "sqrt(eps^2 + P^2/alpha^2) on the latent error and whether alpha > L P holds "
                "(one action Jacobian of F per step: slower on the walker).",
            )
            self.md = gui.add_markdown(THEORY_OFF_TEXT)
            self.variants = PlotVariants(
                gui,
                self.folder,
                "Theorem 1: measured error vs bound",
                "step",
                "log10 ||e||",
                order=2e4,
            )
        self.sink = None
        self.steps = Columns(page.window, ("step", "error_norm", "bound"))
        r = page.runner
        self.checkbox.on_update(
            user(lambda _: r.call(lambda _: self.set(bool(self.checkbox.value))))
        )

    @property
    def plot(self):
        return self.variants.active

    def install(self, session: Session) -> None:
        """A new session: the gauge on again if it was (or if the scene asks for it)."""
        self.variants.renew()
        self.variants.use(("measured",), THEORY_SERIES[:1])
        self.set(self.checkbox.value or session.scene.run.theory, session)

    def set(self, on: bool, session: Session | None = None) -> None:
        """Loop thread: attach the gauge to the loop (first among the sinks, so that an open
        recording gets `theory/*` too), or detach it."""
        runner = self.page.runner
        session = session or runner.session
        if self.sink is not None and self.sink in runner.sinks:
            runner.sinks.remove(self.sink)
        self.sink = None
        if on:
            from rwm_lab.sinks.theorem1_gauge import TheorySink

            try:
                self.sink = TheorySink(session)
            except Exception as exc:  # noqa: BLE001 - said; the loop goes on without it
                self.page.note(
                    f"theory gauge unavailable: {type(exc).__name__}: {exc}", warning=True
                )
                on = False
            else:
                runner.sinks.insert(0, self.sink)
        if self.checkbox.value != on:
            self.checkbox.value = on
        self.steps.clear()
        self.page.show(self.md, theory_text(None) if on else THEORY_OFF_TEXT)

    def add(self, r: StepRecord) -> None:
        if r.theory:
            self.steps.append(
                step=r.step, error_norm=r.theory["error_norm"], bound=r.theory["bound"]
            )

    def draw(self) -> None:
        sink = self.sink
        if sink is None or not sink.latest or not self.steps.count:
            return
        step, bound = self.steps["step"], self.steps["bound"]
        error = self.steps["error_norm"]
        err = np.log10(np.maximum(np.nan_to_num(error, nan=LOG_FLOOR), LOG_FLOOR))
        # A bound not known yet (epsilon before any unperturbed step) or infinite (alpha = 0) is
        # not drawn at all (the text says why), never as a value at the floor; the chart shows
        # the steps since the bound became known.
        known = np.isfinite(bound) & (bound > 0)
        if not known[-1]:
            plot = self.variants.use(("measured",), THEORY_SERIES[:1])
            plot.data = (step, err)
        else:
            k = int(np.flatnonzero(~known)[-1]) + 1 if not known.all() else 0
            plot = self.variants.use((), THEORY_SERIES)
            plot.data = (step[k:], err[k:], np.log10(bound[k:]))
        self.page.show(self.md, theory_text(sink.latest))

    def set_aspect(self, aspect: float) -> None:
        self.variants.set_aspect(aspect)
