"""Replay: a recorded Nao camera stream drives a new detector -> adapter -> controller chain.

The recording is a short Nao run made in-process through the identity adapter and written by
the recorder's own core (services.recorder.McapRecorder), sample by sample as the stack puts
them on the bus; it is replayed tick by tick onto a real router, into the detector, the
geometric adapter and the controller of stacks/nao.yaml as separate processes. Their
decisions must be the geometric adapter's on the same observations, computed in-process.
"""
import threading

import msgpack
import pytest

from bus_schema import encode, header, key
from robograft.replay import ReplayError, Replayer, Sample, load, ticks, timed_plan
from services.recorder import McapRecorder
from tests.conftest import write_scenarios

SRC = "simulator/simulator"


def record_nao_run(path, scen, adapter="identity", ticks_max=None):
    """A Nao approach episode in-process, recorded key by key as the Nao stack publishes it;
    returns {tick: recorded decision}."""
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    pipe = Pipeline("nao", "defined", "approach", adapter=adapter)
    rec = McapRecorder(path, fsync_s=0.5)
    seq = {}
    decisions = {}

    def put(topic, body, stamp, tick, kind=None):
        k = key("nao", topic, kind)
        d = header(seq.get(k, 0), stamp, tick, 0, SRC if topic in ("camera", "joints", "pose", "events") else topic)
        d.update(body)
        seq[k] = seq.get(k, 0) + 1
        assert rec.write(k, encode(k, d))

    s = scenario_mod.load(scen)[0]
    put("events", {"event": "episode_start", "text": "start", "data": {"scenario": s.name, "index": 0, "seed": 0,
                                                                       "episode": 0}}, 0.0, 0)

    def on_tick(ep, img, obs, dec, cmd):
        t, k = ep.t, ep.tick
        j = ep.robot.joints()
        put("joints", {"yaw": float(j["yaw"]), "pitch": float(j["pitch"])}, t, k)
        h, w = img.shape[:2]
        put("camera", {"width": w, "height": h, "encoding": "bgr8", "data": img.tobytes(),
                       "camera_pose": [float(a) for a in ep.robot.camera_pose()]}, t, k)
        if k == 3:  # a lockstep simulator's re-sent frame: the replay sends it once
            put("camera", {"width": w, "height": h, "encoding": "bgr8", "data": img.tobytes(),
                           "camera_pose": [float(a) for a in ep.robot.camera_pose()]}, t, k)
        put("pose", {k_: float(v) for k_, v in ep.robot.pose().items()}, t, k)
        put("obs", obs, t, k)
        put("decision", dec, t, k)
        decisions[k] = dec

    res = pipe.run(s, 0, on_tick=on_tick)
    put("events", {"event": "run_end", "text": "end", "data": {"episodes": 1}}, res.time_s, res.ticks)
    rec.close()
    return decisions


def test_timed_plan_keeps_the_recorded_spacing_over_the_speed():
    ss = [Sample("rg/nao/camera", "camera", {"stamp": t}) for t in (5.0, 5.1, 5.3, 5.2, 6.0)]
    assert [round(o, 6) for o, _ in timed_plan(ss, 2.0)] == [0.0, 0.05, 0.15, 0.15, 0.5]
    with pytest.raises(ReplayError, match="must be > 0"):
        timed_plan(ss, 0)


def test_a_recording_read_back_by_tick_from_a_time_and_under_another_name(tmp_path):
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    _shorten(scen, 1.0)
    record_nao_run(tmp_path / "nao.mcap", scen)
    all_ = load(tmp_path / "nao.mcap")
    assert {s.topic for s in all_} == {"joints", "camera", "pose", "events"}
    groups = ticks(all_)
    assert [k for k, _ in groups][:3] == [(0, 0), (0, 1), (0, 2)]
    # the re-sent frame of tick 3 goes out once a tick
    assert [s.topic for s in dict(groups)[(0, 3)]] == ["joints", "camera", "pose"]
    late = load(tmp_path / "nao.mcap", ["obs"], robot_as="nao2", start=0.5)
    assert late[0].key == "rg/nao2/obs" and min(s.body["stamp"] for s in late) >= 0.5
    with pytest.raises(ReplayError, match="no samples of rg/nao/head_cmd"):
        load(tmp_path / "nao.mcap", ["head_cmd"])


def _shorten(scen, seconds):
    import json
    d = json.loads(scen.read_text())
    d["scenarios"][0]["timeout_s"] = seconds
    scen.write_text(json.dumps(d))


@pytest.mark.bus
def test_a_recorded_nao_run_replayed_through_the_geometric_adapter_gives_its_decisions(tmp_path, endpoint):
    from bus_schema import ctl_key
    from robograft.hosts import serve_until_run_end
    from robograft.launcher import Stack
    from robograft.router import open_router
    from services.adapter import Adapter
    from services.controller import make_controller
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    _shorten(scen, 3.0)
    recorded = record_nao_run(tmp_path / "nao.mcap", scen, adapter="identity")
    router = open_router([endpoint])
    st = Stack("nao", connect=endpoint, only=["detector", "adapter", "controller"], run_dir=tmp_path / "chain",
               quiet=True, params={"behaviour": "approach", "policy": "defined", "mode": "lockstep"},
               extra_args={"adapter": ["--model", "geometric"]})
    got = {"obs": {}, "decision": {}}
    lock = threading.Lock()

    def tap(s):
        d = msgpack.unpackb(s.payload.to_bytes())
        with lock:
            got[str(s.key_expr).rsplit("/", 1)[1]].setdefault(d["tick"], d)
    subs = [router.declare_subscriber(key("nao", t), tap) for t in ("obs", "decision")]
    try:
        st.start()
        # A part of a stack answers swaps of its own services only: the other host's launcher
        # runs the action mapper and answers for it.
        req = msgpack.packb({"service": "action_mapper", "model": "modelled", "timeout": 5})
        assert list(router.get(ctl_key("nao", "swap"), payload=req, timeout=5)) == []
        rp = Replayer(endpoint, quiet=True)
        try:
            stats = rp.lockstep(load(tmp_path / "nao.mcap"), "decision")
        finally:
            rp.close()
        # The recorded run_end ends the part, as a live simulator's would.
        assert serve_until_run_end(st, quiet=True) == "run_end"
    finally:
        st.stop()
        for s in subs:
            s.undeclare()
        router.close()
    assert stats.timeouts == [] and stats.answered == len(recorded) >= 25
    # the new detector saw the recorded frames: the recorded observations, tick for tick
    from services.recorder import read_messages
    rec_obs = {d["tick"]: d for _, d, _ in read_messages(tmp_path / "nao.mcap", topics=["rg/nao/obs"])}
    strip = lambda d: {o: d[o] for o in ("target", "obstacle")}  # noqa: E731
    assert {t: strip(d) for t, d in got["obs"].items()} == {t: strip(d) for t, d in rec_obs.items()}
    # the geometric adapter's decisions, as it computes them in-process on those observations
    adapter, ctl = Adapter("geometric"), make_controller("defined", "approach")
    adapter.reset()
    ctl.reset()
    expected = {t: ctl.step(adapter.step(rec_obs[t])) for t in sorted(rec_obs)}
    assert {t: {f: d[f] for f in ("forward", "turn")} for t, d in got["decision"].items()} == expected
    assert expected != recorded  # and not the identity adapter's, that the run was recorded through


def test_replay_of_an_rrd_says_it_reads_the_mcap_beside_it(tmp_path, capsys):
    from robograft.cli import main
    run = tmp_path / "run"
    run.mkdir()
    (run / "nao.rrd").write_bytes(b"RRF2" + bytes(64))
    (run / "nao.mcap").write_bytes(b"\x89MCAP0\r\n")
    assert main(["replay", str(run / "nao.rrd")]) == 2
    err = capsys.readouterr().err
    assert f"{run / 'nao.rrd'} is a Rerun recording" in err and f"replay reads a run's MCAP file: {run / 'nao.mcap'}" in err
    assert "cut short" not in err and "no robograft sample" not in err
    (tmp_path / "notes.txt").write_text("hello")
    assert main(["replay", str(tmp_path / "notes.txt")]) == 2
    assert "is not an MCAP file" in capsys.readouterr().err
