"""The panel's live uPlot charts: one look for all of them, and plots whose series never change.

viser's page keeps each chart's x range *relative* to its data across updates (to keep a
user's zoom). A chart whose series are replaced in place (another scene's actuators, the twin's
extra series) can carry a relative range over from data of another scale: the x range then
drifts to millions of steps while the data covers a few hundred (a blank plot). So a plot
here never changes its series: `PlotVariants` keeps one chart per series layout, shows the one
in use and hides the others (a hidden chart is unmounted by the page, so it starts afresh).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from viser import uplot

LOG_FLOOR = 1e-12
"""Values drawn as log10 are kept at or above this (the measured error); a bound that is not
known yet is not drawn at all (NaN: a gap), never at the floor."""
PLOT_ASPECT, LARGE_PLOT_ASPECT = 1.6, 1.1
"""Width / height of the live plots; the larger one for a projector ("Large plots")."""
AXIS_FONT = "12px sans-serif"
Y_INCRS = tuple(
    round(m * 10.0**e, 3) for e in range(-3, 10) for m in (1, 2, 2.5, 5) if (m, e) != (2.5, -3)
)
"""Steps between y ticks: none below 0.001, since the page prints tick values with at most
three decimals (finer steps would label two ticks alike)."""
Y_LABEL_MAX_CHARS = 16
"""A y-axis label longer than this does not fit beside a plot of the default size."""


def series(label: str, stroke: str, points: bool = False, width: float = 1.5) -> uplot.Series:
    """A line (or, `points=True`, points only) series."""
    if points:
        return uplot.Series(
            label=label,
            stroke=stroke,
            width=0,
            points=uplot.Series_Points(show=True, size=5, fill=stroke),
        )
    return uplot.Series(label=label, stroke=stroke, width=width)


def add_plot(
    gui,
    title: str,
    specs: Sequence[uplot.Series],
    x_label: str = "step",
    y_label: str = "",
    order: float | None = None,
    y_range: tuple[float, float] | None = None,
    visible: bool = True,
    y_soft: tuple[float | None, float | None] = (None, None),
):
    """A live uPlot: axis titles that fit, at least two y ticks, room above the top tick.

    `y_range`: a fixed y range; `y_soft` (low, high): the y axis reaches at least down to low
    and up to high (a near-constant signal keeps several distinct ticks instead of one)."""
    if len(y_label) > Y_LABEL_MAX_CHARS:
        raise ValueError(f"y label {y_label!r} is longer than {Y_LABEL_MAX_CHARS} characters")
    scales = {"x": uplot.Scale(time=False, auto=True)}
    if y_range is not None:
        scales["y"] = uplot.Scale(auto=False, range=y_range)
    elif y_soft != (None, None):
        # uPlot's range config: a soft limit in mode 1 is used whenever the data lie inside it
        lo, hi = y_soft
        part = lambda v: {"pad": 0.1} if v is None else {"pad": 0.1, "soft": v, "mode": 1}
        scales["y"] = uplot.Scale(auto=True, range={"min": part(lo), "max": part(hi)})
    axis = {"font": AXIS_FONT, "labelFont": AXIS_FONT, "labelSize": 16, "labelGap": 2}
    return gui.add_uplot(
        data=tuple(np.zeros(1) for _ in range(len(specs) + 1)),
        series=(uplot.Series(label=x_label), *specs),
        title=title,
        scales=scales,
        axes=(
            uplot.Axis(label=x_label, size=36, space=50, **axis),
            # space: the least pixels between y ticks (uPlot's default 30 leaves one tick on
            # a short plot)
            uplot.Axis(label=y_label, size=52, space=22, incrs=Y_INCRS, **axis),
        ),
        padding=(14, 22, 0, 0),
        aspect=PLOT_ASPECT,
        order=order,
        visible=visible,
    )


class PlotVariants:
    """One chart per series layout (key), all at the same place in the panel; one shown."""

    def __init__(
        self,
        gui,
        folder,
        title: str,
        x_label: str,
        y_label: str,
        order: float,
        y_soft: tuple[float | None, float | None] = (None, None),
    ):
        self.gui, self.folder, self.title, self.y_soft = gui, folder, title, y_soft
        self.x_label, self.y_label, self.order = x_label, y_label, order
        self.handles: dict[tuple, object] = {}
        self.key: tuple | None = None
        self.generation = 0
        """Flipped by `renew`: the next `use` shows a chart the page mounts afresh."""
        self.aspect = PLOT_ASPECT
        self.visible = True

    def renew(self) -> None:
        """After a scene switch: the next `use` shows the other of two charts per layout
        (hidden until now, so the page mounts it with no x range carried over)."""
        self.generation ^= 1

    def use(self, key: tuple, specs: Sequence[uplot.Series], y_range=None):
        """Show the chart for `key` (made the first time, with `specs`); hide the others."""
        key = (self.generation, *key)
        if key not in self.handles:
            with self.folder:
                self.handles[key] = add_plot(
                    self.gui,
                    self.title,
                    specs,
                    self.x_label,
                    self.y_label,
                    order=self.order + 1e-3 * len(self.handles),
                    y_range=y_range,
                    visible=False,
                    y_soft=self.y_soft,
                )
            self.handles[key].aspect = self.aspect
        for k, h in self.handles.items():
            want = self.visible and k == key
            if h.visible != want:
                h.visible = want
        self.key = key
        return self.handles[key]

    @property
    def active(self):
        return self.handles[self.key]

    def set_visible(self, on: bool) -> None:
        self.visible = on
        for k, h in self.handles.items():
            want = on and k == self.key
            if h.visible != want:
                h.visible = want

    def set_aspect(self, aspect: float) -> None:
        self.aspect = aspect
        for h in self.handles.values():
            h.aspect = aspect
