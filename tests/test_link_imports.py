"""The link depends on nothing above it, and its modules import each other without a cycle.

The import graph is read from the source (every ``import`` statement, those inside functions too,
since a lazy import closes a cycle as surely at run time), so the check needs no import order luck.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINK = ROOT / "offboard" / "link"

# What the link may take from the rest of offboard, and why:
ALLOWED_ABOVE = {
    "offboard.state": "the values that cross the link (VehicleState in, setpoints out)",
    "offboard.frames": "quaternion and Euler conversions of those values (ATTITUDE, MAVSDK's attitude)",
    "offboard.connection": "the connection-string rules the CLI shares (normalize_url)",
    "offboard.signing": "MAVLink 2 signing set on the connection the link opens",
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """The offboard modules ``path`` imports (``from . import x`` of a module names the module)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("offboard"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("offboard"):
                continue
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.add(sub if (ROOT / Path(*sub.split("."))).with_suffix(".py").exists() else mod)
    out.discard(name)
    return out


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in sorted(LINK.glob("*.py"))}


def test_the_link_imports_from_above_only_the_values_it_carries():
    above = {(m, dep) for m, deps in _graph().items() for dep in deps if not dep.startswith("offboard.link")}
    unexpected = {(m, dep) for m, dep in above if dep not in ALLOWED_ABOVE}
    assert not unexpected, f"the link imports from above it: {sorted(unexpected)}"


def test_the_link_modules_import_each_other_without_a_cycle():
    graph = {m: {d for d in deps if d.startswith("offboard.link")} for m, deps in _graph().items()}
    done: set[str] = set()

    def visit(m: str, path: list[str]) -> None:
        if m in path:
            pytest.fail("import cycle: " + " -> ".join(path[path.index(m):] + [m]))
        if m in done:
            return
        for d in sorted(graph.get(m, ())):
            visit(d, path + [m])
        done.add(m)

    for m in graph:
        visit(m, [])
    assert "offboard.link.transport" in graph and graph["offboard.link.receive"]   # the walk saw the modules


def test_each_link_module_imports_on_its_own():
    """In a fresh interpreter, each module first: no import order hides a partly initialised module."""
    names = sorted(_graph())
    code = ("import importlib, subprocess, sys\n"
            "for name in sys.argv[1:]:\n"
            "    subprocess.run([sys.executable, '-c', f'import {name}'], check=True)\n")
    subprocess.run([sys.executable, "-c", code, *names], cwd=ROOT, check=True, timeout=300)
