"""Learning from demonstration (thesis chapter 3): demonstrations recorded over the bus to MCAP,
datasets read back from them, learned controllers as drop-ins in the stack, and `robograft lfd`
end to end."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bus_schema import encode, header, key
from learning.data import split_demos
from learning.datasets import read_demos, read_episodes
from learning.policy import load_policy, make_composite, save_policy
from learning.train import TrainConfig, train_policy
from experiments.ch3 import demos as demos_mod
from robograft.launcher import Stack
from services.controller import ControllerConfig, DefinedController
from services.learned import LearnedController
from services.presenter import Presenter
from services.recorder import McapRecorder
from tests.conftest import free_port, write_scenarios

pytestmark = pytest.mark.bus  # every test here starts real services

ROOT = Path(__file__).resolve().parent.parent
A4 = ["target.x", "target.y", "target.size", "target.visible"]
OUT = ["forward", "turn"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A tiny demonstration run over the bus: 3 positions x 2 runs of the approach grid."""
    out = tmp_path_factory.mktemp("demos")
    ds = demos_mod.DemoSet("approach", "approach", "approach", "all", runs=2, quick=(0, 4, 8))
    entry = demos_mod.record_set(ds, out, quick=True, progress=False)
    return entry


def tiny_model(demos, stem, inputs=A4, seed=0):
    cfg = TrainConfig(family="ffnn", hidden=5, epochs=5, seed=seed, progress=False)
    pol = train_policy(demos, [], input_fields=inputs, output_fields=OUT, config=cfg).policy
    save_policy(pol, stem, {"behaviour": "approach"})
    return pol


def test_demonstrations_were_recorded_over_the_bus_to_mcap(recorded):
    assert Path(recorded["mcap"]).exists()
    assert len(recorded["episodes"]) == 6 and not recorded["presenter"]
    # each demonstration is the defined controller's own run of its episode, in-process
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    starts = {s.name: s for s in scenario_mod.load(recorded["scenarios"])}
    pipe = Pipeline("pioneer", "defined", "approach")
    assert [(e["outcome"], e["ticks"]) for e in recorded["episodes"]] == [
        (r.outcome, r.ticks) for r in (pipe.run(starts[e["scenario"]], e["index"]) for e in recorded["episodes"])]
    eps = read_episodes(recorded["mcap"])
    assert [e.episode for e in eps] == list(range(6))
    assert [(e.scenario, e.index) for e in eps] == [(ep["scenario"], ep["index"]) for ep in recorded["episodes"]]


def test_split_never_puts_one_demonstration_on_both_sides(recorded):
    demos = read_demos(recorded["mcap"], A4)
    assert len(demos) == 6 and len({d["demo"] for d in demos}) == 6
    total = sum(len(d["X"]) for d in demos)
    for seed in range(5):
        train, test = split_demos(demos, n_test=2, seed=seed)
        tr_eps = {(d["recording"], d["episode"]) for d in train}
        te_eps = {(d["recording"], d["episode"]) for d in test}
        assert not tr_eps & te_eps, "an episode on both sides of the split"
        assert len(tr_eps | te_eps) == 6
        # whole demonstrations only: every sample of an episode is on its side
        assert sum(len(d["X"]) for d in train + test) == total


def test_reader_pairs_each_observation_with_the_decision_made_on_it(recorded):
    ctl = DefinedController(ControllerConfig(behaviour="approach"))
    eps = read_episodes(recorded["mcap"])
    n = 0
    assert len(eps) == len(recorded["episodes"]) == 6
    for e, summary in zip(eps, recorded["episodes"], strict=True):
        assert e.unpaired == 0
        assert e.ticks == sorted(set(e.ticks))
        assert len(e.ticks) == summary["ticks"] + 1  # every tick, and the final frame
        assert len(e.obs) == len(e.decisions) == len(e.ticks)
        for o, d in zip(e.obs, e.decisions, strict=True):
            assert (o["episode"], o["tick"]) == (d["episode"], d["tick"])
            assert ctl.step(o) == {"forward": d["forward"], "turn": d["turn"]}  # exact: msgpack float64
            n += 1
    assert n > 100


def test_reader_matches_by_episode_and_tick_not_by_arrival(tmp_path):
    path = tmp_path / "shuffled.mcap"
    rec = McapRecorder(path)
    rows = [(ep, t) for ep in range(2) for t in range(5)]
    rng = np.random.default_rng(0)
    for i in map(int, rng.permutation(2 * len(rows))):
        ep, t = rows[i % len(rows)]
        if i < len(rows):
            d = header(i, t * 0.1, t, ep, "test")
            d.update({"kind": "pioneer",
                      "target": {"x": 0.1 * (5 * ep + t), "y": 0.0, "size": 0.1, "time": 0.0, "visible": 1},
                      "obstacle": {"x": 0.0, "y": 0.0, "size": 0.0, "time": 60.0, "visible": 0}})
            rec.write(key("pioneer", "obs"), encode(key("pioneer", "obs"), d, check=True))
        else:
            d = header(i, t * 0.1, t, ep, "test")
            d.update({"forward": float(5 * ep + t), "turn": 0.0})
            rec.write(key("pioneer", "decision"), encode(key("pioneer", "decision"), d, check=True))
    rec.close()
    eps = read_episodes(path)
    assert [e.episode for e in eps] == [0, 1]
    for e in eps:
        assert e.unpaired == 0 and e.ticks == list(range(5))
        assert len(e.obs) == len(e.decisions) == 5
        for o, d in zip(e.obs, e.decisions, strict=True):
            assert round(o["target"]["x"] * 10) == d["forward"]


def test_a_learned_controller_runs_in_the_stack_over_the_bus(recorded, tmp_path):
    stem = tmp_path / "models" / "tiny-approach"
    tiny_model(read_demos(recorded["mcap"], A4), stem)
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    st = Stack("pioneer", endpoint=f"tcp/127.0.0.1:{free_port()}", rerun="off", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "approach",
                       "policy": str(stem)})
    try:
        st.start()
        results = st.run_episodes(timeout=120, expect=1)
        status = {s["service"]: s for s in st.status()}
    finally:
        st.stop()
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    local = Pipeline("pioneer", str(stem), "approach").run(scenario_mod.load(str(scen))[0], 0)
    assert [(r["outcome"], r["ticks"]) for r in results] == [(local.outcome, local.ticks)]  # the in-process run's
    ctl = status["controller"]
    assert ctl["model"] == str(stem)
    assert ctl["config"]["policy"] == str(stem)
    assert sum(ctl["published"].values()) >= results[0]["ticks"]  # the final frame may still be in flight
    assert not ctl["rejected"]


def test_a_model_wired_to_fields_the_observation_lacks_is_refused(recorded, tmp_path):
    demos = read_demos(recorded["mcap"], A4)
    bad = [{**d, "X": d["X"][:, :2]} for d in demos]
    stem = tmp_path / "bad"
    tiny_model(bad, stem, inputs=["target.x", "target.depth"])
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "services.controller", "--policy", str(stem), "--connect",
                        f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode != 0
    assert "target.depth" in r.stderr and "missing ['target.depth']" in r.stderr, r.stderr
    assert "expects input fields" in r.stderr


def test_summed_combined_model_is_one_loadable_model(recorded, tmp_path):
    A5 = ["target.x", "target.y", "target.size", "target.time", "target.visible"]
    O5 = ["obstacle.x", "obstacle.y", "obstacle.size", "obstacle.time", "obstacle.visible"]
    a = read_demos(recorded["mcap"], A5)
    o = read_demos(recorded["mcap"], O5)
    cfg = TrainConfig(family="ffnn", hidden=5, epochs=2, progress=False)
    pa = train_policy(a, [], input_fields=A5, output_fields=OUT, config=cfg).policy
    po = train_policy(o, [], input_fields=O5, output_fields=OUT, config=cfg).policy
    combo = make_composite("sum", [pa, po], A5 + O5, OUT)
    save_policy(combo, tmp_path / "controller-best")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["controller-best.json", "controller-best.pt"]
    ctl = LearnedController(tmp_path / "controller-best")
    obs = read_episodes(recorded["mcap"])[0].obs[3]
    x = lambda fields: np.array([obs[f.split(".")[0]][f.split(".")[1]] for f in fields], float)  # noqa: E731
    want = pa.step(x(A5)) + po.step(x(O5))
    got = ctl.step(obs)
    assert np.allclose([got["forward"], got["turn"]], want, rtol=0, atol=1e-12)
    assert load_policy(tmp_path / "controller-best").family == "sum"


def test_presenter_overrides_only_inside_its_windows():
    p = Presenter()
    script = [{"from": 0.5, "to": 1.0, "w": -1.2}, {"from": 1.0, "to": 2.0, "v": 0.0}]
    dec = {"forward": 1.0, "turn": 0.5}
    cmds = [p.step(dec, n, script) for n in range(25)]
    assert all(c["w"] == pytest.approx(0.3) and c["v"] == pytest.approx(0.3) for c in cmds[:5] + cmds[20:])
    assert all(c["w"] == -1.2 and c["v"] == pytest.approx(0.3) for c in cmds[5:10])
    assert all(c["v"] == 0.0 and c["w"] == pytest.approx(0.3) for c in cmds[10:20])


def test_lfd_quick_runs_end_to_end(reproduce_quick):
    """`robograft lfd --quick`, as stage 1 of the session's `robograft reproduce --quick`
    (tests/conftest.py): the stages after it only add to chapter3.md (table 3.4's rows from
    select) and leave controller-best as lfd saved it (a quick select ships nothing)."""
    r, docs, models = reproduce_quick.result, reproduce_quick.docs, reproduce_quick.models
    assert r.returncode == 0, r.stderr[-3000:]
    doc = (docs / "chapter3.md").read_text()
    for t in ("Table 3.1", "Table 3.2", "Table 3.3", "Table 3.4", "DAgger", "thesis"):
        assert t in doc
    # the markers `lfd --thesis-volume` writes table 3.1b between (empty: no chapter3-extra.json there)
    assert "<!-- lfd: table-3.1-volume" in doc and "<!-- /lfd: table-3.1-volume -->" in doc
    assert (docs / "figures" / "ch3-approach-ffnn-5.png").exists()
    ctl = LearnedController(models / "controller-best")
    assert ctl.fields[0].startswith("target.") and ctl.fields[-1].startswith("obstacle.")
    meta = json.loads((models / "controller-best.json").read_text())
    assert meta["family"] == "sum" and meta["recordings"]
    results = json.loads((reproduce_quick.root / "lfd" / "lfd-results.json").read_text())
    assert results["bus_check"]["identical"] == results["bus_check"]["episodes"] == results["budget"]["bus_check"] > 0
