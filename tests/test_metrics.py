"""Trajectory density: observation axes and the latent's principal components."""

import numpy as np
import pytest

from rwm_lab.core.metrics import TrajectoryDensity


def test_obs_axes_bin_the_chosen_components():
    d = TrajectoryDensity((1, 2), bins=4, extent=(0.0, 1.0, 0.0, 1.0))
    d.add(np.array([9.0, 0.1, 0.9]), "unperturbed")
    d.add(np.array([9.0, 5.0, -5.0]), "unperturbed")  # clipped into the border bins
    grid = d.counts["unperturbed"]
    assert grid[0, 0] == 1 and grid[3, 3] == 1 and grid.sum() == 2


def test_latent_pca_axes_follow_the_main_direction():
    rng = np.random.default_rng(0)
    direction = np.array([3.0, 4.0, 0.0, 0.0, 0.0]) / 5.0
    d = TrajectoryDensity((0, 1), bins=10, extent=(-1, 1, -1, 1), axes="latent-pca", pca_steps=100)
    for i in range(300):
        z = rng.normal() * 5.0 * direction + 0.1 * rng.normal(size=5)
        d.add(np.zeros(2), "unperturbed" if i < 200 else "perturbed-rwm", z)
        if i == 98:
            assert d.counts == {}  # not fitted yet: held back, not dropped
    assert d.explained[0] > 0.95
    assert abs(abs(d._basis[0] @ direction) - 1.0) < 1e-2
    assert d.counts["unperturbed"].sum() == 200 and d.counts["perturbed-rwm"].sum() == 100
    assert d.axis_labels()[0].startswith("PC1 of z")
    # the spread is along x: the occupied columns outnumber the occupied rows
    occupied = d.counts["unperturbed"] > 0
    assert occupied.any(axis=0).sum() > occupied.any(axis=1).sum()


def test_latent_pca_needs_z_and_known_axes():
    d = TrajectoryDensity((0, 1), 8, (-1, 1, -1, 1), axes="latent-pca")
    with pytest.raises(ValueError, match="latent z"):
        d.add(np.zeros(2), "unperturbed")
    with pytest.raises(ValueError, match="accepted"):
        TrajectoryDensity((0, 1), 8, (-1, 1, -1, 1), axes="pca")
