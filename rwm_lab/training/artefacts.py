"""What the trainers may write, and what they refuse to ship.

The files in `checkpoints/` are the lab's shipped artefacts, read-only to its own commands: no
trainer writes there unless the user names the path (`--export-to`, `--out`), and a file that
exists (or its manifest) is replaced only with `--overwrite`. Without `--export-to`,
`--export-only` writes inside the run folder. A result that is not finite, or that falls below
its trainer's sanity floor, is never exported: `ExportRefused`, one line naming the numbers
(exit 2); the run folder keeps everything.

The floors:

- every exported tensor finite (all trainers; `agents.checkpoint.read_safetensors` refuses a
  non-finite file at load too);
- `train walker`: the exported evaluation's mean return at least the untrained policy's (the
  run's initial weights, the same seed and evaluation episodes);
- `train world-model`: finite weights, losses and validation errors, and the H-step validation
  error no worse than predicting no change (`nmse_H <= 1`, `fit_world_model.validate`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path

from rwm_lab.agents.checkpoint import CheckpointError, read_safetensors
from rwm_lab.config.options import UsageError
from rwm_lab.config.scene import PROJECT_DIR

SHIPPED_DIR = PROJECT_DIR / "checkpoints"
"""The folder of the shipped weights and manifests."""

NMSE_FLOOR = 1.0
"""A world model is exported only if its H-step validation error is at most this fraction of
the persistence baseline's (predicting no change)."""


class ExportRefused(UsageError):
    """A destination that may not be written, or a result that may not be shipped."""


def is_shipped(path: str | Path) -> bool:
    """Whether `path` lies inside the lab's `checkpoints/` folder."""
    try:
        Path(path).resolve().relative_to(SHIPPED_DIR.resolve())
    except ValueError:
        return False
    return True


def check_destination(
    path: str | Path, overwrite: bool, named: bool, option: str = "--export-to"
) -> Path:
    """`path` if the command may write weights (and the manifest `.json`) there: not a shipped
    file unless the user named it (`named`), not a folder, and not an existing file unless
    `overwrite`; else ExportRefused saying what is accepted."""
    path = Path(path)
    if not named and is_shipped(path):
        raise ExportRefused(
            f"{path} is inside the lab's checkpoints/ folder, which no command writes by "
            f"default; accepted: name the file with {option} PATH (--overwrite to replace a "
            "file that exists)"
        )
    if path.is_dir():
        raise ExportRefused(f"{option} {path} is a folder; accepted: a file path (.safetensors)")
    existing = [p for p in (path, path.with_suffix(".json")) if p.exists()]
    if existing and not overwrite:
        raise ExportRefused(
            f"{existing[0]} exists and is not replaced; accepted: another {option} PATH, or "
            "--overwrite to replace it"
        )
    return path


def export_destination(
    run: Path, export_to: str | None, default_name: str, overwrite: bool
) -> Path:
    """Where `--export-only` writes: `--export-to` if given, else `default_name` inside the run
    folder; checked by `check_destination`."""
    if export_to:
        return check_destination(Path(export_to), overwrite, named=True)
    return check_destination(Path(run) / default_name, overwrite, named=False)


def nonfinite(values: dict) -> list[str]:
    """The names among `values` (numbers or tensors) that hold NaN or inf."""
    bad = []
    for name, v in values.items():
        if hasattr(v, "is_floating_point"):
            import torch

            if v.is_floating_point() and not bool(torch.isfinite(v).all()):
                bad.append(name)
        elif isinstance(v, (int, float)) and not math.isfinite(v):
            bad.append(name)
    return bad


def shorten(names: list[str], most: int = 4) -> str:
    """`names` joined, the first `most` of them and a count of the rest."""
    more = f" and {len(names) - most} more" if len(names) > most else ""
    return ", ".join(names[:most]) + more


def export_checked(dest: Path, write: Callable[[Path], object]) -> None:
    """`write(tmp)` weights to a temporary file beside `dest`, read it back and rename it over
    `dest` only if every tensor is finite; else the temporary file is removed and
    ExportRefused names the tensors."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".tmp")
    write(tmp)
    try:
        read_safetensors(tmp)
    except CheckpointError as exc:
        tmp.unlink(missing_ok=True)
        raise ExportRefused(f"{dest} not written: {exc}".replace(f"{tmp}: ", "")) from None
    os.replace(tmp, dest)


def check_return(ev: dict, floor: float | None, what: str, run: Path) -> None:
    """ExportRefused unless evaluation `ev` of run folder `run` has a finite mean return and
    (with a `floor`) at least `floor`; `what` names the floor."""
    ret = ev.get("mean_return")
    step = ev.get("step", "?")
    if ret is None:
        raise ExportRefused(
            f"{run}: not exported: the run holds no evaluation; accepted: a run evaluated at "
            "least once"
        )
    if not math.isfinite(ret):
        raise ExportRefused(f"{run}: not exported: the evaluation return at step {step} is {ret}")
    if floor is not None and ret < floor:
        raise ExportRefused(
            f"{run}: not exported: the evaluation return {ret:.1f} at step {step} is below "
            f"{what} {floor:.1f}; accepted: a run that beats it (train longer: --resume "
            "--steps N)"
        )


def check_world_model_fit(history: list[dict], metrics: dict, params: dict, horizon: int) -> None:
    """ExportRefused unless the fit's weights, final losses and validation errors are finite and
    its H-step validation error is at most `NMSE_FLOOR` times predicting no change."""
    bad = nonfinite(params)
    if bad:
        raise ExportRefused(f"not written: the fitted weights {shorten(bad)} hold NaN or inf")
    losses = {k: v for k, v in history[-1].items() if k != "update"} if history else {}
    checks = [("the final losses", losses), ("the validation errors", metrics)]
    for what, values in checks:
        bad = nonfinite(values)
        if bad:
            shown = ", ".join(f"{k} {values[k]}" for k in bad[:4])
            raise ExportRefused(f"not written: {what} are not finite ({shown})")
    key = f"nmse_{horizon}"
    if metrics.get(key, 0.0) > NMSE_FLOOR:
        raise ExportRefused(
            f"not written: the validation {key} {metrics[key]:.3g} > {NMSE_FLOOR:g}: the "
            f"model's {horizon}-step prediction is worse than predicting no change; accepted: "
            "a fit that beats it (more --steps or --epochs)"
        )
