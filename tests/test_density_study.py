"""`rwm-lab density`: the three-condition trajectory density and its overlap measure."""

import json

import numpy as np
import pytest

from rwm_lab.cli import main
from rwm_lab.config.scene import load_scene
from rwm_lab.studies.density import bhattacharyya, collect, summarise

SHORT = ["perturbation.offset_steps=300", "perturbation.on_steps=600", "perturbation.off_steps=600"]


def test_bhattacharyya_is_one_for_equal_and_zero_for_disjoint_histograms():
    p = np.array([[0.5, 0.5], [0.0, 0.0]])
    q = np.array([[0.0, 0.0], [0.25, 0.75]])
    assert bhattacharyya(p, p) == pytest.approx(1.0)
    assert bhattacharyya(p, q) == 0.0
    assert 0.0 < bhattacharyya(p, np.full((2, 2), 0.25)) < 1.0


def test_density_splits_the_steps_by_condition_and_the_rotation_moves_the_paths():
    scene = load_scene("pointmass-aftereffect", SHORT)
    density, runs = collect(scene, ["rwm"], 900, seed=0, progress=False)
    summary = summarise(density, runs)
    conds = summary["conditions"]
    assert set(conds) == {"unperturbed", "perturbed-none", "perturbed-rwm"}
    assert conds["unperturbed"]["steps"] == 300  # No Adaptation's OFF steps only
    assert conds["perturbed-none"]["steps"] == conds["perturbed-rwm"]["steps"] == 600
    assert conds["unperturbed"]["bhattacharyya_vs_unperturbed"] == pytest.approx(1.0)
    # A 45-degree rotation bends the reaches: the perturbed paths leave the unperturbed ones.
    assert conds["perturbed-none"]["bhattacharyya_vs_unperturbed"] < 0.95
    assert conds["perturbed-none"]["share_outside_unperturbed_support"] > 0.0
    assert runs["rwm"]["on_steps"] == 600 and runs["none"]["steps"] == 900


def test_density_cli_writes_figure_and_summary_and_refuses_a_run_without_on_steps(tmp_path, capsys):
    sets = [a for s in SHORT for a in ("--set", s)]
    assert main(["density", "pointmass-aftereffect", *sets, "--steps", "900", "--out-dir",
                 str(tmp_path)]) == 0  # fmt: skip
    summary = json.loads((tmp_path / "pointmass-aftereffect-density.json").read_text())
    assert (tmp_path / "pointmass-aftereffect-density.png").stat().st_size > 10_000
    assert summary["axes"] == ["obs[0]", "obs[1]"]
    assert main(["density", "pointmass-aftereffect", *sets, "--steps", "200", "--out-dir",
                 str(tmp_path / "short")]) == 2  # fmt: skip
    assert "no OFF or no ON period" in capsys.readouterr().err


def test_density_refuses_an_unknown_controller_before_running():
    scene = load_scene("pointmass-aftereffect", SHORT)
    with pytest.raises(ValueError, match="unknown condition 'pid'; accepted: none, rwm"):
        collect(scene, ["rwm", "pid"], 900, seed=0, progress=False)
