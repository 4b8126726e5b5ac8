"""Reading a recording back: what replay, export and video need from an `.rrd` the lab wrote.

A recording keeps, beside its plotted series, what it takes to draw the run again:
- `replay/identity` (static): the format's name and version, the rwm-lab version, the scene as
  it ran (every section's values after `--set`, `--controller`, `--seed`), the scene file's own
  text, the condition, the seed, the actuators, the state's layout and the sha256 of each
  checkpoint the agent read;
- `replay/state` (every agent step): the environment's `get_state()` after the step, float64
  (dm_control: qpos then qvel; the point mass: its x, y, then vx, vy); `twin/replay/state` for a
  No-Adaptation twin;
- `episode/start` (at each episode's first step): the episode's number.

`load_recording(path)` reads it into a `Recording`: the state and every per-step scalar as
arrays on the same rows (one per recorded agent step), the events the timeline jumps between,
and the scene rebuilt from the stored values. A file that is not a recording, a recording of
another version, or one that lacks what replay needs is refused with a `RecordingError`, a
one-line message that names what is wrong.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rwm_lab.config.scene import PROJECT_DIR, Scene, SceneError, scene_from_dict
from rwm_lab.sinks.rrd import MAGIC, RrdReadError, read_rrd

__all__ = [
    "EVENT_KINDS",
    "FORMAT",
    "IDENTITY_ENTITY",
    "RECORDING_VERSION",
    "STATE_ENTITY",
    "Event",
    "Recording",
    "RecordingError",
    "identity",
    "load_recording",
]

FORMAT = "rwm-lab-recording"
RECORDING_VERSION = 1
"""Raised whenever what replay reads changes meaning; a reader refuses any other version."""
IDENTITY_ENTITY = "replay/identity"
STATE_ENTITY = "replay/state"
EPISODE_START_ENTITY = "episode/start"
PUSH_PREFIX = "perturbation/push/"
EVENT_KINDS = ("perturbation-on", "perturbation-off", "fall", "episode-start", "guard", "push")


class RecordingError(ValueError):
    """A file that cannot be replayed; the message is one line naming what is wrong."""


@dataclass(frozen=True)
class Event:
    step: int
    """The agent step (the `step` timeline) the event happened at."""
    kind: str
    """One of EVENT_KINDS."""
    text: str
    """What a person reads next to the timeline."""


# ---- writing: the identity a recorder logs once ------------------------------------------------
_SHA_CACHE: dict[tuple[str, int, int], str] = {}


def file_sha256(path: Path) -> str:
    """The file's sha256 (cached on path, size and modification time: the panel opens many
    recordings of the same checkpoints)."""
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _SHA_CACHE:
        h = hashlib.sha256()
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _SHA_CACHE[key] = h.hexdigest()
    return _SHA_CACHE[key]


def checkpoint_hashes(scene: Scene) -> dict[str, str]:
    """{path as the scene names it: sha256} for the checkpoint and world model it reads."""
    out = {}
    for name, p in ((scene.agent.checkpoint, scene.checkpoint_path()),
                    (scene.agent.world_model, scene.world_model_path())):  # fmt: skip
        if name and p.is_file():
            out[name] = file_sha256(p)
    return out


def _scene_values(scene: Scene) -> dict:
    """The scene's sections as plain values (a table `scene_from_dict` reads back)."""
    data = {"name": scene.name, "description": scene.description}
    for section in ("env", "agent", "controller", "perturbation", "run"):
        data[section] = dataclasses.asdict(getattr(scene, section))
    return data


def state_layout(env) -> dict:
    """What `get_state()`'s columns are, for a reader."""
    model = env.model
    return {"kind": type(env).__name__, "nq": int(model.nq), "nv": int(model.nv)}


def identity(scene: Scene, condition: str, env=None, actuator_names=()) -> dict:
    """What a recording says once about the run: enough to rebuild the scene and to tell
    which model and which code produced it."""
    from rwm_lab import __version__

    try:
        text = scene.path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        text = ""
    return {
        "format": FORMAT,
        "version": RECORDING_VERSION,
        "rwm_lab_version": __version__,
        "scene_name": scene.name,
        "scene_file": str(scene.path),
        "scene_text": text,
        "scene": _scene_values(scene),
        "condition": condition,
        "seed": int(scene.run.seed),
        "actuators": list(actuator_names),
        "state": state_layout(env) if env is not None else None,
        "checkpoints": checkpoint_hashes(scene),
    }


# ---- reading ------------------------------------------------------------------------------------
@dataclass
class Recording:
    """One recording read back; every per-step array has one row per recorded agent step."""

    path: Path
    scene: Scene
    """The scene as it ran, rebuilt from the values stored in the file."""
    condition: str
    seed: int
    steps: np.ndarray
    """(T,) int: the agent step of each row (a panel recording starts where it was started)."""
    sim_time: np.ndarray
    """(T,) float: simulated seconds at each row."""
    state: np.ndarray
    """(T, n) float64: the env's `get_state()` after each step (`env.set_state(state[k])`)."""
    twin_state: np.ndarray | None
    """(T, n) of the No-Adaptation twin, or None when no twin was recorded."""
    scalars: dict[str, np.ndarray]
    """Entity path (no leading slash) -> (T,) float, NaN where a row has no value."""
    points: dict[str, np.ndarray]
    """2-D point entities (`task/position`, `task/target`, `task/body`) -> (T, 2), NaN if none."""
    events: list[Event]
    """In step order."""
    identity: dict = field(default_factory=dict)
    """The stored identity (rwm-lab version, scene text, checkpoint sha256s, ...)."""
    complete: bool = True
    """False when the file has no footer (the run was killed before the file was closed): it
    holds the steps written until then."""

    @property
    def actuator_names(self) -> tuple[str, ...]:
        return tuple(self.identity.get("actuators", ()))

    @property
    def checkpoints(self) -> dict[str, str]:
        return dict(self.identity.get("checkpoints", {}))

    @property
    def rwm_lab_version(self) -> str:
        return str(self.identity.get("rwm_lab_version", ""))

    def __len__(self) -> int:
        return len(self.steps)

    def step_index(self, step: int) -> int:
        """The row of agent step `step`: its own row, else the last row before it (clipped to
        the first and last rows)."""
        k = int(np.searchsorted(self.steps, step, side="right")) - 1
        return min(max(k, 0), len(self.steps) - 1)

    def events_of(self, kind: str) -> list[Event]:
        return [e for e in self.events if e.kind == kind]

    def next_event(self, step: int) -> Event | None:
        """The first event after `step`, or None."""
        return next((e for e in self.events if e.step > step), None)

    def previous_event(self, step: int) -> Event | None:
        """The last event before `step`, or None."""
        return next((e for e in reversed(self.events) if e.step < step), None)


def _fail(path: Path, why: str) -> RecordingError:
    return RecordingError(f"{path}: {why}")


def _read_chunks(path: Path) -> dict:
    """Entity path (no leading slash) -> its chunks, or a RecordingError saying what the file is."""
    if not path.exists():
        raise _fail(path, "no such file; accepted: an .rrd recording written by `rwm-lab record`")
    if not path.is_file():
        raise _fail(path, "is not a regular file; accepted: an .rrd recording")
    with path.open("rb") as f:
        head = f.read(4)
    if head != MAGIC:  # anything else is not a rerun recording at all
        raise _fail(
            path, "is not a rerun recording (.rrd); accepted: a file `rwm-lab record` wrote"
        )
    try:
        contents = read_rrd(path)
    except RrdReadError as exc:
        raise _fail(path, f"is truncated or damaged, not a whole recording ({exc})") from None
    # a file without its footer (a run killed before `close`) keeps every whole step it wrote
    return {"": contents.footer, **contents.entities}


def _first_value(chunks: list, column: str):
    for c in chunks:
        rb = c.to_record_batch()
        if column in rb.schema.names:
            cell = rb.column(column)[0].as_py()
            return cell[0] if isinstance(cell, list) and cell else cell
    return None


def _temporal(chunks: list, column: str) -> tuple[np.ndarray, list, np.ndarray | None]:
    """(steps, values per row, sim_time seconds or None) of one component over all chunks."""
    steps, values, times = [], [], []
    have_time = True
    for c in chunks:
        if c.is_static:
            continue
        rb = c.to_record_batch()
        names = rb.schema.names
        if column not in names or "step" not in names:
            continue
        steps.append(rb.column("step").to_numpy(zero_copy_only=False))
        values.extend(rb.column(column).to_pylist())
        if "sim_time" in names:
            t = rb.column("sim_time").cast("int64").to_numpy(zero_copy_only=False)
            times.append(t / 1e9)
        else:
            have_time = False
    if not steps:
        return np.zeros(0, np.int64), [], None
    return (
        np.concatenate(steps).astype(np.int64),
        values,
        np.concatenate(times) if have_time and times else None,
    )


def _state(chunks: list, path: Path, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    steps, rows, times = _temporal(chunks, "state")
    if not len(steps):
        raise _fail(path, f"has no rows of {entity} (the body's state per step)")
    order = np.argsort(steps, kind="stable")
    try:
        state = np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)[order]
    except ValueError:
        raise _fail(path, f"{entity}: rows of different lengths") from None
    t = times[order] if times is not None else np.full(len(steps), np.nan)
    return steps[order], state, t


def _on_rows(steps: np.ndarray, at: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values logged at steps `at`, placed on the rows `steps` (NaN elsewhere)."""
    out = np.full((len(steps), *values.shape[1:]), np.nan)
    if len(at):
        k = np.searchsorted(steps, at)
        ok = (k < len(steps)) & (steps[np.minimum(k, len(steps) - 1)] == at)
        out[k[ok]] = values[ok]
    return out


def _series(entities: dict[str, list], steps: np.ndarray) -> tuple[dict, dict]:
    scalars, points = {}, {}
    for name, chunks in entities.items():
        for column, target, width in (("Scalars:scalars", scalars, 1), ("Points2D:positions", points, 2)):  # fmt: skip
            at, rows, _ = _temporal(chunks, column)
            if not len(at):
                continue
            vals = np.full((len(rows), width), np.nan)
            for i, row in enumerate(rows):
                if row:
                    flat = np.ravel(np.asarray(row, dtype=np.float64))
                    vals[i, : min(width, flat.size)] = flat[:width]
            vals = vals[:, 0] if width == 1 else vals
            target[name] = _on_rows(steps, at, vals)
    return scalars, points


def _events(entities: dict[str, list], steps: np.ndarray, scalars: dict) -> list[Event]:
    ev: list[Event] = []
    on = scalars.get("perturbation/on")
    if on is not None:
        was = 0.0
        for k, v in enumerate(on):
            if np.isnan(v):
                continue
            if v > 0.5 and was <= 0.5:
                ev.append(Event(int(steps[k]), "perturbation-on", "perturbation on"))
            elif v <= 0.5 and was > 0.5:
                ev.append(Event(int(steps[k]), "perturbation-off", "perturbation off"))
            was = v
    fell = scalars.get("episode/fell")
    if fell is not None:
        for k in np.flatnonzero(fell > 0.5):
            ev.append(Event(int(steps[k]), "fall", "the body fell"))
    start = scalars.get(EPISODE_START_ENTITY)
    if start is not None:
        for k in np.flatnonzero(~np.isnan(start)):
            ev.append(Event(int(steps[k]), "episode-start", f"episode {int(start[k])} starts"))
    resets = scalars.get("controller/resets")
    if resets is not None:
        prev = np.concatenate([[resets[0] if len(resets) else 0.0], resets[:-1]])
        for k in np.flatnonzero(resets > prev):
            ev.append(Event(int(steps[k]), "guard", f"divergence guard (event {int(resets[k])})"))
    ev += _push_events(entities)
    order = {k: i for i, k in enumerate(EVENT_KINDS)}
    return sorted(ev, key=lambda e: (e.step, order[e.kind]))


def _push_events(entities: dict[str, list]) -> list[Event]:
    """One event per push with the mouse (`perturbation/push/...`, logged at the step the push
    began), its text the push's own description where one was logged."""
    steps: set[int] = set()
    texts: dict[int, list[str]] = {}
    for name, chunks in entities.items():
        if not name.startswith(PUSH_PREFIX):
            continue
        for c in chunks:
            rb = c.to_record_batch()
            if c.is_static or "step" not in rb.schema.names:
                continue
            text = next((n for n in rb.schema.names if n.endswith(":text")), None)
            cells = rb.column(text).to_pylist() if text else [None] * rb.num_rows
            for s, cell in zip(rb.column("step").to_pylist(), cells, strict=True):
                steps.add(int(s))
                if cell:
                    texts.setdefault(int(s), []).append(
                        str(cell[0] if isinstance(cell, list) else cell)
                    )
    return [Event(s, "push", "push: " + "; ".join(texts[s]) if s in texts else "push") for s in sorted(steps)]  # fmt: skip


def _scene(ident: dict, path: Path) -> Scene:
    data = ident.get("scene")
    if not isinstance(data, dict):
        raise _fail(path, f"{IDENTITY_ENTITY} has no scene values; replay needs the scene")
    try:
        return scene_from_dict(
            json.loads(json.dumps(data)), Path(ident.get("scene_file") or PROJECT_DIR)
        )
    except (SceneError, TypeError, ValueError) as exc:
        raise _fail(path, f"its scene does not load in this rwm-lab ({exc})") from None


def load_recording(path: str | Path) -> Recording:
    """Read the recording at `path` (a RecordingError, one line, when it cannot be replayed)."""
    path = Path(path)
    entities = _read_chunks(path)
    complete = entities.pop("")
    if not entities:
        raise _fail(path, "holds no data (an empty or truncated recording)")
    ident_chunks = entities.get(IDENTITY_ENTITY)
    missing = [e for e in (IDENTITY_ENTITY, STATE_ENTITY) if e not in entities]
    if missing:
        what = {IDENTITY_ENTITY: "the scene and model identity", STATE_ENTITY: "the body's state per step"}  # fmt: skip
        names = ", ".join(f"{m} ({what[m]})" for m in missing)
        raise _fail(
            path,
            f"lacks what replay needs: {names}; record it again with this rwm-lab "
            "(`rwm-lab record SCENE`)",
        )
    raw = _first_value(ident_chunks, "identity")
    try:
        ident = json.loads(raw) if isinstance(raw, str) else None
    except json.JSONDecodeError:
        ident = None
    if not isinstance(ident, dict) or ident.get("format") != FORMAT:
        raise _fail(path, f"{IDENTITY_ENTITY} is not an rwm-lab identity; accepted: a file `rwm-lab record` wrote")  # fmt: skip
    if ident.get("version") != RECORDING_VERSION:
        raise _fail(
            path,
            f"is a recording of format version {ident.get('version')!r} (rwm-lab "
            f"{ident.get('rwm_lab_version', '?')}); this rwm-lab reads version {RECORDING_VERSION}",
        )
    steps, state, sim_time = _state(entities[STATE_ENTITY], path, STATE_ENTITY)
    twin_state = None
    if f"twin/{STATE_ENTITY}" in entities:
        t_steps, t_state, _ = _state(entities[f"twin/{STATE_ENTITY}"], path, f"twin/{STATE_ENTITY}")
        twin_state = _on_rows(steps, t_steps, t_state)
    scalars, points = _series(entities, steps)
    return Recording(
        path=path,
        scene=_scene(ident, path),
        condition=str(ident.get("condition", "")),
        seed=int(ident.get("seed", 0)),
        steps=steps,
        sim_time=sim_time,
        state=state,
        twin_state=twin_state,
        scalars=scalars,
        points=points,
        events=_events(entities, steps, scalars),
        identity=ident,
        complete=complete,
    )
