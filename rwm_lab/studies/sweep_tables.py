"""A sweep's tables and figure: each grid point's conditions aggregated over seeds, by the
scene's task family (`rwm_lab.sim.families`).

Reaching scenes: the after-effect summary per seed (`summarise`) and the mean over seeds of each
number. Locomotion scenes: the step protocol's table (`pooled_table`, cycles pooled over seeds),
or for drifting gains the reward per step and control error. On top, every headline number gets
a one-stage seed-bootstrap interval (`seed_bootstrap(..., stages=1)`: seeds resampled with
replacement, what the drawn seeds measured pooled), labelled `ONE_STAGE` in the summary; the
step protocol's own medians keep their two-stage intervals (seeds, then cycles within them).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rwm_lab.config.scene import Scene
from rwm_lab.core.metrics import BOOTSTRAP_STAGES, seed_bootstrap
from rwm_lab.sim.families import family_named, family_of
from rwm_lab.studies.traces import as_trace

POINTMASS_HEADLINE = ("adapted_ratio", "first_washout")
DMC_HEADLINE = ("reward", "control_error")
ONE_STAGE = BOOTSTRAP_STAGES[1]
"""The interval of `seed_bootstrap` entries and of the reaching scenes' means over seeds."""


def _boot(groups) -> tuple[float, float, float]:
    return seed_bootstrap(groups, np.mean, stages=1)


def aggregate(scene: Scene, results: dict[str, dict[int, dict]]) -> dict[str, dict]:
    """One grid point's table (see `pointmass_table` and `dmc_table`)."""
    if not results:
        return {}
    family = family_of(scene)
    if family.aggregation == "reaches":
        return pointmass_table(results)
    if family.baseline not in results:
        return {}  # the step protocol normalises by No Adaptation
    return dmc_table(results, scene.perturbation.mode == "drift")


def headline(scene_kind: str, entry: dict) -> dict[str, tuple[float, float, float]]:
    """The numbers the figure draws for one (grid point, condition); `scene_kind`: the
    summary's "kind" (the scene's env kind) or a family's name."""
    if family_named(scene_kind).aggregation == "reaches":
        return {
            k: entry["mean_over_seeds"][k]
            for k in POINTMASS_HEADLINE
            if k in entry.get("mean_over_seeds", {})
        }
    if "seed_bootstrap" in entry:
        return dict(entry["seed_bootstrap"])
    return {k: entry[k] for k in ("reward_per_step", "control_error") if k in entry}


def pointmass_table(results: dict[str, dict[int, dict]]) -> dict[str, dict]:
    """{condition: {seed: result}} -> per condition: the experiment's summary per seed and the
    mean over seeds of each number with its seed-bootstrap 95% interval."""
    from rwm_lab.sinks.reaches import ReachSeries, summarise

    table: dict[str, dict] = {}
    for cond, by_seed in results.items():
        per_seed = {}
        for seed, r in sorted(by_seed.items()):
            series = ReachSeries(cond, r["reach_errors"], r["reach_phases"])
            try:
                per_seed[seed] = summarise(series)
            except (IndexError, ValueError) as exc:  # too short for a phase
                per_seed[seed] = {"error": f"no summary: {type(exc).__name__}: {exc}"}
        good = [s for s in per_seed.values() if "error" not in s]
        keys = list(good[0]) if good else []
        table[cond] = {
            "per_seed": {str(s): v for s, v in per_seed.items()},
            "seeds": len(good),
            "mean_over_seeds": {k: _boot([[s[k]] for s in good]) for k in keys},
        }
    return table


def dmc_table(results: dict[str, dict[int, dict]], drift: bool) -> dict[str, dict]:
    """{condition: {seed: result}} -> per condition: the experiment's step-protocol table
    (`pooled_table`: cycles of all seeds pooled) with each median's interval recomputed with
    seeds as the unit. Drifting gains (no OFF periods): reward per step and control error, the
    mean over seeds."""
    from rwm_lab.studies.protocol import pooled_table

    seeds = sorted({s for by_seed in results.values() for s in by_seed})
    per_seed = {s: {c: as_trace(results[c][s]) for c in results if s in results[c]} for s in seeds}
    if drift:
        table = {}
        for cond in results:
            traces = [per_seed[s][cond] for s in seeds if cond in per_seed[s]]
            table[cond] = {
                "seeds": len(traces),
                "reward_per_step": _boot([[t.reward.mean()] for t in traces]),
                "control_error": _boot([[np.nanmean(t.latent_error)] for t in traces]),
            }
        return table
    table = pooled_table(per_seed)
    for p in table.values():  # the cycles that count (pooled_table left out the excluded ones)
        counted = sorted({r["seed"] for r in p["cycles"]})
        by_seed = {
            key: [[r[key] for r in p["cycles"] if r["seed"] == s] for s in counted]
            for key in ("norm_reward_on", "norm_error_on")
        }
        p["seeds"] = len(counted)
        p["seed_bootstrap"] = {
            "reward": _boot(by_seed["norm_reward_on"]),
            "control_error": _boot(by_seed["norm_error_on"]),
        }
    return table


def plot_sweep(summary: dict, path: Path) -> None:
    """One panel per headline number: grid points along x, one line per condition, seed-bootstrap
    95% intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = summary["points"]
    metrics: list[str] = []
    for pt in points:
        for entry in pt["conditions"].values():
            for m in headline(summary["kind"], entry):
                if m not in metrics:
                    metrics.append(m)
    if not metrics:
        return
    fig, axes = plt.subplots(
        1, len(metrics), figsize=(max(5, 1.3 * len(points) + 3) * len(metrics), 4), squeeze=False
    )
    conditions = summary["controllers"]
    x = np.arange(len(points))
    for ax, metric in zip(axes[0], metrics, strict=True):
        for i, cond in enumerate(conditions):
            est, lo, hi = [], [], []
            for pt in points:
                v = headline(summary["kind"], pt["conditions"].get(cond, {})).get(metric)
                est.append(v[0] if v else np.nan)
                lo.append(v[0] - v[1] if v else np.nan)
                hi.append(v[2] - v[0] if v else np.nan)
            offset = (i - (len(conditions) - 1) / 2) * 0.06
            ax.errorbar(x + offset, est, yerr=[lo, hi], marker="o", capsize=4, label=cond)
        ax.set_xticks(x, [p["label"] for p in points], rotation=20, ha="right", fontsize=8)
        ax.set_xlim(-0.5, len(points) - 0.5)
        ax.set_title(metric)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(
        f"{summary['scene']}: {len(summary['seeds'])} seeds x {summary['steps']} steps; "
        f"95% intervals: {ONE_STAGE}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
