"""The Nao: a kinematic walking body with its top camera on a two-joint head.

What makes it a different body from the Pioneer (thesis 1.2, 2.1, 4.3, 5.3.3, 5.5):
  * it walks in steps (about two a second), so it is slower and its camera jolts: the
    torso bobs, sways over the stance foot, rolls and pitches with every step, and a heel
    strike kicks the head; standing, the camera is still;
  * its walk engine takes new speeds only at step boundaries, starts after a weight
    shift, stops after slowing down over a step or two, and limits how much one step may
    differ from the last (its acceleration limit);
  * it can strafe, which a wheeled robot cannot;
  * it drifts to the right while walking forward ("a defect in the Nao robot that causes it
    to naturally veer to the right", thesis 5.5), on by default and configurable;
  * its camera sits on a head with yaw and pitch joints, at about 0.5 m instead of 0.7 m,
    with a narrower field of view and its own colours and noise.

API command (the normalised velocity of NAOqi's ALMotion.moveToward), each in [-1, 1]:
    {"kind": "nao", "forward": f, "strafe": s, "turn": t}
f > 0 forward, s > 0 to the left, t > 0 counter-clockwise (left), as NAOqi's x, y, theta.
A command whose norm is above 1 is scaled to norm 1: the three share one step, as the
walk engine's footstep clipping makes them do. Commands below `deadband` are zero: a
walk engine stepping in place at a speed no one can see is a robot that never stops.

Numbers and where they come from:
  walk  NAOqi's default MaxStepX is 0.04 m (0.08 m at most, 0.06 m called the "speed
        walk" in Aldebaran's walk example); at the ~2 steps/s of the nao_driver ROS
        footstep node (STEP_TIME = 0.5 s) that is 0.08-0.12 m/s, below the ~0.6 km/h
        (0.17 m/s) quoted for the Nao's walk at its fastest: forward 0.10 m/s (0.05 m a
        step). Backwards the footstep clipping allows half the forward step (min_step_x
        = -0.04 vs max_step_x = 0.08): 0.05 m/s. Sideways, MaxStepY (0.14 m default) includes the
        ~0.09-0.10 m the feet always keep apart, leaving ~0.05 m a step pair, that is
        0.05 m/s. Turning, MaxStepTheta is 0.349 rad a step by default; a turn alternates
        an opening and a closing step, so 0.5 rad/s (0.25 rad a step) is what it holds.
  head  HeadYaw -119.5..119.5 deg, HeadPitch -38.5 (up)..29.5 (down) deg (Aldebaran joint
        tables); the pitch range shrinks with the yaw, where the head would hit the
        shell (the same tables, `shell_limits`). Joint speed: the head motors' no-load
        speeds are 474 deg/s (yaw) and 412 deg/s (pitch); a tracking loop sends ALMotion
        setAngles a fraction of that (`head_speed_fraction`, 0.2: ~95 and ~82 deg/s).
  camera the NAO V4 top camera: 60.9 deg x 47.6 deg field of view, 58.7 mm ahead of and
        63.6 mm above the head joint, tilted 1.2 deg down; the head joint 126.5 mm above
        the torso, which stands ~0.31 m high: the lens is ~0.50 m above the floor.
  gait  amplitudes are estimates (no published figure): +/-2 cm of sway over the stance
        foot (the feet are ~10 cm apart), 2.5 deg of torso roll, 5 mm of bob, 1 deg of
        pitch and yaw oscillation, and a heel-strike kick of ~1.5 deg a step, random per
        step; at 61 deg a degree is ~5 px of the 320 px image.

The body is a pymunk KINEMATIC body with a circle of collision_type ROBOT: pymunk 7
does call `begin` for a kinematic shape against the world's static shapes (checked in
tests/test_nao.py), so crashes are detected by the same handlers as the Pioneer's. A
kinematic body is not pushed back; the episode ends at the first contact anyway.

Randomness (per-step length and heading noise, heel-strike strength) comes only from
the generator set by `reseed(seed)`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from sim.camera import CameraConfig
from sim.world import ROBOT, body_pose

# Aldebaran's anti-collision table: head yaw -> allowed (pitch min, pitch max), degrees.
SHELL_YAW = (-119.52, -87.49, -62.45, -51.74, -43.32, -27.85, 0.0, 27.85, 43.32, 51.74, 62.45, 87.49, 119.52)
SHELL_PITCH_MIN = (-25.73, -18.91, -24.64, -27.50, -31.40, -38.50, -38.50, -38.50, -31.40, -27.50, -24.64, -18.91, -25.73)
SHELL_PITCH_MAX = (18.91, 11.46, 17.19, 18.91, 21.20, 24.18, 29.51, 24.18, 21.20, 18.91, 17.19, 11.46, 18.91)


@dataclass(frozen=True)
class NaoConfig:
    radius: float = 0.13  # m: footprint as a circle (shoulders 0.275 m wide)
    # -- walk engine ------------------------------------------------------------------
    step_hz: float = 2.0  # steps per second
    max_forward: float = 0.10  # m/s at forward = 1
    max_backward: float = 0.05  # m/s at forward = -1
    max_strafe: float = 0.05  # m/s at strafe = +/-1
    max_turn: float = 0.5  # rad/s at turn = +/-1
    max_step_change: float = 0.5  # a step differs from the last by at most this fraction of a full step
    start_lag_s: float = 0.2  # weight shift onto the first stance foot before the first step
    deadband: float = 0.05  # |command| below this is zero
    velocity_modulation: float = 0.8  # body speed over a step: mean x (1 - m cos 2 pi phase)
    # -- drift (thesis 5.5) -------------------------------------------------------------
    drift: bool = True
    drift_turn_per_m: float = -0.12  # rad per metre walked forward; negative = to the right
    drift_strafe_per_m: float = -0.02  # m sideways per metre walked forward; negative = right
    # -- seeded per-step noise ------------------------------------------------------------
    step_length_noise: float = 0.05  # relative sd of each step's length
    step_heading_noise: float = 0.004  # rad sd of each step's heading, at a full step
    # -- gait jolts of the torso (and so the camera) -----------------------------------------
    sway_m: float = 0.02
    roll_deg: float = 2.5
    bob_m: float = 0.005
    pitch_deg: float = 1.0
    yaw_deg: float = 1.0
    heel_strike_deg: float = 1.5
    # -- head ------------------------------------------------------------------------------
    yaw_limits_deg: tuple = (-119.5, 119.5)
    pitch_limits_deg: tuple = (-38.5, 29.5)
    shell_limits: bool = True
    head_noload_deg_s: tuple = (473.7, 412.2)  # yaw, pitch motors without load
    head_speed_fraction: float = 0.2
    # -- camera mount ---------------------------------------------------------------------
    torso_height: float = 0.31
    neck_offset: float = 0.1265
    camera_forward: float = 0.05871
    camera_up: float = 0.06364
    camera_tilt_deg: float = 1.2

    def __post_init__(self):
        checks = [("step_hz", self.step_hz > 0, "> 0"),
                  ("max_step_change", 0 < self.max_step_change <= 1, "in (0, 1]"),
                  ("velocity_modulation", 0 <= self.velocity_modulation <= 1, "in [0, 1] (the body never walks back mid-step)"),
                  ("head_speed_fraction", 0 < self.head_speed_fraction <= 1, "in (0, 1]"),
                  ("deadband", 0 <= self.deadband < 1, "in [0, 1)")]
        checks += [(f, getattr(self, f) > 0, "> 0") for f in ("max_forward", "max_backward", "max_strafe", "max_turn")]
        for name, ok, want in checks:
            if not ok:
                raise ValueError(f"NaoConfig.{name} = {getattr(self, name)!r}; expected {want}")

    @property
    def step_s(self) -> float:
        return 1.0 / self.step_hz

    @property
    def head_speed(self) -> tuple[float, float]:
        """rad/s of yaw and pitch."""
        return tuple(math.radians(v) * self.head_speed_fraction for v in self.head_noload_deg_s)

    @property
    def full_step(self) -> tuple[float, float, float]:
        """The largest step forward (m), sideways (m) and around (rad)."""
        T = self.step_s
        return self.max_forward * T, self.max_strafe * T, self.max_turn * T


# The Nao's top camera: narrower than the Pioneer's webcam, little distortion, cooler and
# less saturated colours (the thesis's figure 4.2), and a noisier small sensor.
NAO_CAMERA = CameraConfig(width=320, height=240, hfov_deg=60.9, vfov_deg=47.6, k1=-0.04, k2=0.0,
                          colour_matrix=((0.867, 0.217, 0.217), (0.158, 0.633, 0.158), (0.15, 0.15, 0.60)),
                          colour_offset=(12.0, 0.0, -4.0), noise_std=8.0, brightness_jitter=5.0)


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def euler_of(R: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) of sim.camera.rotation for a camera whose frame in the world is
    R (columns: forward, left, up), pitch positive looking down."""
    f, left = R[:, 0], R[:, 1]
    yaw = math.atan2(f[1], f[0])
    pitch = math.asin(max(-1.0, min(1.0, -f[2])))
    r0 = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    # f x r0 written out (np.cross's own formula, term for term: the same doubles; it costs
    # ~25 us a call, a third of the camera pose, as sim.camera.rotation says of its own)
    f0, f1, f2 = (float(v) for v in f)
    r00, r01 = float(r0[0]), float(r0[1])
    d0 = np.array([f1 * 0.0 - f2 * r01, f2 * r00 - f0 * 0.0, f0 * r01 - f1 * r00])
    right = -left
    return yaw, pitch, math.atan2(float(right @ d0), float(right @ r0))


class Nao:
    kind = "nao"

    def __init__(self, cfg: NaoConfig = NaoConfig()):
        self.cfg = cfg
        self.body = None
        self.rng = np.random.default_rng(0)
        self.target = (0.0, 0.0, 0.0)
        self.head = [0.0, 0.0]
        self.head_target = [0.0, 0.0]
        self._reset_walk()

    def _reset_walk(self) -> None:
        self.stepping = False
        self.lag_left = None  # seconds of weight shift left, None when not starting
        self.phase_t = 0.0  # seconds into the current step
        self.step_index = 0  # parity says which foot stands
        self.planned = (0.0, 0.0, 0.0)  # the step as planned from the command (no noise, no drift)
        self.step = (0.0, 0.0, 0.0)  # the step as the body really makes it
        self.heel = 0.0  # this step's heel-strike kick, rad

    # ---- the robot interface (as sim/pioneer.py) ----------------------------------------
    def add_to(self, space: pymunk.Space, x: float, y: float, heading: float) -> None:
        self.body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.body.position = (x, y)
        self.body.angle = heading
        shape = pymunk.Circle(self.body, self.cfg.radius)
        shape.collision_type = ROBOT
        space.add(self.body, shape)
        self.shape = shape
        self.target = (0.0, 0.0, 0.0)
        self.head = [0.0, 0.0]
        self.head_target = [0.0, 0.0]
        self._reset_walk()

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def command(self, cmd: dict) -> dict:
        """Take an API command; returns what the walk engine really takes after clipping."""
        c = self.cfg
        v = [max(-1.0, min(1.0, float(cmd.get(k, 0.0)))) for k in ("forward", "strafe", "turn")]
        v = [a if abs(a) >= c.deadband else 0.0 for a in v]
        n = math.sqrt(sum(a * a for a in v))
        if n > 1.0:
            v = [a / n for a in v]
        self.target = tuple(v)
        return {"kind": "nao", "forward": v[0], "strafe": v[1], "turn": v[2]}

    def stop(self) -> None:
        self.target = (0.0, 0.0, 0.0)

    def set_head(self, yaw: float, pitch: float) -> dict:
        """Head joint targets (rad, thesis convention: yaw < 0 right, pitch < 0 up), clipped
        to the joint limits; the joints get there at their speed. Returns the clipped targets."""
        c = self.cfg
        yaw = max(math.radians(c.yaw_limits_deg[0]), min(math.radians(c.yaw_limits_deg[1]), float(yaw)))
        lo, hi = self.pitch_limits(yaw)
        pitch = max(lo, min(hi, float(pitch)))
        self.head_target = [yaw, pitch]
        return {"yaw": yaw, "pitch": pitch}

    def pitch_limits(self, yaw: float) -> tuple[float, float]:
        c = self.cfg
        lo, hi = math.radians(c.pitch_limits_deg[0]), math.radians(c.pitch_limits_deg[1])
        if c.shell_limits:
            d = math.degrees(yaw)
            lo = max(lo, math.radians(float(np.interp(d, SHELL_YAW, SHELL_PITCH_MIN))))
            hi = min(hi, math.radians(float(np.interp(d, SHELL_YAW, SHELL_PITCH_MAX))))
        return lo, hi

    def joints(self) -> dict:
        return {"yaw": self.head[0], "pitch": self.head[1]}

    def substep(self, dt: float) -> None:
        self._move_head(dt)
        self._walk(dt)

    def pose(self) -> dict:
        return body_pose(self.body)

    def moving(self, v: float = 0.02, w: float = 0.05) -> bool:
        """Faster than `v` m/s or `w` rad/s over the current step. Judged on the step, not the
        instant: within a step the body speeds up and stops."""
        if not self.stepping:
            return False
        T = self.cfg.step_s
        dx, dy, dth = self.step
        return math.hypot(dx, dy) / T > v or abs(dth) / T > w

    def camera_pose(self) -> tuple:
        yaw, pitch, roll, pos = self._camera_frame()
        return (float(pos[0]), float(pos[1]), float(pos[2]), yaw, pitch, roll)

    def state(self) -> dict:
        return {"stepping": self.stepping, "phase": self.phase(), "step_index": self.step_index,
                **{f"gait_{k}": v for k, v in self.gait().items()}, **{f"head_{k}": v for k, v in self.joints().items()}}

    # ---- walk engine ------------------------------------------------------------------
    def phase(self) -> float:
        return self.phase_t / self.cfg.step_s if self.stepping else 0.0

    def _plan_step(self) -> None:
        c = self.cfg
        fx, fy, fth = c.full_step
        f, s, t = self.target
        want = (f * (c.max_forward if f >= 0 else c.max_backward) * c.step_s, s * fy, t * fth)
        prev = self.planned
        planned = tuple(p + max(-k * c.max_step_change, min(k * c.max_step_change, w - p))
                        for p, w, k in zip(prev, want, (fx, fy, fth)))
        self.planned = planned
        dx, dy, dth = planned
        effort = max(abs(dx) / fx, abs(dy) / fy, abs(dth) / fth)
        # Draw every number every step, used or not, so that toggling one effect does not
        # shift the random stream of the others.
        n_len, n_head, n_heel = self.rng.standard_normal(3)
        dx *= 1.0 + c.step_length_noise * n_len
        dth += c.step_heading_noise * effort * n_head
        if c.drift:
            ahead = max(dx, 0.0)
            dth += c.drift_turn_per_m * ahead
            dy += c.drift_strafe_per_m * ahead
        self.step = (dx, dy, dth)
        self.heel = math.radians(c.heel_strike_deg) * (0.5 + 0.5 * effort) * max(0.0, 1.0 + 0.3 * n_heel)

    def _walk(self, dt: float) -> None:
        c = self.cfg
        T = c.step_s
        b = self.body
        idle = not any(self.target)
        if not self.stepping:
            if idle:
                self.lag_left = None
            else:
                self.lag_left = c.start_lag_s if self.lag_left is None else self.lag_left - dt
                if self.lag_left <= 1e-9:
                    self.stepping, self.lag_left, self.phase_t, self.step_index = True, None, 0.0, 0
                    self.planned = (0.0, 0.0, 0.0)
                    self._plan_step()
        elif self.phase_t >= T - 1e-9:
            self.phase_t -= T
            self.step_index += 1
            if idle and not any(abs(p) > 1e-12 for p in self.planned):
                self._reset_walk()  # feet together, on the double support
            else:
                self._plan_step()
        if not self.stepping:
            b.velocity = (0.0, 0.0)
            b.angular_velocity = 0.0
            return
        # The body moves the planned step over the step's duration, fastest mid-step and
        # still at the double support: sum over the step of cos(2 pi i / n) is 0, so each
        # step covers exactly its length.
        k = (1.0 - c.velocity_modulation * math.cos(2 * math.pi * self.phase_t / T)) / T
        dx, dy, dth = self.step
        ca, sa = math.cos(b.angle), math.sin(b.angle)
        b.velocity = ((dx * ca - dy * sa) * k, (dx * sa + dy * ca) * k)
        b.angular_velocity = dth * k
        self.phase_t += dt

    def gait(self) -> dict:
        """Torso offsets from the step cycle: sway (m, left +), bob (m), roll, pitch, yaw (rad)."""
        c = self.cfg
        if not self.stepping:
            return {"sway": 0.0, "bob": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}
        fx, fy, fth = c.full_step
        dx, dy, dth = self.planned
        effort = min(1.0, max(abs(dx) / fx, abs(dy) / fy, abs(dth) / fth))
        ph = self.phase()
        # Sway and roll go over the stance foot and back once a step, alternating feet: zero
        # at every double support, so the torso starts and stops still.
        side = math.sin(math.pi * (self.step_index + ph))
        cycle = math.sin(2 * math.pi * ph)
        kick = self.heel * math.exp(-6.0 * ph) * math.sin(4 * math.pi * ph)
        return {"sway": c.sway_m * side,
                "bob": c.bob_m * (0.5 + 0.5 * effort) * 0.5 * (1.0 - math.cos(2 * math.pi * ph)),
                "roll": math.radians(c.roll_deg) * side,
                "pitch": math.radians(c.pitch_deg) * effort * cycle + kick,
                "yaw": math.radians(c.yaw_deg) * effort * side}

    # ---- head and camera ------------------------------------------------------------------
    def _move_head(self, dt: float) -> None:
        for i, vmax in enumerate(self.cfg.head_speed):
            d = self.head_target[i] - self.head[i]
            lim = vmax * dt
            self.head[i] += max(-lim, min(lim, d))

    def _camera_frame(self):
        c = self.cfg
        b = self.body
        g = self.gait()
        R_torso = _rz(b.angle + g["yaw"]) @ _ry(g["pitch"]) @ _rx(g["roll"])
        origin = np.array([b.position.x, b.position.y, 0.0]) + _rz(b.angle) @ np.array([0.0, g["sway"], g["bob"]])
        neck = origin + R_torso @ np.array([0.0, 0.0, c.torso_height + c.neck_offset])
        R_head = R_torso @ _rz(self.head[0]) @ _ry(self.head[1])
        pos = neck + R_head @ np.array([c.camera_forward, 0.0, c.camera_up])
        R_cam = R_head @ _ry(math.radians(c.camera_tilt_deg))
        yaw, pitch, roll = euler_of(R_cam)
        return yaw, pitch, roll, pos
