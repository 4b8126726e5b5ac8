"""Theorem 1's gauge: its constants from a known Jacobian, epsilon from unperturbed steps only."""

import math

import numpy as np
import pytest

from rwm_lab.core.theorem1 import TheoryGauge


def test_constants_of_a_known_jacobian_and_the_bound():
    J = np.diag([2.0, 0.5])  # L = 2, alpha = 0.5
    g = TheoryGauge(quantile=1.0)
    a = np.array([1.0, 1.0])
    quiet = g.update(J, np.array([0.03, 0.04]), a, a)  # unperturbed: feeds epsilon (0.05)
    assert quiet["L"] == pytest.approx(2.0) and quiet["alpha"] == pytest.approx(0.5)
    assert quiet["P"] == 0.0 and quiet["epsilon"] == pytest.approx(0.05)
    assert quiet["bound"] == pytest.approx(0.05) and quiet["assumption_holds"] == 1.0
    hit = g.update(J, np.array([0.3, 0.0]), a, np.array([0.9, 1.0]))  # P = 0.1
    assert hit["P"] == pytest.approx(0.1) and hit["error_norm"] == pytest.approx(0.3)
    assert hit["epsilon"] == pytest.approx(0.05)  # a perturbed step does not move epsilon
    assert hit["bound"] == pytest.approx(math.sqrt(0.05**2 + (0.1 / 0.5) ** 2))
    assert hit["assumption_holds"] == 1.0  # alpha 0.5 > L P = 0.2
    big = g.update(J, np.zeros(2), a, np.array([0.5, 1.0]))  # P = 0.5: L P = 1 > alpha
    assert big["assumption_holds"] == 0.0


def test_epsilon_is_a_high_quantile_of_a_window_of_unperturbed_errors():
    g = TheoryGauge(quantile=0.9, window=10)
    J, a = np.eye(2), np.ones(2)
    for k in range(1, 21):  # errors 1..20; the window keeps 11..20
        out = g.update(J, np.array([float(k), 0.0]), a, a)
    assert out["epsilon"] == 19.0
    with pytest.raises(ValueError, match="quantile"):
        TheoryGauge(quantile=0.0)
