"""The one place the lab reads an `.rrd` file through rerun's API (rerun-sdk 0.46).

`read_rrd(path)` gives the chunks of the file's recording grouped by entity path (no leading
slash) and whether the file has its footer. Everything rerun-specific about reading is here:
which reader (`rerun.chunk.RrdReader(...).stream().to_chunks()`), how a file without its footer
shows itself (a Python warning naming "no footer"), and that a file cut in the middle of a message
reads up to its last whole message (rerun >= 0.42; 0.41 refused it). A file rerun cannot decode
raises `RrdReadError` with rerun's first line. `tests/test_rrd.py` pins each of these on a small
recording, so an upgrade that changes one fails there, not in replay.

What is read from a chunk (`entity_path`, `is_static`, `to_record_batch()` with a column per
timeline and one per component named `Archetype:field`, e.g. `Scalars:scalars`) is the chunk's
own API; `sinks/readback.py` reads it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

__all__ = ["MAGIC", "RrdContents", "RrdReadError", "read_rrd"]

MAGIC = b"RRF2"
"""The first four bytes of every rerun recording file."""
_NO_FOOTER = "no footer"
"""What rerun's warning says of a file without its footer (a run killed before `close`)."""


class RrdReadError(ValueError):
    """rerun could not decode the file; the message is rerun's first line."""


@dataclass
class RrdContents:
    entities: dict[str, list]
    """Entity path without its leading slash -> its chunks, in file order."""
    footer: bool
    """False when the file ends without its footer: it holds what was written until then."""


def read_rrd(path: Path) -> RrdContents:
    """The chunks of the first recording in `path` (a file that starts with `MAGIC`)."""
    from rerun.chunk import RrdReader

    try:
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            chunks = RrdReader(str(path)).stream().to_chunks()
    except Exception as exc:  # noqa: BLE001 - rerun raises its own types for a damaged file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        first = first.split(": ", 1)[-1] if first.startswith("Failed to read RRD file") else first
        raise RrdReadError(first) from None
    footer = not any(_NO_FOOTER in str(w.message) for w in seen)
    entities: dict[str, list] = {}
    for c in chunks:
        entities.setdefault(str(c.entity_path).strip("/"), []).append(c)
    return RrdContents(entities, footer)
