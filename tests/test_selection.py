"""Issue 10 item 1: what chooses a model never reports it. The validation and report scenario
sets share no start and no episode seed (with each other, with the demonstrations and with
the shipped sets), and `robograft select --smoke` records what each choice was made on."""
from __future__ import annotations

import json

from sim import scenario as scenario_mod
from sim.episode import episode_seed
from sim.scenarios.generate import SETS, VAL_REPORT

VAL_INDICES, REPORT_INDICES = range(3), range(5)  # experiments/select.py, experiments/migrate.py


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
        assert len(sel["episode_seeds"]) >= (60 if name == "controller-best" else 20)
        report = json.loads((ROOT / "docs" / "selection.json").read_text())["report_plan"]
        assert not set(sel["episode_seeds"]) & set(report["episode_seeds"])
        assert len(report["episode_seeds"]) >= 200
