"""`robograft fairscore`'s bookkeeping without episodes: retention over the same episodes, and
--rows, which re-measures some rows and carries the rest from the earlier run of the same
episodes, saying so."""
import pytest

from experiments.beyond import fairscore as fs
from experiments.common.evaluate import Row


def _eps(tasks, wins):
    return [{"scenario": t[0]["name"], "index": t[1], "outcome": "success" if w else "crash", "crash_with": "obstacle",
             "time_s": 1.0, "ticks": 10} for t, w in zip(tasks, wins)]


@pytest.fixture
def fake(monkeypatch):
    """Rows of fixed outcomes by row: which of 10 episodes succeed."""
    wins = {"source": [1] * 5 + [0] * 5, "matched": [1] * 8 + [0] * 2, "modelled": [1, 0] * 5, "validated": [1] * 6 + [0] * 4}
    runs = []
    rows = lambda target, controller: [  # noqa: E731
        ("source", Row("pioneer", controller)), ("source, target's footprint", Row("pioneer", controller, footprint_of="nao")),
        ("target, modelled parts", Row("nao", controller, "geometric")),
        ("target, validated configuration", Row("nao", controller, "geometric-hold"))]
    key = {"pioneer": "source", "nao": "modelled"}

    def run_row(row, tasks, jobs=1, desc=None):
        which = "matched" if row.footprint_of else ("validated" if row.adapter == "geometric-hold" else key[row.robot])
        runs.append((row.controller, which))
        return _eps(tasks, fake.wins[which])
    monkeypatch.setattr(fs, "rows_for", rows)
    monkeypatch.setattr(fs, "run_row", run_row)
    monkeypatch.setattr(fs, "plan", lambda s, i, limit=None: [({"name": f"s{k}"}, 0) for k in range(10)])
    monkeypatch.setattr(fs, "CONTROLLERS", ("defined",))
    fake.wins, fake.runs = wins, runs
    return fake


def test_rows_re_measures_only_those_and_carries_the_rest(fake):
    first = fs.measure("nao", "combined_report", [0], jobs=1)
    d = first["controllers"]["defined"]
    assert d["target, validated configuration"]["retention"] == {"source_successes": 8, "kept": 6, "retention": 0.75}
    assert len(fake.runs) == 4
    fake.runs.clear()
    fake.wins["validated"] = [1] * 8 + [0] * 2
    only = {("defined", "source, target's footprint"), ("defined", "target, validated configuration")}
    again = fs.measure("nao", "combined_report", [0], jobs=1, earlier=first, only=only)
    assert sorted(w for _, w in fake.runs) == ["matched", "validated"]
    a = again["controllers"]["defined"]
    assert a["source"]["carried"] and a["target, modelled parts"]["carried"]
    assert a["target, modelled parts"]["retention"] == d["target, modelled parts"]["retention"]
    assert a["target, validated configuration"]["successes"] == 8 and not a["target, validated configuration"].get("carried")
    assert a["target, validated configuration"]["retention"]["retention"] == 1.0
    # retention needs the matched row's episodes: from the earlier run's outcomes, when carried
    fake.runs.clear()
    third = fs.measure("nao", "combined_report", [0], jobs=1, earlier=again, only={("defined", "target, validated configuration")})
    assert fake.runs == [("defined", "validated")]
    assert third["controllers"]["defined"]["target, validated configuration"]["retention"]["retention"] == 1.0


def test_rows_refuses_what_it_cannot_carry(fake):
    first = fs.measure("nao", "combined_report", [0], jobs=1)
    with pytest.raises(ValueError, match="none to keep"):
        fs.measure("nao", "combined_report", [0], jobs=1, only={("defined", "source")})
    other = {**first, "indices": [0, 1]}
    with pytest.raises(ValueError, match="other episodes"):
        fs.measure("nao", "combined_report", [0], jobs=1, earlier=other, only={("defined", "source")})
    stale = {**first, "controllers": {"defined": {**first["controllers"]["defined"],
                                                  "source": {**first["controllers"]["defined"]["source"], "spec": {}}}}}
    with pytest.raises(ValueError, match="measure it too"):
        fs.measure("nao", "combined_report", [0], jobs=1, earlier=stale, only={("defined", "target, modelled parts")})
    old = {**first, "controllers": {"defined": {k: {kk: vv for kk, vv in v.items() if kk != "outcomes"}
                                                for k, v in first["controllers"]["defined"].items()}}}
    with pytest.raises(ValueError, match="footprint-matched"):
        fs.measure("nao", "combined_report", [0], jobs=1, earlier=old, only={("defined", "target, validated configuration")})


def test_the_page_says_how_close_each_call_was(fake, tmp_path):
    res = fs.measure("nao", "combined_report", [0], jobs=1)
    res["calls"] = {"defined": {"configuration": {
        "what": "adapter + mapper (robograft defaults)", "chosen": "a + m", "runner_up": "b + m", "separated": False,
        "counts": {"a + m": {"successes": 74, "episodes": 100, "ci95": [0.6463, 0.816]},
                   "b + m": {"successes": 59, "episodes": 100, "ci95": [0.492, 0.6813]}}}}}
    fs.write_doc(res, tmp_path / "page.md")
    md = (tmp_path / "page.md").read_text()
    assert ("How close the call was, adapter + mapper (robograft defaults), on validation episodes: chosen a + m 74/100 "
            "[64.6 %, 81.6 %]; b + m 59/100 [49.2 %, 68.1 %] (the runner-up last): the 95 % intervals overlap") in md
    res["calls"]["defined"]["configuration"]["separated"] = True
    fs.write_doc(res, tmp_path / "page.md")
    assert "the 95 % intervals separate." in (tmp_path / "page.md").read_text()
