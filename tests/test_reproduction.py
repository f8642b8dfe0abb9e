"""docs/reproduction.md is generated from the results files only (issue 10 item 5): regenerating
it gives the committed page; `robograft reproduce --smoke` runs the in-process stages on a
minimal budget and writes the page, its timing and every thesis item."""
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


def test_chapter_json_twins_match_their_reports():
    from experiments.tables import parse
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
