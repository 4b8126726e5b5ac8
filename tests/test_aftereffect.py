"""The point mass's motor-adaptation after-effect (a short version of the classroom scene)."""

import dataclasses

import numpy as np
import pytest
import torch

from rwm_lab.config.scene import load_scene
from rwm_lab.core.controllers import RWMConfig, RWMController, Transition
from rwm_lab.sim.session import Session, rwm_input_norm
from rwm_lab.studies.aftereffect import run_aftereffect, summarise

SHORT = [
    "perturbation.offset_steps=1280",
    "perturbation.on_steps=6400",
    "perturbation.off_steps=2560",
    "run.steps=10240",
]  # 8 + 40 + 16 trials


@pytest.fixture(scope="module")
def scene():
    return load_scene("pointmass-aftereffect", SHORT)


def test_rwm_adapts_and_shows_an_opposite_after_effect(scene):
    s = run_aftereffect(scene, "rwm", seed=0)
    m = summarise(s)
    assert abs(m["baseline_mean"]) < 2.0
    assert m["first_perturbed"] > 10.0  # the rotation pushes the reach off course
    assert m["last8_perturbed"] < 0.4 * m["first8_perturbed"]  # ... and RWM adapts
    assert m["first_washout"] < -0.5 * m["first_perturbed"]  # after-effect: opposite sign
    assert abs(m["last8_washout"] - m["baseline_mean"]) < 3.0  # washed out


def test_without_adaptation_the_error_stays_at_the_bias(scene):
    s = run_aftereffect(scene, "none", seed=0)
    pert = s.errors[s.phases == "perturbed"]
    assert pert[:8].mean() > 10 and abs(pert[-8:].mean() - pert[:8].mean()) < 2.0
    wash = s.errors[s.phases == "washout"]
    assert abs(wash[0]) < 2.0  # nothing learned, nothing to wash out
    assert np.all(np.isfinite(s.errors))


def _random_transition(rng, dim=6):
    z = torch.tensor(rng.normal(0, 0.05, dim), dtype=torch.float32)
    g = torch.tensor(rng.normal(0, 1e-3, 2), dtype=torch.float32)
    zero = torch.zeros(dim)
    return z, Transition(z, torch.zeros(2), zero, g, None, zero, False)


@pytest.mark.parametrize("fast", [True, False])
def test_pi_c_sees_the_standardised_latent(fast):
    """input_mean/input_std: pi_c acts and learns on (z - mean) / std, exactly as a controller
    handed that input itself (the fast path and the autograd reference alike)."""
    mean = (0.01, -0.02, 0.0, 0.03, -0.01, 0.02)
    std = (0.045, 0.045, 0.13, 0.13, 0.03, 0.03)
    norm = RWMController(RWMConfig(6, 2, input_mean=mean, input_std=std, fast=fast))
    plain = RWMController(RWMConfig(6, 2, fast=fast))
    m, s = torch.tensor(mean), torch.tensor(std)
    rng = np.random.default_rng(0)
    for _ in range(30):
        z, tr = _random_transition(rng)
        a, b = norm.act(z), plain.act((z - m) / s)
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-5, atol=1e-9)
        norm.update(tr)
        plain.update(tr)
    for p, q in zip(norm.net.parameters(), plain.net.parameters(), strict=True):
        np.testing.assert_allclose(p.detach().numpy(), q.detach().numpy(), rtol=1e-5, atol=1e-8)
    # and the input is not what the raw latent would have given
    z = torch.full((6,), 0.05)
    assert not np.allclose(norm.act(z).numpy(), plain.act(z).numpy())


def test_bad_input_statistics_are_refused():
    with pytest.raises(ValueError, match="input_std has 2 values"):
        RWMConfig(6, 2, input_std=(1.0, 1.0))
    with pytest.raises(ValueError, match="positive finite"):
        RWMConfig(6, 2, input_std=(1.0, 0.0, 1.0, 1.0, 1.0, 1.0))


def test_the_classroom_scene_standardises_with_the_base_policys_statistics():
    """pointmass-aftereffect's pi_c sees z standardised by the statistics of the rollouts F
    was fitted to: every input dimension near unit scale, metres and metres per second alike."""
    scene = load_scene("pointmass-aftereffect", ["agent.fit_steps=2000"])
    assert scene.controller.input_norm == "standardise"
    session = Session(scene, seed=0)
    cfg = session.controller.inner.cfg
    std = np.array(cfg.input_std)
    assert std.shape == (6,) and np.all(std > 0)
    assert 2.0 < std[2] / std[0] < 4.0  # speeds (m/s) spread wider than positions (m)
    zs = np.array([session.step().z for _ in range(480)])
    seen = (zs - np.array(cfg.input_mean)) / std
    assert 0.4 < seen.std(axis=0).min() and seen.std(axis=0).max() < 2.0


def test_standardising_needs_an_agent_that_keeps_latent_statistics():
    class NoStats:
        latent_dim, action_dim = 6, 2

    cfg = load_scene("pointmass-aftereffect").controller
    rwm = RWMConfig(6, 2)
    with pytest.raises(ValueError, match="needs the agent's latent statistics.*accepted here"):
        rwm_input_norm(rwm, cfg, NoStats())
    assert rwm_input_norm(rwm, dataclasses.replace(cfg, input_norm="none"), NoStats()) is rwm
