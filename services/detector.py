"""Detector: HSV colour-blob detection -> the robot's native observation (thesis 2.2.1).

Per object: the largest blob of its colour gives x, y in [-1, 1] (image centre (0, 0),
-1 left / top), size = fraction of the image it covers, visible in {0, 1}. While an
object is out of view the last seen values are held and `time` counts the seconds since
it was last seen (the memory extension of thesis 3.3, "Combining behaviours"). The
Nao's observation adds the head yaw and pitch at which the object was last seen (4.3).

Thresholds are per camera: the detectors differ per robot so that they detect alike.

What it searches is the frame's views (sim.camera.Views): per object the part of the frame that
can show it, the same pixels as the whole frame's there. `--source camera` (the default) takes
them from the simulator's frames (their rectangles ride on each frame); `--source world` renders
them itself from the simulator's small `world` samples (the simulator's `--world`), as an
in-process run renders them, so the tick does not wait for a frame to cross the bus.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import cv2
import numpy as np

from bus_schema import OBS_FIELDS
from sim.camera import Views
from sim.geometric import Blobs

TIME_CAP = 60.0  # s: 'never seen' and 'seen long ago' look alike to every controller
RERUN_JPEG_QUALITY = 80  # camera frames in the .rrd: the same picture for a person, ~20x smaller
# Nao: joints and frames waiting for their other half (within runtime.JOIN_WINDOW ticks; a
# frame is a whole image, so fewer of those).
PENDING_JOINTS, PENDING_FRAMES = 64, 8


@dataclass(frozen=True)
class ColourRange:
    """One or two HSV boxes (red wraps around hue 0)."""
    boxes: tuple

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        m = None
        for lo, hi in self.boxes:
            mm = cv2.inRange(hsv, lo, hi)
            m = mm if m is None else cv2.bitwise_or(m, mm)
        return m


@dataclass(frozen=True)
class DetectorProfile:
    name: str
    colours: dict  # object -> ColourRange
    min_area_px: int = 6


def profile_of(body) -> DetectorProfile:
    """The detector profile a body declares (sim/bodies/<name>.yaml, `detector:`): its HSV boxes
    are tuned on that body's camera colour response."""
    return DetectorProfile(body.name, {o: ColourRange(body.detector[o]) for o in ("target", "obstacle")},
                           body.detector["min_area_px"])


class WorldViews:
    """A body's views rendered from `world` samples (bus_schema.WorldState), as Episode.views
    renders them in-process: the same camera, primitives, pose and noise draw, so the same pixels."""

    def __init__(self, body):
        from sim.camera import Camera
        self.body, self.camera, self._scene = body, Camera(body.camera), None

    def __call__(self, d: dict) -> Views:
        from sim.world import DETECTED, scene_primitives
        obstacle = d.get("obstacle")
        key = (tuple(d["target"]), None if obstacle is None else tuple(obstacle))
        if self._scene is None or self._scene[0] != key:
            self._scene = (key, scene_primitives(d["target"], obstacle))
        bg, objs = self._scene[1]
        n = d.get("noise")
        return self.camera.views(d["camera_pose"], bg, objs, DETECTED,
                                 (n["bank"], n["jitter"]) if n is not None else False)


class _Profiles(dict):
    """Body name -> its declared profile, read from the body file on first use."""

    def __missing__(self, name):
        from sim.bodies import load_body
        self[name] = p = profile_of(load_body(name))
        return p


PROFILES = _Profiles()


@dataclass
class _Memory:
    seen: bool = False
    t_seen: float = 0.0
    values: dict = field(default_factory=dict)


class Detector:
    """Pure core: image (+ head joints) and sim time in, observation sample body out."""

    def __init__(self, kind="pioneer", profile: DetectorProfile | None = None):
        """`kind`: a declared body (name, body file or Body), or an observation format
        ('pioneer' or 'nao') with a `profile`. The observation's format is the body's:
        with a head the Nao's, without one the Pioneer's."""
        from sim.bodies import BodyError, load_body
        try:
            body = load_body(kind)
        except BodyError as e:
            if kind not in OBS_FIELDS or profile is None:
                raise ValueError(f"unknown robot kind {kind!r}: {e}") from None
            self.kind, self.body = kind, None
        else:
            self.kind, self.body = body.obs_format, body
        self.profile = profile or profile_of(self.body)
        self.reset()

    def reset(self) -> None:
        self.memory = {obj: _Memory() for obj in self.profile.colours}
        self.last_blobs = {}

    def blobs(self, image) -> dict:
        """Largest blob per object: (cx, cy, area_px, bbox) or None. `image` is a whole BGR
        frame or its `sim.camera.Views`, where each object is looked for in its own part of
        the frame only (the same pixels, so the same blobs wherever no pixel outside that
        part has the object's colour: tests/test_views.py)."""
        if isinstance(image, Blobs):  # found from the geometry (sim.geometric.geometric_blobs), not the pixels
            m = self.profile.min_area_px
            return {obj: (b if b is not None and b[2] >= m else None)
                    for obj, b in ((o, image.blobs.get(o)) for o in self.profile.colours)}
        if isinstance(image, np.ndarray):
            hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
            return {obj: self._largest(cr.mask(hsv), 0, 0) for obj, cr in self.profile.colours.items()}
        out = {}
        for obj, cr in self.profile.colours.items():
            crop = image.crops.get(obj)
            out[obj] = None if crop is None else self._largest(cr.mask(cv2.cvtColor(crop[2], cv2.COLOR_BGR2HSV)),
                                                                crop[0], crop[1])
        return out

    def _largest(self, mask: np.ndarray, x0: int, y0: int):
        """The largest blob of `mask`, whose pixel (0, 0) is the frame's (x0, y0), in frame pixels."""
        # Label only the box around the mask's pixels: the components are the same,
        # and labelling costs in proportion to the area scanned.
        ox, oy, bw, bh = cv2.boundingRect(mask)
        if bw == 0:
            return None
        n, _, stats, cents = cv2.connectedComponentsWithStats(mask[oy:oy + bh, ox:ox + bw], connectivity=8)
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        area = int(stats[k, cv2.CC_STAT_AREA])
        if area < self.profile.min_area_px:
            return None
        ox, oy = ox + x0, oy + y0
        x, y, w, h = (int(v) for v in stats[k, :4])
        # Centroid in full-image pixels, as the same double a full-image labelling gives:
        # recover the integer coordinate sums and shift them exactly.
        sx = round(float(cents[k][0]) * area) + ox * area
        sy = round(float(cents[k][1]) * area) + oy * area
        return (sx / area, sy / area, area, (x + ox, y + oy, w, h))

    def step(self, image, t: float, joints: dict | None = None) -> dict:
        """`image`: a whole frame or its views (`blobs`)."""
        H, W = image.shape[:2] if isinstance(image, np.ndarray) else (image.height, image.width)
        blobs = self.blobs(image)
        self.last_blobs = blobs
        obs = {"kind": self.kind}
        for obj, b in blobs.items():
            m = self.memory[obj]
            if b is not None:
                cx, cy, area, _ = b
                m.seen, m.t_seen = True, t
                m.values = {"x": (cx - W / 2) / (W / 2), "y": (cy - H / 2) / (H / 2), "size": area / (W * H)}
                if self.kind == "nao":
                    m.values["yaw"] = float(joints["yaw"])
                    m.values["pitch"] = float(joints["pitch"])
                o = dict(m.values, time=0.0, visible=1)
            else:
                held = m.values if m.seen else {f: 0.0 for f in ("x", "y", "size", "yaw", "pitch")}
                o = {f: held.get(f, 0.0) for f in OBS_FIELDS[self.kind] if f not in ("time", "visible")}
                o["time"] = min(TIME_CAP, t - m.t_seen) if m.seen else TIME_CAP
                o["visible"] = 0
            obs[obj] = {f: (max(-1.0, min(1.0, float(o[f]))) if f in ("x", "y") else o[f]) for f in OBS_FIELDS[self.kind]}
        return obs


def log_detections(rr, robot: str, core: Detector, obs: dict) -> None:
    """The detected blobs boxed on the camera, and the observation plotted (Rerun)."""
    boxes = [(obj, b[3]) for obj, b in core.last_blobs.items() if b is not None]
    if boxes:
        rr.log(f"{robot}/camera/blobs", rr.rr.Boxes2D(
            array=[b for _, b in boxes], array_format=rr.rr.Box2DFormat.XYWH, labels=[o for o, _ in boxes],
            colors=[(255, 0, 0) if o == "target" else (0, 255, 0) for o, _ in boxes]))
    else:
        rr.log(f"{robot}/camera/blobs", rr.rr.Clear(recursive=False))
    for obj in ("target", "obstacle"):
        rr.scalars(f"{robot}/obs/{obj}", obs[obj])


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-detector", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--kind", default=None, help="robot kind whose camera this is (default: the robot name without digits)")
    p.add_argument("--source", choices=("camera", "world"), default="camera",
                   help="camera: search the simulator's frames; world: render the body's views from its world "
                        "samples (the simulator's --world), the frame off the tick's path")
    args = p.parse_args(argv)
    core = Detector(runtime.robot_kind(args))
    svc = runtime.Service("detector", args, {"kind": core.kind, "profile": core.profile.name})
    out = svc.publisher("obs")
    svc.on_episode(lambda d: core.reset())

    def observe(d, joints=None):
        img = np.frombuffer(d["data"], np.uint8).reshape(d["height"], d["width"], 3)
        # The simulator's views: the parts of the frame the in-process detector is given.
        views = d.get("views")
        if views is not None:
            frame = Views.of(img, {o: (views[o]["x"], views[o]["y"], views[o]["w"], views[o]["h"]) if o in views else None
                                   for o in core.profile.colours})
        obs = core.step(img if views is None else frame, d["stamp"], joints)
        out.put(obs, d["stamp"], d["tick"], d["episode"])
        rr = svc.rerun
        if rr.on:
            if rr.camera:  # JPEG: a 230 KB frame is about 10 KB in the .rrd (services.rerun_view)
                rr.log(f"{svc.robot}/camera", rr.rr.Image(img, color_model="BGR").compress(jpeg_quality=RERUN_JPEG_QUALITY))
            log_detections(rr, svc.robot, core, obs)
        return obs

    if args.source == "world":
        if core.body is None:
            p.error(f"--source world renders a declared body's view; {args.kind!r} is an observation format")
        render = WorldViews(core.body)

        def from_world(d):
            obs = core.step(render(d), d["stamp"], d.get("joints"))
            out.put(obs, d["stamp"], d["tick"], d["episode"])
            rr = svc.rerun
            if rr.on:
                log_detections(rr, svc.robot, core, obs)
        svc.subscribe("world", from_world)
        return svc.run()

    def again(topic, d, obs):
        # A re-sent frame is the same image at the same time: the same observation.
        if topic == "camera":
            out.put(obs, d["stamp"], d["tick"], d["episode"])

    if core.body is not None and core.body.head:
        # A Nao frame is taken at the head angles of the joints sample of the same tick. The
        # two come on different keys and their callbacks race: the join completes the pair,
        # so an observation never carries the angles of another tick.
        svc.join({"joints": PENDING_JOINTS, "camera": PENDING_FRAMES},
                 lambda s: observe(s["camera"], s["joints"]), again=again)
    else:
        svc.subscribe("camera", observe)
    return svc.run()


if __name__ == "__main__":
    from services.runtime import service_main
    service_main(main)  # exits without the interpreter's finalization: services/runtime.exit_process
