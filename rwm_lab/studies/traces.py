"""The trace store: per-step arrays of one run, the one fingerprint of what made them, and
their files.

A `Trace` is what `experiment`, `sweep` and the studies keep of a run (reward, latent error,
|a_c|, perturbation ON, cycle per agent step). `fingerprint` names what a trace was made with:
the scene's sections (all of them), the condition, seed and steps, the agent's checkpoint files
and the lab's source code. A stored trace is reused only under the same fingerprint, so a
finished run is never repeated and a changed setting, checkpoint or code is never mistaken for
the old one. `save_trace` writes atomically (a killed run never leaves half a file behind) and
`load_trace` gives None, with a note, for a damaged file or another fingerprint.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rwm_lab.config.scene import Scene
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session, StepRecord

TRACE_FIELDS = ("reward", "latent_error", "ac_norm", "on", "cycle")
"""The per-step arrays of a `Trace`."""


@dataclass
class Trace:
    """Per-step arrays of one run."""

    reward: np.ndarray
    latent_error: np.ndarray
    ac_norm: np.ndarray
    on: np.ndarray
    cycle: np.ndarray
    wall_s: float

    @classmethod
    def collect(cls, session: Session, steps: int, sinks=()) -> Trace:
        """Run `session` for `steps` agent steps through `run`, keeping the per-step arrays."""
        rows: list[tuple] = []

        def sink(r: StepRecord) -> None:
            rows.append(
                (r.reward, r.latent_error, float(np.linalg.norm(r.ac)), r.perturbation_on, r.cycle)
            )

        t = time.perf_counter()
        run(session, steps, (sink, *sinks))
        wall = time.perf_counter() - t
        a = np.array(rows, dtype=np.float64)
        return cls(a[:, 0], a[:, 1], a[:, 2], a[:, 3] > 0.5, a[:, 4].astype(int), wall)

    def arrays(self) -> dict[str, np.ndarray]:
        """The trace as plain arrays (what `save_trace` stores and `as_trace` reads)."""
        return {**{k: getattr(self, k) for k in TRACE_FIELDS}, "wall_s": np.float64(self.wall_s)}


def as_trace(result: dict) -> Trace:
    """The `Trace` in a stored result's arrays."""
    return Trace(**{k: result[k] for k in TRACE_FIELDS}, wall_s=float(result["wall_s"]))


@functools.cache
def code_hash() -> str:
    """sha256 of the lab's source (every .py and asset under rwm_lab/, by relative path)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted([*root.rglob("*.py"), *root.glob("assets/*")]):
        if "__pycache__" in p.parts or not p.is_file():
            continue
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


@functools.cache
def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "missing"


def fingerprint(scene: Scene, condition: str, seed: int, steps: int) -> str:
    """What a trace was made with: the scene's sections (all of them; not `[controller]` for
    No Adaptation, which ignores it), the condition, seed and steps, the agent's checkpoint
    files and the lab's code."""
    from rwm_lab.sim.conditions import parse_condition

    fields = parse_condition(condition)[0].fields
    sections = ("env", "agent", "controller", "perturbation", "run")
    if condition == "none":
        sections = tuple(k for k in sections if k != "controller")
    parts = {
        "scene": {k: dataclasses.asdict(getattr(scene, k)) for k in sections},
        "condition": [condition, sorted(fields.items())],
        "run": [seed, steps],
        "files": [
            _file_hash(scene.checkpoint_path()) if scene.agent.checkpoint else "",
            _file_hash(scene.world_model_path()) if scene.agent.world_model else "",
        ],
        "code": code_hash(),
    }
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def save_trace(path: Path, result: dict, key: str, settings: dict) -> None:
    """Store `result` (arrays: a trace's and any others) under fingerprint `key`, with the
    `settings` it was run with, atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    try:
        np.savez(tmp, settings=json.dumps(settings), fingerprint=key, **result)
        os.replace(tmp, path)
    except BaseException:  # a full disk, a signal: no half file left behind
        tmp.unlink(missing_ok=True)
        raise


def load_trace(path: Path, key: str | None = None) -> dict | None:
    """The arrays stored at `path`, or None (with a note) when the file is damaged or was made
    under another fingerprint than `key`. A file from before fingerprints were stored in it is
    read as it is when its name is the fingerprint (a sweep's), else with a note."""
    try:
        with np.load(path) as d:
            out = {k: d[k] for k in d.files if k not in ("settings", "fingerprint", "digest")}
            saved = str(d["fingerprint"]) if "fingerprint" in d.files else None
            legacy = "digest" in d.files
    except (OSError, ValueError, EOFError) as exc:  # damaged: run it again
        print(f"note: {path} unreadable ({exc}); the run is made again", file=sys.stderr)
        return None
    if key is None or saved == key or (saved is None and path.stem == key):
        return out
    if saved is None and not legacy:
        print(f"note: {path} predates trace fingerprints; reused as it is")
        return out
    print(f"note: {path} was made with other settings, checkpoints or code: not reused")
    return None
