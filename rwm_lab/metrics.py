"""Metrics: reach directional error, per-cycle normalisation, bootstrap intervals. Pure."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats


def signed_angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    """Signed angle from 2-D vector u to v, degrees in (-180, 180] (counter-clockwise > 0)."""
    cross = u[0] * v[1] - u[1] * v[0]
    return float(np.degrees(np.arctan2(cross, float(np.dot(u, v)))))


@dataclass
class Reach:
    index: int
    """Reach number since the session started."""
    target_index: int
    directional_error_deg: float
    """Signed angle between start->target and start->position at peak speed."""
    peak_speed: float
    endpoint_error: float
    """Distance to the target at the end of the outward movement, metres."""


class ReachTracker:
    """Follows an outward reach and measures its initial directional error."""

    def __init__(self):
        self.count = 0
        self._start: np.ndarray | None = None

    def begin(self, position: np.ndarray, target: np.ndarray, target_index: int) -> None:
        self._start, self._target, self._target_index = position.copy(), target.copy(), target_index
        self._peak_speed, self._peak_pos = -1.0, position.copy()

    def observe(self, position: np.ndarray, velocity: np.ndarray) -> None:
        if self._start is None:
            return
        speed = float(np.linalg.norm(velocity))
        if speed > self._peak_speed:
            self._peak_speed, self._peak_pos = speed, position.copy()

    def end(self, position: np.ndarray) -> Reach | None:
        if self._start is None:
            return None
        err = signed_angle_deg(self._target - self._start, self._peak_pos - self._start)
        reach = Reach(self.count, self._target_index, err, self._peak_speed,
                      float(np.linalg.norm(position - self._target)))
        self.count += 1
        self._start = None
        return reach


def normalise_reward(x: float, none_on: float, none_off: float) -> float:
    """No Adaptation's ON reward -> 0, its OFF reward -> 1 (paper section 5.3)."""
    return (x - none_on) / (none_off - none_on)


def normalise_error(x: float, none_on: float, none_off: float) -> float:
    """No Adaptation's ON control error -> 1, its OFF error -> 0."""
    return (x - none_off) / (none_on - none_off)


def median_ci(values: np.ndarray, confidence: float = 0.95, seed: int = 0,
              n_resamples: int = 10000) -> tuple[float, float, float]:
    """Median and its bootstrapped (percentile) confidence interval."""
    v = np.asarray(values, dtype=np.float64)
    if v.size < 2:
        m = float(np.median(v)) if v.size else float("nan")
        return m, m, m
    res = stats.bootstrap((v,), np.median, confidence_level=confidence, n_resamples=n_resamples,
                          method="percentile", random_state=np.random.default_rng(seed))
    return float(np.median(v)), float(res.confidence_interval.low), float(res.confidence_interval.high)


def binomial_ci(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval of a proportion k/n."""
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact")
    return float(ci.low), float(ci.high)


class TrajectoryDensity:
    """2-D histograms of a pair of observation components, one per condition (paper fig. 4B).

    Conditions: "unperturbed", "perturbed-<controller>". Values outside the range are clipped
    into the border bins so that nothing is silently dropped.
    """

    def __init__(self, pair: tuple[int, int], bins: int, extent: tuple[float, float, float, float]):
        self.pair, self.bins, self.extent = pair, bins, extent
        self.counts: dict[str, np.ndarray] = {}

    @staticmethod
    def condition(perturbation_on: bool, controller: str) -> str:
        return f"perturbed-{controller}" if perturbation_on else "unperturbed"

    def add(self, obs: np.ndarray, condition: str) -> None:
        x0, x1, y0, y1 = self.extent
        i = int(np.clip((obs[self.pair[0]] - x0) / (x1 - x0) * self.bins, 0, self.bins - 1))
        j = int(np.clip((obs[self.pair[1]] - y0) / (y1 - y0) * self.bins, 0, self.bins - 1))
        grid = self.counts.setdefault(condition, np.zeros((self.bins, self.bins), np.float32))
        grid[self.bins - 1 - j, i] += 1  # image rows run top to bottom

    def normalised(self, condition: str) -> np.ndarray:
        """(bins, bins) occupancy as a fraction of the condition's steps."""
        grid = self.counts[condition]
        return grid / max(float(grid.sum()), 1.0)
