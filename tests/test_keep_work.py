"""Every command keeps what it made when it is stopped, and nothing waits forever.

Real subprocesses and real signals, small sizes:
- `experiment` (SIGTERM) and `density` (SIGHUP) stop between steps, keep every finished run in
  the out-dir, write a partial summary that says what is done and what is missing, exit
  128 + the signal; the same command again goes on from there and says so.
- `sweep` on SIGTERM exits 143 (not Ray's crash) with its finished traces kept; an address
  where nothing listens fails at once, naming it.
- a trainer stopped between steps names the checkpoint it keeps; a checkpoint that does not
  fit on the disk is one line naming the file and what was kept.
- a signal is honoured while the main thread blocks in a write or a wait.
- a recording cut by SIGKILL reads back with every flushed step.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
WALKER_SHORT = [
    "--set", "perturbation.offset_steps=200", "--set", "perturbation.on_steps=200",
    "--set", "perturbation.off_steps=200",
]  # fmt: skip


def _start(*args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rwm_lab.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env or ENV,
    )


def _wait_for(proc: subprocess.Popen, cond, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode} early: {proc.communicate()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("timed out")
        time.sleep(0.1)


def _stop(proc: subprocess.Popen, sig: int) -> tuple[str, str, float]:
    proc.send_signal(sig)
    t = time.monotonic()
    try:
        out, err = proc.communicate(timeout=90)
    finally:
        proc.kill()
    return out, err, time.monotonic() - t


def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rwm_lab.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
        check=False,
    )


def _code_hash() -> str:
    from rwm_lab.studies.traces import code_hash

    code_hash.cache_clear()
    return code_hash()


def _reuse_expected(before: str) -> bool:
    """A stored run is reused only under the same code: another edit of the tree meanwhile
    (the fingerprint covers the lab's source) voids it, rightly."""
    return _code_hash() == before


def test_experiment_stopped_keeps_finished_runs_and_goes_on(tmp_path):
    code = _code_hash()
    args = ["experiment", "walker-step", "--controllers", "none,jacobian", "--seeds", "0",
            "--steps", "600", "--out-dir", str(tmp_path), *WALKER_SHORT]  # fmt: skip
    proc = _start(*args)
    _wait_for(proc, lambda: any(tmp_path.glob("*-seed*.npz")))
    out, err, took = _stop(proc, signal.SIGTERM)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "interrupted (SIGTERM)" in err
    assert took < 30
    partial = json.loads((tmp_path / "walker-step-protocol.partial.json").read_text())
    assert partial["partial"] is True and partial["stopped_by"] == "SIGTERM"
    assert partial["done"] and partial["missing"], partial
    assert partial["done"] == [{"seed": 0, "condition": "none",
                                "trace": str(tmp_path / "walker-step-seed0-none.npz")}]  # fmt: skip
    assert partial["missing"] == [{"seed": 0, "condition": "jacobian"}]
    assert Path(partial["done"][0]["trace"]).is_file()
    assert "1 of 2 runs" in out
    assert not list(tmp_path.glob(".*tmp*"))  # no half file left

    again = _run(*args)
    assert again.returncode == 0, again.stderr
    assert "resuming the interrupted experiment" in again.stdout
    if _reuse_expected(code):
        for unit in partial["done"]:
            assert f"seed {unit['seed']} {unit['condition']}: reused" in again.stdout
    assert (tmp_path / "walker-step-protocol.json").is_file()
    assert not (tmp_path / "walker-step-protocol.partial.json").exists()


def test_density_stopped_keeps_the_finished_condition_and_goes_on(tmp_path):
    code = _code_hash()
    args = ["density", "walker-step", "--controllers", "jacobian", "--steps", "600",
            "--out-dir", str(tmp_path), *WALKER_SHORT]  # fmt: skip
    proc = _start(*args)
    _wait_for(proc, lambda: (tmp_path / "walker-step-density.partial.npz").exists())
    out, err, _ = _stop(proc, signal.SIGHUP)
    assert proc.returncode == 129, err
    assert "Traceback" not in err and "interrupted (SIGHUP)" in err
    partial = json.loads((tmp_path / "walker-step-density.partial.json").read_text())
    assert [d["condition"] for d in partial["done"]] == ["none"]
    assert partial["missing"] == [{"condition": "jacobian"}]
    assert "1 of 2 condition runs" in out

    again = _run(*args)
    assert again.returncode == 0, again.stderr
    summary = json.loads((tmp_path / "walker-step-density.json").read_text())
    if _reuse_expected(code):
        assert "walker-step none: reused" in again.stdout
        # the resumed result is the uninterrupted one: No Adaptation's OFF steps all binned
        assert (
            summary["conditions"]["unperturbed"]["steps"]
            == summary["runs"]["none"]["steps"] - summary["runs"]["none"]["on_steps"]
        )
    assert set(summary["conditions"]) == {"unperturbed", "perturbed-none", "perturbed-jacobian"}
    assert not list(tmp_path.glob("*.partial.*"))


def test_sweep_sigterm_exits_143_with_the_finished_traces(tmp_path):
    args = ["sweep", "pointmass-gains", "--controllers", "none", "--seeds", "0-3",
            "--steps", "1000", "--workers", "1", "--no-progress", "--out-dir", str(tmp_path),
            "--set", "agent.fit_steps=1000"]  # fmt: skip
    proc = _start(*args)
    _wait_for(proc, lambda: any((tmp_path / "traces").glob("*.npz")))
    out, err, took = _stop(proc, signal.SIGTERM)
    assert proc.returncode == 143, (out, err)
    assert "Traceback" not in err and "interrupted (SIGTERM)" in err
    assert "*** SIG" not in err and "core dumped" not in err  # Ray's crash dump
    partial = json.loads((tmp_path / "pointmass-gains-sweep.partial.json").read_text())
    kept = {p.stem for p in (tmp_path / "traces").glob("*.npz")}
    assert {d["trace"] for d in partial["done"]} == kept and kept
    assert len(partial["done"]) + len(partial["missing"]) == 4
    assert took < 30


def test_sweep_unreachable_address_fails_at_once_naming_it(tmp_path):
    t = time.monotonic()
    p = _run("sweep", "pointmass-gains", "--seeds", "0", "--steps", "10", "--address",
             "127.0.0.1:1", "--out-dir", str(tmp_path), timeout=60)  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert time.monotonic() - t < 30
    (line,) = p.stderr.strip().splitlines()
    assert line.startswith("rwm-lab: error: --address 127.0.0.1:1: nothing listens there")
    assert not (tmp_path / "traces").exists()  # refused before any task


BLOCKED = """
import os, sys
from rwm_lab.config.program import between_steps, guarded
def work():
    r, w = os.pipe()
    with between_steps():  # the first signal only asks the loop to stop ...
        print("blocked", flush=True)
        os.read(r, 1)  # ... but the loop never gets there: a write or wait that blocks
    return 0
sys.exit(guarded(work, False))
"""


def test_a_signal_is_honoured_while_the_main_thread_blocks():
    env = {**ENV, "RWM_LAB_STOP_GRACE_S": "2"}
    proc = subprocess.Popen(
        [sys.executable, "-c", BLOCKED], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, env=env,
    )  # fmt: skip
    assert proc.stdout.readline().strip() == "blocked"
    _, err, took = _stop(proc, signal.SIGTERM)
    assert proc.returncode == 143
    assert "SIGTERM: not stopped 2 s after it" in err
    assert 1.5 < took < 15


TRAIN = """
import os, signal, sys
import numpy as np, torch
from rwm_lab.config.program import guarded
from rwm_lab.training.runfolder import Loop, RunFolder, new_state
run = RunFolder(sys.argv[1])
net = torch.nn.Linear(int(sys.argv[2]), 64)
def work():
    state = new_state(["test"])
    loop = Loop(run, state, 10_000, disable=True)
    rng = np.random.default_rng(0)
    for episode in range(100):
        for _ in range(10):
            if state["step"] == 25:
                os.kill(os.getpid(), signal.SIGTERM)  # mid-episode: the loop stops at a step
            loop.step()
        loop.end_episode({})
        loop.checkpoint(net, rng, lambda folder: None)
    return 0
try:
    code = guarded(work, False)
finally:
    print("kept:", run.kept(), flush=True)
sys.exit(code)
"""


def test_a_trainer_stopped_between_steps_names_its_checkpoint(tmp_path):
    p = subprocess.run([sys.executable, "-c", TRAIN, str(tmp_path / "run"), "8"],
                       capture_output=True, text=True, timeout=120, env=ENV, check=False)  # fmt: skip
    assert p.returncode == 143, p.stderr
    assert "interrupted (SIGTERM)" in p.stderr and "Traceback" not in p.stderr
    assert "step_00000020 (agent step 20; go on with --resume)" in p.stdout
    assert sorted(x.name for x in (tmp_path / "run" / "ckpt").iterdir()) == ["step_00000020"]


def test_a_checkpoint_that_does_not_fit_is_one_line_naming_it(small_disk):
    # 2500 x 64 float32 weights: 640 kB, the first checkpoint fits on 1 MB, the second does not
    p = subprocess.run([sys.executable, "-c", TRAIN, str(small_disk / "run"), "2500"],
                       capture_output=True, text=True, timeout=120, env=ENV, check=False)  # fmt: skip
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr
    (line,) = [x for x in p.stderr.splitlines() if x.startswith("rwm-lab: error:")]
    ckpt = small_disk / "run" / "ckpt"
    assert f"{ckpt}/step_00000020.tmp: disk full while writing it; kept: checkpoint " in line
    assert f"{ckpt}/step_00000010 (agent step 10; go on with --resume)" in line
    assert sorted(x.name for x in ckpt.iterdir()) == ["step_00000010"]


def test_a_recording_cut_by_sigkill_reads_back_every_flushed_step(tmp_path):
    from rwm_lab.sinks.readback import load_recording

    out = tmp_path / "killed.rrd"
    proc = _start("record", "pointmass-aftereffect", "--steps", "1000000", "--out", str(out),
                  "--no-progress", "--set", "agent.fit_steps=1000",
                  "--set", "controller.hidden=[64,64]")  # fmt: skip
    _wait_for(proc, lambda: out.exists() and out.stat().st_size > 40_000)
    size = out.stat().st_size
    _wait_for(proc, lambda: out.stat().st_size > size + 50_000)  # a few flushes of steps
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    rec = load_recording(out)
    assert not rec.complete  # no footer
    assert len(rec) >= 256
    assert list(rec.steps) == list(range(len(rec)))  # whole, in order, from step 0


@pytest.mark.parametrize(
    ("scene", "twin", "size"), [("walker-step", False, "1700k"), ("walker-step", True, "1700k")]
)  # the point mass without its twin: tests/test_signals.py
def test_a_full_disk_keeps_a_readable_recording_on_every_kind(tmp_path, scene, twin, size):
    """The writer keeps what fits: the file verifies, reads back, and holds exactly the steps
    the one-line error says (pointmass-gains --twin on 900 kB and humanoid-stand on 1.7 MB
    alike, checked by hand: docs/recordings.md)."""
    from rwm_lab.sinks.readback import load_recording

    disk = _mount(tmp_path / "disk", size)
    try:
        out = disk / "full.rrd"
        p = _run("record", scene, "--steps", "100000", "--out", str(out), "--no-progress",
                 "--set", "agent.fit_steps=1000", *(["--twin"] if twin else []))  # fmt: skip
        assert p.returncode == 1, p.stderr
        assert "Traceback" not in p.stderr
        (line,) = [x for x in p.stderr.splitlines() if x.startswith("rwm-lab: error:")]
        assert f"{out}: disk full" in line and "the file is closed and readable" in line
        kept = int(line.split("stopped after ")[1].split()[0])
        rec = load_recording(out)
        assert rec.complete and kept == len(rec) > 0, (line, len(rec))
        if twin:
            assert rec.twin_state is not None and len(rec.twin_state) == kept
        v = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify",
                            str(out)], capture_output=True, text=True, env=ENV, check=False)  # fmt: skip
        assert v.returncode == 0, v.stderr
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_a_second_record_to_the_same_out_is_refused_at_once(tmp_path):
    out = tmp_path / "one.rrd"
    first = _start("record", "pointmass-aftereffect", "--steps", "1000000", "--out", str(out),
                   "--no-progress", "--set", "agent.fit_steps=1000")  # fmt: skip
    try:
        _wait_for(first, lambda: out.exists())
        second = _run("record", "pointmass-aftereffect", "--steps", "10", "--out", str(out),
                      "--overwrite", "--set", "agent.fit_steps=1000")  # fmt: skip
    finally:
        _stop(first, signal.SIGTERM)
    assert second.returncode == 2, second.stderr
    assert second.stderr.strip() == (
        f"rwm-lab: error: {out}: another rwm-lab (process {first.pid}) is writing it now; "
        "wait for it to end or choose another --out"
    )
    assert first.returncode == 143  # the first run was not disturbed
    assert not out.with_name("one.rrd.lock").exists()  # the lock goes with its process


def _mount(d: Path, size: str) -> Path:
    import shutil

    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("needs root to mount a tmpfs")
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                       check=False, capture_output=True)  # fmt: skip
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr!r}")
    return d


@pytest.fixture
def small_disk(tmp_path):
    d = _mount(tmp_path / "disk", "1m")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=False)


PM_SHORT = [
    "--set", "perturbation.offset_steps=1280", "--set", "perturbation.on_steps=2560",
    "--set", "perturbation.off_steps=2560", "--set", "run.steps=6400",
]  # fmt: skip


def test_the_point_mass_experiment_stopped_keeps_finished_conditions(tmp_path):
    args = ["experiment", "pointmass-aftereffect", "--controllers", "none,rwm",
            "--out-dir", str(tmp_path), *PM_SHORT]  # fmt: skip
    proc = _start(*args)
    kept = tmp_path / "pointmass-aftereffect-seed0-none-reaches.npz"
    _wait_for(proc, kept.is_file)
    out, err, _ = _stop(proc, signal.SIGTERM)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "interrupted (SIGTERM)" in err
    partial = json.loads((tmp_path / "pointmass-aftereffect-aftereffect.partial.json").read_text())
    assert partial["partial"] is True and partial["stopped_by"] == "SIGTERM"
    assert partial["done"] == [{"condition": "none", "reaches": str(kept)}]
    assert partial["missing"] == [{"condition": "rwm"}]
    assert "1 of 2 conditions" in out
    assert not (tmp_path / "pointmass-aftereffect-summary.json").exists()

    again = _run(*args)
    assert again.returncode == 0, again.stderr
    assert "resuming the interrupted experiment" in again.stdout
    assert f"none: reused {kept}" in again.stdout
    summary = json.loads((tmp_path / "pointmass-aftereffect-summary.json").read_text())
    assert set(summary) == {"none", "rwm"}
    assert not (tmp_path / "pointmass-aftereffect-aftereffect.partial.json").exists()
