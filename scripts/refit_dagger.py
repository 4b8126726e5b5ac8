"""Refit a fresh distilled policy to part of a DAgger run's labels and evaluate it alone, as the
run does after each iteration (3 episodes of 1,000 agent steps from standing starts).

    .venv/bin/python scripts/refit_dagger.py RUN_FOLDER FIRST_LABEL EPOCHS
    .venv/bin/python scripts/refit_dagger.py runs/humanoid-walk-dagger-lw 11041 40

FIRST_LABEL: the labels from this index on (0: all); the run's seed and settings otherwise.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

from rwm_lab.config.scene import load_scene
from rwm_lab.envs.perturbed import PerturbedEnv
from rwm_lab.envs.registry import build_env
from rwm_lab.training.dagger import DaggerConfig, Learner, evaluate
from rwm_lab.training.runfolder import RunFolder


def main(argv: list[str]) -> None:
    run, first, epochs = Path(argv[0]), int(argv[1]), int(argv[2])
    torch.set_num_threads(1)
    lstate, ckpt, state = RunFolder(run).load_checkpoint()
    stored = {**state["train_config"], "hidden": tuple(state["train_config"]["hidden"])}
    cfg = dataclasses.replace(DaggerConfig(**stored), epochs=epochs)
    learner = Learner(cfg, *state["sizes"])
    learner.obs = list(lstate["obs"].numpy()[first:])
    learner.labels = list(lstate["labels"].numpy()[first:])
    mse = learner.fit(np.random.default_rng(cfg.seed))
    scene = load_scene(cfg.scene, ["perturbation.mode=off"])
    env = PerturbedEnv(build_env(scene, cfg.seed + 10_000))
    ev = evaluate(learner, env, cfg.eval_episodes, cfg.eval_steps, 20_000)
    print(
        f"{ckpt.name}: labels {first}-{first + len(learner.labels) - 1} ({len(learner.labels)}), "
        f"{epochs} epochs, fit mse {mse:.4f}; alone: upright {ev['mean_upright_frac']:.3f}, "
        f"v_x {ev['mean_forward_speed']:.2f} m/s, falls {ev['falls']}/{ev['episodes']}"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
