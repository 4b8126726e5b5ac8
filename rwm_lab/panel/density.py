"""The Trajectory density folder: one heatmap per condition, with axes, titles and a shared
colour scale (log occupancy), drawn by matplotlib off screen (no pyplot, no display) in a worker
thread, and the caption that names the axes."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence

import numpy as np

from rwm_lab.core.metrics import TrajectoryDensity
from rwm_lab.panel.page import Page
from rwm_lab.sim.families import family_of
from rwm_lab.sim.session import Session, StepRecord

WIDTH_PX, HEIGHT_PX = 720, 300
"""The image's size: wide enough for four heatmaps side by side in the panel."""
DENSITY_EVERY_S = 3.0
"""Wall seconds between two density images (each is a matplotlib figure, ~0.1 s to draw)."""
DENSITY_ORDER = ("unperturbed", "perturbed-none", "perturbed-rwm", "perturbed-jacobian")


def density_figure(
    counts: dict[str, np.ndarray],
    labels: Sequence[str],
    extent: tuple[float, float, float, float] | None,
    order: Sequence[str] = (),
):
    """A matplotlib Figure: one log(1 + count) heatmap per condition (counts[c]: (bins, bins),
    an image: rows y from the top down, columns x), titled with the condition and its steps,
    axes named `labels`, one colour bar for all. `extent` (x0, x1, y0, y1) in the axes' units (None: bin indices)."""
    from matplotlib.figure import Figure

    names = [c for c in order if c in counts] + [c for c in counts if c not in order]
    fig = Figure(figsize=(WIDTH_PX / 100, HEIGHT_PX / 100), dpi=100, layout="constrained")
    axes = fig.subplots(1, max(len(names), 1), squeeze=False)[0]
    top = max((float(np.log1p(counts[c]).max()) for c in names), default=1.0) or 1.0
    image = None
    for ax, name in zip(axes, names):
        image = ax.imshow(
            np.log1p(counts[name]),
            origin="upper",
            extent=extent,
            aspect="auto",
            cmap="viridis",
            vmin=0.0,
            vmax=top,
            interpolation="nearest",
        )
        ax.set_title(f"{name}\n{int(counts[name].sum())} steps", fontsize=8)
        ax.set_xlabel(labels[0], fontsize=7)
        ax.tick_params(labelsize=6)
    axes[0].set_ylabel(labels[1], fontsize=7)
    for ax in axes[1:]:
        ax.tick_params(labelleft=False)
    if image is not None:
        bar = fig.colorbar(image, ax=list(axes), shrink=0.9)
        bar.set_label("log(1 + steps per bin)", fontsize=7)
        bar.ax.tick_params(labelsize=6)
    return fig


def density_image(
    counts: dict[str, np.ndarray],
    labels: Sequence[str],
    extent: tuple[float, float, float, float] | None,
    order: Sequence[str] = (),
) -> np.ndarray:
    """(HEIGHT_PX, WIDTH_PX, 3) uint8 RGB of `density_figure`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = density_figure(counts, labels, extent, order)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


class DensityView:
    """The Trajectory density folder: every condition's occupancy of the scene's two axes."""

    def __init__(self, page: Page):
        self.page = page
        gui = page.gui
        with gui.add_folder("Trajectory density", expand_by_default=False):
            self.md = gui.add_markdown("no steps yet")
            self.img = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="density")
        self.density: TrajectoryDensity | None = None
        self.labels: tuple[str, str] = ("", "")
        self._job: threading.Thread | None = None
        self._next = 0.0

    def install(self, session: Session) -> None:
        scene = session.scene
        self.density = TrajectoryDensity.from_config(scene.run)
        # the scene's names for the axes (run.density_labels, else the family's), else generic
        self.labels = tuple(family_of(scene).density_labels(scene)) or self.density.axis_labels()
        self._job, self._next = None, 0.0
        self.md.content = "no steps yet"

    def add(self, r: StepRecord) -> None:
        self.density.add(r.obs, TrajectoryDensity.condition(r.perturbation_on, r.controller), r.z)

    def draw(self) -> None:
        """Heatmaps of every condition seen so far, drawn by matplotlib in a worker thread (a
        figure takes ~0.1 s), shown by the frame after it is ready."""
        density = self.density
        if not density.counts or (self._job is not None and self._job.is_alive()):
            return
        now = time.perf_counter()
        if now < self._next:
            return
        runner = self.page.runner
        # unpaced, the figure's time is time not spent stepping: drawn less often
        self._next = now + DENSITY_EVERY_S * (4 if math.isinf(runner.speed) else 1)
        counts = {c: v.copy() for c, v in density.counts.items()}
        extent = tuple(density.extent) if len(density.extent or ()) == 4 else None
        labels = self.labels if density.axes == "obs" else density.axis_labels()

        def draw() -> None:
            image = density_image(counts, labels, extent, DENSITY_ORDER)
            runner.call(lambda r: self._publish(density, image, counts, labels))

        self._job = threading.Thread(target=draw, daemon=True, name="rwm-lab-density")
        self._job.start()

    def _publish(self, density, image, counts, labels) -> None:
        """Loop thread: show a drawn image (unless the scene changed meanwhile)."""
        if density is not self.density:
            return
        self.img.image = image
        order = [c for c in DENSITY_ORDER if c in counts] + [
            c for c in counts if c not in DENSITY_ORDER
        ]
        steps = ", ".join(f"{c}: {int(counts[c].sum())} steps" for c in order)
        self.md.content = f"x: {labels[0]}, y: {labels[1]}; colour: log(1 + steps per bin); {steps}"
