"""Reading the agents' checkpoints: weights-only safetensors files, never a pickle."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors import safe_open


class CheckpointError(ValueError):
    """A checkpoint is missing, cannot be read, or does not fit the scene."""


def read_safetensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and metadata of a safetensors file; CheckpointError naming the file and the
    tensors if any holds NaN or inf (weights that would only drive the agent off a cliff)."""
    with safe_open(str(path), framework="pt") as f:
        names = list(f.keys())  # safe_open is not iterable
        tensors, meta = {k: f.get_tensor(k) for k in names}, dict(f.metadata() or {})
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not v.isfinite().all()]
    if bad:
        more = f" and {len(bad) - 4} more" if len(bad) > 4 else ""
        raise CheckpointError(
            f"{path}: tensors {', '.join(bad[:4])}{more} hold NaN or inf; accepted: finite "
            "weights (train or export it again)"
        )
    return tensors, meta


def load_checked_path(scene) -> Path:
    """The scene's `agent.checkpoint`, or a CheckpointError saying how to make it."""
    path = scene.checkpoint_path()
    if not path.is_file():
        raise CheckpointError(
            f"scene {scene.name!r}: checkpoint {str(path)!r} does not exist; "
            "train it (rwm-lab train ...) or set agent.checkpoint to an existing file"
        )
    return path


def unreadable(scene, what: str, path: Path, exc: Exception, fix: str) -> CheckpointError:
    """The one message for a checkpoint file that exists but cannot be parsed."""
    return CheckpointError(
        f"scene {scene.name!r}: {what} {str(path)!r} cannot be read "
        f"({type(exc).__name__}: {exc}); {fix}"
    )
