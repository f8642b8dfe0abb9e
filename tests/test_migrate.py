"""`robograft migrate --quick`: the whole chapter 5 pipeline from an existing controller and
adapter — exploration of both robots over the bus, every mapper, the choice on validation
starts, table 5.4 on report starts, the report and its figures."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import shipped_files

pytestmark = pytest.mark.bus  # the explorations run real stacks


def test_migrate_quick_runs_end_to_end_and_keeps_choice_apart_from_report(reproduce_quick):
    """Stage 4 of the session's `robograft reproduce --quick` (tests/conftest.py): `migrate
    --quick` of the controller-best and adapter-best the stages before made, with the defined
    controller beside it (`--also defined`, as a full migrate does by default)."""
    from services.action_mapper import NaoLearnedMapper
    docs, models = reproduce_quick.docs, reproduce_quick.models
    assert reproduce_quick.result.returncode == 0, reproduce_quick.result.stderr[-3000:]
    r = json.loads((docs / "chapter5.json").read_text())
    assert r["config"]["controllers"] == [str(models / "controller-best"), "defined"]
    assert r["adapter"]["adapter"] == str(models / "adapter-best") and not r["adapter"]["made"]
    # Both explorations went over the bus into MCAP files and gave transitions.
    for robot in ("pioneer", "nao"):
        assert r["used"][robot] > 60
        assert all(Path(x["mcap"]).exists() for x in r["exploration"][robot]["rounds"])
    # Every method made a model; mapper-best says what chose it, and that it is not the report set.
    assert set(r["candidates"]) == {"model", "euclid", "product", "effect", "linear", "reach"}
    assert "modelled" in r["validation"], "the modelled mapper is validated beside the learned ones"
    # reach matching's two component sets are both validated in closed loop, and each saved
    # model says what it matched
    assert {"reach-2", "reach-3"} <= set(r["validation"])
    for k, comps in (("2", ["x", "size"]), ("3", ["x", "y", "size"])):
        meta = json.loads(Path(r["mappers"]["reach"]["sizes"][k]["model"]).with_suffix(".json").read_text())
        assert meta["mapper"]["components_matched"] == comps and meta["family"] == "linear"
    best = r["best"]
    assert best["ships"] == ((models / "mapper-best.json").exists() and (models / "mapper-best.pt").exists())
    # The choice, checked against the validation rates themselves (not against what wrote it):
    # each method's size is one of its best, the method one with the best rate of them all, and
    # it ships exactly when that rate is at least the modelled mapper's.
    val = r["validation"]
    learned = {k: v["mean_rate"] for k, v in val.items() if k != "modelled"}
    assert learned and set(r["per_method"]) == set(r["candidates"])
    for m, pm in r["per_method"].items():
        assert learned[f"{m}-{pm['size']}"] == pm["mean_rate"] == max(v for k, v in learned.items()
                                                                       if k.rpartition("-")[0] == m), m
    assert r["per_method"][best["method"]]["mean_rate"] == max(learned.values())
    assert best["model"] == r["candidates"][best["method"]]
    assert best["ships"] == (max(learned.values()) >= val["modelled"]["mean_rate"])
    if best["ships"]:
        sel = json.loads((models / "mapper-best.json").read_text())["selected_on"]
        assert sel["scenarios"] == "combined_val" and sel["never_used_for"].endswith("(combined_report)")
        assert sel["rates"] == {k: round(v["mean_rate"], 4) for k, v in val.items()}
        assert sel["copied_from"] == best["model"]
        assert sel["calls"] == best["calls"]
        assert (models / "mapper-best.pt").read_bytes() == Path(best["model"]).with_suffix(".pt").read_bytes()
    # how close the calls were: each candidate's counts over the controllers, from the rows themselves
    for name, v in val.items():
        n = sum(v[c]["episodes"] for c in r["config"]["controllers"])
        assert best["calls"]["counts"][name]["episodes"] == n > 0, name
        assert best["calls"]["counts"][name]["successes"] == sum(v[c]["successes"] for c in r["config"]["controllers"])
    assert best["calls"]["ships"]["between"] == [best["method"], "modelled"]
    assert r["config"]["val_scenarios"] != r["config"]["report_scenarios"]
    core = NaoLearnedMapper(best["model"])
    cmd = core.step({"forward": 0.5, "turn": 0.0})
    assert set(cmd) == {"kind", "forward", "strafe", "turn"} and all(-1 <= cmd[k] <= 1 for k in ("forward", "strafe", "turn"))
    # Table 5.4 rows, each from the report set's episodes.
    t = r["table_5_4"]
    assert {"pioneer_defined", "nao_defined_best", "nao_defined_modelled_mapper", "nao_defined_baseline"} <= set(t)
    assert t["nao_defined_best"]["row"]["mapper"] == best["model"]
    assert all(row["episodes"] == 1 and 0 <= row["rate"] <= 1 for row in t.values())
    md = (docs / "chapter5.md").read_text()
    assert "Table 5.4" in md and "| model-based (5.3.1)" in md
    for png in ("ch5-fig5.2-forward-model.png", "ch5-fig5.3-euclid.png", "ch5-fig5.4-product.png", "ch5-table5.4.png"):
        assert (docs / "figures" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A quick run never writes over the shipped models and reports.
    assert shipped_files() == reproduce_quick.shipped_before


def test_table_rows_are_measured_once_and_main_rows_leave_out_the_other_methods():
    from experiments.common.evaluate import Row
    from experiments.ch5.migrate import MigrateConfig, report_rows
    cands = {"effect": "models/mapper-effect-7", "model": "models/mapper-model-5", "linear": "models/mapper-linear-0"}
    full = report_rows(MigrateConfig(), "models/adapter-best", cands["effect"], cands)
    names = [n for n, _ in full]
    assert names[:2] == ["pioneer_defined", "pioneer_learned"]
    assert {"nao_learned_model", "nao_learned_linear"} <= set(names) and "nao_learned_effect" not in names
    # through the geometric adapter, the baseline (geometric + modelled) is the modelled-mapper row: once
    geo = report_rows(MigrateConfig(report_every_method=False), "geometric", cands["effect"], cands)
    rows = [r for _, r in geo]
    assert len(rows) == len(set(rows)) == 6
    assert Row("nao", "models/controller-best", "geometric", "modelled") in rows
    assert not any(r.mapper in (cands["model"], cands["linear"]) for r in rows)


def test_migrate_wide_refuses_what_it_cannot_widen_naming_it(tmp_path, monkeypatch):
    """`migrate --wide` trains wider target nets on the adapter's calibration: a hand-written
    adapter cannot be widened, and a given learned adapter needs the target's calibration."""
    from experiments.ch5 import migrate
    cfg = migrate.MigrateConfig(controllers=("defined",), wide=True)
    with pytest.raises(ValueError, match="widens a learned adapter.*'geometric' is not one"):
        migrate.widen_adapter(cfg, {"adapter": "geometric", "made": False}, tmp_path, progress=False)
    monkeypatch.setattr(migrate, "DEFAULT_CALIBRATION", tmp_path / "none" / "calibration-target.mcap")
    with pytest.raises(FileNotFoundError, match="no target calibration .*none/calibration-target.mcap"):
        migrate.widen_adapter(cfg, {"adapter": "models/adapter-best", "made": False}, tmp_path, progress=False)
    # a made adapter's calibration is the one migrate recorded, under its recordings
    with pytest.raises(FileNotFoundError, match=f"no target calibration {tmp_path}/calibration/calibration-target.mcap"):
        migrate.widen_adapter(cfg, {"adapter": "models/adapter-best", "made": True}, tmp_path, progress=False)


def test_adapt_wide_takes_the_obstacle_net_the_incumbent_carries(tmp_path):
    from experiments.beyond.adapt_wide import obstacle_net
    assert obstacle_net("models/adapter-best") == Path("models/adapter-obstacle-5")  # its parts say so
    (tmp_path / "adapter-x.json").write_text(json.dumps({"parts": {"obstacle": {"from": "adapter-obstacle-10"}}}))
    assert obstacle_net(str(tmp_path / "adapter-x")) == tmp_path / "adapter-obstacle-10"
    (tmp_path / "adapter-x.json").write_text(json.dumps({"parts": {"obstacle": {"from": "../../etc/adapter-obstacle-7"}}}))
    assert obstacle_net(str(tmp_path / "adapter-x")) == tmp_path / "adapter-obstacle-7"  # by name, beside it
