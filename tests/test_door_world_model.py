"""Every option of the world-model fit is checked at the door: `rwm-lab train world-model
SCENE` refuses a bad `FitConfig` value, a bad combination, a bad scene or override with exit 2
and one line naming the option and what is accepted, before any rollout is collected or any
file is written (each case runs in an empty folder with `--out` inside it, and it stays empty).

Real processes forked from one parent that imported the lab once (`tests/_cli_fork.py`); a
few also as true `rwm-lab` subprocesses to show both agree.
"""

from __future__ import annotations

import shlex

import pytest
from _cli_fork import agree, case_id, forked_runner, refused

F = "train world-model humanoid-stand --out wm.safetensors"
INT_STEPS = "an integer in [1, 1000000000]"

CASES = [
    (f"{F} --steps 0", "--steps", INT_STEPS),
    (f"{F} --steps -1", "--steps", INT_STEPS),
    (f"{F} --epochs 0", "--epochs", "a number > 0 and <= 10000"),
    (f"{F} --epochs nan", "--epochs", "a number > 0"),
    (f"{F} --noise-levels 0.1,nan", "--noise-levels", "a number in [0, 10]"),
    (f"{F} --noise-levels -0.1", "--noise-levels", "a number in [0, 10]"),
    (f"{F} --noise-corr 1.0", "--noise-corr", "a number in [0, 0.999]"),
    (f"{F} --noise-corr 0.5,x", "--noise-corr", "'x' is not a number"),
    (f"{F} --episode-steps -1", "--episode-steps", "an integer in [0, 1000000000]"),
    (f"{F} --gain-levels 0", "--gain-levels", "a number > 0 and <= 1"),
    (f"{F} --gain-levels 0.5,1.5", "--gain-levels", "a number > 0 and <= 1"),
    (f"{F} --branches -1", "--branches", "an integer in [0, 1000]"),
    (f"{F} --branch-noise -1", "--branch-noise", "a number in [0, 10]"),
    (f"{F} --branch-gain-low 0", "--branch-gain-low", "a number > 0 and <= 1"),
    (f"{F} --hidden-dim 0", "--hidden-dim", "an integer in [1, 8192]"),
    (f"{F} --whiten -1", "--whiten", "a number in [0, 1000]"),
    (f"{F} --latent-dim 12", "--latent-dim", "a multiple of 8 in [8, 4096]"),
    (f"{F} --latent-dim 0", "--latent-dim", "a multiple of 8"),
    (f"{F} --enc-dim 0", "--enc-dim", "an integer in [1, 8192]"),
    (f"{F} --horizon 0", "--horizon", "an integer in [1, 64]"),
    (f"{F} --horizon 65", "--horizon", "an integer in [1, 64]"),
    (f"{F} --rho nan", "--rho", "a number in [0, 1]"),
    (f"{F} --rho -0.5", "--rho", "a number in [0, 1]"),
    (f"{F} --lr inf", "--lr", "a number > 0 and <= 1"),
    (f"{F} --lr=-inf", "--lr", "a number > 0 and <= 1"),
    (f"{F} --lr 0", "--lr", "a number > 0 and <= 1"),
    (f"{F} --lr 1e-310", "--lr", "below the smallest normal number"),
    (f"{F} --enc-lr-scale inf", "--enc-lr-scale", "a number in [0, 10]"),
    (f"{F} --consistency-coef -1", "--consistency-coef", "a number in [0, 1e+06]"),
    (f"{F} --reward-coef nan", "--reward-coef", "a number in [0, 1e+06]"),
    (f"{F} --batch-size 0", "--batch-size", "an integer in [1, 65536]"),
    (f"{F} --batch-size 1.5", "--batch-size", "is not an integer"),
    (f"{F} --grad-clip -1", "--grad-clip", "a number > 0 and <= 1e+06"),
    (f"{F} --grad-clip inf", "--grad-clip", "a number > 0 and <= 1e+06"),
    (f"{F} --seed -3", "--seed", "an integer in [0, 4294967295]"),
    (f"{F} --seed 4294967296", "--seed", "an integer in [0, 4294967295]"),
    (f"{F} --threads 0", "--threads", "an integer in [1, 1024]"),
    (f"{F} --latent bogus", "--latent", "choose from 'state', 'learned'"),
    (f"{F} --branches 2 --latent learned", "--branches 2", "accepted: branches with the state"),
    (f"{F} --collect-only", "--collect-only", "need --data DIR"),
    (f"{F} --collect-only --no-collect --data d", "--no-collect", "accepted: one of them"),
    (f"{F} --no-collect --data missing", "missing/episodes", "accepted: at least 2"),
    (f"{F} --set controller.lr=inf", "[controller] lr", "a number in [1e-06, 10]"),
    (f"{F} --set bogus", "--set 'bogus'", "accepted form is section.key=value"),
    (f"{F} --set run.density_extent=[-1e308,1e308,-1,1]", "density_extent", "[-1e+06, 1e+06]"),
    ("train world-model humanoid-stand --out ''", "--out", "accepted: a path"),
    ("train world-model walker-step --out wm.safetensors", "walker-step", "accepted: an lqr"),
    ("train world-model bogus-scene --out wm.safetensors", "bogus-scene", "available scenes"),
    ("train world-model --out wm.safetensors", "SCENE", "required"),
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
    cases = [shlex.split(CASES[i][0]) for i in (3, 16, 42)]
    for forked, real in agree(cases, tmp_path):
        assert (forked.code, forked.stdout, forked.stderr) == (real.code, real.stdout, real.stderr)
        assert real.code == 2


def _episode(features_nan=False, length=3, rows=None) -> dict:
    """The arrays of one episode file (`EpisodeStore`) of `length` steps, maybe lying."""
    import numpy as np

    rows = length + 1 if rows is None else rows
    features = np.zeros((rows, 4))
    if features_nan:
        features[1, 2] = np.nan
    n = max(length, 0)
    return {
        "features": features,
        "actions": np.zeros((n, 2)),
        "rewards": np.zeros(n),
        "lengths": np.array([length]),
        "fell": np.array([False]),
        "states": np.zeros((rows, 5)),
    }


DATA_CASES = [
    ("nan-features", _episode(features_nan=True), "holds a non-finite value in features"),
    ("negative-length", _episode(length=-2, rows=1), "has an episode length -2"),
    ("lying-length", _episode(length=3, rows=9), "has 9 rows of features"),
    ("truncated", None, "is unreadable (BadZipFile"),
]


@pytest.mark.parametrize(("name", "arrays", "says"), DATA_CASES, ids=[c[0] for c in DATA_CASES])
def test_episode_files_are_checked_before_the_fit(forked_cli, tmp_path, name, arrays, says):
    """`--data DIR --no-collect` on a lying episode file: one line naming the file and what is
    wrong, exit 2, no weights written."""
    import numpy as np

    data, cwd = tmp_path / "data", tmp_path / "cwd"
    (data / "episodes").mkdir(parents=True)
    cwd.mkdir()
    path = data / "episodes" / "s0-e00000.npz"
    if arrays is None:
        np.savez(path, **_episode())
        path.write_bytes(path.read_bytes()[:200])  # cut short
    else:
        np.savez(path, **arrays)
    argv = [*shlex.split(F), "--data", str(data), "--no-collect"]
    line = refused(forked_cli(argv, cwd), cwd, "s0-e00000.npz", says)
    assert "delete this one to go on" in line
