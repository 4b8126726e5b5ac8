"""The Live plots folder: reward, latent error, |a_c|, the gains and (reaching) the rotation,
each over named columns of a rolling window, with the No-Adaptation twin's series beside the
adapted body's while a twin runs."""

from __future__ import annotations

import math

import numpy as np

from rwm_lab.panel.charts import LOG_FLOOR, PlotVariants, series
from rwm_lab.panel.page import Columns, Page
from rwm_lab.sim.families import family_of
from rwm_lab.sim.session import Session, StepRecord

COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2")
TWIN_COLOUR = "rgba(90, 90, 90, 0.7)"
"""The twin's series: grey, as its ghost (the reach plot's rotation is orange)."""
MAX_GAIN_SERIES = 6
"""More actuators than this are drawn as their min, mean and max gain."""
PLOTS = (  # key, title, y label, y_soft: the axis reaches at least this far
    ("reward", "reward", "reward / step", (0.0, None)),
    ("latent_error", "latent error (log10)", "log10 mean sq.", (None, None)),
    ("ac", "|a_c|", "action units", (0.0, 0.01)),
    ("gains", "gains (1 + p)", "gain", (0.0, 1.2)),
    ("rotation", "rotation (deg)", "degrees", (None, None)),
)
"""(0 for quantities >= 0, so a steady value is seen against 0, not zoomed into its rounding
noise)"""


def log10(x: np.ndarray) -> np.ndarray:
    """log10 drawn on a linear axis (uPlot's own log axis labels 1e-5 as "0")."""
    return np.log10(np.maximum(x, LOG_FLOOR))


def finite(x: np.ndarray) -> np.ndarray:
    return np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


class LivePlots:
    """The Live plots folder and the columns it plots."""

    def __init__(self, page: Page):
        self.page = page
        gui = page.gui
        with gui.add_folder("Live plots") as self.folder:
            # One chart per series layout, never re-configured (see rwm_lab.panel.charts).
            self.variants = {
                key: PlotVariants(
                    gui, self.folder, title, "step", y_label, order=3e4 + i, y_soft=soft
                )
                for i, (key, title, y_label, soft) in enumerate(PLOTS)
            }
        n = page.window
        self.steps = Columns(n, ("step", "reward", "latent_error", "ac", "rotation"))
        self.twin = Columns(n, ("step", "reward", "latent_error"))
        self.gains = Columns(n, ("gain",))
        self.gain_labels: tuple[str, ...] = ()
        self.reaching = True
        self._rotation_range: tuple[float, float] | None = None

    @property
    def active(self) -> dict:
        """The charts shown now: reward, latent_error, ac, gains (and rotation)."""
        return {k: v.active for k, v in self.variants.items() if v.key is not None and v.visible}

    def install(self, session: Session) -> None:
        """A new session: its actuators' gains, empty windows, charts the page mounts afresh."""
        names = session.env.actuator_names
        self.gains = Columns(self.page.window, names)
        self.gain_labels = tuple(
            [f"gain {n}" for n in names]
            if len(names) <= MAX_GAIN_SERIES
            else ["gain min", "gain mean", "gain max"]
        )
        self.steps.clear()
        self.twin.clear()
        self.reaching = family_of(session.scene).reaching
        for variants in self.variants.values():  # no x range kept from the old scene
            variants.renew()
        self.variants["rotation"].set_visible(self.reaching)
        self._rotation_range = None

    def add(self, r: StepRecord) -> None:
        ac = float(np.linalg.norm(r.ac))
        self.steps.append(
            step=r.step, reward=r.reward, latent_error=r.latent_error, ac=ac, rotation=r.angle_deg
        )
        self.gains.append(**dict(zip(self.gains.names, np.asarray(r.gains, np.float64))))

    def add_twin(self, r: StepRecord) -> None:
        self.twin.append(step=r.step, reward=r.reward, latent_error=r.latent_error)

    def show(self, twin: bool) -> None:
        """The charts for this scene (its actuators), with the twin's series or without."""
        v = self.variants
        tw = (series("No-Adaptation twin", TWIN_COLOUR),) if twin else ()
        key = ("twin",) if twin else ()
        v["reward"].use(key, (series("reward", "#2ca02c"), *tw))
        v["latent_error"].use(key, (series("latent error", "#d62728"), *tw))
        v["ac"].use((), (series("|a_c|", "#1f77b4"),))
        v["gains"].use(
            self.gain_labels,
            tuple(series(lb, c) for lb, c in zip(self.gain_labels, COLOURS * 3)),
        )
        if self.reaching:
            self._use_rotation_plot(0.0, 0.0)

    def _use_rotation_plot(self, low: float, high: float):
        """The rotation plot with a y range that holds [low, high] and 0 (several ticks even
        while the rotation is constant): a new range only when the data leave the old one."""
        r = self._rotation_range
        if r is None or low < r[0] or high > r[1]:
            span = max(abs(low), abs(high), 45.0)
            top = 10.0 * math.ceil(1.1 * span / 10.0)
            r = (-top if low < 0 else -5.0, top if high >= 0 else 5.0)
            self._rotation_range = r
        return self.variants["rotation"].use(
            ("range", *r), (series("rotation", "#ff7f0e"),), y_range=r
        )

    def draw(self, twin: bool) -> None:
        """Loop thread, each frame with new steps: hand the windows to the charts."""
        m = finite(self.steps.table())
        col = {name: m[:, i] for i, name in enumerate(self.steps.names)}
        v = self.variants
        if twin:
            t = finite(self.twin.table("reward", "latent_error"))
            n = min(len(t), len(m))
            step = col["step"][-n:]
            v["reward"].active.data = (step, col["reward"][-n:], t[-n:, 0])
            v["latent_error"].active.data = (
                step,
                log10(col["latent_error"][-n:]),
                log10(t[-n:, 1]),
            )
        else:
            v["reward"].active.data = (col["step"], col["reward"])
            v["latent_error"].active.data = (col["step"], log10(col["latent_error"]))
        step = col["step"]
        v["ac"].active.data = (step, col["ac"])
        gains = finite(self.gains.table())
        if len(self.gains.names) <= MAX_GAIN_SERIES:
            v["gains"].active.data = (step, *gains.T)
        else:
            v["gains"].active.data = (step, gains.min(1), gains.mean(1), gains.max(1))
        if self.reaching:
            angle = col["rotation"]
            plot = self._use_rotation_plot(float(angle.min()), float(angle.max()))
            plot.data = (step, angle)

    def set_aspect(self, aspect: float) -> None:
        for variants in self.variants.values():
            variants.set_aspect(aspect)
