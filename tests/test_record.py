"""Recordings: the public entity layout read back with rerun's RrdReader; Ctrl-C safety."""

import os
import signal
import subprocess
import sys
import time

import pytest
from rerun.chunk import RrdReader

from rwm_lab.cli import main


def rows(path, entity: str, static: bool = False) -> int:
    chunks = RrdReader(str(path)).stream().filter(content=entity).to_chunks()
    return sum(c.num_rows for c in chunks if c.is_static == static)


@pytest.fixture(scope="module")
def pointmass_rrd(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "pm.rrd"
    args = [
        "record",
        "pointmass-aftereffect",
        "--steps",
        "700",
        "--out",
        str(out),
        "--no-progress",
        "--set",
        "perturbation.offset_steps=100",
        "--controller",
        "rwm",
    ]
    assert main(args) == 0
    return out


@pytest.mark.parametrize(
    "entity",
    [
        "/metrics/latent_error",
        "/metrics/reward",
        "/controller/ac_norm",
        "/perturbation/gain/x",
        "/perturbation/gain/y",
        "/perturbation/rotation_deg",
        "/task/position",
        "/task/target",
    ],
)
def test_every_step_entities(pointmass_rrd, entity):
    assert rows(pointmass_rrd, entity) == 700


def test_event_entities(pointmass_rrd):
    # reaches end 80 steps into each 160-step trial: steps 80, 240, 400, 560
    assert rows(pointmass_rrd, "/reach/directional_error_deg") == 4
    assert rows(pointmass_rrd, "/density/**") >= 1


def test_timelines_present(pointmass_rrd):
    chunks = RrdReader(str(pointmass_rrd)).stream().filter(content="/metrics/reward").to_chunks()
    names = {n for c in chunks if not c.is_static for n in c.timeline_names}
    assert {"step", "sim_time"} <= names


def test_ctrl_c_closes_the_file_cleanly(tmp_path):
    out = tmp_path / "interrupted.rrd"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rwm_lab.cli",
            "record",
            "pointmass-aftereffect",
            "--steps",
            "1000000",
            "--out",
            str(out),
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def steps_on_disk() -> int:  # the file's static part (models, blueprint) comes first
        try:
            return rows(out, "/metrics/latent_error") if out.exists() else 0
        except (RuntimeError, ValueError):  # a chunk half written, no store yet: not yet
            return 0

    try:  # the record process never outlives the test
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and steps_on_disk() == 0:
            time.sleep(0.5)
        assert out.exists(), "the recording never started"
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    done = int(stdout.split("interrupted after ")[1].split()[0])
    assert done > 0
    assert rows(out, "/metrics/latent_error") == done
    assert rows(out, "/task/position") == done
    assert os.path.getsize(out) > 0


def test_latent_pca_density_axes(tmp_path):
    out = tmp_path / "pca.rrd"
    args = [
        "record",
        "pointmass-aftereffect",
        "--steps",
        "600",
        "--out",
        str(out),
        "--no-progress",
        "--set",
        "run.density_axes=latent-pca",
        "--set",
        "run.density_pca_steps=200",
        "--set",
        "run.density_every=250",
    ]
    assert main(args) == 0
    assert rows(out, "/density/unperturbed") == 3  # steps 249, 499 and at the close
    assert rows(out, "/density/axes") == 1
