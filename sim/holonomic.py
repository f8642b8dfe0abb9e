"""A holonomic base: a pymunk body on omni wheels that drives forward, sideways and around at once.

The third body (sim/bodies/omni.yaml), different in kind from both the Pioneer and the Nao: it
strafes without stepping, has no head, and carries a low camera tilted up. It is driven like the
Pioneer, through a kinematic control body with a pivot and a gear joint of limited force
(pymunk's 'tank' pattern), so contacts push back; the control body's velocity has a sideways part.

API command, each in [-1, 1] (the fraction of the body's top speed on that axis):
    {"forward": f, "strafe": s, "turn": t}
f > 0 forward, s > 0 to the left, t > 0 counter-clockwise. A command whose norm is above 1 is
scaled to norm 1: the wheels share one motor budget.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import pymunk

from sim.world import add_driven_body, body_pose


@dataclass(frozen=True)
class HolonomicConfig:
    mass: float = 6.0  # kg
    radius: float = 0.18  # m, footprint as a circle
    max_forward: float = 0.4  # m/s at forward = +-1
    max_strafe: float = 0.3  # m/s at strafe = +-1
    max_turn: float = 1.5  # rad/s at turn = +-1
    max_accel: float = 0.8  # m/s^2 on each axis
    max_ang_accel: float = 3.0  # rad/s^2
    camera_height: float = 0.25
    camera_forward: float = 0.12
    camera_tilt_deg: float = -8.0  # negative: tilted up, to keep the notebook in view from below


class Holonomic:
    kind = "omni"

    def __init__(self, cfg: HolonomicConfig = HolonomicConfig()):
        self.cfg = cfg
        self.cmd = (0.0, 0.0, 0.0)  # forward, strafe, turn speeds asked for (m/s, m/s, rad/s)
        self.vel = [0.0, 0.0, 0.0]  # acceleration-limited speeds in the body frame
        self.body = None

    def add_to(self, space: pymunk.Space, x: float, y: float, heading: float) -> None:
        cfg = self.cfg
        self.body, self.ctl = add_driven_body(space, cfg.mass, cfg.radius, x, y, heading, 300.0, 150.0)
        self.cmd = (0.0, 0.0, 0.0)
        self.vel = [0.0, 0.0, 0.0]

    def command(self, cmd: dict) -> dict:
        """Take an API command; returns what is really applied after clipping."""
        v = [max(-1.0, min(1.0, float(cmd.get(k, 0.0)))) for k in ("forward", "strafe", "turn")]
        n = math.sqrt(sum(a * a for a in v))
        if n > 1.0:
            v = [a / n for a in v]
        c = self.cfg
        self.cmd = (v[0] * c.max_forward, v[1] * c.max_strafe, v[2] * c.max_turn)
        return {"forward": v[0], "strafe": v[1], "turn": v[2]}

    def stop(self) -> None:
        self.cmd = (0.0, 0.0, 0.0)

    def substep(self, dt: float) -> None:
        c = self.cfg
        for i, lim in enumerate((c.max_accel * dt, c.max_accel * dt, c.max_ang_accel * dt)):
            self.vel[i] += max(-lim, min(lim, self.cmd[i] - self.vel[i]))
        fwd = self.body.rotation_vector
        left = pymunk.Vec2d(-fwd.y, fwd.x)
        self.ctl.velocity = fwd * self.vel[0] + left * self.vel[1]
        self.ctl.angular_velocity = self.vel[2]

    def pose(self) -> dict:
        return body_pose(self.body)

    def moving(self, v: float = 0.02, w: float = 0.05) -> bool:
        b = self.body
        return b.velocity.length > v or abs(b.angular_velocity) > w

    def camera_pose(self) -> tuple:
        b, cfg = self.body, self.cfg
        c, s = math.cos(b.angle), math.sin(b.angle)
        return (b.position.x + cfg.camera_forward * c, b.position.y + cfg.camera_forward * s, cfg.camera_height,
                b.angle, math.radians(cfg.camera_tilt_deg), 0.0)

    def state(self) -> dict:
        return {}
