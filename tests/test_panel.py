"""The live panel without a browser: MuJoCo -> viser geometry, the paced loop, the app's wiring."""

from __future__ import annotations

import math
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import viser

from rwm_lab.config.scene import load_scene
from rwm_lab.panel.app import LabApp, serve
from rwm_lab.panel.geometry import (
    GEOM_KINDS,
    BodyNodes,
    capsule_mesh,
    compose,
    geom_specs,
    mesh_arrays,
)
from rwm_lab.panel.page import Columns, clamp
from rwm_lab.panel.runner import LabRunner
from rwm_lab.panel.text import speed_from_choice

ALL_GEOMS = """
<mujoco>
  <asset><mesh name="tet" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="a" pos="0.1 0.2 0.3" euler="10 20 30">
      <freejoint/>
      <geom type="box" size="0.1 0.2 0.05" rgba="1 0 0 1"/>
      <geom type="sphere" size="0.05" pos="0.2 0 0"/>
      <body name="b" pos="0 0 0.4">
        <joint type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0.1" size="0.03"/>
        <geom type="cylinder" size="0.04 0.1" pos="0 0.1 0" euler="90 0 0"/>
        <geom type="ellipsoid" size="0.05 0.1 0.02" rgba="0 1 0 0.5"/>
        <geom type="mesh" mesh="tet" pos="0 -0.1 0"/>
        <geom type="sphere" size="0.02" group="3"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

HANDLE_TYPES = {
    "plane": viser.GridHandle,
    "sphere": viser.IcosphereHandle,
    "ellipsoid": viser.IcosphereHandle,
    "box": viser.BoxHandle,
    "cylinder": viser.CylinderHandle,
    "capsule": viser.MeshHandle,
    "mesh": viser.MeshHandle,
}


def _model(name: str) -> mujoco.MjModel:
    if name == "all-geoms":
        return mujoco.MjModel.from_xml_string(ALL_GEOMS)
    if name == "pointmass":
        from rwm_lab.envs.pointmass import PointMassReach

        return PointMassReach().model
    from rwm_lab.envs.dmc import DMCEnv

    return DMCEnv(*name.split("-")).model


@pytest.fixture(scope="module")
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


@pytest.mark.parametrize("name", ["all-geoms", "pointmass", "walker-walk", "humanoid-stand"])
def test_every_geom_becomes_a_node_posed_like_mujoco(server, name):
    model = _model(name)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    data.qpos[:] = model.qpos0 + rng.normal(0, 0.3, model.nq)
    mujoco.mj_normalizeQuat(model, data.qpos)
    mujoco.mj_forward(model, data)

    specs = geom_specs(model)
    drawable = [g for g in range(model.ngeom) if model.geom_group[g] < 3]
    assert [s.geom_id for s in specs] == drawable
    nodes = BodyNodes(server.scene, model, f"/test-{name}", specs)
    nodes.update(data)
    try:
        for s in specs:
            assert isinstance(nodes.geoms[s.geom_id], HANDLE_TYPES[s.kind]), s.kind
        for b, frame in nodes.frames.items():
            np.testing.assert_allclose(frame.position, data.xpos[b])
            np.testing.assert_allclose(frame.wxyz, data.xquat[b])
        for s in specs:  # body frame pose composed with the geom's local pose = MuJoCo's geom pose
            handle = nodes.geoms[s.geom_id]
            if s.body_id == 0:
                pos, quat = handle.position, handle.wxyz
            else:
                f = nodes.frames[s.body_id]
                pos, quat = compose(f.position, f.wxyz, handle.position, handle.wxyz)
            np.testing.assert_allclose(pos, data.geom_xpos[s.geom_id], atol=1e-9)
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, quat)
            np.testing.assert_allclose(mat, data.geom_xmat[s.geom_id], atol=1e-9)
    finally:
        nodes.remove()


def test_all_geom_kinds_are_covered():
    kinds = {s.kind for s in geom_specs(_model("all-geoms"))}
    assert kinds == set(GEOM_KINDS.values())


def test_geom_sizes_and_colours():
    model = _model("all-geoms")
    specs = {s.kind: s for s in geom_specs(model)}
    box = specs["box"]
    np.testing.assert_allclose(box.rgba, [1, 0, 0, 1])
    assert box.size.tolist() == pytest.approx([0.1, 0.2, 0.05])
    assert specs["ellipsoid"].rgba[3] == pytest.approx(0.5)
    assert specs["capsule"].size[0] == pytest.approx(0.03)
    assert specs["capsule"].size[1] == pytest.approx(np.linalg.norm([0.3, 0, 0.1]) / 2)


def test_capsule_mesh_lies_on_the_capsule_and_faces_outward():
    r, h = 0.05, 0.2
    v, f = capsule_mesh(r, h, segments=12, rings=3)
    axis = np.clip(v[:, 2], -h, h)
    dist = np.linalg.norm(v - np.stack([0 * axis, 0 * axis, axis], 1), axis=1)
    np.testing.assert_allclose(dist, r, rtol=1e-5)
    tri = v[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = tri.mean(1)
    outward = centre - np.stack(
        [0 * centre[:, 2], 0 * centre[:, 2], np.clip(centre[:, 2], -h, h)], 1
    )
    area = np.linalg.norm(normal, axis=1)
    keep = area > 1e-12  # the poles' degenerate triangles have no direction
    assert np.all(np.einsum("ij,ij->i", normal[keep], outward[keep]) > 0)
    assert f.max() < len(v) and f.dtype == np.uint32


def test_mesh_arrays_read_the_compiled_mesh():
    model = _model("all-geoms")
    v, f = mesh_arrays(model, 0)
    assert v.shape == (4, 3) and f.shape == (4, 3)


# ---- the loop thread ------------------------------------------------------------------------------
def _scene(**kw):
    overrides = ["agent.fit_steps=1000", "controller.hidden=[64, 64]"]
    overrides += [f"{k}={v}" for k, v in kw.items()]
    return load_scene("pointmass-aftereffect", overrides)


@pytest.fixture(scope="module")
def session_factory():
    from rwm_lab.sim.session import Session

    return lambda **kw: Session(_scene(**kw))


def _switch(lab, name: str) -> None:
    """`lab.switch_scene(name)` once no earlier switch is still finishing: the panel refuses a
    switch while one is loading ("still loading a scene"), and a test must not race it."""
    _wait(lambda: not lab.scenes.loading.locked(), timeout=30)
    lab.switch_scene(name)


def _wait(cond, timeout=10.0):
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


def test_commands_are_validated_at_once_and_applied_by_the_loop(session_factory):
    session = session_factory()
    runner = LabRunner(session, playing=False).start()
    try:
        with pytest.raises(ValueError):
            runner.submit("set_controller", name="pid")
        with pytest.raises(ValueError):
            runner.submit("set_lr", lr=float("nan"))
        with pytest.raises(ValueError):
            runner.submit("no_such_command")
        runner.submit("set_controller", name="none")
        runner.submit("inject_perturbation", magnitude=30.0)
        _wait(lambda: session.controller.name == "none" and session.perturbation.manual)
        assert session.step_count == 0  # applied while paused, between steps
        applied_in = []
        runner.call(lambda r: applied_in.append(__import__("threading").current_thread().name))
        _wait(lambda: applied_in)
        assert applied_in == ["rwm-lab-loop"]
    finally:
        runner.stop()


def test_single_step_advances_exactly_one_step(session_factory):
    runner = LabRunner(session_factory(), playing=False).start()
    try:
        for n in (1, 2, 3):
            runner.single_step()
            _wait(lambda n=n: runner.session.step_count == n)
        time.sleep(0.05)
        assert runner.session.step_count == 3 and not runner.playing
    finally:
        runner.stop()


def test_paced_loop_never_runs_ahead_of_real_time(session_factory):
    session = session_factory()
    frames = []
    runner = LabRunner(session, on_frame=lambda r, recs: frames.append(len(recs)), speed=2.0)
    t0 = time.perf_counter()
    runner.start()
    time.sleep(0.5)
    runner.stop()
    elapsed = time.perf_counter() - t0
    assert session.step_count <= 2.0 * elapsed / session.env.control_dt + 2
    assert session.step_count > 0 and sum(frames) <= session.step_count
    assert len(frames) >= 5  # ~30 frames/s


def test_the_loop_survives_a_failing_action(session_factory):
    runner = LabRunner(session_factory(), speed=math.inf).start()
    try:
        runner.call(lambda r: 1 / 0)
        _wait(lambda: any("ZeroDivisionError" in m for m in runner.messages))
        assert runner.running and not runner.playing  # paused, not dead

        def broken_sink(record):
            raise OSError("disk full")

        runner.sinks.append(broken_sink)
        runner.play()
        n = runner.session.step_count
        _wait(lambda: runner.session.step_count > n + 10)
        assert broken_sink not in runner.sinks
        assert any("stopped: disk full" in m for m in runner.messages)
    finally:
        runner.stop()


def test_rolling_window_and_clamping():
    r = Columns(3, ("step", "reward"))
    for i in range(5):
        r.append(step=i, reward=10 * i)
    assert r["step"].tolist() == [2, 3, 4] and r["reward"].tolist() == [20, 30, 40]
    assert r.table("reward", "step").tolist() == [[20, 2], [30, 3], [40, 4]]
    assert len(r) == 3 and r.count == 5
    with pytest.raises(KeyError, match="needs the columns"):
        r.append(step=5)  # a row with a column missing would keep an old value
    assert clamp(5.0, 0.0, 1.0, "m")[0] == 1.0 and "clamped" in clamp(5.0, 0.0, 1.0, "m")[1]
    assert clamp("x", 0.0, 1.0, "m") == (0.0, "m='x' is not a number; set to 0 (accepted: [0, 1])")
    assert clamp(float("nan"), 1e-6, 1e-1, "lr")[0] == 1e-6
    assert clamp(0.5, 0.0, 1.0, "m") == (0.5, None)
    assert math.isinf(speed_from_choice("max")) and speed_from_choice("0.1x") == pytest.approx(0.1)
    with pytest.raises(ValueError, match="accepted: 0.1x"):
        speed_from_choice("11x")


# ---- the app, driven from Python ------------------------------------------------------------------
@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("panel")
    good = tmp / "pointmass-small.toml"
    text = Path(_scene().path).read_text()
    good.write_text(
        text.replace("fit_steps = 6000", "fit_steps = 1000")
        .replace('name = "pointmass-aftereffect"', 'name = "pointmass-small"')
        .replace("target_radius = 0.1", "target_radius = 0.08")
        .replace("hidden = [512, 512]", "hidden = [64, 64]")
        .replace("offset_steps = 2560", "offset_steps = 480")
        .replace("on_steps = 10240", "on_steps = 960")
        .replace("off_steps = 5120", "off_steps = 480")
    )
    misfit = tmp / "misfit.toml"  # loads, but its density axes are not in the observation
    misfit.write_text(
        good.read_text()
        .replace('name = "pointmass-small"', 'name = "misfit"')
        .replace("density_pair = [0, 1]", "density_pair = [0, 40]")
    )
    bad = tmp / "broken.toml"
    bad.write_text(
        'name = "broken"\n[env]\nkind = "dmc"\n[agent]\nkind = "tdmpc2"\n'
        'checkpoint = "no/such/file.safetensors"\n'
    )
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.scene.configure_environment_map(hdri=None)
    scene = _scene()
    app = LabApp(
        server,
        scene,
        recordings_dir=tmp / "recordings",
        scene_sources={
            scene.name: scene.path,
            "pointmass-small": good,
            "broken": bad,
            "misfit": misfit,
        },
    )
    app.start()
    yield app
    app.stop()


def test_panel_actions_reach_the_session(lab):
    lab.controller.set_controller("none")
    _wait(lambda: lab.session.controller.name == "none")
    assert lab.controller.rwm_cb.value is False and lab.controller.controller_dd.value == "none"
    lab.perturbation.magnitude.value = 500.0  # out of range for a rotation: clamped, with a message
    lab.perturbation.mode_dd.value = "rotation"
    lab.perturbation.inject()
    _wait(lambda: lab.session.perturbation.manual)
    assert lab.perturbation.magnitude.value == 180.0
    assert any("clamped to 180" in m for m in lab.runner.messages)
    lab.page.submit("remove_perturbation")
    _wait(lambda: not lab.session.perturbation.manual)
    from rwm_lab.panel.controls import LR_RANGE  # the range `controller.lr` declares

    lab.controller.lr.value = 5 * LR_RANGE[1]  # beyond the field's range: clamped, with a message
    lab.controller.set_lr()
    assert lab.controller.lr.value == pytest.approx(LR_RANGE[1])
    assert any(f"clamped to {LR_RANGE[1]:g}" in m for m in lab.runner.messages)
    lab.controller.set_controller("rwm")
    _wait(lambda: lab.session.controller.name == "rwm")
    lab.controller.lr.value = 1e-3
    lab.controller.set_lr()
    _wait(lambda: lab.session.controller.lr == 1e-3)


def test_gain_sliders_set_manual_gains(lab):
    lab.perturbation.gain_sliders[0].value = 1.5
    lab.perturbation.set_gains()
    _wait(
        lambda: (
            lab.session.perturbation.manual
            and lab.session.perturbation.state(0).gains[0] == pytest.approx(1.5)
        )
    )
    lab.page.submit("remove_perturbation")
    _wait(lambda: not lab.session.perturbation.manual)


def test_drift_speed_rescales_the_drift(lab):
    base = lab.session.scene.perturbation.drift_tau_steps
    lab.perturbation.drift_speed.value = 4.0
    lab.perturbation.set_drift_speed()
    _wait(lambda: lab.session.perturbation.config.drift_tau_steps == pytest.approx(base / 4))


def test_status_and_plots_stream(lab):
    lab.runner.play()
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 20)
    _wait(lambda: "fps" in lab.status.content)  # measured over a second or more
    assert "sim speed" in lab.status.content and "agent steps/s" in lab.status.content
    x = lab.plots["reward"].data[0]
    _wait(lambda: lab.plots["reward"].data[0][-1] > x[-1])
    assert len(lab.plots["latent_error"].data[0]) <= lab.window


def test_trajectory_density_is_shown(lab):
    lab.runner.play()
    _wait(lambda: "unperturbed" in lab.density.md.content, timeout=30)
    image = lab.density.img.image
    from rwm_lab.panel.density import HEIGHT_PX, WIDTH_PX

    assert image.shape == (HEIGHT_PX, WIDTH_PX, 3) and image.std() > 0  # not a blank tile
    # the caption names the scene's axes, not obs[0] / obs[1]
    assert "x: x position (m), y: y position (m)" in lab.density.md.content


def test_the_density_figure_has_axes_titles_and_a_colour_scale():
    from rwm_lab.panel.density import density_figure

    counts = {"perturbed-rwm": np.eye(8) * 5, "unperturbed": np.ones((8, 8))}
    fig = density_figure(
        counts, ("hip (rad)", "knee (rad)"), (-1, 0.4, -1.6, 0.1), ("unperturbed",)
    )
    heat, other, bar = fig.axes
    assert heat.get_title().startswith("unperturbed") and "64 steps" in heat.get_title()
    assert other.get_title().startswith("perturbed-rwm")
    assert heat.get_xlabel() == "hip (rad)" and heat.get_ylabel() == "knee (rad)"
    assert heat.get_xlim() == (-1, 0.4) and bar.get_ylabel() == "log(1 + steps per bin)"


def test_the_theory_gauge_shows_theorem_1_live_and_goes_into_a_recording(lab):
    lab.runner.play()
    assert lab.theory.sink is None and "off" in lab.theory.md.content
    lab.runner.call(lambda _: lab.theory.set(True))
    _wait(lambda: "assumption" in lab.theory.md.content)
    assert lab.theory.checkbox.value is True and lab.runner.sinks[0] is lab.theory.sink
    latest = lab.theory.sink.latest
    assert latest["alpha"] > 0 and latest["bound"] >= latest["epsilon"]
    _wait(lambda: len(lab.theory_plot.data[0]) > 5)
    step, err, bound = lab.theory_plot.data
    assert np.all(np.diff(step) > 0) and np.isfinite(err).all() and np.isfinite(bound).all()
    lab.runner.call(lambda _: lab.recorder.start())  # the recorder after the gauge: theory/*
    _wait(lambda: lab.recording is not None)
    path = lab.recording.path
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 30)
    lab.runner.call(lambda _: lab.recorder.stop("stopped"))
    _wait(lambda: lab.recording is None)
    from rerun.chunk import RrdReader

    chunks = RrdReader(str(path)).stream().filter(content="/theory/bound").to_chunks()
    assert sum(c.to_record_batch().num_rows for c in chunks if not c.is_static) > 0
    lab.runner.call(lambda _: lab.theory.set(False))
    # the command ends by showing "off": wait for that (the sink is dropped a moment before)
    _wait(lambda: lab.theory.sink is None and "off" in lab.theory.md.content)
    assert lab.theory.checkbox.value is False


def test_recording_writes_a_file(lab):
    lab.runner.call(lambda _: lab.recorder.start())
    _wait(lambda: lab.recording is not None)
    path = lab.recording.path
    assert path.parent == lab.recorder.recordings_dir and path.name.startswith(
        "pointmass-aftereffect-"
    )
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 30)
    lab.runner.call(lambda _: lab.recorder.stop("stopped"))
    _wait(lambda: lab.recording is None)
    assert path.stat().st_size > 0 and path.name in lab.recorder.text()


def test_a_scene_that_fails_keeps_the_old_one_running(lab):
    old = lab.session
    _switch(lab, "broken")
    _wait(lambda: any("'broken' failed to load" in m for m in lab.runner.messages))
    assert lab.session is old and lab.simulation.scene_dd.value == old.scene.name
    n = old.step_count
    _wait(lambda: old.step_count > n + 5)


def test_a_switch_goes_through_the_preflight_of_record(lab):
    """A scene that loads but does not fit its environment is refused with the preflight's
    message (what `rwm-lab record` says), and the old scene goes on."""
    old = lab.session
    _switch(lab, "misfit")
    _wait(lambda: any("'misfit' failed to load" in m for m in lab.runner.messages), timeout=30)
    (said,) = [m for m in lab.runner.messages if "'misfit' failed to load" in m]
    assert "SceneError" in said and "[run] density_pair=[0, 40]" in said, said
    assert "accepted: indices in [0, 5]" in said
    assert lab.session is old and lab.simulation.scene_dd.value == old.scene.name
    n = old.step_count
    _wait(lambda: old.step_count > n + 5)


def test_switching_scene_rebuilds_the_loop_and_the_3d_scene(lab):
    old_session, old_root = lab.session, lab.view.nodes.root_name
    _switch(lab, "pointmass-small")
    _wait(lambda: lab.session is not old_session, timeout=30)
    assert (
        lab.view.nodes.root_name != old_root and lab.simulation.scene_dd.value == "pointmass-small"
    )
    np.testing.assert_allclose(np.linalg.norm(lab.session.env.targets, axis=1), 0.08)
    n = lab.session.step_count
    _wait(lambda: lab.session.step_count > n + 5)


def test_aftereffect_demo_runs_the_schedule_and_shows_reach_errors(lab):
    if lab.session.scene.name != "pointmass-small":
        before = lab.session
        _switch(lab, "pointmass-small")
        _wait(lambda: lab.session is not before, timeout=30)
    old = lab.session
    _wait(
        lambda: not lab.scenes.loading.locked(), timeout=30
    )  # a switch still finishing refuses it
    lab.run_aftereffect_demo()
    _wait(lambda: lab.session is not old, timeout=30)
    assert lab.session.controller.name == "rwm" and math.isinf(lab.runner.speed)
    assert lab.simulation.speed.value == "max"  # the box says what it means
    _wait(lambda: lab.demo.md.content.startswith("demo done"), timeout=60)
    _, angle, errors = lab.reach_plot.data  # the rotation behind, the errors drawn last
    assert len(errors) == 1920 // 160 and set(angle) == {0.0, 45.0}
    assert "first washout reach" in lab.demo.md.content and lab.runner.speed == 1.0
    _wait(lambda: "Demo result" in lab.result_md.content)  # written just after "demo done"
    assert lab.simulation.speed.value == "1x"
    n = len(lab.demo.reaches)  # after the demo its curve stays as it ended
    k = lab.session.step_count
    _wait(lambda: lab.session.step_count > k + 400, timeout=30)
    assert len(lab.demo.reaches) == n == len(lab.reach_plot.data[0])
    _switch(lab, "pointmass-aftereffect")
    _wait(lambda: lab.session.scene.name == "pointmass-aftereffect", timeout=30)
    assert lab.result_md.content == ""  # no result from another run


def test_the_twin_runs_in_lockstep_on_the_same_plots_and_can_be_dropped(lab):
    if lab.session.scene.name != "pointmass-small":
        before = lab.session
        _switch(lab, "pointmass-small")
        _wait(lambda: lab.session is not before, timeout=30)
    _wait(lambda: not lab.scenes.loading.locked(), timeout=30)  # the switch has finished
    old = lab.session
    lab.controller.twin_cb.value = True
    lab._set_twin(True)
    _wait(lambda: lab.session is not old and lab.runner.twin is not None, timeout=30)
    twin = lab.runner.twin
    assert twin.controller.name == "none" and twin.seed == lab.session.seed
    assert lab.runner.sim_speed >= 0.0  # never a speed measured across the swap
    _wait(lambda: lab.twin_shown and len(lab.plots["reward"].data) == 3, timeout=20)
    labels = [x["label"] for x in lab.reach_plot.series]
    assert labels[-2:] == ["No-Adaptation twin", "error"]  # RWM's points drawn on top
    assert lab.view.ghost is not None and lab.view.ghost_trail is not None
    lab.perturbation.mode_dd.value = "rotation"
    lab.perturbation.inject()  # a manual perturbation meets the twin too
    _wait(lambda: twin.perturbation.manual and lab.session.perturbation.manual)
    assert twin.perturbation.state(0).angle_deg == lab.session.perturbation.state(0).angle_deg
    lab.controller.set_controller("jacobian")  # controller changes stay on the adapted body
    _wait(lambda: lab.session.controller.name == "jacobian")
    assert twin.controller.name == "none"
    assert abs(lab.session.step_count - twin.step_count) <= 1
    lab.page.submit("remove_perturbation")
    _wait(lambda: not twin.perturbation.manual)
    lab.controller.twin_cb.value = False
    lab._set_twin(False)
    _wait(lambda: lab.runner.twin is None and lab.view.ghost is None)
    _wait(lambda: not lab.twin_shown and len(lab.plots["reward"].data) == 2, timeout=20)
    lab.controller.set_controller("rwm")


def test_sim_speed_restarts_on_a_swap(session_factory):
    runner = LabRunner(session_factory(), playing=True, speed=math.inf).start()
    try:
        _wait(lambda: runner.session.sim_time > 5.0, timeout=30)
        speeds = []
        fresh = session_factory()
        runner.call(lambda r: r.replace_session(fresh))
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 1.5:
            speeds.append(runner.sim_speed)
            time.sleep(0.01)
        assert runner.session is fresh and min(speeds) >= 0.0
    finally:
        runner.stop()


# ---- serve ----------------------------------------------------------------------------------------
SERVE_SCRIPT = """
import faulthandler
import signal
import sys
import rwm_lab.panel.app as app

faulthandler.register(signal.SIGUSR1, all_threads=True)  # the test asks for stacks on a hang
# Ctrl-C as in a terminal, however pytest was started: a shell's background job inherits
# SIGINT ignored, and so would this process
signal.signal(signal.SIGINT, signal.default_int_handler)

start = app.LabApp.start
def start_recording_too(self):  # as if the user pressed "Start recording" at once
    start(self)
    self.runner.call(lambda _: self._start_recording())
    return self
app.LabApp.start = start_recording_too
app.serve(port=0, overrides=["agent.fit_steps=1000", "controller.hidden=[64, 64]"],
          recordings_dir=sys.argv[1], environment_map=False)
"""


def test_serve_prints_the_url_and_ctrl_c_closes_the_recording(tmp_path):
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-c", SERVE_SCRIPT, str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "serving scene" in line:
                break
        assert "at http://127.0.0.1:" in lines[-1], lines
        _wait(lambda: any(tmp_path.glob("*.rrd")), timeout=30)
        proc.send_signal(signal.SIGINT)
        try:
            out = proc.communicate(timeout=90)[0]  # a loaded machine stops slowly
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)  # every thread's stack into the output
            time.sleep(2.0)
            proc.kill()
            raise AssertionError("serve did not stop:\n" + proc.communicate()[0]) from None
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    (rrd,) = tmp_path.glob("pointmass-aftereffect-*.rrd")
    assert f"recording saved to {rrd}" in out
    from rerun.chunk import RrdReader  # closed cleanly: the file reads back with its steps

    chunks = RrdReader(str(rrd)).stream().filter(content="/metrics/latent_error").to_chunks()
    assert sum(c.to_record_batch().num_rows for c in chunks) > 0


def test_serve_warns_when_not_bound_to_localhost(capsys):
    from rwm_lab.panel import serve

    app = serve(
        "pointmass-aftereffect",
        host="127.0.0.2",
        port=0,
        block=False,
        overrides=["agent.fit_steps=1000", "controller.hidden=[64, 64]"],
        environment_map=False,
        playing=False,
    )
    try:
        out = capsys.readouterr().out
        assert "WARNING: serving on 127.0.0.2" in out and "http://127.0.0.2:" in out
    finally:
        app.stop()


def test_a_scene_that_cannot_be_drawn_leaves_the_old_one(lab, monkeypatch):
    import rwm_lab.panel.view as view_module

    old = lab.session
    real = view_module.BodyNodes
    calls = []

    def failing_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("no GPU for you")
        return real(*args, **kwargs)

    monkeypatch.setattr(view_module, "BodyNodes", failing_once)
    _switch(
        lab, "pointmass-small" if old.scene.name != "pointmass-small" else "pointmass-aftereffect"
    )
    _wait(lambda: any("could not be drawn" in m for m in lab.runner.messages), timeout=30)
    assert lab.session is old and lab.simulation.scene_dd.value == old.scene.name
    n = old.step_count
    _wait(lambda: old.step_count > n + 5)


def test_the_pose_blend_moves_between_two_agent_steps():
    from rwm_lab.panel.geometry import PoseBlend

    blend = PoseBlend()
    assert blend.at(0.0) is None
    q0 = np.array([[1.0, 0.0, 0.0, 0.0]])
    q1 = np.array([[np.cos(0.5), 0.0, 0.0, np.sin(0.5)]])  # turned 1 rad about z
    blend.push(0.0, np.zeros((1, 3)), q0)
    blend.push(0.05, np.array([[1.0, 2.0, 0.0]]), -q1)  # -q1: the same turn, the far sign
    p, q, w = blend.at(0.025)
    assert w == pytest.approx(0.5)
    np.testing.assert_allclose(p, [[0.5, 1.0, 0.0]])
    np.testing.assert_allclose(np.abs(q), [[np.cos(0.25), 0.0, 0.0, np.sin(0.25)]], atol=1e-3)
    assert blend.at(None)[2] == 1.0 and blend.at(1.0)[2] == 1.0  # paused / behind: the latest
    assert blend.at(-1.0)[2] == 0.0  # never before the older pose
    blend.push(0.1, np.full((1, 3), 9.0), q0, snap=True)  # an episode restarted: no blend
    np.testing.assert_allclose(blend.at(0.07)[0], 9.0)


def test_paced_play_draws_a_new_pose_every_frame_between_agent_steps(tmp_path):
    """At 1x on a dm_control scene agent steps come every 50 ms and frames every 33 ms: every
    frame still changes the page (the bodies are blended between the last two steps)."""
    from rwm_lab.panel.app import LabApp

    own = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)  # app.stop() stops it
    app = LabApp(own, load_scene("walker-step"), recordings_dir=tmp_path)
    try:
        app.start()
        _wait(lambda: app.runner.frames > 10 and app.session.step_count > 5)
        f0, n0, s0 = app.runner.frames, app.frames_with_news, app.session.step_count
        _wait(lambda: app.runner.frames > f0 + 30)
        frames, news = app.runner.frames - f0, app.frames_with_news - n0
        steps = app.session.step_count - s0
        assert steps < 0.8 * frames  # fewer steps than frames: some frames fall between steps
        # more frames change the page than steps came: frames between steps move the bodies too
        # (a loaded machine drops a few frames' news: 25 of 31 seen under a load of 15)
        assert news > steps and news >= 0.75 * frames, (news, steps, frames)
        assert app.runner.display_time(time.perf_counter()) is not None
        app.runner.pause()
        _wait(lambda: app.runner.display_time(time.perf_counter()) is None)
    finally:
        app.stop()


# ---- what the panel says in words -----------------------------------------------------------------
def test_the_speed_is_said_truthfully_for_a_slow_scene():
    from rwm_lab.panel.text import speed_text

    # the planner scene: ~350 ms per 25 ms agent step
    text = speed_text(1.0, 0.07, 350.0, 0.025)
    assert "0.07x real time" in text and "14x slower than real time" in text, text
    assert "350 ms to compute" in text and "2.8 agent steps/s" in text, text
    assert speed_text(1.0, None, None, 0.025) == "sim speed: measuring..."
    assert "slower" not in speed_text(1.0, 0.98, 5.0, 0.05)  # keeping up: nothing to say
    fast = speed_text(math.inf, 4.6, 1.0, 0.01)
    assert "set max: as fast as this machine allows" in fast and "460 agent steps/s" in fast
    assert "slower" not in fast
    assert "5x" in speed_text(5.0, 2.0, 4.0, 0.01) and "slower than the set speed" in speed_text(
        5.0, 2.0, 4.0, 0.01
    )


def test_messages_name_the_scene_once_warn_only_on_warnings_and_group_guards():
    from rwm_lab.panel.text import SHOWN_MESSAGES, messages_text

    msgs = [("08:00:00 perturbation removed, schedule (rotation) stopped", False)]
    msgs += [(f"08:00:0{i} rwm: non-finite latent error; divergence guard restored", True)
             for i in range(9)]  # fmt: skip
    msgs += [("08:00:10 refused: unknown condition 'x'", True)]
    text = messages_text(msgs, "walker-step")
    assert text.count("walker-step") == 1
    lines = text.split("\n\n")
    assert lines[1] == "08:00:00 perturbation removed, schedule (rotation) stopped"  # no sign
    assert lines[2].startswith("⚠ 08:00:10 refused")
    assert lines[-1].startswith("⚠ divergence guard: 9 events") and len(lines) == 4
    many = [(f"08:01:{i:02d} note {i}", False) for i in range(SHOWN_MESSAGES + 3)]
    text = messages_text(many, "s")
    assert "(3 older not shown)" in text and f"note {SHOWN_MESSAGES + 2}" in text
    assert messages_text([], "s") == ""


def test_the_theory_text_says_what_it_needs():
    from rwm_lab.panel.text import theory_text

    assert "waiting for the first step" in theory_text(None) and "epsilon" in theory_text(None)
    v = {"L": 1.0, "alpha": 0.5, "P": 0.2, "epsilon": math.nan, "bound": math.nan,
         "error_norm": 0.1, "assumption_holds": 1.0}  # fmt: skip
    text = theory_text(v)
    assert "nan" not in text and "bound not known yet" in text and "no perturbation" in text
    text = theory_text({**v, "epsilon": 0.01, "bound": 0.4})
    assert "bound 0.4" in text and "epsilon 0.01" in text


def test_messages_of_another_scene_or_run_are_not_shown(session_factory):
    runner = LabRunner(session_factory(), playing=False)
    runner.note("from the first run")
    runner.replace_session(session_factory())
    runner.note("refused: bad", warning=True)
    assert runner.current_messages() == [(runner.current_messages()[0][0], True)]
    assert "from the first run" not in runner.current_messages()[0][0]


def test_twin_tick_keeps_the_controller_and_a_stopped_schedule(lab):
    if lab.session.scene.name != "pointmass-small":
        before = lab.session
        _switch(lab, "pointmass-small")
        _wait(lambda: lab.session is not before, timeout=30)
    _wait(lambda: not lab.scenes.loading.locked(), timeout=30)
    lab.controller.set_controller("none")
    _wait(lambda: lab.session.controller.name == "none")
    lab.perturbation.remove()
    _wait(lambda: lab.session.scene.perturbation.mode == "off")
    old = lab.session
    lab.controller.twin_cb.value = True
    lab._set_twin(True)
    _wait(lambda: lab.session is not old and lab.runner.twin is not None, timeout=30)
    # the new session is in place before the swap has finished with the widgets: wait for it
    _wait(lambda: any("kept: the none controller" in t for t, _ in lab.runner.current_messages()))
    _wait(lambda: lab.perturbation.resume_btn.visible)
    assert lab.session.controller.name == "none" and not lab.controller.rwm_cb.value
    assert lab.session.scene.perturbation.mode == "off"
    lab.controller.twin_cb.value = False
    lab._set_twin(False)
    _wait(lambda: lab.runner.twin is None)
    lab.perturbation.resume()
    lab.controller.set_controller("rwm")


def test_conditions_of_the_registry_are_accepted_and_bad_ones_refused(lab):
    from rwm_lab.sim.conditions import CONDITIONS

    assert set(lab.controller.controller_dd.options) == set(CONDITIONS) - {
        "online"
    }  # no TD-MPC2 agent
    _wait(lambda: not lab.scenes.loading.locked(), timeout=30)
    lab.set_condition("identify")
    _wait(lambda: lab.session.controller.name == "identify")
    assert not lab.controller.lr.visible and lab.controller.reset_ctrl_btn.visible
    lab.set_condition("oracle")
    _wait(lambda: lab.session.controller.name == "oracle")
    assert not lab.controller.reset_ctrl_btn.visible
    old = lab.session
    lab.set_condition("rwm[lr=0.002;leak=0.1]")  # its own settings: the scene restarts
    _wait(lambda: lab.session is not old, timeout=30)
    assert lab.session.controller.name == "rwm" and lab.session.scene.controller.lr == 0.002
    assert (
        lab.controller.lr.visible and lab.controller.condition_txt.value == "rwm[lr=0.002;leak=0.1]"
    )
    lab.set_condition("rwm[lr=abc]")
    lab.set_condition("online")
    _wait(lambda: sum("refused" in t for t, _ in lab.runner.current_messages()) >= 2)
    assert lab.controller.condition_txt.value == "rwm[lr=0.002;leak=0.1]"  # the one in force


def test_a_scene_whose_schedule_is_stopped_at_start_opens_with_no_perturbation(lab):
    """`run.serve_schedule = "stopped"` (the classroom scene): the panel opens as if `Remove
    perturbation` had been clicked, past the schedule's onset, and `Resume schedule` starts it."""
    before = lab.session
    _switch(lab, "pointmass-small")  # a fresh run of a scene whose schedule is stopped at start
    _wait(lambda: lab.session is not before, timeout=30)
    _wait(lambda: not lab.scenes.loading.locked(), timeout=30)
    assert lab.session.scene.run.serve_schedule == "stopped"
    lab.runner.set_speed_now(math.inf)
    lab.runner.set_playing_now(True)
    onset = lab.session.scene.perturbation.offset_steps
    _wait(lambda: lab.session.step_count > onset + 200, timeout=60)
    assert lab.session.scene.perturbation.mode == "off" and lab.perturbation.mode_dd.value == "off"
    assert lab.perturbation.resume_btn.visible
    reaches = lab.demo.reaches  # the reaches so far
    assert len(reaches) >= 3 and np.all(reaches["rotation"] == 0)
    assert np.all(np.abs(reaches["error"]) < 3)
    assert any("stopped at start" in t for t, _ in lab.runner.current_messages())
    lab.perturbation.resume()
    _wait(lambda: lab.session.scene.perturbation.mode == "rotation")
    assert not lab.perturbation.resume_btn.visible


def test_serve_with_a_named_condition_shows_its_name(tmp_path):
    """`rwm-lab serve --controller rwm-paper` starts on the condition's settings and the status
    line names it (not the bare controller `rwm`)."""
    from rwm_lab.sim.conditions import condition_overrides

    app = serve(
        port=0,
        block=False,
        environment_map=False,
        recordings_dir=tmp_path,
        overrides=condition_overrides("rwm-paper"),
        condition="rwm-paper",
        playing=False,
    )
    try:
        assert app.session.scene.controller.hidden == (512, 512)
        assert "controller rwm-paper |" in app._status_text(app.runner)
    finally:
        app.stop()


# ---- who may reach the panel ----------------------------------------------------------------------
def _upgrade_status(port: int, origin: str | None) -> int:
    """The HTTP status a WebSocket upgrade request from page `origin` gets (101: accepted)."""
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=20)
    headers = {
        "Upgrade": "websocket",
        "Connection": "Upgrade",
        "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version": "13",
        "Sec-WebSocket-Protocol": f"viser-v{viser.__version__}",
    }
    if origin is not None:
        headers["Origin"] = origin
    try:
        conn.request("GET", "/", headers=headers)
        return conn.getresponse().status
    finally:
        conn.close()


def test_the_origin_guard_sits_on_visers_own_websockets_server():
    """`security.viser_websockets_server` is the one place that relies on how viser serves (a
    websockets asyncio server on viser's event loop, no public handle to it): if a viser
    release serves another way, this fails instead of the guard silently going missing."""
    import urllib.request

    from websockets.asyncio.server import Server

    from rwm_lab.panel.security import start_server, viser_websockets_server

    server = start_server("127.0.0.1", 0)
    try:
        port = server.get_port()
        ws = viser_websockets_server(server)
        assert type(ws) is Server and ws.loop is server.get_event_loop()
        assert ws.process_request.__qualname__ == "guard_origin.<locals>.check"
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=20).read()
        assert b"<html" in page.lower()  # viser's own handler still serves the page
        assert _upgrade_status(port, "http://evil.example") == 403
        assert _upgrade_status(port, f"http://127.0.0.1:{port}") == 101
    finally:
        server.stop()
    with pytest.raises(RuntimeError, match="found 0 websockets servers"):
        viser_websockets_server(server)  # stopped: nothing to guard


def test_the_demo_runs_the_scene_files_own_schedule():
    """The demo's schedule is the scene file's [perturbation] (all its cycles), and a scene
    with none to run is refused with what is accepted."""
    from rwm_lab.panel.demo import demo_schedule, demo_steps, idle_text

    curl = load_scene("pointmass-curl")
    assert demo_schedule(curl) is curl.perturbation
    assert idle_text(curl) == "baseline -> curl field -> washout, RWM on"
    p = load_scene("pointmass-savings").perturbation  # two exposures, each with its washout
    assert p.cycles == 2
    assert demo_steps(p) == p.offset_steps + 2 * (p.on_steps + p.off_steps)
    with pytest.raises(ValueError, match="runs the scene's own schedule.*mode 'off'"):
        demo_schedule(curl.replace("perturbation", mode="off"))
