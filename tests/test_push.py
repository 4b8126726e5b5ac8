"""Push with the mouse: the spring's force moves each kind of body in the push's direction, bad
input is refused with a message, a push is an event of the recording, and in a real browser a
drag on the body changes its velocity in the direction of the drag."""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest

from rwm_lab.config.scene import PROJECT_DIR, load_scene
from rwm_lab.envs.push import MAX_ACCEL, spring_force, tree_mass
from rwm_lab.sim.preflight import build_session
from rwm_lab.sim.run import run

PUSH_STEPS = 8


def _grabbed(session) -> int:
    model = session.env.model
    return int(model.body("torso").id) if model.nbody > 2 else 1


def _run_with_push(name: str, pushed: bool, reach: float):
    """Mean velocity (world) of the grabbed body over PUSH_STEPS steps, and the records."""
    s = build_session(load_scene(name), seed=0)
    run(s, 3, [])
    b = _grabbed(s)
    data = s.env.data
    start = np.array(data.xipos[b])
    if pushed:
        p = np.array(data.xpos[b])
        s.apply(
            "push", phase="start", body=b, point=p.tolist(), target=(p + [reach, 0, 0]).tolist()
        )
    records: list = []
    run(s, PUSH_STEPS, [records.append])
    s.apply("push", phase="end")
    mean_v = (np.array(data.xipos[b]) - start) / (PUSH_STEPS * s.env.control_dt)
    run(s, 1, [records.append])
    return s, mean_v, records


@pytest.mark.parametrize(
    "name, reach",
    [("pointmass-aftereffect", 0.05), ("walker-step", 0.4), ("humanoid-stand", 0.4)],
)
def test_a_push_changes_the_velocity_in_its_direction(name, reach):
    """Against the same run without the push (the same seed: the same steps otherwise), the
    body's mean velocity over the push changes along the push (+x), more than across it (the
    spring may carry the body past the pointer and pull back: the mean force need not be +x)."""
    _, v0, _ = _run_with_push(name, False, reach)
    s, v1, records = _run_with_push(name, True, reach)
    dv = v1 - v0
    forces = np.array([r.push_force for r in records[:PUSH_STEPS]])
    assert all(r.push_force is None for r in records[PUSH_STEPS:])
    assert dv[0] > 0.05, f"{name}: mean velocity change {dv} m/s"
    assert dv[0] > abs(dv[1]), f"{name}: {dv}"
    assert forces[0][0] > 0 and float(np.dot(dv, forces[0])) > 0  # the first pull: +x
    summary = records[-1].push
    assert summary is not None and summary.steps == PUSH_STEPS
    assert summary.body == ("puck" if name.startswith("pointmass") else "torso")
    cap = tree_mass(s.env.model, _grabbed(s)) * MAX_ACCEL
    assert summary.peak_force <= cap + 1e-9
    assert not np.any(s.env.data.xfrc_applied), "the force stays after the push ended"


def test_the_spring_is_scaled_by_the_mass_and_capped():
    f1 = spring_force(1.0, np.zeros(3), [0.1, 0, 0], np.zeros(3))
    f40 = spring_force(40.0, np.zeros(3), [0.1, 0, 0], np.zeros(3))
    np.testing.assert_allclose(f40, 40 * f1)
    far = spring_force(2.0, np.zeros(3), [0, 100.0, 0], np.zeros(3))
    np.testing.assert_allclose(far, [0, 2.0 * MAX_ACCEL, 0])


@pytest.mark.parametrize(
    "kwargs, says",
    [
        ({"phase": "grab"}, "phase='grab'; accepted: start, update, end"),
        ({"phase": "start", "body": 0, "point": [0, 0, 0], "target": [0, 0, 0]}, "body=0"),
        ({"phase": "start", "body": 1, "point": [0, 0, 0], "target": [np.inf, 0, 0]}, "target="),
        ({"phase": "start", "body": 1, "point": [np.nan, 0, 0], "target": [0, 0, 0]}, "point="),
        ({"phase": "update", "target": [1.0, 2.0]}, "accepted: 3 finite numbers"),
    ],
)
def test_bad_pushes_are_refused_with_a_message(kwargs, says):
    s = build_session(load_scene("pointmass-aftereffect"), seed=0)
    with pytest.raises(ValueError, match=None) as err:
        s.apply("push", **kwargs)
    assert says in str(err.value) and "\n" not in str(err.value)
    assert s.push is None


def test_a_non_finite_force_is_refused():
    s = build_session(load_scene("pointmass-aftereffect"), seed=0)
    with pytest.raises(ValueError, match="force=.*accepted: 3 finite numbers"):
        s.env.apply_force(1, [np.nan, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert not np.any(s.env.data.xfrc_applied)


def test_a_push_is_an_event_of_the_recording(tmp_path):
    from rwm_lab.sinks.readback import load_recording
    from rwm_lab.sinks.record import RerunRecorder

    s = build_session(load_scene("pointmass-aftereffect"), seed=0)
    path = tmp_path / "push.rrd"
    rec = RerunRecorder(path, s.scene, s.env.actuator_names, env=s.env)
    run(s, 5, [rec])
    p = np.array(s.env.data.xpos[1])
    s.apply("push", phase="start", body=1, point=p.tolist(), target=(p + [0.05, 0, 0]).tolist())
    run(s, 10, [rec])
    s.apply("push", phase="end")
    run(s, 5, [rec])
    rec.close()
    back = load_recording(path)
    pushes = [e for e in back.events if e.kind == "push"]
    assert [e.step for e in pushes] == [5]
    assert "puck: 0.10 s, peak" in pushes[0].text
    force = back.scalars["perturbation/push/force"]
    assert np.nansum(~np.isnan(force)) == 1 and 0 < np.nanmax(force) <= MAX_ACCEL
    np.testing.assert_allclose(np.nanmax(back.scalars["perturbation/push/duration"]), 0.10)


# ---- the panel ------------------------------------------------------------------------------------


def _wait(cond, timeout=30.0, what="condition"):
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def humanoid_lab(tmp_path):
    from rwm_lab.panel import serve

    app = serve(
        "humanoid-stand", port=0, block=False, environment_map=False, recordings_dir=tmp_path
    )
    yield app
    app.stop()


def _said(app, text: str) -> bool:
    return any(text in t for t, _ in app.runner.current_messages())


def test_paused_and_second_tab_pushes_are_refused(humanoid_lab):
    app = humanoid_lab
    mp, b = app.push, _grabbed(app.session)
    app.runner.pause()
    _wait(lambda: not app.runner.playing, what="paused")
    mp.drag(b, 1, "start", (0, 0, 1), (0.2, 0, 1))
    assert _said(app, "refused: the loop is paused") and mp.owner is None
    app.runner.play()
    _wait(lambda: app.runner.playing, what="playing")
    mp.drag(b, 1, "start", (0, 0, 1), (0.2, 0, 1))
    assert mp.owner == 1
    mp.drag(b, 2, "start", (0, 0, 1), (-0.2, 0, 1))
    assert _said(app, "refused: another tab is pushing the body") and mp.owner == 1
    _wait(lambda: app.session.push is not None and app.session.push.forces, what="a push")
    mp.drag(b, 2, "end", (0, 0, 1), (-0.2, 0, 1))  # the refused tab lets go: nothing changes
    assert app.session.push is not None
    mp.drag(b, 1, "end", (0, 0, 1), (0.2, 0, 1))
    _wait(lambda: app.session.push is None, what="the push released")
    _wait(lambda: _said(app, "pushed torso"), what="the push said")


CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


@pytest.mark.browser
@pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason="needs Debian's chromium")
def test_dragging_the_body_in_a_real_browser_pushes_it(humanoid_lab, tmp_path):
    """The humanoid stands still; a drag to the right (world +x, seen from the side) pulls its
    torso: during the push its velocity points +x, and the recorded force does too."""
    sync_api = pytest.importorskip("playwright.sync_api")
    app = humanoid_lab
    records: list = []
    app.runner.sinks.append(records.append)
    app.view.follow.value = False
    pw = sync_api.sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
    try:
        page = browser.new_context(viewport={"width": 1200, "height": 800}).new_page()
        page.set_default_timeout(30_000)
        page.goto(f"http://127.0.0.1:{app.server.get_port()}/")
        page.get_by_text("Connected").wait_for()
        _wait(lambda: len(app.server.get_clients()) > 0, what="a server-side client")
        client = next(iter(app.server.get_clients().values()))
        torso = np.array(app.session.env.data.xipos[_grabbed(app.session)])
        torso += app.view.nodes.root.position
        with client.atomic():  # side view: screen right is world +x
            client.camera.position = torso + np.array([0.0, -2.0, 0.0])
            client.camera.look_at = torso
        time.sleep(2.0)  # the camera reaches the page with its next frames
        box = page.locator('canvas[data-engine^="three.js"]').bounding_box()
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(cx, cy)
        page.mouse.down()
        page.mouse.move(cx + 15, cy, steps=3)
        page.mouse.move(cx + 160, cy, steps=10)
        _wait(lambda: app.session.push is not None, what="the drag to start a push")
        time.sleep(1.5)
        page.screenshot(path=str(PROJECT_DIR / "recordings" / "push-test.png"))
        page.mouse.up()
        _wait(lambda: any(r.push is not None for r in records), what="the push to end")
    finally:
        browser.close()
        pw.stop()
    pushed = [r for r in records if r.push_force is not None]
    assert len(pushed) >= 5
    nq = app.session.env.model.nq
    before = [r for r in records if r.step < pushed[0].step][-5:]
    v_before = np.mean([r.state[nq : nq + 3] for r in before], axis=0) if before else np.zeros(3)
    # world axes: x to the screen's right (the drag), y into the screen, z up; the torso is
    # pulled to the pointer, then hangs there held up (the force then mostly +z)
    v = np.array([r.state[nq : nq + 3] for r in pushed])
    fastest = v[int(np.argmax(v[:, 0]))]
    moved = pushed[-1].state[:3] - pushed[0].state[:3]
    pull = next(r.push_force for r in pushed if np.linalg.norm(r.push_force[:2]) > 10.0)
    said = f"velocity {fastest} m/s (before {v_before}), moved {moved} m, first pull {pull} N"
    assert pull[0] > 2 * abs(pull[1]), said  # the spring first pulls to the right
    assert fastest[0] - v_before[0] > 0.2 and fastest[0] > 2 * abs(fastest[1]), said
    assert moved[0] > 0.1 and moved[0] > 2 * abs(moved[1]), said
    summary = next(r.push for r in records if r.push is not None)
    assert summary.body == "torso" and summary.steps == len(pushed)
