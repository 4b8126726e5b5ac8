"""The classroom after-effect: baseline -> perturbation -> washout, per-reach directional error.

`run_aftereffect` runs the scene's schedule with a controller and returns each reach's signed
initial directional error and phase; `summarise` turns that into the numbers the README
states and `motor_summary` adds the motor-learning measures (two-state fit, savings,
retention); `plot_learning_curves` draws the classic learning-curve figure;
`run_experiment` is `rwm-lab experiment` on a point-mass scene.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np

from rwm_lab.config.scene import PerturbationConfig, Scene
from rwm_lab.sim.conditions import condition_session
from rwm_lab.sim.run import run
from rwm_lab.sinks.reaches import (
    ReachCollector,
    ReachSeries,
    motor_summary,
    reach_phase,
    summarise,
)
from rwm_lab.studies.partial import (
    atomic_write_bytes,
    atomic_write_text,
    disk_full,
    partial_path,
    report_partial,
    resuming,
    write_partial,
)

__all__ = [
    "ReachCollector",
    "ReachSeries",
    "motor_summary",
    "perturbation_label",
    "plot_learning_curves",
    "reach_phase",
    "run_aftereffect",
    "run_experiment",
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


def perturbation_label(p: PerturbationConfig | None) -> str:
    """What the shaded reaches of a learning curve had: '45-degree rotation ON', ..."""
    if p is None:
        return "perturbation ON"
    if p.mode == "rotation":
        return f"{p.rotation_deg:g}-degree rotation ON"
    if p.mode == "curl":
        return f"curl force field ON ({p.curl:g} N s/m)"
    if p.mode == "step" and p.gains:
        return "actuator gains ON (" + ", ".join(f"x{g:g}" for g in p.gains) + ")"
    if p.mode == "step":
        return f"random actuator gains ON (p in [{p.gain_low:g}, {p.gain_high:g}])"
    return f"{p.mode} perturbation ON"


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True in `mask` as (first, last) indices."""
    out, start = [], None
    for i, m in enumerate(list(mask) + [False]):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append((start, i - 1))
            start = None
    return out


def plot_learning_curves(
    series: list[ReachSeries],
    path: Path,
    title: str,
    perturbation: PerturbationConfig | None = None,
    fits: dict[str, dict] | None = None,
) -> None:
    """Directional error per reach, one line per controller; the perturbed reaches shaded (the
    legend says with what), error-clamp reaches hatched, each controller's two-state fit
    (`fits[controller]`, from `fit_two_state`) dashed over its points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5.6))
    first = series[0]
    idx = np.arange(len(first.errors))
    label = perturbation_label(perturbation)
    for a, b in _spans(first.phases == "perturbed"):
        ax.axvspan(a - 0.5, b + 0.5, color="#f3d9c4", label=label)
        label = None
    label = "error clamp (update sees zero error)"
    for a, b in _spans(first.phases == "clamp"):
        ax.axvspan(a - 0.5, b + 0.5, facecolor="none", edgecolor="#888888", hatch="//", lw=0)
        ax.axvspan(a - 0.5, b + 0.5, color="#dddddd", alpha=0.4, label=label)
        label = None
    ax.axhline(0, color="k", lw=0.6, zorder=1)
    colours = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd")
    for i, s in enumerate(series):
        c = colours[i % len(colours)]
        ax.plot(
            idx[: len(s.errors)],
            s.errors,
            marker="o",
            ms=3,
            lw=1,
            color=c,
            label=f"controller: {s.controller}",
            zorder=3,
        )
        fit = (fits or {}).get(s.controller)
        if fit and "curve_deg" in fit:
            ax.plot(
                idx[: len(fit["curve_deg"])],
                fit["curve_deg"],
                ls="--",
                lw=1.6,
                color=c,
                alpha=0.9,
                zorder=4,
                label=(
                    f"two-state fit ({s.controller}): A_f {fit['Af']:.2f}, B_f {fit['Bf']:.3f}, "
                    f"A_s {fit['As']:.3f}, B_s {fit['Bs']:.4f}, RMSE {fit['rmse_deg']:.1f} deg"
                ),
            )
    ax.set_xlabel("reach")
    ax.set_ylabel("initial directional error (deg)")
    ax.set_title(title)
    ax.grid(alpha=0.25)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, fontsize=8, frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fmt(v, w: int = 12) -> str:
    if v is None:
        return f"{'never':>{w}s}"
    if isinstance(v, bool):
        return f"{v!s:>{w}s}"
    return f"{v:{w}.3f}" if abs(v) < 0.1 and v != 0 else f"{v:{w}.2f}"


def format_table(summary: dict[str, dict]) -> str:
    """The experiment's printed table: the after-effect numbers, the two-state fit beside the
    human values, savings and retention where the schedule has them. Columns are 12 wide, or
    wider for a longer condition label (`rwm[hidden=[64,64]]`)."""
    conds = list(summary)
    w = max(12, *(len(c) + 2 for c in conds))
    lines = [f"{'metric':22s}" + "".join(f"{c:>{w}s}" for c in conds)]
    flat = [k for k, v in summary[conds[0]].items() if not isinstance(v, dict | type(None))]
    flat += [k for k in ("reaches_to_half",) if k not in flat]
    for k in flat:
        lines.append(f"{k:22s}" + "".join(_fmt(summary[c].get(k), w) for c in conds))
    lines.append(f"{'two-state fit':22s}" + "".join(f"{c:>{w}s}" for c in conds) + "       human")
    for k in ("Af", "Bf", "As", "Bs", "F", "rmse_deg"):
        row = [summary[c]["two_state"].get(k) for c in conds]
        human = summary[conds[0]]["two_state"]["human"].get(k)
        cells = "".join(f"{v:{w}.4f}" if v is not None else f"{'-':>{w}s}" for v in row)
        lines.append(f"  {k:20s}" + cells + (f"{human:12.4f}" if human else ""))
    for section in ("savings", "retention"):
        if summary[conds[0]].get(section) is None:
            continue
        lines.append(section)
        keys = [
            k
            for k, v in summary[conds[0]][section].items()
            if isinstance(v, int | float | bool | type(None))
        ]
        for k in keys:
            cells = "".join(_fmt(summary[c][section].get(k), w) for c in conds)
            lines.append(f"  {k:20s}" + cells)
        if section == "savings":
            for i in range(len(summary[conds[0]]["savings"]["exposures"])):
                row = [summary[c]["savings"]["exposures"][i]["reaches_to_half"] for c in conds]
                label = f"to_half exposure {i + 1}"
                lines.append(f"  {label:20s}" + "".join(_fmt(v, w) for v in row))
    return "\n".join(lines)


ROWS = {
    "baseline_mean": "mean error of the baseline reaches (before any perturbation)",
    "first_perturbed": "error of the first perturbed reach (signed)",
    "first8_perturbed": "mean |error| of the first 8 perturbed reaches",
    "last8_perturbed": "mean |error| of the last 8 perturbed reaches: what adaptation left",
    "adapted_ratio": "last8_perturbed / first8_perturbed (0: fully adapted, 1: not at all)",
    "first_washout": "first reach after the perturbation ends: the after-effect (signed)",
    "last8_washout": "mean error of the last 8 washout reaches (signed; near 0: washed out)",
    "first8_washout": "mean |error| of the first 8 washout reaches (the after-effect's size)",
    "reaches_to_half": "perturbed reaches before the first with |error| < first8_perturbed / 2",
    "Af": "two-state fit: share of the fast process kept from one reach to the next",
    "Bf": "two-state fit: share of each reach's error the fast process learns",
    "As": "two-state fit: share of the slow process kept from one reach to the next",
    "Bs": "two-state fit: share of each reach's error the slow process learns",
    "F": "two-state fit: the perturbation's size, a reach's error before any adaptation "
    "(not the world model)",
    "rmse_deg": "two-state fit: how far its curve misses the reaches (root mean square)",
    "threshold_deg": "savings: half of the first exposure's first-8 mean |error|",
    "ratio": "(reaches to half, 1st exposure + 1) / (2nd + 1): > 1 is faster the second time",
    "shows_savings": "ratio > 1",
    "first16_ratio": "mean |error| of the first 16 reaches, 1st exposure / 2nd",
    "to_half exposure N": "reaches to the savings threshold in exposure N",
    "clamp_reaches": "error-clamp reaches (the update sees zero error)",
    "first_clamp_deg": "adaptation the first clamp reach shows (its error, sign flipped)",
    "first8_clamp_deg": "mean adaptation over the first 8 clamp reaches",
    "last8_clamp_deg": "mean adaptation over the last 8 clamp reaches",
    "retained_fraction": "last8_clamp_deg / first8_clamp_deg: the share retained",
    "last8_perturbed_abs_deg": "last8_perturbed again, beside the clamp numbers",
    "decay_per_reach": "fitted factor the adaptation keeps per clamp reach",
    "half_life_reaches": "clamp reaches until half the adaptation is gone",
}
"""Plain-language name of each row of `format_table` (errors in degrees)."""


def _row_label(line: str) -> str:
    """A table row's name: its words before the first value ('to_half exposure 2' -> '... N')."""
    words = []
    for word in line.split():
        if re.fullmatch(r"-?[\d.]+|never|True|False|-", word):
            return " ".join(words) + (" N" if word.isdigit() and words else "")
        words.append(word)
    return " ".join(words)


def format_legend(summary: dict[str, dict]) -> str:
    """What each row of `format_table(summary)` is, one line each (read from the table)."""
    labels = [_row_label(line) for line in format_table(summary).splitlines()]
    lines = ["rows (error: a reach's initial direction against the target's, in degrees):"]
    lines += [f"  {k:23s} {ROWS[k]}" for k in dict.fromkeys(labels) if k in ROWS]
    lines.append(f"  {'never':23s} no value: the error never halved, or nothing was left to retain")
    lines.append(f"  {'human':23s} Smith et al. 2006's two-state fit to people reaching")
    return "\n".join(lines)


def run_experiment(
    scene: Scene, controllers: list[str], seed: int | None, out_dir: Path, n_boot: int = 100
) -> dict[str, dict]:
    """`rwm-lab experiment` on a point-mass scene: every condition's reaches, the summary JSON
    (`<scene>-summary.json`: the after-effect numbers, `two_state`, `savings`, `retention`),
    the learning-curve PNG with the fits, the table printed."""
    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    series = _all_series(scene, controllers, seed, out_dir)
    summary = {s.controller: motor_summary(s, n_boot=n_boot) for s in series}
    png = out_dir / f"{scene.name}-learning-curve.png"
    fits = {c: m["two_state"] for c, m in summary.items()}
    plot_learning_curves(
        series,
        png,
        f"{scene.name}: baseline -> perturbation -> washout",
        scene.perturbation,
        fits,
    )
    summary_path = out_dir / f"{scene.name}-summary.json"
    atomic_write_text(summary_path, json.dumps(summary, indent=2))
    partial_path(out_dir, f"{scene.name}-aftereffect").unlink(missing_ok=True)
    print(format_table(summary))
    print(format_legend(summary))
    print(f"figure: {png}\nsummary: {summary_path}\n({time.perf_counter() - t0:.1f} s)")
    return summary


def series_path(out_dir: Path, scene: Scene, seed: int, controller: str) -> Path:
    """Where one condition's reaches are kept as soon as its run finishes."""
    return out_dir / f"{scene.name}-seed{seed}-{controller}-reaches.npz"


def _save_series(path: Path, s: ReachSeries) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, errors=s.errors, phases=s.phases.astype(str), cycles=s.cycles)

    atomic_write_bytes(path, write)


def _load_series(path: Path, controller: str) -> ReachSeries:
    with np.load(path, allow_pickle=False) as f:
        return ReachSeries(controller, f["errors"], f["phases"], f["cycles"])


def _all_series(
    scene: Scene, controllers: list[str], seed: int | None, out_dir: Path
) -> list[ReachSeries]:
    """Every condition's reaches, each kept in `out_dir` as it finishes; when stopped, the
    partial summary says which are done and the same command goes on from them."""
    seed = scene.run.seed if seed is None else seed
    partial = partial_path(out_dir, f"{scene.name}-aftereffect")
    resume = resuming(partial, f"experiment on {scene.name}")
    done: dict[str, ReachSeries] = {}

    def mark() -> int:
        write_partial(
            partial,
            "experiment",
            [{"condition": c, "reaches": str(series_path(out_dir, scene, seed, c))} for c in done],
            [{"condition": c} for c in controllers if c not in done],
            scene=scene.name,
            seed=seed,
        )
        return len(done)

    try:
        mark()
        for c in controllers:
            path = series_path(out_dir, scene, seed, c)
            if resume and path.is_file():
                done[c] = _load_series(path, c)
                print(f"{c}: reused {path}", flush=True)
                continue
            done[c] = run_aftereffect(scene, c, seed=seed)
            try:
                _save_series(path, done[c])
            except OSError as exc:
                raise disk_full(exc, path, f"{len(done) - 1} finished conditions") from exc
            mark()
    except KeyboardInterrupt:
        report_partial(partial, mark(), len(controllers), "conditions")
        raise
    return [done[c] for c in controllers]
