"""The classroom targets per seed: on `pointmass-aftereffect` with its default controller, the last
8 rotated reaches as a fraction of the first 8, and the first washout reach against the first
rotated one (sign flipped: 1.0 is a full after-effect).

    .venv/bin/python scripts/aftereffect_seeds.py --seeds 0-5 [--set controller.lr=2e-4 ...]
    .venv/bin/python scripts/aftereffect_seeds.py --seeds 0 --profile   # ... and where the
        # residual lies: per step of the outward reach, over the last 8 rotated reaches, the
        # angle by which the executed push (after the rotation) still misses the base action
    .venv/bin/python scripts/aftereffect_seeds.py --units [--set ...]   # no run: the share of
        # pi_c's hidden units (at initialisation) that switch on and off somewhere in the
        # workspace, on z as it is and on z standardised
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from rwm_lab.config.options import parse_seeds
from rwm_lab.config.process import configure_process
from rwm_lab.config.scene import load_scene
from rwm_lab.sinks.reaches import motor_summary
from rwm_lab.studies.aftereffect import run_aftereffect

PROFILE_STEPS = (0, 2, 4, 6, 8, 10, 12, 14, 16, 20)
"""Steps of the outward reach the profile prints (peak speed comes at about step 10-12)."""


class OnsetProfile:
    """Per step of the outward reach over the last 8 rotated reaches: the mean signed angle
    (deg) from the base action a0 to the effective action (executed, then rotated; 0: the
    rotation fully cancelled), |a0| and |a_c|."""

    def __init__(self, scene):
        p = scene.perturbation
        self.trial, self.out = scene.env.trial_steps, scene.env.trial_steps // 2
        end = p.offset_steps + p.on_steps
        self.first = end - 8 * self.trial
        self.end = end
        self.rows: dict[int, list[tuple[float, float, float]]] = {}

    def __call__(self, r) -> None:
        if not self.first <= r.step < self.end:
            return
        k = (r.step - self.first) % self.trial
        if k >= self.out:
            return
        a0, eff = r.a0, r.effective_action
        ang = np.degrees(np.arctan2(a0[0] * eff[1] - a0[1] * eff[0], float(a0 @ eff)))
        self.rows.setdefault(k, []).append(
            (float(ang), float(np.linalg.norm(a0)), float(np.linalg.norm(r.ac)))
        )

    def table(self) -> dict[str, list[float]]:
        steps = [k for k in PROFILE_STEPS if k in self.rows]
        mean = {k: np.mean(self.rows[k], axis=0) for k in steps}
        return {
            "step": steps,
            "miss_deg": [round(float(mean[k][0]), 1) for k in steps],
            "a0_norm": [round(float(mean[k][1]), 2) for k in steps],
            "ac_norm": [round(float(mean[k][2]), 2) for k in steps],
        }


def switching_units(overrides: list[str], seed: int = 0) -> dict[str, list[float]]:
    """Per hidden layer of pi_c at initialisation, the share of ReLU units that are on at some
    and off at other latents of F's fitting rollouts (the base policy's movements): a unit that
    never switches is linear over the whole workspace."""
    import torch

    from rwm_lab.agents.pointmass import _fit_rollouts
    from rwm_lab.core.controllers import RWMConfig, RWMController

    scene = load_scene("pointmass-aftereffect", overrides)
    a, e, c = scene.agent, scene.env, scene.controller
    z = _fit_rollouts(a.kp, a.kd, a.fit_steps, seed, e.trial_steps, e.target_radius, a.max_action)
    z = torch.tensor(z[0], dtype=torch.float32)
    out = {}
    for name, x in (("z", z), ("standardised z", (z - z.mean(0)) / z.std(0))):
        net = RWMController(RWMConfig(6, 2, tuple(c.hidden), seed=seed)).net
        shares = []
        with torch.no_grad():
            for layer in net[:-1]:
                x = layer(x)
                if isinstance(layer, torch.nn.Linear):
                    on = x > 0
                    shares.append(round(float((on.any(0) & ~on.all(0)).float().mean()), 2))
        out[name] = shares
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0-5")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--profile", action="store_true", help="print where the residual lies")
    p.add_argument("--units", action="store_true", help="no run: pi_c's switching units")
    args = p.parse_args()
    configure_process()
    if args.units:
        print(json.dumps({"switching_units_per_layer": switching_units(args.overrides)}))
        return
    for seed in parse_seeds(args.seeds):
        scene = load_scene("pointmass-aftereffect", args.overrides)
        profile = OnsetProfile(scene)
        sinks = (profile,) if args.profile else ()
        series = run_aftereffect(scene, scene.controller.name, seed=seed, sinks=sinks)
        m = motor_summary(series, n_boot=0)
        row = {
            "seed": seed,
            "set": args.overrides,
            "last8_of_first8": round(m["last8_perturbed"] / m["first8_perturbed"], 4),
            "washout_of_first": round(-m["first_washout"] / m["first_perturbed"], 3),
        }
        if args.profile:
            row["last8_rotated_outward"] = profile.table()
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
