"""How visible a weakened body is to world models, on held-out rollouts of a `--data` folder.

    .venv/bin/python scripts/wm_visibility.py DATA_DIR CKPT[,CKPT...] [--scene S] [--gains LO,HI]

The held-out episodes are the ones `rwm-lab train world-model --data DATA_DIR --no-collect`
validates on (whole episodes, the same split for the same --seed). For each world model:
`latent_error_nominal`, the mean over latent dims of (F(z_t, a_t) - z_{t+1})^2 on the recorded
steps (the error a controller sees on the unweakened body), and `latent_error_weakened`, the
same with z_{t+1} simulated from the recorded state with every actuator's action scaled by a
gain drawn from U[LO, HI] (the scene's step perturbation: 1 + p, p in [gain_low, gain_high]),
F still given the commanded action: the error at the onset of a perturbation, before any
correction. Their ratio is the perturbation's visibility to that F.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.world_models import load_world_model
from rwm_lab.config.scene import load_scene
from rwm_lab.envs.registry import build_env
from rwm_lab.training.fit_world_model import EpisodeStore, Rollouts, branch, split, validate


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path, help="folder of `train world-model --data`")
    p.add_argument("checkpoints", help="comma-separated world-model files")
    p.add_argument("--scene", default="humanoid-walk-mppi")
    p.add_argument("--gains", default="", help="LO,HI (default: the scene's perturbation)")
    p.add_argument("--seed", type=int, default=0, help="the fit's --seed (its split)")
    p.add_argument("--out", type=Path, default=None, help="JSON results")
    args = p.parse_args(argv)
    scene = load_scene(args.scene)
    if args.gains:
        gains = tuple(float(x) for x in args.gains.split(","))
    else:
        gains = (1 + scene.perturbation.gain_low, 1 + scene.perturbation.gain_high)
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
    commanded = Rollouts(weak.features, val.actions[a_idx], weak.rewards, weak.lengths, weak.fell)
    out = {"data": str(args.data), "gains": gains, "validation_steps": int(val.lengths.sum()),
           "validation_episodes": len(val.lengths), "models": {}}  # fmt: skip
    for ckpt in args.checkpoints.split(","):
        model, _ = load_world_model(ckpt)
        nominal = validate(model, val, 1)["mse_1"]
        weakened = validate(model, commanded, 1)["mse_1"]
        out["models"][ckpt] = {
            "latent_error_nominal": nominal,
            "latent_error_weakened": weakened,
            "visibility": weakened / nominal,
        }
        print(ckpt, json.dumps(out["models"][ckpt]), flush=True)
    if args.out:
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
