"""The Trajectory density folder's image: one heatmap per condition, with axes, titles and a
shared colour scale (log occupancy), drawn by matplotlib off screen (no pyplot, no display)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

WIDTH_PX, HEIGHT_PX = 720, 300
"""The image's size: wide enough for four heatmaps side by side in the panel."""


def density_figure(
    counts: dict[str, np.ndarray],
    labels: Sequence[str],
    extent: tuple[float, float, float, float] | None,
    order: Sequence[str] = (),
):
    """A matplotlib Figure: one log(1 + count) heatmap per condition (counts[c]: (bins, bins),
    an image: rows y from the top down, columns x), titled with the condition and its steps, axes named `labels`, one colour
    bar for all. `extent` (x0, x1, y0, y1) in the axes' units (None: bin indices)."""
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
