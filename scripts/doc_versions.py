"""The versions each table in docs/results.md was measured with: a generated line under the table.

    .venv/bin/python scripts/doc_versions.py --check     # which lines differ from the json (exit 1)
    .venv/bin/python scripts/doc_versions.py --write     # rewrite every versions line from the json
    .venv/bin/python scripts/doc_versions.py --record NAME
        # this environment's versions as set NAME (refused unless it is what requirements.lock pins)
    .venv/bin/python scripts/doc_versions.py --record-before-lock
        # set `before-lock`: what the shipped checkpoints' manifests recorded before the lock

Under every table in docs/results.md stands `<!--versions:NAME-->...<!--/versions-->`, NAME a set
in docs/figures/versions.json; `--write` replaces what is between the markers with the set's
line. A table measured again with the locked set-up gets the set of the lock it ran on
(`--record lock-YYYY-MM-DD` in that environment once, then its marker names it). The packages named
are those that set a table's numbers (`PACKAGES`) and Python; the rest of the environment is
`requirements.lock` (recorded by its sha256).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import re
import sys
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VERSIONS = ROOT / "docs" / "figures" / "versions.json"
RESULTS = ROOT / "docs" / "results.md"
LOCK = ROOT / "requirements.lock"
PACKAGES = ("torch", "numpy", "scipy", "mujoco", "dm_control")
"""What sets the numbers in a table (rerun-sdk, viser and the rest draw or serve them)."""
MARKER = re.compile(r"<!--versions:([\w.\-]+)-->(.*?)<!--/versions-->", re.DOTALL)
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", re.MULTILINE)


def _canon(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def locked() -> dict[str, str]:
    """{canonical name: version} that requirements.lock pins."""
    return {_canon(n): v for n, v in PIN.findall(LOCK.read_text())}


def load() -> dict:
    return json.loads(VERSIONS.read_text()) if VERSIONS.exists() else {"sets": {}}


def line(entry: dict) -> str:
    """The text a reader sees under a table measured with `entry`."""
    pk = entry["packages"]
    named = " · ".join(f"{n} {pk[n]}" for n in ("Python", *PACKAGES) if n in pk)
    if entry.get("lock_sha256"):
        return f"*Measured with* `{named}` (`requirements.lock` {entry['lock_sha256'][:12]})."
    missing = ", ".join(n for n in PACKAGES if n not in pk)
    return f"*Measured before the lock:* `{named}`; {missing} not recorded."


def render(text: str, sets: dict) -> str:
    def one(m: re.Match) -> str:
        name = m.group(1)
        if name not in sets:
            raise KeyError(f"no versions set {name!r} (known: {', '.join(sets)})")
        return f"<!--versions:{name}-->{line(sets[name])}<!--/versions-->"

    return MARKER.sub(one, text)


def record() -> dict:
    """This environment's versions; refused where a named package differs from the lock."""
    have = {"Python": platform.python_version()}
    for n in PACKAGES:
        have[n] = metadata.version(n)
    pins = locked()
    differ = [f"{n} {have[n]} (locked {pins.get(_canon(n))})" for n in PACKAGES if pins.get(_canon(n)) != have[n]]  # fmt: skip
    if differ:
        raise SystemExit(
            f"doc_versions: this environment is not requirements.lock's: {', '.join(differ)}; "
            "accepted: an environment ./scripts/setup.sh made"
        )
    sha = hashlib.sha256(LOCK.read_bytes()).hexdigest()
    return {"packages": have, "lock_sha256": sha}


def record_before_lock() -> dict:
    """What the shipped checkpoints' manifests say of the versions in use before the lock."""
    seen: dict[str, set[str]] = {}
    for manifest in sorted((ROOT / "checkpoints").glob("*.json")):
        versions = json.loads(manifest.read_text()).get("versions") or {}
        for key, value in versions.items():
            name = {"python": "Python"}.get(key, key)
            if name in ("Python", *PACKAGES) and isinstance(value, str):
                seen.setdefault(name, set()).add(value)
    packages = {n: " or ".join(sorted(v)) for n, v in seen.items()}
    return {"packages": packages, "what": "the checkpoints' manifests (checkpoints/*.json)"}


def stale(text: str, sets: dict) -> list[str]:
    return [
        f"docs/results.md: the versions line {m.group(1)!r} differs from docs/figures/versions.json"
        for m, r in zip(MARKER.finditer(text), MARKER.finditer(render(text, sets)), strict=True)
        if m.group(0) != r.group(0)
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--check", action="store_true")
    g.add_argument("--write", action="store_true")
    g.add_argument("--record", metavar="NAME")
    g.add_argument("--record-before-lock", action="store_true")
    args = p.parse_args(argv)
    data = load()
    if args.record or args.record_before_lock:
        name = args.record or "before-lock"
        if not re.fullmatch(r"[\w.\-]+", name):
            p.error(f"set name {name!r}: accepted letters, digits, '.', '-', '_'")
        data["sets"][name] = record() if args.record else record_before_lock()
        VERSIONS.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        print(f"{VERSIONS.relative_to(ROOT)}: {name}: {line(data['sets'][name])}")
        return 0
    text = RESULTS.read_text()
    if args.write:
        RESULTS.write_text(render(text, data["sets"]))
        return 0
    problems = stale(text, data["sets"])
    print("\n".join(problems) or "docs/results.md: every versions line is the json's")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
