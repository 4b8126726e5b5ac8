"""The humanoid study's episode measurements: falls, upright fraction, forward speed."""

import pytest

from rwm_lab.config.scene import load_scene
from rwm_lab.sim.conditions import parse_condition, split_conditions
from rwm_lab.studies.humanoid import parse_seeds, run_episode, summarise


def test_the_lqr_stands_unperturbed_and_falls_with_dead_actuators():
    stand = run_episode(load_scene("humanoid-stand", ["perturbation.mode=off"]), "none", seed=0)
    assert not stand["fell"] and stand["steps"] == 500 and stand["upright_frac"] == 1.0
    assert abs(stand["forward_speed"]) < 0.05  # it stands still
    limp = run_episode(load_scene("humanoid-stand", ["perturbation.gain_low=-1.0",
                                                     "perturbation.gain_high=-1.0"]),
                       "none", seed=0)  # fmt: skip
    assert limp["fell"] and limp["steps"] < 200
    # After the fall the episode counts as not upright for the rest of its length.
    assert limp["upright_frac"] < limp["steps"] / 500
    assert limp["forward_speed"] != 0.0  # the centre of mass moves as it falls: measured
    summary = summarise([stand, limp])
    assert summary["falls"] == 1 and summary["upright_frac"] == pytest.approx(
        (1.0 + limp["upright_frac"]) / 2
    )


def test_variants_and_seeds_parse():
    assert parse_seeds("0-2,7") == [0, 1, 2, 7]
    cond, label = parse_condition('rwm[precondition="none";lr=3e-5]')
    assert label.startswith("rwm[") and cond.controller == "rwm"
    assert cond.fields == {"precondition": "none", "lr": 3e-5}
    assert parse_condition("rwm-paper")[0].fields["precondition"] == "none"  # the plain gradient
    assert split_conditions("none,rwm[lr=1;leak=2],jacobian") == [
        "none",
        "rwm[lr=1;leak=2]",
        "jacobian",
    ]
    with pytest.raises(ValueError, match="unknown condition"):
        parse_condition("bogus")
