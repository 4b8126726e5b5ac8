"""The walker's strength curve: adaptation against how strongly the actuators are weakened.

`python -m rwm_lab.studies.strength --out-dir DIR` runs (or reuses) one `rwm-lab sweep
walker-step` over `STRENGTHS`, a line from the paper's harmless 1 + U[-0.5, 0.5] to a damaging
1 + U[-0.9, -0.6] (each actuator's gain redrawn per ON period), for No Adaptation, RWM (the
scene's controller), Theorem 1's law (`jacobian`), the same law kept as per-actuator gains
(`jacobian-gain`) and the paper's setting (`rwm-paper`), and
draws per strength, with seeds as the unit of every 95% interval:

- the mean reward per agent step while the perturbation is ON (and No Adaptation's OFF reward,
  the unperturbed level);
- the normalised ON reward (0 = No Adaptation, 1 = unperturbed), only from cycles in which No
  Adaptation's reward drops by at least `protocol.MIN_DROP` (else the ratio divides by noise);
- the normalised control error (1 = No Adaptation's ON error, 0 = its OFF error).

A dashed line marks a mean gain of 0.5: below it the executed action's bound (|a| <= 2) cannot
restore a full-scale base action (|a0| = 1), whatever the controller learns.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rwm_lab.core.metrics import BOOTSTRAP_STAGES, seed_bootstrap
from rwm_lab.studies.experiment import complete_cycles, cycle_means
from rwm_lab.studies.options import STRENGTH_CONTROLLERS as CONTROLLERS  # noqa: F401
from rwm_lab.studies.options import STRENGTH_SEEDS as EVALUATION_SEEDS  # noqa: F401
from rwm_lab.studies.sweep import run_sweep
from rwm_lab.studies.traces import as_trace, load_trace

STRENGTHS = ("-0.5:0.5", "-0.6:-0.2", "-0.75:-0.35", "-0.9:-0.6")
"""(gain_low:gain_high) of p in 1 + p, harmless to damaging."""
GRID = "perturbation.gain_low+perturbation.gain_high=" + ",".join(STRENGTHS)


def mean_gain(point: dict[str, str]) -> float:
    return (
        1.0 + (float(point["perturbation.gain_low"]) + float(point["perturbation.gain_high"])) / 2
    )


def merge(summaries: list[tuple[dict, Path]]) -> dict:
    """One summary from sweeps over the same grid (e.g. a condition added later): each point's
    conditions from every sweep, the first sweep's where two have the same one, each trace
    key with the folder it lies in."""
    first = summaries[0][0]
    merged = {**first, "points": [], "controllers": list(first["controllers"])}
    for pt in first["points"]:
        point = {**pt, "traces": {}, "conditions": {}, "folders": {}}
        for summary, traces_dir in summaries:
            other = next((q for q in summary["points"] if q["grid"] == pt["grid"]), None)
            if other is None:
                continue
            for cond, by_seed in other["traces"].items():
                if cond not in point["traces"]:
                    point["traces"][cond] = by_seed
                    point["conditions"][cond] = other["conditions"].get(cond, {})
                    point["folders"][cond] = str(traces_dir)
                    if cond not in merged["controllers"]:
                        merged["controllers"].append(cond)
        merged["points"].append(point)
    return merged


def curve(summary: dict, traces_dir: Path) -> list[dict]:
    """Per grid point: the mean gain and, per condition, the ON reward per step (seed means
    and their interval), No Adaptation's OFF reward, and the normalised numbers."""
    rows = []
    for pt in summary["points"]:
        row = {"grid": pt["grid"], "mean_gain": mean_gain(pt["grid"]), "conditions": {}}
        for cond, by_seed in pt["traces"].items():
            folder = Path(pt.get("folders", {}).get(cond, traces_dir))
            on_means, off_means = [], []
            for key in by_seed.values():
                result = load_trace(folder / f"{key}.npz", key)
                if result is None:
                    continue
                t = as_trace(result)
                cycles = [cycle_means(t, k) for k in complete_cycles(t)]
                on_means.append([np.mean([c["reward_on"] for c in cycles])])
                off_means.append([np.mean([c["reward_off"] for c in cycles])])
            entry = pt["conditions"].get(cond, {})
            boot = entry.get("seed_bootstrap", {})
            row["conditions"][cond] = {
                "seeds": len(on_means),
                "reward_on": seed_bootstrap(on_means, np.mean, stages=1),
                "reward_off": seed_bootstrap(off_means, np.mean, stages=1),
                "norm_reward_on": boot.get("reward"),
                "norm_control_error": boot.get("control_error"),
                "cycles_counted": len(entry.get("cycles", [])),
                "cycles_excluded": len(entry.get("excluded_cycles", [])),
            }
        rows.append(row)
    return rows


def plot(rows: list[dict], controllers: list[str], seeds: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.array([r["mean_gain"] for r in rows])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    colors = {
        "none": "#555555",
        "rwm": "#1f77b4",
        "jacobian": "#2ca02c",
        "jacobian-gain": "#9467bd",
        "rwm-paper": "#d62728",
    }
    labels = {
        "none": "No Adaptation",
        "rwm": "RWM (the scene's controller)",
        "jacobian": "Theorem 1's law (jacobian)",
        "jacobian-gain": "Theorem 1's law as per-actuator gains",
        "rwm-paper": "RWM, the paper's setting",
    }
    panels = (
        ("reward_on", "reward per agent step, perturbation ON"),
        ("norm_reward_on", "normalised ON reward (0 = none, 1 = unperturbed)"),
        ("norm_control_error", "normalised control error (1 = none)"),
    )
    for ax, (key, title) in zip(axes, panels, strict=True):
        for i, cond in enumerate(controllers):
            if key != "reward_on" and cond == "none":
                continue
            vals = [r["conditions"].get(cond, {}).get(key) for r in rows]
            est = np.array([v[0] if v else np.nan for v in vals])
            lo = np.array([v[0] - v[1] if v else np.nan for v in vals])
            hi = np.array([v[2] - v[0] if v else np.nan for v in vals])
            dx = (i - (len(controllers) - 1) / 2) * 0.008
            ax.errorbar(
                x + dx,
                est,
                yerr=[lo, hi],
                marker="o",
                capsize=3,
                color=colors.get(cond),
                label=labels.get(cond, cond),
            )
        if key == "reward_on":
            off = [r["conditions"]["none"]["reward_off"][0] for r in rows]
            ax.plot(x, off, ":", color="#555555", label="unperturbed (No Adaptation, OFF)")
        if key == "norm_reward_on":
            ax.axhline(1.0, color="#999999", lw=0.8)
            ax.axhline(0.0, color="#999999", lw=0.8)
        ax.axvline(0.5, color="#aa5500", ls="--", lw=1)
        ax.set_xlim(x.max() + 0.05, x.min() - 0.05)  # harmless (gain ~1) left, damaging right
        ax.set_xlabel("mean actuator gain while ON (1 + mean p)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].text(
        0.49,
        axes[0].get_ylim()[0],
        " action bound:\n cannot restore\n |a0| = 1 below",
        color="#aa5500",
        fontsize=8,
        va="bottom",
    )
    axes[0].legend(fontsize=8, loc="lower left")
    fig.suptitle(
        f"walker-step: strength curve, evaluation seeds {seeds[0]}-{seeds[-1]} "
        f"({len(seeds)} seeds); 95% intervals, seeds as the unit",
        fontsize=11,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(opts, seeds: list[int], controllers: list[str]) -> int:
    """`rwm-lab strength`: the sweep over the mean gain (unless `opts.from_sweep`), then the
    figure and table of reward against strength."""
    code = 0
    if not opts.from_sweep:
        code = run_sweep(
            "walker-step",
            [],
            controllers,
            seeds,
            [GRID],
            opts.steps,
            opts.out_dir,
            workers=opts.workers,
        )
    dirs = [opts.out_dir, *opts.also]
    summary = merge(
        [(json.loads((d / "walker-step-sweep.json").read_text()), d / "traces") for d in dirs]
    )
    seeds = summary["seeds"]
    rows = curve(summary, opts.out_dir / "traces")
    figure = opts.figure or opts.out_dir / "walker-strength.png"
    plot(rows, summary["controllers"], seeds, figure)
    out = figure.with_suffix(".json")
    table = {"seeds": seeds, "grid": GRID, "interval": BOOTSTRAP_STAGES[1], "rows": rows}
    out.write_text(json.dumps(table, indent=2))
    for r in rows:
        cells = []
        for cond, c in r["conditions"].items():
            n = c["norm_reward_on"]
            cells.append(
                f"{cond} {c['reward_on'][0]:.3f}"
                + (f" (norm {n[0]:.2f} [{n[1]:.2f}, {n[2]:.2f}])" if n else "")
            )
        print(f"gain {r['mean_gain']:.3f}: " + "; ".join(cells))
    print(f"figure: {figure}\ntable: {out}")
    return code


def main(argv: list[str] | None = None) -> int:
    """`python -m rwm_lab.studies.strength` = `rwm-lab strength`."""
    from rwm_lab.studies.options import alias

    return alias("strength", argv)


if __name__ == "__main__":
    raise SystemExit(main())
