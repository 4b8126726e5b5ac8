"""A fast runner of `rwm-lab` command lines in real processes, for tables of error cases.

A subprocess of `rwm-lab` costs ~4 s (the torch import); here one parent imports the lab once
and `os.fork()`s a child per case. The child points its file descriptors 1 and 2 at files,
changes into the case's working folder and calls `rwm_lab.cli.main(argv)` under the real error
boundary; its exit status is what `main` returned (an exception that escapes the boundary
prints its traceback and exits 1, as the interpreter would). The parent waits for the child
and reads its status and output: a real process with its own exit code, ~50 ms a case.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import time
import traceback
from pathlib import Path

PRELOAD = (
    "torch",
    "rwm_lab.cli",
    "rwm_lab.studies.commands",
    "rwm_lab.studies.sweep",
    "rwm_lab.studies.density",
    "rwm_lab.studies.protocol",
    "rwm_lab.studies.aftereffect",
    "rwm_lab.sim.preflight",
    "rwm_lab.training.walker",
    "rwm_lab.training.humanoid_walk",
    "rwm_lab.training.fit_world_model",
    "rwm_lab.training.dagger",
)
"""Imported once in the parent, so a child starts with them loaded."""


@dataclasses.dataclass(frozen=True)
class Result:
    code: int
    """The child's exit status (128 + the signal's number if a signal ended it)."""
    stdout: str
    stderr: str
    seconds: float


def preload() -> None:
    """Import the lab and fill its caches once (parsers' help texts, dm_control's task list,
    the shipped scenes), so that each child starts warm."""
    import importlib

    os.environ.setdefault("MUJOCO_GL", "disable")
    for name in PRELOAD:
        importlib.import_module(name)
    from rwm_lab.cli import ROOT
    from rwm_lab.config.options import build_parser
    from rwm_lab.config.scene import available_scenes, dmc_tasks, load_scene

    build_parser("rwm-lab", ROOT)
    for name in ("walker", "humanoid_walk", "fit_world_model", "dagger"):
        module = importlib.import_module(f"rwm_lab.training.{name}")
        (module.COMMAND.parser if hasattr(module, "COMMAND") else module.parser)()
    dmc_tasks()
    for path in available_scenes().values():
        load_scene(path)


def run(argv: list[str], cwd: Path, timeout: float = 60.0) -> Result:
    """`rwm-lab ARGV` run in a forked child in folder `cwd` (its output files are kept outside
    `cwd`, so the folder shows only what the command made)."""
    from rwm_lab.cli import main

    out_dir = Path(os.environ.get("TMPDIR", "/tmp"))
    tag = f"rwm-fork-{os.getpid()}-{time.monotonic_ns()}"
    out_path, err_path = out_dir / f"{tag}.out", out_dir / f"{tag}.err"
    sys.stdout.flush()
    sys.stderr.flush()
    t0 = time.perf_counter()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 1
        try:
            out = os.open(out_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            err = os.open(err_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            os.dup2(out, 1)
            os.dup2(err, 2)
            # Python's own streams on those descriptors (pytest's capture replaced them)
            sys.stdout = open(1, "w", encoding="utf-8", errors="replace", closefd=False)  # noqa: SIM115
            sys.stderr = open(2, "w", encoding="utf-8", errors="replace", closefd=False)  # noqa: SIM115
            sys.stdin = open(os.devnull)  # noqa: SIM115
            os.chdir(cwd)
            signal.signal(signal.SIGINT, signal.default_int_handler)
            import torch

            torch.set_flush_denormal(False)  # as a fresh process starts (conftest sets it)
            try:
                code = main(list(argv))
            except SystemExit as exc:  # argparse's --help
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except BaseException:  # noqa: BLE001 - escaped the boundary: what Python prints
                traceback.print_exc()
                code = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(int(code) & 0xFF)
    deadline = time.monotonic() + timeout
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            raise TimeoutError(f"rwm-lab {' '.join(argv)}: still running after {timeout} s")
        time.sleep(0.005)
    seconds = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    code = 128 - code if code < 0 else code
    texts = []
    for path in (out_path, err_path):
        texts.append(path.read_text(errors="replace"))
        path.unlink()
    return Result(code, texts[0], texts[1], seconds)


# ---- what the tables of error cases assert ------------------------------------------------------


def refused(result: Result, cwd: Path, names: str, accepts: str) -> str:
    """Assert `result` is a refusal at the door: exit 2, one line `rwm-lab: error: ...` on
    stderr that names one of `names` ('|'-separated: the option, key or field) and says
    `accepts` (what is accepted), no traceback, nothing on stdout and nothing made in `cwd`.
    Returns the line."""
    lines = result.stderr.splitlines()
    assert "Traceback" not in result.stderr, result.stderr
    assert result.code == 2, (result.code, result.stderr[-2000:], result.stdout[-500:])
    assert len(lines) == 1 and lines[0].startswith("rwm-lab: error: "), result.stderr
    line = lines[0]
    assert any(n in line for n in names.split("|")), f"names none of {names!r}: {line}"
    assert accepts in line, f"does not say {accepts!r}: {line}"
    assert result.stdout == "", result.stdout
    made = sorted(p.name for p in cwd.iterdir())
    assert made == [], f"made {made} before refusing"
    return line


def real_rwm_lab(argv: list[str], cwd: Path, timeout: float = 300.0):
    """`rwm-lab ARGV` as a real subprocess (the console script of this interpreter's
    environment); a started process, to be waited on."""
    import shutil
    import subprocess

    script = Path(sys.executable).parent / "rwm-lab"
    cmd = [str(script)] if script.exists() else [shutil.which("rwm-lab") or "rwm-lab"]
    return subprocess.Popen(
        [*cmd, *argv], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def agree(cases: list[list[str]], tmp_path: Path) -> list[tuple[Result, Result]]:
    """Each case run both ways, the real subprocesses at once: (forked, real) pairs."""
    procs = []
    for i, argv in enumerate(cases):
        real_cwd = tmp_path / f"real{i}"
        real_cwd.mkdir()
        procs.append((argv, real_cwd, real_rwm_lab(argv, real_cwd)))
    pairs = []
    for i, (argv, real_cwd, proc) in enumerate(procs):
        fork_cwd = tmp_path / f"fork{i}"
        fork_cwd.mkdir()
        forked = run(argv, fork_cwd)
        out, err = proc.communicate(timeout=300)
        pairs.append((forked, Result(proc.returncode, out, err, 0.0)))
    return pairs


def case_id(args: str) -> str:
    """A short pytest id of a case's arguments."""
    return args[:60]


def forked_runner():
    """The lab imported once in this (the test) process; `run` forks a child per case (a
    test module's fixture returns this)."""
    preload()
    return run
