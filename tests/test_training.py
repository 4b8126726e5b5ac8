"""The trainers' shared parts: options generated from the config dataclasses (every field, its
docstring as help, the old option names) and the run folder's checkpoints and resume."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch

from rwm_lab.training import fit_world_model, humanoid_walk, walker
from rwm_lab.training.options import build, field_docs, flag, resumed
from rwm_lab.training.runfolder import RunFolder

TRAINERS = (walker, humanoid_walk, fit_world_model)
CHECKPOINTS = Path(__file__).parents[1] / "checkpoints"

# The options of each trainer before they were generated: users' scripts rely on them.
OLD_OPTIONS = {
    walker: "--out --resume --steps --seed-steps --batch-size --eval-every --eval-episodes "
    "--checkpoint-every --seed --action-cost --action-threshold --target-return --target-count "
    "--latent-dim --hidden-dim --enc-dim --num-q --act --dtype --lr --threads --smoke "
    "--export-only --export-to --export-which",
    humanoid_walk: "--out --resume --steps --max-wall-s --seed-steps --critic-warmup "
    "--batch-size --updates-per-step --eval-every --eval-episodes --checkpoint-every --seed "
    "--fall-height --alive-bonus --speed-weight --action-cost --action-threshold --pose-noise "
    "--velocity-noise --residual-lqr --residual-scale --hidden-dim --lr --init-alpha --gamma "
    "--tau --dtype --threads --smoke --export-only --export-to --export-which",
    fit_world_model: "--set --steps --epochs --latent --out --seed --noise-levels --noise-corr "
    "--episode-steps --hidden-dim --whiten --latent-dim --horizon --batch-size --lr --threads "
    "--quiet",
}


def _configs(trainer) -> tuple[type, ...]:
    command = getattr(trainer, "COMMAND", None)
    return tuple(command.configs.values()) if command else trainer.CONFIGS


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s: a for a in parser._actions for s in a.option_strings}


def _as_help(doc: str, names: set[str]) -> str:
    """A field's docstring as its help begins: `field` names written as options."""
    return re.sub(r"`(\w+)`", lambda m: flag(m[1]) if m[1] in names else m[0], doc)


@pytest.mark.parametrize("trainer", TRAINERS, ids=lambda m: m.__name__.rsplit(".", 1)[1])
def test_every_config_field_is_an_option_with_its_docstring_as_help(trainer) -> None:
    options = _options(trainer.parser())
    for cls in _configs(trainer):
        docs = field_docs(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        for f in dataclasses.fields(cls):
            action = options[flag(f.name)]
            assert action.dest == f.name
            doc = _as_help(docs[f.name], names)
            assert doc and action.help.replace("%%", "%").startswith(doc), f.name


def test_field_docs_read_the_literal_after_each_field() -> None:
    docs = field_docs(humanoid_walk.TrainConfig)
    assert docs["seed_steps"] == "Uniform random agent steps in [-1, 1] before updates start."
    assert docs["critic_warmup"].startswith("Agent steps after `seed_steps` in which only")
    assert "\n" not in docs["residual_scale"] and "  " not in docs["residual_scale"]


@pytest.mark.parametrize("trainer", TRAINERS, ids=lambda m: m.__name__.rsplit(".", 1)[1])
def test_the_old_option_names_stay(trainer) -> None:
    options = _options(trainer.parser())
    assert set(OLD_OPTIONS[trainer].split()) <= set(options)
    if trainer is not fit_world_model:
        assert tuple(options["--export-which"].choices) == ("best", "latest")
        assert options["--dtype"].choices == ("fp32", "bf16")
    if trainer is walker:
        assert options["--act"].choices == ("silu", "mish")
    if trainer is humanoid_walk:
        assert options["--residual-lqr"].nargs == 0  # a switch


@pytest.mark.parametrize("trainer", TRAINERS, ids=lambda m: m.__name__.rsplit(".", 1)[1])
def test_defaults_are_the_dataclasses(trainer) -> None:
    argv = ["humanoid-stand"] if trainer is fit_world_model else []
    args = trainer.parser().parse_args(argv)
    defaults = trainer.COMMAND.defaults if trainer is not fit_world_model else {}
    for cls in _configs(trainer):
        own = {k: v for k, v in defaults.items() if k in {f.name for f in dataclasses.fields(cls)}}
        assert build(cls, args, defaults) == dataclasses.replace(cls(), **own)
    assert walker.COMMAND.defaults == {"dtype": "bf16"}  # the walker trains in bf16 unless told


def test_smoke_settings_yield_to_the_options_given() -> None:
    args = humanoid_walk.parser().parse_args(["--smoke", "--steps", "120", "--seed-steps", "7"])
    cfg, sac_cfg = humanoid_walk.COMMAND.settings(args)
    assert (cfg.steps, cfg.seed_steps, sac_cfg.hidden_dim) == (120, 7, 32)
    with pytest.raises(ValueError, match=r"--batch-size: 0: accepted: an integer in \[1, 65536\]"):
        humanoid_walk.COMMAND.settings(humanoid_walk.parser().parse_args(["--batch-size", "0"]))


@pytest.mark.parametrize(
    "name, trainer, configs",
    [
        ("walker", walker, ("train_config", "model_config")),
        ("walker-nocost", walker, ("train_config", "model_config")),
        ("walker-dr", walker, ("train_config", "model_config")),
        ("humanoid-walk", humanoid_walk, ("train_config", "sac_config")),
    ],
)
def test_shipped_commands_rebuild_their_configs(name, trainer, configs) -> None:
    manifest = json.loads((CHECKPOINTS / f"{name}.json").read_text())
    args = trainer.parser().parse_args(shlex.split(manifest["command"])[3:])
    built = trainer.COMMAND.settings(args)
    for cfg, key in zip(built, configs, strict=True):
        fields = dataclasses.asdict(cfg)
        # a field added after the run was made must hold its default: what the run did then
        added = {f.name for f in dataclasses.fields(cfg)} - set(manifest[key])
        for f in dataclasses.fields(cfg):
            if f.name in added:
                assert fields.pop(f.name) == f.default, (key, f.name)
        assert fields == manifest[key], key


@pytest.mark.parametrize(
    "name", ["humanoid-stand-wm", "humanoid-walk-wm", "humanoid-walk-mppi-wm-walk"]
)
def test_shipped_world_model_commands_rebuild_their_configs(name) -> None:
    manifest = json.loads((CHECKPOINTS / f"{name}.json").read_text())
    args = fit_world_model.parser().parse_args(manifest["command"][3:])
    cfg = json.loads(json.dumps(dataclasses.asdict(build(fit_world_model.FitConfig, args))))
    stored = manifest["config"]
    assert {k: cfg[k] for k in stored} == stored
    # Fields added since the checkpoint was fitted keep what it was fitted with: their defaults.
    default = json.loads(json.dumps(dataclasses.asdict(fit_world_model.FitConfig())))
    assert {k: cfg[k] for k in cfg.keys() - stored.keys()} == {
        k: default[k] for k in cfg.keys() - stored.keys()
    }


def test_tuple_fields_are_comma_separated() -> None:
    args = fit_world_model.parser().parse_args(["x", "--noise-levels", "0,0.25", "--whiten", "0"])
    cfg = build(fit_world_model.FitConfig, args)
    assert cfg.noise_levels == (0.0, 0.25) and cfg.whiten == 0.0 and cfg.noise_corr == (0.0, 0.9)


def test_resume_changes_only_the_resumable_settings(capsys) -> None:
    stored = walker.TrainConfig(steps=1000, seed=3, target_return=500.0)
    args = walker.parser().parse_args(["--resume", "--steps", "2000", "--seed", "4"])
    cfg = resumed(stored, args, walker.COMMAND.resumable, walker.COMMAND.prog)
    assert cfg == dataclasses.replace(stored, steps=2000)  # the stored target stays
    assert "--seed 4 ignored on --resume" in capsys.readouterr().err


class _Learner:
    """The learner interface RunFolder uses: a state dict of tensors."""

    def __init__(self):
        self.w = torch.randn(3)

    def state_dict(self) -> dict:
        return {"weights": {"w": self.w.clone()}, "updates": 0}

    def load_state_dict(self, state: dict) -> None:
        self.w = state["weights"]["w"].clone()


def test_resume_continues_from_the_last_checkpoint(tmp_path) -> None:
    folder = RunFolder(tmp_path / "run")
    learner, rng, state = _Learner(), np.random.default_rng(0), {"step": 0, "evals": []}
    replay = np.arange(4.0)

    def save(folder: Path) -> None:
        np.save(folder / "replay.npy", replay)

    for step in (5, 10):
        state["step"] = step
        learner.w += 1
        folder.save_checkpoint(learner, state, rng, save)
    expected_w = learner.w.clone()
    # What an uninterrupted run would draw next.
    torch_state, np_state = torch.get_rng_state(), rng.bit_generator.state
    expected = torch.rand(2), rng.random(2)
    torch.set_rng_state(torch_state)

    assert json.loads((tmp_path / "run/latest.json").read_text()) == {"dir": "ckpt/step_00000010"}
    assert [p.name for p in (tmp_path / "run/ckpt").iterdir()] == ["step_00000010"]
    torch.rand(5)  # other draws between the runs do not matter
    fresh, fresh_rng, fresh_state = _Learner(), np.random.default_rng(99), {"step": 0}
    ckpt = folder.resume(fresh, fresh_rng, fresh_state)
    assert fresh_state == {"step": 10, "evals": []}
    torch.testing.assert_close(fresh.w, expected_w)
    np.testing.assert_array_equal(np.load(ckpt / "replay.npy"), replay)
    torch.testing.assert_close(torch.rand(2), expected[0])
    np.testing.assert_array_equal(fresh_rng.random(2), expected[1])
    assert fresh_rng.bit_generator.state != np_state  # it moved on, from the checkpoint's
    # learner.pt holds tensors and plain containers only.
    torch.load(ckpt / "learner.pt", weights_only=True)


def test_missing_checkpoint_says_where(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="holds no checkpoint"):
        RunFolder(tmp_path).latest()
