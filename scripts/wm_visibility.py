"""How visible a weakened body is to world models, on held-out rollouts of a `--data` folder.

    .venv/bin/python scripts/wm_visibility.py DATA_DIR CKPT[,CKPT...] [--scene S] [--gains LO,HI]

The held-out episodes are the ones `rwm-lab train world-model --data DATA_DIR --no-collect`
validates on (whole episodes, the same split for the same --seed). For each world model:
`latent_error_nominal`, the mean over latent dims of (F(z_t, a_t) - z_{t+1})^2 on the recorded
steps (the error a controller sees on the unweakened body), and `latent_error_weakened`, the
same with z_{t+1} simulated from the recorded state with every actuator's action scaled by a
gain drawn from U[LO, HI] (the scene's step perturbation: 1 + p, p in [gain_low, gain_high]),
F still given the commanded action: the error at the onset of a perturbation, before any
correction. Their ratio is the perturbation's visibility to that F; `weakening_effect` is how
far the weakened next state is from the recorded one. Each as a mean and a median over all the
held-out steps and over the upright ones (root above --upright-root-z). `upright_error_at_gain_g`
is F's error when every actuator has the one gain g: where it is least is the strength of the
body that F predicts. Errors are in each F's own (whitened) latent: compare Fs by `nmse_1`,
the one-step error over that of predicting no change.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.world_models import load_world_model
from rwm_lab.config.scene import load_scene
from rwm_lab.envs.registry import build_env
from rwm_lab.training.fit_world_model import EpisodeStore, branch, split, validate

SWEEP = (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
"""Uniform gains at which F's upright error is also measured."""


def _gain_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}; accepted: LO,HI, two numbers") from None
    if not 0.0 <= lo <= hi:
        raise argparse.ArgumentTypeError(f"{text!r}; accepted: 0 <= LO <= HI")
    return lo, hi


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path, help="folder of `train world-model --data`")
    p.add_argument("checkpoints", help="comma-separated world-model files")
    p.add_argument("--scene", default="humanoid-walk-mppi")
    p.add_argument(
        "--gains", type=_gain_range, default=None, help="LO,HI (default: the scene's perturbation)"
    )
    p.add_argument("--seed", type=int, default=0, help="the fit's --seed (its split)")
    p.add_argument(
        "--upright-root-z", type=float, default=1.1, help="root height (m) of an upright step"
    )
    p.add_argument("--out", type=Path, default=None, help="JSON results")
    args = p.parse_args(argv)
    scene = load_scene(args.scene)
    gains = args.gains or (1 + scene.perturbation.gain_low, 1 + scene.perturbation.gain_high)
    env = build_env(scene, 0)
    controller = compute_standing_lqr(env)
    data = EpisodeStore(args.data).load()
    if data is None:
        print(f"{args.data}: no episodes", file=sys.stderr)
        return 2
    _, val = split(data, 0.1, args.seed)
    weak = branch(env, controller, val, 1, 1, 0.0, gains, args.seed)
    _, a_idx = val.starts(1)
    if len(weak.lengths) != len(a_idx):
        print("a weakened step diverged; accepted: none", file=sys.stderr)
        return 1
    out = {"data": str(args.data), "gains": gains, "validation_steps": int(val.lengths.sum()),
           "validation_episodes": len(val.lengths), "models": {}}  # fmt: skip
    swept = {g: branch(env, controller, val, 1, 1, 0.0, (g, g), args.seed) for g in SWEEP}
    f_idx, _ = val.starts(1)
    upright = val.states[f_idx, 2] > args.upright_root_z
    out["upright_steps"] = int(upright.sum())
    for ckpt in args.checkpoints.split(","):
        model, _ = load_world_model(ckpt)
        with torch.no_grad():
            z = model.encode(torch.from_numpy(val.features[f_idx]))
            z_next = model.encode(torch.from_numpy(val.features[f_idx + 1]))
            z_weak = model.encode(torch.from_numpy(weak.features[1::2]))
            z_hat = model.next(z, torch.from_numpy(val.actions[a_idx]))
        per_step = {
            "nominal": ((z_hat - z_next) ** 2).mean(1).numpy(),
            "weakened": ((z_hat - z_weak) ** 2).mean(1).numpy(),
            "weakening_effect": ((z_next - z_weak) ** 2).mean(1).numpy(),
        }
        row = {"nmse_1": validate(model, val, 1)["nmse_1"]}  # comparable across Fs
        for g in SWEEP:  # every actuator at one gain g: which strength does F predict best?
            with torch.no_grad():
                z_g = model.encode(torch.from_numpy(swept[g].features[1::2]))
            row[f"upright_error_at_gain_{g:g}"] = float(
                ((z_hat - z_g) ** 2).mean(1)[upright].mean()
            )
        for part, mask in (("all", np.ones_like(upright)), ("upright", upright)):
            for name, err in per_step.items():
                row[f"{part}_{name}_mean"] = float(err[mask].mean())
                row[f"{part}_{name}_median"] = float(np.median(err[mask]))
            row[f"{part}_visibility"] = row[f"{part}_weakened_mean"] / row[f"{part}_nominal_mean"]
        out["models"][ckpt] = row
        print(ckpt, json.dumps({k: round(v, 4) for k, v in row.items()}), flush=True)
    if args.out:
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
