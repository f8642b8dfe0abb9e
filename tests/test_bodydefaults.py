"""What `up BODY` runs by default: the rule that chooses it, what is saved, and that up/eval run it."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.beyond.bodydefaults import choose, save

ROOT = Path(__file__).resolve().parent.parent


def test_the_most_successes_win_and_the_call_says_how_close_it_was():
    c = choose({("geometric", "modelled"): (40, 200), ("a", "m"): (150, 200), ("b", "modelled"): (120, 200)})
    assert c["chosen"] == ("a", "m") and c["runner_up"] == ("b", "modelled")
    assert c["rate"] == 0.75 and c["runner_up_rate"] == 0.6
    assert c["separated"] is True  # [0.69, 0.80] against [0.53, 0.67]
    close = choose({("x", "y"): (100, 200), ("z", "w"): (104, 200)})
    assert close["chosen"] == ("z", "w") and close["separated"] is False


def test_a_tie_goes_to_the_first_listed_the_simpler_parts():
    c = choose({("geometric", "modelled"): (50, 100), ("learned", "learned"): (100, 200)})
    assert c["chosen"] == ("geometric", "modelled") and c["separated"] is False
    one = choose({("only", "one"): (3, 10)})
    assert one["chosen"] == ("only", "one") and one["rate"] == 0.3 and "runner_up" not in one


def test_rates_are_compared_not_counts():
    # fewer successes of fewer episodes can be the higher rate
    assert choose({("a", "a"): (90, 200), ("b", "b"): (60, 100)})["chosen"] == ("b", "b")


@pytest.mark.parametrize("bad", [{}, {("a", "a"): (5, 0)}, {("a", "a"): (11, 10)}, {("a", "a"): (-1, 10)},
                                 {("a", "a"): (1.5, 10)}])
def test_counts_that_are_no_counts_are_refused(bad):
    with pytest.raises(ValueError):
        choose(bad)


def _result(tmp_path, chosen):
    cands = [{"adapter": a, "mapper": m, "successes": k, "episodes": 200, "rate": k / 200, "ci95": [0.1, 0.9],
              "per_controller": {"defined": {"successes": k, "episodes": 200}}} for (a, m), k in chosen]
    counts = {(c["adapter"], c["mapper"]): (c["successes"], c["episodes"]) for c in cands}
    ch = choose(counts)
    return {"body": "nao", "scenarios": "combined_val", "indices": [0, 1, 2, 3, 4], "controllers": ["defined"],
            "candidates": cands, "choice": {**ch, "chosen": list(ch["chosen"]), "runner_up": list(ch.get("runner_up") or [])}}


def test_the_choice_is_saved_per_body_with_what_chose_it(tmp_path):
    res = _result(tmp_path, [(("geometric", "modelled"), 90), (("models/adapter-wide", "models/mapper-via-wide"), 160)])
    written = save(res, tmp_path / "models")
    assert written == {"adapter": str(tmp_path / "models/nao/adapter-best"), "mapper": str(tmp_path / "models/nao/mapper-best")}
    for part, src in (("adapter", "adapter-wide"), ("mapper", "mapper-via-wide")):
        dst = tmp_path / "models" / "nao" / f"{part}-best"
        assert dst.with_suffix(".pt").read_bytes() == (ROOT / "models" / f"{src}.pt").read_bytes()
        sel = json.loads(dst.with_suffix(".json").read_text())["selected_on"]
        assert sel["chosen"] == "adapter-wide + mapper-via-wide" and sel["copied_from"] == f"models/{src}"
        assert sel["candidates"]["geometric + modelled"]["successes"] == 90
        assert sel["chosen_before_by"] == json.loads((ROOT / "models" / f"{src}.json").read_text())["selected_on"]
    from learning.policy import load_policy
    load_policy(tmp_path / "models" / "nao" / "mapper-best")  # the copy loads as a model
    d = json.loads((tmp_path / "models" / "nao" / "defaults.json").read_text())
    assert (d["adapter"], d["mapper"]) == (written["adapter"], written["mapper"])


def test_modelled_parts_are_saved_as_names_and_an_older_copy_goes(tmp_path):
    save(_result(tmp_path, [(("models/adapter-wide", "models/mapper-via-wide"), 160)]), tmp_path / "models")
    written = save(_result(tmp_path, [(("geometric", "modelled"), 190), (("models/adapter-wide", "modelled"), 10)]),
                   tmp_path / "models")
    assert written == {"adapter": "geometric", "mapper": "modelled"}
    assert not (tmp_path / "models" / "nao" / "adapter-best.pt").exists()
    assert not (tmp_path / "models" / "nao" / "mapper-best.json").exists()


def test_a_defaults_file_that_is_forged_or_stale_is_not_believed(tmp_path, monkeypatch):
    from robograft import bodystack
    (tmp_path / "nao").mkdir()
    f = tmp_path / "nao" / "defaults.json"
    f.write_text(json.dumps({"adapter": "geometric", "mapper": "modelled"}))
    assert bodystack.body_defaults("nao", None, tmp_path) == {"adapter": "geometric", "mapper": "modelled", "selected_on": None,
                                        "for": "any controller"}
    f.write_text(json.dumps({"adapter": "geometric", "mapper": "modelled",
                             "by_controller": {"defined": {"adapter": "models/adapter-wide", "mapper": "modelled"}}}))
    import services.learned
    monkeypatch.setattr(services.learned, "model_exists", lambda stem: Path(ROOT / f"{stem}.json").exists())
    assert bodystack.body_defaults("nao", "defined", tmp_path)["adapter"] == "models/adapter-wide"
    assert bodystack.body_defaults("nao", "models/other", tmp_path)["adapter"] == "geometric"
    for bad in ({"adapter": "geometric", "mapper": "modelled", "shell": "rm -rf"},
                {"adapter": "geometric", "mapper": "modelled", "by_controller": "defined"},
                {"adapter": "models/no-such-adapter", "mapper": "modelled"},
                {"adapter": 3, "mapper": "modelled"}, ["geometric"]):
        f.write_text(json.dumps(bad))
        assert bodystack.body_defaults("nao", None, tmp_path) is None, bad
    f.write_text("{not json")
    assert bodystack.body_defaults("nao", None, tmp_path) is None


@pytest.mark.parametrize("controller", ["defined", "models/controller-best-env", "models/controller-best"])
def test_eval_on_the_nao_runs_what_validation_chose_for_the_controller_and_says_so_first(controller):
    d = json.loads((ROOT / "models" / "nao" / "defaults.json").read_text())
    want = d["by_controller"].get(controller, d)
    r = subprocess.run([sys.executable, "-m", "robograft", "eval", "--robot", "nao", "--in-process", "--controller",
                        controller, "--scenarios", "approach-5", "--episodes", "1"], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    first = r.stderr.strip().splitlines()[0]
    who = controller if controller in d["by_controller"] else "any controller"
    assert first.startswith(f"nao: running the configuration validation chose for {who} (models/nao/defaults.json")
    assert f"adapter {want['adapter']}, mapper {want['mapper']}" in first
    assert f"via adapter {want['adapter']}, mapper {want['mapper']}" in r.stdout


def test_add_measures_only_the_new_candidates_and_carries_the_rest(monkeypatch):
    from experiments.beyond import bodydefaults as bd
    ran = []

    def run_row(row, tasks, jobs=1, desc=None):
        ran.append((row.adapter, row.mapper, row.controller))
        return [{"scenario": "s", "index": i, "outcome": "success" if i < 7 else "crash"} for i in range(10)]
    monkeypatch.setattr(bd, "run_row", run_row)
    monkeypatch.setattr(bd, "plan", lambda s, i, limit=None: list(range(10)))
    monkeypatch.setattr(bd, "row_summary", lambda eps: {"successes": sum(e["outcome"] == "success" for e in eps),
                                                        "episodes": len(eps), "rate": 0.7, "ci95": [0.4, 0.9]})
    ctls = ("defined", "models/controller-best-env")
    earlier = {"scenarios": "combined_val", "indices": [0, 1, 2, 3, 4], "scenario_limit": None, "episodes_a_controller": 10,
               "controllers": list(ctls), "candidates": [
                   {"adapter": "geometric", "mapper": "modelled", "successes": 9, "episodes": 20, "rate": 0.45,
                    "ci95": [0.2, 0.6], "per_controller": {c: {"successes": 4 + i, "episodes": 10} for i, c in enumerate(ctls)}}]}
    res = bd.measure("nao", [("geometric", "modelled"), ("geometric-hold", "modelled")], ctls, 1, earlier=earlier)
    assert ran == [("geometric-hold", "modelled", c) for c in ctls]
    assert res["candidates"][0]["carried"] and res["candidates"][0]["successes"] == 9
    assert res["candidates"][1]["successes"] == 14 and not res["candidates"][1].get("carried")
    assert res["by_controller"]["defined"]["chosen"] == ["geometric-hold", "modelled"]  # 7 of 10 against 4
    with pytest.raises(ValueError, match="other episodes or controllers"):
        bd.measure("nao", [("geometric", "modelled")], ("defined",), 1, earlier=earlier)


def test_eval_on_a_body_without_a_head_runs_what_validation_chose_and_says_so_first():
    d = json.loads((ROOT / "models" / "omni" / "defaults.json").read_text())
    want = d["by_controller"]["defined"]
    assert want["mapper"] == "modelled"
    r = subprocess.run([sys.executable, "-m", "robograft", "eval", "--robot", "omni", "--in-process", "--controller",
                        "defined", "--scenarios", "approach-5", "--episodes", "1"], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    first = r.stderr.strip().splitlines()[0]
    assert first.startswith("omni: running the configuration validation chose for defined (models/omni/defaults.json")
    assert f"via adapter {want['adapter']}, mapper modelled" in r.stdout
    # named flags still win
    r = subprocess.run([sys.executable, "-m", "robograft", "eval", "--robot", "omni", "--in-process", "--controller",
                        "defined", "--adapter", "geometric", "--scenarios", "approach-5", "--episodes", "1"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "via adapter geometric, mapper modelled" in r.stdout and "validation chose" not in r.stderr
