"""Every number that docs/lesson.md, docs/results.md's point-mass sections and the README quote,
from a fresh run of the lab's own experiments.

    .venv/bin/python scripts/doc_numbers.py               # run; write the summaries, figures and
                                                          # docs/figures/doc-numbers.json
    .venv/bin/python scripts/doc_numbers.py --write       # ... and rewrite the quoted numbers
    .venv/bin/python scripts/doc_numbers.py --check       # no run: the documents against the json
    .venv/bin/python scripts/doc_numbers.py --panel-demo  # time the panel's demo (heavy, alone)

The run is `run_experiment` (what `rwm-lab experiment SCENE --controllers ...` runs) on every
point-mass scene at the scenes' seed 0, writing `docs/figures/pointmass-*-summary.json`, the
learning-curve figures and the printed tables (`pointmass-*.txt`); then the scene's default
controller on the evaluation seeds (`EVAL_SEEDS`, never used to choose a setting); the oracle on
the after-effect scene; the No Adaptation run's latent error; the quality of F's fit.

A quoted number in a document is wrapped in a marker the renderer hides,
`<!--n:KEY:FORMAT-->+22.1<!--/n-->` (FORMAT a Python format spec; `never` stands for a missing
value), and a generated table in `<!--table:NAME-->` ... `<!--/table-->`; `--write` replaces
what is between the markers, `--check` says which differ. `--panel-demo` runs the panel's
after-effect demo (`python -m rwm_lab.studies.panel_bench --demo --twin` measures the same)
and keeps its wall times in `docs/figures/panel-demo.json`, which the next run folds in.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "docs" / "figures"
NUMBERS = FIGURES / "doc-numbers.json"
PANEL_DEMO = FIGURES / "panel-demo.json"
DOCUMENTS = (ROOT / "docs" / "lesson.md", ROOT / "docs" / "results.md", ROOT / "README.md")

EXPERIMENTS = {  # scene -> the conditions docs/results.md's commands run
    "pointmass-aftereffect": ("rwm", "none", "jacobian"),
    "pointmass-clamp": ("rwm", "none", "jacobian"),
    "pointmass-savings": ("rwm", "none"),
    "pointmass-curl": ("rwm", "none", "jacobian"),
    "pointmass-gains": ("rwm", "none"),
}
DEVELOPMENT_SEEDS = (0, 1, 2, 3, 4, 5)
"""Seeds the base policy's cap and gains were chosen on (seed 0: every scene's own)."""
EVAL_SEEDS = {
    "pointmass-aftereffect": (6, 7, 8, 9, 10),
    "pointmass-clamp": (6, 7),
    "pointmass-savings": (6, 7),
    "pointmass-curl": (6, 7),
}
"""Evaluation seeds of the point-mass scenes' default controller: never used to choose."""
UNCAPPED = ("agent.max_action=0", "agent.kp=60", "agent.kd=14")
"""The base policy before its cap (PD kp 60, kd 14, unbounded in norm), for the comparison."""

MARKER = re.compile(r"<!--n:([\w.\-]+)(?::([^>]*?))?-->(.*?)<!--/n-->", re.DOTALL)
TABLE = re.compile(r"<!--table:([\w.\-]+)-->\n(.*?)<!--/table-->", re.DOTALL)


def short(scene: str) -> str:
    return scene.removeprefix("pointmass-")


def flatten(obj, prefix: str = "") -> dict[str, float | None]:
    """Nested summaries -> {"a.b.c": number}; lists of numbers (curves, intervals) are left out,
    lists of dicts are indexed (`savings.exposures.0.reaches_to_half`)."""
    out: dict[str, float | None] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(obj, list):
        if obj and all(isinstance(v, dict) for v in obj):
            for i, v in enumerate(obj):
                out.update(flatten(v, f"{prefix}.{i}"))
    elif obj is None or isinstance(obj, bool | int | float):
        out[prefix] = None if obj is None else float(obj)
    return out


def derived(m: dict) -> dict[str, float | None]:
    """Ratios a document quotes, from one condition's summary."""
    first, wash = m["first_perturbed"], m["first_washout"]
    return {
        "washout_fraction": -wash / first if first else None,
        "adapted_pct": 100 * m["adapted_ratio"],
    }


class _LatentError:
    """Median log10 latent error per reach phase (what the panel's latent-error plot shows)."""

    def __init__(self):
        self.values: dict[str, list[float]] = {}

    def __call__(self, r) -> None:
        from rwm_lab.sinks.reaches import reach_phase

        if r.latent_error > 0:
            self.values.setdefault(reach_phase(r), []).append(np.log10(r.latent_error))

    def medians(self) -> dict[str, float]:
        return {k: float(np.median(v)) for k, v in self.values.items()}


class _Actions:
    """Largest base-action norm and the share of steps whose executed action is at the bound."""

    def __init__(self, bound: float):
        self.bound, self.a0_max, self.at_bound, self.steps = bound, 0.0, 0, 0

    def __call__(self, r) -> None:
        self.a0_max = max(self.a0_max, float(np.linalg.norm(r.a0)))
        self.at_bound += bool(np.any(np.abs(r.action) >= self.bound - 1e-6))
        self.steps += 1


def fit_quality(scene) -> dict[str, float]:
    """How well F (fitted to noisy base-policy rollouts of the scene's seed) predicts held-out
    rollouts (seed + 1, the same action noise): R^2 of the one-step change of position and of
    velocity, and the RMS one-step velocity error against the RMS velocity change."""
    from rwm_lab.agents.pointmass import collect_transitions, fit_linear_dynamics

    a = scene.agent
    kw = {"trial_steps": scene.env.trial_steps, "target_radius": scene.env.target_radius}
    A, B, c = fit_linear_dynamics(
        a.kp,
        a.kd,
        a.fit_steps,
        scene.run.seed,
        scene.env.trial_steps,
        scene.env.target_radius,
        a.max_action,
    )
    z, u, z1 = collect_transitions(
        a.kp, a.kd, a.fit_steps, noise=0.3, seed=scene.run.seed + 1, max_action=a.max_action, **kw
    )
    pred = z @ A.T + u @ B.T + c
    d_true, d_pred = z1 - z, pred - z

    def r2(cols):
        res = ((d_true[:, cols] - d_pred[:, cols]) ** 2).sum()
        tot = ((d_true[:, cols] - d_true[:, cols].mean(0)) ** 2).sum()
        return float(1 - res / tot)

    dv = d_true[:, 2:4]
    return {
        "r2_position": r2([0, 1]),
        "r2_velocity": r2([2, 3]),
        "rms_velocity_error": float(np.sqrt(((d_true[:, 2:4] - d_pred[:, 2:4]) ** 2).mean())),
        "rms_velocity_change": float(np.sqrt((dv**2).mean())),
        "held_out_steps": float(len(z)),
    }


def run_seed0(out_dir: Path | None, n_boot: int = 100, log=print) -> dict[str, float | None]:
    """The point-mass experiments at seed 0 (`run_experiment`, summaries and figures written to
    `out_dir` when given), the oracle, the latent error, the action use and F's fit."""
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sinks.reaches import motor_summary
    from rwm_lab.studies.aftereffect import format_table, run_aftereffect, run_experiment

    values: dict[str, float | None] = {}
    for name, controllers in EXPERIMENTS.items():
        scene = load_scene(name)
        t0 = time.perf_counter()
        if out_dir is not None:
            summary = run_experiment(scene, list(controllers), 0, out_dir, n_boot=n_boot)
            (out_dir / f"{name}.txt").write_text(format_table(summary) + "\n")
        else:
            summary = {
                c: motor_summary(run_aftereffect(scene, c, seed=0), n_boot=n_boot)
                for c in controllers
            }
        for c, m in summary.items():
            values.update(flatten(m, f"{short(name)}.{c}"))
            values.update(flatten(derived(m), f"{short(name)}.{c}"))
        log(f"{name}: {', '.join(controllers)} ({time.perf_counter() - t0:.0f} s)")
    values["aftereffect.gap_last8"] = (
        values["aftereffect.none.last8_perturbed"] - values["aftereffect.rwm.last8_perturbed"]
    )
    scene = load_scene("pointmass-aftereffect")
    values.update(
        {
            "scene.kp": scene.agent.kp,
            "scene.kd": scene.agent.kd,
            "scene.max_action": scene.agent.max_action,
            "scene.action_bound": scene.env.action_bound,
            "scene.fit_steps": float(scene.agent.fit_steps),
            "scene.rotation_on_s": scene.perturbation.offset_steps * 0.01,
        }
    )
    latent, actions = _LatentError(), _Actions(scene.env.action_bound)
    none = run_aftereffect(scene, "none", seed=0, sinks=(latent, actions))
    for phase, v in latent.medians().items():
        values[f"aftereffect.none.log10_latent_error.{phase}"] = v
    values["aftereffect.a0_max"] = actions.a0_max
    values["aftereffect.none.at_bound_pct"] = 100 * actions.at_bound / actions.steps
    del none
    oracle = run_aftereffect(scene, "oracle", seed=0)
    base, pert = (
        oracle.errors[oracle.phases == "baseline"],
        oracle.errors[oracle.phases == "perturbed"],
    )
    values["aftereffect.oracle.max_abs_perturbed"] = float(np.abs(pert).max())
    values["aftereffect.oracle.max_abs_baseline"] = float(np.abs(base).max())
    values["aftereffect.oracle.first_washout"] = float(oracle.errors[oracle.phases == "washout"][0])
    values.update(flatten(fit_quality(scene), "fit"))
    return values


def run_comparison(log=print) -> dict[str, float | None]:
    """The after-effect scene with the base policy uncapped (what the cap fixed), seed 0."""
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sinks.reaches import summarise
    from rwm_lab.studies.aftereffect import run_aftereffect

    scene = load_scene("pointmass-aftereffect", UNCAPPED)
    actions = _Actions(scene.env.action_bound)
    m = summarise(run_aftereffect(scene, "rwm", seed=0, sinks=(actions,)))
    out = flatten({**m, **derived(m)}, "uncapped.aftereffect.rwm")
    out["uncapped.aftereffect.a0_max"] = actions.a0_max
    out["uncapped.aftereffect.rwm.at_bound_pct"] = 100 * actions.at_bound / actions.steps
    out.update(flatten(fit_quality(scene), "uncapped.fit"))
    log("uncapped base policy: pointmass-aftereffect rwm")
    return out


def _eval_one(task: tuple[str, int]) -> dict[str, float | None]:
    from rwm_lab.config.process import configure_process
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sinks.reaches import motor_summary
    from rwm_lab.studies.aftereffect import run_aftereffect

    configure_process()
    name, seed = task
    scene = load_scene(name)
    m = motor_summary(run_aftereffect(scene, scene.controller.name, seed=seed), n_boot=0)
    m.pop("two_state")
    return flatten({**m, **derived(m)}, f"seed{seed}.{short(name)}")


def run_eval_seeds(jobs: int = 1, log=print) -> dict[str, float | None]:
    """The scenes' default controller on the evaluation seeds (`EVAL_SEEDS`; the after-effect
    scene on all of them): `seed<k>.<scene>.<key>`, `jobs` runs at a time."""
    from concurrent.futures import ProcessPoolExecutor

    tasks = [(name, seed) for name, seeds in EVAL_SEEDS.items() for seed in seeds]
    values: dict[str, float | None] = {}
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for task, out in zip(tasks, pool.map(_eval_one, tasks), strict=True):
            values.update(out)
            log(f"{task[0]} seed {task[1]}")
    return values


def eval_counts(values: dict) -> dict[str, float]:
    """Per scene, how many evaluation seeds meet the classroom targets: the last 8 perturbed
    reaches at most 10% of the first 8, a first washout reach opposite in sign with at least 70%
    of the first perturbed reach's size."""
    out = {}
    for name, seeds in EVAL_SEEDS.items():
        k = short(name)
        ok = [
            values[f"seed{s}.{k}.adapted_ratio"] <= 0.10
            and (values[f"seed{s}.{k}.washout_fraction"] or 0) >= 0.70
            for s in seeds
            if f"seed{s}.{k}.adapted_ratio" in values
        ]
        out[f"eval.{k}.seeds"] = float(len(ok))
        out[f"eval.{k}.seeds_meeting_targets"] = float(sum(ok))
    return out


def human_values() -> dict[str, float]:
    from rwm_lab.core.two_state import HUMAN

    return {f"human.{k}": float(v) for k, v in HUMAN.items()}


def panel_demo_values() -> dict[str, float]:
    """The panel demo's wall times kept by `--panel-demo` (none before it ran)."""
    if not PANEL_DEMO.exists():
        return {}
    data = json.loads(PANEL_DEMO.read_text())
    return {f"panel_demo.{k}": float(v) for k, v in data.items() if isinstance(v, int | float)}


def measure_panel_demo() -> dict:
    """The panel's `Run after-effect demo` at maximum speed, one client, with RWM and with RWM
    plus its No-Adaptation twin (`rwm_lab.studies.panel_bench.bench_demo`)."""
    from rwm_lab.config.scene import load_scene
    from rwm_lab.studies.panel_bench import bench_demo

    scene = load_scene("pointmass-aftereffect")
    rwm = bench_demo(scene, "rwm", twin=False)
    twin = bench_demo(scene, "rwm", twin=True)
    return {
        "command": "python scripts/doc_numbers.py --panel-demo "
        "(the same as python -m rwm_lab.studies.panel_bench --demo --twin)",
        "rwm_s": rwm["wall_s"],
        "twin_s": twin["wall_s"],
        "steps": rwm["steps"],
        "result": rwm["result"],
        "twin_result": twin["result"],
    }


# ----------------------------------------------------------------------------- documents


def fmt(value: float | None, spec: str) -> str:
    if value is None:
        return "never"
    if spec.endswith("%") and not spec.endswith(".0%"):
        pass
    if spec.endswith("d"):
        return format(round(value), spec)
    return format(value, spec)


def _eval_table(v: dict) -> str:
    """The evaluation seeds' headline numbers, one row per scene and seed."""
    rows = [
        (
            "| scene | seed | first perturbed reach | first 8 (mean abs) | last 8 (mean abs, % of "
            "first 8) | first washout (% of the first perturbed) | reaches to half | its finding |"
        ),
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, seeds in EVAL_SEEDS.items():
        for seed in seeds:
            k = f"seed{seed}.{short(name)}"
            if f"{k}.first_perturbed" not in v:
                continue
            own = ""
            if name == "pointmass-clamp":
                own = f"retained {fmt(v.get(f'{k}.retention.retained_fraction'), '.0%')} over the clamp"
            elif name == "pointmass-savings":
                own = (
                    f"to half {fmt(v.get(f'{k}.savings.exposures.0.reaches_to_half'), '.0f')} "
                    f"then {fmt(v.get(f'{k}.savings.exposures.1.reaches_to_half'), '.0f')}"
                )
            rows.append(
                f"| `{name}` | {seed} | {fmt(v[f'{k}.first_perturbed'], '+.1f')} "
                f"| {fmt(v[f'{k}.first8_perturbed'], '.1f')} "
                f"| {fmt(v[f'{k}.last8_perturbed'], '.1f')} ({fmt(v[f'{k}.adapted_ratio'], '.0%')}) "
                f"| {fmt(v[f'{k}.first_washout'], '+.1f')} ({fmt(v[f'{k}.washout_fraction'], '.0%')}) "
                f"| {fmt(v[f'{k}.reaches_to_half'], '.0f')} | {own} |"
            )
    return "\n".join(rows) + "\n"


TABLES = {"eval-seeds": _eval_table}


def render(text: str, values: dict) -> str:
    """`text` with every marked number and table regenerated from `values`."""

    def number(m: re.Match) -> str:
        key, spec = m.group(1), m.group(2) or ".1f"
        if key not in values:
            raise KeyError(f"no value {key!r} in {NUMBERS.name}")
        return (
            f"<!--n:{key}:{spec}-->{fmt(values[key], spec)}<!--/n-->"
            if m.group(2)
            else (f"<!--n:{key}-->{fmt(values[key], spec)}<!--/n-->")
        )

    def table(m: re.Match) -> str:
        name = m.group(1)
        if name not in TABLES:
            raise KeyError(f"no table {name!r} (known: {', '.join(TABLES)})")
        return f"<!--table:{name}-->\n{TABLES[name](values)}<!--/table-->"

    return MARKER.sub(number, TABLE.sub(table, text))


def markers(text: str) -> list[tuple[str, str, str]]:
    """(key, format, text shown) of every marked number in `text`."""
    return [(k, spec or ".1f", shown) for k, spec, shown in MARKER.findall(text)]


def _name(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def stale(values: dict, documents=DOCUMENTS) -> list[str]:
    """One line per document whose marked numbers or tables differ from `values`."""
    out = []
    for path in documents:
        text = path.read_text()
        try:
            new = render(text, values)
        except KeyError as exc:
            out.append(f"{_name(path)}: {exc.args[0]}")
            continue
        if new != text:
            diff = [
                f"{k}: shows {s!r}, {NUMBERS.name} gives {fmt(values[k], f)!r}"
                for k, f, s in markers(text)
                if k in values and fmt(values[k], f) != s
            ]
            out.append(f"{_name(path)}: " + ("; ".join(diff) or "a table differs"))
    return out


def main(argv: list[str] | None = None) -> int:
    from rwm_lab.config.process import configure_process

    p = argparse.ArgumentParser(
        prog="scripts/doc_numbers.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--write", action="store_true", help="rewrite the documents' marked numbers")
    p.add_argument(
        "--check", action="store_true", help="no run: compare the documents with the json"
    )
    p.add_argument("--panel-demo", action="store_true", help="time the panel's demo (heavy)")
    p.add_argument("--jobs", type=int, default=2, help="evaluation runs at a time (processes)")
    p.add_argument(
        "--part",
        choices=("all", "seed0", "eval", "none"),
        default="all",
        help="run only the seed-0 experiments or only the evaluation seeds, keeping the other "
        "part's values from the json (to run the two side by side); none: run nothing, fold in "
        "the panel demo's times (with --write: rewrite the documents from the json)",
    )
    args = p.parse_args(argv)
    configure_process()
    if args.check:
        if not NUMBERS.exists():
            print(f"error: {NUMBERS.relative_to(ROOT)} is missing: run scripts/doc_numbers.py")
            return 2
        problems = stale(json.loads(NUMBERS.read_text())["values"])
        print("\n".join(problems) or "every marked number matches docs/figures/doc-numbers.json")
        return 1 if problems else 0
    if args.panel_demo:
        result = measure_panel_demo()
        PANEL_DEMO.write_text(json.dumps(result, indent=2) + "\n")
        print(f"panel demo: {result['rwm_s']:.1f} s, with the twin {result['twin_s']:.1f} s")
        print(f"wrote {PANEL_DEMO.relative_to(ROOT)}; run scripts/doc_numbers.py --write next")
        return 0
    t0 = time.perf_counter()
    values: dict[str, float | None] = {}
    if args.part in ("all", "seed0"):
        values.update(run_seed0(FIGURES))
        values.update(run_comparison())
    if args.part in ("all", "eval"):
        values.update(run_eval_seeds(jobs=args.jobs))
    if args.part != "all" and NUMBERS.exists():  # the other part's values, as written by now
        values = {**json.loads(NUMBERS.read_text())["values"], **values}
    values.update(eval_counts(values))
    values.update(human_values())
    values.update(panel_demo_values())
    NUMBERS.write_text(
        json.dumps(
            {
                "command": "python scripts/doc_numbers.py",
                "seeds": {"development": list(DEVELOPMENT_SEEDS), "evaluation": EVAL_SEEDS},
                "values": dict(sorted(values.items())),
            },
            indent=1,
        )
        + "\n"
    )
    print(
        f"wrote {NUMBERS.relative_to(ROOT)} ({len(values)} values, {time.perf_counter() - t0:.0f} s)"
    )
    if args.write:
        for path in DOCUMENTS:
            text = path.read_text()
            try:
                new = render(text, values)
            except KeyError as exc:
                print(f"{path.relative_to(ROOT)} not rewritten: {exc.args[0]}")
                continue
            if new != text:
                path.write_text(new)
                print(f"rewrote {path.relative_to(ROOT)}")
    problems = stale(values)
    print("\n".join(problems) or "every marked number matches")
    return 1 if problems and not args.write else 0


if __name__ == "__main__":
    sys.exit(main())
