"""The identification law finds the actuators' gains through F's Jacobian and cancels them; the
oracle (told the perturbation) gives the body exactly the base action within the bound."""

import numpy as np
import torch

from rwm_lab.config.scene import load_scene
from rwm_lab.core.controllers import (
    BoundedController,
    IdentifyController,
    Transition,
    undo_perturbation,
)
from rwm_lab.core.perturb import PerturbationState, apply_perturbation
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session


def _plant(controller, gains, steps, seed=0):
    """z' = 0.5 z + B (G a) with a random full-rank B = dF/da; a0 varies from step to step."""
    rng = np.random.default_rng(seed)
    B = torch.from_numpy(rng.normal(size=(5, 3)).astype(np.float32))
    G = torch.tensor(gains, dtype=torch.float32)
    z = torch.zeros(5)
    errors = []
    for _ in range(steps):
        a0 = torch.from_numpy(rng.uniform(-0.8, 0.8, 3).astype(np.float32))
        ac = controller.act(z, a0)
        executed = torch.clamp(a0 + ac, -2.0, 2.0)
        z_next = 0.5 * z + B @ (G * executed)
        zhat = 0.5 * z + B @ a0
        e = z_next - zhat
        controller.update(Transition(z, a0, z_next, None, B, e, False))
        errors.append(float((e**2).mean()))
        z = z_next
    return np.array(errors)


def test_identify_learns_the_gains_and_the_error_goes_down():
    inner = IdentifyController(3, bound=2.0, forgetting=0.98, ridge=1e-4)
    c = BoundedController(inner, bound=2.0)
    errors = _plant(c, [0.5, 0.8, 1.3], 300)
    np.testing.assert_allclose(inner.gains, [0.5, 0.8, 1.3], atol=0.02)
    assert errors[-50:].mean() < 1e-3 * errors[:3].mean(), (errors[:3], errors[-50:])
    assert c.resets == 0


def test_identify_forgets_a_gain_that_is_gone():
    inner = IdentifyController(3, bound=2.0, forgetting=0.95)
    c = BoundedController(inner, bound=2.0)
    _plant(c, [0.4, 0.4, 0.4], 200)
    _plant(c, [1.0, 1.0, 1.0], 200, seed=1)
    np.testing.assert_allclose(inner.gains, 1.0, atol=0.02)


def test_undo_perturbation_inverts_gains_rotation_and_swaps():
    a = np.array([0.3, -0.7, 1.1])
    state = PerturbationState(np.array([0.5, 2.0, 0.8]), 30.0, True, 0, np.array([2, 0, 1]))
    np.testing.assert_allclose(apply_perturbation(undo_perturbation(a, state), state), a)


def test_the_oracle_gives_the_body_the_base_action():
    s = Session(load_scene("humanoid-stand"), controller="oracle", seed=20)
    records = []
    run(s, 60, [records.append])
    on = [r for r in records if r.perturbation_on]
    assert on, "the scene's perturbation is ON from the first step"
    for r in on:  # within the bound, the perturbed action is exactly clip(a0)
        within = np.abs(np.clip(r.a0, -2, 2) / r.gains) < 2.0
        np.testing.assert_allclose(
            r.effective_action[within], np.clip(r.a0, -2, 2)[within], rtol=1e-5, atol=1e-6
        )
    assert s.resets == 0


def _falls(condition: str, seed: int, steps: int):
    from rwm_lab.sim.conditions import condition_session

    s = condition_session(load_scene("humanoid-stand"), condition, seed)
    counts = {"falls_on": 0, "falls_off": 0, "episodes": 0, "max_ac": 0.0}

    def sink(r):
        if "fell" in r.events:
            counts["falls_on" if r.perturbation_on else "falls_off"] += 1
        counts["episodes"] += r.done
        counts["max_ac"] = max(counts["max_ac"], float(np.abs(r.ac).max()))

    run(s, steps, [sink])
    return counts, s.resets


def test_identify_keeps_the_weakened_humanoid_standing_in_continuous_use():
    """Development seed 20, 3,000 agent steps of humanoid-stand (1,500 of them weakened), the
    controller carried across episodes: while the actuators are weakened the identification law
    falls under a quarter as often as No Adaptation (measured: 0 against 10), bounded
    (|a_c,i| <= 2 x the bound) and without a guard event. Its falls are after-effects in the
    unperturbed periods (docs/results.md), so the weakened periods are what it must hold."""
    none, _ = _falls("none", 20, 3000)
    ident, resets = _falls("identify", 20, 3000)
    assert none["falls_on"] >= 4, none  # the weakness topples the unadapted body
    assert ident["falls_on"] < 0.25 * none["falls_on"], (ident, none)
    assert ident["max_ac"] <= 4.0 and resets == 0


def test_the_oracle_faces_a_dead_actuator_without_a_nan():
    state = PerturbationState(np.array([0.0, 0.0, 1.0]), 0.0, True, 0)
    u = undo_perturbation(np.array([0.0, 0.5, -0.3]), state)
    assert u[0] == 0.0 and u[1] == np.inf and u[2] == -0.3  # unused, all in, untouched
