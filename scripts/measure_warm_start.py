"""How much humanoid-walk-mppi's planner action depends on its warm start, not on the state.

The planner walks from the standing start of SEED (no perturbation); at every PROBE-th agent step
it plans from the same state again:
- `resample`: 6 times from its own warm start, each with fresh sampling noise (the labels' noise);
- `cold`: 3 times from a cold start (the holding controls), as a policy that sees only the
  state would have to;
- `policy`: once from the distilled policy's own plan (`MPPIPlanner.policy_knots`, the DAgger
  option `--warm-start learner`), if a policy file is given.
Printed per probe: the mean squared difference per action component of each against the mean
of the resampled actions, and the variance of the planner's actions over the whole walk.
With `walk` after the policy file, the planner instead walks warm-started from the policy's plan
at every step (as DAgger's `--warm-start learner` labels), and the walk is reported.

    .venv/bin/python scripts/measure_warm_start.py STEPS PROBE SEED [POLICY.safetensors [walk]]
    .venv/bin/python scripts/measure_warm_start.py 200 40 5 checkpoints/humanoid-walk-bc.safetensors
"""

from __future__ import annotations

import logging
import sys

import numpy as np
import torch

from rwm_lab.agents.bc import BCPolicy
from rwm_lab.agents.lqr import compute_standing_lqr
from rwm_lab.agents.mppi import MPPIPlanner
from rwm_lab.config.scene import load_scene
from rwm_lab.envs.perturbed import PerturbedEnv
from rwm_lab.envs.registry import build_env


def main(argv: list[str]) -> None:
    steps, probe, seed = int(argv[0]), int(argv[1]), int(argv[2])
    policy = BCPolicy.load(argv[3]) if len(argv) > 3 else None
    logging.disable(logging.WARNING)  # MuJoCo's warnings about the planner's diverged rollouts
    scene = load_scene("humanoid-walk-mppi", ["perturbation.mode=off"])
    env = PerturbedEnv(build_env(scene, seed))  # no perturbation: the nominal body
    lqr = compute_standing_lqr(env)
    planner = MPPIPlanner(scene.agent, env, lqr.q_ref, lqr.u_ref, seed)

    def learner(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return policy(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    def replan(obs, knots, root, noise_seed, warm=None, cold=False) -> np.ndarray:
        planner.knots, planner._root = knots.copy(), root
        if cold:
            planner.reset()
        planner.rng = np.random.default_rng(noise_seed)
        return planner.act(obs, warm)

    if len(argv) > 4 and argv[4] == "walk":
        obs, upright, speed = env.reset(seed=seed), 0, []
        for t in range(1, steps + 1):
            obs, _, done, info = env.step(planner.act(obs, planner.policy_knots(obs, learner)))
            upright += env.head_height() > 1.0
            speed.append(env.forward_speed())
            if done:
                break
        fell = f"fell at step {t}" if done and info.get("fell") else "no fall"
        print(f"warm-started from the policy: {t} steps, upright {upright / t:.3f}, "
              f"v_x {np.mean(speed):.2f} m/s, {fell}")  # fmt: skip
        return
    obs, actions, rows = env.reset(seed=seed), [], []
    for t in range(1, steps + 1):
        if t % probe == 0:
            knots, root, rng = planner.knots.copy(), planner._root, planner.rng
            own = np.stack([replan(obs, knots, root, 1000 + r) for r in range(6)])
            cold = np.stack([replan(obs, knots, root, 2000 + r, cold=True) for r in range(3)])
            mean = own.mean(0)
            row = {
                "step": t,
                "resample": float(((own - mean) ** 2).mean()),
                "cold": float(((cold - mean) ** 2).mean()),
                "speed": env.forward_speed(),
            }
            if policy is not None:
                warm = planner.policy_knots(obs, learner)
                row["policy"] = float(((replan(obs, knots, root, 3000, warm) - mean) ** 2).mean())
            rows.append(row)
            print(" ".join(f"{k} {v:.4f}" if k != "step" else f"step {v}" for k, v in row.items()))
            planner.knots, planner._root, planner.rng = knots, root, rng
        a = planner.act(obs)
        actions.append(a)
        obs, _, done, _ = env.step(a)
        if done:
            print(f"fell at step {t}")
            break
    var = float(np.var(np.stack(actions), axis=0).mean())
    print(f"variance of the planner's actions over the walk: {var:.4f}")
    for key in ("resample", "cold", "policy"):
        if rows and key in rows[0]:
            print(f"mean {key}: {np.mean([r[key] for r in rows]):.4f}")


if __name__ == "__main__":
    main(sys.argv[1:])
