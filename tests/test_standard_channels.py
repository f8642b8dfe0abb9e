"""The recording's standard channels (services/standard_channels.py): Rerun's own MCAP importer
(`rerun mcap convert`) and a plain protobuf reader decode them as images, transforms, scalars
and text, not blobs; the raw msgpack channels beside them are unchanged, byte for byte; and a
Nao episode's file grows by at most 15 % with them."""
import math
import subprocess

import msgpack
import numpy as np
import pytest

from bus_schema import decode, encode, header, key
from services import standard_channels as sc
from services.recorder import McapRecorder, compress_frame, read_messages
from tests.conftest import write_scenarios

SRC = "simulator/simulator"
VIEWED = ("camera", "camera_tf", "joints", "pose", "tf", "obs", "decision", "cmd", "events")


def record_nao(path, scen, standard: str = sc.DEFAULT):
    """The Nao approach episodes of a scenario file in-process (one per scenario, numbered from
    0), each sample put through the recorder service's own steps (encode, JPEG the frame,
    McapRecorder.write, StandardChannels.write, then finish). Returns the last episode's result."""
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    rec = McapRecorder(path, fsync_s=0.5)
    view = sc.StandardChannels(rec.write_view, standard)
    seq, clock = {}, [1_700_000_000_000_000_000]

    episode = [0]

    def put(topic, body, stamp, tick):
        k = key("nao", topic)
        d = header(seq.get(k, 0), stamp, tick, episode[0], SRC)
        d.update(body)
        seq[k] = seq.get(k, 0) + 1
        payload = encode(k, d)
        d = decode(k, payload)
        if topic == "camera":
            payload = compress_frame(d)
        clock[0] += 1_000_000
        assert rec.write(k, payload, clock[0], head=d)
        view.write(k, d, clock[0], msgpack.unpackb(payload)["data"] if topic == "camera" else None)

    def on_tick(ep, img, obs, dec, cmd):
        t, k = ep.t, ep.tick
        j = ep.robot.joints()
        put("joints", {"yaw": float(j["yaw"]), "pitch": float(j["pitch"])}, t, k)
        h, w = img.shape[:2]
        put("camera", {"width": w, "height": h, "encoding": "bgr8", "data": img.tobytes(),
                       "camera_pose": [float(a) for a in ep.robot.camera_pose()]}, t, k)
        put("pose", {k_: float(v) for k_, v in ep.robot.pose().items()}, t, k)
        put("obs", obs, t, k)
        put("decision", dec, t, k)
        put("cmd", cmd, t, k)

    pipe = Pipeline("nao", "defined", "approach")
    for i, s in enumerate(scenario_mod.load(str(scen))):
        episode[0] = i
        put("events", {"event": "episode_start", "text": "start", "data": {"scenario": s.name, "episode": i}}, 0.0, 0)
        res = pipe.run(s, 0, on_tick=on_tick)
        put("events", {"event": "episode_end", "text": "end",
                       "data": {"scenario": s.name, "episode": i, "outcome": res.outcome}}, res.time_s, res.ticks)
    rec.close()
    assert rec.fault is None and view.stats["errors"] == 0, view.stats
    if view.enabled:
        sc.finish(path, rec.stats)
    return res, rec.stats


def raw_records(path) -> list:
    """Every message of the raw channels, as the file holds it."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        return [(ch.topic, m.data, m.log_time, m.publish_time, m.sequence)
                for _, ch, m in make_reader(f).iter_messages() if ch.message_encoding == "msgpack"]


def rerun_entities(mcap, tmp_path) -> dict:
    """entity path -> {column name: [values of each row]} of what Rerun's MCAP importer makes of
    the file (its data columns; the per-channel static description left out)."""
    from rerun.chunk import RrdReader

    from robograft.rrd import rerun_binary
    rrd = tmp_path / "converted.rrd"
    r = subprocess.run([rerun_binary(), "mcap", "convert", str(mcap), "-o", str(rrd)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    rows: dict = {}
    for ch in RrdReader(str(rrd)).stream().collect().stream():
        if ch.is_static:
            continue
        b = ch.to_record_batch()
        names = [n for n in b.schema.names if ":" in n]  # components ("Archetype:field"), not row ids, timelines
        cols = {n: b.column(n).to_pylist() for n in names}
        for i, t in enumerate(b.column("message_log_time").to_pylist()):
            rows.setdefault(str(ch.entity_path), []).append((t, {n: (cols[n][i] or [None])[0] for n in names}))
    out: dict = {}
    for ent, rs in rows.items():  # the rows in the order they were logged, whatever the chunks' order
        rs.sort(key=lambda r: r[0])
        for _, r in rs:
            for n, v in r.items():
                out.setdefault(ent, {}).setdefault(n, []).append(v)
    return out


def _by_tick(path, topic):
    return {d["tick"]: d for _, d, _ in read_messages(path, topics=[key("nao", topic)])}


@pytest.fixture(scope="module")
def nao_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("standard")
    scen = write_scenarios(tmp / "one.json", ["approach-5"])
    out = {}
    for standard in ("none", "all"):
        path = tmp / f"nao-{standard}.mcap"
        res, stats = record_nao(path, scen, standard)
        out[standard] = {"path": path, "stats": stats, "res": res}
    return tmp, out


def test_the_raw_channels_are_the_same_records_with_the_standard_ones_beside_them(nao_run):
    _, runs = nao_run
    assert runs["none"]["stats"].get("chunked") is None  # no standard channel: the file as before
    chunked = runs["all"]["stats"]["chunked"]
    assert chunked["messages"] > chunked["messages"] // 2 > 0 and not chunked["was_cut"]
    assert raw_records(runs["all"]["path"]) == raw_records(runs["none"]["path"])
    from mcap.reader import make_reader
    with open(runs["all"]["path"], "rb") as f:
        summary = make_reader(f).get_summary()
    topics = [c.topic for c in summary.channels.values()]
    assert len(topics) == len(set(topics)) == 2 * 7 + 2, topics  # each raw channel, its standard one, tf, camera_tf
    # read_messages and replay see the raw channels only
    assert {k for k, _, _ in read_messages(runs["all"]["path"])} == {key("nao", t) for t in
                                                                    ("events", "joints", "camera", "pose", "obs",
                                                                     "decision", "cmd")}


def test_a_nao_episode_grows_by_at_most_15_percent_with_the_standard_channels(nao_run):
    _, runs = nao_run
    before, after = (runs[s]["path"].stat().st_size for s in ("none", "all"))
    ticks = runs["all"]["res"].ticks
    assert ticks >= 100  # a whole episode: most of its bytes are frames
    assert after <= 1.15 * before, f"{before} -> {after} bytes ({after / before - 1:+.1%})"


def test_rerun_imports_images_transforms_scalars_and_text_not_blobs(nao_run):
    import cv2
    tmp, runs = nao_run
    path = runs["all"]["path"]
    ents = rerun_entities(path, tmp)
    views = {e: c for e, c in ents.items() if e.startswith("/view/")}
    assert set(views) == {f"/view/nao/{t}" for t in VIEWED}
    blobs = sorted(e for e, c in views.items() if "McapMessage:data" in c)
    assert blobs == [], f"shown as raw blobs: {blobs}"
    assert "McapMessage:data" in ents["/rg/nao/obs"]  # the raw msgpack beside them stays what it is
    ticks = runs["all"]["res"].ticks

    cam = views["/view/nao/camera"]
    assert set(cam["EncodedImage:media_type"]) == {"image/jpeg"} and len(cam["EncodedImage:blob"]) == ticks
    raw_frames = [d for _, d, _ in read_messages(path, topics=[key("nao", "camera")], frames=False)]
    assert [bytes(b) for b in cam["EncodedImage:blob"]] == [bytes(d["data"]) for d in raw_frames]
    img = cv2.imdecode(np.frombuffer(bytes(cam["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (240, 320, 3)

    dec = _by_tick(path, "decision")
    rows = views["/view/nao/decision"]["robograft.Decision:message"]
    assert len(rows) == ticks
    assert {r["tick"]: (r["forward"], r["turn"]) for r in rows} == {t: (d["forward"], d["turn"]) for t, d in dec.items()}
    obs = _by_tick(path, "obs")
    rows = views["/view/nao/obs"]["robograft.NaoObservation:message"]
    for r in rows:
        o = obs[r["tick"]]
        for obj in ("target", "obstacle"):
            assert r[obj] == {f: (bool(v) if f == "visible" else v) for f, v in o[obj].items()}, (r["tick"], obj)
    cmd = views["/view/nao/cmd"]["robograft.NaoCommand:message"]
    assert all(isinstance(r[f], float) for r in cmd for f in ("forward", "strafe", "turn"))

    pose = _by_tick(path, "pose")
    tf = views["/view/nao/tf"]
    assert set(tf["Transform3D:parent_frame"]) == {"world"} and set(tf["Transform3D:child_frame"]) == {"nao/base_link"}
    xy = np.array([t[:2] for t in tf["Transform3D:translation"]])  # Rerun keeps them as float32
    assert np.allclose(xy, [(pose[t]["x"], pose[t]["y"]) for t in sorted(pose)], atol=1e-6, rtol=0)
    assert [r["heading"] for r in views["/view/nao/pose"]["robograft.Pose:message"]] == \
        [pose[t]["heading"] for t in sorted(pose)]
    # the robot's heading as the transform's rotation: about z by the heading
    q = np.array(tf["Transform3D:quaternion"], np.float64)
    heading = np.array([pose[t]["heading"] for t in sorted(pose)])
    assert np.allclose(q[:, :2], 0) and np.allclose(q[:, 2:], np.c_[np.sin(heading / 2), np.cos(heading / 2)], atol=1e-6)

    # the camera's pose as a transform into an optical frame (x right, y down, z forward)
    from sim.camera import rotation
    ctf = views["/view/nao/camera_tf"]
    assert set(ctf["Transform3D:parent_frame"]) == {"world"} and set(ctf["Transform3D:child_frame"]) == {"nao/camera"}
    assert len(ctf["Transform3D:quaternion"]) == ticks
    for frame, t, q in zip(raw_frames, ctf["Transform3D:translation"], ctf["Transform3D:quaternion"]):
        x, y, z, yaw, pitch, roll = frame["camera_pose"]
        assert np.allclose(t, (x, y, z), atol=1e-6, rtol=0)
        qx, qy, qz, qw = q
        R = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                      [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                      [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])
        assert np.allclose(R, rotation(yaw, pitch, roll).T, atol=1e-5)  # columns: right, down, forward
    assert views["/view/nao/events"]["TextLog:text"] == ["start", "end"]


def test_the_schemas_in_the_file_decode_every_standard_message(nao_run):
    """What Foxglove does with a protobuf channel: build the message from the schema the file
    carries (a FileDescriptorSet) and decode; the values are the raw samples'."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from google.protobuf.json_format import MessageToDict
    from mcap.reader import make_reader
    _, runs = nao_run
    path = runs["all"]["path"]
    got: dict = {}
    with open(path, "rb") as f:
        for schema, ch, m in make_reader(f).iter_messages():
            if ch.message_encoding == "msgpack":
                continue
            assert ch.topic.startswith("view/nao/") and ch.message_encoding == schema.encoding == "protobuf"
            pool = descriptor_pool.DescriptorPool()
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            for fd in fds.file:
                pool.Add(fd)
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            got.setdefault((ch.topic, schema.name), []).append(
                MessageToDict(cls.FromString(m.data), preserving_proto_field_name=True))
    names = {t: n for t, n in got}
    assert names == {"view/nao/camera": "foxglove.CompressedImage", "view/nao/tf": "foxglove.FrameTransform",
                     "view/nao/camera_tf": "foxglove.FrameTransform",
                     "view/nao/events": "foxglove.Log", "view/nao/pose": "robograft.Pose",
                     "view/nao/joints": "robograft.Joints", "view/nao/obs": "robograft.NaoObservation",
                     "view/nao/decision": "robograft.Decision", "view/nao/cmd": "robograft.NaoCommand"}
    joints = _by_tick(path, "joints")
    rows = got[("view/nao/joints", "robograft.Joints")]
    assert [(r.get("yaw", 0.0), r.get("pitch", 0.0)) for r in rows] == [(joints[t]["yaw"], joints[t]["pitch"])
                                                                        for t in sorted(joints)]
    cams = got[("view/nao/camera", "foxglove.CompressedImage")]
    assert {c["format"] for c in cams} == {"jpeg"} and {c["frame_id"] for c in cams} == {"nao/camera"}
    # the image's frame is the one the camera's transform names, so a 3D panel places it
    ctf = got[("view/nao/camera_tf", "foxglove.FrameTransform")]
    assert len(ctf) == len(cams) and {c["child_frame_id"] for c in ctf} == {"nao/camera"}


def test_the_derived_schemas_follow_the_sample_types():
    from bus_schema import samples as S
    obs = sc.proto_schema(S.NaoObservation)
    assert obs.name == "robograft.NaoObservation"
    d = {"target": {"x": 0.5, "y": -0.25, "size": 0.1, "time": 3.0, "visible": 1, "yaw": 0.2, "pitch": -0.1},
         "obstacle": {"x": 0.0, "y": 0.0, "size": 0.0, "time": 0.0, "visible": False, "yaw": 0.0, "pitch": 0.0},
         "stamp": 1.5, "tick": 15, "episode": 2, "seq": 9, "source": "detector/detector", "kind": "nao", "schema": 1}
    back = obs.decode(obs.encode(d))
    assert back["target"] == {**d["target"], "visible": True} and back["tick"] == "15"  # int64 as JSON says it
    assert set(back) == {"target", "obstacle", "stamp", "tick", "episode"}
    with pytest.raises(ValueError, match="choose one of all, no-camera, none"):
        sc.StandardChannels(lambda *a: True, "preview")


def test_a_cut_recording_is_chunked_up_to_its_last_whole_record(nao_run, tmp_path):
    _, runs = nao_run
    src = runs["none"]["path"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src[: len(src) // 2])
    got = sc.chunk_for_viewers(cut)
    assert got["was_cut"] and got["messages"] > 0
    kept = raw_records(cut)
    assert kept == raw_records(runs["none"]["path"])[: len(kept)] and len(kept) == got["messages"]


@pytest.mark.bus
def test_the_nao_stacks_recorder_writes_every_standard_channel_and_chunks_the_file(tmp_path):
    """Over the bus: the recorder service of `robograft up nao` writes a standard channel beside
    every raw one that has one (the adapter's obs_as/pioneer and the gaze's head_cmd too),
    chunks the finished file, and Rerun's importer shows none of them as a blob."""
    import json

    from mcap.reader import make_reader

    from robograft.launcher import Stack
    from tests.conftest import free_port
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    d = json.loads(scen.read_text())
    d["scenarios"][0]["timeout_s"] = 2.0  # 20 ticks
    scen.write_text(json.dumps(d))
    st = Stack("nao", endpoint=f"tcp/127.0.0.1:{free_port()}", rerun="off", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "approach",
                       "policy": "defined"})
    try:
        st.start()
        results = st.run_episodes(timeout=120)
        status = {s["service"]: s for s in st.status()}
    finally:
        paths = st.stop()
    assert len(results) == 1
    view = status["recorder"]["config"]["recording"]["standard_channels"]
    assert view["camera"] == "all" and view["errors"] == 0 and view["written"] > 0, view
    with open(paths["mcap"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.chunk_indexes, "the finished recording was not chunked"
        topics = [c.topic for c in summary.channels.values()]
        assert len(topics) == len(set(topics)), "a channel registered twice"
        assert len(summary.schemas) == len({s.name for s in summary.schemas.values()})
        counts: dict = {}
        for _, ch, _m in reader.iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
    raw = {t.split("/", 2)[2]: n for t, n in counts.items() if t.startswith("rg/")}
    std = {t.split("/", 2)[2]: n for t, n in counts.items() if t.startswith("view/")}
    assert {"camera", "joints", "pose", "obs", "obs_as/pioneer", "decision", "cmd", "head_cmd", "events"} <= set(raw)
    assert std == {**raw, "tf": raw["pose"], "camera_tf": raw["camera"]}  # one standard message per valid raw one (all valid here)
    ents = rerun_entities(paths["mcap"], tmp_path)
    blobs = sorted(e for e, c in ents.items() if e.startswith("/view/") and "McapMessage:data" in c)
    assert blobs == [] and "EncodedImage:blob" in ents["/view/nao/camera"]
    assert "robograft.PioneerObservation:message" in ents["/view/nao/obs_as/pioneer"]


@pytest.mark.bus
def test_the_live_view_serves_a_frame_over_the_foxglove_websocket_protocol(endpoint, tmp_path):
    """`--foxglove PORT` (what `up --foxglove` gives the recorder): a Foxglove WebSocket client
    sees the standard channels advertised, subscribes to the camera and receives a frame it
    decodes as the foxglove.CompressedImage of what was sent."""
    import json
    import struct
    import time

    import cv2
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from websockets.sync.client import connect

    from tests.conftest import free_port
    from tests.test_recorder_faults import BLOCK, camera, recorder
    port = free_port()
    with recorder(endpoint, "t9", tmp_path / "live.mcap", extra=["--foxglove", str(port)]) as (router, proc):
        pub = router.declare_publisher("rg/t9/camera", congestion_control=BLOCK)
        ws, t_end, seq = None, time.monotonic() + 30, 0
        while ws is None:  # the server is up once the recorder is; connecting may still race it
            try:
                ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5)
            except OSError:
                assert time.monotonic() < t_end, "the Foxglove server did not come up"
                time.sleep(0.1)  # waiting for the server's port
        with ws:
            channels, got = {}, None
            while got is None:
                assert time.monotonic() < t_end, f"no frame within 30 s (channels seen: {sorted(channels)})"
                pub.put(msgpack.packb(camera(seq), use_bin_type=True))  # channels appear with their first message
                seq += 1
                try:
                    m = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(m, str):
                    d = json.loads(m)
                    if d.get("op") == "advertise":
                        for ch in d["channels"]:
                            channels[ch["topic"]] = ch
                        if "view/t9/camera" in channels:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                                {"id": 7, "channelId": channels["view/t9/camera"]["id"]}]}))
                elif m[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                    sub_id, _log_ns = struct.unpack_from("<IQ", m, 1)
                    assert sub_id == 7
                    got = m[13:]
        proc.terminate()
        assert proc.wait(15) == 0, proc.stdout.read()
    cam = channels["view/t9/camera"]
    assert cam["encoding"] == "protobuf" and cam["schemaName"] == "foxglove.CompressedImage"
    import base64
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(cam["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    msg = message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.CompressedImage")).FromString(got)
    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
    assert msg.format == "jpeg" and img.shape == (80, 80, 3)


def test_the_camera_transform_is_the_cameras_rotation_for_any_pose():
    """camera_frame's quaternion (what camera_transform writes), back to a matrix, is
    sim.camera.rotation's transpose (the camera's right, down, forward in the world) for any yaw,
    pitch and roll: every branch of the conversion (a trace above 0, and each diagonal element
    the largest)."""
    import random

    from sim.camera import rotation
    rng = random.Random(7)
    branches = set()
    for _ in range(2000):
        yaw, pitch, roll = rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5), rng.uniform(-math.pi, math.pi)
        t, (qx, qy, qz, qw) = sc.camera_frame([1.0, -2.0, 0.5, yaw, pitch, roll])
        assert math.isclose(qx ** 2 + qy ** 2 + qz ** 2 + qw ** 2, 1.0, rel_tol=1e-9)
        R = np.array([[1 - 2 * (qy ** 2 + qz ** 2), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                      [2 * (qx * qy + qz * qw), 1 - 2 * (qx ** 2 + qz ** 2), 2 * (qy * qz - qx * qw)],
                      [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx ** 2 + qy ** 2)]])
        Rt = rotation(yaw, pitch, roll).T
        assert np.allclose(R, Rt, atol=1e-9)
        branches.add("trace" if np.trace(Rt) > 0 else int(np.argmax(np.diag(Rt))))
        assert t == (1.0, -2.0, 0.5)
    assert branches == {"trace", 0, 1, 2}
