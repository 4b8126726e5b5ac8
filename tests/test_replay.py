"""Replay in the panel (`rwm-lab serve --replay FILE`, the Replay folder): the cursor's clock,
the body and plots drawn from the recorded step, bad files refused while the live loop goes
on, and (browser) the timeline dragged to a step shows that step's pose and plots."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from rwm_lab.config.scene import load_scene
from rwm_lab.panel import serve
from rwm_lab.panel.replay import ReplayCursor, put_state
from rwm_lab.sinks.readback import (
    IDENTITY_ENTITY,
    STATE_ENTITY,
    Event,
    identity,
    load_recording,
)

RWM_LAB = [sys.executable, "-m", "rwm_lab.cli"]
STEPS = 160


def _wait(cond, timeout=30.0, what="condition"):
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A point-mass recording with its No-Adaptation twin, written by `rwm-lab record`."""
    out = tmp_path_factory.mktemp("replay") / "pm.rrd"
    cmd = [*RWM_LAB, "record", "pointmass-aftereffect", "--steps", str(STEPS), "--twin"]
    subprocess.run([*cmd, "--out", str(out), "--no-progress"], check=True, timeout=240)
    return out


def _write(path: Path, ident: dict | None, state: np.ndarray | None) -> Path:
    """An .rrd with the given identity and state (what a recording of another version, of a
    missing model or without state looks like)."""
    rec = rr.RecordingStream("rwm_lab", recording_id=path.stem)
    rec.save(path)
    if ident is not None:
        rec.log(IDENTITY_ENTITY, rr.AnyValues(identity=json.dumps(ident)), static=True)
    n = 5
    idx = [rr.TimeColumn("step", sequence=np.arange(n))]
    rec.send_columns("metrics/reward", indexes=idx, columns=rr.Scalars.columns(scalars=np.ones(n)))
    if state is not None:
        cols = rr.AnyValues.columns(state=state.ravel())
        rec.send_columns(STATE_ENTITY, indexes=idx, columns=cols.partition([state.shape[1]] * n))
    rec.flush(timeout_sec=10.0)
    rec.disconnect()
    return path


def _bad_files(recording: Path, folder: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, what its one-line refusal must say)."""
    ident = load_recording(recording).identity
    text = folder / "notes.rrd"
    text.write_text("not a recording\n")
    old = _write(folder / "old.rrd", {**ident, "version": 99}, np.zeros((5, 4)))
    stateless = _write(folder / "stateless.rrd", ident, None)
    walker = identity(load_scene("walker-step"), "rwm")  # a scene with a checkpoint
    walker["scene"]["agent"]["checkpoint"] = "checkpoints/nowhere.safetensors"
    missing = {**walker, "checkpoints": {"checkpoints/nowhere.safetensors": "0" * 64}}
    no_model = _write(folder / "nomodel.rrd", missing, np.zeros((5, 4)))
    return {
        "absent": (folder / "absent.rrd", "no such recording"),
        "not a recording": (text, "not a rerun recording"),
        "another version": (old, "format version 99"),
        "no state": (stateless, "replay/state"),
        "missing model": (no_model, "model it was recorded with is missing"),
    }


# ---- the clock ------------------------------------------------------------------------------------
def test_cursor_plays_at_its_speed_steps_and_jumps_between_events():
    events = [
        Event(0, "episode-start", ""),
        Event(40, "perturbation-on", ""),
        Event(90, "fall", ""),
    ]
    c = ReplayCursor(np.arange(100), control_dt=0.05, events=events)
    c.advance(1.0)
    assert c.row == 0  # paused: nothing moves
    c.playing = True
    c.advance(1.0)  # 1 s at 1x: 20 agent steps of 50 ms
    assert c.step == 20
    c.speed = 0.1
    c.advance(1.0)
    assert c.step == 22
    c.speed = 10.0
    c.advance(10.0)  # past the end: stops on the last row
    assert (c.step, c.playing) == (99, False)
    c.seek_step(30)
    assert c.jump(forward=True).kind == "perturbation-on" and c.step == 40
    assert c.jump(forward=True).kind == "fall" and c.step == 90
    assert c.jump(forward=True) is None and c.step == 90
    assert c.jump(forward=False).step == 40
    c.single(-1)
    assert c.step == 39
    c.single(+1)
    c.single(+1)
    assert c.step == 41


# ---- the panel, server side -------------------------------------------------------------------------
@pytest.fixture
def replay_lab(recording, tmp_path):
    shutil.copy(recording, tmp_path / recording.name)
    app = serve(
        port=0, block=False, environment_map=False, recordings_dir=tmp_path, replay=recording
    )
    _wait(lambda: app.replay.active, what="the replay to open")
    yield app
    app.stop()


def _body_positions(app) -> np.ndarray:
    return np.array([f.position for _, f in sorted(app.view.nodes.frames.items())])


def test_replay_draws_the_recorded_step_and_plots_its_window(replay_lab, recording):
    app, rec = replay_lab, load_recording(recording)
    assert not app.runner.playing  # the live loop waits while the recording plays
    step = 97
    app.runner.call(lambda r: app.replay._move(lambda c: c.seek_step(step)))
    _wait(lambda: app.replay.slider.value == step, what="the cursor at the step")
    _wait(lambda: app.live.steps["step"][-1] == step, what="the plots at the step")
    row = rec.step_index(step)
    env = app.replay.env
    put_state(env, rec.state[row])
    want = np.array([env.data.xpos[b] for b in sorted(app.view.nodes.frames)])
    np.testing.assert_allclose(_body_positions(app), want, atol=1e-9)
    assert np.allclose(want[:, :2], rec.points["task/position"][row][None, :])
    assert app.live.steps["reward"][-1] == pytest.approx(rec.scalars["metrics/reward"][row])
    assert app.live.twin["reward"][-1] == pytest.approx(rec.scalars["twin/metrics/reward"][row])
    assert app.view.ghost is not None and app.twin_shown
    assert f"step {step} (row {row + 1} of {len(rec)})" in app.status.content

    # Played at 2x for ~1 s of wall time: ~2 s of simulated time went by.
    app.replay.speed_dd.value = "2x"
    app.runner.call(lambda r: (app.replay._set_speed(), app.replay._move(lambda c: c.seek_step(0))))
    app.runner.call(lambda r: app.replay._set_playing(True))
    _wait(lambda: 20 < app.replay.cursor.step < 60, what="the replay to play from 0")
    t1, p1 = time.perf_counter(), app.replay.cursor.position
    _wait(lambda: app.replay.cursor.step > 120, what="the replay to play on")
    t2, p2 = time.perf_counter(), app.replay.cursor.position
    rate = (p2 - p1) * env.control_dt / (t2 - t1)
    assert 1.0 < rate < 2.5, rate  # x real time (frames land late on a busy machine)

    app.runner.call(lambda r: app.replay.close())
    _wait(lambda: not app.replay.active and app.runner.playing, what="the live scene back")
    first = app.session.step_count
    _wait(lambda: app.session.step_count > first + 5, what="the live loop stepping")


def test_bad_files_are_refused_in_the_folder_while_the_live_loop_runs(recording, tmp_path):
    bad = _bad_files(recording, tmp_path)
    app = serve(port=0, block=False, environment_map=False, recordings_dir=tmp_path)
    try:
        for name, (path, said) in bad.items():
            first = app.session.step_count
            assert not app.replay.open(path), name
            text = app.replay.md.content
            assert text.startswith("refused: ") and said in text and "\n" not in text, (name, text)
            assert not app.replay.active
            _wait(lambda f=first: app.session.step_count > f + 3, what=f"the loop after {name}")
        app.replay.refresh()
        assert {"old.rrd", "nomodel.rrd", "stateless.rrd"} <= set(app.replay.file_dd.options)
    finally:
        app.stop()


def test_serve_replay_refuses_a_bad_file_in_one_line(recording, tmp_path):
    for name, (path, said) in _bad_files(recording, tmp_path).items():
        cmd = [*RWM_LAB, "serve", "--replay", str(path), "--port", "0"]
        p = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=120)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2, (name, p.stderr)
        assert len(lines) == 1 and lines[0].startswith("rwm-lab: error: "), (name, p.stderr)
        assert said in lines[0] and "Traceback" not in p.stderr, (name, lines)


# ---- the timeline in a real browser ------------------------------------------------------------------
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


@pytest.fixture(scope="module")
def walker_recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "walker.rrd"
    cmd = [*RWM_LAB, "record", "walker-step", "--steps", "120", "--twin", "--no-progress"]
    subprocess.run([*cmd, "--out", str(out)], check=True, timeout=300)
    return out


@pytest.mark.browser
@pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason="needs Debian's chromium")
def test_dragging_the_timeline_shows_that_steps_pose_and_plots(walker_recording, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    rec = load_recording(walker_recording)
    app = serve(
        port=0,
        block=False,
        environment_map=False,
        recordings_dir=tmp_path,
        replay=walker_recording,
    )
    pw = sync_api.sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
    try:
        _wait(lambda: app.replay.active, what="the replay to open")
        page = browser.new_context(viewport={"width": 1400, "height": 900}).new_page()
        page.set_default_timeout(30_000)
        page.goto(f"http://127.0.0.1:{app.server.get_port()}/")
        page.get_by_text("Connected").wait_for()
        page.locator("p", has_text="replaying").first.wait_for()
        alerts = page.get_by_role("alert")
        for i in range(alerts.count()):  # the software-WebGL notice hides part of the page
            close = alerts.nth(i).get_by_role("button")
            if close.count():
                close.first.click()

        # Drag the Step slider's thumb to 70% of its track.
        slider_id = page.locator("label", has_text="Step").first.get_attribute("for")
        track = page.locator(f"[id='{slider_id}']")
        thumb = track.get_by_role("slider")
        box, knob = track.bounding_box(), thumb.bounding_box()
        page.mouse.move(knob["x"] + knob["width"] / 2, knob["y"] + knob["height"] / 2)
        page.mouse.down()
        target_x = box["x"] + 0.7 * box["width"]
        for k in range(1, 11):
            page.mouse.move(knob["x"] + (target_x - knob["x"]) * k / 10, knob["y"] + 5)
        page.mouse.up()
        _wait(lambda: app.replay.cursor.step > 0.5 * rec.steps[-1], what="the cursor dragged")
        time.sleep(1.0)  # the last drag update applied
        step = app.replay.cursor.step
        assert int(thumb.get_attribute("aria-valuenow")) == step
        assert 0.6 * rec.steps[-1] < step < 0.8 * rec.steps[-1]

        # The pose the browser draws is that step's recorded state.
        row = rec.step_index(step)
        env = app.replay.env
        put_state(env, rec.state[row])
        root = app.view.nodes.root_name
        bodies = {b: f"{root}/{name}" for b, name in _body_nodes(app).items()}
        for b, name in bodies.items():
            page.wait_for_function(
                "([n, x, z]) => { const o = window.__viserMutable.nodeRefFromName[n];"
                " return o && Math.abs(o.position.x - x) < 1e-4"
                " && Math.abs(o.position.z - z) < 1e-4; }",
                arg=[name, float(env.data.xpos[b][0]), float(env.data.xpos[b][2])],
            )

        # And the plots end at that step, with its reward.
        uuid = app.plots["reward"]._impl.uuid
        page.wait_for_function(
            "([u, s]) => { const d = window.__viserTestpoints?.uplots?.[u]?.chart?.data;"
            " return d && d[0][d[0].length - 1] === s; }",
            arg=[uuid, step],
        )
        last = page.evaluate(
            "(u) => { const d = window.__viserTestpoints.uplots[u].chart.data;"
            " return [d[1][d[1].length - 1], d.length]; }",
            uuid,
        )
        assert last[0] == pytest.approx(rec.scalars["metrics/reward"][row], abs=1e-6)
        assert last[1] == 3  # the twin's reward beside the adapted body's
        page.locator("p", has_text=f"step {step} (row {row + 1} of {len(rec)})").wait_for()
        out = Path(__file__).resolve().parents[1] / "recordings" / "replay-browser-test.png"
        out.parent.mkdir(exist_ok=True)
        page.screenshot(path=str(out))
    finally:
        browser.close()
        pw.stop()
        app.stop()


def _body_nodes(app) -> dict[int, str]:
    """body id -> its node's name under the model's root."""
    root = app.view.nodes.root_name + "/"
    return {b: f.name.removeprefix(root) for b, f in app.view.nodes.frames.items()}
