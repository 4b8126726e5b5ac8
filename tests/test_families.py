"""Task families: which family each shipped scene is, and what the family answers for it."""

from __future__ import annotations

import pytest

from rwm_lab.config.scene import load_scene
from rwm_lab.sim.families import LOCOMOTION, REACHING, family_named, family_of


@pytest.mark.parametrize(
    ("scene", "family"),
    [
        ("pointmass-aftereffect", "reaching"),
        ("pointmass-curl", "reaching"),
        ("walker-step", "locomotion"),
        ("humanoid-walk", "locomotion"),
    ],
)
def test_each_scene_has_its_family(scene, family):
    fam = family_of(load_scene(scene))
    assert fam.name == family
    assert fam.reaching is (family == "reaching")


def test_default_conditions_are_the_ones_the_runs_used():
    assert REACHING.default_conditions == ("rwm", "none", "jacobian")
    assert LOCOMOTION.default_conditions == ("none", "rwm")
    assert LOCOMOTION.baseline == "none" and REACHING.baseline is None
    assert REACHING.aggregation == "reaches"
    assert LOCOMOTION.aggregation == "step-protocol"


def test_density_labels_are_the_scenes_when_given_else_the_familys():
    walker = load_scene("walker-step")
    assert family_of(walker).density_labels(walker) == (
        "torso orientation, xx component",
        "torso orientation, xz component",
    )
    pm = load_scene("pointmass-aftereffect", ["run.density_labels=[]", "run.density_pair=[2, 3]"])
    assert family_of(pm).density_labels(pm) == ("x velocity (m/s)", "y velocity (m/s)")
    bare = load_scene("walker-step", ["run.density_labels=[]"])
    assert family_of(bare).density_labels(bare) == ()  # the density's own obs[i] names
    pca = load_scene("walker-step", ["run.density_axes='latent-pca'"])
    assert family_of(pca).density_labels(pca) == ()  # PC names come from the fitted density


def test_trail_is_one_trial_for_a_reach():
    pm = load_scene("pointmass-aftereffect")
    assert REACHING.trail_seconds(pm) == pytest.approx(pm.env.trial_steps * 0.01)
    assert LOCOMOTION.trail_seconds(load_scene("walker-step")) == 2.0


def test_family_named_reads_old_summary_kinds_and_refuses_others():
    assert family_named("pointmass") is REACHING and family_named("dmc") is LOCOMOTION
    with pytest.raises(ValueError, match="accepted: reaching, locomotion"):
        family_named("swimming")


def test_only_the_family_asks_whether_a_scene_is_the_point_mass():
    """Outside envs/ and config/ (which build and check the environment), what differs between
    reaching and locomotion is asked of the task family, not of `env.kind`."""
    import re
    from pathlib import Path

    import rwm_lab

    root = Path(rwm_lab.__file__).parent
    asks = re.compile(r"""kind\s*[!=]=\s*["']pointmass["']""")
    found = [
        f"{p.relative_to(root)}:{i}"
        for p in sorted(root.rglob("*.py"))
        if p.relative_to(root).parts[0] not in ("envs", "config") and p.name != "families.py"
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if asks.search(line)
    ]
    assert not found, found
