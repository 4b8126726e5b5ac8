"""The classroom after-effect: baseline -> rotation -> washout, per-reach directional error.

`run_aftereffect` runs the scene's schedule with a controller and returns each reach's signed
initial directional error and phase; `summarise` turns that into the numbers the README
states; `plot_learning_curves` draws the classic learning-curve figure.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rwm_lab.config.scene import Scene
from rwm_lab.sim.conditions import condition_session
from rwm_lab.sim.run import run
from rwm_lab.sinks.reaches import ReachCollector, ReachSeries, reach_phase, summarise

__all__ = [
    "ReachCollector",
    "ReachSeries",
    "plot_learning_curves",
    "reach_phase",
    "run_aftereffect",
    "summarise",
]


def run_aftereffect(
    scene: Scene, controller: str, seed: int | None = None, sinks=()
) -> ReachSeries:
    """The scene's schedule with one condition, through `run`; every reach's error and phase."""
    session = condition_session(scene, controller, seed if seed is not None else scene.run.seed)
    collector = ReachCollector()
    run(session, scene.run.steps, (collector, *sinks))
    return collector.series(controller)


def plot_learning_curves(series: list[ReachSeries], path: Path, title: str) -> None:
    """Directional error per reach, phases shaded, one line per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    first = series[0]
    idx = np.arange(len(first.errors))
    for phase, colour in (("perturbed", "#f3d9c4"),):
        where = np.flatnonzero(first.phases == phase)
        if where.size:
            ax.axvspan(where[0] - 0.5, where[-1] + 0.5, color=colour, label="rotation ON")
    for s in series:
        ax.plot(idx, s.errors, marker="o", ms=3, lw=1, label=f"controller: {s.controller}")
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("reach")
    ax.set_ylabel("initial directional error (deg)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
