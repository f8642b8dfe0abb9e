"""The layout's one dependency rule: imports only point down the floors of the house.

    bus_schema, sim   ->  learning  ->  services  ->  robograft  ->  experiments  ->  bench

(README, "Layout"). Every import of every module is read from its source, lazy ones inside
functions included, so an arrow upwards cannot hide in a function body.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
ALLOWED = {
    "bus_schema": set(),
    "sim": set(),
    "learning": {"bus_schema"},
    "services": {"bus_schema", "sim", "learning"},
    "robograft": {"bus_schema", "sim", "learning", "services"},
    "experiments": {"bus_schema", "sim", "learning", "services", "robograft"},
    "bench": {"bus_schema", "sim", "learning", "services", "robograft", "experiments"},
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out & set(ALLOWED)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_point_only_down(package):
    wrong = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        up = imported_packages(path) - ALLOWED[package] - {package}
        if up:
            wrong[str(path.relative_to(ROOT))] = sorted(up)
    assert not wrong, f"{package} may import only {sorted(ALLOWED[package])}; these import upwards: {wrong}"


def test_every_procedure_command_is_declared_and_loads():
    from robograft.cli import build_parser, procedure_commands
    names = {ep.name for ep in procedure_commands()}
    assert {"demos", "lfd", "calibrate", "adapt"} <= names
    sub = next(a for a in build_parser()._actions if a.dest == "cmd")
    assert names <= set(sub.choices)
