"""Every option of `rwm-lab experiment` and `rwm-lab density` is checked at the door: the
options a scene kind ignores (the point mass's after-effect protocol runs fixed trials on one
seed: `--seeds`, `--steps`, `--reuse`, `--unperturbed-steps` are refused there), steps too few
for one complete cycle of the step protocol, seeds, conditions (names, fields typed against
the controller's dataclass, each named once) and scene values as this process computes with
them (finite, within range, a subnormal number flushed to 0) are refused with exit 2 and one
line naming the option and what is accepted, before any environment is built or file written
(each case runs in an empty folder with `--out-dir` inside it, and it stays empty).

Real processes forked from one parent that imported the lab once (`tests/_cli_fork.py`); a
few also as true `rwm-lab` subprocesses to show both agree.
"""

from __future__ import annotations

import shlex

import pytest
from _cli_fork import agree, case_id, forked_runner, refused

E = "experiment --out-dir out"
W = "experiment walker-step --out-dir out"
D = "density --out-dir out"
POINT_MASS = "accepted only on locomotion scenes"
CYCLE = "accepted: --steps >= 5051"

CASES = [
    # the options the point mass's protocol ignores
    (f"{E} --seeds 0,1", "--seeds 0,1", POINT_MASS),
    (f"{E} --steps 100", "--steps 100", POINT_MASS),
    (f"{E} --reuse yes", "--reuse yes", POINT_MASS),
    (f"{E} --unperturbed-steps 5", "--unperturbed-steps 5", POINT_MASS),
    (f"{E} pointmass-curl --seeds 3", "--seeds 3", POINT_MASS),
    # the step protocol's steps and its options
    (f"{W} --steps 1", "--steps 1", CYCLE),
    (f"{W} --steps 5050", "--steps 5050", CYCLE),
    (f"{W} --steps 0", "--steps", "an integer in [1, 1000000000]"),
    (f"{W} --set run.steps=100", "--steps 100", CYCLE),
    (f"{W} --set perturbation.off_steps=20", "off_steps = 20", "OFF periods of more than 50"),
    (f"{W} --seeds -3", "--seeds", "accepted: 0..4294967295"),
    (f"{W} --seeds 0-3000000", "--seeds", "at most 10,000 seeds"),
    (f"{W} --unperturbed-steps -1", "--unperturbed-steps", "an integer in [0, 1000000000]"),
    (f"{W} --reuse maybe", "--reuse", "choose from 'no', 'yes', 'only'"),
    (f"{W} --controllers online,online", "'online' is named twice", "each condition once"),
    # conditions
    (f"{E} --controllers rwm,bogus", "bogus", "accepted: none, rwm"),
    (f"{E} --controllers rwm,rwm", "'rwm' is named twice", "accepted: each condition once"),
    (f"{E} --controllers rwm[lr=true]", "lr = True", "accepted: a number"),
    (f"{E} --controllers rwm[optimizer=foo]", "optimizer = 'foo'", "accepted: 'adam', 'sgd'"),
    (f"{E} --controllers 'rwm[lr=\"x\"]'", "lr = 'x'", "accepted: a number"),
    (f"{E} --controllers rwm[hidden=[64.5]]", "hidden = 64.5", "accepted: an integer"),
    (f"{E} --controllers rwm[lr=1e-320]", "lr=1e-320", "flushed to 0"),
    (f"{E} --controllers rwm[horizon=0]", "horizon=0", "an integer in [1, 64]"),
    (f"{E} --controllers rwm[bogus=1]", "unknown field 'bogus'", "accepted: hidden, lr"),
    (f"{E} --controllers rwm[lr=1e-3", "rwm[lr=1e-3", "accepted form name"),
    (f"{E} --controllers rwm[hidden=[0]]", "hidden=[0]", "each in [1, 4096]"),
    (f"{E} --controllers online", "online", "needs a TD-MPC2 agent"),
    # scene values through --set, as this process computes with them
    (f"{E} --seed -1", "--seed", "an integer in [0, 4294967295]"),
    (f"{E} --set perturbation.drift_sin_period_steps=1e-308", "drift_sin", "flushed to 0"),
    (f"{E} --set perturbation.drift_tau_steps=1e-300", "drift_tau_steps", "[0.01, 1e+09]"),
    (f"{E} --set run.density_extent=[-inf,inf,-1,1]", "density_extent", "[-1e+06, 1e+06]"),
    (f"{E} --set run.density_extent=[-1e308,1e308,-1,1]", "density_extent", "[-1e+06, 1e+06]"),
    (f"{E} --set controller.lr=nan", "[controller] lr", "a number in [1e-06, 10]"),
    (f"{E} --set controller.lr=true", "[controller] lr", "accepted: a number"),
    (f"{E} --set run.seed=4294967296", "seed", "[0, 4294967295]"),
    (f"{E} --set bogus", "--set 'bogus'", "accepted form is section.key=value"),
    (f"{E} --set perturbation.gain_low=1 --set perturbation.gain_high=0", "gain_low", "<="),
    (f"{E} bogus-scene", "bogus-scene", "available scenes"),
    # density
    (f"{D} --controllers rwm,rwm", "'rwm' is named twice", "accepted: each condition once"),
    (f"{D} --controllers rwm,bogus", "bogus", "accepted: none, rwm"),
    (f"{D} --controllers rwm[lr=true]", "lr = True", "accepted: a number"),
    (f"{D} --controllers ''", "--controllers", "no condition"),
    (f"{D} --steps 0", "--steps", "an integer in [1, 1000000000]"),
    (f"{D} --steps 10000000000", "--steps", "an integer in [1, 1000000000]"),
    (f"{D} --seed 4294967296", "--seed", "an integer in [0, 4294967295]"),
    (f"{D} --set run.density_extent=[-inf,inf,-1,1]", "density_extent", "[-1e+06, 1e+06]"),
    (f"{D} --set run.density_extent=[1,-1,-1,1]", "density_extent", "with min < max"),
    (f"{D} --set run.density_bins=2", "density_bins", "an integer in [4, 1024]"),
    (f"{D} --set run.density_pair=[0,0]", "density_pair", "two different observation"),
    (f"{D} --set run.density_every=0", "density_every", "an integer in [1, 1000000000]"),
    (f"{D} walker-step --set run.density_pair=[0,99]", "density_pair", "indices in [0, 23]"),
    (f"{D} --steps 10", "--steps 10", "accepted: --steps >= 2561"),
    (f"{D} --set perturbation.mode=off", "perturbation.mode = 'off'", "accepted: a scene with"),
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
    cases = [shlex.split(CASES[i][0]) for i in (0, 5, 38)]
    for forked, real in agree(cases, tmp_path):
        assert (forked.code, forked.stdout, forked.stderr) == (real.code, real.stdout, real.stderr)
        assert real.code == 2
