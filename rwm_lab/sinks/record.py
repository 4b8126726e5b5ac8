"""The rerun sink: StepRecords -> an `.rrd` file with a blueprint.

Layout (a public interface, documented in the README):
- timelines `step` (agent steps), `sim_time` (seconds) and `reach` (reach index)
- `metrics/latent_error`, `metrics/reward`, `controller/ac_norm`, `controller/resets` (running
  count of divergence-guard events), `controller/ac/<actuator>`,
  `action/executed/<actuator>` (every step); `episode/return` (when an episode ends)
- `perturbation/gain/<actuator>` (the factor 1 + p_j), `perturbation/rotation_deg` (planar
  bodies), `perturbation/on` (0/1)
- point mass: `task/position`, `task/target` (2-D points, every step) and
  `reach/directional_error_deg` per reach; dm_control: `task/head_height`,
  `task/forward_speed` (the centre of mass's x velocity); humanoid: `episode/fell`
- `theory/L`, `theory/alpha`, `theory/epsilon`, `theory/P`, `theory/bound`,
  `theory/error_norm`, `theory/assumption_holds`: Theorem 1's gauge, every step while
  `run.theory` is on (rwm_lab.core.theory)
- `density/<condition>`: trajectory-density heatmaps, condition "unperturbed" or
  "perturbed-<controller>", refreshed every `run.density_every` steps
- with a No-Adaptation twin (`RerunRecorder(..., twin=True)`, fed by `record_twin`): the twin's
  entities under `twin/` with the same paths (`twin/metrics/reward`, `twin/metrics/latent_error`,
  `twin/task/position`, `twin/reach/directional_error_deg`, ...), on the same timelines; its
  perturbed steps fill `density/perturbed-none`
Scalars and events are buffered and sent with `send_columns` every `flush_every` steps or
`flush_seconds` of wall time, whichever comes first (far cheaper than one call per value; rerun
keeps an index entry per chunk in memory until the file is closed, ~+17% RSS over 1M steps,
`python -m rwm_lab.studies.soak`);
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
    theory: bool = False,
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
        rrb.TimeSeriesView(
            origin="/perturbation",
            contents=["/perturbation/gain/**", "/perturbation/on"],
            name="perturbation: gains (1 + p) and ON (0/1)",
        ),
        *(
            [
                rrb.TimeSeriesView(
                    origin="/perturbation",
                    contents=["/perturbation/rotation_deg"],
                    name="perturbation: rotation (deg)",
                )
            ]
            if planar
            else []
        ),
        rrb.TimeSeriesView(origin="/episode", name="episodes"),
        *(
            [
                rrb.TimeSeriesView(
                    origin="/theory",
                    contents=["/theory/bound", "/theory/error_norm"],
                    name="Theorem 1: bound vs measured ||e|| (latent units)",
                ),
                rrb.TimeSeriesView(
                    origin="/theory",
                    contents=[
                        "/theory/L",
                        "/theory/alpha",
                        "/theory/P",
                        "/theory/epsilon",
                        "/theory/assumption_holds",
                    ],
                    name="Theorem 1: L, alpha, P, epsilon, alpha > L P",
                ),
            ]
            if theory
            else []
        ),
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


SCALAR_TASK_VALUES = ("head_height", "forward_speed")
"""Task values recorded as `task/<key>` scalars when the environment reports them."""
POINT_ENTITIES = ("task/position", "task/target")
"""The point mass's 2-D points (every other buffered entity is a scalar series)."""


class RerunRecorder:
    """A sink writing one recording to `path`."""

    def __init__(
        self,
        path: str | Path,
        scene: Scene,
        actuator_names: tuple[str, ...],
        flush_every: int = 256,
        flush_seconds: float = 2.0,
        twin: bool = False,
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
                self.planar,
                density_conditions(scene),
                scene.run.density_extent,
                twin=twin,
                theory=scene.run.theory,
            ),
        )
        self.flush_every = flush_every
        self.flush_seconds = flush_seconds
        self._last_flush = time.monotonic()
        self._events: dict[str, list[tuple]] = defaultdict(list)
        self.twin = twin
        self._bufs: dict[str, dict[str, list]] = {p: defaultdict(list) for p in self._prefixes}
        run = scene.run
        self.density = TrajectoryDensity.from_config(run)
        self._density_axes = None
        self.steps_written = 0
        self.steps_seen = 0
        self._log_static()

    @property
    def _prefixes(self) -> tuple[str, ...]:
        return ("", "twin/") if self.twin else ("",)

    @property
    def _buf(self) -> dict[str, list]:
        """The main session's buffer (the twin's is `_bufs["twin/"]`)."""
        return self._bufs[""]

    def _log_static(self) -> None:
        rec = self.rec
        for p in self._prefixes:
            twin = " (No-Adaptation twin)" if p else ""

            def colour(rgb, p=p):  # the twin's series in a lighter, translucent tone
                return [*rgb, 110] if p else rgb

            rec.log(
                f"{p}metrics/latent_error",
                rr.SeriesLines(names=f"latent error{twin}", colors=[colour([220, 60, 60])]),
                static=True,
            )
            rec.log(
                f"{p}metrics/reward",
                rr.SeriesLines(names=f"reward{twin}", colors=[colour([40, 140, 60])]),
                static=True,
            )
            rec.log(f"{p}controller/ac_norm", rr.SeriesLines(names=f"|a_c|{twin}"), static=True)
            rec.log(
                f"{p}controller/resets",
                rr.SeriesLines(names=f"divergence-guard events{twin}"),
                static=True,
            )
            rec.log(
                f"{p}episode/return",
                rr.SeriesPoints(names=f"episode return{twin}", marker_sizes=4),
                static=True,
            )
            rec.log(
                f"{p}reach/directional_error_deg",
                rr.SeriesPoints(names=f"directional error (deg){twin}", marker_sizes=3),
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
        self._add(r, "")
        if (r.step + 1) % self.scene.run.density_every == 0:
            self._log_density(r.step)
        if (
            len(self._buf["step"]) >= self.flush_every
            or time.monotonic() - self._last_flush > self.flush_seconds
        ):
            self.flush()

    def record_twin(self, r: StepRecord) -> None:
        """The twin's record of the same step (a sink of the twin session, `twin=True` only):
        buffered under `twin/`, written with the main session's next flush."""
        if not self.twin:
            raise ValueError("this recorder has no twin; build it with twin=True")
        self._add(r, "twin/")

    def _add(self, r: StepRecord, prefix: str) -> None:
        b = self._bufs[prefix]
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
        for key in SCALAR_TASK_VALUES:
            if key in r.task:
                b[f"task/{key}"].append(float(r.task[key]))
        for key, value in r.theory.items():
            b[f"theory/{key}"].append(value)
        if not prefix or r.perturbation_on:  # the twin adds its perturbed steps only
            cond = TrajectoryDensity.condition(r.perturbation_on, r.controller)
            self.density.add(r.obs, cond, r.z)
        if r.done or r.reach is not None:
            self._log_event(r, prefix)

    def _log_event(self, r: StepRecord, prefix: str = "") -> None:
        """Buffer an episode end or a finished reach; sent as columns with the next flush (one
        chunk per entity and flush: rerun keeps an index entry per chunk until the file's end,
        so a per-event log would grow the process's memory with the run's length)."""
        events = self._events
        if r.done and r.episode_return is not None:
            events[f"{prefix}episode/return"].append((r.step, r.sim_time, r.episode_return, None))
            if "fell" in r.task:
                events[f"{prefix}episode/fell"].append(
                    (r.step, r.sim_time, float(r.task["fell"]), None)
                )
        if r.reach is not None:
            events[f"{prefix}reach/directional_error_deg"].append(
                (r.step, r.sim_time, r.reach.directional_error_deg, r.reach.index)
            )

    def _send_events(self) -> None:
        for path, rows in self._events.items():
            if not rows:
                continue
            step, sim_time, value, reach = zip(*rows, strict=True)
            idx = [
                rr.TimeColumn("step", sequence=np.asarray(step)),
                rr.TimeColumn("sim_time", duration=np.asarray(sim_time)),
            ]
            if reach[0] is not None:
                idx.append(rr.TimeColumn("reach", sequence=np.asarray(reach)))
            self.rec.send_columns(
                path, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(value))
            )
        self._events = defaultdict(list)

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
        self.steps_written += len(self._buf["step"])
        for prefix in self._prefixes:
            self._send_buffer(prefix)
        self._send_events()
        self._last_flush = time.monotonic()

    def _send_buffer(self, prefix: str) -> None:
        b = self._bufs[prefix]
        n = len(b["step"])
        if n == 0:
            return
        idx = [
            rr.TimeColumn("step", sequence=np.asarray(b["step"])),
            rr.TimeColumn("sim_time", duration=np.asarray(b["sim_time"])),
        ]
        for key, values in b.items():
            if key in ("step", "sim_time"):
                continue
            path = f"{prefix}{key}"
            if key in POINT_ENTITIES:
                pts = np.asarray(values, dtype=np.float32).reshape(n, 2)
                radius = 0.004 if key == "task/position" else 0.008
                kw = {"colors": np.tile([150, 150, 150, 120], (n, 1))} if prefix else {}
                cols = rr.Points2D.columns(
                    positions=pts, radii=np.full(n, radius, np.float32), **kw
                )
                self.rec.send_columns(path, indexes=idx, columns=cols.partition([1] * n))
            else:
                self.rec.send_columns(
                    path, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(values))
                )
        self._bufs[prefix] = defaultdict(list)

    def close(self) -> None:
        """Flush everything buffered and finish the file with its footer (safe to call twice).

        After a write failure only what the reserve can hold is written: the buffered steps
        and the footer when the disk was about to fill, nothing more after a failed write."""
        if self.rec is None:
            return
        rec = self.rec
        try:
            if self.failed is None or self._low_space:
                if any(b["step"] for b in self._bufs.values()):
                    self._send()
                if self.density.counts and self.failed is None:
                    self._log_density(self.steps_written - 1)
            rec.flush(timeout_sec=30.0)
        finally:
            rec.disconnect()
            self.rec = None
