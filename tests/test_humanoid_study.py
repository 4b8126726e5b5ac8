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


def _long_run(seed, falls_on, steps_on=400, reward_on=0.4):
    return {"seed": seed, "falls": falls_on + 1, "episodes": falls_on + 3, "falls_on": falls_on,
            "steps_on": steps_on, "falls_off": 1, "steps_off": 400, "reward_per_step_on": reward_on,
            "reward_per_step_off": 0.5, "ac_abs_max": 0.0, "resets": 0, "wall_s": 1.0,
            "ac_norm_at_off_ends": [0.0]}  # fmt: skip


def test_long_results_on_other_seeds_combine_into_one_comparison(tmp_path, capsys):
    import json

    from rwm_lab.studies.humanoid import main, rate_ratio

    a = {"scene": "s", "steps": 800, "variants": {
        "none": [_long_run(0, 6), _long_run(1, 4)],
        "identify": [_long_run(0, 3, reward_on=0.45), _long_run(1, 2, reward_on=0.45)],
        "oracle": [_long_run(0, 0), _long_run(1, 0)]}}  # fmt: skip
    b = {"scene": "s", "steps": 800, "variants": {
        "none": [_long_run(2, 5)], "identify": [_long_run(2, 1, reward_on=0.5)]}}  # fmt: skip
    files = [tmp_path / "a.json", tmp_path / "b.json"]
    for f, part in zip(files, (a, b), strict=True):
        f.write_text(json.dumps(part))
    out = tmp_path / "ab.json"
    figure = tmp_path / "ab.png"
    args = ["combine", *map(str, files), "--variants", "none,identify", "--out", str(out),
            "--figure", str(figure)]  # fmt: skip
    assert main(args) == 0 and figure.stat().st_size > 10_000
    merged = json.loads(out.read_text())
    assert [r["seed"] for r in merged["variants"]["identify"]] == [0, 1, 2]
    assert "oracle" not in merged["variants"]
    on = merged["on_fall_rate_ratio_identify_vs_none"]
    assert on["ratio"] == pytest.approx(6 / 15) and on["ci95"][0] <= 0.4 <= on["ci95"][1]
    reward = merged["on_reward_ratio_identify_vs_none"]["ratio"]
    assert reward == pytest.approx((0.45 + 0.45 + 0.5) / 1.2)  # the same ON steps per seed
    norm = merged["normalised_on_reward_identify"]
    assert norm["per_seed"] == pytest.approx([0.5, 0.5, 1.0]) and norm["median"] == 0.5
    assert rate_ratio(a["variants"]["none"], a["variants"]["none"])["ratio"] == 1.0
    # oracle ran on seeds 0, 1 only: kept, it cannot be compared on none's 0-2; a seed twice
    assert main(["combine", *map(str, files)]) == 2
    assert "oracle" in capsys.readouterr().err
    assert main(["combine", str(files[0]), str(files[0])]) == 2
    assert "in an earlier file too" in capsys.readouterr().err
    assert main(["combine", *map(str, files), "--variants", "none,idnetify"]) == 2
    assert "idnetify: not in the files" in capsys.readouterr().err
    (tmp_path / "other.json").write_text("[1, 2]")
    assert main(["combine", str(tmp_path / "other.json")]) == 2
    assert "not a results file" in capsys.readouterr().err
    b["steps"] = 500
    files[1].write_text(json.dumps(b))
    assert main(["combine", *map(str, files)]) == 2
    assert "steps 500 differs" in capsys.readouterr().err


def test_combine_takes_variants_per_file_and_refuses_two_world_models(tmp_path, capsys):
    import json

    from rwm_lab.studies.humanoid import main

    def part(wm, **variants):
        return {"scene": "s", "steps": 800, "overrides": [], "world_model": wm,
                "variants": variants}  # fmt: skip

    old = part("stand.safetensors", none=[_long_run(0, 6)], oracle=[_long_run(0, 1)],
               rwm=[_long_run(0, 9)])  # fmt: skip
    new = part("walk.safetensors", rwm=[_long_run(0, 2)], identify=[_long_run(0, 3)])
    files = [tmp_path / "old.json", tmp_path / "new.json"]
    for f, p in zip(files, (old, new), strict=True):
        f.write_text(json.dumps(p))
    out = tmp_path / "both.json"
    assert main(["combine", f"{files[0]}:none,oracle", str(files[1]), "--out", str(out)]) == 0
    merged = json.loads(out.read_text())
    assert sorted(merged["variants"]) == ["identify", "none", "oracle", "rwm"]
    assert merged["variants"]["rwm"][0]["falls_on"] == 2  # the walk-fitted one
    assert merged["world_model"] == "walk.safetensors"
    capsys.readouterr()
    # rwm from both files: the seed twice; rwm from the old file with identify from the new: two Fs
    assert main(["combine", str(files[0]), f"{files[1]}:identify"]) == 2
    err = capsys.readouterr().err
    assert "different world models" in err and "stand.safetensors" in err
    assert main(["combine", f"{files[0]}:none,jacobian", str(files[1])]) == 2
    assert "jacobian: not in the files" in capsys.readouterr().err
