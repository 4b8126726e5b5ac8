"""The point mass's reaches as a sink: each reach's signed directional error and its phase
(baseline, perturbed, washout, clamp), and the numbers a learning curve is judged by: the
after-effect (`summarise`) and the motor-learning measures (`motor_summary`: the two-state
model's fit, savings on a second exposure, retention in error-clamp trials)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rwm_lab.core.two_state import fit_two_state
from rwm_lab.sim.session import StepRecord


@dataclass
class ReachSeries:
    controller: str
    errors: np.ndarray
    """(R,) signed initial directional error per reach, degrees."""
    phases: np.ndarray
    """(R,) "baseline", "perturbed", "washout" or "clamp" (error-clamp trials)."""
    cycles: np.ndarray | None = None
    """(R,) the perturbation cycle of each reach (-1 before the first ON period), if known."""


def reach_phase(record: StepRecord) -> str:
    if record.perturbation_on:
        return "perturbed"
    if getattr(record, "clamp", False):
        return "clamp"
    return "baseline" if record.cycle < 0 else "washout"


class ReachCollector:
    """A sink that keeps every reach's error, phase and cycle."""

    def __init__(self):
        self.errors: list[float] = []
        self.phases: list[str] = []
        self.cycles: list[int] = []

    def __call__(self, record: StepRecord) -> None:
        if record.reach is not None:
            self.errors.append(record.reach.directional_error_deg)
            self.phases.append(reach_phase(record))
            self.cycles.append(int(record.cycle))

    def series(self, controller: str) -> ReachSeries:
        return ReachSeries(
            controller, np.array(self.errors), np.array(self.phases), np.array(self.cycles, int)
        )


def _reaches_to(errors: np.ndarray, threshold: float) -> float | None:
    """Index of the first reach whose |error| is below `threshold`; None if none is."""
    hit = np.flatnonzero(np.abs(errors) < threshold)
    return float(hit[0]) if hit.size else None


def summarise(s: ReachSeries, n: int = 8) -> dict[str, float | None]:
    """First/last-n means per phase (the quantities the after-effect criteria use).

    first8/last8 are means of |error| (for anisotropic gains the sign depends on the target);
    first_perturbed and first_washout are signed, so the after-effect's sign shows.
    `reaches_to_half`: perturbed reaches until the first whose |error| is below half the first
    n's mean |error|; None when that never happens (no adaptation).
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
        "reaches_to_half": _reaches_to(pert, np.abs(pert[:n]).mean() / 2),
    }


def savings(s: ReachSeries, n: int = 8) -> dict | None:
    """Two or more exposures to the perturbation (cycles): each exposure's reaches to half
    adaptation against one threshold (half the first exposure's first-n mean |error|), its
    first reach and its first-16 mean |error|. `ratio` = first exposure's reaches to half /
    second's (> 1: faster the second time, i.e. savings); `shows_savings` says so, None if
    either exposure never reached half. None with fewer than two exposures."""
    if s.cycles is None:
        return None
    on = s.phases == "perturbed"
    exposures = [k for k in sorted(set(s.cycles[on].tolist())) if k >= 0]
    if len(exposures) < 2:
        return None
    first = s.errors[on & (s.cycles == exposures[0])]
    threshold = float(np.abs(first[:n]).mean() / 2)
    rows = []
    for k in exposures:
        e = s.errors[on & (s.cycles == k)]
        rows.append(
            {
                "cycle": int(k),
                "reaches": len(e),
                "first_deg": float(e[0]),
                "first16_mean_abs_deg": float(np.abs(e[:16]).mean()),
                "last8_mean_abs_deg": float(np.abs(e[-n:]).mean()),
                "reaches_to_half": _reaches_to(e, threshold),
            }
        )
    t1, t2 = rows[0]["reaches_to_half"], rows[1]["reaches_to_half"]
    ratio = None if t1 is None or t2 is None else float((t1 + 1) / (t2 + 1))
    return {
        "threshold_deg": threshold,
        "exposures": rows,
        "ratio": ratio,
        "ratio_definition": "(reaches to half, 1st exposure + 1) / (2nd exposure + 1)",
        "shows_savings": None if ratio is None else bool(ratio > 1.0),
        "first16_ratio": float(rows[0]["first16_mean_abs_deg"] / rows[1]["first16_mean_abs_deg"]),
    }


def retention(s: ReachSeries, n: int = 8) -> dict | None:
    """Error-clamp trials after an exposure: the adaptation each clamp reach shows (its error
    relative to the baseline, sign flipped: what the controller still pushes against the
    perturbation), the fraction of it left after the clamp, and a geometric decay per reach
    fitted to it (half-life in reaches); the fraction and the decay are None when the first
    clamp reaches show less than 1 degree of adaptation (nothing to retain). None without clamp
    reaches."""
    clamp = s.phases == "clamp"
    if not clamp.any():
        return None
    base = s.errors[s.phases == "baseline"]
    offset = float(base.mean()) if base.size else 0.0
    x = -(s.errors[clamp] - offset)
    pert = s.errors[s.phases == "perturbed"]
    out = {
        "clamp_reaches": int(clamp.sum()),
        "first_clamp_deg": float(x[0]),
        "first8_clamp_deg": float(x[:n].mean()),
        "last8_clamp_deg": float(x[-n:].mean()),
        "retained_fraction": float(x[-n:].mean() / x[:n].mean()) if x[:n].mean() > 1 else None,
        "last8_perturbed_abs_deg": float(np.abs(pert[-n:]).mean()) if pert.size else None,
    }
    ok = x > 1e-3
    if ok.sum() >= 3 and x[:n].mean() > 1:
        idx = np.arange(len(x))[ok]
        slope = float(np.polyfit(idx, np.log(x[ok]), 1)[0])
        r = float(np.exp(slope))
        out["decay_per_reach"] = r
        out["half_life_reaches"] = float(np.log(0.5) / slope) if slope < 0 else None
    else:
        out["decay_per_reach"], out["half_life_reaches"] = None, None
    return out


def motor_summary(s: ReachSeries, n: int = 8, n_boot: int = 100) -> dict:
    """`summarise` plus the motor-learning measures: `two_state` (the fit, its intervals, its
    error and the human values), `savings` and `retention` (None where the schedule has no
    second exposure or no clamp trials)."""
    out: dict = dict(summarise(s, n))
    out["two_state"] = fit_two_state(s.errors, s.phases, n_boot=n_boot)
    out["savings"] = savings(s, n)
    out["retention"] = retention(s, n)
    return out
