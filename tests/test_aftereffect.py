"""The point mass's motor-adaptation after-effect (a short version of the classroom scene)."""

import numpy as np
import pytest

from rwm_lab.config.scene import load_scene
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
