"""The rerun sink: StepRecords -> an `.rrd` file with a blueprint.

Layout (a public interface, documented in the README):
- timelines `step` (agent steps), `sim_time` (seconds) and `reach` (reach index)
- `metrics/latent_error`, `metrics/reward`, `controller/ac_norm`, `controller/ac/<actuator>`,
  `action/executed/<actuator>` (every step); `episode/return` (when an episode ends)
- `perturbation/gain/<actuator>` (the factor 1 + p_j), `perturbation/rotation_deg` (planar
  bodies), `perturbation/on` (0/1)
- point mass: `task/position`, `task/target` (2-D points, every step) and
  `reach/directional_error_deg` per reach; humanoid: `task/head_height`, `episode/fell`
- `density/<condition>`: trajectory-density heatmaps, condition "unperturbed" or
  "perturbed-<controller>", refreshed every `run.density_every` steps
Scalars are buffered and sent with `send_columns` (far cheaper than one call per value);
`close()` flushes whatever is buffered, so an interrupted run keeps every step it made.
"""

from __future__ import annotations

import uuid
from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from rwm_lab.config.scene import Scene
from rwm_lab.core.metrics import TrajectoryDensity
from rwm_lab.sim.session import StepRecord


def blueprint(planar: bool) -> rrb.Blueprint:
    """Time series on the left; trajectory and density on the right."""
    series = rrb.Vertical(
        rrb.TimeSeriesView(origin="/metrics", name="latent error and reward"),
        rrb.TimeSeriesView(origin="/controller", name="controller |a_c|"),
        rrb.TimeSeriesView(origin="/perturbation", name="perturbation"),
        rrb.TimeSeriesView(origin="/episode", name="episodes"),
    )
    right = [rrb.TensorView(origin="/density", name="trajectory density")]
    if planar:
        right.insert(0, rrb.Spatial2DView(origin="/task", name="trajectory"))
        right.append(rrb.TimeSeriesView(origin="/reach", name="reach directional error"))
    else:
        right.append(rrb.TimeSeriesView(origin="/task", name="task"))
    return rrb.Blueprint(
        rrb.Horizontal(series, rrb.Vertical(*right), column_shares=[3, 2]), collapse_panels=True
    )


class RerunRecorder:
    """A sink writing one recording to `path`."""

    def __init__(
        self,
        path: str | Path,
        scene: Scene,
        actuator_names: tuple[str, ...],
        flush_every: int = 256,
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.scene = scene
        self.actuator_names = actuator_names
        self.planar = scene.env.kind == "pointmass"
        self.rec = rr.RecordingStream("rwm_lab", recording_id=str(uuid.uuid4()))
        self.rec.save(str(self.path), default_blueprint=blueprint(self.planar))
        self.flush_every = flush_every
        self._buf: dict[str, list] = defaultdict(list)
        run = scene.run
        self.density = TrajectoryDensity.from_config(run)
        self._density_axes = None
        self.steps_written = 0
        self.steps_seen = 0
        self._log_static()

    def _log_static(self) -> None:
        rec = self.rec
        rec.log(
            "metrics/latent_error",
            rr.SeriesLines(names="latent error", colors=[220, 60, 60]),
            static=True,
        )
        rec.log("metrics/reward", rr.SeriesLines(names="reward", colors=[40, 140, 60]), static=True)
        rec.log("controller/ac_norm", rr.SeriesLines(names="|a_c|"), static=True)
        rec.log(
            "episode/return", rr.SeriesPoints(names="episode return", marker_sizes=4), static=True
        )
        rec.log(
            "reach/directional_error_deg",
            rr.SeriesPoints(names="directional error (deg)", marker_sizes=3),
            static=True,
        )
        rec.log(
            "scene",
            rr.TextDocument(
                f"scene {self.scene.name}: {self.scene.description}\nfile: {self.scene.path}"
            ),
            static=True,
        )

    def __call__(self, r: StepRecord) -> None:
        self.steps_seen += 1
        b = self._buf
        b["step"].append(r.step)
        b["sim_time"].append(r.sim_time)
        b["metrics/latent_error"].append(r.latent_error)
        b["metrics/reward"].append(r.reward)
        b["controller/ac_norm"].append(float(np.linalg.norm(r.ac)))
        b["perturbation/on"].append(float(r.perturbation_on))
        for i, name in enumerate(self.actuator_names):
            b[f"perturbation/gain/{name}"].append(float(r.gains[i]))
            b[f"controller/ac/{name}"].append(float(r.ac[i]))
            b[f"action/executed/{name}"].append(float(r.action[i]))
        if self.planar:
            b["perturbation/rotation_deg"].append(r.angle_deg)
            b["task/position"].append(r.task["position"])
            b["task/target"].append(r.task["target"])
        if "head_height" in r.task:
            b["task/head_height"].append(float(r.task["head_height"]))
        self.density.add(r.obs, TrajectoryDensity.condition(r.perturbation_on, r.controller), r.z)
        if r.done or r.reach is not None:
            self._log_event(r)
        if (r.step + 1) % self.scene.run.density_every == 0:
            self._log_density(r.step)
        if len(b["step"]) >= self.flush_every:
            self.flush()

    def _log_event(self, r: StepRecord) -> None:
        rec = self.rec
        rec.set_time("step", sequence=r.step)
        rec.set_time("sim_time", duration=r.sim_time)
        if r.done and r.episode_return is not None:
            rec.log("episode/return", rr.Scalars(r.episode_return))
            if "fell" in r.task:
                rec.log("episode/fell", rr.Scalars(float(r.task["fell"])))
        if r.reach is not None:
            rec.set_time("reach", sequence=r.reach.index)
            rec.log("reach/directional_error_deg", rr.Scalars(r.reach.directional_error_deg))
            rec.disable_timeline("reach")

    def _log_density(self, step: int) -> None:
        self.rec.set_time("step", sequence=step)
        axes = self.density.axis_labels(), self.density.extent
        if self.density.counts and axes != self._density_axes:  # once fitted (latent-pca)
            (x, y), (x0, x1, y0, y1) = axes
            self.rec.log(
                "density/axes",
                rr.TextDocument(f"x: {x}, {x0:.3g} to {x1:.3g}; y: {y}, {y0:.3g} to {y1:.3g}"),
            )
            self._density_axes = axes
        for cond in self.density.counts:
            self.rec.log(
                f"density/{cond}", rr.Tensor(self.density.normalised(cond), dim_names=["y", "x"])
            )

    def flush(self) -> None:
        """Send the buffered steps as columns."""
        b = self._buf
        if not b["step"]:
            return
        idx = [
            rr.TimeColumn("step", sequence=np.asarray(b["step"])),
            rr.TimeColumn("sim_time", duration=np.asarray(b["sim_time"])),
        ]
        n = len(b["step"])
        for key, values in b.items():
            if key in ("step", "sim_time"):
                continue
            if key.startswith("task/") and key != "task/head_height":
                pts = np.asarray(values, dtype=np.float32).reshape(n, 2)
                radius = 0.004 if key == "task/position" else 0.008
                cols = rr.Points2D.columns(positions=pts, radii=np.full(n, radius, np.float32))
                self.rec.send_columns(key, indexes=idx, columns=cols.partition([1] * n))
            else:
                self.rec.send_columns(
                    key, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(values))
                )
        self.steps_written += n
        self._buf = defaultdict(list)

    def close(self) -> None:
        """Flush everything buffered and finish the file (safe to call twice)."""
        if self.rec is None:
            return
        self.flush()
        if self.density.counts:
            self._log_density(self.steps_written - 1)
        self.rec.flush()
        self.rec.disconnect()
        self.rec = None
