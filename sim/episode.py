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
The band is judged on a noise-free render of the target alone, through the Pioneer's
camera and lens, so that the judge sees what a perfect detector would. On another robot
the judge's camera is a virtual Pioneer camera at that robot's body pose: the task is the
Pioneer's ("stop 40-60 cm from the notebook, facing it"), whatever the body's own eyes see.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.camera import Camera, CameraConfig
from sim.scenario import Scenario
from sim.world import World, WorldConfig

OUTCOMES = ("success", "crash", "lost", "timeout")


@dataclass(frozen=True)
class JudgeConfig:
    band: tuple = (0.35, 0.50)
    band_tol: float = 0.03
    stop_s: float = 1.0
    lost_s: float = 2.0


def episode_seed(scenario: Scenario, index: int) -> int:
    """Episode `index` of a scenario is seeded from the scenario's seed and the index only."""
    return (int(scenario.seed) * 1_000_003 + int(index)) % (2**31)


class Episode:
    def __init__(self, robot, camera_cfg: CameraConfig, world_cfg: WorldConfig = WorldConfig(),
                 judge: JudgeConfig = JudgeConfig()):
        self.robot = robot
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

    def render(self, noise: bool = True, only: str | None = None) -> np.ndarray:
        return self.camera.render(self.robot.camera_pose(), self.world.background, self.world.objects, noise, only)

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
        if pioneer_eyes:
            mask = self.judge_camera.render(self.judge_pose(), self.world.background, self.world.objects, False, name)
        else:
            mask = self.render(noise=False, only=name)
        return float(np.count_nonzero(mask[:, :, 0] > 127)) / (mask.shape[0] * mask.shape[1])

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

    def _judge(self) -> None:
        j = self.judge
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
            if self.scenario.task == "approach" and j.band[0] - j.band_tol <= f <= j.band[1] + j.band_tol:
                self.outcome = "success"
                return
            if f == 0.0 and ticks >= lost_ticks:
                self.outcome = "lost"
                return
        if self.t >= self.scenario.timeout_s - 1e-9:
            self.outcome = "timeout"

    def distance_to_target(self) -> float:
        cx, cy = self.robot.camera_pose()[:2]
        f = self.world.target_face_centre()
        return math.hypot(f[0] - cx, f[1] - cy)
