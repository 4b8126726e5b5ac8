"""Names of what the figures and views show: the trajectory-density axes."""

from __future__ import annotations

from rwm_lab.config.scene import Scene
from rwm_lab.core.metrics import TrajectoryDensity
from rwm_lab.sim.families import family_of


def density_axis_labels(scene: Scene, density: TrajectoryDensity) -> tuple[str, str]:
    """The density's x and y axis names, the same in the recording, the panel and the density
    study: the task family's `density_labels(scene)` (the scene's `run.density_labels`, else
    the family's names of those observation entries) for observation axes, else "latent
    PC1/PC2 (...% of variance)" for latent-PCA axes, else `obs[i]`."""
    named = family_of(scene).density_labels(scene)
    if density.axes == "obs" and len(named) == 2:
        return named[0], named[1]
    x, y = density.axis_labels()
    if density.axes != "obs":
        x, y = x.replace("PC1 of z", "latent PC1"), y.replace("PC2 of z", "latent PC2")
    return x, y
