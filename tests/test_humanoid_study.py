"""The humanoid study's episode measurements: falls, upright fraction, forward speed."""

import pytest

from rwm_lab.agents.humanoid_study import parse_seeds, parse_variant, run_episode, summarise
from rwm_lab.scene import load_scene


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
        (1.0 + limp["upright_frac"]) / 2)


def test_variants_and_seeds_parse():
    assert parse_seeds("0-2,7") == [0, 1, 2, 7]
    label, controller, fields = parse_variant('rwm[precondition="none";lr=3e-5]')
    assert label.startswith("rwm[") and controller == "rwm" and fields == {"precondition": "none", "lr": 3e-5}
    assert parse_variant("rwm-paper")[2]["precondition"] == "none"  # the paper's plain gradient
    with pytest.raises(ValueError, match="unknown variant"):
        parse_variant("bogus")
