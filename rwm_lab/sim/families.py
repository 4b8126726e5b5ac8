"""Task families: what a scene's kind of task means for the runs, tables and views built on it.

Two families: **reaching** (the planar point mass: centre-out reaches in an x-y workspace,
scored per reach) and **locomotion** (dm_control bodies: scored by the step protocol against No
Adaptation, drawn from the side). `family_of(scene)` is the one place that asks which a scene
is; the recorder, the panel, the sweep, the studies and the command line ask the family.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rwm_lab.config.scene import Scene

POINTMASS_DT = 0.01
"""The point mass's agent step, seconds (the length of one trial's trail)."""
TRAIL_S = 2.0
"""Seconds of a locomotion body's trail in the 2-D path view."""


@dataclass(frozen=True)
class Camera:
    """A 3-D view's starting camera: where it looks and where it stands (metres, world frame)."""

    look_at: tuple[float, float, float]
    position: tuple[float, float, float]


@dataclass(frozen=True)
class TaskFamily:
    """What a family of tasks answers for every run of one of its scenes."""

    name: Literal["reaching", "locomotion"]
    """"reaching" (the point mass) or "locomotion" (dm_control bodies)."""
    reaching: bool
    """Reaches are collected (directional error per reach) and the workspace is planar."""
    default_conditions: tuple[str, ...]
    """The conditions a sweep (and the density study) runs when none are named."""
    experiment_conditions: tuple[str, ...]
    """The conditions `experiment` runs when none are named (those the scene can run)."""
    baseline: str | None
    """The condition every other is normalised by (run first when missing), or None."""
    aggregation: Literal["reaches", "step-protocol"]
    """How a condition's seeds become a table: per-reach learning measures, or the step
    protocol's per-cycle normalised medians."""
    trajectory_axes: tuple[str, str]
    """What the 2-D path view's x and y are: the workspace's x-y, or the body's forward
    distance and height."""
    trajectory_labels: tuple[str, str]
    """The path view's axis names with units."""
    camera: Camera
    """The panel's starting camera."""
    observation_names: tuple[str, ...] = ()
    """Names with units of the observation's entries, where the family fixes them."""

    def density_labels(self, scene: Scene) -> tuple[str, ...]:
        """The trajectory density's two axis names: the scene's `run.density_labels` when
        given, else the family's names of the observation entries `run.density_pair`, else ()
        (the density's own names: `obs[i]`, latent PC1/PC2)."""
        run = scene.run
        if run.density_axes != "obs":
            return ()
        if len(run.density_labels) == 2:
            return tuple(run.density_labels)
        i, j = run.density_pair
        if max(i, j) < len(self.observation_names):
            return self.observation_names[i], self.observation_names[j]
        return ()

    def trail_seconds(self, scene: Scene) -> float:
        """Seconds of trajectory the path view keeps: one trial (out and back) for a reach."""
        if self.reaching:
            return round(scene.env.trial_steps * POINTMASS_DT, 6)
        return TRAIL_S


REACHING = TaskFamily(
    name="reaching",
    reaching=True,
    default_conditions=("rwm", "none", "jacobian"),
    experiment_conditions=("rwm", "none", "jacobian"),
    baseline=None,
    aggregation="reaches",
    trajectory_axes=("x", "y"),
    trajectory_labels=("x position (m)", "y position (m)"),
    camera=Camera(look_at=(0.0, 0.0, 0.0), position=(0.0, -0.22, 0.3)),  # above, before targets
    observation_names=(
        "x position (m)",
        "y position (m)",
        "x velocity (m/s)",
        "y velocity (m/s)",
        "target x - x (m)",
        "target y - y (m)",
    ),
)
LOCOMOTION = TaskFamily(
    name="locomotion",
    reaching=False,
    default_conditions=("none", "rwm"),
    experiment_conditions=("none", "rwm", "rwm-paper", "online"),
    baseline="none",
    aggregation="step-protocol",
    trajectory_axes=("forward distance", "height"),
    trajectory_labels=("forward distance (m)", "height (m)"),
    camera=Camera(look_at=(0.0, 0.0, 1.0), position=(0.5, -4.0, 1.6)),  # dm_control's "side"
)
FAMILIES = {f.name: f for f in (REACHING, LOCOMOTION)}


def family_of(scene: Scene) -> TaskFamily:
    """The task family of `scene`: reaching for the point mass, locomotion otherwise."""
    return REACHING if scene.env.kind == "pointmass" else LOCOMOTION


def family_named(name: str) -> TaskFamily:
    """The family called `name` ("reaching", "locomotion"; a summary's old "pointmass" and
    "dmc" are read as those)."""
    name = {"pointmass": "reaching", "dmc": "locomotion"}.get(name, name)
    if name not in FAMILIES:
        raise ValueError(f"task family {name!r}: accepted: {', '.join(FAMILIES)}")
    return FAMILIES[name]
