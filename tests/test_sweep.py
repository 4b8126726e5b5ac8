"""`rwm-lab sweep` on Ray: the same tables as runs made without Ray, resume, failures, --address.

Tiny point-mass runs (F fitted on 1000 steps, pi_c 2 x 64, 320 agent steps with 40-step trials,
so every phase has reaches). Each test that runs tasks starts a Ray (~3 s plus the workers'
imports); a sweep whose tasks are all stored starts none.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from rwm_lab.cli import main
from rwm_lab.config.scene import load_scene
from rwm_lab.core.metrics import BOOTSTRAP_STAGES, seed_bootstrap
from rwm_lab.studies import sweep
from rwm_lab.studies.aftereffect import run_aftereffect, summarise
from rwm_lab.studies.sweep_tables import pointmass_table

SCENE = "pointmass-aftereffect"
SETS = [
    "agent.fit_steps=1000",
    "controller.hidden=[64,64]",
    "env.trial_steps=40",
    "perturbation.offset_steps=80",
    "perturbation.on_steps=160",
    "perturbation.off_steps=80",
]
STEPS = 320


def _argv(out: Path, *extra: str) -> list[str]:
    sets = [a for s in SETS for a in ("--set", s)]
    return ["sweep", SCENE, *sets, "--steps", str(STEPS), "--out-dir", str(out), "--no-progress"]


def _summary(out: Path) -> dict:
    return json.loads((out / f"{SCENE}-sweep.json").read_text())


def _short_temp() -> Path:
    """Ray's socket paths must stay under 107 bytes: a short folder in /tmp."""
    return Path(tempfile.mkdtemp(prefix="rwmt-", dir="/tmp"))


@pytest.fixture
def ray_tmp():
    path = _short_temp()
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """One sweep on a local Ray with 2 workers: none and rwm, seeds 0 and 1."""
    out = tmp_path_factory.mktemp("sweep")
    ray_tmp = _short_temp()
    argv = _argv(out) + ["--controllers", "none,rwm", "--seeds", "0-1", "--workers", "2"]
    rc = main(argv + ["--ray-temp-dir", str(ray_tmp)])
    shutil.rmtree(ray_tmp, ignore_errors=True)
    return out, rc, argv


def test_parse_seeds_and_grid():
    assert sweep.parse_seeds("0-3,7, 2") == [0, 1, 2, 3, 7]
    with pytest.raises(ValueError, match="low <= high"):  # the one seed-list rule
        sweep.parse_seeds("3-1")
    axes = sweep.parse_grid(["controller.hidden=[64,64],[32]", "controller.lr=1e-3,3e-4"])
    assert axes == [("controller.hidden", ["[64,64]", "[32]"]), ("controller.lr", ["1e-3", "3e-4"])]
    assert len(sweep.grid_points(axes)) == 4 and sweep.grid_points([]) == [{}]
    with pytest.raises(ValueError, match="section.key=v1,v2"):
        sweep.parse_grid(["lr=1"])
    paired = sweep.parse_grid(
        ["perturbation.gain_low+perturbation.gain_high=-0.5:0.5,-0.9:-0.6", "controller.leak=0,1"]
    )
    points = sweep.grid_points(paired)
    assert len(points) == 4  # the paired axis is one axis of two points, times two leaks
    assert points[0] == {
        "perturbation.gain_low": "-0.5",
        "perturbation.gain_high": "0.5",
        "controller.leak": "0",
    }
    assert points[3]["perturbation.gain_low"] == "-0.9" and points[3]["controller.leak"] == "1"
    with pytest.raises(ValueError, match="joined by ':'"):
        sweep.parse_grid(["perturbation.gain_low+perturbation.gain_high=-0.5"])
    with pytest.raises(ValueError, match="already a grid axis"):
        sweep.parse_grid(["controller.lr=1", "controller.lr+controller.leak=1:2"])
    with pytest.raises(ValueError, match=r"run.seed is set by the sweep itself \(from --seeds"):
        sweep.parse_grid(["run.seed=1,2"])  # each task's seed would override it
    with pytest.raises(ValueError, match="no value; accepted: one or more"):
        sweep.parse_grid(["controller.lr=,"])


def test_seed_bootstrap_resamples_seeds_not_values():
    groups = [np.array([0.0, 0.0]), np.array([1.0, 1.0, 1.0, 1.0])]
    est, lo, hi = seed_bootstrap(groups, np.mean, stages=1, n_resamples=2000)
    assert est == pytest.approx(4 / 6)
    assert lo == 0.0 and hi == 1.0  # a resample is all one seed or a mix of whole seeds
    assert seed_bootstrap([np.array([2.0])], np.mean, stages=1) == (2.0, 2.0, 2.0)
    # two stages also resample within a seed: an all-ones seed still gives 1, but a mixed
    # seed's values spread the interval beyond what whole seeds give
    mixed = [np.array([0.0, 1.0]), np.array([0.0, 1.0])]
    assert seed_bootstrap(mixed, np.mean, stages=1) == (0.5, 0.5, 0.5)
    _, lo2, hi2 = seed_bootstrap(mixed, np.mean, stages=2, n_resamples=2000)
    assert lo2 < 0.5 < hi2
    with pytest.raises(ValueError, match="stages=3: accepted: 1 or 2"):
        seed_bootstrap(mixed, stages=3)


def test_the_summary_says_which_interval_it_gives(swept):
    out, _, _ = swept
    summary = _summary(out)
    assert summary["interval"] == BOOTSTRAP_STAGES[1]
    assert summary["interval"].startswith("seed bootstrap, one stage")
    assert summary["family"] == "reaching"


def test_table_is_bitwise_the_runs_without_ray(swept):
    out, rc, _ = swept
    assert rc == 0
    summary = _summary(out)
    tasks = summary["tasks"]
    assert (tasks["total"], tasks["reused"], tasks["ran"], tasks["failed"]) == (4, 0, 4, 0)
    scene = load_scene(SCENE, SETS).replace("run", steps=STEPS)
    series = {c: {s: run_aftereffect(scene, c, seed=s) for s in (0, 1)} for c in ("none", "rwm")}
    table = summary["points"][0]["conditions"]
    for c, by_seed in series.items():
        for s, ser in by_seed.items():
            assert table[c]["per_seed"][str(s)] == summarise(ser)  # exact floats
    # the aggregated table, made from the runs without Ray, is the same to the bit
    local = pointmass_table(
        {
            c: {s: {"reach_errors": x.errors, "reach_phases": x.phases} for s, x in d.items()}
            for c, d in series.items()
        }
    )
    assert json.loads(json.dumps(local)) == table
    assert (out / f"{SCENE}-sweep.png").stat().st_size > 0


def test_a_second_run_reruns_nothing(swept, capsys):
    out, _, argv = swept
    traces = sorted((out / "traces").glob("*.npz"))
    stamps = [p.stat().st_mtime_ns for p in traces]
    assert main(argv) == 0  # all stored: no Ray started
    summary = _summary(out)
    tasks = summary["tasks"]
    assert (tasks["reused"], tasks["ran"], tasks["failed"], summary["ray_s"]) == (4, 0, 0, 0.0)
    assert [p.stat().st_mtime_ns for p in traces] == stamps
    assert "4 reused" in capsys.readouterr().out


def test_a_failing_grid_point_is_reported_and_the_rest_goes_on(swept, ray_tmp):
    out, _, _ = swept
    # gains=[] is the scene's own setting (its traces are stored); [1.0] passes the scene's
    # checks but the task raises: the point mass has two actuators
    argv = _argv(out) + ["--controllers", "none", "--seeds", "0", "--workers", "2"]
    argv += ["--grid", "perturbation.gains=[],[1.0]", "--ray-temp-dir", str(ray_tmp)]
    assert main(argv) == 1
    summary = _summary(out)
    tasks = summary["tasks"]
    assert (tasks["total"], tasks["reused"], tasks["ran"], tasks["failed"]) == (2, 1, 1, 1)
    (failed,) = summary["failed"]  # reported with its settings
    assert (failed["condition"], failed["seed"], failed["grid"], failed["steps"]) == (
        "none",
        0,
        {"perturbation.gains": "[1.0]"},
        STEPS,
    )
    assert "one per actuator" in failed["error"]
    good = summary["points"][0]["conditions"]["none"]  # the rest is in the table
    assert good["seeds"] == 1 and "error" not in good["per_seed"]["0"]
    assert summary["points"][1]["conditions"] == {}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # a second Ray (the head's own processes): ~15 s idle, much more on a busy box
def test_sweep_on_an_existing_cluster_with_address(tmp_path, ray_tmp):
    ray_bin = Path(sys.executable).with_name("ray")
    port = _free_port()
    temp = ray_tmp
    env = {**os.environ, **sweep.LOOPBACK_ENV}
    head = subprocess.Popen(
        [
            str(ray_bin),
            "start",
            "--head",
            "--block",
            "--node-ip-address=127.0.0.1",
            f"--port={port}",
            f"--temp-dir={temp}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: stopped below, nothing else
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert head.poll() is None, "ray start exited"
                assert time.monotonic() < deadline, "the Ray head did not start"
                time.sleep(0.3)
        out = tmp_path / "out"
        argv = _argv(out) + ["--controllers", "none", "--seeds", "3"]
        assert main(argv + ["--address", f"127.0.0.1:{port}"]) == 0
        summary = _summary(out)
        assert summary["tasks"]["ran"] == 1 and summary["tasks"]["failed"] == 0
        scene = load_scene(SCENE, SETS).replace("run", steps=STEPS)
        expected = summarise(run_aftereffect(scene, "none", seed=3))
        assert summary["points"][0]["conditions"]["none"]["per_seed"]["3"] == expected
    finally:
        os.killpg(head.pid, signal.SIGTERM)  # the head's group only
        try:
            head.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(10)


def test_ray_local_only_reaches_rays_private_switch(monkeypatch):
    """`ray_local_only` sets Ray's private `ENABLE_RAY_CLUSTER`, which Ray reads when it picks
    the node's address: a Ray that renames the constant or stops reading it at call time fails
    here (the local sweep would then listen beyond 127.0.0.1)."""
    from ray._common.network_utils import is_localhost
    from ray._private import ray_constants, services

    from rwm_lab.studies.ray_pool import LOOPBACK_ENV, ray_local_only

    assert hasattr(ray_constants, "ENABLE_RAY_CLUSTER")  # before: setting it would create it
    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", True)
    monkeypatch.setattr(
        os, "environ", {k: v for k, v in os.environ.items() if k not in LOOPBACK_ENV}
    )
    ray_local_only()
    assert ray_constants.ENABLE_RAY_CLUSTER is False
    assert all(os.environ[k] == v for k, v in LOOPBACK_ENV.items())
    assert is_localhost(services.get_node_ip_address())
