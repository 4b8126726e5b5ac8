"""Every `rwm-lab X --help` reads as written (no argparse escape such as '95%%' leaks out),
names only real scenes as scenes, and the experiment's printed tables explain every row."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

from rwm_lab.cli import BENCH_SCENES, BENCH_UNTRAINED, COMMANDS, TRAINERS
from rwm_lab.config.scene import PROJECT_DIR, available_scenes

HELPS = [[], *([c] for c in COMMANDS), ["train"], *(["train", t] for t in TRAINERS)]


@pytest.fixture(scope="module")
def helps():
    env = {**os.environ, "RERUN_ANALYTICS": "0", "COLUMNS": "100"}

    def run(args):
        cmd = [sys.executable, "-m", "rwm_lab.cli", *args, "--help"]
        return subprocess.run(
            cmd, check=False, capture_output=True, text=True, timeout=180, env=env
        )

    with ThreadPoolExecutor(max_workers=3) as pool:
        return dict(zip(map(" ".join, HELPS), pool.map(run, HELPS), strict=True))


@pytest.mark.parametrize("command", [" ".join(h) for h in HELPS])
def test_help_reads_as_written(command, helps):
    p = helps[command]
    assert p.returncode == 0, p.stderr
    assert "%%" not in p.stdout and "(computed)" not in p.stdout, p.stdout
    assert "usage: rwm-lab" in p.stdout


def test_help_says_95_percent(helps):
    for command in ("experiment", "sweep"):
        assert "95% intervals" in " ".join(helps[command].stdout.split())


def test_bench_help_names_real_scenes(helps):
    text = " ".join(helps["bench"].stdout.split()).replace("- ", "-")  # argparse's wrap
    assert set(BENCH_SCENES) <= set(available_scenes())
    assert f"(default {','.join(BENCH_SCENES)})" in text
    assert f"also '{BENCH_UNTRAINED}', not a scene" in text
    assert BENCH_UNTRAINED not in available_scenes()


def test_every_experiment_row_has_a_plain_name():
    """Each row of the point-mass table (`first8_washout`, the two-state `F`, ...) has a line
    in the legend printed under it, for every committed summary."""
    from rwm_lab.studies.aftereffect import ROWS, _row_label, format_legend, format_table

    summaries = sorted((PROJECT_DIR / "docs" / "figures").glob("pointmass-*-summary.json"))
    assert summaries
    headers = {"metric", "two-state fit", "savings", "retention"}
    for path in summaries:
        summary = json.loads(path.read_text())
        legend = format_legend(summary)
        for line in format_table(summary).splitlines():
            label = _row_label(line)
            if label.split()[0] in headers or label.startswith("two-state fit"):
                continue
            assert label in ROWS, f"{path.name}: row {label!r} has no plain name"
            assert re.search(rf"^  {re.escape(label)} +\S", legend, re.MULTILINE), label
    assert "first8_washout" in ROWS and "world model" in ROWS["F"]


def test_step_protocol_prints_what_its_columns_are():
    from rwm_lab.studies.protocol import PROTOCOL_LEGEND

    for column in ("(n)", "reward", "control error", "OFF/none", "half-rec.", "s/1k steps"):
        assert column in PROTOCOL_LEGEND


def test_a_long_condition_label_keeps_its_own_column():
    from rwm_lab.studies.aftereffect import format_table

    path = PROJECT_DIR / "docs" / "figures" / "pointmass-aftereffect-summary.json"
    summary = json.loads(path.read_text())
    summary = {
        ("rwm-adam-1e-3[hidden=[64,64]]" if k == "rwm" else k): v for k, v in summary.items()
    }
    lines = format_table(summary).splitlines()
    assert lines[0].split() == ["metric", *summary]
    assert len(lines[1].split()) == 1 + len(summary)  # baseline_mean and one value each
