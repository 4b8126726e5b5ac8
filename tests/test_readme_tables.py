"""The README's Scenes and Conditions tables list exactly what `rwm-lab` reports: every scene
`rwm-lab scenes` lists and every condition of the registry (`rwm-lab conditions`), none
missing and none extra, and the README stays short."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from rwm_lab.config.scene import PROJECT_DIR, available_scenes
from rwm_lab.sim.conditions import CONDITIONS

README = PROJECT_DIR / "README.md"


def table_names(section: str) -> list[str]:
    """The backticked names in the first column of the first table under `## section`."""
    text = README.read_text()
    match = re.search(
        rf"^## {re.escape(section)}\n(.*?)(?=^## |\Z)", text, re.MULTILINE | re.DOTALL
    )
    assert match, f"README has no '## {section}' section"
    rows = [line for line in match.group(1).splitlines() if line.startswith("|")]
    assert len(rows) > 2, f"no table under '## {section}'"
    names = []
    for row in rows[2:]:  # after the header and the |---| line
        names += re.findall(r"`([^`]+)`", row.split("|")[1])
    return names


def _cli(*args: str) -> str:
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    p = subprocess.run(
        [sys.executable, "-m", "rwm_lab.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        check=True,
    )
    return p.stdout


def _compare(listed: list[str], reported: list[str], what: str) -> None:
    missing = sorted(set(reported) - set(listed))
    extra = sorted(set(listed) - set(reported))
    twice = sorted({n for n in listed if listed.count(n) > 1})
    assert not missing and not extra and not twice, (
        f"README {what} table: missing {missing}, not reported by rwm-lab {extra}, "
        f"listed twice {twice}"
    )


def test_the_scenes_table_lists_every_scene():
    reported = [line.split()[0] for line in _cli("scenes").splitlines() if line.strip()]
    assert reported == list(available_scenes())
    _compare(table_names("Scenes"), reported, "Scenes")


def test_the_conditions_table_lists_every_condition():
    out = _cli("conditions").splitlines()
    reported = [line.split()[0] for line in out[: len(CONDITIONS)]]
    assert reported == list(CONDITIONS)
    _compare(table_names("Conditions"), reported, "Conditions")


@pytest.mark.parametrize("section", ["Scenes", "Conditions"])
def test_a_missing_row_would_fail(section, monkeypatch, tmp_path):
    """The comparison can fail: the same README with one row dropped is refused."""
    text = README.read_text()
    names = table_names(section)
    row = next(line for line in text.splitlines() if line.startswith(f"| `{names[-1]}`"))
    cut = tmp_path / "README.md"
    cut.write_text(text.replace(row + "\n", ""))
    monkeypatch.setattr(sys.modules[__name__], "README", cut)
    reported = list(available_scenes()) if section == "Scenes" else list(CONDITIONS)
    with pytest.raises(AssertionError, match=re.escape(f"missing ['{names[-1]}']")):
        _compare(table_names(section), reported, section)


def test_the_readme_stays_short():
    assert README.stat().st_size < 14_000, "README over 14 KB: move detail into docs/"
