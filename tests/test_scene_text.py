"""Scene text on a terminal: a description's escape sequences and control characters never reach
it (`config.text.printable`), an error that quotes a path shows them as escapes, and a scene
file that starts with a UTF-8 byte-order mark is read like one without."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from rwm_lab import cli
from rwm_lab.config import scene as scene_module
from rwm_lab.config.scene import load_scene
from rwm_lab.config.text import printable

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "pointmass-aftereffect.toml"
HOSTILE = (
    "reach \x1b[2J\x1b[H\x1b[31mRED\x1b[0m \x1b]0;title\x07\x1b]8;;http://x\x1b\\link"
    "\x1b]8;;\x1b\\ \x9b1mbold \x1bc\x07\x08\x7f\u202eevil\u202c\r done"
)
"""Clear screen, cursor home, colour, a window title (BEL), a hyperlink (ST), an 8-bit CSI, a
reset, bell, backspace, DEL, a right-to-left override and a carriage return."""


@pytest.mark.parametrize(
    ("text", "shown"),
    [
        (HOSTILE, "reach RED link bold evil done"),
        ("plain text, unchanged: 45° ±1 — ok", "plain text, unchanged: 45° ±1 — ok"),
        ("tab\there", "tab here"),
        ("two\nlines", "two lines"),
        ("cut \x1b]0;no end", "cut "),  # an unterminated title string is dropped to the end
        ("\x1b[38;2;255;0;0mtrue colour\x1b[m", "true colour"),
    ],
)
def test_printable_strips_escape_sequences_and_controls(text, shown) -> None:
    assert printable(text) == shown


def test_printable_keeps_line_breaks_when_asked_and_shows_escapes_when_visible() -> None:
    assert printable("a\x1b[31m\nb", keep_newlines=True) == "a\nb"
    assert printable("/tmp/x\x1b[31m.toml", visible=True) == "/tmp/x\\x1b[31m.toml"
    assert printable("a\u202eb\x9bc", visible=True) == "a\\u202eb\\x9bc"


def _scene_text(description: str) -> str:
    text = SCENE.read_text()
    line = 'description = "' + description.encode("unicode_escape").decode().replace(
        "\\x", "\\u00"
    ) + '"'  # fmt: skip
    return re.sub(r"^description = .*$", lambda m: line, text, count=1, flags=re.MULTILINE)


def test_a_description_is_loaded_without_its_escapes(tmp_path) -> None:
    path = tmp_path / "hostile.toml"
    path.write_text(_scene_text(HOSTILE))
    assert load_scene(path).description == "reach RED link bold evil done"


def test_a_byte_order_mark_is_accepted(tmp_path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + SCENE.read_bytes())
    with_bom, without = load_scene(path), load_scene(SCENE)
    assert with_bom.description == without.description and with_bom.env == without.env
    assert with_bom.controller == without.controller and with_bom.run == without.run


def test_scenes_lists_a_hostile_description_clean(tmp_path, monkeypatch, capsys) -> None:
    (tmp_path / "zz-hostile.toml").write_text(_scene_text(HOSTILE))
    monkeypatch.setattr(scene_module, "SCENES_DIR", tmp_path)
    assert cli.main(["scenes"]) == 0
    out = capsys.readouterr().out
    assert re.fullmatch(r"zz-hostile +reach RED link bold evil done\n", out), repr(out)


def test_record_with_a_bom_scene_and_an_error_quoting_a_path(tmp_path) -> None:
    scene = tmp_path / "bom.toml"
    scene.write_bytes(b"\xef\xbb\xbf" + _scene_text(HOSTILE).encode())
    out = tmp_path / "run\x1b[31m.rrd"
    cmd = [sys.executable, "-m", "rwm_lab.cli", "record", str(scene), "--steps", "3",
           "--no-progress", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "\x1b" not in proc.stdout + proc.stderr
    assert f"wrote 3 steps to {tmp_path}/run\\x1b[31m.rrd" in proc.stdout
    bad = tmp_path / "x\x1b]0;pwned\x07.toml"
    bad.write_text("not = = toml")
    cmd = [sys.executable, "-m", "rwm_lab.cli", "record", str(bad), "--steps", "3"]
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "\x1b" not in proc.stderr and "\x07" not in proc.stderr
    assert f"rwm-lab: error: {tmp_path}/x\\x1b]0;pwned\\x07.toml: not valid TOML" in proc.stderr
