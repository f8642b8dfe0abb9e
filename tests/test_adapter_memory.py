"""The adapter that learns visibility and memory (experiments/beyond/adapt_memory.py): an RNN model
file with `visibility` "learned" loads in the adapter core without PioneerHold, keeps its
state within an episode and forgets it at reset, may say `time` itself, runs in the Nao's
pipeline, and a crafted or malformed file is refused with a message that names the problem."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from bus_schema.samples import validate
from learning.data import Normalization
from learning.policy import make_composite, make_policy, save_policy
from services.adapter import Adapter, AdapterFieldError, LearnedAdapter, main as adapter_main
from tests.conftest import ROOT

NAO_IN = ("x", "y", "size", "yaw", "pitch", "visible", "time")
NEVER = {"x": 0.0, "y": 0.0, "size": 0.0, "yaw": 0.0, "pitch": 0.0, "time": 60.0, "visible": 0}
SEEN = {"x": 0.4, "y": -0.2, "size": 0.3, "yaw": 0.1, "pitch": 0.05, "time": 0.0, "visible": 1}


def _rnn(obj, outputs, hidden=4, seed=0, out_bias=None):
    rng = np.random.default_rng(seed)
    n_in, n_out = len(NAO_IN), len(outputs)
    state = {"rnn.weight_ih_l0": rng.normal(0, 0.3, (hidden, n_in)).astype(np.float32),
             "rnn.weight_hh_l0": rng.normal(0, 0.3, (hidden, hidden)).astype(np.float32),
             "rnn.bias_ih_l0": np.zeros(hidden, np.float32), "rnn.bias_hh_l0": np.zeros(hidden, np.float32),
             "out.weight": rng.normal(0, 0.3, (n_out, hidden)).astype(np.float32),
             "out.bias": (np.zeros(n_out) if out_bias is None else np.asarray(out_bias)).astype(np.float32)}
    norm = Normalization(np.zeros(n_in), np.ones(n_in), np.zeros(n_out), np.ones(n_out), 1.0)
    return make_policy("rnn", {"n_in": n_in, "n_hidden": hidden, "n_out": n_out}, state,
                       [f"{obj}.{f}" for f in NAO_IN], [f"{obj}.{f}" for f in outputs], norm)


def _model(path, visibility="learned", with_time=False, visible_bias=0.0, time_bias=0.0):
    outs = ("x", "y", "size", "visible") + (("time",) if with_time else ())
    bias = [0.1, 0.1, 0.2, visible_bias] + ([time_bias] if with_time else [])
    parts = [_rnn(o, outs, seed=i, out_bias=bias) for i, o in enumerate(("target", "obstacle"))]
    extra = {} if visibility is None else {"visibility": visibility}
    save_policy(make_composite("concat", parts), path, meta_extra={"kind": "adapter", **extra})
    return str(path)


def _obs(target, obstacle=NEVER):
    return {"kind": "nao", "target": dict(target), "obstacle": dict(obstacle)}


def _valid(body):
    validate("rg/nao/obs_as/pioneer", {"seq": 0, "stamp": 0.0, "tick": 0, "episode": 0, "source": "t", "schema": 1,
                                       **body})


def test_a_learned_visibility_model_loads_and_keeps_state_within_an_episode(tmp_path):
    ad = Adapter(_model(tmp_path / "mem"))
    assert ad.core.hold is None and ad.core.visibility == {"target": "learned", "obstacle": "learned"}
    seq = [_obs(SEEN), _obs(SEEN), _obs({**SEEN, "visible": 0, "time": 0.5}), _obs(NEVER)]
    first = [ad.step(o) for o in seq]
    for b in first:
        _valid(b)
    assert first[0]["target"] != first[1]["target"]  # the same input twice: the state differs
    ad.reset()
    assert [ad.step(o) for o in seq] == first  # reset: the same episode gives the same outputs


def test_the_net_decides_visibility_not_pioneer_hold(tmp_path):
    # A net that always says "visible": behind PioneerHold (tests/test_adapter.py) a never-seen
    # object stays invisible; a model that learned visibility is taken at its word.
    ad = Adapter(_model(tmp_path / "always", visible_bias=5.0))
    out = ad.step(_obs(NEVER))
    assert out["target"]["visible"] == 1 and out["obstacle"]["visible"] == 1
    # Visible has time 0, as a detector reports it (not the Nao's 60 s since it saw the object);
    # an object the net calls not visible keeps the Nao's clock.
    assert out["target"]["time"] == 0.0
    hidden = Adapter(_model(tmp_path / "hidden", visible_bias=-5.0))
    out = hidden.step(_obs({**SEEN, "visible": 0, "time": 2.5}))["target"]
    assert out["visible"] == 0 and out["time"] == 2.5
    # A model that says time: clipped to [0, 60], and 0 while visible.
    never = Adapter(_model(tmp_path / "never", with_time=True, visible_bias=-5.0, time_bias=500.0))
    out = never.step(_obs(SEEN))["target"]
    assert out["visible"] == 0 and out["time"] == 60.0
    seen = Adapter(_model(tmp_path / "seen", with_time=True, visible_bias=5.0, time_bias=7.0))
    assert seen.step(_obs(NEVER))["target"]["time"] == 0.0


def test_malformed_or_crafted_models_are_refused_with_a_clear_error(tmp_path, capsys):
    with pytest.raises(AdapterFieldError, match=r"visibility 'maybe' is not one of \['pioneer_hold', 'learned'\]"):
        Adapter(_model(tmp_path / "maybe", visibility="maybe"))
    # Only a net that learned visibility may say time.
    with pytest.raises(AdapterFieldError, match=r"target.time.*unless the model's visibility is \"learned\""):
        Adapter(_model(tmp_path / "held-time", visibility=None, with_time=True))
    # One object's fields from a learned-visibility part and a PioneerHold part: refused.
    vis_only = _rnn("target", ("visible",))
    vis_only.meta["visibility"] = "learned"
    rest = _rnn("target", ("x", "y", "size"), seed=1)
    ball = _rnn("obstacle", ("x", "y", "size", "visible"), seed=2)
    with pytest.raises(AdapterFieldError, match="one object's visibility is either learned or PioneerHold's"):
        LearnedAdapter([vis_only, rest, ball])
    # Weights of the right names but the wrong shapes for the sizes in the json.
    stem = tmp_path / "mem"
    _model(stem)
    meta = json.loads(stem.with_suffix(".json").read_text())
    meta["parts"][0]["arch"]["n_hidden"] = 5
    stem.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"wrong shape.*rnn.weight_hh_l0 is \(4, 4\), expected \(5, 5\)"):
        Adapter(str(stem))
    # Non-finite weights.
    import torch
    nan = tmp_path / "nan"
    _model(nan)
    sd = torch.load(nan.with_suffix(".pt"), weights_only=True)
    sd["parts.1.out.bias"][0] = float("nan")
    torch.save(sd, nan.with_suffix(".pt"))
    meta = json.loads(nan.with_suffix(".json").read_text())
    import hashlib
    meta["weights_sha256"] = hashlib.sha256(nan.with_suffix(".pt").read_bytes()).hexdigest()
    nan.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"\['out.bias'\] hold NaN"):
        Adapter(str(nan))
    # A .pt that is not a torch archive, and a .json paired with another run's weights.
    junk = tmp_path / "junk"
    _model(junk)
    junk.with_suffix(".pt").write_bytes(b"\x80\x04not a zip")
    with pytest.raises(ValueError, match="sha256 differs"):
        Adapter(str(junk))
    meta = json.loads(junk.with_suffix(".json").read_text())
    meta["weights_sha256"] = hashlib.sha256(b"\x80\x04not a zip").hexdigest()
    junk.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not a torch zip archive"):
        Adapter(str(junk))
    # The service refuses it at load, before it opens a session.
    assert adapter_main(["--robot", "nao", "--model", str(tmp_path / "maybe")]) == 1
    assert "cannot use model" in capsys.readouterr().err


def test_a_learned_visibility_model_runs_in_the_nao_pipeline(tmp_path):
    from robograft.pipeline import Pipeline
    from sim import scenario
    stem = _model(tmp_path / "mem", with_time=True)
    s = scenario.parse({"scenarios": [{**scenario.load("combined")[0].to_dict(), "timeout_s": 1.0}]})[0]
    r = Pipeline("nao", "defined", "combined", adapter=stem).run(s, 0, record=True)
    # the whole second, one step a tick (0.1 s), to its timeout
    assert (r.outcome, r.ticks, len(r.steps)) == ("timeout", 10, 10)
    # each decision is the controller's on what this learned adapter made of that tick's
    # observation (its memory carried from tick to tick), and not what the geometric one makes
    from services.controller import ControllerConfig, DefinedController
    ad, ctl = Adapter(str(stem)), DefinedController(ControllerConfig(behaviour="combined"))
    assert [dec for _, _, dec, _ in r.steps] == [ctl.step(ad.step(obs)) for _, obs, _, _ in r.steps]
    geo, ctl = Adapter("geometric"), DefinedController(ControllerConfig(behaviour="combined"))
    assert sum(dec != ctl.step(geo.step(obs)) for _, obs, dec, _ in r.steps) >= 5


@pytest.mark.skipif(not (ROOT / "models" / "adapter-memory.pt").exists(), reason="no models/adapter-memory")
def test_the_shipped_memory_adapter_loads_without_torch_and_says_how_it_was_chosen():
    code = ("import sys; from services.adapter import Adapter; a = Adapter('models/adapter-memory'); "
            "assert a.core.hold is None; assert 'torch' not in sys.modules; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr
    meta = json.loads((ROOT / "models" / "adapter-memory.json").read_text())
    assert meta["visibility"] == "learned" and meta["selected_on"]["scenarios"] == "combined_val"


def test_calibration_sequences_say_not_visible_before_the_naos_first_sight():
    from experiments.beyond import adapt_memory as am
    from experiments.ch4.calibrate import PositionData
    nao = [{"target": {**NEVER}}, {"target": {**NEVER}}, {"target": {**SEEN}},
           {"target": {**SEEN, "visible": 0, "time": 0.1}}]
    pio = [{"target": {"x": 0.2, "y": 0.5, "size": 0.05, "time": 0.0, "visible": 1}}]
    cal = {5: PositionData(5, "train", (0.0, 0.0, 0.0), pio, nao, [{}] * 4)}
    (d,) = am.sequences(cal, "target", "train", outputs=("x", "y", "size", "visible", "time"))
    assert d["Y"][:2].tolist() == [[0, 0, 0, 0, 60.0]] * 2
    assert d["Y"][2:].tolist() == [[0.2, 0.5, 0.05, 1, 0.0]] * 2
    assert d["X"].shape == (4, 7)


def test_paired_comparison_counts_discordant_episodes():
    from experiments.beyond.adapt_memory import paired
    r = paired(["success", "crash", "success", "timeout"], ["crash", "crash", "success", "success"])
    assert (r["only_first"], r["only_second"], r["episodes"]) == (1, 1, 4) and r["mcnemar_p"] == 1.0
    assert paired(["success"] * 10, ["crash"] * 10)["mcnemar_p"] == pytest.approx(2 / 1024)
    with pytest.raises(ValueError, match="hold 4 and 3 episodes"):  # one run lost an episode: no pairing
        paired(["success", "crash", "success", "timeout"], ["crash", "crash", "success"])


def test_the_adapters_time_cap_is_the_detectors():
    from services.adapter import TIME_CAP
    from services.detector import TIME_CAP as DETECTOR_CAP
    assert TIME_CAP == DETECTOR_CAP


@pytest.mark.bus
@pytest.mark.skipif(not (ROOT / "models" / "adapter-memory.pt").exists(), reason="no models/adapter-memory")
def test_the_adapter_service_runs_the_memory_adapter_as_its_core_does():
    """Over a real router: the service with --model models/adapter-memory answers a stream of Nao
    observations with what the in-process core answers to the same stream (state and all)."""
    import threading

    import msgpack
    import zenoh

    from bus_schema import header
    from services.runtime import query_status, zenoh_config
    from tests.conftest import free_port
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    proc = subprocess.Popen([sys.executable, "-m", "services.adapter", "--robot", "t2", "--kind", "nao", "--instance", "x",
                             "--connect", endpoint, "--model", "models/adapter-memory"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    stream = [_obs(SEEN), _obs({**SEEN, "x": 0.1, "size": 0.35}), _obs({**SEEN, "visible": 0, "time": 0.1}),
              _obs({**SEEN, "visible": 0, "time": 0.2}, {**SEEN, "x": -0.3, "y": 0.6, "size": 0.003})]
    up, done, got = threading.Event(), threading.Event(), []

    def on_out(s):
        got.append(msgpack.unpackb(s.payload.to_bytes()))
        if len(got) == len(stream):
            done.set()
    try:
        router.liveliness().declare_subscriber("rg/t2/@alive/adapter/x", lambda s: up.set(), history=True)
        assert up.wait(30), "adapter did not come up"
        router.declare_subscriber("rg/t2/obs_as/pioneer", on_out)
        for k, o in enumerate(stream):
            router.put("rg/t2/obs", msgpack.packb({**header(k, 0.1 * k, k, 0, "t"), **o}))
        assert done.wait(20), f"{len(got)} of {len(stream)} adapted observations"
        assert query_status(router, "rg/t2/@status/adapter/x")[0]["model"] == "models/adapter-memory"
    finally:
        proc.terminate()
        proc.wait(15)
        router.close()
    core = Adapter("models/adapter-memory")
    want = [core.step(o) for o in stream]
    assert [d["tick"] for d in sorted(got, key=lambda d: d["tick"])] == list(range(len(stream)))
    for g, w in zip(sorted(got, key=lambda d: d["tick"]), want, strict=True):
        for o in ("target", "obstacle"):
            assert g[o] == pytest.approx(w[o]), (g["tick"], o)
