"""`rwm-lab sweep SCENE`: conditions x seeds x grid points, one Ray task each.

Every (condition, seed, grid point) is one task: the scene with the grid point's `--set`
overrides, one Session stepped by the lab's single loop (`Trace.collect`, which goes through
`sim.run.run`), the same per-step trace `rwm-lab experiment` keeps. The driver stores each
finished trace in `<out-dir>/traces/<fingerprint>.npz` as soon as it arrives (the trace store,
`rwm_lab.studies.traces`: the fingerprint covers the scene's settings, the condition, seed and
steps, the checkpoint files and the lab's source code), so a finished task is never rerun and a
killed sweep resumes where it stopped.

Tables (`rwm_lab.studies.sweep_tables`) follow the scene's task family: the reaching scenes'
after-effect summary per seed, the locomotion scenes' step-protocol table; every headline
number gets a one-stage seed-bootstrap interval (seeds resampled, their values pooled), and the
summary's `interval` says so. Ray itself is `rwm_lab.studies.ray_pool`.

A task whose worker dies is retried once by Ray (`max_retries=1`); a task that still fails, or
raises, is reported with its settings in the summary and on stderr, and the rest goes on.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from rwm_lab.config.options import parse_seeds  # the one seed-list parser
from rwm_lab.config.scene import PROJECT_DIR, Scene, SceneError, load_scene
from rwm_lab.sim.families import family_of
from rwm_lab.studies.ray_pool import LOOPBACK_ENV, ProgressReporter, run_on_ray
from rwm_lab.studies.sweep_tables import ONE_STAGE, aggregate, headline, plot_sweep
from rwm_lab.studies.traces import Trace, code_hash, fingerprint, load_trace

__all__ = ["LOOPBACK_ENV", "aggregate", "parse_grid", "parse_seeds", "run_sweep", "run_task"]


# ---- options ------------------------------------------------------------------------------------


def parse_grid(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """['controller.lr=1e-3,3e-4', ...] -> [('controller.lr', ['1e-3', '3e-4']), ...].

    Values are kept as written and validated like `--set` (commas inside [...] belong to an
    array value: `controller.hidden=[64,64],[256,256]`). Keys joined by `+` move together, their
    values joined by `:` (one axis, not a product): `perturbation.gain_low+perturbation.gain_high
    =-0.5:0.5,-0.9:-0.6` is two grid points."""
    grid: list[tuple[str, list[str]]] = []
    seen: set[str] = set()
    for item in items:
        own = [k.strip() for k in item.partition("=")[0].split("+") if k.strip() in SET_BY_SWEEP]
        if own:
            raise ValueError(
                f"--grid {item!r}: {own[0]} is set by the sweep itself (from "
                f"{SET_BY_SWEEP[own[0]]}); accepted: a grid over any other scene key"
            )
        key, sep, values = item.partition("=")
        key = key.strip()
        keys = [k.strip() for k in key.split("+")]
        if not sep or not all("." in k and k.count(".") == 1 for k in keys) or not values.strip():
            raise ValueError(
                f"--grid {item!r}: accepted form is section.key=v1,v2,..., e.g. "
                "controller.lr=1e-3,3e-4, or keys that move together, "
                "section.a+section.b=a1:b1,a2:b2"
            )
        for k in keys:
            if k in seen:
                raise ValueError(f"--grid {item!r}: {k} is already a grid axis")
            seen.add(k)
        vals = [v.strip() for v in re.split(r",(?![^\[]*\])", values) if v.strip()]
        if not vals:
            raise ValueError(
                f"--grid {item!r}: no value; accepted: one or more comma-separated values, "
                "e.g. controller.lr=1e-3,3e-4"
            )
        if len(keys) > 1:
            bad = [v for v in vals if len(v.split(":")) != len(keys)]
            if bad:
                raise ValueError(
                    f"--grid {item!r}: {bad[0]!r} must give {len(keys)} values joined by ':' "
                    f"(one for each of {', '.join(keys)})"
                )
        grid.append(("+".join(keys), vals))
    return grid


SET_BY_SWEEP = {"run.seed": "--seeds or --seed", "run.steps": "--steps"}
"""Scene keys each task's settings set: a grid over them would be overridden."""


def check_grid_values(points: list[dict[str, str]], failures: list[dict]) -> None:
    """ValueError naming a grid value that every grid point holding it refuses (a value that
    is wrong whatever the other axes say), before any task runs; a point refused only in
    combination stays a reported failure of that point."""
    refused = {json.dumps(f["grid"], sort_keys=True): f["error"] for f in failures}
    for key in dict.fromkeys(k for p in points for k in p):
        for value in dict.fromkeys(p[key] for p in points if key in p):
            holding = [json.dumps(p, sort_keys=True) for p in points if p.get(key) == value]
            if all(h in refused for h in holding):
                why = refused[holding[0]].split(": ", 1)[-1]
                raise ValueError(f"--grid {key}={value}: {why}")


def grid_points(grid: list[tuple[str, list[str]]]) -> list[dict[str, str]]:
    """The product of all grid axes, each point as {section.key: value}; one empty point if no
    grid. A paired axis (`a+b`, values `v:w`) sets its keys together."""
    points = []
    for combo in itertools.product(*(v for _, v in grid)):
        point: dict[str, str] = {}
        for (key, _), value in zip(grid, combo, strict=True):
            keys = key.split("+")
            parts = value.split(":") if len(keys) > 1 else [value]
            point.update(zip(keys, (v.strip() for v in parts), strict=True))
        points.append(point)
    return points


def point_label(point: dict[str, str]) -> str:
    return " ".join(f"{k}={v}" for k, v in point.items()) or "scene"


# ---- the task -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    scene: Scene
    """The scene with the grid point's overrides and run.steps = steps applied."""
    condition: str
    seed: int
    steps: int
    point: int
    """Index of the grid point."""
    key: str
    """The fingerprint: the trace's file name."""

    def settings(self, points: list[dict[str, str]]) -> dict:
        return {
            "condition": self.condition,
            "seed": self.seed,
            "grid": points[self.point],
            "steps": self.steps,
        }


def run_task(spec: TaskSpec, progress=None) -> dict:
    """One (condition, seed, grid point): a Session through `run`, its trace as plain arrays
    (and the point mass's reaches). `progress`: a Ray actor handle told the steps done."""
    from rwm_lab.config.process import configure_process

    configure_process()  # a Ray worker is a fresh process: the lab's process settings first
    from rwm_lab.sim.conditions import condition_session
    from rwm_lab.sinks.reaches import ReachCollector

    session = condition_session(spec.scene, spec.condition, spec.seed)
    sinks: list[Callable] = []
    reaches = ReachCollector() if family_of(spec.scene).reaching else None
    if reaches is not None:
        sinks.append(reaches)
    if progress is not None:
        sinks.append(ProgressReporter(progress, spec.key))
    out = Trace.collect(session, spec.steps, sinks).arrays()
    if reaches is not None:
        out["reach_errors"] = np.array(reaches.errors, dtype=np.float64)
        out["reach_phases"] = np.array(reaches.phases, dtype=str)
    if progress is not None:
        progress.report.remote(spec.key, spec.steps)
    return out


# ---- the sweep ----------------------------------------------------------------------------------


def run_sweep(
    scene_arg: str,
    overrides: Sequence[str],
    controllers: Sequence[str],
    seeds: Sequence[int],
    grid: Sequence[str] = (),
    steps: int | None = None,
    out_dir: Path = PROJECT_DIR / "recordings",
    address: str | None = None,
    workers: int | None = None,
    ray_temp_dir: Path | None = None,
    progress: bool = True,
) -> int:
    """Run (or reuse) every task, write `<scene>-sweep.json` and `<scene>-sweep.png`.

    Returns 0, or 1 when a task failed (reported; the others are in the tables)."""
    from rwm_lab.sim.conditions import check_condition

    t0 = time.perf_counter()
    base = load_scene(scene_arg, overrides)
    for c in controllers:  # refused before anything runs (a name, its fields, the scene)
        check_condition(c, base)
    controllers = list(controllers)
    baseline = family_of(base).baseline
    if baseline is not None and baseline not in controllers:
        controllers = [baseline, *controllers]  # the step protocol normalises by it
    axes = parse_grid(grid)
    points = grid_points(axes)
    steps = steps or base.run.steps
    scenes, failures = _grid_scenes(scene_arg, overrides, points, steps, controllers, seeds)
    specs = [
        TaskSpec(sc, c, s, steps, i, fingerprint(sc, c, s, steps))
        for i, sc in enumerate(scenes)
        if sc is not None
        for c in controllers
        for s in seeds
    ]
    traces_dir = Path(out_dir) / "traces"
    results = _stored(specs, traces_dir)
    todo = [s for s in {s.key: s for s in specs}.values() if s.key not in results]
    reused = len({s.key for s in specs}) - len(todo)
    print(
        f"{base.name}: {len(specs)} tasks ({len(controllers)} conditions x {len(seeds)} seeds x "
        f"{len(points)} grid points, {steps} steps each): {reused} reused from {traces_dir}, "
        f"{len(todo)} to run"
    )
    ray_s = 0.0
    if todo:
        t_ray = time.perf_counter()
        stopped = lambda: _stopped(base.name, specs, points, traces_dir, Path(out_dir))
        ran, failed = run_on_ray(run_task, todo, points, traces_dir, address, workers,
                                 ray_temp_dir, progress, on_stop=stopped)  # fmt: skip
        ray_s = time.perf_counter() - t_ray
        results.update(ran)
        failures += failed
    summary = {
        "scene": base.name,
        "kind": base.env.kind,
        "family": family_of(base).name,
        "interval": ONE_STAGE,
        "overrides": list(overrides),
        "controllers": controllers,
        "seeds": list(seeds),
        "steps": steps,
        "grid": {k: v for k, v in axes},
        "code": code_hash(),
        "tasks": {
            "total": len(specs) + sum(sc is None for sc in scenes) * len(controllers) * len(seeds),
            "reused": reused,
            "ran": len(todo),
            "failed": len(failures),
        },
        "ray_s": ray_s,
        "workers": None if address else workers or os.cpu_count(),
        "points": _points(points, scenes, specs, results, controllers),
        "failed": failures,
    }
    summary["wall_s"] = time.perf_counter() - t0
    return _write(summary, Path(out_dir), failures)


def _grid_scenes(
    scene_arg: str,
    overrides: Sequence[str],
    points: list[dict[str, str]],
    steps: int,
    controllers: list[str],
    seeds: Sequence[int],
) -> tuple[list[Scene | None], list[dict]]:
    """Each grid point's scene, validated like --set (None where refused), and the failures of
    the refused points' tasks; ValueError for a value that every point holding it refuses."""
    scenes: list[Scene | None] = []
    failures: list[dict] = []
    for point in points:
        try:
            scene = load_scene(scene_arg, [*overrides, *(f"{k}={v}" for k, v in point.items())])
            scenes.append(scene.replace("run", steps=steps))
        except SceneError as exc:
            scenes.append(None)
            failures += [
                {"condition": c, "seed": s, "grid": point, "steps": steps, "error": str(exc)}
                for c in controllers
                for s in seeds
            ]
    check_grid_values(points, failures)  # a value wrong in every point: before any worker
    return scenes, failures


def _stored(specs: list[TaskSpec], traces_dir: Path) -> dict[str, dict]:
    """The tasks whose traces are stored already (a damaged file: run again)."""
    results: dict[str, dict] = {}
    for spec in specs:
        path = traces_dir / f"{spec.key}.npz"
        if path.exists() and (r := load_trace(path, spec.key)) is not None:
            results[spec.key] = r
    return results


def _points(
    points: list[dict[str, str]],
    scenes: list[Scene | None],
    specs: list[TaskSpec],
    results: dict[str, dict],
    controllers: list[str],
) -> list[dict]:
    """Each grid point's entry in the summary: its traces and its table."""
    out = []
    for i, (point, scene) in enumerate(zip(points, scenes, strict=True)):
        by_cond: dict[str, dict[int, dict]] = {}
        for spec in specs:
            if spec.point == i and spec.key in results:
                by_cond.setdefault(spec.condition, {})[spec.seed] = results[spec.key]
        out.append(
            {
                "grid": point,
                "label": point_label(point),
                "traces": {
                    c: {str(s.seed): s.key for s in specs if s.point == i and s.condition == c}
                    for c in controllers
                },
                "conditions": aggregate(scene, by_cond) if scene is not None else {},
            }
        )
    return out


def _stopped(name: str, specs: list, points: list, traces_dir: Path, out_dir: Path) -> None:
    """A stopped sweep: the partial summary (tasks done, tasks missing) and one line."""
    from rwm_lab.studies.partial import partial_path, report_partial, write_partial

    tasks = list({s.key: s for s in specs}.values())
    done = [s for s in tasks if (traces_dir / f"{s.key}.npz").is_file()]
    keys = {s.key for s in done}
    partial = partial_path(out_dir, f"{name}-sweep")
    write_partial(partial, "sweep", [{**s.settings(points), "trace": s.key} for s in done],
                  [s.settings(points) for s in tasks if s.key not in keys],
                  scene=name, traces=str(traces_dir))  # fmt: skip
    report_partial(partial, len(done), len(tasks), "tasks")


def _write(summary: dict, out_dir: Path, failures: list[dict]) -> int:
    """The summary's JSON and figure, the table printed, the failures on stderr: 0, or 1."""
    from rwm_lab.studies.partial import atomic_write_text, disk_full, partial_path

    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / f"{summary['scene']}-sweep.json"
    try:
        atomic_write_text(json_path, json.dumps(summary, indent=2))
    except OSError as exc:
        raise disk_full(exc, json_path, f"every trace in {out_dir / 'traces'}") from None
    partial_path(out_dir, f"{summary['scene']}-sweep").unlink(missing_ok=True)
    png = out_dir / f"{summary['scene']}-sweep.png"
    plot_sweep(summary, png)
    _print_summary(summary)
    print(f"summary: {json_path}\nfigure: {png}\n({summary['wall_s']:.1f} s)")
    if failures:
        print(f"{len(failures)} task(s) failed:", file=sys.stderr)
        for f in failures:
            settings = {k: v for k, v in f.items() if k != "error"}
            print(f"  {json.dumps(settings)}: {f['error']}", file=sys.stderr)
        return 1
    return 0


def _print_summary(summary: dict) -> None:
    for pt in summary["points"]:
        print(f"\n[{pt['label']}]")
        for cond, entry in pt["conditions"].items():
            cells = "  ".join(
                f"{m} {v[0]:.3f} [{v[1]:.3f}, {v[2]:.3f}]"
                for m, v in headline(summary["kind"], entry).items()
            )
            errors = [v["error"] for v in entry.get("per_seed", {}).values() if "error" in v]
            if errors:
                cells += f"  ({len(errors)} seed(s) {errors[0]})"
            print(f"  {cond:14s} seeds {entry.get('seeds', 0):3d}  {cells}")
