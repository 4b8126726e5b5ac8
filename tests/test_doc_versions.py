"""Every table in docs/results.md says which versions it was measured with, in a line generated
from docs/figures/versions.json (`scripts/doc_versions.py --write`), never typed."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("doc_versions", ROOT / "scripts" / "doc_versions.py")
dv = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(dv)


def _tables(text: str) -> list[tuple[int, int]]:
    """(first line, line after the last) of each Markdown table (a header row, then |---|)."""
    lines, out, k = text.splitlines(), [], 0
    while k < len(lines) - 1:
        if lines[k].startswith("|") and re.match(r"^\|\s*:?-{3}", lines[k + 1]):
            end = k
            while end < len(lines) and lines[end].startswith("|"):
                end += 1
            out.append((k, end))
            k = end
        else:
            k += 1
    return out


def test_every_table_is_followed_by_its_versions_line():
    text = dv.RESULTS.read_text()
    lines = text.splitlines()
    tables = _tables(text)
    assert len(tables) > 20
    missing = []
    for start, end in tables:
        after = [ln for ln in lines[end : end + 4] if ln.strip() and ln != "<!--/table-->"]
        if not (after and dv.MARKER.match(after[0])):
            missing.append(f"line {start + 1}: {lines[start][:60]}")
    assert not missing, "tables without a versions line under them:\n" + "\n".join(missing)


def test_every_versions_line_is_the_json_s():
    sets = dv.load()["sets"]
    text = dv.RESULTS.read_text()
    names = {m.group(1) for m in dv.MARKER.finditer(text)}
    assert names and names <= set(sets), f"unknown sets: {names - set(sets)}"
    assert dv.stale(text, sets) == []


def test_a_set_recorded_from_the_lock_names_every_package_that_sets_a_number():
    for name, entry in dv.load()["sets"].items():
        if entry.get("lock_sha256"):
            assert set(entry["packages"]) == {"Python", *dv.PACKAGES}, name
            assert "Measured with" in dv.line(entry) and entry["packages"]["torch"] in dv.line(
                entry
            )
        else:  # before the lock: what was recorded, and what was not, said so
            said = dv.line(entry)
            assert "before the lock" in said
            for n in dv.PACKAGES:
                assert n in said, (name, n)


def test_the_line_reads_as_a_person_would_read_it():
    entry = {
        "packages": {"Python": "3.11.7", "torch": "2.13.0+cpu", "mujoco": "4.0.1 or 4.1.0"},
    }
    assert dv.line(entry) == (
        "*Measured before the lock:* `Python 3.11.7 · torch 2.13.0+cpu · mujoco 4.0.1 or 4.1.0`; "
        "numpy, scipy, dm_control not recorded."
    )
    locked = {"packages": dict.fromkeys(("Python", *dv.PACKAGES), "1.0"), "lock_sha256": "ab" * 32}
    assert dv.line(locked) == (
        "*Measured with* `Python 1.0 · torch 1.0 · numpy 1.0 · scipy 1.0 · mujoco 1.0 · "
        "dm_control 1.0` (`requirements.lock` abababababab)."
    )


def test_recording_a_set_outside_the_locked_environment_is_refused(monkeypatch):
    real = dv.metadata.version
    monkeypatch.setattr(dv.metadata, "version", lambda n: "0.0" if n == "numpy" else real(n))
    try:
        dv.record()
    except SystemExit as exc:
        said = str(exc)
    else:
        raise AssertionError("recorded a set from an environment that is not the lock's")
    assert "numpy 0.0 (locked " in said and "\n" not in said
