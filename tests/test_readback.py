"""Recordings read back for replay: the state per step puts the body where it was, the series and
events are on the same rows, and a file that cannot be replayed is refused in one line."""

import json
import uuid

import numpy as np
import pytest
import rerun as rr

from rwm_lab.cli import main
from rwm_lab.envs.registry import build_env
from rwm_lab.sinks.readback import (
    IDENTITY_ENTITY,
    RECORDING_VERSION,
    Event,
    Recording,
    RecordingError,
    load_recording,
)

PM = ["perturbation.offset_steps=100", "agent.fit_steps=400"]
WALKER = ["perturbation.offset_steps=40", "perturbation.on_steps=40", "perturbation.off_steps=40"]
# every actuator at 5-10% of its strength: the humanoid falls within ~30 steps, again and again
HUMANOID = ["perturbation.gain_low=-0.95", "perturbation.gain_high=-0.9"]


def _record(tmp_path_factory, scene: str, steps: int, sets, *extra) -> Recording:
    out = tmp_path_factory.mktemp(scene) / f"{scene}.rrd"
    args = ["record", scene, "--steps", str(steps), "--out", str(out), "--no-progress"]
    for s in sets:
        args += ["--set", s]
    assert main([*args, *extra]) == 0
    return load_recording(out)


@pytest.fixture(scope="module")
def pm(tmp_path_factory):
    return _record(tmp_path_factory, "pointmass-aftereffect", 300, PM, "--controller", "rwm")


@pytest.fixture(scope="module")
def walker(tmp_path_factory):
    return _record(tmp_path_factory, "walker-step", 130, WALKER, "--twin")


@pytest.fixture(scope="module")
def humanoid(tmp_path_factory):
    return _record(tmp_path_factory, "humanoid-stand", 120, HUMANOID, "--controller", "none")


@pytest.mark.parametrize(
    "which,steps,width",
    [("pm", 300, 4), ("walker", 130, 9 + 9), ("humanoid", 120, 28 + 27)],
)
def test_one_state_row_per_step(which, steps, width, request):
    rec = request.getfixturevalue(which)
    assert rec.state.shape == (steps, width) and rec.state.dtype == np.float64
    np.testing.assert_array_equal(rec.steps, np.arange(steps))
    np.testing.assert_allclose(np.diff(rec.sim_time), rec.sim_time[0], rtol=1e-6)
    assert np.isfinite(rec.state).all()
    assert rec.state[:, 0].std() > 0  # the body moved: not one state repeated
    for key in ("metrics/reward", "metrics/latent_error", "controller/ac_norm"):
        assert rec.scalars[key].shape == (steps,) and np.isfinite(rec.scalars[key]).all()
    assert any(k.startswith("perturbation/gain/") for k in rec.scalars)
    assert rec.step_index(int(rec.steps[steps // 2])) == steps // 2


def test_pointmass_state_puts_the_puck_where_it_was(pm):
    env = build_env(pm.scene, pm.seed)
    positions = pm.points["task/position"]
    for k in (0, 57, 150, 299):
        env.set_state(pm.state[k])
        np.testing.assert_allclose(env.position, positions[k], atol=1e-6)  # float32 points
        np.testing.assert_array_equal(env.get_state(), pm.state[k])


@pytest.mark.parametrize("which", ["walker", "humanoid"])
def test_dmc_state_puts_the_body_where_it_was(which, request):
    rec = request.getfixturevalue(which)
    env = build_env(rec.scene, rec.seed)
    heights = rec.scalars["task/head_height"]
    for k in (0, 33, len(rec) - 1):
        env.set_state(rec.state[k])  # the body's height is computed from the state alone
        assert env.head_height() == pytest.approx(heights[k], abs=1e-9)
    assert abs(heights[0] - heights[-1]) > 1e-3  # the check compares different poses


def test_the_identity_rebuilds_the_scene_and_names_the_model(pm, humanoid):
    assert pm.scene.name == "pointmass-aftereffect" and pm.condition == "rwm"
    assert pm.scene.perturbation.offset_steps == 100 and pm.scene.agent.fit_steps == 400
    assert pm.seed == 0 and pm.actuator_names == ("x", "y")
    assert pm.identity["version"] == RECORDING_VERSION and pm.rwm_lab_version
    assert "[perturbation]" in pm.identity["scene_text"]  # the scene file's own text
    assert humanoid.condition == "none" and humanoid.scene.perturbation.gain_low == -0.95
    ((name, sha),) = humanoid.checkpoints.items()
    assert name.endswith("humanoid-stand-wm.safetensors") and len(sha) == 64
    assert humanoid.identity["state"] == {"kind": "DMCEnv", "nq": 28, "nv": 27}


def test_events_on_the_timeline(pm, walker, humanoid):
    assert pm.events[:2] == [
        Event(0, "episode-start", "episode 0 starts"),
        Event(100, "perturbation-on", "perturbation on"),
    ]
    kinds = [(e.step, e.kind) for e in walker.events]
    assert (40, "perturbation-on") in kinds and (80, "perturbation-off") in kinds
    assert (120, "perturbation-on") in kinds
    falls = humanoid.events_of("fall")
    assert falls and falls[0].step < 60
    starts = [e.step for e in humanoid.events_of("episode-start")]
    assert starts[0] == 0 and falls[0].step + 1 in starts  # a fall ends the episode
    assert humanoid.scalars["episode/fell"][falls[0].step] == 1.0
    assert humanoid.next_event(falls[0].step) == Event(
        falls[0].step + 1, "episode-start", "episode 1 starts"
    )
    assert humanoid.previous_event(falls[0].step).step < falls[0].step


def test_the_twin_state_is_on_the_same_rows(walker):
    assert walker.twin_state is not None and walker.twin_state.shape == walker.state.shape
    env = build_env(walker.scene, walker.seed)
    heights = walker.scalars["twin/task/head_height"]
    for k in (0, 64, len(walker) - 1):  # the twin's own body, not the main one's
        env.set_state(walker.twin_state[k])
        assert env.head_height() == pytest.approx(heights[k], abs=1e-9)
    assert not np.allclose(walker.twin_state[-1], walker.state[-1])


# ---- refused files -------------------------------------------------------------------------------
def _plain_recording(path, identity: dict | None = None, state: bool = False, push=None):
    """A rerun recording with a reward series and, optionally, an identity, a state and a
    push (step, text) as the recorder logs one."""
    rec = rr.RecordingStream("rwm_lab", recording_id=str(uuid.uuid4()))
    rec.save(str(path))
    steps = np.arange(10)
    rec.send_columns(
        "metrics/reward",
        indexes=[rr.TimeColumn("step", sequence=steps)],
        columns=rr.Scalars.columns(scalars=np.ones(10)),
    )
    if state:
        cols = rr.AnyValues.columns(state=np.zeros(40)).partition([4] * 10)
        rec.send_columns("replay/state", [rr.TimeColumn("step", sequence=steps)], cols)
    if push is not None:
        rec.set_time("step", sequence=push[0])
        rec.log("perturbation/push/force", rr.Scalars(12.5))
        rec.log("perturbation/push/body", rr.TextLog(push[1]))
        resets = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 2], float)  # guard events at steps 4, 7
        rec.send_columns(
            "controller/resets",
            indexes=[rr.TimeColumn("step", sequence=steps)],
            columns=rr.Scalars.columns(scalars=resets),
        )
    if identity is not None:
        rec.log(IDENTITY_ENTITY, rr.AnyValues(identity=json.dumps(identity)), static=True)
    rec.flush(timeout_sec=10)
    rec.disconnect()
    return path


def _damaged(src, dst):
    """The file with 5,000 bytes in its middle overwritten by zeros (a bad disk, a bad copy)."""
    data = src.read_bytes()
    mid = len(data) // 2
    dst.write_bytes(data[:mid] + bytes(5000) + data[mid + 5000 :])
    return dst


@pytest.mark.parametrize(
    "make,says",
    [
        (lambda d, pm: (d / "notes.rrd").write_text("hello") and d / "notes.rrd", "not a rerun"),
        (lambda d, pm: d / "absent.rrd", "no such file"),
        (lambda d, pm: d, "not a regular file"),
        (lambda d, pm: _damaged(pm.path, d / "damaged.rrd"), "truncated or damaged"),
        (lambda d, pm: _plain_recording(d / "old.rrd"), "replay/identity"),
        (
            lambda d, pm: _plain_recording(
                d / "nostate.rrd", {**pm.identity, "version": RECORDING_VERSION}
            ),
            "lacks what replay needs: replay/state (the body's state per step)",
        ),
        (
            lambda d, pm: _plain_recording(d / "v9.rrd", {**pm.identity, "version": 9}, True),
            f"format version 9 (rwm-lab 0.1.0); this rwm-lab reads version {RECORDING_VERSION}",
        ),
        (
            lambda d, pm: _plain_recording(d / "foreign.rrd", {"format": "other"}, True),
            "replay/identity is not an rwm-lab identity",
        ),
    ],
    ids=[
        "text",
        "absent",
        "directory",
        "truncated",
        "no-identity",
        "no-state",
        "version",
        "foreign",
    ],
)
def test_a_file_that_cannot_be_replayed_is_refused_in_one_line(tmp_path, pm, make, says):
    path = make(tmp_path, pm)
    with pytest.raises(RecordingError) as err:
        load_recording(path)
    msg = str(err.value)
    assert says in msg and str(path) in msg and "\n" not in msg
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("keep", [1.0, 0.6], ids=["footer-cut", "mid-message"])
def test_a_file_without_its_footer_keeps_its_steps(tmp_path, pm, keep):
    """What SIGKILL leaves: no footer, and maybe half a message at the end; every whole message
    before it reads back (the steps come before the closing blueprint and footer)."""
    data = pm.path.read_bytes()
    cut = tmp_path / "killed.rrd"
    cut.write_bytes(data[: min(int(len(data) * keep), len(data) - 10)])
    rec = load_recording(cut)
    assert not rec.complete and len(rec) == len(pm)
    np.testing.assert_array_equal(rec.state, pm.state)
    assert pm.complete


def test_a_recording_made_without_the_state_is_refused_naming_it(tmp_path):
    out = tmp_path / "small.rrd"
    args = ["record", "pointmass-aftereffect", "--steps", "20", "--out", str(out)]
    assert main([*args, "--no-progress", "--no-state", "--set", PM[1]]) == 0
    with pytest.raises(RecordingError, match=r"lacks what replay needs: replay/state \(the body"):
        load_recording(out)


def test_a_push_is_an_event_with_its_own_text(tmp_path, pm):
    path = _plain_recording(
        tmp_path / "push.rrd", pm.identity, state=True, push=(3, "torso, 0.40 s, peak 12.5 N")
    )
    rec = load_recording(path)
    assert rec.events_of("push") == [Event(3, "push", "push: torso, 0.40 s, peak 12.5 N")]
    assert rec.scalars["perturbation/push/force"][3] == 12.5
    assert np.isnan(rec.scalars["perturbation/push/force"][2])
    assert [(e.step, e.text) for e in rec.events_of("guard")] == [
        (4, "divergence guard (event 1)"),
        (7, "divergence guard (event 2)"),
    ]
    assert [e.kind for e in rec.events] == ["push", "guard", "guard"]  # in step order


def test_a_recording_started_mid_run_keeps_its_own_steps(tmp_path):
    """The panel's Start recording: the recorder joins a session that has run for a while."""
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sim.run import run
    from rwm_lab.sim.session import Session
    from rwm_lab.sinks.record import RerunRecorder

    session = Session(load_scene("pointmass-aftereffect", PM), seed=3)
    run(session, 30, [])
    path = tmp_path / "panel.rrd"
    recorder = RerunRecorder(
        path, session.scene, session.env.actuator_names, env=session.env, condition="rwm"
    )
    run(session, 40, [recorder])
    recorder.close()
    rec = load_recording(path)
    np.testing.assert_array_equal(rec.steps, np.arange(30, 70))
    assert rec.step_index(45) == 15 and rec.step_index(0) == 0 and rec.step_index(99) == 39
    assert rec.seed == 3 and rec.condition == "rwm"
    np.testing.assert_allclose(rec.sim_time[0], 31 * session.env.control_dt)
    assert not rec.events_of("episode-start")  # it joined an episode already under way
