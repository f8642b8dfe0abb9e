"""Inspecting a run: the Rerun blueprint (read back with rerun's own reader), the text log's
levels, camera frames stored as JPEG in the MCAP and decoded by the one reader, `--record`,
and the headless viewer's screenshot."""
from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest

from bus_schema import decode, header
from services import rerun_view
from services.recorder import McapRecorder, compress_frame, decompress_frame, read_messages

ROOT = Path(__file__).resolve().parent.parent


def blueprint_views(path) -> dict:
    """{view name: (class, origin, contents)} of the blueprint stored in an .rrd/.rbl file."""
    from rerun.chunk import RrdReader
    rd = RrdReader(str(path))
    bps = rd.blueprints()
    assert len(bps) == 1, f"{path}: {len(bps)} blueprints"
    views, contents = {}, {}
    for ch in rd.stream(store=bps[0]).collect().stream():
        for row in ch.to_record_batch().to_pylist():
            if "ViewBlueprint:display_name" in row:
                views[ch.entity_path] = (row["ViewBlueprint:class_identifier"][0], row["ViewBlueprint:space_origin"][0],
                                         row["ViewBlueprint:display_name"][0])
            if "ViewContents:query" in row:
                contents[ch.entity_path.removesuffix("/ViewContents")] = row["ViewContents:query"]
    return {name: (cls, origin, contents.get(e)) for e, (cls, origin, name) in views.items()}


def test_the_nao_blueprint_puts_map_and_camera_apart_and_the_two_observations_side_by_side(tmp_path):
    views = blueprint_views(rerun_view.save_blueprint(tmp_path / "bp.rbl", "nao"))
    by_origin = {}
    for name, (cls, origin, _) in views.items():
        by_origin.setdefault(origin, []).append((cls, name))
    assert by_origin["/nao/camera"] == [("2D", "nao camera and detections")]
    assert [c for c, _ in by_origin["/map"]] == ["2D"]  # the map: its own 2D space, not the camera's
    assert [c for c, _ in by_origin["/nao/events"]] == ["TextLog"]
    for base in ("/nao/obs", "/nao/obs_as/pioneer"):
        for obj in ("target", "obstacle"):
            (cls, name), = by_origin[f"{base}/{obj}"]
            assert cls == "TimeSeries" and name.startswith(obj)
            assert views[name][2] == [f"$origin/{f}" for f in ("x", "y", "visible")]
        assert views[next(n for c, n in by_origin[base])][2] == ["$origin/target/size", "$origin/obstacle/size"]
    assert len(views) == len(set(views)), "two views share a title"
    native = [n for n in views if views[n][1].startswith("/nao/obs/") or views[n][1] == "/nao/obs"]
    adapted = [n for n in views if "/obs_as/" in views[n][1]]
    assert all(n.endswith("(native)") for n in native) and all(n.endswith("(as Pioneer)") for n in adapted)
    for o in ("/nao/decision", "/nao/cmd"):
        assert [c for c, _ in by_origin[o]] == ["TimeSeries"]


def test_the_pioneer_blueprint_has_no_nao_views(tmp_path):
    views = blueprint_views(rerun_view.save_blueprint(tmp_path / "bp.rbl", "pioneer",
                                                      services=["detector", "controller", "action_mapper"]))
    origins = {o for _, o, _ in views.values()}
    assert {"/pioneer/camera", "/map", "/pioneer/obs/target", "/pioneer/obs/obstacle", "/pioneer/obs",
            "/pioneer/decision", "/pioneer/cmd", "/pioneer/events"} == origins


def test_events_that_go_wrong_stand_out_in_the_text_log():
    lv = rerun_view.event_level
    assert lv("episode_end", {"outcome": "crash"}) == "ERROR"
    assert lv("fault", {}) == "ERROR"
    assert lv("cmd_timeout", {}) == lv("swap") == lv("restart") == "WARN"
    assert lv("episode_end", {"outcome": "lost"}) == lv("episode_end", {"outcome": "timeout"}) == "WARN"
    assert lv("episode_end", {"outcome": "success"}) == lv("run_end") == "INFO"
    assert lv("episode_start") == "DEBUG"


def test_series_have_distinct_names_native_and_adapted():
    assert rerun_view.series_name("nao/obs/obstacle/size") == "obstacle size"
    assert rerun_view.series_name("nao/obs_as/pioneer/obstacle/size") == "obstacle size (as Pioneer)"


def _frame(kind: str):
    from sim import scenario as sc
    from sim.episode import Episode
    from sim.robots import make_robot
    robot, cam = make_robot(kind)
    ep = Episode(robot, cam)
    ep.reset(sc.load("combined")[0], 0)
    img = ep.render()
    h, w = img.shape[:2]
    d = {**header(3, 0.3, 3, 0, "simulator/x"), "width": w, "height": h, "encoding": "bgr8",
         "data": img.tobytes(), "camera_pose": [0.0] * 6}
    return img, d


@pytest.mark.parametrize("kind", ["pioneer", "nao"])
def test_a_recorded_frame_is_a_tenth_of_the_raw_one_and_shows_the_detector_the_same_blobs(kind):
    from services.detector import Detector
    img, d = _frame(kind)
    raw = msgpack.packb(d, use_bin_type=True)
    small = compress_frame(d)
    assert len(small) * 10 < len(raw), (len(small), len(raw))
    back = decompress_frame(msgpack.unpackb(small))
    assert back["encoding"] == "bgr8" and "jpeg_quality" not in back
    decode("rg/x/camera", msgpack.packb(back, use_bin_type=True))  # a valid bus sample again
    got = np.frombuffer(back["data"], np.uint8).reshape(img.shape)
    assert np.abs(got.astype(int) - img).mean() < 8  # the camera's own noise is of this order
    j = {"yaw": 0.0, "pitch": 0.0}
    a, b = Detector(kind).step(img, 0.0, j), Detector(kind).step(got, 0.0, j)
    for obj in ("target", "obstacle"):
        assert a[obj]["visible"] == b[obj]["visible"] == 1
        assert abs(a[obj]["x"] - b[obj]["x"]) < 2 / img.shape[1] and abs(a[obj]["y"] - b[obj]["y"]) < 2 / img.shape[0]
        assert abs(a[obj]["size"] - b[obj]["size"]) < 0.1 * a[obj]["size"]


def test_read_messages_decodes_jpeg_frames_and_can_leave_them_as_recorded(tmp_path):
    img, d = _frame("pioneer")
    rec = McapRecorder(tmp_path / "r.mcap", fsync_s=0)
    assert rec.write("rg/pioneer/camera", compress_frame(d), head=d)
    rec.write("rg/pioneer/decision", msgpack.packb({**header(0, 0.0, 0, 0, "c/x"), "forward": 1.0, "turn": 0.0}))
    rec.close()
    (k, f, _), (k2, dec, _) = list(read_messages(tmp_path / "r.mcap"))
    assert k == "rg/pioneer/camera" and f["encoding"] == "bgr8" and len(f["data"]) == img.size
    assert k2 == "rg/pioneer/decision" and dec["forward"] == 1.0
    (_, raw, _), _ = list(read_messages(tmp_path / "r.mcap", frames=False))
    assert raw["encoding"] == "jpeg" and raw["data"][:2] == b"\xff\xd8"


@pytest.mark.bus
@pytest.mark.parametrize("record", ["no-camera", "none"])
def test_record_choice_keeps_what_it_says(endpoint, tmp_path, record):
    from tests.test_recorder_faults import BLOCK, recorder, status_when
    out = tmp_path / "r.mcap"
    with recorder(endpoint, "t9", out, extra=["--record", record]) as (router, proc):
        _, d = _frame("pioneer")
        router.declare_publisher("rg/t9/camera", congestion_control=BLOCK).put(msgpack.packb(d, use_bin_type=True))
        router.declare_publisher("rg/t9/decision", congestion_control=BLOCK).put(
            msgpack.packb({**header(0, 0.0, 0, 0, "c/x"), "forward": 1.0, "turn": 0.0}))
        st = status_when(router, "t9", lambda st: sum(st["handled"].values()) >= 2)
        proc.terminate()
        assert proc.wait(15) == 0
    assert st["config"]["record"] == record
    if record == "none":
        assert not out.exists() and st["config"]["recording"]["path"] is None
    else:
        assert [k for k, _, _ in read_messages(out)] == ["rg/t9/decision"]
        assert st["config"]["recording"]["frames_left_out"] == 1


@pytest.mark.bus
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the hub's saved stream: read whole, as it says
def test_rerun_connect_sends_the_blueprint_to_the_viewer(tmp_path):
    """What the launcher does for `--rerun connect`: the layout goes to the viewer (here a
    rerun hub saving what it gets), and is read back from what the viewer received."""
    import socket
    import subprocess
    import time

    from robograft.rrd import rerun_binary
    from tests.conftest import free_port
    port, agg = free_port(), tmp_path / "agg.rrd"
    hub = subprocess.Popen([rerun_binary(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
                            "--save", str(agg)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + 30
        while True:  # the hub is up once its port takes a connection
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < t_end and hub.poll() is None, "the rerun hub did not come up"
                time.sleep(0.1)
        rerun_view.send_blueprint(f"rerun+http://127.0.0.1:{port}/proxy", "run-x", "nao")
        want = {"/nao/camera", "/map", "/nao/obs/target", "/nao/obs_as/pioneer/target", "/nao/events"}
        t_end, origins = time.monotonic() + 30, set()
        while time.monotonic() < t_end:  # the hub saves what it receives as it comes: wait for it there
            try:
                origins = {o for _, o, _ in blueprint_views(agg).values()}
            except Exception:  # noqa: BLE001 - not (wholly) written yet
                origins = set()
            if want <= origins:  # the file grows as the hub gets the blueprint: a part of it is not all of it
                break
            time.sleep(0.1)
    finally:
        hub.terminate()
        hub.wait(15)
    assert want <= origins
