"""The rerun sink: StepRecords -> an `.rrd` file with a blueprint.

Layout (a public interface, documented in the README):
- timelines `step` (agent steps), `sim_time` (seconds) and `reach` (reach index)
- `metrics/latent_error`, `metrics/reward`, `controller/ac_norm`, `controller/resets` (running
  count of divergence-guard events), `controller/ac/<actuator>`,
  `action/executed/<actuator>` (every step); `episode/return` (when an episode ends)
- `perturbation/gain/<actuator>` (the factor 1 + p_j), `perturbation/rotation_deg` (planar
  bodies), `perturbation/on` (0/1)
- point mass: `task/position`, `task/target` (2-D points, every step) and
  `reach/directional_error_deg` per reach; humanoid: `task/head_height`, `episode/fell`
- `density/<condition>`: trajectory-density heatmaps, condition "unperturbed" or
  "perturbed-<controller>", refreshed every `run.density_every` steps
Scalars are buffered and sent with `send_columns` (far cheaper than one call per value);
`close()` flushes whatever is buffered, so an interrupted run keeps every step it made.

Files: `check_destination` refuses a place that cannot be written before a run starts;
`default_recording_path` keeps default names (from a sanitised scene name) inside the
recordings folder. While recording, every flush checks that the file grew and that the file
system keeps a reserve for the rest of the buffer and the footer: a full disk (or any write
failure) raises `RecordingWriteError` at once, and `close()` still ends the file with its footer
where the reserve allows, so the file stays readable with every step up to the failure.
"""

from __future__ import annotations

import errno
import os
import re
import time
import uuid
from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from rwm_lab.config.scene import Scene
from rwm_lab.core.metrics import TrajectoryDensity
from rwm_lab.sim.session import StepRecord


def density_conditions(scene: Scene) -> tuple[str, ...]:
    """The density conditions a recording of `scene` fills: the unperturbed steps and the
    perturbed ones of the scene's controller (and of No Adaptation, which a twin or a switch
    in the panel adds)."""
    conds = ["unperturbed", f"perturbed-{scene.controller.name}"]
    if scene.controller.name != "none":
        conds.append("perturbed-none")
    return tuple(conds)


def blueprint(
    planar: bool,
    conditions: tuple[str, ...] = ("unperturbed", "perturbed-rwm", "perturbed-none"),
    extent: tuple[float, float, float, float] | None = None,
    twin: bool = False,
) -> rrb.Blueprint:
    """Time series on the left; trajectory, reaches and density on the right.

    Each series has its own plot, so the latent error (~1e-5 on the point mass) is not flattened
    by the reward's 0..1 scale; a twin's (`twin/...`) series share the plot of the same
    quantity. One tensor view per density condition (`/density/<condition>`: a view shows one
    tensor). The point mass's 2-D trajectory view is framed on the workspace (`extent`, the
    density's: x_min, x_max, y_min, y_max)."""

    def both(path: str) -> list[str]:
        return [path, f"/twin{path}"] if twin else [path]

    series = rrb.Vertical(
        rrb.TimeSeriesView(
            origin="/metrics/latent_error",
            contents=both("/metrics/latent_error"),
            name="latent error (mean squared, latent units)",
        ),
        rrb.TimeSeriesView(
            origin="/metrics/reward", contents=both("/metrics/reward"), name="reward per step"
        ),
        rrb.TimeSeriesView(
            origin="/controller",
            contents=both("/controller/ac_norm"),
            name="controller |a_c| (action units)",
        ),
        rrb.TimeSeriesView(origin="/perturbation", name="perturbation"),
        rrb.TimeSeriesView(origin="/episode", name="episodes"),
    )
    density = rrb.Tabs(
        *(
            rrb.TensorView(
                origin=f"/density/{cond}", contents=f"/density/{cond}", name=f"density: {cond}"
            )
            for cond in conditions
        ),
        name="trajectory density",
    )
    right: list = [density]
    if planar:
        bounds = None
        if extent is not None:
            x0, x1, y0, y1 = extent
            bounds = rrb.VisualBounds2D(x_range=[x0, x1], y_range=[y0, y1])
        right.insert(
            0,
            rrb.Spatial2DView(
                origin="/",
                contents=["/task/**", *(["/twin/task/**"] if twin else [])],
                name="trajectory (m)",
                visual_bounds=bounds,
            ),
        )
        right.append(
            rrb.TimeSeriesView(
                origin="/reach",
                contents=both("/reach/directional_error_deg"),
                name="reach directional error (deg)",
            )
        )
    else:
        right.append(rrb.TimeSeriesView(origin="/task", name="task"))
    return rrb.Blueprint(
        rrb.Horizontal(series, rrb.Vertical(*right), column_shares=[3, 2]), collapse_panels=True
    )


RESERVE_BYTES = 256 * 1024
"""Free space kept on the recording's file system for the last buffer and the footer."""


class RecordingWriteError(OSError):
    """The recording could not be written (full disk, I/O error); the run must stop."""


def check_destination(path: str | Path, overwrite: bool = False) -> Path:
    """`path` if a recording can be written there, else an OSError naming the problem.

    Refused: a directory, anything that is not a regular file, an existing file unless
    `overwrite`, a folder that cannot be created or written to."""
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a directory; accepted: a file path", str(p))
    if p.exists() or p.is_symlink():
        if not p.is_file():
            raise OSError(errno.EINVAL, "is not a regular file; accepted: a file path", str(p))
        if not overwrite:
            raise FileExistsError(
                errno.EEXIST, "exists; pass --overwrite to replace it, or another --out", str(p)
            )
        if not os.access(p, os.W_OK):
            raise PermissionError(errno.EACCES, "is not writable", str(p))
    parent = p.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise type(exc)(exc.errno, f"cannot create the folder ({exc.strerror})", str(parent))
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, "the folder is not writable", str(parent))
    probe = parent / f".rwm-lab-probe-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:  # os.access says yes to root on a read-only mount: try it
        probe.write_bytes(b"x")
    except OSError as exc:
        raise type(exc)(exc.errno, f"cannot write in the folder ({exc.strerror})", str(parent))
    finally:
        probe.unlink(missing_ok=True)
    return p


def safe_file_stem(name: str) -> str:
    """A scene name reduced to A-Z a-z 0-9 . _ - (never a path, never hidden)."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip(".-_")[:64]
    return stem or "recording"


def default_recording_path(
    directory: str | Path, scene_name: str, stamp: str | None = None
) -> Path:
    """`directory/<scene>-<time>.rrd` from a sanitised scene name, numbered if it exists;
    always inside `directory`."""
    base = Path(directory).resolve()
    stamp = stamp or time.strftime("%Y%m%d-%H%M%S")
    stem = f"{safe_file_stem(scene_name)}-{stamp}"
    path, k = base / f"{stem}.rrd", 1
    while path.exists():
        k += 1
        path = base / f"{stem}-{k}.rrd"
    if path.resolve().parent != base:  # cannot happen with a safe stem; kept as the rule
        raise ValueError(f"recording name {path.name!r} would leave {base}")
    return path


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
        self.failed: RecordingWriteError | None = None
        """The write failure that stopped this recording, if any."""
        self._low_space = False
        self._size = -1
        self.scene = scene
        self.actuator_names = actuator_names
        self.planar = scene.env.kind == "pointmass"
        self.rec = rr.RecordingStream("rwm_lab", recording_id=str(uuid.uuid4()))
        self.rec.save(
            str(self.path),
            default_blueprint=blueprint(
                self.planar, density_conditions(scene), scene.run.density_extent
            ),
        )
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
        rec.log("controller/resets", rr.SeriesLines(names="divergence-guard events"), static=True)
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
        b["controller/resets"].append(float(r.resets))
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
        """Send the buffered steps as columns; RecordingWriteError if the file stopped growing
        or the disk is about to fill (the buffered steps then stay for `close`)."""
        b = self._buf
        if not b["step"]:
            return
        if self.failed is not None:
            raise self.failed
        self._check_space()
        self._send()
        self._check_written()

    def _fail(self, message: str, code: int = errno.EIO) -> None:
        self.failed = RecordingWriteError(code, message, str(self.path))
        raise self.failed

    def _check_space(self) -> None:
        try:
            st = os.statvfs(self.path.parent)
        except OSError:
            return
        free = st.f_bavail * st.f_frsize
        if free < RESERVE_BYTES:
            self._low_space = True
            self._fail(
                f"disk full: {free // 1024} kB left on the file system (the recording keeps "
                f"{RESERVE_BYTES // 1024} kB for its end); stopped after {self.steps_written} "
                "steps, the file is closed and readable",
                errno.ENOSPC,
            )

    def _check_written(self) -> None:
        try:
            self.rec.flush(timeout_sec=30.0)
            size = self.path.stat().st_size
        except Exception as exc:  # noqa: BLE001 - rerun raises its own types
            self._fail(f"writing the recording failed: {type(exc).__name__}: {exc}")
        if size <= self._size:
            self._fail(
                f"writing the recording failed: the file stopped growing at {size} bytes "
                f"(disk full or I/O error); stopped after {self.steps_written} steps"
            )
        self._size = size

    def _send(self) -> None:
        b = self._buf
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
        """Flush everything buffered and finish the file with its footer (safe to call twice).

        After a write failure only what the reserve can hold is written: the buffered steps
        and the footer when the disk was about to fill, nothing more after a failed write."""
        if self.rec is None:
            return
        rec = self.rec
        try:
            if self.failed is None or self._low_space:
                if self._buf["step"]:
                    self._send()
                if self.density.counts and self.failed is None:
                    self._log_density(self.steps_written - 1)
            rec.flush(timeout_sec=30.0)
        finally:
            rec.disconnect()
            self.rec = None
