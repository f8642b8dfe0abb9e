"""Gaze: the Nao's head follows its object of interest, a tenth of the way each observation.

Thesis 4.3.2: "In the situation of the Nao, it is programmed to turn its head a tenth of
the way towards the center of the observation from where it is currently looking every
time a new observation comes (approx every 100ms)." And 5.3.3: "the Nao head is made to
move to look towards its target of interest at every new observation."

The object's image position (x, y in [-1, 1], thesis 2.2.1) is turned into the angle it
makes with the optical axis through the camera's field of view,
    yaw offset = -atan(x tan(hfov / 2)),   pitch offset = atan(y tan(vfov / 2)),
(x > 0 is right of centre, so the head turns right, to negative yaw; y > 0 is below it,
so the head pitches down, to positive pitch), and the head target moves `gain` (0.1) of
that offset from where the head is now.

When the object is not in view the thesis says nothing; what the head does then is
`lost`, applied once the object has been out of view for `lost_after_s`:
  hold    keep the last head target: the head stays where it last saw the object, and the
          observation's held yaw and pitch keep telling where that was (the default: it
          adds no behaviour the thesis does not describe);
  centre  move `gain` of the way back to (centre_yaw, centre_pitch) each observation;
  scan    sweep the yaw between +/- scan_yaw_deg at scan_speed_deg_s, pitch at
          scan_pitch_deg, starting towards the side where the object was last seen
          and turning back at each end.
Within `lost_after_s` the head holds: a jolt of the walk that drops the object for a frame
or two must not send the head away.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from sim.nao import NAO_CAMERA, NaoConfig

LOST_MODES = ("hold", "centre", "scan")
PENDING = 64  # samples per key waiting for their pair (within runtime.JOIN_WINDOW ticks)


@dataclass(frozen=True)
class GazeConfig:
    gain: float = 0.1
    """Fraction of the way to the object's image position per observation (thesis 4.3.2)."""
    track: str = "target"
    """Which object of the observation the head follows."""
    hfov_deg: float = NAO_CAMERA.hfov_deg
    """The camera's field of view, to turn image positions into angles."""
    vfov_deg: float = NAO_CAMERA.vfov_deg
    lost: str = "hold"
    """hold | centre | scan: what the head does when the object is out of view."""
    lost_after_s: float = 0.5
    """Seconds out of view before `lost` applies; the head holds until then."""
    centre_yaw_deg: float = 0.0
    centre_pitch_deg: float = 0.0
    scan_yaw_deg: float = 60.0
    scan_pitch_deg: float = 0.0
    scan_speed_deg_s: float = 30.0
    yaw_limits_deg: tuple = NaoConfig.yaw_limits_deg
    pitch_limits_deg: tuple = NaoConfig.pitch_limits_deg

    def __post_init__(self):
        if self.lost not in LOST_MODES:
            raise ValueError(f"GazeConfig.lost = {self.lost!r}; expected one of {', '.join(LOST_MODES)}")
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f"GazeConfig.gain = {self.gain!r}; expected 0 < gain <= 1")
        if not 0.0 < self.scan_yaw_deg <= self.yaw_limits_deg[1]:
            raise ValueError(f"GazeConfig.scan_yaw_deg = {self.scan_yaw_deg!r}; expected in (0, {self.yaw_limits_deg[1]}]")


def head_optics(body) -> dict:
    """GazeConfig's camera and joint fields from a body with a head (sim.bodies.Body)."""
    cam, cfg = body.camera, body.config
    vfov = cam.vfov_deg if cam.vfov_deg is not None else math.degrees(
        2 * math.atan(math.tan(math.radians(cam.hfov_deg) / 2) * cam.height / cam.width))
    return {"hfov_deg": cam.hfov_deg, "vfov_deg": vfov, "yaw_limits_deg": tuple(cfg.yaw_limits_deg),
            "pitch_limits_deg": tuple(cfg.pitch_limits_deg)}


class Gaze:
    """Pure core: (observation, head joints, sim time) -> head target {yaw, pitch} (rad)."""

    def __init__(self, cfg: GazeConfig = GazeConfig()):
        self.cfg = cfg
        self._tx = math.tan(math.radians(cfg.hfov_deg) / 2)
        self._ty = math.tan(math.radians(cfg.vfov_deg) / 2)
        self.reset()

    def reset(self) -> None:
        self.last = None  # the last head target sent
        self._scan_dir = None  # +1 sweeping left, -1 right, None when not scanning
        self._t = None
        self._last_side = 1.0

    def offset(self, x: float, y: float) -> tuple[float, float]:
        """The (yaw, pitch) by which the head would have to turn to centre image point x, y."""
        return -math.atan(x * self._tx), math.atan(y * self._ty)

    def _clip(self, yaw: float, pitch: float) -> dict:
        c = self.cfg
        yaw = max(math.radians(c.yaw_limits_deg[0]), min(math.radians(c.yaw_limits_deg[1]), yaw))
        pitch = max(math.radians(c.pitch_limits_deg[0]), min(math.radians(c.pitch_limits_deg[1]), pitch))
        return {"yaw": yaw, "pitch": pitch}

    def step(self, obs: dict, joints: dict, t: float) -> dict:
        c = self.cfg
        o = obs[c.track]
        yaw, pitch = float(joints["yaw"]), float(joints["pitch"])
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        if o["visible"]:
            dyaw, dpitch = self.offset(o["x"], o["y"])
            self._last_side = 1.0 if dyaw >= 0 else -1.0
            self._scan_dir = None
            out = self._clip(yaw + c.gain * dyaw, pitch + c.gain * dpitch)
        elif o["time"] < c.lost_after_s or c.lost == "hold":
            self._scan_dir = None
            out = self.last if self.last is not None else self._clip(yaw, pitch)
        elif c.lost == "centre":
            out = self._clip(yaw + c.gain * (math.radians(c.centre_yaw_deg) - yaw),
                             pitch + c.gain * (math.radians(c.centre_pitch_deg) - pitch))
        else:
            out = self._scan(yaw, dt)
        self.last = out
        return out

    def _scan(self, yaw: float, dt: float) -> dict:
        c = self.cfg
        edge = math.radians(c.scan_yaw_deg)
        if self._scan_dir is None:
            # Start from where the head is, towards where the object was last seen.
            self._scan_dir = self._last_side
            self._scan_yaw = max(-edge, min(edge, yaw))
        else:
            self._scan_yaw += self._scan_dir * math.radians(c.scan_speed_deg_s) * dt
        if self._scan_yaw > edge:
            self._scan_yaw, self._scan_dir = 2 * edge - self._scan_yaw, -1.0
        elif self._scan_yaw < -edge:
            self._scan_yaw, self._scan_dir = -2 * edge - self._scan_yaw, 1.0
        return self._clip(self._scan_yaw, math.radians(c.scan_pitch_deg))


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-gaze", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--track", default=GazeConfig.track, choices=("target", "obstacle"), help="the object the head follows")
    p.add_argument("--gain", type=float, default=GazeConfig.gain,
                   help="the share of the object's angular offset the head target moves each observation (default %(default)s)")
    p.add_argument("--lost", choices=LOST_MODES, default=GazeConfig.lost, help="what the head does once the object is lost")
    p.add_argument("--lost-after", type=float, default=GazeConfig.lost_after_s,
                   help="seconds out of view before the object counts as lost (default %(default)s)")
    p.add_argument("--kind", default=None,
                   help="the body whose head this is: a declared body or a body file (default: the robot name without digits)")
    args = p.parse_args(argv)
    from sim.bodies import BodyError, load_body
    try:
        body = load_body(runtime.robot_kind(args))
    except BodyError as e:
        p.error(str(e))
    if not body.head:
        p.error(f"the {body.name} has no head to move")
    core = Gaze(GazeConfig(gain=args.gain, track=args.track, lost=args.lost, lost_after_s=args.lost_after,
                           **head_optics(body)))
    svc = runtime.Service("gaze", args, {"track": args.track, "gain": args.gain, "lost": args.lost})
    out = svc.publisher("head_cmd")
    svc.on_episode(lambda d: core.reset())

    def publish(head, d):
        out.put(head, d["stamp"], d["tick"], d["episode"])
        if svc.rerun.on:
            svc.rerun.scalars(f"{svc.robot}/head_cmd", head)

    def answer(s):
        d = s["obs"]
        head = core.step(d, s["joints"], d["stamp"])
        publish(head, d)
        return head

    def again(topic, d, head):
        if topic == "obs":
            publish(head, d)

    # The head angles an observation was taken at are those of the joints sample of the
    # same tick; the two arrive on different keys, so the join completes the pair. Answers
    # are kept per tick, so a frame the simulator re-sends gets the same one.
    svc.join({"joints": PENDING, "obs": PENDING}, answer, again=again)
    return svc.run()


if __name__ == "__main__":
    from services.runtime import service_main
    service_main(main)  # exits without the interpreter's finalization: services/runtime.exit_process
