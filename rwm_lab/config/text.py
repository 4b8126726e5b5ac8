"""Text from files and users made safe to print on a terminal.

A scene's description (or a path, or a value quoted in an error) may hold terminal escape
sequences - colours, cursor moves, a cleared screen, a window title, a hyperlink - and other
control characters that a terminal obeys instead of showing. `printable` removes them: whole
escape sequences (CSI, OSC, DCS/APC/PM/SOS strings and two-character escapes), then every
other C0 and C1 control character and DEL, and the Unicode bidirectional overrides that can
make a line read other than it is (`visible`: shown as escapes instead). Tabs become spaces;
line breaks are kept only when asked.
"""

from __future__ import annotations

import re

_SEQUENCES = re.compile(
    r"""
    \x1b\[[0-?]*[ -/]*[@-~]                       # CSI: ESC [ params intermediates final
    | \x9b[0-?]*[ -/]*[@-~]                       # CSI, the 8-bit introducer
    | (?:\x1b[\]PX^_]|[\x90\x98\x9d\x9e\x9f])     # OSC, DCS, SOS, PM, APC ...
      [^\x07\x1b\x9c]*(?:\x07|\x1b\\|\x9c)?       # ... up to BEL or ST (or the end)
    | \x1b[ -/]*[0-~]                             # any other escape: ESC intermediates final
    """,
    re.VERBOSE,
)
_CONTROLS = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069]")


def printable(text: str, keep_newlines: bool = False, visible: bool = False) -> str:
    """`text` without terminal escape sequences and control characters (module docstring);
    tabs become spaces, line breaks too unless `keep_newlines`. With `visible` (an error that
    quotes a path or value) each control character is shown as its escape, `\\x1b`, instead:
    the line still names the very file."""
    text = str(text)
    if visible:
        text = _CONTROLS.sub(lambda m: ascii(m[0])[1:-1], text)
    else:
        text = _CONTROLS.sub("", _SEQUENCES.sub("", text))
    text = text.replace("\t", " ")
    return text if keep_newlines else text.replace("\n", " ")
