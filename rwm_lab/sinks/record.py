"""The rerun sink: StepRecords -> an `.rrd` file with a blueprint.

Layout (a public interface, documented in the README):
- timelines `step` (agent steps), `sim_time` (seconds) and `reach` (reach index)
- `metrics/latent_error`, `metrics/reward`, `controller/ac_norm`, `controller/resets` (running
  count of divergence-guard events), `controller/ac/<actuator>`,
  `action/executed/<actuator>` (every step); `episode/return` (when an episode ends)
- `perturbation/gain/<actuator>` (the factor 1 + p_j), `perturbation/rotation_deg` (planar
  bodies), `perturbation/on` (0/1)
- point mass: `task/position`, `task/target` (2-D points, m, every step) and
  `reach/directional_error_deg` per reach; dm_control: `task/head_height` (m),
  `task/forward_speed` (the centre of mass's x velocity, m/s); humanoid: `episode/fell`
- `task/path` (a line strip every step): the trajectory over the last `trail_s` seconds, the
  point mass's x-y (m), a dm_control body's (x relative to now, height) in m, x integrated from
  `task/forward_speed`; `task/body` (dm_control): the body's (0, height); static references
  `task/targets`, `task/scale_bar` (point mass), `task/ground`, `task/scale_bar` (dm_control);
  `task` carries a static y-flip so that rerun's 2-D view (y down) shows y and height up
- `theory/L`, `theory/alpha`, `theory/epsilon`, `theory/P`, `theory/bound`,
  `theory/error_norm`, `theory/assumption_holds`: Theorem 1's gauge, every step while
  `run.theory` is on (rwm_lab.core.theorem1)
- `density/<condition>`: trajectory-density heatmaps, log(1 + steps per bin), dimensions named
  by the scene's `run.density_labels` with their ranges, condition "unperturbed" or
  "perturbed-<controller>", refreshed every `run.density_every` steps
- with a No-Adaptation twin (`RerunRecorder(..., twin=True)`, fed by `record_twin`): the twin's
  entities under `twin/` with the same paths (`twin/metrics/reward`, `twin/metrics/latent_error`,
  `twin/task/position`, `twin/reach/directional_error_deg`, ...), on the same timelines; its
  perturbed steps fill `density/perturbed-none`
- what replay needs (`rwm_lab.sinks.readback`): `replay/identity` (static: the scene as it ran,
  the condition, the seed, checkpoint sha256s, the rwm-lab version, the format's version),
  `replay/state` (every step: the env's physics state, float64; `twin/replay/state`) and
  `episode/start` (each episode's first step)
- a push with the mouse (the panel), logged when it ends at the step it began:
  `perturbation/push/force` (its peak force, N), `perturbation/push/duration` (s) and
  `perturbation/push/body` (a text: the body, the duration, the peak and mean force vector)
The layout (`rwm_lab.sinks.blueprint`) is written when the file opens and again at `close`,
then with one density view per condition that got data.
Scalars and events are buffered and sent with `send_columns` every `flush_every` steps or
`flush_seconds` of wall time, whichever comes first (far cheaper than one call per value; rerun
keeps an index entry per chunk in memory until the file is closed, ~+17% RSS over 1M steps,
`python -m rwm_lab.studies.soak`);
`close()` flushes whatever is buffered, so an interrupted run keeps every step it made.

Files: `check_destination` refuses a place that cannot be written before a run starts;
`default_recording_path` keeps default names (from a sanitised scene name) inside the
recordings folder. While recording, every flush checks that the file grew and that the file
system keeps a reserve for the next flush (the largest one seen, with a margin) and the footer:
a full disk (or any write failure) raises `RecordingWriteError` at once, and `close()` ends the
file with its footer, with the buffered steps too where they still fit, so the file stays
readable with every step its message counts (`{steps}`, filled in once the file is closed).
"""

from __future__ import annotations

import errno
import json
import os
import time
import uuid
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr

from rwm_lab.config.scene import Scene
from rwm_lab.core.metrics import TrajectoryDensity
from rwm_lab.sim.families import POINTMASS_DT, family_of
from rwm_lab.sim.families import TRAIL_S as DMC_TRAIL_S
from rwm_lab.sim.session import StepRecord
from rwm_lab.sinks.blueprint import COLOURS, TWIN_COLOUR, Layout, blueprint
from rwm_lab.sinks.files import (
    FOOTER_BYTES,
    FOOTER_BYTES_PER_FLUSH,
    RESERVE_BYTES,
    RecordingWriteError,
    check_destination,
    default_recording_path,
    safe_file_stem,
)
from rwm_lab.sinks.labels import density_axis_labels
from rwm_lab.sinks.readback import EPISODE_START_ENTITY, IDENTITY_ENTITY, STATE_ENTITY, identity
from rwm_lab.sinks.record_static import log_static
from rwm_lab.sinks.trail import TRAIL_POINTS, Trail

__all__ = [
    "DMC_TRAIL_S",
    "POINTMASS_DT",
    "RESERVE_BYTES",
    "TRAIL_POINTS",
    "RecordingWriteError",
    "RerunRecorder",
    "check_destination",
    "default_recording_path",
    "density_conditions",
    "layout",
    "safe_file_stem",
    "trail_seconds",
]


def density_conditions(scene: Scene, twin: bool = False) -> tuple[str, ...]:
    """The density conditions a recording of `scene` is expected to fill: the unperturbed steps,
    the perturbed ones of the scene's controller and, with a twin, of No Adaptation. The file's
    final layout (at `close`) has exactly the conditions that got data."""
    conds = ["unperturbed", f"perturbed-{scene.controller.name}"]
    if twin and scene.controller.name != "none":
        conds.append("perturbed-none")
    return tuple(conds)


def layout(scene: Scene, twin: bool = False, conditions: tuple[str, ...] | None = None) -> Layout:
    """The `Layout` of a recording of `scene`."""
    run, env = scene.run, scene.env
    return Layout(
        planar=family_of(scene).reaching,
        conditions=density_conditions(scene, twin) if conditions is None else conditions,
        extent=run.density_extent,
        twin=twin,
        theory=run.theory,
        fell=not family_of(scene).reaching and env.domain == "humanoid",
        body="head" if env.domain == "humanoid" else "torso",
        trail_s=trail_seconds(scene),
    )


def trail_seconds(scene: Scene) -> float:
    """Seconds of trajectory in `task/path`: one trial (out and back) for a reach, else
    DMC_TRAIL_S (the task family's `trail_seconds`)."""
    return family_of(scene).trail_seconds(scene)


PUSH_ENTITY = "perturbation/push/"
"""Where a push with the mouse is logged (`rwm_lab.sinks.readback` reads it as an event)."""
SCALAR_TASK_VALUES = ("head_height", "forward_speed")
"""Task values recorded as `task/<key>` scalars when the environment reports them."""
POINT_ENTITIES = ("task/position", "task/target", "task/body")
"""2-D points: the point mass's puck and goal, a dm_control body's (0, height)."""
STRIP_ENTITIES = ("task/path",)
"""2-D line strips: the trajectory over the last `trail_s` seconds."""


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
        condition: str | None = None,
        env=None,
        state: bool = True,
        run_identity: dict | None = None,
    ):
        """`condition`: the condition's label (default: the scene's controller); `env`: the
        session's environment, whose state layout the identity names; `state=False` leaves
        out `replay/state` (what it costs: README, "Recordings"); `run_identity`: the identity
        already made (`readback.identity`), e.g. by a process that holds the env."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.failed: RecordingWriteError | None = None
        """The write failure that stopped this recording, if any."""
        self._low_space = False
        self._size = -1
        self._flushes = 0
        self._growth = 0
        """The most one flush grew the file so far, bytes."""
        self.scene = scene
        self.actuator_names = actuator_names
        self.planar = family_of(scene).reaching
        self.rec = rr.RecordingStream("rwm_lab", recording_id=str(uuid.uuid4()))
        self.rec.save(str(self.path), default_blueprint=blueprint(layout(scene, twin)))
        self.trail_s = trail_seconds(scene)
        self._trails: dict[str, Trail] = {}
        self.flush_every = flush_every
        self.flush_seconds = flush_seconds
        self._last_flush = time.monotonic()
        self._events: dict[str, list[tuple]] = defaultdict(list)
        self._push_texts: list[tuple[str, int, float, str]] = []
        self.twin = twin
        self._bufs: dict[str, dict[str, list]] = {p: defaultdict(list) for p in self._prefixes}
        run = scene.run
        self.density = TrajectoryDensity.from_config(run)
        self._density_axes = None
        self.steps_written = 0
        self.steps_seen = 0
        self._state_width = 0
        self.keep_state = state
        log_static(self.rec, scene, layout(scene), actuator_names, self._prefixes)
        ident = run_identity or identity(
            scene, condition or scene.controller.name, env, actuator_names
        )
        self.rec.log(IDENTITY_ENTITY, rr.AnyValues(identity=json.dumps(ident)), static=True)

    @property
    def _prefixes(self) -> tuple[str, ...]:
        return ("", "twin/") if self.twin else ("",)

    @property
    def _buf(self) -> dict[str, list]:
        """The main session's buffer (the twin's is `_bufs["twin/"]`)."""
        return self._bufs[""]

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
        if not self.keep_state:
            pass
        elif r.state is not None:
            b[STATE_ENTITY].append(r.state)
            self._state_width = len(r.state)
        elif self._state_width:  # keep one row per step: a step without a state is NaN
            b[STATE_ENTITY].append(np.full(self._state_width, np.nan))
        if r.episode_step == 0:
            self._events[f"{prefix}{EPISODE_START_ENTITY}"].append(
                (r.step, r.sim_time, float(r.episode), None)
            )
        for i, name in enumerate(self.actuator_names):
            b[f"perturbation/gain/{name}"].append(float(r.gains[i]))
            b[f"controller/ac/{name}"].append(float(r.ac[i]))
            b[f"action/executed/{name}"].append(float(r.action[i]))
        if self.planar:
            b["perturbation/rotation_deg"].append(r.angle_deg)
            b["task/position"].append(r.task["position"])
            b["task/target"].append(r.task["target"])
        trail = self._trails.setdefault(prefix, Trail(self.trail_s, relative=not self.planar))
        if self.planar:
            b["task/path"].append(trail.add(r, *r.task["position"]))
        elif "head_height" in r.task and "forward_speed" in r.task:
            b["task/path"].append(trail.add(r, None, r.task["head_height"]))
            b["task/body"].append((0.0, r.task["head_height"]))
        for key in SCALAR_TASK_VALUES:
            if key in r.task:
                b[f"task/{key}"].append(float(r.task[key]))
        for key, value in r.theory.items():
            b[f"theory/{key}"].append(value)
        if not prefix or r.perturbation_on:  # the twin adds its perturbed steps only
            cond = TrajectoryDensity.condition(r.perturbation_on, r.controller)
            self.density.add(r.obs, cond, r.z)
        if r.done or r.reach is not None or r.push is not None:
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
        if r.push is not None:  # at the step the push began
            at = (r.push.start_step, r.push.start_time)
            events[f"{prefix}{PUSH_ENTITY}force"].append((*at, r.push.peak_force, None))
            events[f"{prefix}{PUSH_ENTITY}duration"].append((*at, r.push.duration_s, None))
            self._push_texts.append((f"{prefix}{PUSH_ENTITY}body", *at, r.push.text()))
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
        for path, step, sim_time, text in self._push_texts:
            self.rec.send_columns(
                path,
                indexes=[
                    rr.TimeColumn("step", sequence=[step]),
                    rr.TimeColumn("sim_time", duration=[sim_time]),
                ],
                columns=rr.TextLog.columns(text=[text]),
            )
        self._push_texts = []

    def density_margin(self) -> int:
        """Empty bins around each density tensor: rerun's tensor view draws the dimension
        names over the image's top rows and left columns, which would hide a body that stays
        near the extent's edge."""
        return max(2, self.density.bins // 4)

    def density_dim_names(self) -> tuple[str, str]:
        """The density tensors' (row, column) names: the y and x axes and the ranges they span,
        margins included (rows run from the highest y down, columns from the lowest x)."""
        x, y = density_axis_labels(self.scene, self.density)
        x0, x1, y0, y1 = self.density.extent
        m = self.density_margin() / self.density.bins
        dx, dy = m * (x1 - x0), m * (y1 - y0)
        return f"{y}: {y1 + dy:.3g} to {y0 - dy:.3g}", f"{x}: {x0 - dx:.3g} to {x1 + dx:.3g}"

    def _log_density(self, step: int) -> None:
        self.rec.set_time("step", sequence=step)
        axes = density_axis_labels(self.scene, self.density), self.density.extent
        if self.density.counts and axes != self._density_axes:  # once fitted (latent-pca)
            (x, y), (x0, x1, y0, y1) = axes
            self.rec.log(
                "density/axes",
                rr.TextDocument(f"x: {x}, {x0:.3g} to {x1:.3g}; y: {y}, {y0:.3g} to {y1:.3g}"),
            )
            self._density_axes = axes
        dims, m = list(self.density_dim_names()), self.density_margin()
        for cond, counts in self.density.counts.items():
            # log(1 + steps per bin): a few dwelt-in bins no longer hide the rest of the path
            image = np.pad(np.log1p(counts), m)
            top = max(float(image.max()), 1e-6)  # the colour scale: 0 to this tensor's max
            self.rec.log(
                f"density/{cond}", rr.Tensor(image, dim_names=dims, value_range=[0.0, top])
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
        """Raise the failure; `{steps}` in `message` becomes the steps the file keeps, counted
        again when `close` has ended it."""
        self._message = message
        self.failed = RecordingWriteError(
            code, message.replace("{steps}", str(self.steps_written)), str(self.path)
        )
        raise self.failed

    def _reserve(self, margin: float = 1.25) -> int:
        """Free bytes a flush needs: the flush (the largest seen, or twice the buffered values'
        raw size: measured 0.7-1.1 times a flush) and the footer `close` writes."""
        raw = sum(len(v) * max(np.asarray(v[-1], dtype=object).size, 1) * 8
                  for b in self._bufs.values() for v in b.values() if v)  # fmt: skip
        flush = max(self._growth, 2 * raw)
        return int(FOOTER_BYTES + FOOTER_BYTES_PER_FLUSH * self._flushes + margin * flush)

    def _free(self) -> int | None:
        try:
            st = os.statvfs(self.path.parent)
        except OSError:
            return None
        return st.f_bavail * st.f_frsize

    def _check_space(self) -> None:
        free, reserve = self._free(), self._reserve()
        if free is not None and free < reserve:
            self._low_space = True
            self._fail(
                f"disk full: {free // 1024} kB left on the file system (the recording keeps "
                f"{reserve // 1024} kB for its end); stopped after {{steps}} steps, the file "
                "is closed and readable",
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
                "(disk full or I/O error); stopped after {steps} steps"
            )
        if self._size >= 0:  # the first flush also carries the static part: not counted
            grew = size - self._size
            self._growth = max(self._growth, grew)
        self._flushes += 1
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
            if key == STATE_ENTITY:  # one float64 vector per step, read back by readback.py
                state = np.asarray(values, dtype=np.float64)
                # as an Arrow fixed-size list: rerun converts a NumPy batch value by value
                # (~50 us a row), this one in one go (~0.1 us)
                rows = pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), state.shape[1])
                self.rec.send_columns(path, indexes=idx, columns=rr.AnyValues.columns(state=rows))
            elif key in STRIP_ENTITIES:
                cols = rr.LineStrips2D.columns(strips=values)
                self.rec.send_columns(path, indexes=idx, columns=cols.partition([1] * n))
            elif key in POINT_ENTITIES:
                pts = np.asarray(values, dtype=np.float32).reshape(n, 2)
                if key == "task/body":  # colour and size are static
                    cols = rr.Points2D.columns(positions=pts)
                else:
                    radius = 0.004 if key == "task/position" else 0.006
                    rgb = COLOURS["task/path" if key == "task/position" else key]
                    colour = TWIN_COLOUR if prefix else rgb
                    cols = rr.Points2D.columns(
                        positions=pts,
                        radii=np.full(n, radius, np.float32),
                        colors=np.tile(colour, (n, 1)).astype(np.uint8),
                    )
                self.rec.send_columns(path, indexes=idx, columns=cols.partition([1] * n))
            else:
                self.rec.send_columns(
                    path, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(values))
                )
        self._bufs[prefix] = defaultdict(list)

    def filled_conditions(self) -> tuple[str, ...]:
        """The density conditions that hold data, in the layout's order."""
        known = density_conditions(self.scene, twin=True)
        have = set(self.density.counts)
        return tuple(c for c in known if c in have) + tuple(sorted(have - set(known)))

    def close(self) -> None:
        """Flush everything buffered and finish the file with its footer (safe to call twice).

        After a write failure only what the reserve can hold is written: the buffered steps
        and the footer when the disk was about to fill, nothing more after a failed write."""
        if self.rec is None:
            return
        rec = self.rec
        try:
            if self.failed is None or self._low_space:
                if any(b["step"] for b in self._bufs.values()) and self._fits_at_close():
                    self._send()
                if self.density.counts and self.failed is None:
                    self._log_density(self.steps_written - 1)
                if self.failed is None:  # the final layout: a density view per filled condition
                    rec.send_blueprint(
                        blueprint(layout(self.scene, self.twin, self.filled_conditions()))
                    )
            rec.flush(timeout_sec=30.0)
        finally:
            rec.disconnect()
            self.rec = None
            if self.failed is not None:  # the message says what the file keeps
                self.failed.strerror = self._message.replace("{steps}", str(self.steps_written))

    def _fits_at_close(self) -> bool:
        """Whether the buffered steps and the footer fit (else the file ends at the last flush,
        every message whole, rather than with half a message)."""
        free = self._free()
        return self.failed is None or (free is not None and free >= self._reserve(1.1))
