"""What a study keeps when it is stopped: its finished units (a condition's run, a seed's trace)
stay in the out-dir, each written atomically as it finished, and a partial summary
`<name>.partial.json` says that the study is partial, which units are done and which are
missing. The same command with the same out-dir goes on from there (it reuses the finished
units and says so) and removes the partial summary once the full one is written.

A full disk while a unit is written ends the study with one line naming the file and what was
kept (`sinks.files.WriteFailed`).
"""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Callable
from pathlib import Path

from rwm_lab.config.program import shielded, signal_seen, stopped_signal
from rwm_lab.sinks.files import write_failed


def atomic_write_bytes(path: Path, write: Callable[[Path], object]) -> None:
    """`write(tmp)` to a hidden temporary file beside `path`, then rename it over `path`; a
    failure removes the temporary file and leaves `path` as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, lambda tmp: tmp.write_text(text))


def partial_path(out_dir: Path, name: str) -> Path:
    """Where the partial summary of study `name` (`<scene>-protocol`, ...) goes."""
    return Path(out_dir) / f"{name}.partial.json"


def write_partial(path: Path, command: str, done: list[dict], missing: list[dict], **extra) -> None:
    """The partial summary at `path`: which units are done, which missing, and how to go on.
    Written whatever signals come meanwhile (the process's watchdog bounds it)."""
    sig = signal.Signals(stopped_signal()).name if signal_seen else None
    summary = {
        "partial": True,
        "stopped_by": sig,  # None: still running, or killed before it could say
        "command": command,
        "done": done,
        "missing": missing,
        "go_on": "run the same command with the same out-dir: the finished units are reused",
        **extra,
    }
    with shielded():
        atomic_write_text(path, json.dumps(summary, indent=2) + "\n")


def report_partial(path: Path, done: int, total: int, unit: str) -> None:
    """One line on what was kept."""
    sig = signal.Signals(stopped_signal()).name
    print(
        f"interrupted ({sig}): {done} of {total} {unit} finished and kept in {path.parent}; "
        f"partial summary {path} (the same command with the same out-dir goes on from there)",
        flush=True,
    )


def resuming(path: Path, what: str) -> bool:
    """True (and a note) when an earlier run of this study stopped and left `path`."""
    if not path.is_file():
        return False
    print(f"resuming the interrupted {what} ({path}): finished units are reused", flush=True)
    return True


def disk_full(exc: BaseException, path: Path, kept: str) -> OSError:
    """The one-line error for a failed write of `path` (`sinks.files.write_failed`)."""
    return write_failed(exc, path, kept)
