"""One option system: every subcommand's options come from a dataclass, seed lists follow one
rule everywhere, field ranges are declared once (read by the scene check, the command table and
the panel), `[agent.mppi]` is a table of its own, and a study program is the same subcommand
under `rwm-lab` and `python -m rwm_lab.studies.X`."""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

import rwm_lab
from rwm_lab.cli import ROOT
from rwm_lab.config.options import Command, build_parser, parse_seeds
from rwm_lab.config.scene import (
    PROJECT_DIR,
    SECTIONS,
    ControllerConfig,
    MPPIConfig,
    SceneError,
    field_range,
    load_scene,
)

ENV = {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONWARNINGS": "ignore", "COLUMNS": "100"}


def _leaves(cmd: Command, path: tuple[str, ...] = ()):
    """(path, command) of every runnable command under `cmd`."""
    if cmd.sub:
        for name, child in cmd.sub.items():
            yield from _leaves(child, (*path, name))
    else:
        yield path, cmd


def _subparser(parser: argparse.ArgumentParser, path: tuple[str, ...]):
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


def _run(args: list[str], module: str = "rwm_lab.cli") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], check=False,
                          capture_output=True, text=True, timeout=240, env=ENV)  # fmt: skip


LEAVES = list(_leaves(ROOT))


def test_every_subcommand_is_in_the_table():
    names = {" ".join(p) for p, _ in LEAVES}
    old = {"serve", "record", "experiment", "density", "sweep", "bench", "scenes", "conditions"}
    studies = {"humanoid episodes", "humanoid long", "humanoid models", "humanoid combine"}
    studies |= {"strength", "theory", "onoff", "soak", "panel-bench", "train"}
    assert old | studies <= names


@pytest.mark.parametrize("path, cmd", LEAVES, ids=[" ".join(p) for p, _ in LEAVES])
def test_every_option_is_a_field_of_the_commands_dataclass(path, cmd):
    """Each option of the parser (help aside) is one field of the command's dataclass, with its
    docstring as the help: nothing is declared beside the dataclass."""
    from rwm_lab.config.options import field_docs

    parser = _subparser(build_parser("rwm-lab", ROOT), path)
    actions = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
    fields = {f.name for f in dataclasses.fields(cmd.options)} if cmd.options else set()
    assert {a.dest for a in actions} == fields, path
    docs = field_docs(cmd.options) if cmd.options else {}
    for a in actions:
        words = docs[a.dest].split()[:3]
        if not any(c in w for w in words for c in "`{%"):
            assert a.help.startswith(" ".join(words)), (a.dest, a.help)


def test_no_hand_written_option_is_left_in_the_package():
    """`add_argument` is called by the generator only (config/options.py)."""
    package = PROJECT_DIR / "rwm_lab"
    calls = {
        str(p.relative_to(package)): p.read_text().count(".add_argument(")
        for p in package.rglob("*.py")
        if ".add_argument(" in p.read_text()
    }
    assert calls == {"config/options.py": 2}, calls
    assert rwm_lab.__file__.startswith(str(package))


SEEDS = [
    ["experiment", "--seeds"],
    ["sweep", "--seeds"],
    ["strength", "--seeds"],
    ["humanoid", "episodes", "--seeds"],
    ["humanoid", "long", "--seeds"],
    ["humanoid", "models", "--checkpoints", "x", "--seeds"],
]


@pytest.fixture(scope="module")
def refused():
    cases = [(tuple(c), value) for c in SEEDS for value in ("-3", "1,x", "5-2", str(2**32))]
    with ThreadPoolExecutor(max_workers=3) as pool:
        done = pool.map(lambda c: _run([*c[0], c[1]]), cases)
        return dict(zip(cases, done, strict=True))


@pytest.mark.parametrize(
    "value, message",
    [
        ("-3", "-3 is out of range; accepted: 0..4294967295"),
        ("1,x", "'x' is not an integer; accepted: 0..4294967295"),
        ("5-2", "'5-2': accepted: a range low-high with low <= high, at most 10,000 seeds"),
        (str(2**32), "4294967296 is out of range; accepted: 0..4294967295"),
    ],
)
def test_a_bad_seed_list_gets_the_same_message_from_every_command(refused, value, message):
    for command in SEEDS:
        p = refused[(tuple(command), value)]
        assert p.returncode == 2, (command, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("rwm-lab: error: "), p.stderr
        assert f"argument --seeds: {message}" in lines[0], (command, lines[0])


def test_one_seed_list_parser():
    from rwm_lab.studies import humanoid, sweep

    assert sweep.parse_seeds is humanoid.parse_seeds is parse_seeds
    assert parse_seeds("0-3,7, 2") == [0, 1, 2, 3, 7]
    for bad in ("-1", "3-1", "", ",", "0-20000", "1.5"):
        with pytest.raises(ValueError, match="accepted"):
            parse_seeds(bad)


def test_a_study_program_is_its_rwm_lab_subcommand():
    """`python -m rwm_lab.studies.humanoid long ...` and `rwm-lab humanoid long ...`: the same
    help and the same one-line refusal."""
    with ThreadPoolExecutor(max_workers=3) as pool:
        a, b, c, d = pool.map(
            lambda x: _run(*x),
            [
                (["humanoid", "long", "--help"],),
                (["long", "--help"], "rwm_lab.studies.humanoid"),
                (["--steps", "0"], "rwm_lab.studies.strength"),
                (["strength", "--steps", "0"],),
            ],
        )
    assert a.returncode == b.returncode == 0 and a.stdout == b.stdout
    assert a.stdout.startswith("usage: rwm-lab humanoid long")
    assert c.returncode == d.returncode == 2 and c.stderr == d.stderr
    assert "argument --steps: 0: accepted: an integer in [1, 1000000000]" in c.stderr


def test_the_lr_range_is_declared_once():
    """The panel's number input, the panel's command check and the scene file read one range."""
    from rwm_lab.panel.controls import LR_RANGE
    from rwm_lab.sim.commands import COMMANDS

    assert field_range(ControllerConfig, "lr") == LR_RANGE == (1e-6, 10.0)
    with pytest.raises(SceneError, match=r"lr=20.0: accepted: a number in \[1e-06, 10\]"):
        load_scene("pointmass-aftereffect", ["controller.lr=20"])
    with pytest.raises(ValueError, match=r"lr=20"):
        COMMANDS.check(None, "set_lr", {"lr": 20.0})


def _ranged_fields():
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            scalar = f.default_factory is dataclasses.MISSING  # a tuple: each item checked
            if "range" in f.metadata and f.metadata["range"][1] is not None and scalar:
                yield section, f
    for f in dataclasses.fields(MPPIConfig):
        if f.metadata["range"][1] is not None:
            yield "agent.mppi", f


@pytest.mark.parametrize("section, f", list(_ranged_fields()), ids=lambda x: getattr(x, "name", x))
def test_the_scene_check_reads_each_fields_declared_range(section, f):
    """A value just past a field's declared upper end is refused, naming the field and that
    range; the end itself is accepted (unless another rule of the section refuses it)."""
    high = f.metadata["range"][1]
    over = high + 1 if isinstance(high, int) else high * 1.5 + 1
    with pytest.raises(SceneError, match=rf"\[{re.escape(section)}\] {f.name}={over!r}: accepted"):
        load_scene("pointmass-aftereffect", [f"{section}.{f.name}={over}"])


def test_mppi_is_its_own_table_and_the_old_keys_say_where_they_went():
    scene = load_scene("humanoid-walk-mppi", ["agent.mppi.samples=16"])
    assert scene.agent.mppi.samples == 16 and scene.agent.mppi.horizon == 28
    with pytest.raises(SceneError) as info:
        load_scene("humanoid-walk-mppi", ["agent.mppi_samples=16"])
    message = str(info.value)
    assert "\n" not in message
    assert (
        "[agent] mppi_samples moved to its own table: samples = ... under [agent.mppi]" in message
    )
    with pytest.raises(SceneError, match=r"\[agent.mppi\] knots=29: accepted"):
        load_scene("humanoid-walk-mppi", ["agent.mppi.knots=29"])  # above the horizon, 28
