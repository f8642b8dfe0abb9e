"""The input adapter (thesis chapter 4): the calibration's positions and sweep, its MCAP files,
learned and geometric adapters against no adapter, refusal of models that do not fit, and the
adapter service on bad input. Its live hot swap in the Nao stack is a case of tests/test_swap.py."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import threading

import msgpack
import numpy as np
import pytest

from bus_schema import decode, obs_field_names
from experiments.ch4 import calibrate as cal
from services.adapter import (Adapter, AdapterFieldError, GeometricAdapter, LearnedAdapter, adapter_input_fields,
                              adapter_output_fields)
from tests.conftest import ROOT, free_port

SMALL = cal.CalibrationConfig(sweep_step_deg=8.7, pioneer_samples=3)
SMALL_TRAIN = [1, 2, 4, 5, 8, 11, 13]
SMALL_TEST = [14, 17, 20]


# ---- the procedure ---------------------------------------------------------------------------
def test_positions_and_sweep_give_the_stated_counts():
    ps = cal.positions()
    train, test = [p for p in ps if p.split == "train"], [p for p in ps if p.split == "test"]
    assert [p.number for p in train] == list(range(1, 14)) and [p.number for p in test] == list(range(14, 23))
    grid = train[:12]
    xs, ys = sorted({p.x for p in grid}), sorted({p.y for p in grid})
    assert len(xs) == 4 and len(ys) == 3
    assert np.allclose(np.diff(xs), 0.3) and np.allclose(np.diff(ys), 0.3)  # "roughly 30cm apart"
    p5 = ps[4]
    assert (p5.y, p5.heading) == (0.0, 0.0)  # position 5: straight in front, facing the object
    plan = cal.sweep()
    assert len(plan) == 703 == 37 * 19
    assert plan[0] == (52.0, -29.0) and {y for y, _ in plan} >= {52.0, -52.0} and {p for _, p in plan} >= {-29.0, 23.0}
    steps = [abs(a[0] - b[0]) + abs(a[1] - b[1]) for a, b in zip(plan, plan[1:])]
    assert max(steps) <= 2.9 + 1e-9  # row by row, back and forth: no jump across the range
    assert len(cal.sweep(SMALL)) == 13 * 7


@pytest.fixture(scope="module")
def small_calibration(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    res = cal.calibrate(d, SMALL, objects=("target",), progress=False, only_positions=SMALL_TRAIN + SMALL_TEST)
    return res["target"]["mcap"], cal.load_calibration(res["target"]["mcap"])


def test_calibration_is_recorded_to_mcap_and_read_back(small_calibration):
    from services.recorder import read_messages
    path, data = small_calibration
    n = len(cal.sweep(SMALL))
    assert sorted(data) == SMALL_TRAIN + SMALL_TEST
    for num, p in data.items():
        assert len(p.nao) == len(p.joints) == n and len(p.pioneer) == SMALL.pioneer_samples
        assert p.split == ("train" if num <= 13 else "test")
        assert all(d["episode"] == num for d in p.nao + p.pioneer)
    keys = {}
    for k, d, _ in read_messages(path):
        decode(k, msgpack.packb(d))  # every sample is a valid bus sample, header and all
        keys[k] = keys.get(k, 0) + 1
    npos = len(SMALL_TRAIN + SMALL_TEST)
    assert keys["rg/nao/obs"] == keys["rg/nao/joints"] == npos * n
    assert keys["rg/pioneer/obs"] == npos * SMALL.pioneer_samples
    assert keys["rg/nao/events"] == keys["rg/pioneer/events"] == npos
    # Position 13 faces a wall: neither robot sees the notebook there; at 5 both do.
    assert not any(d["target"]["visible"] for d in data[13].nao + data[13].pioneer)
    assert all(d["target"]["visible"] for d in data[5].pioneer) and any(d["target"]["visible"] for d in data[5].nao)
    X, Y, where = cal.dataset(data, "target", "train")
    assert X.shape == (len(SMALL_TRAIN) * n, 6) and Y.shape == (len(X), 4) and set(where) == set(SMALL_TRAIN)


def _mse(data, adapter, numbers):
    from experiments.ch4.adapt import adapter_mse
    return adapter_mse(data, "target", adapter, numbers)


@pytest.fixture(scope="module")
def small_nets(small_calibration, tmp_path_factory):
    """A target net trained on the small calibration, and a full adapter (models/adapter-best
    shape) made of it and an untrained obstacle net."""
    from learning.policy import save_policy
    from learning.train import TrainConfig, train_policy
    from experiments.ch4.adapt import combine, demos
    _, data = small_calibration
    res = train_policy(demos(data, "target", "train"), demos(data, "target", "test"),
                       input_fields=adapter_input_fields("target"), output_fields=adapter_output_fields("target"),
                       config=TrainConfig(family="ffnn", hidden=5, epochs=80, lr=0.1, momentum=0.8, lr_decay=0.99,
                                          std_floor=1.0, progress=False))
    ball = _random_net(adapter_input_fields("obstacle"), adapter_output_fields("obstacle"))
    d = tmp_path_factory.mktemp("models")
    full = combine({"target": (res.policy, "target"), "obstacle": (ball, "obstacle")}, "adapter-best")
    save_policy(full, d / "adapter-best")
    save_policy(res.policy, d / "adapter-target-5")
    return res.policy, d


def _random_net(inputs, outputs, hidden=3, seed=0, out_bias=None):
    from learning.data import Normalization
    from learning.policy import make_policy
    rng = np.random.default_rng(seed)
    n_in, n_out = len(inputs), len(outputs)
    state = {"hidden.weight": rng.normal(0, 0.1, (hidden, n_in)).astype(np.float32),
             "hidden.bias": np.zeros(hidden, np.float32),
             "out.weight": rng.normal(0, 0.1, (n_out, hidden)).astype(np.float32),
             "out.bias": np.zeros(n_out, np.float32) if out_bias is None else np.asarray(out_bias, np.float32)}
    norm = Normalization(np.zeros(n_in), np.ones(n_in), np.zeros(n_out), np.ones(n_out), 1.0)
    return make_policy("ffnn", {"n_in": n_in, "n_hidden": hidden, "n_out": n_out}, state, inputs, outputs, norm)


def test_learned_and_geometric_adapters_beat_no_adapter_on_held_out_positions(small_calibration, small_nets):
    _, data = small_calibration
    net, d = small_nets
    full = Adapter(str(d / "adapter-best"))
    ident, geo = Adapter("identity"), Adapter("geometric")
    e_net, e_id, e_geo = (_mse(data, a, SMALL_TEST) for a in (full, ident, geo))
    assert e_net < 0.5 * e_id and e_geo < 0.5 * e_id, (e_net, e_geo, e_id)
    # The full model is the target net side by side with another: the same numbers for the target.
    obs = cal.pairs(data, numbers=[17])[20][0]
    x = [obs["target"][f.partition(".")[2]] for f in net.input_fields]
    y = net.step(np.array(x))
    out = full.step(obs)["target"]
    assert out["x"] == pytest.approx(max(-1, min(1, y[0]))) and out["size"] == pytest.approx(max(0, min(1, y[2])))
    assert out["time"] == obs["target"]["time"]  # time passes through
    from bus_schema.samples import validate
    validate("rg/nao/obs_as/pioneer", {**{"seq": 0, "stamp": 0.0, "tick": 0, "episode": 0, "source": "t", "schema": 1},
                                       **full.step(obs)})


def test_learned_adapter_keeps_the_pioneer_detectors_semantics():
    """Visible only while the Nao sees the object; otherwise the last adapted values are held
    (zeros before the first sighting), whatever the net answers for held or never-seen input."""
    # Nets that always answer "visible" (bias 3 on the visible output) and move with their input.
    nets = [_random_net(adapter_input_fields(o), adapter_output_fields(o), seed=i, out_bias=[0.1, 0.1, 0.2, 3.0])
            for i, o in enumerate(("target", "obstacle"))]
    ad = LearnedAdapter(nets)
    never = {"x": 0.0, "y": 0.0, "size": 0.0, "yaw": 0.0, "pitch": 0.0, "time": 60.0, "visible": 0}
    assert nets[1].step(np.zeros(6))[3] > 0.5  # the raw net claims a ball it never saw
    out = ad.step({"kind": "nao", "target": dict(never), "obstacle": dict(never)})
    for o in ("target", "obstacle"):
        assert out[o] == {"x": 0.0, "y": 0.0, "size": 0.0, "time": 60.0, "visible": 0}
    seen = {"x": 0.4, "y": -0.2, "size": 0.3, "yaw": 0.1, "pitch": 0.05, "time": 0.0, "visible": 1}
    out = ad.step({"kind": "nao", "target": dict(seen), "obstacle": dict(never)})
    first = out["target"]
    assert first["visible"] == 1 and first["size"] > 0 and out["obstacle"]["visible"] == 0
    # Lost: the Nao's detector holds its values, the clock runs; the adapter holds its own.
    lost = {**seen, "x": -0.9, "yaw": -0.5, "time": 1.5, "visible": 0}
    out = ad.step({"kind": "nao", "target": lost, "obstacle": dict(never)})
    assert out["target"] == {**first, "time": 1.5, "visible": 0}
    ad.reset()
    out = ad.step({"kind": "nao", "target": lost, "obstacle": dict(never)})
    assert out["target"] == {"x": 0.0, "y": 0.0, "size": 0.0, "time": 1.5, "visible": 0}


def test_geometric_adapter_follows_the_nao_camera_chain():
    from sim.nao import Nao
    g = GeometricAdapter()
    nao = Nao()
    nao.add_to(__import__("pymunk").Space(), 0.0, 0.0, 0.0)
    for yaw, pitch in ((0.0, 0.0), (0.6, -0.3), (-0.8, 0.35)):
        nao.head = [yaw, pitch]
        assert np.allclose(g.nao_camera_pose(yaw, pitch), nao.camera_pose(), atol=1e-12)
    # A ball straight ahead on the floor, seen by the Nao looking down at it, lands in the
    # Pioneer's image centre column, lower down (the Pioneer looks down 22 deg from 0.7 m).
    o = {"x": 0.0, "y": 0.0, "size": 0.002, "yaw": 0.0, "pitch": math.radians(25), "time": 0.0, "visible": 1}
    out = g.step_object("obstacle", o)
    assert abs(out["x"]) < 1e-9 and out["visible"] == 1


@pytest.mark.bus
def test_a_model_that_does_not_fit_is_refused_with_its_field_names(small_nets, tmp_path):
    from learning.policy import save_policy
    net, d = small_nets
    with pytest.raises(AdapterFieldError, match=r"leave Pioneer fields \['obstacle.x'"):
        LearnedAdapter([d / "adapter-target-5"])  # covers the target only
    bad = _random_net(["target.x", "target.colour"], adapter_output_fields("target"))
    save_policy(bad, tmp_path / "bad")
    with pytest.raises(AdapterFieldError, match=r"target.colour"):
        LearnedAdapter([tmp_path / "bad", d / "adapter-target-5"])
    # The service refuses it at load, before it ever opens a session (no router needed).
    r = subprocess.run([sys.executable, "-m", "services.adapter", "--robot", "nao", "--model", str(tmp_path / "bad"),
                        "--connect", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 1 and "target.colour" in r.stderr and "cannot use model" in r.stderr, r.stderr


def test_nao_stack_and_pipeline_put_the_adapter_between_detector_and_controller():
    from robograft.launcher import load_stack
    spec = load_stack("nao")
    names = [s["name"] for s in spec["services"]]
    assert names.index("detector") < names.index("adapter") < names.index("controller")
    ad = next(s for s in spec["services"] if s["name"] == "adapter")
    ctl = next(s for s in spec["services"] if s["name"] == "controller")
    assert ad["model_arg"] == "--model" and "obs_as/pioneer" in ctl["args"]
    from robograft.pipeline import Pipeline
    assert isinstance(Pipeline("nao").adapter.core, GeometricAdapter)
    assert Pipeline("pioneer").adapter is None
    assert obs_field_names("nao")[:7] == [f"target.{f}" for f in ("x", "y", "size", "yaw", "pitch", "time", "visible")]


@pytest.mark.bus
def test_adapter_service_drops_bad_input_and_keeps_adapting(tmp_path):
    import zenoh

    from bus_schema import header
    from services.runtime import query_status, zenoh_config
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    proc = subprocess.Popen([sys.executable, "-m", "services.adapter", "--robot", "t1", "--kind", "nao", "--instance", "x",
                             "--connect", endpoint], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    up, out = threading.Event(), threading.Event()
    try:
        router.liveliness().declare_subscriber("rg/t1/@alive/adapter/x", lambda s: up.set(), history=True)
        assert up.wait(30), "adapter did not come up"
        got = []
        router.declare_subscriber("rg/t1/obs_as/pioneer", lambda s: (got.append(msgpack.unpackb(s.payload.to_bytes())),
                                                                     out.set()))
        nao = {f: 0.0 for f in ("x", "y", "size", "yaw", "pitch", "time")}
        pio = {f: 0.0 for f in ("x", "y", "size", "time")}
        bad_kind = {**header(0, 0.0, 0, 0, "t"), "kind": "pioneer", "target": {**pio, "visible": 0},
                    "obstacle": {**pio, "visible": 0}}
        good = {**header(1, 0.1, 1, 0, "t"), "kind": "nao", "target": {**nao, "x": 0.2, "size": 0.1, "visible": 1},
                "obstacle": {**nao, "time": 60.0, "visible": 0}}
        for b in (b"\xc1garbage", msgpack.packb(bad_kind), msgpack.packb(good)):
            router.put("rg/t1/obs", b)
        assert out.wait(20), "no adapted observation after the bad input"
        st = query_status(router, "rg/t1/@status/adapter/x")[0]
        assert st["rejected"]["rg/t1/obs"] == 2 and st["model"] == "geometric"
        assert any("nao observation" in e for e in st["errors"])
        assert got[0]["kind"] == "pioneer" and got[0]["tick"] == 1 and got[0]["obstacle"]["time"] == 60.0
    finally:
        proc.terminate()
        proc.wait(15)
        router.close()
    assert proc.returncode == 0


def test_eval_takes_the_nao_adapter_and_refuses_one_for_the_pioneer(tmp_path, capsys):
    from robograft.cli import main
    from tests.conftest import write_scenarios
    scen = write_scenarios(tmp_path / "s.json", ["approach-5"])
    out = tmp_path / "e.json"
    for adapter, outcome in (("geometric", "success"), ("identity", "timeout")):
        # the modelled mapper: this test is about the adapter, whatever models/mapper-best holds
        assert main(["eval", "--robot", "nao", "--adapter", adapter, "--mapper", "modelled", "--behaviour", "approach",
                     "--scenarios", str(scen), "--in-process", "--json", str(out)]) == 0
        got = json.loads(out.read_text())
        assert got["adapter"] == adapter and [e["outcome"] for e in got["episodes"]] == [outcome]
        assert f"nao via adapter {adapter}" in capsys.readouterr().out
    assert main(["eval", "--robot", "pioneer", "--adapter", "geometric", "--scenarios", str(scen), "--in-process"]) == 2
    assert "--adapter maps another body's observation into the pioneer's" in capsys.readouterr().err


@pytest.mark.parametrize("body", ["nao", "omni"])
def test_geometric_hold_reports_an_object_out_of_view_as_the_pioneer_does(body):
    """'geometric-hold': the geometric adapter's projection while the body sees the object; once
    it does not, the Pioneer detector's semantics (its last adapted values, visible 0, the time
    since), where 'geometric' keeps a lost ball "visible" where the body last saw it."""
    from services.adapter import Adapter
    from sim.bodies import load_body
    b = load_body(body)
    geo, held = Adapter("geometric", body=b), Adapter("geometric-hold", body=b)
    extra = {"yaw": 0.0, "pitch": math.radians(25)} if b.head else {}
    never = {"x": 0.0, "y": 0.0, "size": 0.0, **({"yaw": 0.0, "pitch": 0.0} if b.head else {}), "time": 60.0, "visible": 0}
    seen = {"x": 0.1, "y": 0.2, "size": 0.002, **extra, "time": 0.0, "visible": 1}  # the ball ahead on the floor
    obs = lambda o: {"kind": b.obs_format, "target": dict(never), "obstacle": dict(o)}  # noqa: E731
    a, h = geo.step(obs(seen)), held.step(obs(seen))
    assert a == h and a["obstacle"]["visible"] == 1, "while seen the two are the same projection"
    lost = {**seen, "time": 7.5, "visible": 0}
    a, h = geo.step(obs(lost)), held.step(obs(lost))
    assert a["obstacle"]["visible"] == 1 and a["obstacle"]["time"] == 7.5  # no Pioneer reports this
    first = geo.step(obs(seen))["obstacle"]
    assert h["obstacle"] == {**{k: first[k] for k in ("x", "y", "size")}, "time": 7.5, "visible": 0}
    held.reset()
    assert held.step(obs(lost))["obstacle"] == {"x": 0.0, "y": 0.0, "size": 0.0, "time": 7.5, "visible": 0}
