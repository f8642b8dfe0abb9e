"""The world: a walled arena with a red notebook standing upright on a stand (the target)
and a fist-sized green ball (the obstacle), in one pymunk space shared by every robot.

Sizes (documented in the README): the notebook is a large 0.46 x 0.38 m notebook on a
0.30 m stand, so that the Pioneer's approach band (35-50 % of the image, thesis 3.3.2)
puts its camera roughly 0.45-0.55 m from the notebook's face; the ball is 9 cm across
(a fist).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from sim.camera import Primitive
from sim.scenario import ARENA

ROBOT, WALL, TARGET, OBSTACLE = 1, 2, 3, 4
CONTACT_NAMES = {WALL: "wall", TARGET: "target", OBSTACLE: "obstacle"}
DETECTED = ("target", "obstacle")
"""the primitives a robot's detector looks for (by name), each with a colour of its own"""

# True colours (BGR) before any camera's response.
RED = (40, 30, 205)
GREEN = (50, 175, 55)
FLOOR = (118, 128, 138)
WALLS = (196, 196, 190)
CEILING = (150, 150, 150)
STAND = (70, 70, 75)
PAGES = (228, 228, 225)


@dataclass(frozen=True)
class WorldConfig:
    arena: tuple = ARENA  # x0, y0, x1, y1 (m): where scenario files are checked against
    wall_height: float = 1.6
    notebook_w: float = 0.46
    notebook_h: float = 0.38
    notebook_t: float = 0.03
    stand_h: float = 0.30
    stand_w: float = 0.30
    ball_r: float = 0.045
    dt: float = 0.1  # control tick (s): the thesis's robots observed every 0.1 s
    substeps: int = 6  # physics sub-steps per tick (60 Hz)
    start_jitter: tuple = (0.02, 0.03)  # seeded start noise per episode: m, rad


def body_pose(b: pymunk.Body) -> dict:
    """Ground-truth pose of a robot's body: position, heading in (-pi, pi], forward and turn speed."""
    heading = math.atan2(math.sin(b.angle), math.cos(b.angle))
    fwd = b.velocity.dot(b.rotation_vector)
    return {"x": b.position.x, "y": b.position.y, "heading": heading, "v": fwd, "w": b.angular_velocity}


def add_driven_body(space: pymunk.Space, mass: float, radius: float, x: float, y: float, heading: float,
                    pivot_force: float, gear_force: float) -> tuple[pymunk.Body, pymunk.Body]:
    """A round robot body driven through a kinematic control body with a pivot and a gear joint
    of limited force (pymunk's 'tank' pattern), so contacts push back and crashes are real
    collisions rather than bodies tunnelling through walls. Returns (body, control body)."""
    body = pymunk.Body(mass, pymunk.moment_for_circle(mass, 0, radius))
    body.position = (x, y)
    body.angle = heading
    shape = pymunk.Circle(body, radius)
    shape.collision_type = ROBOT
    shape.friction = 0.7
    ctl = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    ctl.position = (x, y)
    ctl.angle = heading
    pivot = pymunk.PivotJoint(ctl, body, (0, 0), (0, 0))
    pivot.max_bias = 0
    pivot.max_force = pivot_force
    gear = pymunk.GearJoint(ctl, body, 0.0, 1.0)
    gear.error_bias = 0
    gear.max_bias = 50
    gear.max_force = gear_force
    space.add(body, shape, ctl, pivot, gear)
    return body, ctl


def _box_faces(cx, cy, heading, w, d, z0, z1):
    """Quads (and outward normals) of an upright box: w across the face, d deep."""
    c, s = math.cos(heading), math.sin(heading)
    n = np.array([c, s, 0.0])  # face normal
    t = np.array([-s, c, 0.0])  # along the face
    ctr = np.array([cx, cy, 0.0])
    corners = [ctr + a * n * d / 2 + b * t * w / 2 for a, b in ((1, -1), (1, 1), (-1, 1), (-1, -1))]
    quads, normals = [], []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        quads.append(np.array([a + [0, 0, z0], b + [0, 0, z0], b + [0, 0, z1], a + [0, 0, z1]]))
        mid = (a + b) / 2 - ctr
        normals.append(mid / np.linalg.norm(mid))
    quads.append(np.array([c_ + [0, 0, z1] for c_ in corners]))
    normals.append(np.array([0, 0, 1.0]))
    return quads, normals


class World:
    """Static scene + pymunk space. Robots add their own bodies; contacts are recorded."""

    def __init__(self, cfg: WorldConfig = WorldConfig()):
        self.cfg = cfg
        self.space = None
        self.contact: str | None = None
        self.background: list[Primitive] = []
        self.objects: list[Primitive] = []
        self.target_pose = None
        self.obstacle_pos = None

    def build(self, target, obstacle) -> None:
        cfg = self.cfg
        sp = pymunk.Space()
        sp.collision_slop = 0.001  # default 0.1 is in world units: 10 cm here
        self.space = sp
        self.contact = None
        x0, y0, x1, y1 = cfg.arena
        for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
            seg = pymunk.Segment(sp.static_body, a, b, 0.02)
            seg.collision_type = WALL
            sp.add(seg)
        tx, ty, th = target
        c, s = math.cos(th), math.sin(th)
        half = cfg.stand_w / 2
        stand_pts = [(tx + a * c - b * s, ty + a * s + b * c) for a, b in ((-half, -half), (half, -half), (half, half), (-half, half))]
        stand = pymunk.Poly(sp.static_body, stand_pts)
        stand.collision_type = TARGET
        sp.add(stand)
        self.target_pose = (tx, ty, th)
        self.obstacle_pos = None
        if obstacle is not None:
            ball = pymunk.Circle(sp.static_body, cfg.ball_r, tuple(obstacle))
            ball.collision_type = OBSTACLE
            sp.add(ball)
            self.obstacle_pos = (float(obstacle[0]), float(obstacle[1]))
        for other in (WALL, TARGET, OBSTACLE):
            sp.on_collision(ROBOT, other, begin=self._on_contact, data={"what": CONTACT_NAMES[other]})
        self._build_primitives()

    def _on_contact(self, arb, space, data):
        if self.contact is None:
            self.contact = data["what"]

    def _build_primitives(self) -> None:
        cfg = self.cfg
        x0, y0, x1, y1 = cfg.arena
        big = 50.0
        floor = Primitive("floor", FLOOR, [np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)], [None])
        # A ceiling far above, so that nothing is ever left undrawn.
        ceiling = Primitive("ceiling", CEILING, [np.array([[-big, -big, 3], [big, -big, 3], [big, big, 3], [-big, big, 3]], float)], [None])
        h = cfg.wall_height
        walls = Primitive("walls", WALLS)
        for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
            walls.polygons.append(np.array([[a[0], a[1], 0], [b[0], b[1], 0], [b[0], b[1], h], [a[0], a[1], h]], float))
            walls.normals.append(None)
        self.background = [ceiling, floor, walls]
        tx, ty, th = self.target_pose
        quads, normals = _box_faces(tx, ty, th, cfg.stand_w, cfg.stand_w, 0.0, cfg.stand_h)
        stand = Primitive("stand", STAND, quads, normals)
        # The notebook sits at the front edge of the stand, its red face along the heading.
        off = cfg.stand_w / 2 - cfg.notebook_t / 2
        nx, ny = tx + off * math.cos(th), ty + off * math.sin(th)
        quads, normals = _box_faces(nx, ny, th, cfg.notebook_w, cfg.notebook_t, cfg.stand_h, cfg.stand_h + cfg.notebook_h)
        # Front, back and spine red (a cover), top edge white (pages).
        self.target_face = quads[0]
        notebook = Primitive("target", RED, quads[:4], normals[:4])
        pages = Primitive("pages", PAGES, quads[4:], normals[4:])
        self.objects = [stand, notebook, pages]
        if self.obstacle_pos is not None:
            ox, oy = self.obstacle_pos
            self.objects.append(Primitive("obstacle", GREEN, sphere=(np.array([ox, oy, cfg.ball_r]), cfg.ball_r)))

    def target_face_centre(self) -> np.ndarray:
        return self.target_face.mean(axis=0)

    def step(self, substep_dt: float) -> None:
        self.space.step(substep_dt)


def scene_primitives(target, obstacle=None, cfg: WorldConfig = WorldConfig()) -> tuple[list, list]:
    """(background, objects): what a camera draws of the world with the target at (x, y, heading)
    and the obstacle at (x, y) or none, the same primitives `World.build` makes (no physics)."""
    w = World(cfg)
    w.target_pose = tuple(float(v) for v in target)
    w.obstacle_pos = None if obstacle is None else (float(obstacle[0]), float(obstacle[1]))
    w._build_primitives()
    return w.background, w.objects
