"""The point mass's reaches as a sink: each reach's signed directional error and its phase
(baseline, perturbed, washout), and the after-effect numbers a learning curve is judged by."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rwm_lab.sim.session import StepRecord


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
