"""Names of what the figures and views show: the trajectory-density axes."""

from __future__ import annotations

from rwm_lab.config.scene import RunConfig
from rwm_lab.core.metrics import TrajectoryDensity


def density_axis_labels(run: RunConfig, density: TrajectoryDensity) -> tuple[str, str]:
    """The density's x and y axis names: the scene's `run.density_labels` (joint, torso or
    position names with units) for observation axes, else "latent PC1/PC2 (...% of variance)"
    for latent-PCA axes, else `obs[i]`."""
    if density.axes == "obs" and len(run.density_labels) == 2:
        return run.density_labels[0], run.density_labels[1]
    x, y = density.axis_labels()
    if density.axes != "obs":
        x, y = x.replace("PC1 of z", "latent PC1"), y.replace("PC2 of z", "latent PC2")
    return x, y
