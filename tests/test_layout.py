"""The layout's one dependency rule: imports only point down the floors of the house.

    userfile  ->  bus_schema, sim   ->  learning  ->  services  ->  robograft  ->  experiments  ->  bench

(README, "Layout"): `userfile` (refusing unknown keys in a user's files) is the ground floor. Every import of every module is read from its source, lazy ones inside
functions included, so an arrow upwards cannot hide in a function body.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
ALLOWED = {
    "userfile": set(),
    "bus_schema": {"userfile"},
    "sim": {"userfile"},
    "learning": {"userfile", "bus_schema"},
    "services": {"userfile", "bus_schema", "sim", "learning"},
    "robograft": {"userfile", "bus_schema", "sim", "learning", "services"},
    "experiments": {"userfile", "bus_schema", "sim", "learning", "services", "robograft"},
    "bench": {"userfile", "bus_schema", "sim", "learning", "services", "robograft", "experiments"},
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


def spelled_keys(path: Path) -> list[tuple[int, str]]:
    """String literals (not docstrings) and f-strings of `path` that begin a bus key, `rg/...`."""
    tree = ast.parse(path.read_text(), str(path))
    docs = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
    out = []
    for n in ast.walk(tree):
        if isinstance(n, ast.JoinedStr):
            first = n.values[0] if n.values else None
            if isinstance(first, ast.Constant) and isinstance(first.value, str) and first.value.startswith("rg/"):
                out.append((n.lineno, first.value))
        elif isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs \
                and n.value.startswith("rg/"):
            out.append((n.lineno, n.value))
    return out


def test_keys_are_built_by_bus_schema_only():
    """Every key, data and control plane alike, comes from bus_schema's builders: no other
    package spells one (its parts would drift from the one parser)."""
    wrong = {}
    for package in sorted(set(ALLOWED) - {"bus_schema"}):
        for path in sorted((ROOT / package).rglob("*.py")):
            if hits := spelled_keys(path):
                wrong[str(path.relative_to(ROOT))] = hits
    assert not wrong, f"keys spelled outside bus_schema: {wrong}"
    # the check sees what it looks for
    probe = ROOT / "tests" / "plain_client.py"
    assert spelled_keys(probe), "plain_client.py spells its keys by hand (it has none of our code): the check must see them"


def test_every_floor_is_installed_and_copied_into_the_image():
    """A new floor (userfile) must be in pyproject's packages and in the Dockerfile's COPYs, or
    an installed robograft or a container cannot import it."""
    import re
    import tomllib
    packages = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    copied = set(re.findall(r"^COPY (\w+) \1$", (ROOT / "Dockerfile").read_text(), re.M))
    assert set(ALLOWED) <= packages and set(ALLOWED) <= copied, (set(ALLOWED) - packages, set(ALLOWED) - copied)


# ---- no import circles ---------------------------------------------------------------------
def project_modules() -> dict[str, Path]:
    """Every module of the project's packages, by dotted name (a package by its __init__)."""
    out = {}
    for package in ALLOWED:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the project's modules it imports, at module level or inside a function
    (`from pkg import name` counts as the module pkg.name where that is one, else pkg)."""
    def known(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for mod, path in modules.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                edges |= {known(a.name) for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([node.module] if node.module else []))
                edges |= {known(f"{base}.{a.name}") for a in node.names}
        graph[mod] = edges - {None, mod}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of `graph` as [a, b, ..., a], or None (depth-first, three colours)."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == "open":
                return stack[stack.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = "done"
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_circles():
    """No module imports, even inside a function, one that imports it back (directly or round
    a longer circle): a circle hidden behind a lazy import is a knot no move can untie."""
    graph = import_graph(project_modules())
    # the graph sees module-level, function-local and `from package import module` imports
    assert "robograft.hosts" in graph["robograft.launcher"]
    assert "robograft.launcher" in graph["robograft.errors"]  # check_stack's, inside the function
    assert "experiments.ch3.lfd_kit" in graph["experiments.beyond.volume"]
    cycle = find_cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_the_circle_finder_finds_circles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"a", "c"}}) is None
    assert find_cycle({"x": {"x"}}) == ["x", "x"]


# ---- inside experiments/: the procedures by chapter, the studies apart ---------------------------
EXPERIMENT_FLOORS = ("common", "ch3", "ch4", "ch5", "beyond", None)
"""experiments/'s own floors, lowest first (None: select and reproduce, on top): a module imports
its own floor and the ones below; a later chapter may build on an earlier one."""
STUDIES_IN_A_METHOD = {
    ("experiments.ch3.lfd", "experiments.beyond.volume"):
        ("experiments/ch3/lfd_kit.py", "written by `robograft lfd --thesis-volume`"),
    ("experiments.ch5.migrate", "experiments.beyond.adapt_wide"):
        ("experiments/ch5/chapter5_report.py", "explores and runs through (`--wide`)"),
    ("experiments.ch5.migrate", "experiments.beyond.envelope"):
        ("experiments/ch5/chapter5_report.py", "the input envelope of"),
}
"""The only studies a chapter's procedure imports, each part of its method: lfd --thesis-volume
writes table 3.1b of chapter3.md; migrate --wide and its enveloped controllers are chapter 5's.
Each is said in that report: (the file that writes it, the words it writes)."""


def experiment_floor(module: str) -> int:
    part = module.split(".")[1] if module.count(".") else None
    return EXPERIMENT_FLOORS.index(part if part in EXPERIMENT_FLOORS else None)


def floor_violations(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    return sorted((m, n) for m, ns in graph.items() if m.startswith("experiments.") for n in ns
                  if n.startswith("experiments.") and experiment_floor(n) > experiment_floor(m))


def test_a_procedure_imports_no_study_unless_its_method_and_its_report_say_so():
    graph = import_graph(project_modules())
    assert "experiments.ch4.adapt" in graph["experiments.beyond.adapt_memory"]  # the graph sees experiments/
    wrong = [v for v in floor_violations(graph) if v not in STUDIES_IN_A_METHOD]
    assert not wrong, "imports up experiments/' floors (common < ch3 < ch4 < ch5 < beyond < select, reproduce): " \
        + ", ".join(f"{a} -> {b}" for a, b in wrong)
    for (proc, study), (report, words) in STUDIES_IN_A_METHOD.items():
        assert study in graph[proc], f"{proc} no longer imports {study}: drop it from STUDIES_IN_A_METHOD"
        assert words in (ROOT / report).read_text(), f"{report} no longer says {proc} uses {study} ({words!r})"


def test_the_floor_check_sees_a_procedure_importing_a_study_or_the_top():
    assert floor_violations({"experiments.ch4.adapt": {"experiments.beyond.adapt_memory"}})
    assert floor_violations({"experiments.common.tables": {"experiments.select"}})
    assert not floor_violations({"experiments.ch5.migrate": {"experiments.ch4.adapt", "experiments.common"}})
