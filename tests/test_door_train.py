"""Every trainer option is checked at the door: `rwm-lab train walker | humanoid-walk |
humanoid-walk --dagger` refuse a bad value with exit 2 and one line naming the option and what is
accepted, before any run folder, environment or network is made (each case runs in an empty
folder, the trainers' default run folders are relative to it, and it stays empty).

The cases run as real processes forked from one parent that imported the lab once
(`tests/_cli_fork.py`); a few also run as true `rwm-lab` subprocesses to show both agree.
"""

from __future__ import annotations

import shlex

import pytest
from _cli_fork import agree, case_id, forked_runner, refused

W = "train walker"
H = "train humanoid-walk"
D = "train humanoid-walk --dagger"
INT_STEPS = "an integer in [1, 1000000000]"

CASES = [
    # walker: TrainConfig
    (f"{W} --steps 0", "--steps", INT_STEPS),
    (f"{W} --steps -5", "--steps", INT_STEPS),
    (f"{W} --steps 1.5", "--steps", "is not an integer"),
    (f"{W} --steps 10000000000", "--steps", INT_STEPS),
    (f"{W} --seed-steps -1", "--seed-steps", "an integer in [0, 1000000000]"),
    (f"{W} --batch-size 0", "--batch-size", "an integer in [1, 65536]"),
    (f"{W} --batch-size abc", "--batch-size", "is not an integer"),
    (f"{W} --eval-every 0", "--eval-every", INT_STEPS),
    (f"{W} --eval-episodes 0", "--eval-episodes", "an integer in [1, 1000]"),
    (f"{W} --checkpoint-every 0", "--checkpoint-every", INT_STEPS),
    (f"{W} --seed -3", "--seed", "an integer in [0, 4294967295]"),
    (f"{W} --seed 4294967296", "--seed", "an integer in [0, 4294967295]"),
    (f"{W} --action-cost nan", "--action-cost", "a number in [0, 1000]"),
    (f"{W} --action-cost -1", "--action-cost", "a number in [0, 1000]"),
    (f"{W} --action-threshold inf", "--action-threshold", "a number in [0, 10]"),
    (f"{W} --target-return -1", "--target-return", "a number in [0, 10000]"),
    (f"{W} --target-count 0", "--target-count", "an integer in [1, 1000]"),
    (f"{W} --gain-low -1.5", "--gain-low", "a number in [-1, 1]"),
    (f"{W} --gain-low 0.5 --gain-high 0.1", "--gain-low 0.5", "--gain-low <= --gain-high"),
    # walker: TDMPC2Config
    (f"{W} --latent-dim 12", "--latent-dim", "a multiple of 8 in [8, 4096]"),
    (f"{W} --latent-dim 0", "--latent-dim", "a multiple of 8"),
    (f"{W} --hidden-dim 0", "--hidden-dim", "an integer in [1, 8192]"),
    (f"{W} --enc-dim -1", "--enc-dim", "an integer in [1, 8192]"),
    (f"{W} --num-q 1", "--num-q", "an integer in [2, 16]"),
    (f"{W} --dropout 1.5", "--dropout", "a number in [0, 0.9]"),
    (f"{W} --lr inf", "--lr", "a number > 0 and <= 1"),
    (f"{W} --lr nan", "--lr", "a number > 0 and <= 1"),
    (f"{W} --lr 0", "--lr", "a number > 0 and <= 1"),
    (f"{W} --lr -1e-3", "--lr", "a number > 0 and <= 1"),
    (f"{W} --lr 1e-320", "--lr", "below the smallest normal number"),
    (f"{W} --enc-lr-scale -1", "--enc-lr-scale", "a number in [0, 10]"),
    (f"{W} --grad-clip -1", "--grad-clip", "a number > 0 and <= 1e+06"),
    (f"{W} --grad-clip 0", "--grad-clip", "a number > 0"),
    (f"{W} --horizon 0", "--horizon", "an integer in [1, 64]"),
    (f"{W} --rho nan", "--rho", "a number in [0, 1]"),
    (f"{W} --rho 2", "--rho", "a number in [0, 1]"),
    (f"{W} --consistency-coef -1", "--consistency-coef", "a number in [0, 1e+06]"),
    (f"{W} --tau 0", "--tau", "a number > 0 and <= 1"),
    (f"{W} --episode-length 0", "--episode-length", INT_STEPS),
    (f"{W} --dtype fp16", "--dtype", "choose from 'fp32', 'bf16'"),
    (f"{W} --act relu", "--act", "choose from 'silu', 'mish'"),
    # the run folder's options, and --smoke never hides a bad value
    (f"{W} --threads 0", "--threads", "an integer in [1, 1024]"),
    (f"{W} --out ''", "--out", "accepted: a path"),
    (f"{W} --export-only --export-which worst", "--export-which", "choose from 'best'"),
    (f"{W} --smoke --batch-size 0", "--batch-size", "an integer in [1, 65536]"),
    # humanoid-walk: its TrainConfig and SACConfig
    (f"{H} --batch-size 0", "--batch-size", "an integer in [1, 65536]"),
    (f"{H} --updates-per-step 0", "--updates-per-step", "an integer in [1, 1000]"),
    (f"{H} --max-wall-s -1", "--max-wall-s", "a number in [0, 1e+07]"),
    (f"{H} --fall-height nan", "--fall-height", "a number in [0, 3]"),
    (f"{H} --pose-noise inf", "--pose-noise", "a number in [0, 3]"),
    (f"{H} --gamma 1", "--gamma", "a number in [0, 0.9999]"),
    (f"{H} --tau 0", "--tau", "a number > 0 and <= 1"),
    (f"{H} --init-alpha 0", "--init-alpha", "a number > 0"),
    (f"{H} --residual-lqr --residual-scale 0", "--residual-scale=0.0", "accepted: a number > 0"),
    (f"{H} --log-std-min 3 --log-std-max -3", "--log-std-min", "--log-std-min < --log-std-max"),
    # humanoid-walk --dagger: DaggerConfig
    (f"{D} --beta 2", "--beta", "a number in [0, 1]"),
    (f"{D} --hidden 64,0", "--hidden", "an integer in [1, 4096]"),
    (f"{D} --epochs 0", "--epochs", "an integer in [1, 10000]"),
    (f"{D} --lr inf", "--lr", "a number > 0 and <= 1"),
    (f"{D} --steps 0", "--steps", INT_STEPS),
    (f"{D} --iteration-steps 0", "--iteration-steps", INT_STEPS),
    (f"{D} --warm-start foo", "--warm-start='foo'", "accepted: 'planner', 'learner'"),
    (f"{D} --scene bogus", "unknown scene 'bogus'", "available scenes"),
    (f"{D} --scene walker-step", "--scene walker-step", "agent.kind = 'mppi'"),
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


def test_smoke_keeps_the_options_given():
    """`--smoke` sets what is not given; an option given wins (and `--steps` as before)."""
    from rwm_lab.training.walker import COMMAND

    args = COMMAND.parser().parse_args(["--smoke", "--batch-size", "4", "--latent-dim", "24"])
    train, model = COMMAND.settings(args)
    assert (train.batch_size, model.latent_dim) == (4, 24)
    assert (train.steps, model.hidden_dim) == (500, 32)  # the rest from --smoke
    args = COMMAND.parser().parse_args(["--smoke", "--steps", "7"])
    assert COMMAND.settings(args)[0].steps == 7


def test_real_rwm_lab_agrees(forked_cli, tmp_path):
    """A few cases as true `rwm-lab` subprocesses: the same exit code and output."""
    cases = [shlex.split(CASES[i][0]) for i in (0, 19, 54)]
    for forked, real in agree(cases, tmp_path):
        assert (forked.code, forked.stdout, forked.stderr) == (real.code, real.stdout, real.stderr)
        assert real.code == 2
