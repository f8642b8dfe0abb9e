"""Adapter: the input adapter of thesis chapter 4 — the Nao's observation in the Pioneer's format.

rg/<r>/obs (kind nao: per object x, y, size, yaw, pitch, time, visible) ->
rg/<r>/obs_as/pioneer (kind pioneer: per object x, y, size, time, visible), so that a
controller made for the Pioneer's camera can drive the Nao (the robot "envisions itself"
as the Pioneer, 4.1).

Two kinds of core, one interface (`reset()`, `step(obs) -> Pioneer observation body`):

  learned    feed-forward nets from `robograft adapt` (models/adapter-<object>-<size>,
             models/adapter-best), per object: the Nao's (x, y, size, yaw, pitch,
             visible) -> the Pioneer's (x, y, size, visible), as in 4.3.1;
  geometric  hand-modelled, beyond the thesis: the blob centre is back-projected through
             the Nao's camera (intrinsics, lens, head angles, mounting) to a ray; the
             object's distance along it comes from its known height (the ball on the
             floor) or its known area and the blob's size (the notebook, whose centre is
             at the Nao's own camera height, where a height plane is useless); the point
             is re-projected into the Pioneer's camera (0.7 m, tilted 22 deg, its wider
             lens and barrel distortion) and the size scaled by the squared distance
             ratio, the focal lengths and the two lenses' local magnification.

`time` is not learned: it passes through from the Nao's observation. It is the same
clock (sim seconds since the object was last seen by this robot), and the controllers'
memory (thesis 3.3) reads it as such; a net asked to reproduce a clock would only add
error to it. A learned `visible` is thresholded at 0.5; x, y and size are clipped to
their ranges, so the output is always a valid Pioneer observation.

A learned model says in its json who decides visibility and memory (`visibility`):
"pioneer_hold" (the default: the feed-forward nets of 4.3.1, behind the hand-written
`PioneerHold` rule) or "learned" (a net that learned them itself, e.g. the recurrent
adapters of `robograft adapt-memory`, trained to say visible when the Pioneer's detector
would; its outputs are used as they come, only thresholded and clipped). Every field of
one object comes from models of one kind.

A learned model must fit: its inputs must be fields of the Nao's observation, its
outputs (of all the models given, together) exactly the Pioneer's non-time fields, each
once. Anything else is refused at load, with a message naming the fields, before the
service announces itself: a swap to it fails and the old adapter stays active.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bus_schema import OBS_FIELDS
from bus_schema.samples import OBJECTS

# Per object: what the learned adapter reads and writes (thesis 4.3.1; `time` passes through).
NAO_INPUTS = ("x", "y", "size", "yaw", "pitch", "visible")
PIONEER_OUTPUTS = ("x", "y", "size", "visible")


class AdapterFieldError(ValueError):
    """A model whose field names do not fit the adapter's input or output."""


def adapter_input_fields(obj: str, with_time: bool = False) -> list[str]:
    return [f"{obj}.{f}" for f in NAO_INPUTS + (("time",) if with_time else ())]


def adapter_output_fields(obj: str) -> list[str]:
    return [f"{obj}.{f}" for f in PIONEER_OUTPUTS]


def required_outputs(objects=OBJECTS) -> list[str]:
    return [f for o in objects for f in adapter_output_fields(o)]


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


TIME_CAP = 60.0  # s: services/detector.py's cap on `time` ('never seen' and 'seen long ago')


def finish(obj_out: dict, nao_obj: dict, learned_visibility: bool = False) -> dict:
    """A valid Pioneer object observation from adapted values; time from the Nao unless the
    model learned it (then clipped to [0, TIME_CAP]). Where the model decides visibility, a
    visible object has time 0, as every detector reports it: the Nao's clock (seconds since
    the Nao saw it) beside a "visible" the Nao does not see is an observation no Pioneer makes."""
    visible = 1 if obj_out["visible"] >= 0.5 else 0
    if "time" in obj_out:
        t = 0.0 if visible else _clip(float(obj_out["time"]), 0.0, TIME_CAP)
    else:
        t = 0.0 if (visible and learned_visibility) else float(nao_obj["time"])
    return {"x": _clip(float(obj_out["x"]), -1.0, 1.0), "y": _clip(float(obj_out["y"]), -1.0, 1.0),
            "size": _clip(float(obj_out["size"]), 0.0, 1.0), "time": t, "visible": visible}


class PioneerHold:
    """The Pioneer detector's semantics (2.2.1) on adapted values, per object.

    An adapted object is visible only when the Nao sees it *and* the adapter puts it in the
    Pioneer's view. Otherwise the output holds the last visible adapted x, y and size (zeros
    before the first), as the Pioneer's own detector holds its last seen values, with
    visible 0. So an adapted observation is always one the Pioneer could have made: never
    "visible" for an object the Nao does not see (a net fed the Nao's held or never-seen
    values answers what it likes there: the learned obstacle adapter said "visible, ahead"
    for a ball the Nao had never seen, and the combined controller turned away from it).
    """

    def __init__(self, objects=OBJECTS):
        self.objects = tuple(objects)
        self.reset()

    def reset(self) -> None:
        self.last = {o: (0.0, 0.0, 0.0) for o in self.objects}

    def __call__(self, obj: str, out: dict, nao_obj: dict) -> dict:
        if out["visible"] and nao_obj["visible"]:
            self.last[obj] = (out["x"], out["y"], out["size"])
            return out
        x, y, size = self.last[obj]
        return {"x": x, "y": y, "size": size, "time": out["time"], "visible": 0}


# ---- learned ---------------------------------------------------------------------------------
VISIBILITY = ("pioneer_hold", "learned")
"""who decides an adapted object's visibility and memory: `PioneerHold`, or the net itself"""


def model_visibility(meta: dict, name: str) -> str:
    """A model's `visibility` (its json); absent: "pioneer_hold" (every adapter before it)."""
    v = meta.get("visibility", "pioneer_hold")
    if not isinstance(v, str) or v not in VISIBILITY:
        raise AdapterFieldError(f"adapter model {name}: visibility {v!r} is not one of {list(VISIBILITY)} "
                                "(\"learned\": the net decides visibility and memory; \"pioneer_hold\": the "
                                "PioneerHold rule does)")
    return v


@dataclass
class _Part:
    name: str
    policy: object
    reads: list  # (object, field) per model input
    writes: list  # (object, field) per model output
    visibility: str = "pioneer_hold"


class LearnedAdapter:
    """One or more nets whose outputs together cover every Pioneer field except time.

    `hold` (default) applies `PioneerHold` to the objects whose models leave visibility to it
    (`visibility` "pioneer_hold"); without it each step is the nets' mapping alone. Objects
    set by models with `visibility` "learned" never pass through the rule.

    `rename` maps a model's object names to the object it is applied to: the "wrong
    adapter" of tables 4.2 / 4.3 is the obstacle's net applied to the target, {"obstacle":
    "target"}.
    """

    def __init__(self, models: list, rename: dict | None = None, objects=OBJECTS, hold: bool = True):
        from learning.policy import load_policy
        self.objects = tuple(objects)
        self.parts: list[_Part] = []
        nao = set(f"{o}.{f}" for o in self.objects for f in OBS_FIELDS["nao"])
        allowed_out = set(required_outputs(self.objects))
        covered: dict[str, str] = {}
        for m in models:
            if isinstance(m, (str, Path)):
                stem = _resolve(m)
                policy, name = load_policy(stem), str(stem)
            else:
                policy, name = m, getattr(m, "meta", {}).get("name", repr(m))
            ren = dict(rename or {})

            def place(f):
                obj, _, fld = f.partition(".")
                return ren.get(obj, obj), fld
            reads = [place(f) for f in policy.input_fields]
            writes = [place(f) for f in policy.output_fields]
            bad_in = [orig for orig, (o, f) in zip(policy.input_fields, reads) if f"{o}.{f}" not in nao]
            if bad_in:
                raise AdapterFieldError(
                    f"adapter model {name}: input fields {policy.input_fields} are not all fields of a Nao "
                    f"observation: {bad_in} not in {sorted(nao)}")
            vis = model_visibility(getattr(policy, "meta", {}) or {}, name)
            # Only a net that learned visibility and memory may also say `time` (the Pioneer's
            # seconds since it last saw the object); behind PioneerHold it passes through.
            may_set = allowed_out | ({f"{o}.time" for o in self.objects} if vis == "learned" else set())
            bad_out = [orig for orig, (o, f) in zip(policy.output_fields, writes) if f"{o}.{f}" not in may_set]
            if bad_out:
                raise AdapterFieldError(
                    f"adapter model {name}: output fields {policy.output_fields} are not Pioneer observation "
                    f"fields the adapter sets: {bad_out} not in {sorted(may_set)} "
                    f"(time passes through from the Nao unless the model's visibility is \"learned\")")
            for o, f in writes:
                k = f"{o}.{f}"
                if k in covered:
                    raise AdapterFieldError(f"adapter models {covered[k]} and {name} both set {k}")
                covered[k] = name
            self.parts.append(_Part(name, policy, reads, writes, vis))
        missing = [f for f in required_outputs(self.objects) if f not in covered]
        if missing:
            raise AdapterFieldError(
                f"adapter model(s) {[p.name for p in self.parts]} leave Pioneer fields {missing} unset: give "
                f"models that together cover {required_outputs(self.objects)} (e.g. models/adapter-best, or "
                f"models/adapter-target-N,models/adapter-obstacle-N)")
        kind_of: dict[str, tuple] = {}
        for p in self.parts:
            for o, _ in p.writes:
                prev = kind_of.setdefault(o, (p.visibility, p.name))
                if prev[0] != p.visibility:
                    raise AdapterFieldError(
                        f"adapter models {prev[1]} (visibility {prev[0]}) and {p.name} (visibility {p.visibility}) "
                        f"both set fields of {o}: one object's visibility is either learned or PioneerHold's")
        held = tuple(o for o in self.objects if kind_of[o][0] == "pioneer_hold")
        self.visibility = {o: kind_of[o][0] for o in self.objects}
        self._x = [np.zeros(len(p.reads)) for p in self.parts]
        self.hold = PioneerHold(held) if hold and held else None

    def reset(self) -> None:
        for p in self.parts:
            p.policy.reset()
        if self.hold is not None:
            self.hold.reset()

    def step(self, obs: dict) -> dict:
        vals = {o: {} for o in self.objects}
        for p, x in zip(self.parts, self._x):
            for i, (o, f) in enumerate(p.reads):
                x[i] = obs[o][f]
            y = p.policy.step(x)
            for i, (o, f) in enumerate(p.writes):
                vals[o][f] = float(y[i])
        out = {o: finish(vals[o], obs[o], self.visibility[o] == "learned") for o in self.objects}
        if self.hold is not None:
            out.update({o: self.hold(o, out[o], obs[o]) for o in self.hold.objects})
        return {"kind": "pioneer", **out}


def _resolve(stem) -> Path:
    from services.learned import resolve_model
    return resolve_model(stem, "adapter model", "`robograft calibrate` then `robograft adapt`")


# ---- geometric -------------------------------------------------------------------------------
@dataclass(frozen=True)
class ObjectGeometry:
    height: float  # m above the floor of the centre the detector sees
    area: float  # m^2 the object shows a camera facing it
    range_from: str  # "plane" (height of the centre) or "size" (area and blob size)
    aspect: float = 1.0  # width / height it shows a camera facing it


def default_objects() -> dict:
    from sim.world import WorldConfig
    w = WorldConfig()
    return {"target": ObjectGeometry(w.stand_h + w.notebook_h / 2, w.notebook_w * w.notebook_h, "size",
                                     w.notebook_w / w.notebook_h),
            "obstacle": ObjectGeometry(w.ball_r, math.pi * w.ball_r ** 2, "plane", 1.0)}


@dataclass(frozen=True)
class _Cam:
    width: int
    height: int
    fx: float
    fy: float
    k1: float
    k2: float


def _cam(cfg) -> _Cam:
    return _Cam(cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.k1, cfg.k2)


def _distort(c: _Cam, xn: float, yn: float) -> tuple[float, float, float]:
    """Ideal normalised point -> distorted one, and the local area magnification there."""
    s = xn * xn + yn * yn
    g = 1.0 + c.k1 * s + c.k2 * s * s
    dg = c.k1 + 2.0 * c.k2 * s
    return xn * g, yn * g, g * (g + 2.0 * dg * s)


def _undistort(c: _Cam, xd: float, yd: float) -> tuple[float, float, float]:
    xn, yn = xd, yd
    for _ in range(8):  # fixed point: converges in a few steps for these mild lenses
        s = xn * xn + yn * yn
        g = 1.0 + c.k1 * s + c.k2 * s * s
        xn, yn = xd / g, yd / g
    return (xn, yn) + (_distort(c, xn, yn)[2],)


def _rot(yaw: float, pitch: float, roll: float = 0.0):
    """sim.camera.rotation as tuples: rows right, down, forward (world coordinates)."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    f = (cy * cp, sy * cp, -sp)
    r = (sy, -cy, 0.0)
    d = (f[1] * r[2] - f[2] * r[1], f[2] * r[0] - f[0] * r[2], f[0] * r[1] - f[1] * r[0])
    if roll:
        cr, sr = math.cos(roll), math.sin(roll)
        r, d = tuple(cr * a + sr * b for a, b in zip(r, d)), tuple(-sr * a + cr * b for a, b in zip(r, d))
    return r, d, f


def reproject(P, dist_src: float, mag_src: float, bsize: float, src: _Cam, dst: _Cam, pos, R):
    """A point P (body frame) that camera `src` sees as a blob of size `bsize` at distance
    `dist_src` (local lens magnification `mag_src`) -> (x, y, size) of its blob in camera `dst`
    at `pos` with rotation `R` (_rot's rows); None behind it or at infinity. The size scales by
    the squared distance ratio, the focal lengths, the resolutions and the two lenses' local
    magnification."""
    c = dst
    r, d, f = R
    q = tuple(P[i] - pos[i] for i in range(3))
    zc = sum(q[i] * f[i] for i in range(3))
    if zc < 0.05:
        return None
    xn = sum(q[i] * r[i] for i in range(3)) / zc
    yn = sum(q[i] * d[i] for i in range(3)) / zc
    xd, yd, mag_p = _distort(c, xn, yn)
    x = xd * c.fx / (c.width / 2)
    y = yd * c.fy / (c.height / 2)
    dist_p = math.sqrt(sum(v * v for v in q))
    nc = src
    size = bsize * (dist_src / dist_p) ** 2 * (c.fx * c.fy) / (nc.fx * nc.fy) \
        * (nc.width * nc.height) / (c.width * c.height) * mag_p / mag_src
    if not all(math.isfinite(v) for v in (x, y, size)):  # a point at infinity: no place to put it
        return None
    return x, y, size


class GeometricAdapter:
    """Hand-modelled: Nao camera (on its head, standing) -> the Pioneer's camera at the same
    body pose. Pure geometry from the robots' and the objects' dimensions; no data."""

    def __init__(self, objects: dict | None = None, nao_cfg=None, nao_camera=None, pioneer_cfg=None,
                 pioneer_camera=None, body=None, hold: bool = False):
        """`body`: the observing body's declaration (sim.bodies.Body), in place of the Nao's: its
        camera and mount, and its head if it has one; a body without a head looks along its
        fixed mount, so its observation needs no head angles.

        `hold` ('geometric-hold'): an object the body does not see now is reported as the
        Pioneer's detector reports one it does not see (PioneerHold: its last adapted values,
        visible 0, the time since). Without it, an object out of the body's view is put where
        the body last saw it, in the body's frame of that moment, and called visible wherever
        that falls in the Pioneer's view: a ball the Nao lost 10 s ago stays "visible, ahead"
        while the Nao walks past it (measured on the Nao's validation episodes: the defined
        controller then avoids a ball that is no longer there)."""
        from sim.nao import NAO_CAMERA, NaoConfig
        from sim.pioneer import PIONEER_CAMERA, PioneerConfig
        if body is not None:
            nao_cfg, nao_camera = body.config, body.camera
        self.head = body is None or body.head
        self.nao_cfg = nao_cfg or NaoConfig()
        self.nao_cam = _cam(nao_camera or NAO_CAMERA)
        self.pio_cfg = pioneer_cfg or PioneerConfig()
        self.pio_cam = _cam(pioneer_camera or PIONEER_CAMERA)
        self.geometry = objects or default_objects()
        p = self.pio_cfg
        self._pio_pos = (p.camera_forward, 0.0, p.camera_height)
        self._pio_R = _rot(0.0, math.radians(p.camera_tilt_deg))
        self.hold = PioneerHold() if hold else None

    def reset(self) -> None:
        if self.hold is not None:
            self.hold.reset()

    def nao_camera_pose(self, yaw: float, pitch: float) -> tuple:
        """The standing Nao's camera (x, y, z, yaw, pitch, roll) in its body frame: sim/nao.py's
        chain (torso, neck, head yaw then pitch, lens offset, tilt) without the gait. A body
        without a head: its fixed mount (ahead of its centre, at its height, at its tilt)."""
        c = self.nao_cfg
        if not self.head:
            return (c.camera_forward, 0.0, c.camera_height, 0.0, math.radians(c.camera_tilt_deg), 0.0)
        cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
        # R_head = Rz(yaw) Ry(pitch); pos = neck + R_head (forward, 0, up)
        a, u = c.camera_forward, c.camera_up
        x = cy * (cp * a + sp * u)
        y = sy * (cp * a + sp * u)
        z = c.torso_height + c.neck_offset - sp * a + cp * u
        return (x, y, z, yaw, pitch + math.radians(c.camera_tilt_deg), 0.0)

    def uncut(self, obj: str, x: float, y: float, size: float) -> tuple[float, float, float]:
        """The blob as it would be without the image border: an object cut by the border
        shows a smaller blob whose centre is pulled inwards. With the object's known aspect
        the cut side's true extent follows from the uncut side's (one side cut only)."""
        cam, g = self.nao_cam, self.geometry[obj]
        W, H = cam.width, cam.height
        rho = g.aspect * cam.fx / cam.fy
        u, v, A = x * W / 2, y * H / 2, size * W * H
        if A <= 0:
            return x, y, size
        h = math.sqrt(A / rho)
        w = rho * h
        tol = 1.0  # px
        fits_x, fits_y = abs(u) + w / 2 <= W / 2 + tol, abs(v) + h / 2 <= H / 2 + tol
        if fits_x and fits_y:
            return x, y, size
        if not fits_x:
            wv = max(1.0, W - 2 * abs(u))  # from the border to the blob's inner edge
            hv = A / wv
            wt = rho * hv
            if wt > wv and abs(v) + hv / 2 <= H / 2 + tol:
                ut = math.copysign(W / 2 - wv + wt / 2, u)
                return ut / (W / 2), y, wt * hv / (W * H)
        if not fits_y:
            hv = max(1.0, H - 2 * abs(v))
            wv = A / hv
            ht = wv / rho
            if ht > hv and abs(u) + wv / 2 <= W / 2 + tol:
                vt = math.copysign(H / 2 - hv + ht / 2, v)
                return x, vt / (H / 2), wv * ht / (W * H)
        return x, y, size  # cut on two sides: nothing tells how much is missing

    def object_point(self, obj: str, o: dict):
        """Where the Nao's observation of `obj` puts it (body frame), its distance, the lens's
        local magnification there and the blob's size without the image border; or None."""
        cam, g = self.nao_cam, self.geometry[obj]
        px, py, pz, cyaw, cpitch, _ = self.nao_camera_pose(o["yaw"], o["pitch"]) if self.head else self.nao_camera_pose(0, 0)
        bx, by, bsize = self.uncut(obj, o["x"], o["y"], o["size"])
        xd = bx * (cam.width / 2) / cam.fx
        yd = by * (cam.height / 2) / cam.fy
        xn, yn, mag = _undistort(cam, xd, yd)
        r, d, f = _rot(cyaw, cpitch)
        ray = tuple(xn * r[i] + yn * d[i] + f[i] for i in range(3))
        norm = math.sqrt(sum(v * v for v in ray))
        ray = tuple(v / norm for v in ray)
        t = None
        if g.range_from == "plane" and ray[2] < -0.05:
            t = (g.height - pz) / ray[2]
        if t is None or t <= 0:
            if bsize * cam.width * cam.height < 0.5:  # no blob the detector reports: nothing to range by
                return None
            # Distance along the optical axis from the area the blob covers (pinhole, facing).
            pix = bsize * cam.width * cam.height / mag
            z_axis = math.sqrt(g.area * cam.fx * cam.fy / pix)
            t = z_axis * math.sqrt(1.0 + xn * xn + yn * yn)
        return (px + t * ray[0], py + t * ray[1], pz + t * ray[2]), t, mag, bsize

    def step_object(self, obj: str, o: dict) -> dict:
        got = self.object_point(obj, o)
        if got is None:
            return {"x": 0.0, "y": 0.0, "size": 0.0, "visible": 0}
        P, dist_nao, mag_nao, bsize = got
        seen = reproject(P, dist_nao, mag_nao, bsize, self.nao_cam, self.pio_cam, self._pio_pos, self._pio_R)
        if seen is None:
            return {"x": 0.0, "y": 0.0, "size": 0.0, "visible": 0}
        # Visible where the Pioneer's fixed wide camera would have the object in view, taking it to
        # be where the Nao last saw it: a Nao that looks elsewhere does not blind the Pioneer.
        x, y, size = seen
        inside = abs(x) <= 1.0 and abs(y) <= 1.0
        return {"x": x, "y": y, "size": size, "visible": 1 if inside else 0}

    def step(self, obs: dict) -> dict:
        out = {"kind": "pioneer"}
        for obj in OBJECTS:
            o = obs[obj]
            if not o["visible"] and o["size"] <= 0:
                # Never seen: what a Pioneer that never saw it reports.
                out[obj] = {"x": 0.0, "y": 0.0, "size": 0.0, "time": float(o["time"]), "visible": 0}
            else:
                out[obj] = finish(self.step_object(obj, o), o)
            if self.hold is not None:
                out[obj] = self.hold(obj, out[obj], o)
        return out


class ViaAdapter:
    """Hand-modelled, the first link of a chained migration (thesis 4.5: "map the new robot's
    sensory input onto the Nao's sensory input and then use the already existing adapter"):
    body B's observation -> the observation body C makes of the same world, in C's format, so
    that C's own adapter (geometric or learned) takes it on into the Pioneer's.

    Each object is located from B's camera as GeometricAdapter locates it, then projected into
    C's camera. A C with a head is taken to look at each object (the head angles that centre it,
    within the head's joint limits), as its gaze does with the target, and those angles are the
    object's `yaw` and `pitch`; a C without one looks along its fixed mount. An object is visible
    where B sees it and it falls in C's image; an object B only remembers keeps B's `time` and is
    placed where B last saw it, not visible; one B never saw stays zeros."""

    def __init__(self, source, via):
        from sim.bodies import load_body
        self.src, self.via = load_body(source), load_body(via)
        self.locate = GeometricAdapter(body=self.src)
        self.aim = GeometricAdapter(body=self.via)  # its nao_camera_pose: C's camera chain
        self.cam = _cam(self.via.camera)
        self.kind = self.via.obs_format
        c = self.via.config
        if self.via.head:
            self._yaw = tuple(math.radians(v) for v in c.yaw_limits_deg)
            self._pitch = tuple(math.radians(v) for v in c.pitch_limits_deg)

    def reset(self) -> None:
        pass

    def head_towards(self, P) -> tuple[float, float]:
        """C's head angles (yaw, pitch; pitch > 0 down) that centre the point P, clipped to the
        joint limits: the camera's own position moves with the head, so a few fixed-point steps."""
        tilt = math.radians(self.via.config.camera_tilt_deg)
        yaw = pitch = 0.0
        for _ in range(4):
            x, y, z, _cy, _cp, _ = self.aim.nao_camera_pose(yaw, pitch)
            dx, dy, dz = P[0] - x, P[1] - y, P[2] - z
            yaw = _clip(math.atan2(dy, dx), *self._yaw)
            pitch = _clip(math.atan2(-dz, math.hypot(dx, dy)) - tilt, *self._pitch)
        return yaw, pitch

    def step_object(self, obj: str, o: dict) -> dict:
        out = {"x": 0.0, "y": 0.0, "size": 0.0, "visible": 0}
        if self.kind == "nao":
            out.update(yaw=0.0, pitch=0.0)
        got = self.locate.object_point(obj, o)
        if got is None:
            return out
        P, dist, mag, bsize = got
        yaw = pitch = 0.0
        if self.via.head:
            yaw, pitch = self.head_towards(P)
        x, y, z, cyaw, cpitch, _ = self.aim.nao_camera_pose(yaw, pitch)
        seen = reproject(P, dist, mag, bsize, self.locate.nao_cam, self.cam, (x, y, z), _rot(cyaw, cpitch))
        if self.kind == "nao":
            out.update(yaw=yaw, pitch=pitch)
        if seen is None:
            return out
        sx, sy, size = seen
        inside = abs(sx) <= 1.0 and abs(sy) <= 1.0
        out.update(x=_clip(sx, -1.0, 1.0), y=_clip(sy, -1.0, 1.0), size=_clip(size, 0.0, 1.0),
                   visible=1 if (inside and o["visible"]) else 0)
        return out

    def step(self, obs: dict) -> dict:
        if obs.get("kind") != self.src.obs_format:
            raise ValueError(f"the {self.src.name} -> {self.via.name} adapter takes a {self.src.obs_format} "
                             f"observation, got kind {obs.get('kind')!r}")
        out = {"kind": self.kind}
        for obj in OBJECTS:
            o = obs[obj]
            if not o["visible"] and o["size"] <= 0:
                out[obj] = {"x": 0.0, "y": 0.0, "size": 0.0, "time": float(o["time"]), "visible": 0}
                if self.kind == "nao":
                    out[obj].update(yaw=0.0, pitch=0.0)
            else:
                out[obj] = {**self.step_object(obj, o), "time": float(o["time"])}
        return out


class ChainedAdapter:
    """Adapters in series (a chained migration): B -> C's format (ViaAdapter), then C's own
    adapter into the Pioneer's."""

    def __init__(self, *links):
        self.links = links

    def reset(self) -> None:
        for a in self.links:
            a.reset()

    def step(self, obs: dict) -> dict:
        for a in self.links:
            obs = a.step(obs)
        return obs


class IdentityAdapter:
    """The Nao's x, y, size, visible taken as the Pioneer's: what a controller sees with no
    adapter at all (the baseline any adapter has to beat)."""

    def reset(self) -> None:
        pass

    def step(self, obs: dict) -> dict:
        return {"kind": "pioneer", **{o: {f: obs[o][f] for f in OBS_FIELDS["pioneer"]} for o in OBJECTS}}


BUILTIN = ("geometric", "geometric-hold", "identity")
"""the adapters that are code, not a model file: derived from the two declarations, or none"""


@dataclass
class Adapter:
    """The adapter core: a spec ('geometric', 'identity', or models/NAME[,models/NAME2]) and the
    core it names. Nao observation in, Pioneer observation body out."""
    spec: str = "geometric"
    rename: dict = field(default_factory=dict)
    body: object = None  # the observing body (sim.bodies.Body); None: the Nao

    def __post_init__(self):
        self.expects = "nao" if self.body is None else self.body.obs_format
        if self.spec in ("geometric", "geometric-hold"):
            self.core = GeometricAdapter(body=self.body, hold=self.spec == "geometric-hold")
        elif self.spec == "identity":
            self.core = IdentityAdapter()
        else:
            if self.expects != "nao":
                # a learned adapter reads the head angles of a Nao-format observation (LearnedAdapter)
                raise ValueError(f"adapter {self.spec!r}: a learned adapter maps a body with a head (the Nao's "
                                 f"observation format); the {self.body.name} has none: use 'geometric' or 'identity'")
            self.core = LearnedAdapter([s for s in self.spec.split(",") if s], rename=self.rename)

    def reset(self) -> None:
        self.core.reset()

    def step(self, obs: dict) -> dict:
        if obs.get("kind") != self.expects:
            raise ValueError(f"the adapter takes a {self.expects} observation, got kind {obs.get('kind')!r}")
        return self.core.step(obs)


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-adapter", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--model", default="geometric",
                   help="'geometric' (hand-modelled), 'geometric-hold' (the same, an object out of view held as the "
                        "Pioneer's detector holds it), 'identity', or models/NAME[,models/NAME2] (learned)")
    p.add_argument("--kind", default=None,
                   help="the observing body: a declared body or a body file (default: the robot name without digits)")
    args = p.parse_args(argv)
    try:
        from sim.bodies import load_body
        core = Adapter(args.model, body=load_body(runtime.robot_kind(args)))
    except (OSError, ValueError) as e:
        # Refused before announcing: a swap to this instance fails and the old one stays.
        print(f"adapter: cannot use model {args.model!r}: {e}", file=sys.stderr)
        return 1
    svc = runtime.Service("adapter", args, {"model": args.model, "input": "obs", "output": "obs_as/pioneer"})
    svc.model = args.model
    out = svc.publisher("obs_as", "pioneer")
    # The learned adapter's hold (and a recurrent net's state) is per episode, as in
    # robograft/pipeline.py, which resets every core at each episode's start.
    svc.on_episode(lambda d: core.reset())

    def on_obs(d):
        adapted = core.step(d)
        out.put(adapted, d["stamp"], d["tick"], d["episode"])
        if svc.rerun.on:
            for obj in OBJECTS:
                svc.rerun.scalars(f"{svc.robot}/obs_as/pioneer/{obj}", adapted[obj])

    svc.subscribe("obs", on_obs)
    return svc.run()


if __name__ == "__main__":
    from services.runtime import service_main
    service_main(main)  # exits without the interpreter's finalization: services/runtime.exit_process
