"""The Pioneer stack as separate processes over a real zenoh router, read back with
the mcap and rerun libraries themselves."""
import json
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from robograft.launcher import Stack
from robograft.pipeline import Pipeline
from sim import scenario as scenario_mod
from tests.conftest import write_scenarios

pytestmark = pytest.mark.bus  # every test here starts real services

HERE = Path(__file__).parent
EXPECTED_KEYS = {f"rg/pioneer/{k}" for k in ("camera", "pose", "obs", "decision", "cmd", "events")}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from tests.conftest import free_port
    tmp = tmp_path_factory.mktemp("stack")
    scen = write_scenarios(tmp / "one.json", ["approach-5"])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    st = Stack("pioneer", endpoint=endpoint, rerun="save", run_dir=tmp / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "approach",
                       "policy": "defined"},
               # the plain client waits for the simulator's run_end before it reports
               extra_args={"simulator": ["--require", "recorder,detector,controller,action_mapper,plain_client"]})
    client = []

    def attach_plain_client():
        client.append(subprocess.Popen([sys.executable, str(HERE / "plain_client.py"), endpoint, "pioneer", "60"],
                                       stdout=subprocess.PIPE, text=True))
    try:
        st.start(before_simulator=attach_plain_client)
        results = st.run_episodes(timeout=120)
        status = st.status()
    finally:
        paths = st.stop()
    out, _ = client[0].communicate(timeout=60)
    return {"results": results, "paths": paths, "status": status, "plain": json.loads(out), "scenario": scen}


def test_lockstep_approach_episode_succeeds(run):
    assert [r["outcome"] for r in run["results"]] == ["success"]


def test_same_seed_in_process_gives_identical_trajectory(run):
    poses = {}
    with open(run["paths"]["mcap"], "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["rg/pioneer/pose"]):
            d = msgpack.unpackb(m.data)
            if d["episode"] == 0:
                poses[d["tick"]] = (d["x"], d["y"])
    bus_path = [poses[t] for t in sorted(poses)]
    s = scenario_mod.load(run["scenario"])[0]
    local = Pipeline("pioneer", "defined", "approach").run(s, 0)
    assert local.outcome == run["results"][0]["outcome"]
    assert local.ticks == run["results"][0]["ticks"]
    assert bus_path == [tuple(p) for p in local.path]  # bit-identical, not approximately


def test_mcap_holds_every_key_with_no_seq_gap(run):
    seqs = {}
    with open(run["paths"]["mcap"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        encodings = {c.topic.split("/", 1)[0]: set() for c in summary.channels.values()}
        for c in summary.channels.values():
            encodings[c.topic.split("/", 1)[0]].add(c.message_encoding)
        assert encodings == {"rg": {"msgpack"}, "view": {"protobuf"}}  # the raw ones, and the viewers'
        for _, ch, m in reader.iter_messages():
            if ch.message_encoding != "msgpack":
                continue
            d = msgpack.unpackb(m.data)
            seqs.setdefault((ch.topic, d["source"]), []).append(d["seq"])
    assert EXPECTED_KEYS <= {k for k, _ in seqs}
    for (k, src), s in seqs.items():
        assert s == list(range(len(s))), f"gap or reorder in seq on {k} from {src}"


def test_a_plain_msgpack_client_decodes_every_key(run):
    plain = run["plain"]
    assert plain["run_end"] and not plain["failed"]
    assert EXPECTED_KEYS <= set(plain["seen"])
    assert {"seq", "stamp", "tick", "source", "schema", "v", "w"} <= set(plain["seen"]["rg/pioneer/cmd"]["fields"])
    assert {"width", "height", "encoding", "data"} <= set(plain["seen"]["rg/pioneer/camera"]["fields"])


def test_rrd_holds_camera_observation_scalars_and_pose(run):
    from rerun.chunk import RrdReader
    rd = RrdReader(run["paths"]["rrd"])
    recs = rd.recordings()
    assert len(recs) == 1  # one recording id shared by every service
    store = rd.stream().collect()
    def contents(path):
        return [ch for ch in store.stream().filter(content=path)]
    assert contents("/pioneer/camera"), "no camera images"
    for p in ("/pioneer/obs/target/x", "/pioneer/obs/target/size", "/pioneer/obs/obstacle/visible",
              "/pioneer/decision/forward", "/pioneer/cmd/v", "/pioneer/pose/x", "/map/robot", "/map/path/episode_0000"):
        assert contents(p), f"nothing logged at {p}"
    df = store.reader(index="tick", contents="/pioneer/pose/x").to_pandas()
    xs = [v[0] for v in df["/pioneer/pose/x:Scalars:scalars"].dropna()]
    assert len(xs) >= run["results"][0]["ticks"]


def test_the_rrd_carries_its_blueprint_and_compressed_frames_and_nothing_is_left_beside_it(run):
    from rerun.chunk import RrdReader

    from services.recorder import read_messages
    from tests.test_inspect import blueprint_views
    rrd = Path(run["paths"]["rrd"])
    origins = {(cls, origin) for cls, origin, _ in blueprint_views(rrd).values()}
    assert {("2D", "/pioneer/camera"), ("2D", "/map"), ("TimeSeries", "/pioneer/obs/target"),
            ("TimeSeries", "/pioneer/obs/obstacle"), ("TimeSeries", "/pioneer/decision"),
            ("TimeSeries", "/pioneer/cmd"), ("TextLog", "/pioneer/events")} <= origins
    assert not (rrd.parent / "rrd").exists(), "per-service .rrd files left beside the merged one"
    store = RrdReader(str(rrd)).stream().collect()
    cams = [ch.to_record_batch() for ch in store.stream().filter(content="/pioneer/camera")]
    assert cams and all("EncodedImage:blob" in b.schema.names for b in cams)
    assert all("episode" in b.schema.names for b in cams), "no episode timeline"
    ends = store.reader(index="tick", contents="/pioneer/events").to_pandas()
    levels = [v[0] for v in ends["/pioneer/events:TextLog:level"].dropna()]
    assert "INFO" in levels and set(levels) <= {"DEBUG", "INFO", "WARN", "ERROR"}
    frames = [d for k, d, _ in read_messages(run["paths"]["mcap"], topics=["rg/pioneer/camera"], frames=False)]
    assert frames and {d["encoding"] for d in frames} == {"jpeg"}
    assert max(len(d["data"]) for d in frames) * 10 < 320 * 240 * 3


def test_the_headless_viewer_shows_the_run(run, tmp_path):
    """robograft.screenshot opens the run's .rrd in the Rerun viewer on a virtual display; the
    picture shows the blueprint's views with data in them, not an empty or a blank window."""
    from robograft import screenshot
    why = screenshot.missing()
    if why:
        pytest.skip(f"no headless viewer here ({why}): apt-get install xvfb mesa-vulkan-drivers")
    from PIL import Image
    png = screenshot.screenshot(run["paths"]["rrd"], tmp_path / "run.png", timeout=90)
    img = Image.open(png).convert("RGB")
    assert img.size == screenshot.WINDOW and not screenshot.blank(img)
    import numpy as np
    a = np.asarray(img).astype(int)
    camera = a[120:380, 40:780]  # the camera view, top left: the frame, not the viewer's dark background
    assert (camera.max(axis=-1) > 80).mean() > 0.2, "the camera view is empty"


def test_every_service_counted_its_traffic(run):
    by = {s["service"]: s for s in run["status"]}
    assert set(by) >= {"simulator", "detector", "controller", "action_mapper", "recorder"}
    for s in by.values():
        assert {"service", "instance", "received", "rejected", "published"} <= set(s)
        assert not s["rejected"], s


def test_a_stack_of_client_sessions_runs_the_same_episode(tmp_path):
    """The other session mode: every sample through the router (the default, `auto`, gives
    a stack on loopback peer sessions, so the rest of this suite runs on those)."""
    from tests.conftest import free_port
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    st = Stack("pioneer", endpoint=f"tcp/127.0.0.1:{free_port()}", rerun="off", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "approach",
                       "policy": "defined"}, session_mode="client")
    try:
        st.start()
        results = st.run_episodes(timeout=120)
        status = st.status()
    finally:
        st.stop()
    assert {s["service"]: s["session"] for s in status} == {
        s: "client" for s in ("simulator", "detector", "controller", "action_mapper", "recorder")}
    local = Pipeline("pioneer", "defined", "approach").run(scenario_mod.load(scen)[0], 0)
    assert [(r["outcome"], r["ticks"]) for r in results] == [(local.outcome, local.ticks)]
    with pytest.raises(Exception, match="session_mode must be one of auto, client, peer"):
        Stack("pioneer", session_mode="p2p")


def test_the_default_session_is_peer_only_for_a_stack_on_this_host_alone(run, tmp_path):
    """`auto`: peer sessions where nothing guards the router and no other host takes part;
    client sessions where the router's ACL, TLS or other hosts are involved."""
    assert {s["service"]: s["session"] for s in run["status"]} == {
        s: "peer" for s in ("simulator", "detector", "controller", "action_mapper", "recorder")}
    from robograft.launcher import auto_session

    class S:
        secure = insecure = False
        connect = router_access = tls = None
        endpoint = "tcp/127.0.0.1:7447"
    assert auto_session(S) == "peer"
    for attr, v in (("secure", True), ("insecure", True), ("connect", "tcp/192.0.2.1:7447"),
                    ("router_access", tmp_path), ("tls", tmp_path), ("endpoint", "tcp/0.0.0.0:7447")):
        s = type("S2", (S,), {attr: v})
        assert auto_session(s) == "client", attr
    assert Stack("pioneer", secure=True).session_mode == "client"
    assert Stack("pioneer").session_mode == "peer"


def test_late_commands_and_resent_frames_keep_the_run_identical_to_in_process(tmp_path, endpoint):
    """A command that misses its deadline makes the lockstep simulator send the frame again;
    the re-sent frame is the same frame (one render per tick: the camera noise comes from the
    episode's generator), so the run stays the in-process run, however late commands come."""
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    # The first 4 s of the episode (40 ticks, every one of them late): the property is per tick,
    # and each re-sent frame costs the detector a frame, so a whole episode is minutes on a busy machine.
    d = json.loads(scen.read_text())
    d["scenarios"][0]["timeout_s"] = 4.0
    scen.write_text(json.dumps(d))
    st = Stack("pioneer", endpoint=endpoint, rerun="off", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "approach",
                       "policy": "defined"},
               # a deadline shorter than the stack's hop: most ticks are sent two or more times
               extra_args={"simulator": ["--cmd-timeout", "0.002", "--retries", "2000"]})
    try:
        st.start()
        results = st.run_episodes(timeout=120)
    finally:
        paths = st.stop()
    frames, poses = {}, {}
    with open(paths["mcap"], "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["rg/pioneer/camera", "rg/pioneer/pose"]):
            d = msgpack.unpackb(m.data)
            if ch.topic.endswith("camera"):
                frames[d["tick"]] = frames.get(d["tick"], 0) + 1
            elif d["episode"] == 0:
                poses[d["tick"]] = (d["x"], d["y"])
    assert sum(n > 1 for n in frames.values()) > 0, "no frame was re-sent: the test did not test"
    local = Pipeline("pioneer", "defined", "approach").run(scenario_mod.load(str(scen))[0], 0)
    assert results[0]["outcome"] == local.outcome and results[0]["ticks"] == local.ticks
    assert [poses[t] for t in sorted(poses)] == [tuple(p) for p in local.path]
