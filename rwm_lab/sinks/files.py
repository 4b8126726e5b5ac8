"""Where a recording may be written: the destination checked before a run, default names
inside the recordings folder, and the error a failed write raises."""

from __future__ import annotations

import errno
import os
import re
import time
import uuid
from pathlib import Path

RESERVE_BYTES = 384 * 1024
"""Free space kept on the recording's file system for the last buffer and the footer, per
session recorded (a twin doubles the buffer): ~200 kB measured at a full disk, with margin."""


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
