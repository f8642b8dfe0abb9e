"""The Pioneer 2: a pymunk differential-drive body with a fixed wide camera at 0.7 m.

API command: (v m/s, w rad/s). The body is driven through a kinematic control body with
a pivot and a gear joint of limited force (pymunk's 'tank' pattern), so contacts push
back and crashes are real collisions rather than bodies tunnelling through walls.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import pymunk

from sim.camera import CameraConfig
from sim.world import add_driven_body, body_pose


@dataclass(frozen=True)
class PioneerConfig:
    mass: float = 9.0  # kg (Pioneer 2-DX)
    radius: float = 0.22  # m, footprint as a circle
    wheel_base: float = 0.33  # m
    max_v: float = 0.75  # m/s
    max_w: float = 2.0  # rad/s
    max_accel: float = 1.0  # m/s^2
    max_ang_accel: float = 4.0  # rad/s^2
    camera_height: float = 0.70
    camera_forward: float = 0.10  # mounted ahead of the wheel axle
    camera_tilt_deg: float = 22.0  # looking down, so the ball on the floor stays in view


# The Pioneer's webcam: wide, strong barrel distortion, slightly warm colours.
PIONEER_CAMERA = CameraConfig(width=320, height=240, hfov_deg=70.0, k1=-0.18, k2=0.02,
                              colour_matrix=((0.95, 0.03, 0.0), (0.02, 0.97, 0.03), (0.0, 0.05, 1.05)),
                              colour_offset=(-4.0, 2.0, 8.0), noise_std=6.0)


class Pioneer:
    kind = "pioneer"

    def __init__(self, cfg: PioneerConfig = PioneerConfig()):
        self.cfg = cfg
        self.v_cmd = self.w_cmd = 0.0
        self.v = self.w = 0.0  # acceleration-limited commanded speeds
        self.body = None

    def add_to(self, space: pymunk.Space, x: float, y: float, heading: float) -> None:
        cfg = self.cfg
        self.body, self.ctl = add_driven_body(space, cfg.mass, cfg.radius, x, y, heading, 400.0, 200.0)
        self.v_cmd = self.w_cmd = self.v = self.w = 0.0

    def command(self, cmd: dict) -> dict:
        """Take an API command; returns what is really applied after clipping."""
        cfg = self.cfg
        self.v_cmd = max(-cfg.max_v, min(cfg.max_v, float(cmd.get("v", 0.0))))
        self.w_cmd = max(-cfg.max_w, min(cfg.max_w, float(cmd.get("w", 0.0))))
        return {"v": self.v_cmd, "w": self.w_cmd}

    def stop(self) -> None:
        self.v_cmd = self.w_cmd = 0.0

    def substep(self, dt: float) -> None:
        cfg = self.cfg
        dv = cfg.max_accel * dt
        dw = cfg.max_ang_accel * dt
        self.v += max(-dv, min(dv, self.v_cmd - self.v))
        self.w += max(-dw, min(dw, self.w_cmd - self.w))
        self.ctl.velocity = self.body.rotation_vector * self.v
        self.ctl.angular_velocity = self.w

    def pose(self) -> dict:
        return body_pose(self.body)

    def moving(self, v: float = 0.02, w: float = 0.05) -> bool:
        """Faster than `v` m/s or `w` rad/s (the defaults are the success judge's 'stopped')."""
        b = self.body
        return b.velocity.length > v or abs(b.angular_velocity) > w

    def camera_pose(self) -> tuple:
        b, cfg = self.body, self.cfg
        c, s = math.cos(b.angle), math.sin(b.angle)
        return (b.position.x + cfg.camera_forward * c, b.position.y + cfg.camera_forward * s, cfg.camera_height,
                b.angle, math.radians(cfg.camera_tilt_deg), 0.0)

    def state(self) -> dict:
        return {}
