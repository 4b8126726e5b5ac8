"""Measurements for the humanoid scenes: falls and stand reward per controller, through the
Session, so that the lab reproduces every number.

    python -m rwm_lab.studies.humanoid episodes --variants none,rwm,jacobian --seeds 0-19
    python -m rwm_lab.studies.humanoid long --variants none,rwm --seeds 0-2 --steps 5000
    python -m rwm_lab.studies.humanoid models --checkpoints A.safetensors,B.safetensors

`episodes`: one Session per seed (the scene's perturbation, the seed's gains and initial state),
run until its first episode ends (500 agent steps or a fall); the same seed meets the same
perturbation under every controller. A variant is a condition of `rwm_lab.sim.conditions`,
optionally with controller fields: `rwm[key=value;key=value]`. `--swap A,B` exchanges two
actuators while the perturbation is ON (the scene's `perturbation.swap`).
`long`: one Session per seed over the scene's ON/OFF schedule (many episodes; the controller is
never reset): falls and reward in ON and OFF periods, |a_c| at the end of each OFF period.
`models`: the world models' k-step prediction errors on fresh held-out rollouts, and their latent
error with and without the scene's perturbation (how visible the perturbation is to F).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.world_models import load_world_model
from rwm_lab.config.process import configure_process
from rwm_lab.config.scene import Scene, load_scene
from rwm_lab.core.metrics import binomial_ci
from rwm_lab.envs.registry import build_env
from rwm_lab.sim.conditions import CONDITIONS, condition_session, split_conditions
from rwm_lab.sim.run import run
from rwm_lab.sim.run import run_episode as run_episode_records
from rwm_lab.sim.session import Session
from rwm_lab.training.fit_world_model import collect_rollouts, validate
from rwm_lab.training.runfolder import git_commit


def parse_seeds(text: str) -> list[int]:
    """'0-19' or '1,2,5' or '0-4,10'."""
    seeds = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        seeds += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return seeds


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
    stats = {p: {"steps": 0, "reward": 0.0, "falls": 0, "episodes": 0} for p in ("on", "off")}
    ac_off_end: list[float] = []
    last = {"period": None, "ac": 0.0, "ac_max": 0.0}

    def count(r) -> None:
        period = "on" if r.perturbation_on else "off"
        if last["period"] == "off" and period == "on":
            ac_off_end.append(last["ac"])
        st = stats[period]
        st["steps"] += 1
        st["reward"] += r.reward
        st["falls"] += int(r.done and (r.task.get("fell", False) or "diverged" in r.events))
        st["episodes"] += int(r.done)
        last["period"], last["ac"] = period, float(np.linalg.norm(r.ac))
        last["ac_max"] = max(last["ac_max"], float(np.abs(r.ac).max()))

    t0 = time.perf_counter()
    run(session, steps, [count])
    out = {"seed": seed, "wall_s": time.perf_counter() - t0}
    for p, st in stats.items():
        out[f"falls_{p}"] = st["falls"]
        out[f"episodes_{p}"] = st["episodes"]
        out[f"reward_per_step_{p}"] = st["reward"] / max(st["steps"], 1)
    # an episode still running at the end counts as one (not fallen)
    out["falls"] = stats["on"]["falls"] + stats["off"]["falls"]
    out["episodes"] = stats["on"]["episodes"] + stats["off"]["episodes"] + 1
    out["ac_abs_max"] = last["ac_max"]
    out["resets"] = session.resets
    out["ac_norm_at_off_ends"] = ac_off_end
    return out


def fall_share_ratio(
    first: list[dict], second: list[dict], n_resamples: int = 10000, seed: int = 0
) -> dict:
    """Seeds as the unit: the second's summed fall share (falls / episodes over all seeds)
    over the first's, and a bootstrap interval that resamples seeds (the pair of runs)."""
    f = np.array([[r["falls"], r["episodes"]] for r in first], dtype=float)
    g = np.array([[r["falls"], r["episodes"]] for r in second], dtype=float)

    def ratio(i):
        a, b = f[i].sum(0), g[i].sum(0)
        return (b[0] / b[1]) / (a[0] / a[1]) if a[0] else float("nan")

    rng = np.random.default_rng(seed)
    n = len(f)
    boot = np.array([ratio(rng.integers(n, size=n)) for _ in range(n_resamples)])
    lo, hi = np.nanquantile(boot, [0.025, 0.975])
    return {"ratio": float(ratio(np.arange(n))), "ci95": [float(lo), float(hi)]}


def cmd_long(args) -> int:
    base = load_scene(args.scene, args.overrides)
    if args.checkpoint:
        base = base.replace("agent", checkpoint=args.checkpoint)
    results = {"scene": base.name, "steps": args.steps, "variants": {}}
    for label in split_conditions(args.variants):
        runs = [run_long(base, label, s, args.steps) for s in parse_seeds(args.seeds)]
        results["variants"][label] = runs
        tot = {k: sum(r[k] for r in runs) for k in ("falls_on", "falls_off", "falls", "episodes")}
        rew = {
            k: float(np.mean([r[k] for r in runs]))
            for k in ("reward_per_step_on", "reward_per_step_off")
        }
        ac = [a for r in runs for a in r["ac_norm_at_off_ends"]]
        print(
            f"{label:40s} falls {tot['falls']}/{tot['episodes']} episodes (ON {tot['falls_on']} "
            f"OFF {tot['falls_off']})  reward/step ON {rew['reward_per_step_on']:.3f} OFF "
            f"{rew['reward_per_step_off']:.3f}  max|ac_i| "
            f"{max(r['ac_abs_max'] for r in runs):.2f}  guard events "
            f"{sum(r['resets'] for r in runs)}  |ac| at OFF ends {np.round(ac, 2).tolist()}",
            flush=True,
        )
        for r in runs:
            print(
                f"  seed {r['seed']}: falls {r['falls']}/{r['episodes']}  max|ac_i| "
                f"{r['ac_abs_max']:.2f}  resets {r['resets']}  ({r['wall_s']:.0f} s)",
                flush=True,
            )
    labels = list(results["variants"])
    if labels and labels[0] == "none":
        for label in labels[1:]:
            res = fall_share_ratio(results["variants"]["none"], results["variants"][label])
            results[f"fall_share_ratio_{label}_vs_none"] = res
            print(
                f"{label} vs none: fall share ratio {res['ratio']:.3f} "
                f"[{res['ci95'][0]:.3f}, {res['ci95'][1]:.3f}] (seed bootstrap)",
                flush=True,
            )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    return 0


def cmd_models(args) -> int:
    """F's accuracy on fresh held-out rollouts and the perturbation's visibility in the latent."""
    scene = load_scene(args.scene, args.overrides)
    env = build_env(scene, 12345)
    controller = compute_standing_lqr(env)
    data = collect_rollouts(
        env, controller, args.steps, (0.0, 0.05, 0.1, 0.2, 0.3), (0.0, 0.9), seed=777
    )
    out = {}
    for ckpt in args.checkpoints.split(","):
        model, meta = load_world_model(ckpt)
        row = validate(model, data, 3)
        # Latent error with the scene's perturbation vs without, No Adaptation, first 100 steps.
        for mode in ("off", "scene"):
            s = scene.replace("agent", checkpoint=ckpt)
            errs = []
            for seed in parse_seeds(args.seeds):
                session = Session(s, controller="none", perturbation=mode, seed=seed)
                errs += [r.latent_error for r in run_episode_records(session, 100)]
            row[f"latent_error_{mode}"] = float(np.mean(errs))
        row["perturbation_snr"] = row["latent_error_scene"] / row["latent_error_off"]
        out[ckpt] = {"kind": meta["kind"], **row}
        print(ckpt, json.dumps(out[ckpt]), flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m rwm_lab.studies.humanoid", description=__doc__.split("\n\n")[0]
    )
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("episodes", help="falls and reward per controller variant")
    e.add_argument(
        "--variants",
        default="none,rwm,jacobian",
        help=f"comma-separated conditions: {', '.join(CONDITIONS)} (optionally "
        "name[key=value;...])",
    )
    e.add_argument("--swap", default="", help="two actuator names exchanged while ON")
    g = sub.add_parser("long", help="one long Session per seed over the ON/OFF schedule")
    g.add_argument("--variants", default="none,rwm,jacobian", help="as for `episodes`")
    g.add_argument("--steps", type=int, default=5000, help="agent steps per seed")
    m = sub.add_parser("models", help="world-model accuracy and perturbation visibility")
    m.add_argument("--checkpoints", required=True, help="comma-separated world-model files")
    m.add_argument("--steps", type=int, default=10_000, help="agent steps of held-out rollouts")
    for q in (e, g, m):
        q.add_argument("--scene", default="humanoid-stand", help="scene name or path")
        q.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            help="scene override section.key=value (repeatable)",
        )
        q.add_argument("--seeds", default="0-19", help="e.g. 0-19 or 100-129")
        q.add_argument("--out", type=Path, default=None, help="JSON results file")
    for q in (e, g):
        q.add_argument("--checkpoint", default="", help="world model (default: the scene's)")
    return p


def main(argv: list[str] | None = None) -> int:
    configure_process()
    args = parser().parse_args(argv)
    return {"episodes": cmd_episodes, "long": cmd_long, "models": cmd_models}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
