"""`rwm-lab humanoid models`: the world models' k-step prediction errors on fresh held-out
rollouts, and their latent error with and without the scene's perturbation (how visible the
perturbation is to F)."""

from __future__ import annotations

import json

import numpy as np

from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.world_models import load_world_model
from rwm_lab.config.options import parse_seeds
from rwm_lab.config.scene import load_scene
from rwm_lab.envs.perturbed import PerturbedEnv
from rwm_lab.envs.registry import build_env
from rwm_lab.sim.run import run_episode as run_episode_records
from rwm_lab.sim.session import Session
from rwm_lab.training.fit_world_model import collect_rollouts, validate


def cmd_models(args) -> int:
    """F's accuracy on fresh held-out rollouts and the perturbation's visibility in the latent."""
    scene = load_scene(args.scene, args.overrides)
    env = PerturbedEnv(build_env(scene, 12345))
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
