"""Issue 10 item 1: what chooses a model never reports it. The validation and report scenario
sets share no start and no episode seed (with each other, with the demonstrations and with
the shipped sets), and `robograft select --smoke` records what each choice was made on."""
from __future__ import annotations

import json

from sim import scenario as scenario_mod
from sim.episode import episode_seed
from sim.scenarios.generate import SETS, VAL_REPORT

VAL_INDICES, REPORT_INDICES = range(3), range(5)  # experiments/select.py, experiments/ch5/migrate.py


def _starts(name):
    """Start and ball: the avoid presentations all start at the origin and move the ball."""
    return {(tuple(s.start), s.obstacle) for s in scenario_mod.load(name)}


def _seeds(name, indices):
    return {episode_seed(s, i) for s in scenario_mod.load(name) for i in indices}


def test_validation_and_report_sets_are_disjoint():
    for val, rep in VAL_REPORT:
        assert len(scenario_mod.load(val)) >= 18 and len(scenario_mod.load(rep)) * len(REPORT_INDICES) >= 200
        assert not _starts(val) & _starts(rep), (val, rep)  # no configuration in both
        assert not {s.seed for s in scenario_mod.load(val)} & {s.seed for s in scenario_mod.load(rep)}
        assert not _seeds(val, VAL_INDICES) & _seeds(rep, REPORT_INDICES), (val, rep)
        # and neither shares a scenario seed with any other set (demonstrations, shipped sets)
        others = {s.seed for name, _ in SETS if name not in (val, rep) for s in scenario_mod.load(name)}
        assert not {s.seed for s in scenario_mod.load(val) + scenario_mod.load(rep)} & others, (val, rep)


def test_shipped_choices_record_what_chose_them():
    from tests.conftest import ROOT
    for name in ("controller-best", "adapter-best"):
        sel = json.loads((ROOT / "models" / f"{name}.json").read_text())["selected_on"]
        assert sel["scenarios"].endswith("_val") and sel["never_used_for"].endswith("_report)")
        assert sel["chosen"] in sel["candidates"] and sel["value"] == max(sel["candidates"].values())
        assert sel["candidates"][sel["chosen"]] == sel["value"]  # the one chosen is one with the best value
        assert len(sel["episode_seeds"]) >= (60 if name == "controller-best" else 20)
        report = json.loads((ROOT / "docs" / "selection.json").read_text())["report_plan"]
        assert not set(sel["episode_seeds"]) & set(report["episode_seeds"])
        assert len(report["episode_seeds"]) >= 200


def test_select_compares_the_controller_lfd_chose_beside_the_ones_it_keeps_by_name(tmp_path):
    """A fresh `robograft lfd` may choose another combined controller than the shipped run did
    (combined-dagger2-s0, not -s1): select's candidates follow what lfd chose, by the name
    controller-best.json says it was copied from, when that model is there."""
    from experiments.select import CONTROLLERS, SelectConfig, with_candidates

    def meta(chosen):
        (tmp_path / "controller-best.json").write_text(json.dumps({"selected_on": {"chosen": chosen}}))
    assert with_candidates(SelectConfig(), tmp_path).controllers == CONTROLLERS  # no controller-best at all
    meta("combined-dagger2-s0")
    assert with_candidates(SelectConfig(), tmp_path).controllers == CONTROLLERS  # named, but not there
    (tmp_path / "combined-dagger2-s0.pt").write_bytes(b"")
    assert with_candidates(SelectConfig(), tmp_path).controllers == CONTROLLERS + ("models/combined-dagger2-s0",)
    meta("combined-learned")  # already a candidate: not twice
    assert with_candidates(SelectConfig(), tmp_path).controllers == CONTROLLERS
    for bad in ("../combined-dagger2-s0", 7, None):  # a path out of the models directory, or not a name
        meta(bad)
        assert with_candidates(SelectConfig(), tmp_path).controllers == CONTROLLERS
    (tmp_path / "controller-best.json").write_text("{broken")
    assert with_candidates(SelectConfig(), tmp_path).controllers == CONTROLLERS
    given = SelectConfig(controllers=("models/x",))
    assert with_candidates(given, tmp_path) is given
    # the shipped models: the three the shipped selection compared
    from tests.conftest import ROOT
    assert with_candidates(SelectConfig(), ROOT / "models").controllers == CONTROLLERS + ("models/combined-dagger2-s1",)
