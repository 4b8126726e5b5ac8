"""`rwm-lab density SCENE`: the paper's figure 4B, trajectory density in three conditions.

One run per controller on the scene's own perturbation schedule, the same seed: the steps with
the perturbation OFF of the No Adaptation run give the `unperturbed` density, the steps with it
ON of each run give `perturbed-<controller>`. The axes are the scene's (`run.density_pair` of the
observation over `run.density_extent`, or with `run.density_axes = "latent-pca"` the first two
principal components of the latent, fitted on the first steps of the first run). How well a
condition keeps the unperturbed movement pattern is measured by the Bhattacharyya coefficient of
the two occupancy histograms (1: the same distribution, 0: disjoint) and by the share of its steps
that fall in bins the unperturbed run never visited.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rwm_lab.config.scene import Scene
from rwm_lab.core.metrics import TrajectoryDensity
from rwm_lab.sim.conditions import check_condition, condition_session
from rwm_lab.sim.run import run
from rwm_lab.sinks.labels import density_axis_labels
from rwm_lab.sinks.progress import ProgressBar
from rwm_lab.studies.partial import (
    atomic_write_bytes,
    atomic_write_text,
    disk_full,
    partial_path,
    report_partial,
    write_partial,
)
from rwm_lab.studies.traces import fingerprint


def bhattacharyya(p: np.ndarray, q: np.ndarray) -> float:
    """sum sqrt(p q) of two normalised histograms: 1 for equal ones, 0 for disjoint ones."""
    return float(np.sqrt(p * q).sum())


def collect(
    scene: Scene,
    controllers: list[str],
    steps: int,
    seed: int,
    progress: bool = True,
    out_dir: Path | None = None,
) -> tuple[TrajectoryDensity, dict[str, dict]]:
    """Run each controller `steps` agent steps on the scene's schedule; bin every step. With
    `out_dir`, what is binned is kept there after each controller's run
    (`<scene>-density.partial.npz`): a stopped run leaves it with a partial summary, and the
    next run goes on from it."""
    for c in controllers:  # before any run: refused at once, not after No Adaptation's
        check_condition(c, scene)
    # No Adaptation first: its OFF steps are the unperturbed reference (and fit the PCA).
    controllers = ["none", *[c for c in controllers if c != "none"]]
    density = TrajectoryDensity.from_config(scene.run)
    keys = {c: fingerprint(scene, c, seed, steps) for c in controllers}
    state = out_dir / f"{scene.name}-density.partial.npz" if out_dir is not None else None
    runs = _resume(state, density, keys) if state is not None else {}
    try:
        for controller in controllers:
            if controller in runs:
                print(f"{scene.name} {controller}: reused from {state}")
                continue
            runs[controller] = _run_one(scene, controller, steps, seed, density, progress)
            if state is not None:
                _keep(state, density, runs, keys)
    except KeyboardInterrupt:
        if state is not None:
            partial = partial_path(state.parent, f"{scene.name}-density")
            done = [{"condition": c, "kept_in": str(state)} for c in runs]
            missing = [{"condition": c} for c in controllers if c not in runs]
            write_partial(partial, "density", done, missing, scene=scene.name, seed=seed,
                          steps=steps)  # fmt: skip
            report_partial(partial, len(runs), len(controllers), "condition runs")
        raise
    density.finish()  # fewer steps than the PCA needs: fit on what there is
    return density, runs


def _run_one(scene, controller, steps, seed, density, progress) -> dict:
    session = condition_session(scene, controller, seed)
    counts = {"on_steps": 0, "falls": 0}

    def bin_step(r) -> None:
        if r.perturbation_on:
            density.add(r.obs, TrajectoryDensity.condition(True, controller), r.z)
            counts["on_steps"] += 1
        elif controller == "none":
            density.add(r.obs, "unperturbed", r.z)
        counts["falls"] += "fell" in r.events

    with ProgressBar(steps, f"{scene.name} {controller}", not progress, 1.0) as bar:
        run(session, steps, [bin_step, bar])
    return {"steps": steps, **counts, "messages": list(session.messages)}


def _keep(state: Path, density: TrajectoryDensity, runs: dict, keys: dict) -> None:
    """What is binned after the runs in `runs`, atomically (a full disk: one line)."""
    done = {c: keys[c] for c in runs}
    arrays = {**density.arrays(), "runs": json.dumps(runs), "keys": json.dumps(done)}
    try:
        atomic_write_bytes(state, lambda tmp: _savez(tmp, arrays))
    except OSError as exc:
        before = list(runs)[:-1]
        kept = f"{state} with {', '.join(before)}" if before and state.is_file() else "nothing"
        raise disk_full(exc, state, kept) from None


def _savez(path: Path, arrays: dict) -> None:
    with path.open("wb") as f:  # a file object: given a name, np.savez would add `.npz`
        np.savez(f, **arrays)


def _resume(state: Path, density: TrajectoryDensity, keys: dict[str, str]) -> dict[str, dict]:
    """The runs kept at `state` by a stopped run of the same settings (binned into
    `density`), or {} (with a note) when there is none or it does not match."""
    if not state.is_file():
        return {}
    try:
        with np.load(state, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        done, runs = json.loads(str(arrays.pop("keys"))), json.loads(str(arrays.pop("runs")))
    except (OSError, ValueError, KeyError, EOFError) as exc:
        print(f"note: {state} unreadable ({exc}); every condition runs again")
        return {}
    order = list(keys)[: len(done)]
    if list(done) != order or any(done[c] != keys[c] for c in order):
        print(f"note: {state} was made with other settings, conditions or code: not reused")
        return {}
    density.restore(arrays)
    print(f"resuming the interrupted density run ({state}): {', '.join(done)} reused")
    return runs


def summarise(density: TrajectoryDensity, runs: dict[str, dict]) -> dict:
    ref = density.normalised("unperturbed")
    out = {"axes": density.axis_labels(), "extent": list(density.extent), "conditions": {}}
    for cond in sorted(density.counts, key=lambda c: c != "unperturbed"):
        p = density.normalised(cond)
        out["conditions"][cond] = {
            "steps": int(density.counts[cond].sum()),
            "bhattacharyya_vs_unperturbed": bhattacharyya(p, ref),
            "share_outside_unperturbed_support": float(p[ref == 0].sum()),
        }
    out["runs"] = runs
    return out


def plot(
    density: TrajectoryDensity,
    summary: dict,
    path: Path,
    title: str,
    labels: tuple[str, str] | None = None,
) -> None:
    """One heatmap per condition, the reference first: the share of the condition's steps in
    each bin on a log colour scale (one scale for all, with its colour bar); bins never
    visited are left light grey (image rows run top to bottom, as binned). `labels`: the axes' names (default: `summary["axes"]`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    conds = sorted(density.counts, key=lambda c: c != "unperturbed")  # the reference first
    fig, axes = plt.subplots(
        1, len(conds), figsize=(4.4 * len(conds) + 1.2, 4.6), squeeze=False, layout="constrained"
    )
    x0, x1, y0, y1 = density.extent
    xlabel, ylabel = labels or tuple(summary["axes"])
    maps = {c: density.normalised(c) for c in conds}
    vmax = max(float(m.max()) for m in maps.values())
    positive = [float(m[m > 0].min()) for m in maps.values() if (m > 0).any()]
    vmin = max(min(positive) if positive else 1e-6, vmax * 1e-4)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="#eeeeee")
    image = None
    for ax, cond in zip(axes[0], conds, strict=True):
        s = summary["conditions"][cond]
        grid = np.ma.masked_less_equal(maps[cond], 0.0)
        image = ax.imshow(
            grid,
            extent=(x0, x1, y0, y1),
            aspect="auto",
            cmap=cmap,
            norm=LogNorm(vmin=vmin, vmax=vmax),
            interpolation="nearest",
        )
        label = f"{cond}\n{s['steps']} steps"
        if cond != "unperturbed":
            label += f", overlap {s['bhattacharyya_vs_unperturbed']:.2f}"
        ax.set_title(label, fontsize=11)
        ax.set_xlabel(xlabel, fontsize=10)
        ax.set_ylabel(ylabel, fontsize=10)
    bar = fig.colorbar(image, ax=list(axes[0]), shrink=0.9)
    bar.set_label("share of steps per bin (log; grey: none)")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_density(scene: Scene, controllers: list[str], steps: int, seed: int, out_dir: Path) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    density, runs = collect(scene, controllers, steps, seed, out_dir=out_dir)
    if "unperturbed" not in density.counts or len(density.counts) < 2:
        raise ValueError(
            f"scene {scene.name!r}: {steps} steps held no OFF or no ON period of the "
            "perturbation; raise --steps or use a scene with a step schedule"
        )
    summary = {"scene": scene.name, "seed": seed, **summarise(density, runs)}
    png = out_dir / f"{scene.name}-density.png"
    labels = density_axis_labels(scene, density)
    summary["axis_labels"] = list(labels)  # what `axes` (the observation indices) are
    plot(density, summary, png, f"{scene.name}, seed {seed}: trajectory density", labels)
    path = out_dir / f"{scene.name}-density.json"
    try:
        atomic_write_text(path, json.dumps(summary, indent=2))
    except OSError as exc:
        raise disk_full(exc, path, f"the figure {png}; the table is printed below") from None
    (out_dir / f"{scene.name}-density.partial.npz").unlink(missing_ok=True)
    partial_path(out_dir, f"{scene.name}-density").unlink(missing_ok=True)
    print(f"\n{scene.name}: trajectory density, axes {labels[0]} x {labels[1]}")
    for cond, s in summary["conditions"].items():
        print(
            f"  {cond:24s} {s['steps']:7d} steps   overlap with unperturbed "
            f"{s['bhattacharyya_vs_unperturbed']:.3f}   outside its support "
            f"{s['share_outside_unperturbed_support']:.3f}"
        )
    print(f"figure: {png}")
    return summary
