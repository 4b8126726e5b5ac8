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
