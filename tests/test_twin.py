"""The No-Adaptation twin: lockstep through `run`, mirrored commands, `twin/` in recordings."""

from __future__ import annotations

import numpy as np
import pytest

from rwm_lab.config.scene import load_scene
from rwm_lab.sim.commands import TWIN_COMMANDS, CommandQueue, inject_range, mirror
from rwm_lab.sim.run import run, run_lockstep
from rwm_lab.sim.session import Session

OVERRIDES = [
    "agent.fit_steps=1000",
    "controller.hidden=[64, 64]",
    "perturbation.offset_steps=40",
    "perturbation.on_steps=80",
    "perturbation.off_steps=40",
]


def _scene(*extra):
    return load_scene("pointmass-aftereffect", [*OVERRIDES, *extra])


def test_lockstep_twin_meets_the_same_schedule_and_matches_a_run_alone():
    scene = _scene()
    alone = Session(scene, controller="none")
    alone_records = []
    run(alone, 200, [alone_records.append])

    main, twin = Session(scene), Session(scene, controller="none")
    mains, twins, order = [], [], []
    n = run_lockstep(
        main,
        twin,
        200,
        [mains.append, lambda r: order.append(("main", r.step))],
        [twins.append, lambda r: order.append(("twin", r.step))],
    )
    assert n == 200 and twin.step_count == 200
    assert order[:4] == [("main", 0), ("twin", 0), ("main", 1), ("twin", 1)]
    assert all(r.controller == "none" for r in twins)
    assert [r.angle_deg for r in twins] == [r.angle_deg for r in mains]
    assert any(r.perturbation_on for r in twins)
    # The twin is a No-Adaptation run of the same seed: step for step what it would do alone.
    for a, b in zip(twins, alone_records):
        np.testing.assert_array_equal(a.task["position"], b.task["position"])
    assert any(np.abs(r.ac).max() > 0 for r in mains)


def test_stop_ends_both_between_steps():
    main, twin = Session(_scene()), Session(_scene(), controller="none")
    seen = []
    n = run_lockstep(main, twin, 50, [seen.append], stop=lambda: len(seen) >= 7)
    assert n == 7 and main.step_count == twin.step_count == 7


def test_commands_are_mirrored_except_the_controllers():
    main, twin = Session(_scene("perturbation.mode=step")), Session(_scene(), controller="none")
    twin.apply("set_perturbation_mode", mode="step")
    q = CommandQueue(lambda: main, lambda m: None, twin=lambda: twin)
    q.submit("set_controller", name="jacobian")
    q.submit("inject_perturbation", magnitude=0.5)
    q.drain(lambda fn: fn())
    assert main.controller.name == "jacobian" and twin.controller.name == "none"
    g_main = main.perturbation.state(0).gains
    np.testing.assert_array_equal(twin.perturbation.state(0).gains, g_main)
    assert not np.allclose(g_main, 1.0)
    q.submit("remove_perturbation")
    q.submit("set_perturbation_mode", mode="rotation")
    q.drain(lambda fn: fn())
    assert not twin.perturbation.manual and twin.scene.perturbation.mode == "rotation"
    assert "set_controller" not in TWIN_COMMANDS and "set_lr" not in TWIN_COMMANDS
    mirror(main, twin, "reset_controller", {})  # not mirrored: nothing happens


def test_step_inject_uses_the_scenes_damaging_range():
    scene = _scene("perturbation.gain_low=-0.8", "perturbation.gain_high=-0.3")
    assert inject_range(scene.perturbation, 0.8) == pytest.approx((-0.8, -0.3))
    assert inject_range(scene.perturbation, 0.4) == pytest.approx((-0.4, -0.15))
    paper = _scene().perturbation  # the paper's U[-0.5, 0.5]
    assert inject_range(paper, 0.5) == pytest.approx((-0.5, 0.5))
    s = Session(scene.replace("perturbation", mode="step"))
    s.apply("inject_perturbation", magnitude=0.8)
    g = s.perturbation.state(0).gains
    assert np.all((g >= 0.2 - 1e-9) & (g <= 0.7 + 1e-9))


def test_a_twin_recording_holds_twin_entities(tmp_path):
    from rerun.chunk import RrdReader

    from rwm_lab.sinks.record import RerunRecorder

    scene = _scene()
    main, twin = Session(scene), Session(scene, controller="none")
    path = tmp_path / "twin.rrd"
    rec = RerunRecorder(path, scene, main.env.actuator_names, twin=True)
    run_lockstep(main, twin, 300, [rec], [rec.record_twin])
    rec.close()
    entities = {c.entity_path for c in RrdReader(path).stream().to_chunks()}
    for e in ("metrics/reward", "metrics/latent_error", "task/position", "controller/ac_norm"):
        assert f"/{e}" in entities and f"/twin/{e}" in entities
    one = []
    run(main, 1, [one.append])
    plain = RerunRecorder(tmp_path / "plain.rrd", scene, main.env.actuator_names)
    with pytest.raises(ValueError):
        plain.record_twin(one[0])
    plain.close()


def test_record_twin_on_the_command_line(tmp_path, capsys):
    from rerun.chunk import RrdReader

    from rwm_lab.cli import main

    out = tmp_path / "cli-twin.rrd"
    sets = [x for o in OVERRIDES for x in ("--set", o)]
    rc = main(["record", "pointmass-aftereffect", *sets, "--twin", "--steps", "400",
               "--no-progress", "--out", str(out)])  # fmt: skip
    assert rc == 0 and "wrote 400 steps" in capsys.readouterr().out
    entities = {c.entity_path for c in RrdReader(out).stream().to_chunks()}
    assert "/twin/reach/directional_error_deg" in entities
    assert "/twin/metrics/reward" in entities and "/twin/task/position" in entities
    assert out.with_suffix(".reaches.png").is_file()
