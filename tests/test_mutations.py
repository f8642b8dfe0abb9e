"""bench/mutations.py's named mutations still apply to the code as it is (each one's text is
in its file exactly once, and the mutated file still compiles), and every test named to
catch one exists: a mutation check that silently stops applying would report nothing.
The mutations themselves run in `make bench` (`python -m bench.mutations`, about two
minutes), with the verdicts in docs/benchmarks.md section 8."""
from __future__ import annotations

import ast

import pytest

from bench.mutations import BEGIN, END, MUTATIONS, render, write_section
from tests.conftest import ROOT

pytestmark = pytest.mark.core


def test_the_mutations_have_distinct_names_and_a_dozen_or_more_rules():
    names = [m.name for m in MUTATIONS]
    assert len(names) == len(set(names)) >= 12
    assert len({m.path for m in MUTATIONS}) >= 6  # not one file's rules only


@pytest.mark.parametrize("m", MUTATIONS, ids=lambda m: m.name)
def test_each_mutation_applies_once_and_compiles(m):
    text = (ROOT / m.path).read_text()
    assert text.count(m.old) == 1, f"{m.name}: its text is in {m.path} {text.count(m.old)} times"
    mutated = text.replace(m.old, m.new)
    assert mutated != text
    compile(mutated, m.path, "exec")


@pytest.mark.parametrize("m", MUTATIONS, ids=lambda m: m.name)
def test_each_mutations_guarding_tests_exist(m):
    assert m.tests
    for t in m.tests:
        path, _, name = t.partition("::")
        assert (ROOT / path).is_file(), t
        if name:
            tree = ast.parse((ROOT / path).read_text())
            assert name.split("[")[0] in {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}, t


def test_the_section_replaces_its_earlier_self_and_keeps_the_rest(tmp_path):
    res = {"rows": [{"name": "m", "what": "w", "path": "p.py", "verdict": "caught", "failed": ["tests/t.py::x"],
                     "seconds": 1.0}], "baseline": {"seconds": 2.0}, "created": "now", "commit": "abc"}
    doc = tmp_path / "b.md"
    doc.write_text("# benches\n\n## 7. other\n\ntext\n")
    write_section(render(res), doc)
    once = doc.read_text()
    assert once.startswith("# benches\n\n## 7. other\n\ntext\n") and once.count(BEGIN) == once.count(END) == 1
    assert "1 of 1 named mutations caught" in once and "| `m` | w | `p.py` | caught | `t.py::x` | 1.0 |" in once
    write_section(render({**res, "created": "later"}), doc)
    twice = doc.read_text()
    assert twice.count(BEGIN) == 1 and "later" in twice and "now," not in twice
