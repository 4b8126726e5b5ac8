"""Measurements for the humanoid scenes: falls and stand reward per controller, through the
Session, so that the lab reproduces every number.

    rwm-lab humanoid episodes --variants none,rwm,jacobian --seeds 0-19
    rwm-lab humanoid long --variants none,rwm --seeds 0-2 --steps 5000
    rwm-lab humanoid models --checkpoints A.safetensors,B.safetensors
    rwm-lab humanoid combine A.json B.json --out AB.json

`episodes`: one Session per seed (the scene's perturbation, the seed's gains and initial state),
run until its first episode ends (500 agent steps or a fall); the same seed meets the same
perturbation under every controller. A variant is a condition of `rwm_lab.sim.conditions`,
optionally with controller fields: `rwm[key=value;key=value]`. `--swap A,B` exchanges two
actuators while the perturbation is ON (the scene's `perturbation.swap`).
`long`: one Session per seed over the scene's ON/OFF schedule (many episodes; the controller is
never reset): falls and reward in ON and OFF periods, |a_c| at the end of each OFF period.
`combine`: `long` results of the same scene, steps and overrides on other seeds, reported as one
(the comparisons to `none` take every seed).
`models` (`rwm_lab.studies.humanoid_models`): the world models' k-step prediction errors on
fresh held-out rollouts, and their latent error with and without the scene's perturbation.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from rwm_lab.config.options import parse_seeds
from rwm_lab.config.scene import Scene, load_scene
from rwm_lab.core.metrics import binomial_ci, normalise_reward, seed_bootstrap
from rwm_lab.sim.conditions import condition_session, split_conditions
from rwm_lab.sim.run import run
from rwm_lab.sim.run import run_episode as run_episode_records
from rwm_lab.training.runfolder import git_commit

UPRIGHT_HEAD_HEIGHT = 1.0
"""A step counts as upright while the head is above this (m), as in the walk trainer's eval."""


def run_episode(scene: Scene, condition: str, seed: int) -> dict:
    """One Session's first episode (500 agent steps or a fall), through `run`; what it measured."""
    session = condition_session(scene, condition, seed)
    steps = session.env.episode_steps
    com_velocity = getattr(getattr(session.env, "physics", None), "center_of_mass_velocity", None)
    vx: list[float] = []

    def forward_speed(r) -> None:  # the humanoid's CoM velocity, NaN for other bodies
        vx.append(float(com_velocity()[0]) if com_velocity is not None else np.nan)

    t0 = time.perf_counter()
    records = run_episode_records(session, steps, [forward_speed])
    wall = time.perf_counter() - t0
    rewards = [r.reward for r in records]
    heights = [r.task.get("head_height", np.nan) for r in records]
    errors = [r.latent_error for r in records]
    ac_norms = [float(np.linalg.norm(r.ac)) for r in records]
    last = records[-1]
    fell = bool(last.task.get("fell", False)) or "diverged" in last.events
    n = len(rewards)
    return {
        "seed": seed,
        "fell": fell,
        "steps": n,
        "fall_step": n - 1 if fell else -1,
        "return": float(np.sum(rewards)),
        "reward_per_step": float(np.sum(rewards)) / steps,  # a fall scores 0 for the rest
        "reward_while_up": float(np.mean(rewards)),
        "min_head_height": float(np.nanmin(heights)),
        "latent_error": float(np.nanmean(errors)),
        "latent_error_first20": float(np.nanmean(errors[:20])),
        "latent_error_per10": [
            float(np.nanmean(errors[i : i + 10])) for i in range(0, 100, 10) if i < n
        ],
        "head_height_per10": [
            float(np.nanmean(heights[i : i + 10])) for i in range(0, 100, 10) if i < n
        ],
        # Over the whole episode length: after a fall, not upright and not moving.
        "upright_frac": float(np.sum(np.asarray(heights) > UPRIGHT_HEAD_HEIGHT)) / steps,
        "forward_speed": float(np.sum(vx)) / steps,  # NaN where the body has no CoM velocity
        "ac_norm_mean": float(np.mean(ac_norms)),
        "ac_norm_max": float(np.max(ac_norms)),
        "gains": [float(g) for g in session.perturbation.state(0).gains],
        "steps_per_s": n / wall,
        "events": list(last.events),
    }


def summarise(episodes: list[dict]) -> dict:
    falls, n = sum(e["fell"] for e in episodes), len(episodes)
    lo, hi = binomial_ci(falls, n)
    fall_steps = [e["fall_step"] for e in episodes if e["fell"]]
    return {
        "episodes": n,
        "falls": falls,
        "fall_rate": falls / n,
        "fall_ci95": [lo, hi],
        "reward_per_step": float(np.mean([e["reward_per_step"] for e in episodes])),
        "fall_step_median": float(np.median(fall_steps)) if fall_steps else None,
        "fall_steps": fall_steps,
        "latent_error": float(np.mean([e["latent_error"] for e in episodes])),
        "upright_frac": float(np.mean([e["upright_frac"] for e in episodes])),
        "forward_speed": float(np.mean([e["forward_speed"] for e in episodes])),
        "ac_norm_max": float(np.max([e["ac_norm_max"] for e in episodes])),
        "steps_per_s": float(np.mean([e["steps_per_s"] for e in episodes])),
    }


def cmd_episodes(args) -> int:
    base = load_scene(args.scene, args.overrides)
    if args.checkpoint:
        base = base.replace("agent", checkpoint=args.checkpoint)
    if args.swap:  # two actuators exchanged while the perturbation is ON
        base = base.replace("perturbation", swap=tuple(args.swap.split(",")))
    seeds = parse_seeds(args.seeds)
    results = {
        "git_commit": git_commit(),
        "scene": base.name,
        "seeds": seeds,
        "overrides": args.overrides,
        "checkpoint": base.agent.checkpoint,
        "swap": args.swap,
        "variants": {},
    }
    for label in split_conditions(args.variants):
        episodes = [run_episode(base, label, s) for s in seeds]
        summary = summarise(episodes)
        results["variants"][label] = {"summary": summary, "episodes": episodes}
        lo, hi = summary["fall_ci95"]
        print(
            f"{label:40s} falls {summary['falls']:2d}/{summary['episodes']} "
            f"[{lo:.2f}, {hi:.2f}]  reward/step {summary['reward_per_step']:.3f}  "
            f"upright {summary['upright_frac']:.3f}  v_x {summary['forward_speed']:.3f} m/s  "
            f"median fall step {summary['fall_step_median']}  latent err "
            f"{summary['latent_error']:.4g}  max|ac| {summary['ac_norm_max']:.2f}  "
            f"{summary['steps_per_s']:.0f} steps/s",
            flush=True,
        )
    labels = list(results["variants"])
    for label in labels[1:]:  # paired by seed against the first variant
        paired = paired_falls(
            results["variants"][labels[0]]["episodes"], results["variants"][label]["episodes"]
        )
        results["variants"][label]["paired_vs_" + labels[0]] = paired
        print(
            f"{label} vs {labels[0]}: {paired['only_first_fell']} seeds only {labels[0]} fell, "
            f"{paired['only_second_fell']} only {label}; exact sign test p = "
            f"{paired['p_value']:.3g}"
        )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    return 0


def paired_falls(first: list[dict], second: list[dict]) -> dict:
    """Same seeds, two controllers: discordant pairs and McNemar's exact (sign) test."""
    from scipy import stats

    b = sum(a["fell"] and not c["fell"] for a, c in zip(first, second))
    c = sum(c["fell"] and not a["fell"] for a, c in zip(first, second))
    p = stats.binomtest(b, b + c, 0.5).pvalue if b + c else 1.0
    return {"only_first_fell": int(b), "only_second_fell": int(c), "p_value": float(p)}


def run_long(scene: Scene, condition: str, seed: int, steps: int) -> dict:
    """One Session over `steps` agent steps of the scene's ON/OFF schedule, many episodes, through
    `run` (the episode-end rule of every run: the controller keeps what it learned)."""
    session = condition_session(scene, condition, seed)
    stats = {
        p: {"steps": 0, "reward": 0.0, "falls": 0, "episodes": 0, "speed": 0.0, "upright": 0}
        for p in ("on", "off")
    }
    ac_off_end: list[float] = []
    last = {"period": None, "ac": 0.0, "ac_max": 0.0}

    def count(r) -> None:
        period = "on" if r.perturbation_on else "off"
        if last["period"] == "off" and period == "on":
            ac_off_end.append(last["ac"])
        st = stats[period]
        st["steps"] += 1
        st["reward"] += r.reward
        st["speed"] += r.task.get("forward_speed", np.nan)
        st["upright"] += int(r.task.get("head_height", np.nan) > UPRIGHT_HEAD_HEIGHT)
        st["falls"] += int(r.done and (r.task.get("fell", False) or "diverged" in r.events))
        st["episodes"] += int(r.done)
        last["period"], last["ac"] = period, float(np.linalg.norm(r.ac))
        last["ac_max"] = max(last["ac_max"], float(np.abs(r.ac).max()))

    t0 = time.perf_counter()
    run(session, steps, [count])
    out = {"seed": seed, "wall_s": time.perf_counter() - t0}
    for p, st in stats.items():
        out[f"falls_{p}"] = st["falls"]
        out[f"steps_{p}"] = st["steps"]
        out[f"episodes_{p}"] = st["episodes"]
        out[f"reward_per_step_{p}"] = st["reward"] / max(st["steps"], 1)
        out[f"forward_speed_{p}"] = st["speed"] / max(st["steps"], 1)  # CoM v_x (NaN: none)
        out[f"upright_frac_{p}"] = st["upright"] / max(st["steps"], 1)  # head above 1 m
    # an episode still running at the end counts as one (not fallen)
    out["falls"] = stats["on"]["falls"] + stats["off"]["falls"]
    out["episodes"] = stats["on"]["episodes"] + stats["off"]["episodes"] + 1
    out["ac_abs_max"] = last["ac_max"]
    out["resets"] = session.resets
    out["ac_norm_at_off_ends"] = ac_off_end
    return out


def rate_ratio(
    first: list[dict],
    second: list[dict],
    count: str = "falls",
    per: str = "episodes",
    n_resamples: int = 10000,
    seed: int = 0,
) -> dict:
    """Seeds as the unit: the second's summed rate (`count` / `per` over all seeds) over the
    first's, and a bootstrap interval that resamples seeds (the pair of runs). The default is
    the fall share, falls per episode; `falls_on` per `steps_on` is the fall rate while ON."""
    f = np.array([[r[count], r[per]] for r in first], dtype=float)
    g = np.array([[r[count], r[per]] for r in second], dtype=float)

    def ratio(i):
        a, b = f[i].sum(0), g[i].sum(0)
        return (b[0] / b[1]) / (a[0] / a[1]) if a[0] else float("nan")

    rng = np.random.default_rng(seed)
    n = len(f)
    boot = np.array([ratio(rng.integers(n, size=n)) for _ in range(n_resamples)])
    lo, hi = np.nanquantile(boot, [0.025, 0.975])
    return {"ratio": float(ratio(np.arange(n))), "ci95": [float(lo), float(hi)]}


def normalised_on_reward(none: list[dict], other: list[dict]) -> dict:
    """Per seed, the variant's ON reward per step with that seed's No Adaptation ON -> 0 and
    OFF -> 1 (paper section 5.3); the median over seeds and a seed-bootstrap interval."""
    values = [
        normalise_reward(o["reward_per_step_on"], n["reward_per_step_on"], n["reward_per_step_off"])
        for n, o in zip(none, other, strict=True)
    ]
    median, lo, hi = seed_bootstrap([[v] for v in values], stages=2)
    return {"per_seed": values, "median": median, "ci95": [lo, hi]}


def print_variant(label: str, runs: list[dict]) -> None:
    """One variant's seeds: totals, then a line per seed."""
    keys = ("falls_on", "falls_off", "falls", "episodes", "steps_on", "steps_off")
    tot = {k: sum(r[k] for r in runs) for k in keys}
    mean = {
        k: float(np.mean([r.get(k, np.nan) for r in runs]))
        for k in ("reward_per_step_on", "reward_per_step_off", "forward_speed_on",
                  "forward_speed_off")
    }  # fmt: skip
    ac = [a for r in runs for a in r["ac_norm_at_off_ends"]]
    print(
        f"{label:40s} falls {tot['falls']}/{tot['episodes']} episodes (ON {tot['falls_on']} "
        f"in {tot['steps_on']} steps, OFF {tot['falls_off']} in {tot['steps_off']})  "
        f"reward/step ON {mean['reward_per_step_on']:.3f} OFF "
        f"{mean['reward_per_step_off']:.3f}  v_x ON {mean['forward_speed_on']:.2f} OFF "
        f"{mean['forward_speed_off']:.2f} m/s  max|ac_i| "
        f"{max(r['ac_abs_max'] for r in runs):.2f}  guard events "
        f"{sum(r['resets'] for r in runs)}  |ac| at OFF ends {np.round(ac, 2).tolist()}",
        flush=True,
    )
    for r in runs:
        print(
            f"  seed {r['seed']}: falls {r['falls']}/{r['episodes']} (ON {r['falls_on']})  "
            f"reward/step ON {r['reward_per_step_on']:.3f} OFF {r['reward_per_step_off']:.3f}  "
            f"max|ac_i| {r['ac_abs_max']:.2f}  resets {r['resets']}  ({r['wall_s']:.0f} s)",
            flush=True,
        )


def compare_to_none(results: dict) -> None:
    """With `none` the first variant: every other's fall share, ON fall rate, ON reward per step
    and normalised ON reward against it, seeds as the unit (added to `results` and printed)."""
    variants = results["variants"]
    labels = list(variants)
    if not labels or labels[0] != "none":
        return
    for label in labels[1:]:
        share = rate_ratio(variants["none"], variants[label])
        results[f"fall_share_ratio_{label}_vs_none"] = share
        line = (
            f"{label} vs none (seed bootstrap): fall share ratio {share['ratio']:.3f} "
            f"[{share['ci95'][0]:.3f}, {share['ci95'][1]:.3f}]"
        )
        if all("steps_on" in r for r in variants["none"] + variants[label]):
            on = rate_ratio(variants["none"], variants[label], "falls_on", "steps_on")
            norm = normalised_on_reward(variants["none"], variants[label])

            def totals(runs):  # the ON reward summed, as a count for the ratio of rates
                return [{**r, "reward_on": r["reward_per_step_on"] * r["steps_on"]} for r in runs]

            reward = rate_ratio(totals(variants["none"]), totals(variants[label]), "reward_on",
                                "steps_on")  # fmt: skip
            results[f"on_fall_rate_ratio_{label}_vs_none"] = on
            results[f"on_reward_ratio_{label}_vs_none"] = reward
            results[f"normalised_on_reward_{label}"] = norm
            line += (
                f"; ON fall rate ratio {on['ratio']:.3f} [{on['ci95'][0]:.3f}, "
                f"{on['ci95'][1]:.3f}]; ON reward ratio {reward['ratio']:.3f} "
                f"[{reward['ci95'][0]:.3f}, {reward['ci95'][1]:.3f}]; normalised ON reward "
                f"{norm['median']:.3f} [{norm['ci95'][0]:.3f}, {norm['ci95'][1]:.3f}]"
            )
        print(line, flush=True)


def plot_long(results: dict, path: Path) -> None:
    """Per variant, one dot per seed: falls per 1,000 agent steps while ON and OFF, and the task
    reward per agent step while ON and OFF (the walk reward on the walk scenes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = results["variants"]
    labels = list(variants)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    panels = (("falls per 1,000 agent steps", lambda r, p: 1e3 * r[f"falls_{p}"] / max(r[f"steps_{p}"], 1)),
              ("task reward per agent step", lambda r, p: r[f"reward_per_step_{p}"]))  # fmt: skip
    rng = np.random.default_rng(0)
    for ax, (ylabel, value) in zip(axes, panels, strict=True):
        for offset, period, color in ((-0.17, "on", "tab:red"), (0.17, "off", "tab:blue")):
            for i, label in enumerate(labels):
                v = np.array([value(r, period) for r in variants[label]])
                x = i + offset + rng.uniform(-0.05, 0.05, len(v))
                ax.scatter(x, v, s=22, color=color, alpha=0.8,
                           label=f"perturbation {period.upper()}" if i == 0 else None)  # fmt: skip
                ax.hlines(np.mean(v), i + offset - 0.12, i + offset + 0.12, color=color, lw=2)
        ax.set_xticks(range(len(labels)), labels)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(loc="best", fontsize=9)
    n = len(next(iter(variants.values()))) if variants else 0
    overrides = " ".join(results.get("overrides") or [])
    model = results.get("world_model")
    fig.suptitle(
        f"{results['scene']}: {n} seeds, {results['steps']} agent steps each (dots: seeds, "
        "bars: means)"
        + (f"; F = {Path(model).name}" if model else "")
        + (f"\n{overrides}" if overrides else ""),
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_results(results: dict, out: Path | None) -> None:
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=1) + "\n")


def cmd_long(args) -> int:
    base = load_scene(args.scene, args.overrides)
    if args.checkpoint:
        base = base.replace("agent", checkpoint=args.checkpoint)
    results = {"scene": base.name, "steps": args.steps, "overrides": args.overrides,
               "world_model": base.agent.world_model or base.agent.checkpoint,
               "variants": {}}  # fmt: skip
    for label in split_conditions(args.variants):
        runs = [run_long(base, label, s, args.steps) for s in parse_seeds(args.seeds)]
        results["variants"][label] = runs
        print_variant(label, runs)
    finish_long(results, args.out, args.figure)
    return 0


def finish_long(results: dict, out: Path | None, figure: Path | None) -> None:
    """The comparisons to none (printed), then the JSON and the figure if asked for."""
    compare_to_none(results)
    write_results(results, out)
    if figure:
        plot_long(results, figure)


F_FREE = ("none", "oracle")
"""Conditions whose actions never read the world model: their results hold for any F."""


def combine(parts: list[dict], names: list[str], keep: list[str] | None = None) -> dict:
    """`long` results of the same scene, steps and overrides on different seeds, as one (only
    the variants in `keep`, if given). A name may end in `:VARIANTS` (comma-separated): only
    those are taken from that file. Variants that read F must all come from one world model
    (`none` and `oracle` do not read it)."""
    for part, name in zip(parts, names, strict=True):
        if not isinstance(part, dict) or not isinstance(part.get("variants"), dict):
            raise TypeError(f"{name}: not a results file of `long --out` (no variants)")
    first = parts[0]
    results = {k: first.get(k) for k in ("scene", "steps", "overrides")}
    results["variants"] = {}
    models: dict[str, set] = {}
    for part, name in zip(parts, names, strict=True):
        for key in ("scene", "steps", "overrides"):
            if part.get(key) != first.get(key):
                raise ValueError(
                    f"{name}: {key} {part.get(key)!r} differs from {names[0]}'s "
                    f"{first.get(key)!r}; accepted: results of one scene, steps and overrides"
                )
        only = part.get("_only")
        for label, runs in part["variants"].items():
            if (keep and label not in keep) or (only and label not in only):
                continue
            if label.split("[")[0] not in F_FREE:
                models.setdefault(str(part.get("world_model")), set()).add(f"{name}: {label}")
            merged = results["variants"].setdefault(label, [])
            seen = {r["seed"] for r in merged}
            twice = sorted(seen & {r["seed"] for r in runs})
            if twice:
                raise ValueError(f"{name}: {label} seeds {twice} are in an earlier file too")
            merged += runs
    if len(models) > 1:
        raise ValueError(
            f"variants that read F come from different world models {sorted(models)}: "
            f"{ {m: sorted(v) for m, v in models.items()} }; accepted: one world model (take "
            "variants from a file with FILE:VARIANTS)"
        )
    results["world_model"] = next(iter(models)) if models else first.get("world_model")
    wanted = set(keep or ()) | {v for part in parts for v in part.get("_only") or ()}
    unknown = sorted(wanted - set(results["variants"]))
    if unknown:
        found = sorted({label for part in parts for label in part["variants"]})
        raise ValueError(f"variants {', '.join(unknown)}: not in the files; they hold {found}")
    for runs in results["variants"].values():
        runs.sort(key=lambda r: r["seed"])  # none and the others pair up seed by seed
    labels = list(results["variants"])
    counts = {label: sorted(r["seed"] for r in results["variants"][label]) for label in labels}
    if "none" in counts:
        missing = {k: v for k, v in counts.items() if v != counts["none"]}
        if missing:
            raise ValueError(
                f"seeds differ from none's {counts['none']}: {missing}; accepted: every "
                "variant compared to none on the same seeds (drop one with --variants)"
            )
    return results


def _read_part(spec: str) -> dict:
    """`FILE` or `FILE:VARIANTS`: the results file, with the variants to take from it."""
    path, _, only = spec.partition(":") if not Path(spec).exists() else (spec, "", "")
    part = json.loads(Path(path).read_text())
    if only and isinstance(part, dict):
        part["_only"] = split_conditions(only)
    return part


def cmd_combine(args) -> int:
    """`long` results from several files (seeds run apart) reported as one."""
    try:
        parts = [_read_part(f) for f in args.files]
        keep = split_conditions(args.variants) if args.variants else None
        results = combine(parts, args.files, keep)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"combine: {exc}", file=sys.stderr)
        return 2
    for label, runs in results["variants"].items():
        print_variant(label, runs)
    finish_long(results, args.out, args.figure)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m rwm_lab.studies.humanoid` = `rwm-lab humanoid` (episodes, long, models,
    combine)."""
    from rwm_lab.studies.options import alias

    return alias("humanoid", argv)


if __name__ == "__main__":
    sys.exit(main())
