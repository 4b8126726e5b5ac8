"""The shipped checkpoints are read-only to the lab's own commands, results below a sanity floor
are never exported, and a world model whose weights or predictions are not finite is refused at
load (`training.artefacts`, `agents.checkpoint.read_safetensors`, `agents.world_models`).

The commands run as a user runs them (subprocesses) in a copy of the lab, so that `checkpoints/`
there is the shipped folder the defaults point at; the copy's and this checkout's checkpoints
are hashed before and after."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from rwm_lab.agents.checkpoint import CheckpointError, read_safetensors
from rwm_lab.agents.world_models import load_world_model
from rwm_lab.training import artefacts
from rwm_lab.training.artefacts import ExportRefused, check_destination, export_destination

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_WM = "checkpoints/humanoid-stand-wm.safetensors"
SMALL = ["--episode-steps", "10", "--epochs", "1", "--hidden-dim", "16", "--batch-size", "16",
         "--steps", "40", "--quiet"]  # fmt: skip


def _hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    """A copy of the lab (package, scenes, shipped checkpoints) whose commands run there."""
    root = tmp_path_factory.mktemp("lab")
    for name in ("rwm_lab", "scenes", "checkpoints"):
        shutil.copytree(ROOT / name, root / name, ignore=shutil.ignore_patterns("__pycache__"))
    return root


def _run(lab: Path, *argv: str, timeout: int = 400) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(lab)}
    return subprocess.run([sys.executable, "-m", "rwm_lab.cli", *argv], cwd=lab, env=env, check=False,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def _one_error(proc: subprocess.CompletedProcess) -> str:
    """The one error line of a refused command (exit 2, no traceback)."""
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [x for x in proc.stderr.splitlines() if x.startswith("rwm-lab: error: ")]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    return lines[0]


def _poisoned_data(lab: Path, folder: Path) -> Path:
    """Four tiny rollout episodes in `folder` whose features are all NaN."""
    proc = _run(lab, "train", "world-model", "humanoid-stand", "--data", str(folder),
                "--collect-only", *SMALL)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    for path in sorted((folder / "episodes").glob("*.npz")):
        with np.load(path) as f:
            arrays = {k: f[k] for k in f.files}
        arrays["features"] = np.full_like(arrays["features"], np.nan)
        np.savez(path, **arrays)
    return folder


@pytest.mark.slow  # ~1-3 min: a tiny walker run and ten commands
def test_no_command_writes_over_the_shipped_checkpoints(lab, tmp_path) -> None:
    before, here = _hashes(lab / "checkpoints"), _hashes(ROOT / "checkpoints")
    run = tmp_path / "run"  # a walker run that learned nothing (below the untrained policy)
    proc = _run(lab, "train", "walker", "--smoke", "--steps", "250", "--out", str(run))
    assert proc.returncode == 0, proc.stderr[-2000:]

    # --export-only without --export-to: into the run folder, never checkpoints/
    err = _one_error(_run(lab, "train", "walker", "--export-only", "--out", str(run)))
    assert f"{run}: not exported: the evaluation return " in err
    assert "is below the untrained policy's " in err  # the numbers are named
    shipped = ["--export-to", "checkpoints/walker.safetensors"]
    err = _one_error(_run(lab, "train", "walker", "--export-only", "--out", str(run), *shipped))
    assert "checkpoints/walker.safetensors exists and is not replaced" in err
    assert "--overwrite to replace it" in err
    err = _one_error(
        _run(lab, "train", "walker", "--export-only", "--out", str(run), *shipped, "--overwrite")
    )
    assert "below the untrained policy's" in err  # named and --overwrite: still the floor

    # the world model: the default output is a shipped file, refused before any rollout
    err = _one_error(_run(lab, "train", "world-model", "humanoid-stand", *SMALL))
    assert f"{lab / SHIPPED_WM} is inside the lab's checkpoints/ folder" in err
    assert "name the file with --out PATH" in err
    err = _one_error(_run(lab, "train", "world-model", "humanoid-stand", "--out", SHIPPED_WM))
    assert f"{SHIPPED_WM} exists and is not replaced" in err
    data = _poisoned_data(lab, tmp_path / "nan-data")
    fit = ["train", "world-model", "humanoid-stand", "--data", str(data), "--no-collect", *SMALL]
    err = _one_error(_run(lab, *fit, "--out", SHIPPED_WM, "--overwrite"))
    # refused by the fit's floor (or, where the data are checked as they load, by that check)
    fit_floor = f"{SHIPPED_WM}: not written: the fitted weights " in err and "NaN or inf" in err
    assert fit_floor or ("features" in err and "nan" in err.lower()), err
    new = tmp_path / "wm.safetensors"
    err = _one_error(_run(lab, *fit, "--out", str(new)))
    assert not new.exists() and not new.with_suffix(".json").exists()
    assert not list(tmp_path.glob("*.tmp"))

    assert _hashes(lab / "checkpoints") == before  # nothing in the copy's checkpoints changed
    assert _hashes(ROOT / "checkpoints") == here  # nor in this checkout's


def test_export_destinations(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(artefacts, "SHIPPED_DIR", tmp_path / "checkpoints")
    (tmp_path / "checkpoints").mkdir()
    shipped = tmp_path / "checkpoints" / "walker.safetensors"
    shipped.write_bytes(b"weights")
    run = tmp_path / "run"
    assert export_destination(run, None, "walker.safetensors", False) == run / "walker.safetensors"
    assert (
        export_destination(run, str(tmp_path / "new.safetensors"), "x", False).name
        == "new.safetensors"
    )
    with pytest.raises(ExportRefused, match="walker.safetensors exists and is not replaced"):
        export_destination(run, str(shipped), "walker.safetensors", False)
    assert export_destination(run, str(shipped), "walker.safetensors", True) == shipped
    with pytest.raises(ExportRefused, match="inside the lab's checkpoints/ folder"):
        export_destination(tmp_path / "checkpoints" / "r", None, "new.safetensors", True)
    (run / "walker.json").parent.mkdir()
    (run / "walker.json").write_text("{}")  # a manifest alone counts as the file
    with pytest.raises(ExportRefused, match="walker.json exists"):
        export_destination(run, None, "walker.safetensors", False)
    with pytest.raises(ExportRefused, match="is a folder"):
        check_destination(run, True, named=True)


def test_the_world_model_floor_names_the_numbers() -> None:
    history = [{"update": 9, "consistency_loss": 0.5}]
    params = {"w": torch.ones(2)}
    ok = {"mse_3": 1.0, "nmse_3": 0.97, "samples": 8}
    artefacts.check_world_model_fit(history, ok, params, 3)
    with pytest.raises(ExportRefused, match=r"nmse_3 1\.2 > 1: the model's 3-step prediction is "
                       "worse than predicting no change"):  # fmt: skip
        artefacts.check_world_model_fit(history, {**ok, "nmse_3": 1.2}, params, 3)
    with pytest.raises(ExportRefused, match=r"validation errors are not finite \(mse_3 nan\)"):
        artefacts.check_world_model_fit(history, {**ok, "mse_3": float("nan")}, params, 3)
    with pytest.raises(ExportRefused, match=r"final losses are not finite \(consistency_loss inf"):
        artefacts.check_world_model_fit([{"consistency_loss": float("inf")}], ok, params, 3)
    with pytest.raises(ExportRefused, match="the fitted weights w hold NaN or inf"):
        artefacts.check_world_model_fit(history, ok, {"w": torch.tensor([0.0, np.nan])}, 3)


def _shipped_world_model(tmp_path: Path, name: str, change) -> Path:
    tensors, meta = read_safetensors(ROOT / SHIPPED_WM)
    change(tensors)
    path = tmp_path / name
    save_file(tensors, str(path), metadata=meta)
    return path


def test_a_world_model_that_is_not_finite_is_refused_at_load(tmp_path) -> None:
    load_world_model(ROOT / SHIPPED_WM)  # the shipped one loads
    nan = _shipped_world_model(tmp_path, "nan.safetensors", lambda t: t["std"].fill_(np.nan))
    with pytest.raises(CheckpointError, match=f"{nan}: tensors std hold NaN or inf"):
        load_world_model(nan)
    names = [k for k in read_safetensors(ROOT / SHIPPED_WM)[0] if k.endswith(".weight")]

    def overflow(t):  # finite weights whose predictions overflow float32
        for k in names:
            t[k].fill_(1e30)

    huge = _shipped_world_model(tmp_path, "huge.safetensors", overflow)
    with pytest.raises(CheckpointError, match=f"{huge}: the world model predicts NaN or inf"):
        load_world_model(huge)
    # through the command that would drive a humanoid with it: one line naming the file
    cmd = [sys.executable, "-m", "rwm_lab.cli", "record", "humanoid-stand", "--set",
           f"agent.checkpoint={huge}", "--steps", "5", "--out", str(tmp_path / "x.rrd")]  # fmt: skip
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert str(huge) in proc.stderr and "predicts NaN or inf" in proc.stderr
    assert not (tmp_path / "x.rrd").exists()


def test_any_checkpoint_with_non_finite_weights_is_refused(tmp_path) -> None:
    tensors, meta = read_safetensors(ROOT / "checkpoints" / "walker.safetensors")
    key = min(tensors)
    tensors[key].view(-1)[0] = float("inf")
    path = tmp_path / "walker.safetensors"
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(CheckpointError, match=f"{path}: tensors {key} hold NaN or inf"):
        read_safetensors(path)
    json.dumps(meta)  # the metadata stays plain strings
