"""Metrics: reach directional error, per-cycle normalisation, bootstrap intervals. Pure."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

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
        reach = Reach(
            self.count,
            self._target_index,
            err,
            self._peak_speed,
            float(np.linalg.norm(position - self._target)),
        )
        self.count += 1
        self._start = None
        return reach


def normalise_reward(x: float, none_on: float, none_off: float) -> float:
    """No Adaptation's ON reward -> 0, its OFF reward -> 1 (paper section 5.3)."""
    return (x - none_on) / (none_off - none_on)


def normalise_error(x: float, none_on: float, none_off: float) -> float:
    """No Adaptation's ON control error -> 1, its OFF error -> 0."""
    return (x - none_off) / (none_on - none_off)


def median_ci(
    values: np.ndarray, confidence: float = 0.95, seed: int = 0, n_resamples: int = 10000
) -> tuple[float, float, float]:
    """Median and its bootstrapped (percentile) confidence interval."""
    v = np.asarray(values, dtype=np.float64)
    if v.size < 2:
        m = float(np.median(v)) if v.size else float("nan")
        return m, m, m
    res = stats.bootstrap(
        (v,),
        np.median,
        confidence_level=confidence,
        n_resamples=n_resamples,
        method="percentile",
        random_state=np.random.default_rng(seed),
    )
    return (
        float(np.median(v)),
        float(res.confidence_interval.low),
        float(res.confidence_interval.high),
    )


BOOTSTRAP_STAGES = {
    1: "seed bootstrap, one stage: seeds resampled, their values pooled",
    2: "seed bootstrap, two stages: seeds resampled, then each drawn seed's values",
}
"""What an interval from `seed_bootstrap(..., stages=k)` is: the label its outputs carry."""


def seed_bootstrap(
    groups: Sequence[np.ndarray] | dict,
    statistic: Callable = np.median,
    *,
    stages: Literal[1, 2],
    confidence: float = 0.95,
    seed: int = 0,
    n_resamples: int = 10000,
) -> tuple[float, float, float]:
    """Seeds as the unit: the statistic of all values pooled and a percentile interval.

    `groups`: one array of values per seed (e.g. its per-cycle values; or seed -> array);
    seeds with no values are left out. Each resample draws len(groups) seeds with replacement;
    `stages=1` pools the drawn seeds' values as measured, `stages=2` also resamples each drawn
    seed's values with replacement (for a seed's own values that are noisy samples too, as a
    step protocol's cycles are). One seed gives no interval with one stage (the point thrice);
    with two, one seed of several values still has its values resampled.
    `statistic(x)`, and `statistic(x, axis=-1)` for one stage over equal-sized seeds."""
    if isinstance(groups, dict):
        groups = list(groups.values())
    groups = [np.asarray(g, dtype=np.float64).ravel() for g in groups]
    groups = [g for g in groups if g.size]
    if not groups:
        return float("nan"), float("nan"), float("nan")
    point = float(statistic(np.concatenate(groups)))
    if stages not in BOOTSTRAP_STAGES:
        raise ValueError(f"stages={stages!r}: accepted: 1 or 2")
    if len(groups) < 2 and (stages == 1 or groups[0].size < 2):
        return point, point, point
    rng = np.random.default_rng(seed)
    n = len(groups)
    if stages == 2:
        values = np.empty(n_resamples)
        for b in range(n_resamples):
            drawn = [groups[i] for i in rng.integers(n, size=n)]
            values[b] = statistic(
                np.concatenate([g[rng.integers(g.size, size=g.size)] for g in drawn])
            )
    else:
        draws = rng.integers(0, n, size=(n_resamples, n))
        if len({g.size for g in groups}) == 1:  # equal sizes: one vectorised pass
            stacked = np.stack(groups)  # (seeds, m)
            values = statistic(stacked[draws].reshape(n_resamples, -1), axis=-1)
        else:
            values = np.array([statistic(np.concatenate([groups[i] for i in d])) for d in draws])
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(values, [alpha, 1.0 - alpha])
    return point, float(lo), float(hi)


def binomial_ci(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval of a proportion k/n."""
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact")
    return float(ci.low), float(ci.high)


class TrajectoryDensity:
    """2-D histograms of the trajectory, one per condition (paper fig. 4B).

    Axes: `axes="obs"` takes the observation components `pair` over `extent`; `axes="latent-pca"`
    takes the first two principal components of the latent z, fitted on the first `pca_steps`
    steps (whatever their condition), whose range, widened by half on each side, sets the extent;
    those steps are then binned too, so nothing is lost. Conditions: "unperturbed",
    "perturbed-<controller>". Values outside the range are clipped into the border bins so that
    nothing is silently dropped.
    """

    def __init__(
        self,
        pair: tuple[int, int],
        bins: int,
        extent: tuple[float, float, float, float],
        axes: str = "obs",
        pca_steps: int = 500,
    ):
        if axes not in ("obs", "latent-pca"):
            raise ValueError(f"axes={axes!r}; accepted: 'obs', 'latent-pca'")
        self.pair, self.bins, self.extent, self.axes = pair, bins, extent, axes
        self.pca_steps = pca_steps
        self.counts: dict[str, np.ndarray] = {}
        self._pending: list[tuple[np.ndarray, str]] = []
        self._mean: np.ndarray | None = None
        self._basis: np.ndarray | None = None  # (2, D) principal directions
        self.explained: tuple[float, float] | None = None
        """Fractions of the latent's variance along PC1 and PC2 (latent-pca, once fitted)."""

    @classmethod
    def from_config(cls, run) -> TrajectoryDensity:
        """From a scene's `RunConfig`."""
        return cls(
            run.density_pair,
            run.density_bins,
            run.density_extent,
            run.density_axes,
            run.density_pca_steps,
        )

    @staticmethod
    def condition(perturbation_on: bool, controller: str) -> str:
        return f"perturbed-{controller}" if perturbation_on else "unperturbed"

    def axis_labels(self) -> tuple[str, str]:
        if self.axes == "obs":
            return f"obs[{self.pair[0]}]", f"obs[{self.pair[1]}]"
        if self.explained is None:
            return "PC1 of z", "PC2 of z"
        return (
            f"PC1 of z ({100 * self.explained[0]:.0f}% of its variance)",
            f"PC2 of z ({100 * self.explained[1]:.0f}%)",
        )

    def add(self, obs: np.ndarray, condition: str, z: np.ndarray | None = None) -> None:
        """One step: its observation and (for latent-pca) its latent."""
        if self.axes == "obs":
            self._bin(obs[self.pair[0]], obs[self.pair[1]], condition)
            return
        if z is None:
            raise ValueError("latent-pca density needs the step's latent z")
        if self._basis is None:
            self._pending.append((np.asarray(z, np.float64).copy(), condition))
            if len(self._pending) >= self.pca_steps:
                self._fit_pca()
            return
        x, y = self._basis @ (np.asarray(z, np.float64) - self._mean)
        self._bin(x, y, condition)

    def finish(self) -> None:
        """Bin what is still waiting for the PCA (a run shorter than `pca_steps`)."""
        if self._pending:
            self._fit_pca()

    def _fit_pca(self) -> None:
        Z = np.stack([z for z, _ in self._pending])
        self._mean = Z.mean(axis=0)
        _, sv, vt = np.linalg.svd(Z - self._mean, full_matrices=False)
        self._basis = vt[:2]
        var = sv**2
        self.explained = (float(var[0] / var.sum()), float(var[1] / var.sum()))
        P = (Z - self._mean) @ self._basis.T
        lo, hi = P.min(axis=0), P.max(axis=0)
        pad = 0.5 * np.maximum(hi - lo, 1e-6)
        self.extent = (
            float(lo[0] - pad[0]),
            float(hi[0] + pad[0]),
            float(lo[1] - pad[1]),
            float(hi[1] + pad[1]),
        )
        for (x, y), (_, cond) in zip(P, self._pending, strict=True):
            self._bin(x, y, cond)
        self._pending = []

    def _bin(self, x: float, y: float, condition: str) -> None:
        x0, x1, y0, y1 = self.extent
        i = int(np.clip((x - x0) / (x1 - x0) * self.bins, 0, self.bins - 1))
        j = int(np.clip((y - y0) / (y1 - y0) * self.bins, 0, self.bins - 1))
        grid = self.counts.setdefault(condition, np.zeros((self.bins, self.bins), np.float32))
        grid[self.bins - 1 - j, i] += 1  # image rows run top to bottom

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything binned or waiting so far, as plain arrays (`restore` reads them back)."""
        out = {f"counts/{c}": g for c, g in self.counts.items()}
        out["extent"] = np.asarray(self.extent, np.float64)
        if self._basis is not None:
            out["pca_mean"], out["pca_basis"] = self._mean, self._basis
            out["pca_explained"] = np.asarray(self.explained, np.float64)
        if self._pending:
            out["pending_z"] = np.stack([z for z, _ in self._pending])
            out["pending_condition"] = np.array([c for _, c in self._pending], dtype=str)
        return out

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Go on from `arrays()` of a density with the same settings."""
        self.counts = {
            k.split("/", 1)[1]: np.asarray(v, np.float32)
            for k, v in arrays.items()
            if k.startswith("counts/")
        }
        self.extent = tuple(float(x) for x in arrays["extent"])
        if "pca_basis" in arrays:
            self._mean, self._basis = arrays["pca_mean"], arrays["pca_basis"]
            self.explained = tuple(float(x) for x in arrays["pca_explained"])
        pending = zip(arrays.get("pending_z", ()), arrays.get("pending_condition", ()))
        self._pending = [(np.asarray(z, np.float64), str(c)) for z, c in pending]

    def normalised(self, condition: str) -> np.ndarray:
        """(bins, bins) occupancy as a fraction of the condition's steps."""
        grid = self.counts[condition]
        return grid / max(float(grid.sum()), 1.0)
