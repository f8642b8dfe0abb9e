"""docs/reproduction.md is generated from the results files only (issue 10 item 5): regenerating
it gives the committed page; `robograft reproduce --smoke` runs the in-process stages on a
minimal budget and writes the page, its timing and every thesis item; `robograft reproduce
--quick` runs every stage into its own root."""
from __future__ import annotations

import json

from tests.conftest import ROOT

ITEMS = ["Table 3.1", "Table 3.2", "Table 3.3", "Table 3.4", "Table 4.1", "Table 4.2", "Table 4.3", "Table 5.1",
         "Table 5.2", "Table 5.3", "Table 5.4", "Figure 3.3", "Figure 3.4", "Figure 3.8", "Figure 4.2", "Figure 4.3",
         "Figure 5.2", "Figure 5.3", "Figure 5.4"]


def test_reproduction_page_is_the_results_files():
    from experiments.reproduce import build
    assert build(ROOT / "docs") == (ROOT / "docs" / "reproduction.md").read_text(), \
        "docs/reproduction.md differs from its results files: run `robograft reproduce --report-only`"


def test_benchmarks_section_7_is_its_results_files():
    """docs/benchmarks.md's section on `robograft reproduce` (full budget, then --quick's measured
    runs from docs/reproduce-quick-timing.json) is what budget_lines gives, as `make bench` and
    `robograft reproduce` write it."""
    from experiments.reproduce import budget_section, budget_lines
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    section = budget_section(text)[1]
    assert section.rstrip("\n") == "\n".join(budget_lines(ROOT / "docs")).rstrip("\n")
    assert section.startswith("## 7. ") and "## 8." not in section


def test_chapter_json_twins_match_their_reports():
    from experiments.common.tables import parse
    for n in (3, 4):
        md = (ROOT / "docs" / f"chapter{n}.md").read_text()
        assert json.loads((ROOT / "docs" / f"chapter{n}.json").read_text())["tables"] == parse(md)


def test_reproduce_smoke_runs_every_in_process_stage(tmp_path):
    from robograft.cli import main
    rc = main(["reproduce", "--smoke", "--scratch", str(tmp_path), "--recordings", str(tmp_path / "rec"),
               "--no-progress"])
    assert rc == 0
    docs = tmp_path / "docs"
    page = (docs / "reproduction.md").read_text()
    first_cells = [line.split("|")[1].strip() for line in page.splitlines() if line.startswith("| ") and "---" not in line]
    assert first_cells[1:] == ITEMS
    timing = json.loads((docs / "reproduce-timing.json").read_text())
    assert set(timing["stages"]) == {"select", "figures", "report"} and timing["total_s"] > 0
    sel = json.loads((docs / "selection.json").read_text())
    assert set(sel["report"]) >= {"pioneer | defined", "pioneer | controller-best", "nao controller-best | adapter-best"}
    for f in ("fig3.3-approach-forces.png", "fig3.4-avoid-turn.png", "fig4.2-views.png"):
        assert (docs / "figures" / f).stat().st_size > 1000
    # the shipped models were not touched by a smoke run
    assert "selected_on" in json.loads((ROOT / "models" / "controller-best.json").read_text())


def test_reproduce_quick_runs_every_stage_into_its_own_root(reproduce_quick):
    """The session's `robograft reproduce --quick` (tests/conftest.py): every stage ran, every
    results file is there and parses, the page is the one its results files give, select's
    rows went into chapters 3 and 4, and nothing was written outside its root (docs/ and
    models/ included). Stages 1 and 4 are checked further by tests/test_lfd.py and
    tests/test_migrate.py; how long it took goes to docs/benchmarks.md, not here."""
    from experiments.reproduce import SOURCES, build
    from experiments.common.tables import placeholder
    from experiments.common.tables import parse
    from tests.conftest import shipped_files
    q = reproduce_quick
    assert q.result.returncode == 0, q.result.stderr[-3000:]
    docs = q.docs
    timing = json.loads((docs / "reproduce-timing.json").read_text())
    assert timing["mode"] == "quick"
    assert list(timing["stages"]) == ["lfd", "adapt", "select", "migrate", "patch-docs", "figures", "report"]
    for name in SOURCES:
        assert json.loads((docs / name).read_text()), name
    for n in (3, 4):
        md = (docs / f"chapter{n}.md").read_text()
        assert json.loads((docs / f"chapter{n}.json").read_text())["tables"] == parse(md)
        # patch-docs filled the block lfd (table 3.4) and adapt (the migration rows) left for it
        assert placeholder("x")[1] not in md and "controller-best" in md.split("<!-- select:")[1]
    md4 = (docs / "chapter4.md").read_text()
    for t in ("Table 4.1", "Table 4.2", "Table 4.3", "Figure 4.3"):
        assert f"## {t}" in md4
    assert (q.models / "adapter-best.pt").exists() and (q.models / "adapter-best.json").exists()
    assert "Table 5.4" in (docs / "chapter5.md").read_text()
    sel = json.loads((docs / "selection.json").read_text())
    assert set(sel["report"]) >= {"pioneer | defined", "pioneer | controller-best"}
    figs = json.loads((docs / "figures.json").read_text())
    assert (figs["3.3"]["model"], figs["3.4"]["model"]) == ("approach-best", "avoid-best")
    for f in ("fig3.3-approach-forces.png", "fig3.4-avoid-turn.png", "fig4.2-views.png", "fig3.8e-anneal.png",
              "ch4-error-landscape.png", "ch4-training.png"):
        assert (docs / "figures" / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f
    page = (docs / "reproduction.md").read_text()
    first_cells = [line.split("|")[1].strip() for line in page.splitlines() if line.startswith("| ") and "---" not in line]
    assert first_cells[1:] == ITEMS
    assert build(docs) == page
    # Only under its root: every stage was given its paths (a default would land in the empty cwd).
    assert sorted(p.name for p in q.root.iterdir()) == ["calibration", "docs", "lfd", "migrate", "models", "select"]
    assert list(q.cwd.iterdir()) == []
    assert shipped_files() == q.shipped_before


def test_reproduce_from_a_stage_carries_the_earlier_stages_times_and_refuses_without_them(tmp_path):
    """`reproduce --from STAGE` resumes a run that failed or was stopped: the stages before it
    keep their outputs and the times the last run wrote after each stage; without those times
    (or at another budget) it refuses, naming the file and the stages."""
    import pytest

    from robograft.cli import main
    args = ["reproduce", "--smoke", "--scratch", str(tmp_path), "--recordings", str(tmp_path / "rec"), "--no-progress"]
    with pytest.raises(SystemExit, match="no timing of the stages before it"):
        main(args + ["--from", "figures"])
    with pytest.raises(SystemExit, match="unknown stage 'bogus'; stages: select, figures, report"):
        main(args + ["--from", "bogus"])
    assert main(args) == 0
    timing = tmp_path / "docs" / "reproduce-timing.json"
    first = json.loads(timing.read_text())
    assert first["partial"] is False and "carried" not in first
    assert main(args + ["--from", "figures"]) == 0
    again = json.loads(timing.read_text())
    assert list(again["stages"]) == ["select", "figures", "report"]
    assert again["stages"]["select"] == first["stages"]["select"]  # carried, not re-run
    assert again["carried"] == {"stages": ["select"], "from_run": first["created"],
                                "load_average_1_5_15_min": first["load_average_1_5_15_min"]}
    assert again["total_s"] == round(sum(again["stages"].values()), 1)
    # a timing file of another budget, or one that lacks a stage, is not carried
    timing.write_text(json.dumps({**first, "mode": "quick"}))
    with pytest.raises(SystemExit, match="has no smoke timing of stage"):
        main(args + ["--from", "figures"])
    timing.write_text(json.dumps({**first, "stages": {"figures": 1.0}}))
    with pytest.raises(SystemExit, match=r"has no smoke timing of stage\(s\) select"):
        main(args + ["--from", "report"])
    timing.write_text("{not json")
    with pytest.raises(SystemExit, match="no timing of the stages before it"):
        main(args + ["--from", "figures"])


def test_reproduce_timing_refuses_absurd_carried_times_and_survives_an_unwritable_file(tmp_path, capsys):
    """A carried stage time must be a finite, non-negative number; a timing file that cannot be
    written (a full disk, a directory in its place) is said, naming it, and the run's page and
    results stay written."""
    import pytest

    from robograft.cli import main
    args = ["reproduce", "--smoke", "--scratch", str(tmp_path), "--recordings", str(tmp_path / "rec"), "--no-progress"]
    assert main(args) == 0
    timing = tmp_path / "docs" / "reproduce-timing.json"
    first = json.loads(timing.read_text())
    for bad in (True, -1.0, float("nan"), float("inf"), "52"):
        timing.write_text(json.dumps({**first, "stages": {**first["stages"], "select": bad}}))
        with pytest.raises(SystemExit, match=r"has no smoke timing of stage\(s\) select"):
            main(args + ["--from", "figures"])
    timing.unlink()
    timing.mkdir()  # the file cannot be written: as on a full disk, open() fails
    (tmp_path / "docs" / "reproduction.md").unlink()
    assert main(args) == 1
    err = capsys.readouterr().err
    assert f"could not write {timing}" in err
    assert (tmp_path / "docs" / "reproduction.md").exists() and (tmp_path / "docs" / "selection.json").exists()
