"""`rwm-lab video`: a recording rendered offscreen (MuJoCo's renderer on Mesa) into an .mp4
whose frames are decoded back and counted; bad input refused in one line, nothing overwritten.

Each render runs in a child process: MuJoCo fixes its OpenGL back end when it is first
imported, and this test process may have imported it already."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rwm_lab.studies.video import FPS, frame_rows

ROOT = Path(__file__).resolve().parents[1]
RWM_LAB = [sys.executable, "-m", "rwm_lab.cli"]
STEPS = 100
POINT_MASS_DT = 0.01
"""The point mass's agent step, s (envs/pointmass.py: 5 physics steps of 2 ms)."""


def _run(args, env=None, timeout=300):
    return subprocess.run(
        [*RWM_LAB, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A point-mass recording with its No-Adaptation twin, 100 agent steps (1 simulated s)."""
    path = tmp_path_factory.mktemp("video") / "pm.rrd"
    done = _run(
        [
            "record",
            "pointmass-aftereffect",
            "--steps",
            str(STEPS),
            "--twin",
            "--no-progress",
            "--out",
            str(path),
        ]
    )
    assert done.returncode == 0, done.stderr
    return path


def _decode(path: Path) -> tuple[dict, list[np.ndarray]]:
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = reader.__next__()
    w, h = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]
    return meta, frames


def test_frame_rows_cover_the_simulated_time():
    rows = frame_rows(100, 0.01)  # 1 s of point mass
    assert len(rows) == 30 and rows[0] == 0 and rows[-1] <= 99
    assert np.all(np.diff(rows) >= 0)
    walker = frame_rows(200, 0.05)  # 10 s of walker: 20 steps a second shown at 30 frames
    assert len(walker) == 300 and walker[-1] == 199
    assert np.bincount(walker).max() == 2 and np.bincount(walker).min() == 1


def test_video_decodes_to_30_frames_per_simulated_second(recording, tmp_path):
    out = tmp_path / "run.mp4"
    done = _run(
        [
            "video",
            str(recording),
            "--out",
            str(out),
            "--width",
            "160",
            "--height",
            "120",
            "--no-progress",
        ]
    )
    assert done.returncode == 0, done.stderr
    meta, frames = _decode(out)
    expected = STEPS * POINT_MASS_DT * FPS
    assert abs(len(frames) - expected) <= 1, (len(frames), expected)
    assert meta["size"] == (160, 120)
    assert abs(meta["fps"] - FPS) < 1e-6
    assert f"wrote {len(frames)} frames" in done.stdout
    first, last = frames[0].astype(int), frames[-1].astype(int)
    assert np.abs(first - last).max() > 60, "the puck should have moved"
    overlay, floor = first[2:14, 2:40].mean(), first[-20:, -40:].mean()
    assert overlay < floor - 60, "the overlay's dark box at the top left"


def test_overlay_names_step_controller_rwm_and_gains(recording):
    from rwm_lab.sinks.readback import load_recording
    from rwm_lab.studies.video import Overlay

    rec = load_recording(recording)
    lines = Overlay(rec, 240).lines(50, 0.5)
    text = "\n".join(lines)
    assert lines[0].startswith(f"step {int(rec.steps[50])} ")
    assert "controller rwm" in text and "RWM on" in text
    rec.condition = "none"
    assert "RWM off (no adaptation)" in Overlay(rec, 240).lines(50, 0.5)[1]
    gains = [rec.scalars[f"perturbation/gain/{a}"][50] for a in ("x", "y")]
    assert "gains " + " ".join(f"{g:.2f}" for g in gains) in text
    assert "No-Adaptation twin" in text


GHOST = """
import json, sys
import numpy as np
from rwm_lab.studies.video import choose_renderer
choose_renderer()
from rwm_lab.sinks.readback import load_recording
from rwm_lab.studies.video import SceneRenderer
rec = load_recording(sys.argv[1])
row = 60
rec.twin_state[row, 0] += 0.06  # the twin's puck 6 cm to the side of the adapted one
with_ghost = SceneRenderer(rec, 160, 120).render(row).astype(int)
rec.twin_state = None
alone = SceneRenderer(rec, 160, 120).render(row).astype(int)
print(json.dumps({"changed": int((np.abs(with_ghost - alone).sum(axis=2) > 30).sum())}))
"""


def test_twin_drawn_as_a_ghost(recording):
    done = subprocess.run(
        [sys.executable, "-c", GHOST, str(recording)],
        cwd=ROOT,
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["changed"] > 10


BAD = [  # (name, what to do to the inputs, extra argv, environment, words the message holds)
    ("not a recording", "text-rrd", [], {}, "is not a rerun recording"),
    ("no such recording", "missing-rrd", [], {}, "no such file"),
    ("out exists", "existing-out", [], {}, "pass --overwrite"),
    (
        "renderer cannot start",
        "existing-out",
        ["--overwrite"],
        {"MUJOCO_GL": "bogus"},
        "libegl-mesa0",
    ),
    ("odd width", "", ["--width", "161"], {}, "even numbers"),
    ("not an mp4", "", ["--out-suffix", ".avi"], {}, "a .mp4 file"),
]


@pytest.mark.parametrize(("name", "setup", "extra", "env", "words"), BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_one_line_exit_2_nothing_written(
    recording, tmp_path, name, setup, extra, env, words
):
    rrd, out = recording, tmp_path / "run.mp4"
    if setup == "text-rrd":
        rrd = tmp_path / "notes.rrd"
        rrd.write_text("not a recording\n")
    elif setup == "missing-rrd":
        rrd = tmp_path / "missing.rrd"
    elif setup == "existing-out":
        out.write_bytes(b"an earlier video")
    if "--out-suffix" in extra:
        out, extra = out.with_suffix(extra[1]), []
    done = _run(["video", str(rrd), "--out", str(out), "--no-progress", *extra], env=env)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith("rwm-lab: error: "), done.stderr
    assert words in lines[0]
    if setup == "existing-out":
        assert out.read_bytes() == b"an earlier video"
    else:
        assert not out.exists()
    assert not list(tmp_path.glob(".*.part.mp4"))
