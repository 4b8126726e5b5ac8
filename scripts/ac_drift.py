"""Does RWM's correction creep while nothing is perturbed? One walker-step Session with the
perturbation off; prints the mean |a_c| and reward per agent step in windows of 2,500 steps.

    python scripts/ac_drift.py --leak 0.01 --steps 160000
"""

import argparse

import numpy as np

from rwm_lab.config.process import configure_process
from rwm_lab.config.scene import load_scene
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session

p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
p.add_argument("--leak", type=float, default=0.01, help="controller.leak")
p.add_argument("--steps", type=int, default=40000, help="agent steps (a multiple of 2,500)")
p.add_argument("--seed", type=int, default=0)
args = p.parse_args()
configure_process()
session = Session(
    load_scene("walker-step", [f"controller.leak={args.leak}"]),
    controller="rwm",
    perturbation="off",
    seed=args.seed,
)
ac, reward = [], []
run(session, args.steps, [lambda r: (ac.append(np.linalg.norm(r.ac)), reward.append(r.reward))])
ac, reward = np.asarray(ac), np.asarray(reward)
windows = args.steps // 2500
print(
    f"leak {args.leak}: mean |a_c| per 2,500 agent steps:",
    " ".join(f"{x:.3f}" for x in ac[: windows * 2500].reshape(windows, 2500).mean(1)),
)
print(
    "reward per agent step:",
    " ".join(f"{x:.2f}" for x in reward[: windows * 2500].reshape(windows, 2500).mean(1)),
)
