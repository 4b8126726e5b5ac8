"""One list of conditions on every command: `record`, `serve`, `experiment`, `density`, `sweep`
and `bench` take the registry's names (with `name[field=value;...]`), through real
subprocesses. A bad name, field or value, or a condition the scene cannot run, is one line
`rwm-lab: error: ...` naming what is accepted, exit 2, no traceback, nothing written; good
names run."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

from rwm_lab.config.scene import load_scene
from rwm_lab.sim.conditions import CONDITIONS, PAPER, condition_names

PM = "pointmass-aftereffect"
FAST = ["--set", "agent.fit_steps=1000"]
NAMES = ", ".join(n for n in CONDITIONS if n != "online")
"""The start of every 'accepted:' list on a point-mass scene."""


@dataclass(frozen=True)
class Case:
    name: str
    args: list[str]
    code: int
    message: str
    """A regex the output (stdout + stderr) must match."""


BAD = [
    Case(
        "record-unknown", ["record", PM, "--controller", "bogus"], 2, r"unknown condition 'bogus'"
    ),
    Case(
        "record-field",
        ["record", PM, "--controller", "rwm[foo=1]"],
        2,
        r"condition 'rwm\[foo=1\]': unknown field 'foo'; accepted: hidden, lr,",
    ),
    Case(
        "record-value",
        ["record", PM, "--controller", "rwm[lr=-1]"],
        2,
        r"condition 'rwm\[lr=-1\]': \[controller\] lr=-1.0: accepted: a number in \[1e-06, 10\]",
    ),
    Case(
        "record-type",
        ["record", PM, "--controller", "rwm[hidden=5]"],
        2,
        r"hidden = 5; accepted: a list",
    ),
    Case("record-form", ["record", PM, "--controller", "rwm[lr=1e-3"], 2, r"accepted form name or"),
    Case(
        "record-online",
        ["record", PM, "--controller", "online"],
        2,
        r"'online' needs a TD-MPC2 agent.*accepted on it: none, rwm,",
    ),
    Case("record-two", ["record", PM, "--controller", "rwm,none"], 2, r"accepted: one condition"),
    Case(
        "serve-unknown", ["serve", "--controller", "rwm-papr"], 2, r"unknown condition 'rwm-papr'"
    ),
    Case("serve-value", ["serve", "--controller", "rwm[lr=0]"], 2, r"lr=0.0: accepted"),
    Case(
        "serve-online",
        ["serve", "walker-step", "--controller", "online"],
        2,
        r"--controller online: the panel starts on a fixed agent.*accepted by serve: none, rwm,",
    ),
    Case(
        "experiment-unknown",
        ["experiment", PM, "--controllers", "rwm,bogus"],
        2,
        r"unknown condition 'bogus'",
    ),
    Case(
        "experiment-online",
        ["experiment", PM, "--controllers", "none,online"],
        2,
        r"'online' needs a TD-MPC2 agent",
    ),
    Case(
        "experiment-empty-value",
        ["experiment", PM, "--controllers", "rwm[lr=]"],
        2,
        r"lr = '' is not a value",
    ),
    Case(
        "density-field",
        ["density", PM, "--controllers", "rwm[hidden=[8,8];bad=1]"],
        2,
        r"unknown field 'bad'",
    ),
    Case("density-unknown", ["density", PM, "--controllers", "rwn"], 2, r"unknown condition 'rwn'"),
    Case("sweep-unknown", ["sweep", PM, "--controllers", "xyz"], 2, r"unknown condition 'xyz'"),
    Case("sweep-online", ["sweep", PM, "--controllers", "online"], 2, r"needs a TD-MPC2 agent"),
    Case("bench-field", ["bench", "--controllers", "rwm[x=1]"], 2, r"unknown field 'x'"),
    Case(
        "bench-scene",
        ["bench", "--scenes", "walker-untrainde"],
        2,
        r"unknown scene 'walker-untrainde'; accepted: .*walker-step \(or walker-untrained\)",
    ),
]


def _run(args: list[str], cwd: Path, timeout: float = 300) -> tuple[int, str, str]:
    env = {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONWARNINGS": "ignore"}
    p = subprocess.run(
        [sys.executable, "-m", "rwm_lab.cli", *args],
        check=False,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=cwd,
    )
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def bad_results(tmp_path_factory):
    dirs = {c.name: tmp_path_factory.mktemp(c.name) for c in BAD}
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {
            c.name: pool.submit(_run, [*c.args, *_out_args(c, dirs[c.name])], dirs[c.name])
            for c in BAD
        }
        return {name: (f.result(), dirs[name]) for name, f in futures.items()}


def _out_args(case: Case, tmp: Path) -> list[str]:
    """Where the command would write: nothing may appear there when it is refused."""
    if case.args[0] == "record":
        return ["--out", str(tmp / "x.rrd")]
    if case.args[0] in ("experiment", "density", "sweep"):
        return ["--out-dir", str(tmp / "out")]
    return []


@pytest.mark.parametrize("case", BAD, ids=lambda c: c.name)
def test_a_bad_condition_is_one_line_exit_2(case, bad_results):
    (code, out, err), tmp = bad_results[case.name]
    assert "Traceback" not in out + err, err
    assert code == case.code, out + err
    assert re.search(case.message, err, re.DOTALL), err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rwm-lab: error: "), err
    assert not list(tmp.rglob("*")), f"refused, yet wrote {list(tmp.rglob('*'))}"


def test_an_unknown_name_lists_every_accepted_condition(bad_results):
    (_, _, err), _ = bad_results["record-unknown"]
    assert f"accepted: {', '.join(CONDITIONS)}" in err
    (_, _, err), _ = bad_results["record-online"]
    assert f"accepted on it: {NAMES}" in err


def test_record_runs_a_named_condition(tmp_path):
    """The registry's names, not a hard-coded list: `rwm-paper` (once refused as an invalid
    choice) and a name with fields record their steps."""
    for label in ("rwm-paper", "rwm[lr=1e-3]"):
        out = tmp_path / f"{label}.rrd"
        args = ["record", PM, *FAST, "--controller", label, "--steps", "20", "--no-progress"]
        code, stdout, err = _run([*args, "--out", str(out)], tmp_path)
        assert code == 0, err
        assert f"wrote 20 steps to {out}" in stdout
        assert out.stat().st_size > 0
        assert "Traceback" not in err


def test_record_builds_the_condition_it_names():
    from rwm_lab.sim.preflight import build_condition_session as _condition_build

    scene = load_scene(PM, ["agent.fit_steps=1000"])
    session = _condition_build(scene, "rwm-paper", "scene", 0)
    assert session.controller.name == "rwm"
    assert session.scene.controller.hidden == PAPER["hidden"]
    assert session.scene.controller.lr == PAPER["lr"]
    session = _condition_build(scene, "jacobian-prop", "off", 3)
    assert session.controller.name == "jacobian"
    assert session.scene.controller.jacobian_mode == "proportional"
    assert session.scene.perturbation.mode == "off" and session.seed == 3


def test_serve_starts_the_panel_on_the_condition(monkeypatch):
    """`serve --controller` hands the panel the condition as scene overrides (the panel loads
    the scene itself); the scene it then loads runs that condition."""
    import rwm_lab.panel
    from rwm_lab.cli import main

    seen = {}
    monkeypatch.setattr(rwm_lab.panel, "serve", lambda scene, **kw: seen.update(kw, scene=scene))
    assert main(["serve", PM, "--port", "0", "--controller", "rwm-paper[lr=1e-3]"]) == 0
    scene = load_scene(seen["scene"], seen["overrides"])
    assert scene.controller.name == "rwm"
    assert scene.controller.hidden == PAPER["hidden"] and scene.controller.lr == 1e-3
    assert main(["serve", PM, "--port", "0", "--controller", "identify"]) == 0
    assert load_scene(seen["scene"], seen["overrides"]).controller.name == "identify"
    assert main(["serve", PM, "--port", "0", "--set", "controller.lr=0.01"]) == 0
    assert seen["overrides"] == ["controller.lr=0.01"]  # no --controller: the scene's own


def test_density_runs_a_condition_with_fields(tmp_path):
    label = "rwm[hidden=[8,8]]"
    short = ["--set", "perturbation.offset_steps=40", "--set", "perturbation.on_steps=40"]
    args = ["density", PM, *FAST, *short, "--controllers", label, "--steps", "120"]
    args += ["--out-dir", "out"]
    code, _, err = _run(args, tmp_path)
    assert code == 0, err
    summary = json.loads((tmp_path / "out" / f"{PM}-density.json").read_text())
    assert set(summary["runs"]) == {"none", label}


def test_bench_measures_the_named_conditions(tmp_path):
    args = ["bench", "--scenes", PM, "--controllers", "rwm-paper,rwm[hidden=[8,8]]"]
    code, stdout, err = _run([*args, "--steps", "60", "--repeats", "1"], tmp_path)
    assert code == 0, err
    rows = re.findall(r"^  (\S+)\s+[\d.]+ steps/s", stdout, re.MULTILINE)
    assert rows == ["none", "rwm-paper", "rwm[hidden=[8,8]]"], stdout


def test_conditions_lists_the_registry_and_what_a_scene_cannot_run(tmp_path):
    code, stdout, err = _run(["conditions"], tmp_path)
    assert code == 0, err
    listed = [line.split()[0] for line in stdout.splitlines() if line and line[0] != " "]
    assert listed[: len(CONDITIONS)] == list(CONDITIONS)
    online = next(line for line in stdout.splitlines() if line.startswith("online "))
    assert "not on: humanoid-stand" in online and PM in online
    assert "walker-step" not in online


def test_the_panel_can_ask_which_conditions_a_scene_runs():
    assert "online" not in condition_names(load_scene(PM))
    assert condition_names(load_scene("walker-step")) == tuple(CONDITIONS)
    assert condition_names() == tuple(CONDITIONS)
