"""Every option of `rwm-lab sweep` is checked at the door: seeds (each in 0..2^32-1, at most
10,000), steps, workers, the grid (its form, its values validated like `--set`, no empty value
list, no axis over `run.seed` or `run.steps`, which each task's settings set), the conditions
(names, fields typed against the controller's dataclass, each named once) and the scene are
refused with exit 2 and one line naming the option and what is accepted, before Ray starts or
any file is written (each case runs in an empty folder with `--out-dir` inside it, and it
stays empty).

Real processes forked from one parent that imported the lab once (`tests/_cli_fork.py`); a
few also as true `rwm-lab` subprocesses to show both agree.
"""

from __future__ import annotations

import shlex

import pytest
from _cli_fork import agree, case_id, forked_runner, refused

S = "sweep --no-progress --out-dir out"
SEEDS = "accepted: 0..4294967295"

CASES = [
    (f"{S} --seeds -3", "--seeds", SEEDS),
    (f"{S} --seeds 4294967296", "--seeds", SEEDS),
    (f"{S} --seeds 0-3000000", "--seeds", "at most 10,000 seeds"),
    (f"{S} --seeds 0-9999,10000-10001", "--seeds", "at most 10,000 seeds in all"),
    (f"{S} --seeds x", "--seeds", SEEDS),
    (f"{S} --seeds ,", "--seeds", "accepted: comma-separated seeds or ranges"),
    (f"{S} --seeds 5-1", "--seeds", "low <= high"),
    (f"{S} --seed -1", "--seed", "an integer in [0, 4294967295]"),
    (f"{S} --seed 4294967296", "--seed", "an integer in [0, 4294967295]"),
    (f"{S} --steps 0", "--steps", "an integer in [1, 1000000000]"),
    (f"{S} --steps 10000000000", "--steps", "an integer in [1, 1000000000]"),
    (f"{S} --steps 1.5", "--steps", "is not an integer"),
    (f"{S} --workers 0", "--workers", "an integer in [1, 1024]"),
    (f"{S} --workers 5000", "--workers", "an integer in [1, 1024]"),
    (f"{S} --grid run.seed=1,2", "run.seed", "set by the sweep itself (from --seeds"),
    (f"{S} --grid run.steps=10,20", "run.steps", "set by the sweep itself (from --steps)"),
    (f"{S} --grid run.seed+controller.lr=1:1e-3", "run.seed", "set by the sweep itself"),
    (f"{S} --grid controller.lr=,", "--grid", "no value; accepted: one or more"),
    (f"{S} --grid controller.lr=", "--grid", "accepted form is section.key=v1,v2"),
    (f"{S} --grid controller.lr", "--grid", "accepted form is section.key=v1,v2"),
    (f"{S} --grid lr=1e-3", "--grid", "accepted form is section.key=v1,v2"),
    (f"{S} --grid controller.lr=inf", "--grid controller.lr=inf", "a number in [1e-06, 10]"),
    (f"{S} --grid controller.lr=1e-3,nan", "--grid controller.lr=nan", "[1e-06, 10]"),
    (f"{S} --grid controller.lr=x", "--grid controller.lr=x", "accepted: a number"),
    (f"{S} --grid controller.lr=true", "controller.lr=true", "accepted: a number"),
    (f"{S} --grid controller.horizon=0,1", "controller.horizon=0", "an integer in [1, 64]"),
    (f"{S} --grid controller.bogus=1", "bogus", "accepted keys"),
    (f"{S} --grid bogus.lr=1", "bogus", "unknown section"),
    (f"{S} --grid controller.lr=1e-3 --grid controller.lr=3e-4", "controller.lr", "already"),
    (f"{S} --grid perturbation.gain_low+perturbation.gain_high=-0.5", "-0.5", "joined by ':'"),
    (f"{S} --grid run.density_extent=[-inf,inf,-1,1]", "density_extent", "[-1e+06, 1e+06]"),
    # read after the process flushes denormals: 1e-308 is 0 there, and said so
    (f"{S} --grid perturbation.drift_sin_period_steps=1e-308", "=1e-308", "steps=0.0: accepted"),
    (f"{S} --controllers rwm,bogus", "bogus", "accepted: none, rwm"),
    (f"{S} --controllers rwm,rwm", "'rwm' is named twice", "accepted: each condition once"),
    (f"{S} --controllers rwm[lr=true]", "lr", "accepted: a number"),
    (f"{S} --controllers rwm[optimizer=foo]", "optimizer", "accepted: 'adam', 'sgd'"),
    (f"{S} --controllers 'rwm[lr=\"x\"]'", "lr", "accepted: a number"),
    (f"{S} --controllers rwm[hidden=[64.5]]", "hidden", "accepted: an integer"),
    (f"{S} --controllers rwm[lr=inf]", "lr", "a number in [1e-06, 10]"),
    (f"{S} --controllers rwm[bogus=1]", "bogus", "accepted: hidden, lr"),
    (f"{S} --controllers online", "online", "needs a TD-MPC2 agent"),
    (f"{S} --controllers ''", "--controllers", "no condition"),
    (f"{S} --set controller.lr=inf", "[controller] lr", "a number in [1e-06, 10]"),
    (f"{S} --set perturbation.drift_tau_steps=1e-300", "drift_tau_steps", "[0.01, 1e+09]"),
    (f"{S} bogus-scene", "bogus-scene", "available scenes"),
    (f"{S} walker-step --steps 10", "--steps 10", "accepted: --steps >= 5051"),
]


@pytest.fixture(scope="module")
def forked_cli():
    """`rwm-lab ARGV` in a child forked from this process, which imported the lab once."""
    return forked_runner()


def test_the_table_has_40_cases():
    assert len(CASES) >= 40


@pytest.mark.parametrize(("args", "names", "accepts"), CASES, ids=[case_id(c[0]) for c in CASES])
def test_refused_at_the_door(forked_cli, tmp_path, args, names, accepts):
    refused(forked_cli(shlex.split(args), tmp_path), tmp_path, names, accepts)


def test_real_rwm_lab_agrees(forked_cli, tmp_path):
    """A few cases as true `rwm-lab` subprocesses: the same exit code and output."""
    cases = [shlex.split(CASES[i][0]) for i in (0, 14, 21)]
    for forked, real in agree(cases, tmp_path):
        assert (forked.code, forked.stdout, forked.stderr) == (real.code, real.stdout, real.stderr)
        assert real.code == 2
