"""`rwm-lab experiment <dm_control scene>`: the step protocol, run and reported.

Writes `<out>/<scene>-protocol.json` (per-cycle rows, medians with 95% intervals),
`<out>/<scene>-protocol.png` (per-cycle normalised ON reward / control error per condition
and one seed's reward trace) and the raw traces as `.npz`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rwm_lab.config.scene import Scene
from rwm_lab.core.metrics import BOOTSTRAP_STAGES
from rwm_lab.sim.conditions import condition_session
from rwm_lab.sinks.progress import ProgressBar
from rwm_lab.studies.experiment import half_recovery_steps, normalised_table
from rwm_lab.studies.partial import (
    atomic_write_text,
    disk_full,
    partial_path,
    report_partial,
    resuming,
    write_partial,
)
from rwm_lab.studies.traces import Trace, as_trace, fingerprint, load_trace, save_trace


def unperturbed_check(
    scene: Scene, conditions: list[str], seed: int, steps: int, out_dir: Path
) -> dict[str, float]:
    """Mean reward per agent step with the perturbation off, per condition, and its ratio to
    No Adaptation's: does adapting cost anything when nothing is perturbed?"""
    off = scene.replace("perturbation", mode="off")
    means = {}
    for cond in conditions:
        if cond == "online":
            continue  # would keep training: not a fixed policy to compare
        trace = Trace.collect(condition_session(off, cond, seed), steps)
        means[cond] = float(trace.reward.mean())
    result = {
        c: {"reward_per_step": m, "ratio_to_none": m / means["none"]} for c, m in means.items()
    }
    (out_dir / f"{scene.name}-unperturbed.json").write_text(
        json.dumps({"seed": seed, "steps": steps, "conditions": result}, indent=2)
    )
    print(f"\nperturbation off, seed {seed}, {steps} agent steps: reward per step (ratio to none)")
    for c, r in result.items():
        print(f"  {c:14s} {r['reward_per_step']:.4f} ({r['ratio_to_none']:.4f})")
    return result


PROTOCOL_LEGEND = """\
columns: (n) complete cycles pooled; reward: ON reward per cycle, 0 = No Adaptation's ON mean,
  1 = its OFF mean (higher is better); control error: ON latent prediction error, 1 = No
  Adaptation's ON, 0 = its OFF (lower is better); both medians [95% interval]; OFF/none: mean
  reward in the OFF halves relative to No Adaptation's (1: what was adapted costs nothing there);
  half-rec.: median agent steps after ON until half of No Adaptation's drop is recovered
  (-: never); s/1k steps: wall-clock seconds per 1,000 agent steps"""
"""What the step protocol's printed columns are."""

MIN_DROP = 0.2
"""A cycle counts only if No Adaptation's mean reward per agent step drops by at least this
much from OFF to ON (about 10% of the walker's OFF reward, ~1.9): below it the normalisation
divides by noise. Fixed before the evaluation runs; excluded cycles are reported."""


def pooled_table(per_seed: dict[int, dict[str, Trace]], min_drop: float = MIN_DROP) -> dict:
    """Normalise per cycle within each seed; leave out (and list) the cycles whose No
    Adaptation drop is below `min_drop`; then, seeds as the unit: per-seed medians and a
    two-stage bootstrap (seeds, then cycles within them) of the pooled median. The cycle-level
    interval (cycles treated as independent) is kept as `reward_cycles_ci` for comparison."""
    from rwm_lab.core.metrics import median_ci, seed_bootstrap

    pooled: dict[str, dict] = {}
    excluded: list[dict] = []
    for seed, traces in per_seed.items():
        if "none" not in traces:
            continue
        table = normalised_table(traces)
        drops = {r["cycle"]: r["reward_off"] - r["reward_on"] for r in table["none"]["cycles"]}
        low = {k for k, d in drops.items() if d < min_drop}
        excluded += [{"seed": seed, "cycle": k, "none_drop": drops[k]} for k in sorted(low)]
        for name, res in table.items():
            p = pooled.setdefault(name, {"cycles": [], "off_ratio": [], "recovery": []})
            rows = [r for r in res["cycles"] if r["cycle"] not in low]
            p["cycles"] += [{"seed": seed, "none_drop": drops[r["cycle"]], **r} for r in rows]
            p["off_ratio"].append(res["off_reward_vs_none"])
            if name != "none":
                p["recovery"] += half_recovery_steps(
                    traces[name], traces["none"], [r["cycle"] for r in rows]
                )
    for name, p in pooled.items():
        rew = np.array([r["norm_reward_on"] for r in p["cycles"]])
        err = np.array([r["norm_error_on"] for r in p["cycles"]])
        seeds = sorted({r["seed"] for r in p["cycles"]})
        by_seed = {
            key: {s: np.array([r[key] for r in p["cycles"] if r["seed"] == s]) for s in seeds}
            for key in ("norm_reward_on", "norm_error_on")
        }
        p["per_seed_reward_median"] = {
            s: float(np.median(v)) for s, v in by_seed["norm_reward_on"].items()
        }
        p["per_seed_error_median"] = {
            s: float(np.median(v)) for s, v in by_seed["norm_error_on"].items()
        }
        p["reward"] = seed_bootstrap(by_seed["norm_reward_on"], stages=2)
        p["control_error"] = seed_bootstrap(by_seed["norm_error_on"], stages=2)
        p["reward_cycles_ci"] = median_ci(rew)
        p["control_error_cycles_ci"] = median_ci(err)
        p["min_drop"] = min_drop
        p["excluded_cycles"] = excluded
        p["off_reward_vs_none"] = float(np.mean(p.pop("off_ratio")))
        rec = np.array(p.pop("recovery"), dtype=float)
        p["half_recovery_steps_median"] = (
            float(np.nanmedian(rec)) if np.isfinite(rec).any() else None
        )
        p["half_recovery_never"] = int(np.isnan(rec).sum())
        p["ac_off_end"] = [r["ac_off_end"] for r in p["cycles"]]
    return pooled


def _traces(
    scene: Scene,
    conditions: list[str],
    seed: int,
    steps: int,
    out_dir: Path,
    reuse: str,
    out: dict[str, Trace],
) -> dict[str, Trace]:
    """One seed's trace of each condition into `out` (filled as each finishes, so a stopped
    run knows what it finished): stored ones reused (`reuse` "yes" or "only") under the same
    fingerprint (`rwm_lab.studies.traces`), the others run and stored at once."""
    for cond in conditions:
        saved = trace_path(out_dir, scene, seed, cond)
        key = fingerprint(scene, cond, seed, steps)
        if reuse != "no" and saved.exists():
            stored = load_trace(saved, key)
            if stored is not None:
                out[cond] = as_trace(stored)
                print(f"seed {seed} {cond}: reused {saved}")
                continue
        if reuse == "only":
            continue
        session = condition_session(scene, cond, seed)
        with ProgressBar(steps, f"seed {seed} {cond}", mininterval=2) as bar:
            trace = Trace.collect(session, steps, [bar])
        settings = {"scene": scene.name, "condition": cond, "seed": seed, "steps": steps}
        try:
            save_trace(saved, trace.arrays(), key, settings)
        except OSError as exc:
            kept = len(list(out_dir.glob(f"{scene.name}-seed*.npz")))
            raise disk_full(exc, saved, f"the {kept} finished trace(s) in {out_dir}") from None
        out[cond] = trace
    return out


def trace_path(out_dir: Path, scene: Scene, seed: int, cond: str) -> Path:
    """Where the trace of one (seed, condition) is kept."""
    return out_dir / f"{scene.name}-seed{seed}-{cond}.npz"


def _all_traces(
    scene: Scene, conditions: list[str], seeds: list[int], steps: int, out_dir: Path, reuse: str
) -> dict[int, dict[str, Trace]]:
    """Every (seed, condition)'s trace; when stopped, the partial summary (what is done, what
    is missing) is written before the KeyboardInterrupt goes on up."""
    partial = partial_path(out_dir, f"{scene.name}-protocol")
    if reuse == "no" and resuming(partial, f"experiment on {scene.name}"):
        reuse = "yes"
    per_seed: dict[int, dict[str, Trace]] = {}
    units = [{"seed": s, "condition": c} for s in seeds for c in conditions]

    def mark() -> int:  # written first too: a run killed outright is also gone on from
        done = [
            {**u, "trace": str(trace_path(out_dir, scene, u["seed"], u["condition"]))}
            for u in units
            if u["condition"] in per_seed.get(u["seed"], {})
        ]
        missing = [u for u in units if u["condition"] not in per_seed.get(u["seed"], {})]
        write_partial(partial, "experiment", done, missing, scene=scene.name, seeds=seeds,
                      steps=steps, conditions=conditions)  # fmt: skip
        return len(done)

    try:
        mark()
        for s in seeds:
            _traces(scene, conditions, s, steps, out_dir, reuse, per_seed.setdefault(s, {}))
    except KeyboardInterrupt:
        report_partial(partial, mark(), len(units), "runs (seed x condition)")
        raise
    return per_seed


def run_step_protocol(
    scene: Scene,
    conditions: list[str],
    seeds: list[int],
    steps: int,
    out_dir: Path,
    reuse: str = "no",
    unperturbed_steps: int = 0,
) -> int:
    """Run every (seed, condition) and report; `reuse`: "no" (run all, unless an earlier run
    of the same study stopped in out_dir: then go on from it), "yes" (load traces already in
    out_dir, run the rest) or "only" (load what exists, skip what is missing: pools runs made
    by several processes)."""
    if "none" not in conditions:
        conditions = ["none", *conditions]  # the normalisation needs it
    out_dir.mkdir(parents=True, exist_ok=True)
    per_seed = _all_traces(scene, conditions, seeds, steps, out_dir, reuse)
    if unperturbed_steps:
        unperturbed_check(scene, conditions, seeds[0], unperturbed_steps, out_dir)
    if scene.perturbation.mode == "drift":
        return _report_drift(scene, per_seed, seeds, steps, out_dir)
    table = pooled_table(per_seed)
    path = out_dir / f"{scene.name}-protocol.json"
    _write_summary(path, scene, seeds, steps, table)
    print(
        f"\n{scene.name}: {len(table['none']['cycles'])} cycles over seeds {seeds}; "
        "normalised ON medians [95% CI: seeds resampled, then cycles] (n = cycles)"
    )
    for x in table["none"]["excluded_cycles"]:
        print(
            f"excluded: seed {x['seed']} cycle {x['cycle']}: No Adaptation drop "
            f"{x['none_drop']:.3f} < {table['none']['min_drop']} reward per step"
        )
    print(
        f"{'condition (n)':14s} {'reward':>24s} {'control error':>24s} {'OFF/none':>9s} "
        f"{'half-rec.':>9s} {'s/1k steps':>10s}"
    )
    for name, p in table.items():
        r, e = p["reward"], p["control_error"]
        rec = p["half_recovery_steps_median"]
        wall = (
            np.mean([float(per_seed[s][name].wall_s) for s in seeds if name in per_seed[s]])
            / steps
            * 1000
        )
        label = f"{name} ({len(p['cycles'])})"
        print(
            f"{label:14s} {r[0]:8.3f} [{r[1]:6.3f},{r[2]:6.3f}] {e[0]:8.3f} [{e[1]:6.3f},"
            f"{e[2]:6.3f}] {p['off_reward_vs_none']:9.3f} "
            f"{'-' if rec is None else f'{rec:.0f}':>9s} {wall:10.1f}"
        )
    print(PROTOCOL_LEGEND)
    for name, p in table.items():
        if name == "none":
            continue
        meds = " ".join(f"{s}:{v:.2f}" for s, v in p["per_seed_reward_median"].items())
        errs = " ".join(f"{s}:{v:.2f}" for s, v in p["per_seed_error_median"].items())
        print(f"{name} per-seed medians: reward {meds}\n{'':{len(name)}s}   control error {errs}")
    plot_protocol(table, per_seed[seeds[0]], out_dir / f"{scene.name}-protocol.png", scene.name)
    print(f"summary: {path}")
    return 0


def _write_summary(path: Path, scene: Scene, seeds: list[int], steps: int, table: dict) -> None:
    """The summary JSON (atomically); the partial summary of an earlier stop is then void."""
    summary = {"scene": scene.name, "seeds": seeds, "steps": steps,
               "interval": BOOTSTRAP_STAGES[2], "conditions": table}  # fmt: skip
    try:
        atomic_write_text(path, json.dumps(summary, indent=2))
    except OSError as exc:
        raise disk_full(exc, path, f"every trace in {path.parent}; the table is printed") from None
    partial_path(path.parent, f"{scene.name}-protocol").unlink(missing_ok=True)


def plot_protocol(table: dict, traces: dict[str, Trace], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4), gridspec_kw={"width_ratios": [1, 1, 2.2]})
    names = list(table)
    for ax, key, label in (
        (axes[0], "norm_reward_on", "normalised ON reward"),
        (axes[1], "norm_error_on", "normalised ON control error"),
    ):
        for i, name in enumerate(names):
            vals = [r[key] for r in table[name]["cycles"]]
            ax.scatter(np.full(len(vals), i) + np.linspace(-0.15, 0.15, len(vals)), vals, s=12)
            med = table[name]["reward" if key == "norm_reward_on" else "control_error"]
            ax.errorbar(
                i, med[0], yerr=[[med[0] - med[1]], [med[2] - med[0]]], fmt="k_", capsize=6, ms=20
            )
        ax.set_xticks(range(len(names)), names, rotation=30)
        ax.axhline(0, color="grey", lw=0.5)
        ax.axhline(1, color="grey", lw=0.5, ls="--")
        ax.set_title(label)
    ax = axes[2]
    for name, t in traces.items():
        k = 100
        smooth = np.convolve(t.reward, np.ones(k) / k, mode="valid")
        ax.plot(np.arange(len(smooth)) + k, smooth, lw=1, label=name)
    on = traces["none"].on
    edges = np.flatnonzero(np.diff(on.astype(int)))
    starts = ([0] if on[0] else []) + [e + 1 for e in edges if not on[e]]
    ends = [e + 1 for e in edges if on[e]] + ([len(on)] if on[-1] else [])
    for s, e in zip(starts, ends):
        ax.axvspan(s, e, color="#f3d9c4", zorder=0)
    ax.set_xlabel("agent step")
    ax.set_ylabel("reward per agent step (100-step mean)")
    ax.legend(fontsize=8)
    ax.set_title(f"{title}: perturbation ON shaded")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _report_drift(
    scene: Scene, per_seed: dict[int, dict[str, Trace]], seeds: list[int], steps: int, out_dir: Path
) -> int:
    """Slow (drifting) perturbations have no OFF periods: report per-episode returns (500
    agent steps) and control error, medians over episodes of all seeds with 95% intervals."""
    from rwm_lab.core.metrics import seed_bootstrap

    block = 500
    table: dict[str, dict] = {}
    all_rets: dict[str, dict] = {}
    for name in per_seed[seeds[0]]:
        rets, errs = {}, {}
        for seed in seeds:
            t = per_seed[seed][name]
            n = len(t.reward) // block
            rets[seed] = t.reward[: n * block].reshape(n, block).sum(1)
            errs[seed] = np.nanmean(t.latent_error[: n * block].reshape(n, block), axis=1)
        table[name] = {
            "episode_return": seed_bootstrap(rets, stages=2),
            "control_error": seed_bootstrap(errs, stages=2),
            "per_seed_return_median": {s: float(np.median(v)) for s, v in rets.items()},
            "episodes": int(sum(len(v) for v in rets.values())),
            "returns": [float(x) for v in rets.values() for x in v],
        }
        all_rets[name] = rets
    for name, row in table.items():  # paired by seed: the median return gain over none
        if name != "none" and "none" in all_rets:
            row["per_seed_return_gain_vs_none"] = {
                s: float(np.median(all_rets[name][s]) - np.median(all_rets["none"][s]))
                for s in seeds
            }
    path = out_dir / f"{scene.name}-protocol.json"
    _write_summary(path, scene, seeds, steps, table)
    print(
        f"\n{scene.name}: drifting gains; medians over {table['none']['episodes']} episodes "
        "[95% CI: seeds resampled, then episodes]"
    )
    print(f"{'condition':14s} {'episode return':>28s} {'control error':>28s}")
    for name, p in table.items():
        r, e = p["episode_return"], p["control_error"]
        print(
            f"{name:14s} {r[0]:10.1f} [{r[1]:7.1f},{r[2]:7.1f}] {e[0]:10.4f} [{e[1]:7.4f},"
            f"{e[2]:7.4f}]"
        )
        if "per_seed_return_gain_vs_none" in p:
            gains = " ".join(f"{s}:{v:+.1f}" for s, v in p["per_seed_return_gain_vs_none"].items())
            print(f"  per-seed median return gain vs none: {gains}")
    print(f"summary: {path}")
    return 0
