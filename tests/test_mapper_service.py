"""The Nao's learned action mapper (thesis chapter 5) as a core, a service and a pipeline stage.

A small mapper is trained here, on synthetic exploration-like data, with the trainer and
saved with the format the chapter 5 procedure uses; then: the core maps and clips, turns a
non-finite output into a stop, refuses models that do not fit naming their fields, the
service survives bad samples, and a lockstep run with it over the bus (through
`robograft up nao --mapper`) equals the in-process one. Its live swap, mid-episode and in
realtime, and a refused swap leaving the running mapper active, are cases of
tests/test_swap.py.
"""
from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest

from learning.policy import FieldMismatch, save_policy
from services.action_mapper import (MAPPER_INPUTS, NAO_API, NaoLearnedMapper, NaoModelledMapper, PioneerMapper,
                                    make_mapper)
from tests.conftest import ROOT, free_port, write_scenarios

METHOD = "synthetic"


def exploration_demos(n: int, seed: int, first: int = 0, T: int = 100) -> list[dict]:
    """Decisions -> Nao API pairs of a mapping a learned mapper could meet: forward saturating,
    a little strafe with the turn, turn through."""
    rng = np.random.default_rng(seed)
    demos = []
    for i in range(n):
        X = rng.uniform(-1.2, 1.2, (T, 2))
        Y = np.stack([np.tanh(1.5 * X[:, 0]), 0.2 * X[:, 1], np.clip(X[:, 1], -1.0, 1.0)], 1)
        demos.append({"demo": first + i, "X": X, "Y": Y})
    return demos


def train_mapper(stem: Path, seed: int = 0) -> Path:
    """A trained ffnn mapper saved as <stem>.pt + <stem>.json, its json carrying a "mapper"
    entry as the chapter 5 procedure writes it."""
    from learning.train import TrainConfig, train_policy
    res = train_policy(exploration_demos(4, seed + 1, T=50), exploration_demos(2, seed + 2, first=100, T=50),
                       input_fields=MAPPER_INPUTS, output_fields=NAO_API,
                       config=TrainConfig(family="ffnn", hidden=6, epochs=10, seed=seed, progress=False))
    save_policy(res.policy, stem, {"mapper": {"method": METHOD, "selected_on": "test"}})
    return Path(stem)


def ffnn(inputs, outputs, out_bias=None, seed=0, hidden=3):
    """An untrained ffnn with the given fields (and output bias): for fields and edge cases."""
    from learning.data import Normalization
    from learning.policy import make_policy
    rng = np.random.default_rng(seed)
    n_in, n_out = len(inputs), len(outputs)
    state = {"hidden.weight": rng.normal(0, 0.3, (hidden, n_in)).astype(np.float32),
             "hidden.bias": np.zeros(hidden, np.float32),
             "out.weight": rng.normal(0, 0.3, (n_out, hidden)).astype(np.float32),
             "out.bias": np.zeros(n_out, np.float32) if out_bias is None else np.asarray(out_bias, np.float32)}
    norm = Normalization(np.zeros(n_in), np.ones(n_in), np.zeros(n_out), np.ones(n_out), 1.0)
    return make_policy("ffnn", {"n_in": n_in, "n_hidden": hidden, "n_out": n_out}, state, inputs, outputs, norm)


@pytest.fixture(scope="module")
def mapper_model(tmp_path_factory):
    return train_mapper(tmp_path_factory.mktemp("models") / "mapper-test")


# ---- the core --------------------------------------------------------------------------------
def test_learned_mapper_maps_and_clips(mapper_model, tmp_path):
    m = make_mapper("nao", mapper_model)
    assert isinstance(m, NaoLearnedMapper) and m.method == METHOD and m.info["selected_on"] == "test"
    m.reset()
    for f, t in ((0.5, -0.3), (1.0, 0.0), (0.0, 0.8), (-0.4, -1.0)):
        cmd = m.step({"forward": f, "turn": t})
        y = m.policy.step(np.array([f, t]))
        assert cmd == {"kind": "nao", "forward": float(y[0]), "strafe": float(y[1]), "turn": float(y[2])}
        # It learned the mapping: close to the data's, strafe included.
        assert cmd["forward"] == pytest.approx(np.tanh(1.5 * f), abs=0.1)
        assert cmd["strafe"] == pytest.approx(0.2 * t, abs=0.1) and cmd["turn"] == pytest.approx(t, abs=0.1)
    # Outputs beyond the API's range are clipped to it, each on its own.
    save_policy(ffnn(MAPPER_INPUTS, NAO_API, out_bias=[3.0, -3.0, 0.25]), tmp_path / "mapper-loud")
    loud = NaoLearnedMapper(tmp_path / "mapper-loud")
    assert loud.method is None  # a json without a "mapper" entry still loads
    cmd = loud.step({"forward": 0.0, "turn": 0.0})
    assert (cmd["forward"], cmd["strafe"]) == (1.0, -1.0) and -1.0 < cmd["turn"] < 1.0
    assert loud.step({"forward": 10.0, "turn": -10.0})["forward"] == 1.0  # the decision's own range ends at 10


def test_a_non_finite_output_is_a_stop(tmp_path):
    # Weights that are not finite are refused by learning/policy.py, whether made or loaded
    # (tests/test_adapter_memory.py loads crafted files) ...
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"ffnn weights \['out.bias'\] hold NaN or infinite values"):
            ffnn(MAPPER_INPUTS, NAO_API, out_bias=[0.5, bad, 0.1])
    # ... so finite float32 weights computed in float64 cannot give a non-finite output. The stop
    # stays as a guard (a policy family added later, a state corrupted in memory): set the loaded
    # net's folded output bias to NaN, as such a fault would, and the step is a stop, counted.
    save_policy(ffnn(MAPPER_INPUTS, NAO_API, out_bias=[0.5, 0.0, 0.1]), tmp_path / "mapper-ok")
    m = NaoLearnedMapper(tmp_path / "mapper-ok")
    assert m.step({"forward": 1.0, "turn": 0.2})["forward"] != 0.0
    m.policy._b2 = np.array([0.5, np.nan, 0.1])
    assert m.step({"forward": 1.0, "turn": 0.2}) == {"kind": "nao", "forward": 0.0, "strafe": 0.0, "turn": 0.0}
    assert m.stops == 1


def test_modelled_mappers_stay_the_baseline():
    for model in (None, "modelled"):
        assert isinstance(make_mapper("nao", model), NaoModelledMapper)
        assert isinstance(make_mapper("pioneer", model), PioneerMapper)
    assert make_mapper("nao").step({"forward": 2.0, "turn": -0.5}) == \
        {"kind": "nao", "forward": 1.0, "strafe": 0.0, "turn": -0.5}
    with pytest.raises(ValueError, match="fixed original conversion: it takes no model"):
        make_mapper("pioneer", "models/mapper-best")


def test_a_mapper_that_does_not_fit_is_refused_with_its_field_names(tmp_path):
    save_policy(ffnn(["decision.forward", "decision.speed"], NAO_API), tmp_path / "wrong-in")
    with pytest.raises(FieldMismatch, match=r"input fields \['decision.forward', 'decision.speed'\].*"
                                            r"missing \['decision.speed'\]"):
        NaoLearnedMapper(tmp_path / "wrong-in")
    save_policy(ffnn(MAPPER_INPUTS, ["forward", "turn"]), tmp_path / "wrong-out")  # a Pioneer-style output
    with pytest.raises(FieldMismatch, match=r"output fields \['forward', 'turn'\].*extra \['strafe'\]"):
        NaoLearnedMapper(tmp_path / "wrong-out")
    save_policy(ffnn(MAPPER_INPUTS, ["turn", "strafe", "forward"]), tmp_path / "misordered")
    with pytest.raises(FieldMismatch, match="misordered"):
        NaoLearnedMapper(tmp_path / "misordered")
    from learning.data import Normalization
    from learning.policy import make_policy
    rng = np.random.default_rng(0)
    state = {"rnn.weight_ih_l0": rng.normal(size=(4, 2)), "rnn.weight_hh_l0": rng.normal(size=(4, 4)),
             "rnn.bias_ih_l0": np.zeros(4), "rnn.bias_hh_l0": np.zeros(4), "out.weight": rng.normal(size=(3, 4)),
             "out.bias": np.zeros(3)}
    rnn = make_policy("rnn", {"n_in": 2, "n_hidden": 4, "n_out": 3}, {k: v.astype(np.float32) for k, v in state.items()},
                      MAPPER_INPUTS, NAO_API, Normalization(np.zeros(2), np.ones(2), np.zeros(3), np.ones(3), 1.0))
    save_policy(rnn, tmp_path / "recurrent")
    with pytest.raises(ValueError, match="is a rnn net.*feedforward"):
        NaoLearnedMapper(tmp_path / "recurrent")
    with pytest.raises(FileNotFoundError, match="no action mapper model"):
        NaoLearnedMapper(tmp_path / "no-such-mapper")


def test_pipeline_and_stack_compose_the_chosen_mapper(mapper_model):
    from robograft.launcher import load_stack
    from robograft.pipeline import Pipeline
    assert isinstance(Pipeline("nao").mapper, NaoModelledMapper)
    assert isinstance(Pipeline("nao", mapper=str(mapper_model)).mapper, NaoLearnedMapper)
    with pytest.raises(ValueError, match="takes no model"):
        Pipeline("pioneer", mapper=str(mapper_model))
    spec = load_stack("nao")
    am = next(s for s in spec["services"] if s["name"] == "action_mapper")
    assert am["model_arg"] == "--model" and am["args"] == ["--model", "{mapper}"]
    assert spec["defaults"]["mapper"] == "modelled"


# ---- the CLI ---------------------------------------------------------------------------------
def test_eval_takes_the_nao_mapper_and_records_it(mapper_model, tmp_path, capsys, monkeypatch):
    from robograft.cli import _nao_mapper, main
    scen = write_scenarios(tmp_path / "s.json", ["approach-5"])
    out = tmp_path / "e.json"
    assert main(["eval", "--robot", "nao", "--adapter", "geometric", "--mapper", str(mapper_model), "--behaviour",
                 "approach", "--scenarios", str(scen), "--in-process", "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["mapper"] == str(mapper_model) and got["adapter"] == "geometric"
    assert f"mapper {mapper_model}" in capsys.readouterr().out
    assert main(["eval", "--robot", "nao", "--adapter", "geometric", "--mapper", str(tmp_path / "none"),
                 "--scenarios", str(scen), "--in-process"]) == 2
    assert "no action mapper model" in capsys.readouterr().err
    for cmd in (["eval", "--robot", "pioneer", "--in-process", "--scenarios", str(scen)], ["up", "pioneer"]):
        assert main(cmd + ["--mapper", str(mapper_model)]) == 2
        assert "--mapper picks the Nao's action mapper" in capsys.readouterr().err
    # The default: models/mapper-best where it exists (both files), saying so; else the baseline.
    monkeypatch.chdir(tmp_path)
    advice = []
    assert _nao_mapper(None, advice) == "modelled" and "there is no models/mapper-best" in capsys.readouterr().err
    assert advice and "is written by `robograft migrate` only when" in advice[0] and "ship with" not in advice[0]
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "mapper-best.json").write_text("{}")
    assert _nao_mapper(None, []) == "modelled"  # a json without its weights is no model
    (tmp_path / "models" / "mapper-best.pt").write_bytes(b"")
    assert _nao_mapper(None, advice := []) == "models/mapper-best" and "action mapper models/mapper-best" in capsys.readouterr().err
    assert advice == []
    assert _nao_mapper("modelled", []) == "modelled"


def test_the_mapper_advice_names_only_models_that_exist_and_fit_the_adapter(tmp_path, monkeypatch, capsys):
    """No models/mapper-best ships: the advice points at the learned mappers chosen through the
    adapter in use, else at the adapter + mapper pairs that exist (never a command that makes nothing)."""
    import re
    from robograft.cli import _nao_mapper
    from services.learned import model_exists
    for adapter in ("models/adapter-best", "geometric", "models/adapter-wide"):
        advice = []
        assert _nao_mapper(None, advice, adapter) in ("modelled", "models/mapper-best")
        named = re.findall(r"--(?:adapter|mapper) (models/[\w.-]+)", " ".join(advice))  # what it recommends
        assert all(model_exists(m) for m in named), (adapter, advice)
        if not model_exists("models/mapper-best"):
            assert named, advice
    if not model_exists("models/mapper-best"):
        _nao_mapper(None, advice := [], "models/adapter-wide")
        assert advice == ["a learned action mapper was chosen through models/adapter-wide: --mapper models/mapper-via-wide"]
    # in a tree of one's own: the mapper is found by what chose it, not by its name
    monkeypatch.chdir(tmp_path)
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "mapper-mine.json").write_text(json.dumps({"selected_on": {"adapter": "models/adapter-x"}}))
    _nao_mapper(None, advice := [], "models/adapter-x")
    assert len(advice) == 1 and "mapper-mine" not in advice[0]  # weights missing: no model
    (tmp_path / "models" / "mapper-mine.pt").write_bytes(b"")
    _nao_mapper(None, advice := [], "models/adapter-x")
    assert advice == ["a learned action mapper was chosen through models/adapter-x: --mapper models/mapper-mine"]
    _nao_mapper(None, advice := [], "geometric")
    assert "Learned mappers ship with the adapters they were chosen through: --adapter models/adapter-x " \
           "--mapper models/mapper-mine" in advice[0]


# ---- the service -----------------------------------------------------------------------------
@pytest.mark.bus
def test_the_service_refuses_a_model_that_does_not_fit_and_the_pioneer_refuses_any(tmp_path, mapper_model):
    save_policy(ffnn(["decision.forward", "decision.speed"], NAO_API), tmp_path / "wrong-in")
    base = [sys.executable, "-m", "services.action_mapper", "--connect", f"tcp/127.0.0.1:{free_port()}"]
    # Refused at load, before it ever opens a session (no router needed).
    r = subprocess.run(base + ["--robot", "nao", "--model", str(tmp_path / "wrong-in")], capture_output=True,
                       text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 1 and "decision.speed" in r.stderr and "cannot use model" in r.stderr, r.stderr
    r = subprocess.run(base + ["--robot", "pioneer", "--model", str(mapper_model)], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "fixed original conversion and takes no model" in r.stderr, r.stderr


@pytest.mark.bus
def test_the_service_drops_bad_input_and_keeps_mapping(mapper_model):
    import zenoh

    from bus_schema import header
    from services.runtime import query_status, zenoh_config
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    proc = subprocess.Popen([sys.executable, "-m", "services.action_mapper", "--robot", "nao7", "--instance", "x",
                             "--connect", endpoint, "--model", str(mapper_model)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    up, out = threading.Event(), threading.Event()
    try:
        router.liveliness().declare_subscriber("rg/nao7/@alive/action_mapper/x", lambda s: up.set(), history=True)
        assert up.wait(30), "action mapper did not come up"
        got = []
        router.declare_subscriber("rg/nao7/cmd", lambda s: (got.append(msgpack.unpackb(s.payload.to_bytes())),
                                                            out.set()))
        good = {**header(3, 0.3, 3, 0, "t"), "forward": 0.7, "turn": -0.2}
        bad = [b"\xc1garbage", msgpack.packb([1, 2]),
               msgpack.packb({**header(0, 0.0, 0, 0, "t"), "forward": float("nan"), "turn": 0.0}),
               msgpack.packb({**header(1, 0.1, 1, 0, "t"), "forward": 0.5}),  # no turn
               msgpack.packb({**header(2, 0.2, 2, 0, "t"), "forward": 11.0, "turn": 0.0})]  # out of range
        for b in bad + [msgpack.packb(good)]:
            router.put("rg/nao7/decision", b)
        assert out.wait(20), "no command after the bad input"
        st = query_status(router, "rg/nao7/@status/action_mapper/x")[0]
        assert st["rejected"]["rg/nao7/decision"] == len(bad) and st["published"]["rg/nao7/cmd"] == 1
        assert st["model"] == str(mapper_model) and st["config"]["method"] == METHOD
        assert st["config"]["mapper"] == "NaoLearnedMapper"
        want = NaoLearnedMapper(mapper_model).step(good)
        assert got[0]["tick"] == 3 and {k: got[0][k] for k in want} == want
    finally:
        proc.terminate()
        proc.wait(15)
        router.close()
    assert proc.returncode == 0


@pytest.mark.bus
def test_a_nao_run_with_the_learned_mapper_over_the_bus_equals_in_process(mapper_model, tmp_path, capsys):
    """Through `robograft up nao --mapper models/NAME`, lockstep, one short episode."""
    from robograft.cli import main
    from robograft.pipeline import Pipeline
    from services.recorder import read_messages
    from sim import scenario as scenario_mod
    scen = write_scenarios(tmp_path / "s.json", ["approach-5"])
    run = tmp_path / "run"
    assert main(["up", "nao", "--mapper", str(mapper_model), "--adapter", "geometric", "--behaviour", "approach",
                 "--scenarios", str(scen), "--rerun", "off", "--run-dir", str(run),
                 "--listen", f"tcp/127.0.0.1:{free_port()}"]) == 0
    assert "success" in capsys.readouterr().out
    poses, cmds = {}, {}
    for k, d, _ in read_messages(run / "nao.mcap"):
        if k == "rg/nao/pose":
            poses[d["tick"]] = (d["x"], d["y"])
        elif k == "rg/nao/cmd":
            cmds[d["tick"]] = d
    local = Pipeline("nao", "defined", "approach", adapter="geometric", mapper=str(mapper_model)).run(
        scenario_mod.load(scen)[0], 0, record=True)
    assert local.outcome == "success"
    assert [poses[t] for t in sorted(poses)] == [tuple(p) for p in local.path]  # bit-identical
    assert {d["source"] for d in cmds.values()} == {"action_mapper/action_mapper"}
    for tick, _, _, cmd in local.steps:
        assert {k: cmds[tick][k] for k in cmd} == cmd
    assert any(abs(c["strafe"]) > 1e-3 for c in cmds.values())  # the learned mapper acted, not the baseline


@pytest.mark.parametrize("via", ["memory", "geometric", "wide"])
def test_the_shipped_mappers_learned_through_another_adapter_say_what_chose_them_and_drive_forward(via):
    """models/mapper-via-<adapter> (docs/migrations.md): chosen in closed loop on combined_val
    through the adapter they were explored with, never on the report episodes; forward asks the
    Nao to walk forward and a stop stays (nearly) a stop."""
    import json
    from services.action_mapper import make_mapper
    m = make_mapper("nao", f"models/mapper-via-{via}")
    sel = json.loads(Path(f"models/mapper-via-{via}.json").read_text())["selected_on"]
    assert sel["scenarios"] == "combined_val" and sel["never_used_for"].endswith("(combined_report)")
    assert sel["adapter"] == {"memory": "models/adapter-memory", "geometric": "geometric", "wide": "models/adapter-wide"}[via]
    # the size that shipped (the file it was copied from), not the first rate of its method
    shipped = Path(sel["copied_from"]).name.removeprefix("mapper-")
    assert shipped.rpartition("-")[0] == sel["chosen"] and shipped in sel["rates"], (shipped, sel["rates"])
    learned = {k: v for k, v in sel["rates"].items() if k != "modelled"}
    assert sel["rates"][shipped] == max(learned.values())  # the best of every method's validated sizes
    assert sel["rates"][shipped] >= sel["rates"]["modelled"]  # it ships only if it carries them as well
    fwd = m.step({"forward": 1.0, "turn": 0.0})
    still = m.step({"forward": 0.0, "turn": 0.0})
    assert fwd["forward"] > 0.5 and abs(still["forward"]) < 0.2, (fwd, still)
