"""The locked set-up: requirements.lock pins every package pyproject.toml asks for (and the test
tools) to one version with its sha256, torch as the CPU build with no CUDA wheels, the set-up
installs exactly that, and the environment the tests run in is the one the lock describes."""

from __future__ import annotations

import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)")


def _lock() -> dict[str, tuple[str, list[str]]]:
    """{canonical name: (version, [sha256, ...])} from requirements.lock."""
    out: dict[str, tuple[str, list[str]]] = {}
    name = None
    for line in LOCK.read_text().splitlines():
        m = PIN.match(line)
        if m:
            name = canonicalize_name(m.group(1))
            out[name] = (m.group(2).rstrip(" \\"), [])
        for h in re.findall(r"--hash=sha256:([0-9a-f]{64})", line):
            out[name][1].append(h)
    return out


def _requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = project["dependencies"] + project["optional-dependencies"]["test"]
    extra = [
        ln.split("#")[0].strip() for ln in (ROOT / "scripts" / "lock.in").read_text().splitlines()
    ]
    return [Requirement(r) for r in deps + [e for e in extra if e]]


def test_every_requirement_is_pinned_to_a_version_it_allows():
    lock = _lock()
    for req in _requirements():
        name = canonicalize_name(req.name)
        assert name in lock, f"{req.name} is not in requirements.lock: ./scripts/update_lock.sh"
        version = Version(lock[name][0])
        public = Version(version.public)  # torch 2.13.0+cpu satisfies torch==2.13.0
        assert req.specifier.contains(version, prereleases=True) or req.specifier.contains(
            public, prereleases=True
        ), f"requirements.lock has {name} {version}, pyproject.toml asks {req}"


def test_every_pin_has_its_hashes():
    lock = _lock()
    assert len(lock) > 50
    assert all(hashes for _, hashes in lock.values()), [n for n, (_, h) in lock.items() if not h]


def test_torch_is_the_cpu_build_and_nothing_of_cuda_is_locked():
    lock = _lock()
    assert lock["torch"][0].endswith("+cpu") and len(lock["torch"][1]) == 1
    cuda = [n for n in lock if n.startswith(("nvidia-", "triton", "cuda-"))]
    assert not cuda, f"CUDA packages in requirements.lock: {cuda}"


def test_the_set_up_installs_the_lock_and_nothing_else():
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    installs = [ln.strip() for ln in setup.splitlines() if re.search(r"\bpip install\b", ln)]
    assert installs == [
        (
            '.venv/bin/pip install --require-hashes --only-binary :all: "${torch_from[@]}" '
            "-r requirements.lock"
        ),
        ".venv/bin/pip install --no-deps --no-build-isolation -e .",
    ]
    assert "bash scripts/setup.sh" in (ROOT / ".ci" / "run").read_text()


def test_this_environment_is_the_locked_one():
    """Every locked package is installed at its locked version (a venv set up before the lock,
    or changed by hand since, fails here: ./scripts/setup.sh puts it right)."""
    if sys.version_info[:2] != (3, 11):
        pytest.skip("the lock is for Python 3.11")
    differ = []
    for name, (version, _) in _lock().items():
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            have = None
        if have != version:
            differ.append(f"{name} {have} (locked {version})")
    assert not differ, "installed differs from requirements.lock: " + ", ".join(differ)
