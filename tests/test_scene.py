"""Scene loading and validation: every error names the file, the key, the value, what's accepted."""

from pathlib import Path

import pytest

from rwm_lab.config.scene import SceneError, available_scenes, load_scene


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def test_every_shipped_scene_loads():
    scenes = available_scenes()
    assert "pointmass-aftereffect" in scenes
    for name, path in scenes.items():
        s = load_scene(name)
        assert s.name == name and s.description, path


def test_unknown_scene_lists_available():
    with pytest.raises(SceneError) as e:
        load_scene("no-such-scene")
    assert "no-such-scene" in str(e.value) and "pointmass-aftereffect" in str(e.value)


def test_malformed_toml_names_file(tmp_path):
    p = write(tmp_path, "[env\nkind = 'pointmass'")
    with pytest.raises(SceneError, match="bad.toml.*not valid TOML"):
        load_scene(p)


def test_wrong_type_names_key_value_and_accepted(tmp_path):
    p = write(tmp_path, "[controller]\nlr = 'fast'\n")
    with pytest.raises(SceneError) as e:
        load_scene(p)
    msg = str(e.value)
    assert "bad.toml" in msg and "[controller] lr" in msg and "'fast'" in msg and "a number" in msg


def test_bad_choice_lists_choices(tmp_path):
    p = write(tmp_path, "[perturbation]\nmode = 'wobble'\n")
    with pytest.raises(SceneError, match="'wobble'.*'off', 'step', 'drift', 'rotation'"):
        load_scene(p)


def test_unknown_key_and_section(tmp_path):
    with pytest.raises(SceneError, match="unknown key 'lrr'.*accepted keys: name, hidden, lr"):
        load_scene(write(tmp_path, "[controller]\nlrr = 1.0\n"))
    with pytest.raises(SceneError, match="unknown key 'contoller'"):
        load_scene(write(tmp_path, "[contoller]\nlr = 1.0\n"))


def test_out_of_range_value(tmp_path):
    with pytest.raises(SceneError, match=r"\[controller\] eta=1.5: accepted: a number in"):
        load_scene(write(tmp_path, "[controller]\neta = 1.5\n"))
    with pytest.raises(SceneError, match="gain_low=0.5 > gain_high=0.1"):
        load_scene(write(tmp_path, "[perturbation]\ngain_low = 0.5\ngain_high = 0.1\n"))


def test_overrides_validated_like_the_file():
    s = load_scene(
        "pointmass-aftereffect",
        ["controller.lr=1e-3", "controller.hidden=[64, 64]", "perturbation.mode=step"],
    )
    assert s.controller.lr == 1e-3 and s.controller.hidden == (64, 64)
    assert s.perturbation.mode == "step"
    with pytest.raises(SceneError, match="controller.lr=1e-3"):
        load_scene("pointmass-aftereffect", ["controller.lr"])
    with pytest.raises(SceneError, match="unknown section 'ctrl'"):
        load_scene("pointmass-aftereffect", ["ctrl.lr=1"])
    with pytest.raises(SceneError, match="hidden = 64; accepted: a list"):
        load_scene("pointmass-aftereffect", ["controller.hidden=64"])


def test_configs_are_frozen():
    s = load_scene("pointmass-aftereffect")
    with pytest.raises(AttributeError):
        s.controller.lr = 1.0  # type: ignore[misc]
