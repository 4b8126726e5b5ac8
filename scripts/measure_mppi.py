"""humanoid-walk-mppi's base policy alone (no controller, no perturbation) from the standing start:
per seed, the fraction of agent steps upright (head above 1 m), the mean forward speed (CoM x
velocity), the task reward per agent step, falls and the wall-clock ms per agent step.

    .venv/bin/python scripts/measure_mppi.py STEPS SEEDS [section.key=value ...]
    .venv/bin/python scripts/measure_mppi.py 300 0,1,2
"""

from __future__ import annotations

import logging
import sys
import time

import numpy as np

from rwm_lab.config.scene import load_scene
from rwm_lab.sim.preflight import build_session
from rwm_lab.sim.run import run


def main(argv: list[str]) -> None:
    steps, seeds = int(argv[0]), [int(s) for s in argv[1].split(",")]
    scene = load_scene("humanoid-walk-mppi", ["perturbation.mode=off", *argv[2:]])
    logging.disable(logging.WARNING)  # MuJoCo's warnings about the planner's diverged rollouts
    for seed in seeds:
        session = build_session(scene, controller="none", seed=seed)
        records = []
        start = time.perf_counter()
        run(session, steps, [records.append])  # a fall starts a new episode (the Session's rule)
        ms = (time.perf_counter() - start) / steps * 1e3
        upright = np.mean([r.task["head_height"] > 1.0 for r in records])
        speed = np.mean([r.task["forward_speed"] for r in records])
        reward = sum(r.reward for r in records)
        falls = sum(r.done and r.task["fell"] for r in records)
        print(
            f"seed {seed}: upright {upright:.3f}  speed {speed:.3f} m/s  "
            f"reward {reward / steps:.3f} per agent step  falls {falls}  {ms:.0f} ms/step",
            flush=True,
        )


if __name__ == "__main__":
    main(sys.argv[1:])
