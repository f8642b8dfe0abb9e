"""One episode of one scenario: the world, one robot, its camera, and the outcome monitor.

Outcomes (the scenario file contract):
  success  stopped (1 s below 2 cm/s and 0.05 rad/s) with the target in the approach band
           (35-50 % of the image, +/- `band_tol` for the detector's noise), no contact;
  crash    touched the obstacle, the target's stand or a wall;
  lost     stopped for 2 s with the target nowhere in the image (the controller's memory
           has expired, or it would still be moving);
  timeout  none of those within the scenario's timeout_s.
An exploration scenario (task "explore", thesis 5.3.3) never succeeds: the robot stops
between random commands wherever it is; it ends lost, crashed or at its timeout.
With a `SettleConfig` (off by default) a success does not end the episode at once: the robot
is watched on for a fixed time, to see when it no longer moves (far slower than the judge's
"stopped") and whether it stays so, as the thesis timed table 3.2 ("until the robot no longer
moved in any observable fashion after the stopping criterion was reached", its 3.3.2 step 5).
The outcome stays the success judgement's; `settle` says how the watch ended (`SETTLE_ENDS`).
Every other measure leaves it off.
The band is judged on a noise-free render of the target alone, through the Pioneer's
camera and lens, so that the judge sees what a perfect detector would. On another robot
the judge's camera is a virtual Pioneer camera at that robot's body pose: the task is the
Pioneer's ("stop 40-60 cm from the notebook, facing it"), whatever the body's own eyes see.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.camera import Camera, CameraConfig, Views
from sim.geometric import Blobs, geometric_blobs
from sim.scenario import Scenario
from sim.world import DETECTED, World, WorldConfig

OUTCOMES = ("success", "crash", "lost", "timeout")
SETTLE_ENDS = ("still", "left band", "capped", "crash")
"""how the watch after a success ended: at rest in the band; at rest out of it; still moving
at its end; touched something during it"""


@dataclass(frozen=True)
class JudgeConfig:
    band: tuple = (0.35, 0.50)
    band_tol: float = 0.03
    stop_s: float = 1.0
    lost_s: float = 2.0


@dataclass(frozen=True)
class SettleConfig:
    """Watch the robot for `watch_s` after the success judgement (table 3.2 as the thesis timed
    it: until it no longer moves). It moves while faster than `v_still` or `w_still`; its full
    stop is the last tick it moved; it is at rest after `still_s` without moving. The watch
    does not end at the first rest, so that a robot that sets off again is seen doing so.
    Defaults: a tenth of the judge's 'stopped' (2 cm/s, 0.05 rad/s): 2 mm/s is 1.2 cm in 6 s,
    0.005 rad/s 1.7 deg in 6 s."""
    v_still: float = 0.002
    """m/s"""
    w_still: float = 0.005
    """rad/s"""
    still_s: float = 1.0
    """s without moving that count as at rest"""
    watch_s: float = 30.0
    """s the robot is watched after the success judgement (a contact ends it sooner)"""

    def __post_init__(self):
        for name in ("v_still", "w_still", "still_s", "watch_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"SettleConfig.{name} must be a finite number > 0, got {v!r}")
        if self.still_s > self.watch_s:
            raise ValueError(f"SettleConfig.still_s ({self.still_s}) must not exceed watch_s ({self.watch_s}): "
                             "the robot could never be seen at rest within the watch")


def episode_seed(scenario: Scenario, index: int) -> int:
    """Episode `index` of a scenario is seeded from the scenario's seed and the index only."""
    return (int(scenario.seed) * 1_000_003 + int(index)) % (2**31)


class Episode:
    def __init__(self, robot, camera_cfg: CameraConfig, world_cfg: WorldConfig = WorldConfig(),
                 judge: JudgeConfig = JudgeConfig(), settle: SettleConfig | None = None):
        if settle is not None and not isinstance(settle, SettleConfig):
            raise TypeError(f"settle must be a SettleConfig or None, got {type(settle).__name__}")
        self.robot = robot
        self.settle_cfg = settle
        self.world = World(world_cfg)
        self.camera = Camera(camera_cfg)
        self.judge = judge
        from sim.pioneer import PIONEER_CAMERA
        self.judge_camera = self.camera if robot.kind == "pioneer" else Camera(PIONEER_CAMERA)
        self.cfg = world_cfg
        self.scenario = None
        self.tick = 0
        self.t = 0.0
        self.outcome = None
        self.index = 0

    def reset(self, scenario: Scenario, index: int = 0) -> None:
        seed = episode_seed(scenario, index)
        rng = np.random.default_rng(seed)
        self.camera.reseed(seed + 1)
        self.world.build(scenario.target, scenario.obstacle)
        jx, jh = scenario.start_jitter if scenario.start_jitter is not None else self.cfg.start_jitter
        x, y, h = scenario.start
        x, y, h = x + rng.normal(0, jx), y + rng.normal(0, jx), h + rng.normal(0, jh)
        self.robot.add_to(self.world.space, x, y, h)
        if hasattr(self.robot, "reseed"):
            self.robot.reseed(seed + 2)
        self.scenario, self.index, self.seed = scenario, index, seed
        self.tick, self.t, self.outcome = 0, 0.0, None
        self._stopped_for = 0.0
        self.path = [(x, y)]
        # settling (SettleConfig): the success judgement's time, the last tick above the still
        # speeds, ticks below them since, the band's first entry and the largest target fraction
        # before the judgement
        self.success_t, self.settle = None, None
        self._moved_t, self._still_ticks, self._band_t, self._max_fraction = 0.0, 0, None, 0.0
        self._first_rest_t = None

    def render(self, noise: bool = True, only: str | None = None) -> np.ndarray:
        return self.camera.render(self.robot.camera_pose(), self.world.background, self.world.objects, noise, only)

    def views(self, full: bool = False, names=DETECTED, noise=True) -> Views:
        """The robot's camera frame as a detector needs it: the parts that can show each object
        of `names`, the same pixels as those of `render()` and drawing the same noise
        (`sim.camera.Camera.views`); `full` renders the whole frame too (`Views.frame`)."""
        return self.camera.views(self.robot.camera_pose(), self.world.background, self.world.objects, names,
                                 noise, full)

    def blobs(self, full: bool = False, names=DETECTED, noise=True) -> Blobs:
        """What a colour detector finds of each object of `names`, computed from the geometry
        (`sim.geometric.geometric_blobs`), drawing the same noise as `views`: the fast path, equal
        to the detections of `views` within a stated tolerance, not pixel for pixel."""
        return geometric_blobs(self.camera, self.robot.camera_pose(), self.world.objects, names, noise, full,
                               self.world.background)

    def judge_pose(self) -> tuple:
        """Where the Pioneer's camera would be, were the Pioneer standing where the robot stands."""
        if self.robot.kind == "pioneer":
            return self.robot.camera_pose()
        from sim.pioneer import PioneerConfig
        pc, p = PioneerConfig(), self.robot.pose()
        c, s = math.cos(p["heading"]), math.sin(p["heading"])
        return (p["x"] + pc.camera_forward * c, p["y"] + pc.camera_forward * s, pc.camera_height,
                p["heading"], math.radians(pc.camera_tilt_deg), 0.0)

    def target_fraction(self) -> float:
        """Fraction of the Pioneer-eyed image the target covers (what the judge uses)."""
        return self.fraction("target", pioneer_eyes=True)

    def fraction(self, name: str, pioneer_eyes: bool = False) -> float:
        """Fraction of the image object `name` covers, noise-free, with occlusion and the lens:
        through the robot's own camera, or through the judge's Pioneer camera."""
        cam, pose = (self.judge_camera, self.judge_pose()) if pioneer_eyes else (self.camera, self.robot.camera_pose())
        # The count of `render(noise=False, only=name)`'s mask, taken on the object's part alone.
        return float(cam.coverage(pose, self.world.background, self.world.objects, name)) / (cam.cfg.width * cam.cfg.height)

    def step(self, cmd: dict) -> dict:
        """Apply an API command for one control tick; returns what was really applied."""
        if self.outcome is not None:
            raise RuntimeError(f"episode already ended: {self.outcome}")
        applied = self.robot.command(cmd)
        n = self.cfg.substeps
        sub = self.cfg.dt / n
        for _ in range(n):
            self.robot.substep(sub)
            self.world.step(sub)
        if hasattr(self.robot, "after_tick"):
            self.robot.after_tick(self.cfg.dt)
        self.tick += 1
        self.t = round(self.tick * self.cfg.dt, 9)
        p = self.robot.pose()
        self.path.append((p["x"], p["y"]))
        self._judge()
        return applied

    def _in_band(self, f: float) -> bool:
        j = self.judge
        return j.band[0] - j.band_tol <= f <= j.band[1] + j.band_tol

    def _judge(self) -> None:
        j = self.judge
        if self.settle_cfg is not None:
            self._track_settle()
            if self.success_t is not None:
                self._judge_settle()
                return
        if self.world.contact is not None:
            self.outcome = "crash"
            self.crash_with = self.world.contact
            return
        self._stopped_for = 0.0 if self.robot.moving() else self._stopped_for + self.cfg.dt
        # Judge on whole ticks (and only when the stop time crosses a mark): the mask
        # render is not free.
        ticks = round(self._stopped_for / self.cfg.dt)
        stop_ticks, lost_ticks = round(j.stop_s / self.cfg.dt), round(j.lost_s / self.cfg.dt)
        if ticks >= stop_ticks and (ticks - stop_ticks) % stop_ticks == 0:
            f = self.target_fraction()
            self.last_fraction = f
            if self.scenario.task == "approach" and self._in_band(f):
                if self.settle_cfg is None:
                    self.outcome = "success"
                else:
                    self.success_t, self.success_tick = self.t, self.tick
                    self._success_pose = self.robot.pose()
                    self._judge_settle()
                return
            if f == 0.0 and ticks >= lost_ticks:
                self.outcome = "lost"
                return
        if self.t >= self.scenario.timeout_s - 1e-9:
            self.outcome = "timeout"

    def _track_settle(self) -> None:
        s = self.settle_cfg
        if self.robot.moving(s.v_still, s.w_still):
            self._moved_t, self._still_ticks = self.t, 0
        else:
            self._still_ticks += 1
        f = self.target_fraction()
        if self.success_t is None:  # the approach's overshoot; after the judgement, `end` says it
            self._max_fraction = max(self._max_fraction, f)
        if self._band_t is None and self._in_band(f):
            self._band_t = self.t

    def _judge_settle(self) -> None:
        """After the success judgement: the first rest, then a contact or the end of the watch."""
        s = self.settle_cfg
        at_rest = self._still_ticks * self.cfg.dt >= s.still_s - 1e-9
        if at_rest and self._first_rest_t is None:
            self._first_rest_t = self._moved_t
        if self.world.contact is not None:
            self.crash_with = self.world.contact
            self._end_settle("crash")
        elif self.t - self.success_t >= s.watch_s - 1e-9:
            self._end_settle("capped" if not at_rest else
                             "still" if self._in_band(self.target_fraction()) else "left band")

    def _end_settle(self, end: str) -> None:
        p0, p = self._success_pose, self.robot.pose()
        turn = (p["heading"] - p0["heading"] + math.pi) % (2 * math.pi) - math.pi
        self.settle = {"end": end, "success_s": self.success_t, "band_s": self._band_t,
                       "first_rest_s": self._first_rest_t,
                       "still_s": self._moved_t if end in ("still", "left band") else None,
                       "watched_s": round(self.t - self.success_t, 9), "fraction": self.target_fraction(),
                       "max_fraction": self._max_fraction,
                       "overshot": self._max_fraction > self.judge.band[1] + self.judge.band_tol,
                       "drift_m": math.hypot(p["x"] - p0["x"], p["y"] - p0["y"]),
                       "turn_deg": math.degrees(turn),
                       "crash_with": self.world.contact if end == "crash" else None}
        self.outcome = "success"

    def distance_to_target(self) -> float:
        cx, cy = self.robot.camera_pose()[:2]
        f = self.world.target_face_centre()
        return math.hypot(f[0] - cx, f[1] - cy)
