"""`robograft migrate --quick --to omni --controller defined` end to end: chapter 5's procedure
onto a body with no head and a camera of its own, every stage read from its declaration —
both explorations over the bus (omni through a stack derived from its body file), every
mapper, the choice on validation starts, table 5.4 on report starts, the report — with its
models under models/omni/ and nothing at the Nao's paths. The pieces: tests/test_migrate_bodies.py."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.conftest import ROOT, shipped_files

# A procedure run of minutes, as the session's `reproduce --quick` stages: `-m 'not reproduce'` leaves it out.
pytestmark = [pytest.mark.bus, pytest.mark.reproduce, pytest.mark.timeout(1200)]


@pytest.fixture(scope="module")
def omni_quick(tmp_path_factory):
    """The quick migration onto omni, run from an empty directory (every default path lands there)."""
    cwd = tmp_path_factory.mktemp("migrate-omni")
    before = shipped_files()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "robograft.cli", "migrate", "--quick", "--to", "omni",
                        "--controller", "defined", "--no-progress"], capture_output=True, text=True, timeout=1100,
                       env=env, cwd=cwd)
    return cwd, r, before


def test_migrate_quick_onto_omni_runs_every_stage_from_its_declaration(omni_quick):
    from services.action_mapper import LearnedMapper, NaoLearnedMapper, make_mapper
    from sim.bodies import load_body
    cwd, proc, before = omni_quick
    assert proc.returncode == 0, proc.stderr[-3000:]
    q = cwd / "recordings" / "quick"
    docs, models = q / "docs" / "omni", q / "models" / "omni"
    r = json.loads((docs / "chapter5.json").read_text())
    assert r["target"] == "omni" and r["config"]["controllers"] == ["defined"]
    assert r["adapter"]["adapter"] == "geometric" and not r["adapter"]["made"]  # no head: no learned adapter
    # Both explorations went over the bus into MCAP files; omni's through its derived stack.
    assert set(r["exploration"]) == {"pioneer", "omni"}
    for robot in ("pioneer", "omni"):
        assert r["used"][robot] > 60
        assert all(Path(cwd / x["mcap"]).exists() for x in r["exploration"][robot]["rounds"])
    for rnd in r["exploration"]["omni"]["rounds"]:
        stack = yaml.safe_load((cwd / rnd["mcap"]).parent.joinpath("explore-stack.yaml").read_text())
        assert [s["name"] for s in stack["services"]] == ["recorder", "detector", "adapter", "explorer", "simulator"]
    man = json.loads((cwd / r["exploration"]["omni"]["path"]).read_text())
    assert man["adapter"] == "geometric" and man["robot"] == "omni"
    omni = load_body("omni")
    starts = {round(s["start"][0], 4) for rnd in man["rounds"]
              for s in json.loads((cwd / rnd["scenarios"]).read_text())["scenarios"]}
    assert starts <= {round(1.45 - d - omni.config.camera_forward, 4) for d in (0.3, 0.8, 1.3, 1.8)}
    # Every method made models for omni, under models/omni/, with omni's command fields.
    assert set(r["candidates"]) == {"model", "euclid", "product", "effect", "linear", "reach"}
    for m, entry in r["mappers"].items():
        if m not in r["candidates"]:
            continue
        for v in entry["sizes"].values():
            assert Path(v["model"]).parent == Path("recordings/quick/models/omni"), v["model"]
            meta = json.loads((cwd / v["model"]).with_suffix(".json").read_text())
            assert meta["output_fields"] == list(omni.command_fields) and meta["mapper"]["target"] == "omni"
    core = make_mapper("omni", cwd / r["best"]["model"])
    assert isinstance(core, LearnedMapper)
    cmd = core.step({"forward": 0.5, "turn": 0.0})
    assert set(cmd) == {"kind", "forward", "strafe", "turn"} and all(-1 <= cmd[k] <= 1 for k in omni.command_fields)
    with pytest.raises(ValueError, match="learned for the omni"):
        NaoLearnedMapper(cwd / r["best"]["model"])
    # The choice, checked against the validation rates themselves.
    val = r["validation"]
    assert "modelled" in val and {"reach-2", "reach-3"} <= set(val)
    learned = {k: v["mean_rate"] for k, v in val.items() if k != "modelled"}
    for m, pm in r["per_method"].items():
        assert learned[f"{m}-{pm['size']}"] == pm["mean_rate"] == max(v for k, v in learned.items()
                                                                       if k.rpartition("-")[0] == m), m
    best = r["best"]
    assert r["per_method"][best["method"]]["mean_rate"] == max(learned.values())
    assert best["ships"] == (max(learned.values()) >= val["modelled"]["mean_rate"])
    assert best["ships"] == (models / "mapper-best.pt").exists() == (models / "mapper-best.json").exists()
    if best["ships"]:
        sel = json.loads((models / "mapper-best.json").read_text())["selected_on"]
        assert sel["copied_from"] == best["model"] and sel["adapter"] == "geometric"
    # Table 5.4: the Pioneer's row and omni's, named after it, each from the report set's episodes;
    # through the geometric adapter the baseline is the modelled-mapper row, measured once.
    t = r["table_5_4"]
    assert {"pioneer_defined", "omni_defined_best", "omni_defined_modelled_mapper"} <= set(t)
    assert "omni_defined_baseline" not in t and not any(n.startswith("nao") for n in t)
    row = t["omni_defined_best"]["row"]
    assert (row["robot"], row["controller"], row["adapter"], row["mapper"]) == ("omni", "defined", "geometric",
                                                                                 best["model"])
    assert all(row["episodes"] == 1 and 0 <= row["rate"] <= 1 for row in t.values())
    assert all(row["row"]["robot"] == "omni" for n, row in t.items() if n.startswith("omni_"))
    md = (docs / "chapter5.md").read_text()
    assert md.startswith("# Migration onto omni") and "Table 5.4" in md and "Omni, defined, adapter geometric" in md
    assert "`models/omni/mapper-best`" in md and "forward models of the Omni" in md
    for png in ("ch5-fig5.2-forward-model.png", "ch5-fig5.3-euclid.png", "ch5-table5.4.png"):
        assert (docs / "figures" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Nothing at the Nao's paths (models/mapper-*, docs/chapter5.*), nothing over the shipped files.
    assert [p.name for p in (q / "models").iterdir()] == ["omni"]
    assert not (q / "docs" / "chapter5.json").exists()
    assert shipped_files() == before
