"""The classroom targets per seed: on `pointmass-aftereffect` with its default controller, the last
8 rotated reaches as a fraction of the first 8, and the first washout reach against the first
rotated one (sign flipped: 1.0 is a full after-effect).

    .venv/bin/python scripts/aftereffect_seeds.py --seeds 0-5 [--set controller.lr=2e-4 ...]
"""

from __future__ import annotations

import argparse
import json

from rwm_lab.config.options import parse_seeds
from rwm_lab.config.process import configure_process
from rwm_lab.config.scene import load_scene
from rwm_lab.sinks.reaches import motor_summary
from rwm_lab.studies.aftereffect import run_aftereffect


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0-5")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    args = p.parse_args()
    configure_process()
    for seed in parse_seeds(args.seeds):
        scene = load_scene("pointmass-aftereffect", args.overrides)
        m = motor_summary(run_aftereffect(scene, scene.controller.name, seed=seed), n_boot=0)
        row = {
            "seed": seed,
            "set": args.overrides,
            "last8_of_first8": round(m["last8_perturbed"] / m["first8_perturbed"], 4),
            "washout_of_first": round(-m["first_washout"] / m["first_perturbed"], 3),
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
