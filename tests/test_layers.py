"""The package's layers, read from the source: every import (at module level or inside a
function) points down the layers, and no set of modules imports itself in a circle."""

from __future__ import annotations

import ast
from pathlib import Path

import rwm_lab

PACKAGE = Path(rwm_lab.__file__).parent
LAYERS = {
    "config": 0, "core": 1, "envs": 2, "agents": 3, "sim": 4, "sinks": 5,
    "panel": 6, "training": 6, "studies": 7, "cli": 8,
}  # fmt: skip
"""Layer of each top-level part of rwm_lab; the same number means siblings that may not meet."""


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """rwm_lab modules imported anywhere in the file (from X import name: X.name if a module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("rwm_lab")}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("rwm_lab"):
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found.add(sub if sub in MODULES else node.module)
    return found


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _part(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_every_module_has_a_layer():
    unknown = {_part(m) for m in MODULES} - set(LAYERS) - {None}
    assert not unknown, f"modules outside the layers: {unknown}"


def test_imports_point_down_the_layers():
    bad = []
    for module, path in MODULES.items():
        src = _part(module)
        for target in _imports(path):
            dst = _part(target)
            if src is None or dst is None or src == dst:
                continue
            if not LAYERS[dst] < LAYERS[src]:
                bad.append(f"{module} imports {target}")
    assert not bad, "imports running up or across the layers:\n" + "\n".join(sorted(bad))


def test_no_import_circle():
    graph = {m: {t for t in _imports(p) if t in MODULES and t != m} for m, p in MODULES.items()}
    graph = {m: {t for t in ts if not m.startswith(t + ".")} for m, ts in graph.items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for t in graph[m]:
            if state.get(t) == 1:
                cycles.append(" -> ".join(stack[stack.index(t) :] + [t]))
            elif t not in state:
                visit(t, [*stack, t])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])
    assert not cycles, "import circles:\n" + "\n".join(cycles)


def test_only_run_steps_a_session():
    """One loop: outside `rwm_lab/sim/run.py` nothing calls `<session>.step()` itself."""
    offenders = []
    files = [*MODULES.values(), *(PACKAGE.parent / "scripts").glob("*.py")]
    for path in files:
        if path == PACKAGE / "sim" / "run.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "step"
                and not node.args
            ):
                receiver = ast.unparse(node.func.value)
                if "session" in receiver.lower() or receiver in ("s", "sess"):
                    offenders.append(f"{path.name}:{node.lineno} {receiver}.step()")
    assert not offenders, "sessions stepped outside run():\n" + "\n".join(offenders)


MAX_FILE_LINES, MAX_FUNCTION_LINES = 500, 80


def test_no_module_or_function_outgrows_its_reader():
    """No module of the package over 500 lines, no function over 80 (docs/architecture.md)."""
    long_files, long_functions = [], []
    for path in MODULES.values():
        text = path.read_text()
        if text.count("\n") > MAX_FILE_LINES:
            long_files.append(f"{path.relative_to(PACKAGE.parent)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long_functions.append(f"{path.name}:{node.lineno} {node.name}: {n} lines")
    assert not long_files and not long_functions, "\n".join(long_files + long_functions)
