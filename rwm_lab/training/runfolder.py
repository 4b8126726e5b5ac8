"""What every trainer shares: its run folder's files (atomic JSON, checkpoints, resume state)
and the provenance written into manifests."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path


def atomic_write_json(path: Path, obj) -> None:
    """Write JSON so that a reader (or a crash) never sees half a file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def git_commit() -> str:
    """The lab's git commit, or "unknown" outside a checkout."""
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
