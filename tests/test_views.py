"""The detector's views of a frame (sim.camera.Camera.views): only the parts of the frame that
can show an object are put through the lens, given noise and searched, and they must be the
same pixels as those parts of the whole render, so that the detections are the same.

Frames: random camera poses around the target in the shipped worlds, for every declared body
(close enough to fill the frame, far enough to lose the ball, looking past the target, tilted).
"""
from __future__ import annotations

import math

import cv2
import msgpack
import numpy as np
import pytest

from bus_schema import DecodeError, decode, key
from robograft.pipeline import Pipeline
from services.detector import Detector
from sim import scenario
from sim.bodies import known_bodies
from sim.camera import Views
from sim.episode import Episode
from sim.robots import make_robot
from sim.world import DETECTED

FRAMES = 60  # per body


def _poses(body: str, n: int, seed: int = 3):
    """(episode, camera pose) pairs: the body's episode reset on a shipped scenario, and a camera
    pose around its target."""
    bot, cfg = make_robot(body)
    ep = Episode(bot, cfg)
    rng = np.random.default_rng(seed)
    scs = scenario.load("combined") + scenario.load("approach")
    for i in range(n):
        s = scs[i % len(scs)]
        ep.reset(s, i)
        tx, ty, _ = s.target
        d, a = rng.uniform(0.1, 3.0), rng.uniform(-math.pi, math.pi)
        x, y = tx + d * math.cos(a), ty + d * math.sin(a)
        p = ep.robot.camera_pose()
        yield ep, (x, y, p[2] + rng.normal(0, 0.1), math.atan2(ty - y, tx - x) + rng.normal(0, 0.5),
                   p[4] + rng.normal(0, 0.3), rng.normal(0, 0.05))


@pytest.mark.parametrize("body", known_bodies())
def test_views_are_the_same_pixels_as_the_whole_frame_and_give_the_same_blobs(body):
    det = Detector(body)
    seen = {o: 0 for o in DETECTED}
    for i, (ep, pose) in enumerate(_poses(body, FRAMES)):
        cam, bg, objs = ep.camera, ep.world.background, ep.world.objects
        cam.reseed(i)
        whole = cam.render(pose, bg, objs)
        after_whole = cam.rng.bit_generator.state
        cam.reseed(i)
        views = cam.views(pose, bg, objs, DETECTED)
        assert cam.rng.bit_generator.state == after_whole, "the views drew other noise than the frame"
        crops = Views.of(whole, views.rois())
        for o in DETECTED:
            a, b = views.crops[o], crops.crops[o]
            assert (a is None) == (b is None)
            if a is not None:
                assert a[:2] == b[:2] and np.array_equal(a[2], b[2]), f"frame {i}: {o}'s view differs from the frame"
            # every pixel of the object, and its neighbours, are inside its view (by construction)
            only = cam.render(pose, bg, objs, only=o)[:, :, 0]
            # the object's pixels and their neighbours: a pixel the noise puts in the object's
            # colour box beside its blob joins the blob in the whole frame, so in the view too
            mask = cv2.dilate((only > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            if mask.any():
                seen[o] += 1
                assert a is not None, f"frame {i}: {o} is in the frame but has no view"
                x, y, w, h = views.rois()[o]
                assert not mask[:y].any() and not mask[y + h:].any() and not mask[:, :x].any() and not mask[:, x + w:].any()
                assert cam.coverage(pose, bg, objs, o) == int(np.count_nonzero(only > 127))
        assert det.blobs(views) == det.blobs(whole), f"frame {i}: the views' blobs differ from the frame's"
    # the poses did show both objects, and did not always
    assert all(0 < n < FRAMES for n in seen.values()), seen


def test_a_full_views_render_is_the_whole_frame_with_its_crops():
    ep = next(_poses("nao", 1))[0]
    ep.camera.reseed(7)
    v = ep.views(full=True)
    ep.camera.reseed(7)
    assert np.array_equal(v.frame, ep.render())
    assert v.rois() == Views.of(v.frame, v.rois()).rois()


def test_an_episode_is_the_same_with_or_without_the_whole_frame():
    """The pipeline renders the whole frame only for an `on_tick` caller; the run is the same."""
    s = scenario.load("combined")[1]
    frames = []
    a = Pipeline("nao").run(s, 0, record=True)
    b = Pipeline("nao").run(s, 0, record=True, on_tick=lambda ep, img, *_: frames.append(img.shape))
    assert a.outcome == b.outcome and a.path == b.path and a.steps == b.steps
    assert frames and set(frames) == {(240, 320, 3)}


def test_views_outside_the_frame_are_refused():
    with pytest.raises(ValueError, match="not inside the 8x4 frame"):
        Views.of(np.zeros((4, 8, 3), np.uint8), {"target": (6, 0, 3, 2)})
    h = dict(seq=0, stamp=0.0, tick=0, episode=0, source="s", schema=1)
    d = {**h, "width": 4, "height": 2, "encoding": "bgr8", "data": bytes(24), "camera_pose": [0.0] * 6,
         "views": {"target": {"x": 1, "y": 0, "w": 3, "h": 2}}}
    k = key("pioneer", "camera")
    assert decode(k, msgpack.packb(d))["views"] == {"target": {"x": 1, "y": 0, "w": 3, "h": 2}}
    d["views"]["target"]["w"] = 4
    with pytest.raises(DecodeError, match="views.target"):
        decode(k, msgpack.packb(d))
    d["views"] = {"pages": {"x": 0, "y": 0, "w": 1, "h": 1}}
    with pytest.raises(DecodeError, match="views"):
        decode(k, msgpack.packb(d))


# ---- the world sample: a body's views rendered where the frame is not ----------------------
SCRIPT = [{"forward": 1.0, "v": 0.4}] * 12 + [{"turn": 0.6, "w": 0.8, "forward": 0.3, "v": 0.1}] * 12


@pytest.mark.parametrize("body", known_bodies())
def test_views_rendered_from_the_world_sample_are_the_frames_views(body):
    """A detector rendering from the simulator's `world` samples (services.detector.WorldViews)
    gives, tick by tick, the observation of one searching the simulator's frame and its views."""
    from bus_schema import encode
    from services.detector import WorldViews
    from services.simulator import SimulatorCore
    from sim.bodies import load_body
    core = SimulatorCore(body, [s for s in scenario.load("combined") if s.name == "combined-3"], 1)
    assert core.next_episode()
    by_frame, by_world, render = Detector(body), Detector(body), WorldViews(load_body(body))
    visible = 0
    for k in range(len(SCRIPT)):
        img, rois, noise, cam_pose, _ = core.frame()
        joints = core.joints()
        d = core.world_state(noise, cam_pose, joints)
        sample = decode(key(body, "world"), encode(key(body, "world"), {**_header(k), **d}))  # as the bus carries it
        a = by_frame.step(Views.of(img, rois), core.stamp, joints)
        b = by_world.step(render(sample), core.stamp, sample.get("joints"))
        assert a == b, f"tick {k}"
        visible += a["target"]["visible"]
        core.step({"kind": core.cmd_format, **SCRIPT[k]})
    assert 0 < visible, "the target was never in view: the test did not test"


def _header(k: int) -> dict:
    return dict(seq=k, stamp=0.1 * k, tick=k, episode=0, source="sim/test", schema=1)


@pytest.mark.bus
@pytest.mark.parametrize("robot", ["pioneer", "nao"])
def test_a_stack_whose_detector_renders_from_world_samples_runs_as_in_process(tmp_path, robot):
    """The simulator's --world and the detector's --source world: the tick's obs comes from the
    small world sample, and the lockstep run is the in-process run pose for pose."""
    from mcap.reader import make_reader

    from robograft.launcher import Stack
    from tests.conftest import free_port, write_scenarios
    scen = write_scenarios(tmp_path / "one.json", ["combined-3"], source="combined")
    d = __import__("json").loads(scen.read_text())
    d["scenarios"][0]["timeout_s"] = 6.0  # 60 ticks: the property is per tick
    scen.write_text(__import__("json").dumps(d))
    st = Stack(robot, endpoint=f"tcp/127.0.0.1:{free_port()}", rerun="save", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "combined",
                       "policy": "defined", "adapter": "geometric"},
               extra_args={"simulator": ["--world"], "detector": ["--source", "world"]})
    try:
        st.start()
        results = st.run_episodes(timeout=180)
    finally:
        paths = st.stop()
    kw = {"adapter": "geometric"} if robot == "nao" else {}
    local = Pipeline(robot, "defined", "combined", **kw).run(scenario.load(str(scen))[0], 0)
    assert [(r["outcome"], r["ticks"]) for r in results] == [(local.outcome, local.ticks)]
    poses, worlds, frames = {}, set(), set()
    with open(st.run_dir / f"{robot}.mcap", "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=[f"rg/{robot}/{k}" for k in ("pose", "world", "camera")]):
            p = msgpack.unpackb(m.data)
            if ch.topic.endswith("world"):
                worlds.add(p["tick"])
            elif ch.topic.endswith("camera"):
                frames.add(p["tick"])
            else:
                poses[p["tick"]] = (p["x"], p["y"])
    assert len(worlds) == local.ticks + 1  # and the final pose's
    # the frames still reach the recording and the viewer, from the simulator's frame thread
    assert frames and frames <= worlds
    from rerun.chunk import RrdReader
    store = RrdReader(paths["rrd"]).stream().collect()
    cams = [ch.to_record_batch() for ch in store.stream().filter(content=f"/{robot}/camera")]
    assert cams and all("EncodedImage:blob" in b.schema.names for b in cams)
    assert [poses[t] for t in sorted(poses)] == [tuple(p) for p in local.path]
