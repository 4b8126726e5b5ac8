"""The command line's one error boundary, through real subprocesses: each bad input or fault
exits with the documented code, prints a message naming the problem, and never a traceback.

The cases run in parallel threads (each is its own `python -m rwm_lab.cli` process); runs use
the point mass with a short fit and a small controller so that the whole table stays fast.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

from rwm_lab.config.scene import PROJECT_DIR

FAST = ["--set", "agent.fit_steps=1000", "--set", "controller.hidden=[64,64]"]
PM = "pointmass-aftereffect"
WALKER_TOML = (PROJECT_DIR / "scenes" / "walker-step.toml").read_text()


@dataclass(frozen=True)
class Case:
    name: str
    args: list[str]
    code: int
    message: str
    """A regex the output (stdout + stderr) must match."""
    files: dict[str, bytes | str | None] | None = None
    """Files to create in the case's temp dir first (None: a directory); {tmp} in args and
    in text contents is replaced by the temp dir."""
    shell_pipe: str | None = None


def _walker_with(checkpoint: str) -> str:
    return WALKER_TOML.replace(
        'checkpoint = "checkpoints/walker.safetensors"', f'checkpoint = "{checkpoint}"'
    )


def _safetensors_with_meta() -> bytes:
    """A valid safetensors file whose metadata names sizes that fit nothing."""
    import json

    import torch
    from safetensors.torch import save

    return save(
        {"w": torch.zeros(2, 2)},
        metadata={"config": json.dumps({"latent_dim": 16}), "obs_dim": "3", "action_dim": "99"},
    )


CASES = [
    # ---- option values ----------------------------------------------------------------------
    Case("seed-negative", ["record", PM, "--seed", "-1"], 2, r"--seed.*-1.*\[0, 4294967295\]"),
    Case("seed-64bit", ["record", PM, "--seed", str(2**64)], 2, r"--seed.*in \[0, 4294967295\]"),
    Case("seed-text", ["record", PM, "--seed", "abc"], 2, r"'abc' is not an integer"),
    Case("steps-zero", ["record", PM, "--steps", "0"], 2, r"--steps: 0: accepted: .* \[1, "),
    Case("unknown-command", ["fly"], 2, r"invalid choice: 'fly'"),
    Case("unknown-option", ["record", PM, "--wings"], 2, r"unrecognized arguments: --wings"),
    Case("port-high", ["serve", "--port", "70000"], 2, r"--port: 70000: accepted: .* \[0, 65535\]"),
    Case("port-negative", ["serve", "--port", "-5"], 2, r"--port: -5: accepted: .* \[0, 65535\]"),
    Case("host-empty", ["serve", "--host", ""], 2, r"empty host"),
    Case("host-bad", ["serve", "--host", "not a host!", "--port", "0"], 2, r"cannot be resolved"),
    Case("seeds-bad", ["experiment", PM, "--seeds", "1,x"], 2, r"--seeds.*'x' is not an integer"),
    # ---- scenes and overrides ---------------------------------------------------------------
    Case("scene-unknown", ["record", "no-such-scene"], 2, r"unknown scene 'no-such-scene'"),
    Case("scene-missing-file", ["record", "{tmp}/gone.toml"], 2, r"gone.toml.*does not exist"),
    Case("scene-empty", ["record", "{tmp}/e.toml"], 2, r"e.toml: is empty", {"e.toml": ""}),
    Case(
        "scene-binary",
        ["record", "{tmp}/b.toml"],
        2,
        r"b.toml: is a binary file",
        {"b.toml": bytes(range(256)) * 4},
    ),
    Case(
        "scene-not-utf8",
        ["record", "{tmp}/u.toml"],
        2,
        r"u.toml: is not UTF-8",
        {"u.toml": b"name = '\xff\xfe'\n"},
    ),
    Case("scene-directory", ["record", "{tmp}/d.toml"], 2, r"is a directory", {"d.toml": None}),
    Case("scene-bad-toml", ["record", "{tmp}/t.toml"], 2, r"not valid TOML", {"t.toml": "[env"}),
    Case(
        "scene-name-traversal",
        ["record", "{tmp}/n.toml"],
        2,
        r"name = '\.\./\.\./x'; accepted: 1 to 64 characters",
        {"n.toml": "name = '../../x'\n[env]\nkind = 'pointmass'\n"},
    ),
    Case(
        "scene-name-absolute",
        ["record", "{tmp}/a.toml"],
        2,
        r"name = '/tmp/evil'; accepted",
        {"a.toml": "name = '/tmp/evil'\n[env]\nkind = 'pointmass'\n"},
    ),
    Case("set-form", ["record", PM, "--set", "lr"], 2, r"accepted form is section.key=value"),
    Case("set-section", ["record", PM, "--set", "ctrl.lr=1"], 2, r"unknown section 'ctrl'"),
    Case("set-key", ["record", PM, "--set", "controller.lrr=1"], 2, r"unknown key 'lrr'"),
    Case("lr-inf", ["record", PM, "--set", "controller.lr=inf"], 2, r"lr=inf: accepted: a finite"),
    Case("leak-inf", ["record", PM, "--set", "controller.leak=inf"], 2, r"leak=inf"),
    Case("lr-nan", ["record", PM, "--set", "controller.lr=nan"], 2, r"lr=nan"),
    Case(
        "lr-huge", ["record", PM, "--set", "controller.lr=1e6"], 2, r"lr=1000000.0.*\[1e-06, 10\]"
    ),
    Case("kp-inf", ["record", PM, "--set", "agent.kp=inf"], 2, r"\[agent\] kp=inf"),
    Case("drift-inf", ["record", PM, "--set", "perturbation.drift_sigma=inf"], 2, r"drift_sigma"),
    Case(
        "hidden-huge",
        ["record", PM, "--set", "controller.hidden=[200000,200000]"],
        2,
        r"hidden=\[200000, 200000\].*\[1, 4096\]",
    ),
    Case("hidden-empty", ["record", PM, "--set", "controller.hidden=[]"], 2, r"hidden=\[\]"),
    Case("bins-huge", ["record", PM, "--set", "run.density_bins=100000000"], 2, r"density_bins"),
    Case("fit-steps-huge", ["record", PM, "--set", "agent.fit_steps=10**9"], 2, r"fit_steps"),
    Case("scene-seed", ["record", PM, "--set", "run.seed=-3"], 2, r"seed=-3"),
    Case(
        "density-pair-index",
        ["record", PM, "--set", "run.density_pair=[0,99]", *FAST],
        2,
        r"density_pair=\[0, 99\].*observation has 6",
    ),
    Case(
        "gains-too-many",
        ["record", PM, "--set", "perturbation.gains=[1,1,1]", *FAST],
        2,
        r"gains has 3 factors.*exactly one per actuator, 2",
    ),
    Case(
        "actuator-unknown",
        ["record", PM, "--set", "perturbation.actuators=['z']", *FAST],
        2,
        r"unknown actuator\(s\) \['z'\]",
    ),
    Case("env-kind-dmc", ["record", PM, "--set", "env.kind=dmc"], 2, r"'pd' cannot drive"),
    Case(
        "dmc-domain",
        ["record", "walker-step", "--set", "env.domain=dragon"],
        2,
        r"domain='dragon': accepted dm_control domains:.*walker",
    ),
    Case("dmc-task", ["record", "walker-step", "--set", "env.task=fly"], 2, r"task='fly'.*walk"),
    Case(
        "lqr-on-walker",
        ["record", "walker-step", "--set", "agent.kind=lqr"],
        2,
        r"needs env.domain='humanoid'",
    ),
    # ---- checkpoints ------------------------------------------------------------------------
    Case(
        "ckpt-missing",
        ["record", "{tmp}/w.toml"],
        2,
        r"checkpoint .*nothing.safetensors' does not exist",
        {"w.toml": _walker_with("{tmp}/nothing.safetensors")},
    ),
    Case(
        "ckpt-empty",
        ["record", "{tmp}/w.toml"],
        2,
        r"checkpoint .*empty.safetensors' cannot be read",
        {"w.toml": _walker_with("{tmp}/empty.safetensors"), "empty.safetensors": b""},
    ),
    Case(
        "ckpt-random-bytes",
        ["record", "{tmp}/w.toml"],
        2,
        r"checkpoint .*rand.safetensors' cannot be read",
        {"w.toml": _walker_with("{tmp}/rand.safetensors"), "rand.safetensors": os.urandom(4096)},
    ),
    Case(
        "ckpt-wrong-sizes",
        ["record", "{tmp}/w.toml"],
        2,
        r"checkpoint .*sizes.safetensors'",
        {"w.toml": _walker_with("{tmp}/sizes.safetensors"), "sizes.safetensors": None},
    ),
    Case(
        "ckpt-humanoid-for-walker",
        ["record", "{tmp}/w.toml", "--steps", "2"],
        2,
        r"checkpoint .*humanoid-walk.safetensors'",
        {"w.toml": _walker_with(str(PROJECT_DIR / "checkpoints/humanoid-walk.safetensors"))},
    ),
    # ---- files ------------------------------------------------------------------------------
    Case(
        "out-exists",
        ["record", PM, "--out", "{tmp}/old.rrd", "--steps", "5"],
        2,
        r"old.rrd: exists; pass --overwrite",
        {"old.rrd": b"keep me"},
    ),
    Case("out-directory", ["record", PM, "--out", "{tmp}"], 2, r"is a directory"),
    Case(
        "out-dev-full",
        ["record", PM, "--out", "/dev/full", "--overwrite"],
        2,
        r"/dev/full: is not a regular file",
    ),
    Case(
        "out-under-a-file",
        ["record", PM, "--out", "{tmp}/afile/x.rrd"],
        2,
        r"afile.*cannot create the folder",
        {"afile": b"x"},
    ),
    Case(
        "out-dir-not-a-folder",
        ["experiment", PM, "--out-dir", "{tmp}/afile"],
        2,
        r"afile: is not a folder",
        {"afile": b"x"},
    ),
    # ---- other faults -----------------------------------------------------------------------
    Case("train-unknown", ["train", "dragon"], 2, r"invalid choice: 'dragon'"),
    Case("scenes-pipe", [], 0, r"^$", shell_pipe="scenes | head -1"),
]


def _prepare(case: Case, tmp: Path) -> list[str]:
    for name, content in (case.files or {}).items():
        p = tmp / name
        if content is None and name.endswith(".safetensors"):
            p.write_bytes(_safetensors_with_meta())
        elif content is None:
            p.mkdir()
        elif isinstance(content, str):
            p.write_text(content.replace("{tmp}", str(tmp)))
        else:
            p.write_bytes(content)
    return [a.replace("{tmp}", str(tmp)) for a in case.args]


def _run(case: Case, tmp: Path) -> tuple[int, str]:
    args = _prepare(case, tmp)
    env = {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONWARNINGS": "ignore"}
    if case.shell_pipe:
        cmd = f"set -o pipefail; {sys.executable} -m rwm_lab.cli {case.shell_pipe} >/dev/null"
        p = subprocess.run(
            ["bash", "-c", cmd], check=False, capture_output=True, text=True, timeout=240, env=env
        )
        return (0 if p.returncode in (0, 141) else p.returncode), p.stderr
    p = subprocess.run(
        [sys.executable, "-m", "rwm_lab.cli", *args],
        check=False,
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
        cwd=tmp,
    )
    return p.returncode, p.stdout + p.stderr


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    dirs = {c.name: tmp_path_factory.mktemp(c.name) for c in CASES}
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {c.name: pool.submit(_run, c, dirs[c.name]) for c in CASES}
        return {name: f.result() for name, f in futures.items()}


def test_the_table_is_big_enough():
    assert len(CASES) >= 40
    assert len({c.name for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_bad_input_is_one_clear_error(case, results):
    code, out = results[case.name]
    assert "Traceback" not in out, out
    assert code == case.code, out
    if case.shell_pipe:
        assert "BrokenPipe" not in out and "Exception ignored" not in out, out
        return
    assert re.search(case.message, out, re.DOTALL), out
    errors = [line for line in out.splitlines() if "error:" in line]
    assert errors, out


def test_debug_shows_the_traceback():
    p = subprocess.run(
        [sys.executable, "-m", "rwm_lab.cli", "record", PM, "--set", "agent.kp=inf", "--debug"],
        check=False,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert p.returncode == 2
    assert "Traceback" in p.stderr and "rwm-lab: error:" in p.stderr
