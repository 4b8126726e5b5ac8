"""A trainer's run folder: checkpoints and resume, best weights, the metrics log, the loop's
bookkeeping (clock, evaluations, checkpoint cadence) and the exported manifest.

Layout (git-ignored, e.g. `runs/walker/`):

- `ckpt/step_N/`: `learner.pt` (the learner's state dict and torch's RNG; tensors and plain
  containers only, read with `torch.load(weights_only=True)`), `state.json` (the loop state with
  numpy's RNG) and the trainer's replay files; written to `step_N.tmp/`, then renamed. Only the
  newest is kept.
- `latest.json`: `{"dir": "ckpt/step_N"}`, the checkpoint a resume starts from.
- `best.safetensors` + `best.json`: the weights of the best evaluation so far and that
  evaluation.
- `metrics.jsonl`: one row per episode (`kind: episode`) and per evaluation (`kind: eval`).

Every file is written to a temporary name and renamed, so a crash never leaves half a file.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from rwm_lab.config.program import between_steps, shielded, stop_requested
from rwm_lab.sinks.files import write_failed


def atomic_write_json(path: Path, obj) -> None:
    """Write JSON so that a reader (or a crash) never sees half a file."""
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=2) + "\n"))


def atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """`write(tmp)` to a temporary file beside `path`, then rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:  # torch's and safetensors' writers: RuntimeError
        tmp.unlink(missing_ok=True)
        failed = write_failed(exc, path, f"{path} as it was before")
        if isinstance(exc, OSError) or failed.strerror.startswith("disk full"):
            raise failed from None
        raise


def write_manifest(weights: Path, manifest: dict) -> Path:
    """The manifest beside exported weights: same path, `.json`."""
    path = Path(weights).with_suffix(".json")
    atomic_write_json(path, manifest)
    return path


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


def run_manifest(state: dict, ev: dict, env: str, action_repeat: int = 2) -> dict:
    """The manifest entries every trainer of a run folder writes: the command, the steps and
    time of the exported evaluation `ev` and of the whole run (`_run`), the evaluation, the
    settings, the code (git commit) and torch."""
    agent_steps = int(ev.get("step", state["step"]))
    return {
        "command": " ".join(state["command"]),
        "seed": state["train_config"]["seed"],
        "env": env,
        "action_repeat": action_repeat,
        "agent_steps": agent_steps,
        "env_steps": action_repeat * agent_steps,
        "agent_steps_run": state["step"],
        "env_steps_run": action_repeat * state["step"],
        "wall_time_s": ev.get("wall_time_s", state["wall_time_s"]),
        "wall_time_s_run": state["wall_time_s"],
        "cpu_hours_run": state.get("cpu_time_s", 0.0) / 3600,
        "update_time_s_run": state["update_time_s"],
        "updates_run": state["updates"],
        "update_ms_mean": 1000 * state["update_time_s"] / max(state["updates"], 1),
        "evaluation": ev,
        "train_config": state["train_config"],
        "pi0_frac_abs_action_above_0.5": ev.get("frac_above_0.5"),
        "pi0_frac_abs_action_above_0.95": ev.get("frac_above_0.95"),
        "git_commit": git_commit(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }


def new_state(command: list[str], **extra) -> dict:
    """The loop state of a fresh run (`state.json` holds it, with numpy's RNG)."""
    return {
        "step": 0,
        "episode": 0,
        "wall_time_s": 0.0,
        "cpu_time_s": 0.0,
        "update_time_s": 0.0,
        "updates": 0,
        "evals": [],
        "best_return": -1.0,
        "last_eval": 0,
        "last_ckpt": 0,
        "command": command,
        **extra,
    }


class RunFolder:
    """The files of one training run (module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    @property
    def best_weights(self) -> Path:
        return self.path / "best.safetensors"

    def save_checkpoint(
        self,
        learner,
        state: dict,
        rng: np.random.Generator,
        save_replay: Callable[[Path], None],
    ) -> Path:
        """Learner + RNGs + loop state (+ `save_replay(folder)`) into `ckpt/step_N`, then point
        `latest.json` at it and delete the older checkpoints."""
        name = f"step_{state['step']:08d}"
        ckpt = self.path / "ckpt"
        tmp, final = ckpt / (name + ".tmp"), ckpt / name
        shutil.rmtree(tmp, ignore_errors=True)
        full = {**state, "numpy_rng": rng.bit_generator.state}
        try:
            with shielded():  # a signal waits for the checkpoint (the watchdog bounds it)
                tmp.mkdir(parents=True)
                learner_state = {**learner.state_dict(), "torch_rng": torch.get_rng_state()}
                torch.save(learner_state, tmp / "learner.pt")
                save_replay(tmp)
                (tmp / "state.json").write_text(json.dumps(full, indent=1))
        except (OSError, RuntimeError) as exc:  # torch's zip writer: "unexpected pos ..."
            shutil.rmtree(tmp, ignore_errors=True)
            raise write_failed(exc, tmp, self.kept()) from None
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        atomic_write_json(self.path / "latest.json", {"dir": f"ckpt/{name}"})
        for old in ckpt.iterdir():
            if old.name != name:
                shutil.rmtree(old, ignore_errors=True)
        return final

    def kept(self) -> str:
        """What the folder keeps, in words: its newest checkpoint and best weights."""
        parts = []
        try:
            step = self.stored_state()["step"]
            parts.append(f"checkpoint {self.latest()} (agent step {step}; go on with --resume)")
        except (OSError, ValueError, KeyError):
            parts.append(f"no checkpoint in {self.path}")
        best = self.best() if (self.path / "best.json").is_file() else None
        if best is not None:
            parts.append(f"{self.best_weights} (evaluation return {best['mean_return']:.1f})")
        return ", ".join(parts)

    def latest(self) -> Path:
        """The folder of the newest checkpoint."""
        latest = self.path / "latest.json"
        if not latest.is_file():
            raise FileNotFoundError(f"{str(self.path)!r} holds no checkpoint ({latest.name})")
        return self.path / json.loads(latest.read_text())["dir"]

    def load_checkpoint(self) -> tuple[dict, Path, dict]:
        """(learner state, checkpoint folder, loop state) of the newest checkpoint; no
        unpickling."""
        ckpt = self.latest()
        learner = torch.load(ckpt / "learner.pt", map_location="cpu", weights_only=True)
        return learner, ckpt, json.loads((ckpt / "state.json").read_text())

    def stored_state(self) -> dict:
        """The loop state of the newest checkpoint (its settings among it)."""
        return json.loads((self.latest() / "state.json").read_text())

    def resume(self, learner, rng: np.random.Generator, state: dict) -> Path:
        """Load the newest checkpoint into `learner`, torch's RNG, `rng` and `state` (updated in
        place); returns the checkpoint folder, where the trainer's replay files are."""
        lstate, ckpt, saved = self.load_checkpoint()
        learner.load_state_dict(lstate)
        torch.set_rng_state(lstate["torch_rng"])
        rng.bit_generator.state = saved.pop("numpy_rng")
        state.update(saved)
        return ckpt

    def save_best(self, export: Callable[[Path], None], ev: dict, updates: int) -> None:
        """`export(path)` writes the weights of evaluation `ev`: they become `best.safetensors`
        with `best.json`."""
        atomic_write(self.best_weights, export)
        atomic_write_json(self.path / "best.json", {**ev, "updates": updates})

    def best(self) -> dict | None:
        """The evaluation of `best.safetensors`, or None when there is none."""
        if not self.best_weights.exists():
            return None
        return json.loads((self.path / "best.json").read_text())


class Loop:
    """The bookkeeping of a training loop over episodes: the step counter and progress bar,
    wall and CPU time across resumes, the metrics log, evaluations with the best weights, and
    the checkpoint cadence. The trainer keeps what it learns and how (`state["updates"]`,
    `state["update_time_s"]` are its to count)."""

    def __init__(self, run: RunFolder, state: dict, total_steps: int, **bar):
        self.run, self.state = run, state
        run.path.mkdir(parents=True, exist_ok=True)
        self.log = (run.path / "metrics.jsonl").open("a")
        self._t0, self._c0 = time.perf_counter(), time.process_time()
        self._wall0, self._cpu0 = state["wall_time_s"], state.get("cpu_time_s", 0.0)
        self.bar = tqdm(total=total_steps, initial=state["step"], unit="step", **bar)
        self._steps = None  # while an episode steps: a stop signal ends it at a step boundary

    def wall_time(self) -> float:
        """Training wall time of the run so far, resumes included (s)."""
        return self._wall0 + time.perf_counter() - self._t0

    def update_ms(self) -> float:
        """Mean time of one update so far (ms)."""
        return 1000 * self.state["update_time_s"] / max(self.state["updates"], 1)

    def step(self) -> None:
        """One agent step done; a stop signal raises KeyboardInterrupt here (what the folder
        keeps: `RunFolder.kept`)."""
        self.state["step"] += 1
        self.bar.update(1)
        if self._steps is None:
            self._steps = between_steps()
            self._steps.__enter__()
        if stop_requested():
            self._between_episodes()
            raise KeyboardInterrupt

    def _between_episodes(self) -> None:
        """Evaluations and checkpoints: a stop signal interrupts them at once (a checkpoint
        being written is finished first)."""
        if self._steps is not None:
            self._steps.__exit__(None, None, None)
            self._steps = None

    def end_episode(self, metrics: dict, **row) -> float:
        """Count the episode, update the clocks and log `row` (then `metrics`); returns the
        mean update time (ms)."""
        self._between_episodes()
        s = self.state
        s["episode"] += 1
        s["wall_time_s"] = self.wall_time()
        s["cpu_time_s"] = self._cpu0 + time.process_time() - self._c0
        ms = self.update_ms()
        entry = {"kind": "episode", "step": s["step"], "episode": s["episode"], **row}
        entry.update(update_ms=ms, wall_time_s=s["wall_time_s"], **metrics)
        self._log(entry)
        return ms

    def _log(self, entry: dict) -> None:
        try:
            self.log.write(json.dumps(entry) + "\n")
            self.log.flush()
        except OSError as exc:
            raise write_failed(exc, self.run.path / "metrics.jsonl", self.run.kept()) from None

    def due(self, last: str, every: int, final: bool) -> bool:
        """Whether `every` steps have passed since `state[last]` (or the run ends)."""
        return final or self.state["step"] - self.state[last] >= every

    def evaluated(self, ev: dict, export: Callable[[Path], None]) -> dict:
        """Record evaluation `ev` (step and wall time added) and log it; when it beats the best
        return so far, `export(path)` writes the best weights."""
        s = self.state
        ev.update(step=s["step"], wall_time_s=s["wall_time_s"])
        s["evals"].append(ev)
        s["last_eval"] = s["step"]
        self._log({"kind": "eval", **ev})
        if ev["mean_return"] > s["best_return"]:
            s["best_return"] = ev["mean_return"]
            self.run.save_best(export, ev, s["updates"])
        return ev

    def checkpoint(self, learner, rng: np.random.Generator, save_replay) -> None:
        """A resumable checkpoint at this step."""
        self.state["last_ckpt"] = self.state["step"]
        self.run.save_checkpoint(learner, self.state, rng, save_replay)

    def close(self, learner, rng: np.random.Generator, save_replay) -> dict:
        """The final checkpoint; returns the loop state."""
        self._between_episodes()
        self.bar.close()
        self.run.save_checkpoint(learner, self.state, rng, save_replay)
        self.log.close()
        return self.state
