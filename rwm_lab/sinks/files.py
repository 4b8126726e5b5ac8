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
"""The first guess of one flush's size per session recorded (a twin doubles it), until two
flushes are measured (a walker's 256 steps: ~270 kB; a point mass's: ~130 kB)."""
FOOTER_BYTES = 192 * 1024
"""Free space kept for the footer `close` writes: ~140-155 kB measured after 40 flushes
(point mass, walker), with margin; plus `FOOTER_BYTES_PER_FLUSH` for each flush written."""
FOOTER_BYTES_PER_FLUSH = 1024


class RecordingWriteError(OSError):
    """The recording could not be written (full disk, I/O error); the run must stop."""


class WriteFailed(OSError):
    """A result (a trace, a checkpoint, a summary) could not be written: the message names the
    file, why, and what was kept."""


def write_failed(exc: BaseException, path: str | Path, kept: str) -> WriteFailed:
    """The one-line error for a failed write of `path` (`exc`: the OSError, or the
    RuntimeError torch's zip writer raises on a full disk), saying what was kept."""
    code = getattr(exc, "errno", None)
    try:
        full = os.statvfs(Path(path).parent).f_bavail == 0
    except OSError:
        full = False
    if code in (errno.ENOSPC, errno.EDQUOT) or full:
        why = "disk full"
    else:
        why = getattr(exc, "strerror", None) or f"{type(exc).__name__}: {exc}"
    return WriteFailed(code or errno.EIO, f"{why} while writing it; kept: {kept}", str(path))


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
    while path.exists() or path.with_name(path.name + ".lock").exists():  # or being written
        k += 1
        path = base / f"{stem}-{k}.rrd"
    if path.resolve().parent != base:  # cannot happen with a safe stem; kept as the rule
        raise ValueError(f"recording name {path.name!r} would leave {base}")
    return path


def claim(path: str | Path) -> Path:
    """Claim `path` for this process until it exits: `<path>.lock`, made with O_EXCL and holding
    the process id, so that a second writer to the same path is refused at once
    (FileExistsError naming the other process); a lock whose process is gone is taken over.
    The lock goes with the process (`atexit`); returns the lock's path."""
    import atexit

    lock = Path(path).with_name(Path(path).name + ".lock")
    mine = os.getpid()
    tmp = lock.with_name(f".{lock.name}.{mine}.{uuid.uuid4().hex[:8]}")
    tmp.write_text(str(mine))  # linked into place whole: a reader never sees an empty lock
    try:
        for _ in range(2):
            try:
                os.link(tmp, lock)
            except FileExistsError:
                other = _lock_owner(lock)
                if other is not None and other != mine:
                    raise FileExistsError(
                        errno.EEXIST,
                        f"another rwm-lab (process {other}) is writing it now; wait for it to "
                        "end or choose another --out",
                        str(path),
                    ) from None
                lock.unlink(missing_ok=True)  # its process is gone: take it over
                continue
            atexit.register(_release, lock, mine)
            return lock
    finally:
        tmp.unlink(missing_ok=True)
    raise FileExistsError(errno.EEXIST, "is claimed by another writer", str(path))


def _release(lock: Path, pid: int) -> None:
    if _lock_owner(lock) == pid:
        lock.unlink(missing_ok=True)


def _lock_owner(lock: Path) -> int | None:
    """The live process holding `lock`, or None (no lock, unreadable, or its process gone)."""
    try:
        pid = int(lock.read_text().strip() or "0")
    except (OSError, ValueError):
        return None
    if pid <= 0:
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return pid
    return pid
