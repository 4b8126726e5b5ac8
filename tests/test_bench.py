"""`rwm-lab bench` runs every controller variant of a scene side by side (not a speed test)."""

from rwm_lab.sim.conditions import CONDITIONS
from rwm_lab.studies.bench import SCENE_CONTROLLER, run_bench, variants


def test_bench_measures_every_variant_of_a_scene(capsys):
    result = run_bench(["pointmass-aftereffect"], steps=20, repeats=1)["pointmass-aftereffect"]
    assert set(result) == set(variants("pointmass-aftereffect"))
    assert all(sps > 0 for sps in result.values())
    out = capsys.readouterr().out
    assert "x the time of none" in out and "jacobian" in out


def test_humanoid_scenes_compare_the_scene_controller_with_the_plain_gradient():
    table = variants("humanoid-walk")
    assert table is SCENE_CONTROLLER and variants("humanoid-stand") is SCENE_CONTROLLER
    for label in ("rwm (plain gradient, 2x64 SGD)", "rwm (paper: 2x512 Adam, H=1)"):
        assert CONDITIONS[table[label]].fields["precondition"] == "none"


def test_the_bare_loop_replays_the_labs_actions_through_the_same_physics():
    import numpy as np

    from rwm_lab.config.scene import load_scene
    from rwm_lab.sim.conditions import condition_session
    from rwm_lab.studies.bench import BareDMCLoop, executed_actions

    scene = load_scene("walker-step")
    actions = executed_actions(condition_session(scene, "none", scene.run.seed), 30)
    assert actions.shape == (30, 6) and np.isfinite(actions).all()
    bare = BareDMCLoop(scene, actions)
    lab = condition_session(scene, "none", scene.run.seed).env
    m_bare, m_lab = bare.env.physics.model, lab.physics.model
    assert np.array_equal(m_bare.actuator_ctrlrange, m_lab.actuator_ctrlrange)
    gain = m_lab.actuator_gainprm[:, 0]
    strong = np.full(6, 1.8)  # beyond dm_control's 1: the bound is widened in both
    for a in [*actions[:5], strong, -strong]:  # the same action, the same actuator forces
        bare.env.step(a)
        lab.step(a)
        expected = gain * np.clip(a, -2.0, 2.0)
        assert np.allclose(bare.env.physics.data.actuator_force, expected)
        assert np.allclose(lab.physics.data.actuator_force, expected)
    assert bare.steps_per_second(10) > 0


def test_the_breakdown_times_every_stage_and_leaves_the_session_as_it_was():
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sim.conditions import condition_session
    from rwm_lab.studies.bench import STAGES, breakdown

    session = condition_session(load_scene("pointmass-aftereffect"), "rwm", 0)
    parts = breakdown(session, 40)
    assert set(parts) == {*STAGES, "the loop's own", "total"}
    staged = sum(parts[s] for s in STAGES)
    assert abs(staged + parts["the loop's own"] - parts["total"]) < 1e-6 * parts["total"]
    for stage in ("environment step", "encoder e(s')", "controller update"):
        assert parts[stage] > 0.0, stage
    assert "step" not in vars(session.env) and "_record" not in vars(session)  # timers gone
    assert session.step_count == 90
