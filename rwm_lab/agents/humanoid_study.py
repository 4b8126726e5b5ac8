"""Measurements for humanoid-stand (issue 5): falls and stand reward per controller, through the
Session, so that the lab reproduces every number.

    python -m rwm_lab.agents.humanoid_study episodes --variants none,rwm,jacobian --seeds 0-19
    python -m rwm_lab.agents.humanoid_study long --variants none,rwm --seeds 0-2 --steps 5000
    python -m rwm_lab.agents.humanoid_study models --checkpoints A.safetensors,B.safetensors

`episodes`: one Session per seed (the scene's perturbation, the seed's gains and initial state),
run until its first episode ends (500 agent steps or a fall); the same seed meets the same
perturbation under every controller. A variant is a registered name (`VARIANTS`) or
`rwm[key=value;key=value]` with controller fields. `--swap A,B` exchanges two actuators while the
perturbation is ON (applied around `env.step`: perturb.py has no swap yet).
`long`: one Session per seed over the scene's ON/OFF schedule (many episodes; the controller is
never reset): falls and reward in ON and OFF periods, |a_c| at the end of each OFF period.
`models`: the world models' k-step prediction errors on fresh held-out rollouts, and their latent
error with and without the scene's perturbation (how visible the perturbation is to F).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import torch

from rwm_lab.loop import Session
from rwm_lab.metrics import binomial_ci
from rwm_lab.scene import Scene, load_scene

# The rwm-* settings are plain-gradient ones (the paper's update): precondition "none", whatever
# the scene says.
VARIANTS: dict[str, tuple[str, dict]] = {
    "none": ("none", {}),
    "rwm": ("rwm", {}),  # the scene's controller settings
    "jacobian": ("jacobian", {}),
    "jacobian-prop": ("jacobian", {"jacobian_mode": "proportional"}),
    "rwm-paper": ("rwm", {"hidden": (512, 512), "lr": 3e-4, "optimizer": "adam", "horizon": 1,
                          "leak": 0.0, "precondition": "none"}),
    "rwm-paper-h3": ("rwm", {"hidden": (512, 512), "lr": 3e-4, "optimizer": "adam",
                             "horizon": 3, "leak": 0.0, "precondition": "none"}),
    "rwm-adam-1e-3": ("rwm", {"hidden": (512, 512), "lr": 1e-3, "optimizer": "adam",
                              "horizon": 1, "leak": 0.0, "precondition": "none"}),
    "rwm-sgd": ("rwm", {"hidden": (64, 64), "lr": 0.3, "optimizer": "sgd", "horizon": 1,
                        "leak": 0.03, "precondition": "none"}),
}


def parse_variant(text: str) -> tuple[str, str, dict]:
    """'name' or 'name[key=value;...]' -> (label, controller, controller-field overrides)."""
    name, _, rest = text.partition("[")
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; accepted: {', '.join(VARIANTS)} "
                         "(optionally with [key=value;...])")
    controller, fields = VARIANTS[name][0], dict(VARIANTS[name][1])
    if rest:
        if not rest.endswith("]"):
            raise ValueError(f"variant {text!r}: accepted form name[key=value;key=value]")
        for item in rest[:-1].split(";"):
            key, _, value = item.partition("=")
            v = tomllib.loads(f"v = {value}")["v"]
            fields[key.strip()] = tuple(v) if isinstance(v, list) else v
    return text, controller, fields


def split_variants(text: str) -> list[str]:
    """Comma-separated variants; commas inside [...] belong to the variant."""
    return [v for v in re.split(r",(?![^\[]*\])", text) if v]


def parse_seeds(text: str) -> list[int]:
    """'0-19' or '1,2,5' or '0-4,10'."""
    seeds = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        seeds += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return seeds


UPRIGHT_HEAD_HEIGHT = 1.0
"""A step counts as upright while the head is above this (m), as in the walk trainer's eval."""

STUDY_KEYS = ("grad_clip",)
"""Variant keys the study applies itself (proposals for rwm.py, emulated here): `grad_clip`
scales RWM's g = dL/da0 down to at most this norm before the controller's update."""


def _clip_grad(session: Session, max_norm: float) -> None:
    """Emulate a proposed `RWMController` option: ||g|| <= max_norm before each update."""
    controller = session.controller
    update = controller.update

    def clipped(tr):
        if tr.grad is not None:
            norm = float(tr.grad.norm())
            if norm > max_norm:
                tr = dataclasses.replace(tr, grad=tr.grad * (max_norm / norm))
        update(tr)

    controller.update = clipped


def _swap_env(session: Session, pair: tuple[int, int]) -> None:
    """Exchange two actuators' effective actions while the perturbation is ON."""
    env, step = session.env, session.env.step
    i, j = pair

    def swapped(action):
        if session.perturbation.state(session.step_count).on:
            action = np.array(action, dtype=np.float64)
            action[[i, j]] = action[[j, i]]
        return step(action)

    env.step = swapped


def run_episode(scene: Scene, controller: str, seed: int,
                swap: tuple[int, int] | None = None, grad_clip: float = 0.0) -> dict:
    """One Session's first episode; what it measured."""
    session = Session(scene, controller=controller, seed=seed)
    if swap is not None:
        _swap_env(session, swap)
    if grad_clip > 0:
        _clip_grad(session, grad_clip)
    steps = session.env.episode_steps
    rewards, heights, errors, ac_norms, on, vx = [], [], [], [], [], []
    physics = getattr(session.env, "physics", None)
    com_velocity = getattr(physics, "center_of_mass_velocity", None)  # the humanoid's
    t0 = time.perf_counter()
    events: tuple[str, ...] = ()
    while True:
        r = session.step()
        rewards.append(r.reward)
        heights.append(r.task.get("head_height", np.nan))
        errors.append(r.latent_error)
        ac_norms.append(float(np.linalg.norm(r.ac)))
        on.append(r.perturbation_on)
        vx.append(float(com_velocity()[0]) if com_velocity is not None else np.nan)
        if r.done or len(rewards) >= steps:
            events = r.events
            fell = bool(r.task.get("fell", False)) or "diverged" in events
            break
    wall = time.perf_counter() - t0
    n = len(rewards)
    return {
        "seed": seed, "fell": fell, "steps": n, "fall_step": n - 1 if fell else -1,
        "return": float(np.sum(rewards)),
        "reward_per_step": float(np.sum(rewards)) / steps,  # a fall scores 0 for the rest
        "reward_while_up": float(np.mean(rewards)),
        "min_head_height": float(np.nanmin(heights)),
        "latent_error": float(np.nanmean(errors)),
        "latent_error_first20": float(np.nanmean(errors[:20])),
        "latent_error_per10": [float(np.nanmean(errors[i: i + 10])) for i in range(0, 100, 10)
                               if i < n],
        "head_height_per10": [float(np.nanmean(heights[i: i + 10])) for i in range(0, 100, 10)
                              if i < n],
        # Over the whole episode length: after a fall, not upright and not moving.
        "upright_frac": float(np.sum(np.asarray(heights) > UPRIGHT_HEAD_HEIGHT)) / steps,
        "forward_speed": float(np.sum(vx)) / steps,  # NaN where the body has no CoM velocity
        "ac_norm_mean": float(np.mean(ac_norms)),
        "ac_norm_max": float(np.max(ac_norms)),
        "gains": [float(g) for g in session.perturbation.state(0).gains],
        "steps_per_s": n / wall, "events": list(events),
    }


def summarise(episodes: list[dict]) -> dict:
    falls, n = sum(e["fell"] for e in episodes), len(episodes)
    lo, hi = binomial_ci(falls, n)
    fall_steps = [e["fall_step"] for e in episodes if e["fell"]]
    return {
        "episodes": n, "falls": falls, "fall_rate": falls / n, "fall_ci95": [lo, hi],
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
    swap = None
    if args.swap:
        names = args.swap.split(",")
        from rwm_lab.envs.dmc import DMCEnv

        actuators = DMCEnv(base.env.domain, base.env.task, obs_mode="state").actuator_names
        swap = tuple(actuators.index(n) for n in names)
    seeds = parse_seeds(args.seeds)
    from rwm_lab.agents.fit_world_model import _git_commit

    results = {"git_commit": _git_commit(), "scene": base.name, "seeds": seeds,
               "overrides": args.overrides,
               "checkpoint": base.agent.checkpoint, "swap": args.swap, "variants": {}}
    for text in split_variants(args.variants):
        label, controller, fields = parse_variant(text)
        study = {k: fields.pop(k) for k in STUDY_KEYS if k in fields}
        scene = base.replace("controller", **fields) if fields else base
        episodes = [run_episode(scene, controller, s, swap, **study) for s in seeds]
        summary = summarise(episodes)
        results["variants"][label] = {"summary": summary, "episodes": episodes}
        lo, hi = summary["fall_ci95"]
        print(f"{label:40s} falls {summary['falls']:2d}/{summary['episodes']} "
              f"[{lo:.2f}, {hi:.2f}]  reward/step {summary['reward_per_step']:.3f}  "
              f"upright {summary['upright_frac']:.3f}  v_x {summary['forward_speed']:.3f} m/s  "
              f"median fall step {summary['fall_step_median']}  latent err "
              f"{summary['latent_error']:.4g}  max|ac| {summary['ac_norm_max']:.2f}  "
              f"{summary['steps_per_s']:.0f} steps/s", flush=True)
    labels = list(results["variants"])
    for label in labels[1:]:  # paired by seed against the first variant
        paired = paired_falls(results["variants"][labels[0]]["episodes"],
                              results["variants"][label]["episodes"])
        results["variants"][label]["paired_vs_" + labels[0]] = paired
        print(f"{label} vs {labels[0]}: {paired['only_first_fell']} seeds only {labels[0]} fell, "
              f"{paired['only_second_fell']} only {label}; exact sign test p = "
              f"{paired['p_value']:.3g}")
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


def run_long(scene: Scene, controller: str, seed: int, steps: int,
             grad_clip: float = 0.0) -> dict:
    """One Session over `steps` agent steps of the scene's ON/OFF schedule, many episodes: the
    controller keeps what it learned across episodes and periods (drift, after-effects)."""
    session = Session(scene, controller=controller, seed=seed)
    if grad_clip > 0:
        _clip_grad(session, grad_clip)
    stats = {p: {"steps": 0, "reward": 0.0, "falls": 0} for p in ("on", "off")}
    ac_off_end, prev, last_ac = [], None, 0.0
    for _ in range(steps):
        r = session.step()
        period = "on" if r.perturbation_on else "off"
        if prev == "off" and period == "on":
            ac_off_end.append(last_ac)
        st = stats[period]
        st["steps"] += 1
        st["reward"] += r.reward
        st["falls"] += int(r.done and (r.task.get("fell", False) or "diverged" in r.events))
        prev, last_ac = period, float(np.linalg.norm(r.ac))
    out = {"seed": seed}
    for p, st in stats.items():
        out[f"falls_{p}"] = st["falls"]
        out[f"reward_per_step_{p}"] = st["reward"] / max(st["steps"], 1)
    out["ac_norm_at_off_ends"] = ac_off_end
    return out


def cmd_long(args) -> int:
    base = load_scene(args.scene, args.overrides)
    if args.checkpoint:
        base = base.replace("agent", checkpoint=args.checkpoint)
    results = {"scene": base.name, "steps": args.steps, "variants": {}}
    for text in split_variants(args.variants):
        label, controller, fields = parse_variant(text)
        study = {k: fields.pop(k) for k in STUDY_KEYS if k in fields}
        scene = base.replace("controller", **fields) if fields else base
        runs = [run_long(scene, controller, s, args.steps, **study)
                for s in parse_seeds(args.seeds)]
        results["variants"][label] = runs
        tot = {k: sum(r[k] for r in runs) for k in ("falls_on", "falls_off")}
        rew = {k: float(np.mean([r[k] for r in runs]))
               for k in ("reward_per_step_on", "reward_per_step_off")}
        ac = [a for r in runs for a in r["ac_norm_at_off_ends"]]
        print(f"{label:40s} falls ON {tot['falls_on']} OFF {tot['falls_off']}  reward/step ON "
              f"{rew['reward_per_step_on']:.3f} OFF {rew['reward_per_step_off']:.3f}  |ac| at OFF "
              f"ends {np.round(ac, 2).tolist()}", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    return 0


def cmd_models(args) -> int:
    """F's accuracy on fresh held-out rollouts and the perturbation's visibility in the latent."""
    from rwm_lab.agents.fit_world_model import collect_rollouts, load_world_model, validate
    from rwm_lab.agents.lqr import compute_standing_lqr
    from rwm_lab.loop import build_env

    scene = load_scene(args.scene, args.overrides)
    env = build_env(scene, 12345)
    controller = compute_standing_lqr(env)
    data = collect_rollouts(env, controller, args.steps, (0.0, 0.05, 0.1, 0.2, 0.3), (0.0, 0.9),
                            seed=777)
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
                for _ in range(100):
                    r = session.step()
                    errs.append(r.latent_error)
                    if r.done:
                        break
            row[f"latent_error_{mode}"] = float(np.mean(errs))
        row["perturbation_snr"] = row["latent_error_scene"] / row["latent_error_off"]
        out[ckpt] = {"kind": meta["kind"], **row}
        print(ckpt, json.dumps(out[ckpt]), flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m rwm_lab.agents.humanoid_study",
                                description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("episodes", help="falls and reward per controller variant")
    e.add_argument("--variants", default="none,rwm,jacobian",
                   help=f"comma-separated; registered: {', '.join(VARIANTS)}")
    e.add_argument("--swap", default="", help="two actuator names exchanged while ON")
    g = sub.add_parser("long", help="one long Session per seed over the ON/OFF schedule")
    g.add_argument("--variants", default="none,rwm,jacobian", help="as for `episodes`")
    g.add_argument("--steps", type=int, default=5000, help="agent steps per seed")
    m = sub.add_parser("models", help="world-model accuracy and perturbation visibility")
    m.add_argument("--checkpoints", required=True, help="comma-separated world-model files")
    m.add_argument("--steps", type=int, default=10_000, help="agent steps of held-out rollouts")
    for q in (e, g, m):
        q.add_argument("--scene", default="humanoid-stand", help="scene name or path")
        q.add_argument("--set", dest="overrides", action="append", default=[],
                       help="scene override section.key=value (repeatable)")
        q.add_argument("--seeds", default="0-19", help="e.g. 0-19 or 100-129")
        q.add_argument("--out", type=Path, default=None, help="JSON results file")
    for q in (e, g):
        q.add_argument("--checkpoint", default="", help="world model (default: the scene's)")
    return p


def main(argv: list[str] | None = None) -> int:
    torch.set_num_threads(1)
    args = parser().parse_args(argv)
    return {"episodes": cmd_episodes, "long": cmd_long, "models": cmd_models}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
