"""The classroom after-effect: baseline -> rotation -> washout, per-reach directional error.

`run_aftereffect` runs the scene's schedule with a controller and returns each reach's signed
initial directional error and phase; `summarise` turns that into the numbers the README
states; `plot_learning_curves` draws the classic learning-curve figure.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rwm_lab.loop import Session, StepRecord
from rwm_lab.scene import Scene


@dataclass
class ReachSeries:
    controller: str
    errors: np.ndarray
    """(R,) signed initial directional error per reach, degrees."""
    phases: np.ndarray
    """(R,) "baseline", "perturbed" or "washout"."""


def reach_phase(record: StepRecord) -> str:
    if record.perturbation_on:
        return "perturbed"
    return "baseline" if record.cycle < 0 else "washout"


class ReachCollector:
    """A sink that keeps every reach's error and phase."""

    def __init__(self):
        self.errors: list[float] = []
        self.phases: list[str] = []

    def __call__(self, record: StepRecord) -> None:
        if record.reach is not None:
            self.errors.append(record.reach.directional_error_deg)
            self.phases.append(reach_phase(record))

    def series(self, controller: str) -> ReachSeries:
        return ReachSeries(controller, np.array(self.errors), np.array(self.phases))


def run_aftereffect(scene: Scene, controller: str, seed: int | None = None,
                    sinks=()) -> ReachSeries:
    session = Session(scene, controller=controller, seed=seed)
    collector = ReachCollector()
    session.run(scene.run.steps, sinks=(collector, *sinks))
    return collector.series(controller)


def summarise(s: ReachSeries, n: int = 8) -> dict[str, float]:
    """First/last-n means per phase (the quantities the after-effect criteria use).

    first8/last8 are means of |error| (for anisotropic gains the sign depends on the target);
    first_perturbed and first_washout are signed, so the after-effect's sign shows.
    """
    base = s.errors[s.phases == "baseline"]
    pert = s.errors[s.phases == "perturbed"]
    wash = s.errors[s.phases == "washout"]
    return {
        "baseline_mean": float(base.mean()),
        "first_perturbed": float(pert[0]),
        "first8_perturbed": float(np.abs(pert[:n]).mean()),
        "last8_perturbed": float(np.abs(pert[-n:]).mean()),
        "adapted_ratio": float(np.abs(pert[-n:]).mean() / np.abs(pert[:n]).mean()),
        "first_washout": float(wash[0]),
        "last8_washout": float(wash[-n:].mean()),
        "first8_washout": float(np.abs(wash[:n]).mean()),
        "reaches_to_half": float(np.argmax(np.abs(pert) < np.abs(pert[:n]).mean() / 2)),
    }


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
