"""The numbers the documents quote are the lab's: every marked number in docs/lesson.md,
docs/results.md and the README has a value in docs/figures/doc-numbers.json and shows it, no
result is typed by hand outside a marker in the lesson or results.md's point-mass sections, and a
fresh seed-0 run of the point-mass experiments (`scripts/doc_numbers.py`'s own) gives the
quoted numbers.

Tolerance (stated in the lesson's "Where the numbers come from" too): a fresh number may differ
from the quoted one by one unit of its last printed digit (0.1 for "+22.1", 1 point for "26%",
one reach for a count) or by 2% of its size, whichever is larger. On the machine that wrote the
documents the run is deterministic and the numbers agree exactly; the margin is for another
CPU's floating point. The evaluation seeds and the panel's demo time are checked against the
json only (the first is `scripts/doc_numbers.py`'s full run, the second a browser benchmark).
"""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("doc_numbers", ROOT / "scripts" / "doc_numbers.py")
dn = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(dn)

LESSON = ROOT / "docs" / "lesson.md"
RESULTS = ROOT / "docs" / "results.md"
POINT_MASS_SECTIONS = ("## The classroom after-effect (point mass)", "## Motor-learning measures")

# A result typed by hand: a decimal, a percentage, degrees or seconds. Scene settings the text
# names (the 45-degree rotation, the zoom) are not results.
RESULT = re.compile(
    r"(?<![\w.])[+-]?\d+(?:\.\d+)?(?:-\d+(?:\.\d+)?)?(?:\s?%|\s?deg(?:rees)?\b|\s?s\b)"
    r"|(?<![\w.])[+-]?\d+\.\d+"
)
SETTINGS = {
    *("45 deg", "45 degrees", "45-degree", "0.8 s", "1.6 s", "10 ms"),  # the schedule
    *("0.5", "1.5"),  # pointmass-gains' gains
    *("10%", "70%"),  # the classroom's targets
    *("2%", "95%", "100%", "125-150%"),  # a tolerance, an interval, a bound, the page's zoom
}


def _values() -> dict:
    return json.loads(dn.NUMBERS.read_text())["values"]


def _point_mass_sections(text: str) -> str:
    out = []
    for title in POINT_MASS_SECTIONS:
        start = text.index(title)
        end = text.find("\n## ", start + 1)
        out.append(text[start : end if end > 0 else None])
    return "\n".join(out)


def _unmarked(text: str) -> str:
    """The prose a reader sees as typed: markers, tables, code and links removed."""
    text = dn.TABLE.sub("", text)
    text = dn.MARKER.sub("", text)
    text = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    text = re.sub(r"`[^`]*`", "", text)
    text = re.sub(r"\]\([^)]*\)", "]", text)
    return text


def _unit(shown: str, spec: str) -> float:
    """One unit of the last printed digit, in the value's own units ('%' formats: of the ratio)."""
    m = re.search(r"\.(\d+)", shown)
    unit = 10.0 ** -len(m.group(1)) if m else 1.0
    if spec.endswith("e"):  # 4.1e-04: a unit of the mantissa's last digit, times the exponent
        unit *= 10.0 ** int(shown.split("e")[1])
    return unit / 100 if spec.endswith("%") else unit


def _number(shown: str, spec: str) -> float | None:
    if shown == "never":
        return None
    v = float(shown.replace("%", "").replace("+", "").replace(",", ""))
    return v / 100 if spec.endswith("%") else v


def test_every_marked_number_has_a_value_and_shows_it():
    values = _values()
    seen = 0
    for path in dn.DOCUMENTS:
        for key, spec, shown in dn.markers(path.read_text()):
            assert key in values, f"{path.name}: {key!r} has no value in doc-numbers.json"
            assert shown == dn.fmt(values[key], spec), (
                f"{path.name}: {key} shows {shown!r}, doc-numbers.json gives "
                f"{dn.fmt(values[key], spec)!r}: run scripts/doc_numbers.py --write"
            )
            seen += 1
    assert seen >= 40  # the lesson and the point-mass sections quote dozens
    assert dn.stale(values) == []  # generated tables too


def test_the_lesson_and_the_point_mass_results_type_no_result_by_hand():
    for name, text in (
        ("lesson.md", LESSON.read_text()),
        ("results.md", _point_mass_sections(RESULTS.read_text())),
    ):
        typed = [m.group(0) for m in RESULT.finditer(_unmarked(text))]
        typed = [t for t in typed if t.strip() not in SETTINGS]
        assert not typed, f"{name}: numbers typed by hand (wrap them in a marker): {typed}"


def test_a_hand_typed_or_stale_number_is_caught(tmp_path):
    values = _values()
    key = "aftereffect.rwm.first_washout"
    doc = tmp_path / "doc.md"
    doc.write_text(f"after-effect <!--n:{key}:+.1f-->+99.9<!--/n--> deg, and 12.5 by hand")
    assert dn.stale(values, (doc,)) and "+99.9" in dn.stale(values, (doc,))[0]
    doc.write_text("<!--n:no.such.key:.1f-->1.0<!--/n-->")
    assert "no.such.key" in dn.stale(values, (doc,))[0]
    assert RESULT.findall(_unmarked("and 12.5 by hand, 97% kept, 30-60 s")) == [
        "12.5",
        "97%",
        "30-60 s",
    ]


@pytest.mark.slow
def test_a_fresh_run_gives_the_documents_numbers():
    """scripts/doc_numbers.py's seed-0 experiments, run afresh (nothing written)."""
    fresh = dn.run_seed0(None, n_boot=0, log=lambda *_: None)
    fresh.update(dn.human_values())
    values = _values()
    compared = 0
    for path in dn.DOCUMENTS:
        for key, spec, shown in dn.markers(path.read_text()):
            if key not in fresh:
                continue  # evaluation seeds, the uncapped comparison, the panel's timing
            quoted, now = _number(shown, spec), fresh[key]
            assert (quoted is None) == (now is None), f"{path.name}: {key} {shown} vs {now}"
            if quoted is not None:
                tol = max(_unit(shown, spec), 0.02 * abs(quoted))
                assert abs(now - quoted) <= tol + 1e-9, f"{path.name}: {key} {shown} vs {now:.4f}"
            compared += 1
    assert compared >= 30
    for key, now in fresh.items():  # the json the documents were written from is this run's
        if key.endswith(".bootstrap"):
            continue  # the fresh run skips the intervals' resamples
        if key in values and now is not None and values[key] is not None:
            assert abs(now - values[key]) <= max(0.02 * abs(values[key]), 0.05), key
