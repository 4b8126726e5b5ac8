"""`rwm-lab sweep SCENE`: conditions x seeds x grid points, one Ray task each.

Every (condition, seed, grid point) is one task: the scene with the grid point's `--set`
overrides, one Session stepped by the lab's single loop (`Trace.collect`, which goes through
`sim.run.run`), the same per-step trace `rwm-lab experiment` keeps. The driver stores each
finished trace in `<out-dir>/traces/<fingerprint>.npz` as soon as it arrives; the fingerprint
covers the scene's settings, the condition, seed and steps, the checkpoint files and the lab's
source code, so a finished task is never rerun and a killed sweep resumes where it stopped.

Tables are the experiment's: the point mass's after-effect summary per seed (`summarise`), the
dm_control scenes' step-protocol table (`pooled_table`, cycles pooled over seeds). On top, every
headline number gets an interval with *seeds* as the unit: resample the seeds with replacement,
pool what the drawn seeds measured, take the statistic (`seed_bootstrap`).

A task whose worker dies is retried once by Ray (`max_retries=1`); a task that still fails, or
raises, is reported with its settings in the summary and on stderr, and the rest goes on.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from rwm_lab.config.scene import PROJECT_DIR, Scene, SceneError, load_scene
from rwm_lab.studies.experiment import Trace

TRACE_FIELDS = ("reward", "latent_error", "ac_norm", "on", "cycle")
POINTMASS_HEADLINE = ("adapted_ratio", "first_washout")
DMC_HEADLINE = ("reward", "control_error")


# ---- options ------------------------------------------------------------------------------------


def parse_seeds(text: str) -> list[int]:
    """'0-3,7' -> [0, 1, 2, 3, 7] (lists and inclusive ranges; duplicates dropped, order kept)."""
    seeds: list[int] = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        m = re.fullmatch(r"(-?\d+)\s*-\s*(-?\d+)", item)
        try:
            if m:
                lo, hi = int(m[1]), int(m[2])
                if lo > hi:
                    raise ValueError
                seeds += range(lo, hi + 1)
            else:
                seeds.append(int(item))
        except ValueError:
            raise ValueError(
                f"seeds {text!r}: {item!r} is not a seed; accepted: integers and ranges "
                "lo-hi (lo <= hi), comma-separated, e.g. 0-3,7"
            ) from None
    if not seeds:
        raise ValueError(f"seeds {text!r}: no seed given; accepted e.g. 0-3,7")
    return list(dict.fromkeys(seeds))


def parse_grid(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """['controller.lr=1e-3,3e-4', ...] -> [('controller.lr', ['1e-3', '3e-4']), ...].

    Values are kept as written and validated like `--set` (commas inside [...] belong to an
    array value: `controller.hidden=[64,64],[256,256]`). Keys joined by `+` move together, their
    values joined by `:` (one axis, not a product): `perturbation.gain_low+perturbation.gain_high
    =-0.5:0.5,-0.9:-0.6` is two grid points."""
    grid: list[tuple[str, list[str]]] = []
    seen: set[str] = set()
    for item in items:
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
        if len(keys) > 1:
            bad = [v for v in vals if len(v.split(":")) != len(keys)]
            if bad:
                raise ValueError(
                    f"--grid {item!r}: {bad[0]!r} must give {len(keys)} values joined by ':' "
                    f"(one for each of {', '.join(keys)})"
                )
        grid.append(("+".join(keys), vals))
    return grid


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


# ---- fingerprints -------------------------------------------------------------------------------


@functools.cache
def code_hash() -> str:
    """sha256 of the lab's source (every .py and asset under rwm_lab/, by relative path)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted([*root.rglob("*.py"), *root.glob("assets/*")]):
        if "__pycache__" in p.parts or not p.is_file():
            continue
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


@functools.cache
def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "missing"


def fingerprint(scene: Scene, condition: str, seed: int, steps: int) -> str:
    """What a trace was made with: the scene's sections (all of them), the condition, seed and
    steps, the agent's checkpoint files and the lab's code."""
    from rwm_lab.sim.conditions import parse_condition

    fields = parse_condition(condition)[0].fields
    parts = {
        "scene": {
            k: dataclasses.asdict(getattr(scene, k))
            for k in ("env", "agent", "controller", "perturbation", "run")
        },
        "condition": [condition, sorted(fields.items())],
        "run": [seed, steps],
        "files": [
            _file_hash(scene.checkpoint_path()) if scene.agent.checkpoint else "",
            _file_hash(scene.world_model_path()) if scene.agent.world_model else "",
        ],
        "code": code_hash(),
    }
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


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
    reaches = ReachCollector() if spec.scene.env.kind == "pointmass" else None
    if reaches is not None:
        sinks.append(reaches)
    if progress is not None:
        sinks.append(_ProgressReporter(progress, spec.key))
    trace = Trace.collect(session, spec.steps, sinks)
    out = {k: getattr(trace, k) for k in TRACE_FIELDS}
    out["wall_s"] = np.float64(trace.wall_s)
    if reaches is not None:
        out["reach_errors"] = np.array(reaches.errors, dtype=np.float64)
        out["reach_phases"] = np.array(reaches.phases, dtype=str)
    if progress is not None:
        progress.report.remote(spec.key, spec.steps)
    return out


class _ProgressReporter:
    """A sink that tells the progress actor the steps done, at most every 0.5 s."""

    def __init__(self, actor, key: str):
        self.actor, self.key, self.n, self.last = actor, key, 0, time.monotonic()

    def __call__(self, record) -> None:
        self.n += 1
        now = time.monotonic()
        if now - self.last > 0.5:
            self.actor.report.remote(self.key, self.n)
            self.last = now


class _Progress:
    """Ray actor: steps done per task (a retried task overwrites its own count)."""

    def __init__(self):
        self.done: dict[str, int] = {}

    def report(self, key: str, n: int) -> None:
        self.done[key] = n

    def snapshot(self) -> dict[str, int]:
        return dict(self.done)


# ---- stored traces ------------------------------------------------------------------------------


def save_result(path: Path, result: dict, settings: dict) -> None:
    """Write atomically: a killed sweep never leaves half a trace behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, settings=json.dumps(settings), **result)
    os.replace(tmp, path)


def load_result(path: Path) -> dict | None:
    try:
        with np.load(path) as d:
            return {k: d[k] for k in d.files if k != "settings"}
    except (OSError, ValueError, EOFError) as exc:  # damaged: run it again
        print(f"note: {path} unreadable ({exc}); the task runs again", file=sys.stderr)
        return None


def as_trace(result: dict) -> Trace:
    return Trace(**{k: result[k] for k in TRACE_FIELDS}, wall_s=float(result["wall_s"]))


# ---- aggregation --------------------------------------------------------------------------------


def seed_bootstrap(
    groups: Sequence[np.ndarray],
    statistic: Callable = np.median,
    confidence: float = 0.95,
    n_resamples: int = 10000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """The statistic of all groups pooled and its percentile interval with seeds as the unit:
    each resample draws len(groups) seeds with replacement and pools their values.

    `groups`: one array per seed (e.g. that seed's per-cycle values); `statistic(x, axis=-1)`.
    """
    groups = [np.asarray(g, dtype=np.float64).ravel() for g in groups]
    groups = [g for g in groups if g.size]
    if not groups:
        return float("nan"), float("nan"), float("nan")
    est = float(statistic(np.concatenate(groups)))
    if len(groups) < 2:
        return est, est, est
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(groups), size=(n_resamples, len(groups)))
    if len({g.size for g in groups}) == 1:  # equal sizes: one vectorised pass
        stacked = np.stack(groups)  # (seeds, m)
        values = statistic(stacked[draws].reshape(n_resamples, -1), axis=-1)
    else:
        values = np.array([statistic(np.concatenate([groups[i] for i in d])) for d in draws])
    lo, hi = np.quantile(values, [(1 - confidence) / 2, (1 + confidence) / 2])
    return est, float(lo), float(hi)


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
            "mean_over_seeds": {k: seed_bootstrap([[s[k]] for s in good], np.mean) for k in keys},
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
                "reward_per_step": seed_bootstrap([[t.reward.mean()] for t in traces], np.mean),
                "control_error": seed_bootstrap(
                    [[np.nanmean(t.latent_error)] for t in traces], np.mean
                ),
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
            "reward": seed_bootstrap(by_seed["norm_reward_on"]),
            "control_error": seed_bootstrap(by_seed["norm_error_on"]),
        }
    return table


def aggregate(scene: Scene, results: dict[str, dict[int, dict]]) -> dict[str, dict]:
    """One grid point's table (see `pointmass_table` and `dmc_table`)."""
    if not results:
        return {}
    if scene.env.kind == "pointmass":
        return pointmass_table(results)
    if "none" not in results:
        return {}  # the step protocol normalises by No Adaptation
    return dmc_table(results, scene.perturbation.mode == "drift")


def headline(scene_kind: str, entry: dict) -> dict[str, tuple[float, float, float]]:
    """The numbers the figure draws for one (grid point, condition)."""
    if scene_kind == "pointmass":
        return {
            k: entry["mean_over_seeds"][k]
            for k in POINTMASS_HEADLINE
            if k in entry.get("mean_over_seeds", {})
        }
    if "seed_bootstrap" in entry:
        return dict(entry["seed_bootstrap"])
    return {k: entry[k] for k in ("reward_per_step", "control_error") if k in entry}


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
        "95% intervals, seeds as the unit"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---- Ray ----------------------------------------------------------------------------------------


LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
"""Ray resolves 127.0.0.1 to the machine's network address (and its servers listen there, the
GCS and raylet on every interface) unless clusters are off: then every Ray server of a local
instance, and the workers, use 127.0.0.1 only. Set before `import ray`; inherited by Ray's
processes."""


def _start_ray(address: str | None, workers: int | None, temp_dir: Path | None):
    """Connect to `address`, or start a local Ray listening on 127.0.0.1 only, `workers` CPUs."""
    import logging

    common = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address:
        import ray

        host = address.removeprefix("ray://").rsplit(":", 1)[0]
        local = host in ("127.0.0.1", "localhost")
        ray.init(address=address, **common, **({"_node_ip_address": "127.0.0.1"} if local else {}))
        return
    os.environ.update(LOOPBACK_ENV)
    import ray
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False  # read at call time (ray may be imported already)
    ray.init(
        address="local",  # never join some other cluster found on this machine
        num_cpus=workers or os.cpu_count() or 1,
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
        _temp_dir=str(temp_dir),
        **common,
    )


def _error_text(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        return f"{type(cause).__name__}: {cause}"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def _run_on_ray(
    todo: list[TaskSpec],
    points: list[dict[str, str]],
    traces_dir: Path,
    address: str | None,
    workers: int | None,
    ray_temp_dir: Path | None,
    progress: bool,
) -> tuple[dict[str, dict], list[dict]]:
    """Run `todo` on Ray, storing each trace as it arrives; (results by key, failures)."""
    import ray
    from ray.exceptions import RayError
    from tqdm import tqdm

    own_temp = None
    if not address and ray_temp_dir is None:  # a fresh folder, never /tmp/ray of someone else
        own_temp = Path(tempfile.mkdtemp(prefix="rwm-ray-"))
    _start_ray(address, workers, ray_temp_dir or own_temp)
    results: dict[str, dict] = {}
    failures: list[dict] = []
    try:
        actor = ray.remote(num_cpus=0)(_Progress).remote()
        task = ray.remote(num_cpus=1, max_retries=1, retry_exceptions=False)(run_task)
        refs = {task.remote(spec, actor): spec for spec in todo}
        total = sum(s.steps for s in todo)
        bar = tqdm(total=total, unit="step", desc=f"sweep: {len(todo)} tasks", disable=not progress)
        finished: dict[str, int] = {}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.5)
            for ref in ready:
                spec = refs[ref]
                try:
                    result = ray.get(ref)
                except RayError as exc:  # raised in the task, or its worker died twice
                    failures.append({**spec.settings(points), "error": _error_text(exc)})
                    bar.write(f"task failed: {spec.settings(points)}: {_error_text(exc)}")
                else:
                    save_result(traces_dir / f"{spec.key}.npz", result, spec.settings(points))
                    results[spec.key] = result
                finished[spec.key] = spec.steps
            try:
                done = ray.get(actor.snapshot.remote(), timeout=5)
            except RayError:
                done = {}
            done.update(finished)
            bar.n = min(total, sum(done.values()))
            bar.set_postfix(done=len(finished), failed=len(failures), refresh=False)
            bar.refresh()
        bar.close()
    finally:
        ray.shutdown()
        if own_temp is not None:
            shutil.rmtree(own_temp, ignore_errors=True)
    return results, failures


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
    if base.env.kind != "pointmass" and "none" not in controllers:
        controllers = ["none", *controllers]  # the step protocol normalises by it
    axes = parse_grid(grid)
    points = grid_points(axes)
    steps = steps or base.run.steps
    scenes: list[Scene | None] = []
    failures: list[dict] = []
    for point in points:  # each grid point validated like --set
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
    specs = [
        TaskSpec(sc, c, s, steps, i, fingerprint(sc, c, s, steps))
        for i, sc in enumerate(scenes)
        if sc is not None
        for c in controllers
        for s in seeds
    ]
    traces_dir = Path(out_dir) / "traces"
    results: dict[str, dict] = {}
    for spec in specs:
        path = traces_dir / f"{spec.key}.npz"
        if path.exists() and (r := load_result(path)) is not None:
            results[spec.key] = r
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
        ran, failed = _run_on_ray(
            todo, points, traces_dir, address, workers, ray_temp_dir, progress
        )
        ray_s = time.perf_counter() - t_ray
        results.update(ran)
        failures += failed
    summary = {
        "scene": base.name,
        "kind": base.env.kind,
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
        "points": [],
        "failed": failures,
    }
    for i, (point, scene) in enumerate(zip(points, scenes, strict=True)):
        by_cond: dict[str, dict[int, dict]] = {}
        for spec in specs:
            if spec.point == i and spec.key in results:
                by_cond.setdefault(spec.condition, {})[spec.seed] = results[spec.key]
        table = aggregate(scene, by_cond) if scene is not None else {}
        summary["points"].append(
            {
                "grid": point,
                "label": point_label(point),
                "traces": {
                    c: {str(s.seed): s.key for s in specs if s.point == i and s.condition == c}
                    for c in controllers
                },
                "conditions": table,
            }
        )
    summary["wall_s"] = time.perf_counter() - t0
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / f"{base.name}-sweep.json"
    json_path.write_text(json.dumps(summary, indent=2))
    png = out_dir / f"{base.name}-sweep.png"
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
