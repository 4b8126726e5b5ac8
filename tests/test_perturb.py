"""Perturbation schedules: durations, resampling, seeding, independence from the controller."""

import numpy as np
import pytest

from rwm_lab.config.scene import PerturbationConfig
from rwm_lab.core.perturb import Perturbation, apply_perturbation

NAMES = ("a", "b", "c")


def test_step_cycles_durations_and_resampling():
    p = Perturbation(
        PerturbationConfig(mode="step", offset_steps=10, on_steps=20, off_steps=30), NAMES, seed=1
    )
    states = [p.state(t) for t in range(160)]
    on = np.array([s.on for s in states])
    assert not on[:10].any() and on[10:30].all() and not on[30:60].any() and on[60:80].all()
    g0, g1 = states[15].gains, states[65].gains
    assert not np.allclose(g0, g1)  # redrawn per ON period
    assert np.allclose(states[15].gains, states[29].gains)  # constant within a period
    assert np.allclose(states[40].gains, 1.0)
    assert all(0.5 <= g <= 1.5 for s in states for g in s.gains)


def test_off_as_long_as_on_and_random_lengths():
    p = Perturbation(PerturbationConfig(mode="step", on_steps=100, on_steps_max=150), NAMES, seed=3)
    lengths = []
    for k in range(20):
        on_start, on_end, off_end = p._cycle_bounds(k)
        assert off_end - on_end == on_end - on_start  # OFF as long as ON
        lengths.append(on_end - on_start)
    assert min(lengths) >= 100 and max(lengths) <= 150 and len(set(lengths)) > 3


def test_cycles_limit():
    p = Perturbation(PerturbationConfig(mode="step", on_steps=5, off_steps=5, cycles=2), NAMES, 0)
    on = [p.state(t).on for t in range(40)]
    assert sum(on) == 10 and not any(on[20:])


def test_seeded_and_reproducible():
    cfg = PerturbationConfig(mode="step", on_steps=10)
    a = [Perturbation(cfg, NAMES, seed=5).state(t).gains for t in range(100)]
    b = [Perturbation(cfg, NAMES, seed=5).state(t).gains for t in range(100)]
    c = [Perturbation(cfg, NAMES, seed=6).state(t).gains for t in range(100)]
    assert np.allclose(a, b) and not np.allclose(a, c)


@pytest.mark.parametrize("mode", ["step", "drift"])
def test_same_seed_same_perturbation_whatever_the_controller(mode):
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sim.session import Session

    scene = load_scene(
        "pointmass-aftereffect",
        [
            f"perturbation.mode={mode}",
            "perturbation.on_steps=50",
            "perturbation.offset_steps=0",
            "perturbation.off_steps=50",
        ],
    )
    gains = {}
    for controller in ("none", "rwm"):
        s = Session(scene, controller=controller, seed=4)
        gains[controller] = np.array([s.step().gains for _ in range(200)])
    assert np.allclose(gains["none"], gains["rwm"])
    assert gains["none"].std() > 0


def test_drift_is_smooth_and_bounded():
    p = Perturbation(PerturbationConfig(mode="drift", drift_tau_steps=200), NAMES, seed=0)
    g = np.array([p.state(t).gains for t in range(5000)])
    assert g.std() > 0.05 and np.abs(np.diff(g, axis=0)).max() < 0.1
    assert g.min() >= PerturbationConfig().gain_min


def test_rotation_and_apply():
    p = Perturbation(
        PerturbationConfig(mode="rotation", rotation_deg=90, on_steps=5), ("x", "y"), 0
    )
    s = p.state(0)
    assert s.on and s.angle_deg == 90
    assert np.allclose(apply_perturbation(np.array([1.0, 0.0]), s), [0.0, 1.0], atol=1e-12)


def test_manual_override_and_clear():
    p = Perturbation(PerturbationConfig(mode="off"), NAMES, 0)
    p.set_manual(np.array([0.5, 1.0, 2.0]))
    assert p.state(0).on and np.allclose(p.state(0).gains, [0.5, 1.0, 2.0])
    p.clear_manual()
    assert not p.state(1).on
    with pytest.raises(ValueError, match="3 finite numbers"):
        p.set_manual(np.array([1.0, np.nan, 1.0]))


def test_actuator_subset_and_unknown_names():
    p = Perturbation(PerturbationConfig(mode="step", actuators=("b",), on_steps=5), NAMES, 0)
    g = p.state(0).gains
    assert g[0] == 1.0 and g[2] == 1.0 and g[1] != 1.0
    with pytest.raises(ValueError, match="unknown actuator.*accepted: a, b, c"):
        Perturbation(PerturbationConfig(actuators=("z",)), NAMES, 0)


def test_actuator_swap_exchanges_commands_while_on():
    cfg = PerturbationConfig(
        mode="step", gain_low=0.0, gain_high=0.0, swap=("a", "c"), on_steps=5, off_steps=5
    )
    p = Perturbation(cfg, NAMES, 0)
    on, off = p.state(0), p.state(7)
    assert np.allclose(apply_perturbation(np.array([1.0, 2.0, 3.0]), on), [3.0, 2.0, 1.0])
    assert np.allclose(apply_perturbation(np.array([1.0, 2.0, 3.0]), off), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="unknown actuator"):
        Perturbation(PerturbationConfig(swap=("a", "zz")), NAMES, 0)
