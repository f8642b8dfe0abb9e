"""A pinhole camera with its own colour response, sensor noise and lens distortion,
rendering the world's primitives with OpenCV (painter's algorithm: far to near).

Camera frame is OpenCV's: x right, y down, z forward. A camera pose is
(x, y, z, yaw, pitch, roll) in the world: yaw counter-clockwise from +x, pitch
positive = looking down (so negative pitch looks up, the thesis's head convention).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

NEAR = 0.02  # m: geometry closer than this to the lens is clipped
VIEW_MARGIN_PX = 4  # source pixels around an object's extent that its view covers too (Camera._roi)
_LENS_CACHE: dict = {}  # lens -> (remap maps, margin)
_NOISE_CACHE: dict = {}  # sensor -> noise bank


@dataclass(frozen=True)
class CameraConfig:
    width: int = 320
    height: int = 240
    hfov_deg: float = 70.0
    vfov_deg: float | None = None  # None: square pixels, from the aspect ratio
    # Barrel distortion (k1 < 0) of a cheap wide webcam; applied to the rendered image.
    k1: float = -0.18
    k2: float = 0.02
    # Colour response: out = M @ bgr + offset, per camera (thesis 4.3, figure 4.2).
    colour_matrix: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    colour_offset: tuple = (0.0, 0.0, 0.0)
    noise_std: float = 6.0  # grey levels, per pixel and channel
    brightness_jitter: float = 4.0  # grey levels, per frame
    noise_bank: int = 16  # pre-drawn noise frames, picked at random per frame (speed)

    @property
    def fx(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def fy(self) -> float:
        if self.vfov_deg is None:
            return self.fx
        return (self.height / 2) / math.tan(math.radians(self.vfov_deg) / 2)


def rotation(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """World-to-camera rotation (rows: camera right, down, forward in world coordinates)."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    f = np.array([cy * cp, sy * cp, -sp])
    r = np.array([sy, -cy, 0.0])
    # f x r written out (np.cross's own formula, term for term; it costs ~20 us a call)
    d = np.array([f[1] * r[2] - f[2] * r[1], f[2] * r[0] - f[0] * r[2], f[0] * r[1] - f[1] * r[0]])
    if roll:
        cr, sr = math.cos(roll), math.sin(roll)
        r, d = cr * r + sr * d, -sr * r + cr * d
    return np.stack([r, d, f])


@dataclass
class Primitive:
    """What the camera draws: convex planar polygons or a sphere, with a true colour."""
    name: str
    colour: tuple  # true BGR
    polygons: list = field(default_factory=list)  # list of (n, 3) arrays, world frame
    normals: list = field(default_factory=list)  # outward normal per polygon, or None = two-sided
    sphere: tuple | None = None  # (centre (3,), radius)

    def centre(self) -> np.ndarray:
        if self.sphere is not None:
            return np.asarray(self.sphere[0])
        cached = getattr(self, "_centre", None)
        if cached is None or cached[0] != len(self.polygons):
            cached = self._centre = (len(self.polygons), np.mean(np.concatenate(self.polygons), axis=0))
        return cached[1]


def _stacked(p: Primitive):
    """(n_poly, n_vert, 3) vertices and (n_poly, 3) normals (zero = two-sided), cached on p."""
    cached = getattr(p, "_stacked", None)
    if cached is None:
        verts = np.asarray(p.polygons, float)
        normals = None
        if p.normals and any(n is not None for n in p.normals):
            normals = np.array([np.zeros(3) if n is None else np.asarray(n, float) for n in p.normals])
        cached = p._stacked = (verts, normals)
    return cached


class _Scene:
    """The polygons of a list of primitives, stacked: vertices (n, n_vert, 3), outward
    normals (n, 3; zero where two-sided), which are two-sided, and each primitive's rows."""

    def __init__(self, prims: list[Primitive]):
        verts, normals, span = [], [], {}
        for p in prims:
            v, nrm = _stacked(p)
            span[id(p)] = (len(verts), len(verts) + len(v))
            verts += list(v)
            normals += list(nrm) if nrm is not None else [np.zeros(3)] * len(v)
        self.span = span
        # Polygons with fewer vertices than the most are padded with their last vertex
        # repeated: the same outline for fillPoly and for the near-plane clip.
        n = max((len(v) for v in verts), default=3)
        verts = [v if len(v) == n else np.concatenate([v, np.repeat(v[-1:], n - len(v), axis=0)]) for v in verts]
        self.verts = np.array(verts, float).reshape(-1, n, 3)
        self.normals = np.array(normals, float).reshape(-1, 3)
        self.two_sided = ~self.normals.any(axis=1)


def _clip_near(pc: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against the plane z = NEAR, camera frame."""
    out = []
    n = len(pc)
    for i in range(n):
        a, b = pc[i], pc[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class Camera:
    """Renders a list of primitives from a camera pose; owns its noise generator."""

    SHIFT = 4  # fillPoly sub-pixel bits

    def __init__(self, cfg: CameraConfig, seed: int = 0):
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        w, h = cfg.width, cfg.height
        self.K = np.array([[cfg.fx, 0, w / 2], [0, cfg.fy, h / 2], [0, 0, 1.0]])
        self._M = np.array(cfg.colour_matrix, float)
        self._off = np.array(cfg.colour_offset, float)
        self._build_distortion()
        self._bank = None
        self._colours = {}
        self._canvas = {}
        self._scene_cache = None
        self._solids = None

    def reseed(self, seed: int) -> None:
        # The noise bank is a property of the sensor (drawn once, from seed 0); the
        # episode's seed decides which frame of it, and the brightness jitter, per tick.
        self.rng = np.random.default_rng(seed)

    def _build_distortion(self) -> None:
        """Output pixel -> where it comes from in an ideal pinhole render with a margin.

        A pure function of the lens: built once per process for each (size, focal lengths,
        k1, k2) and shared, read-only, by every camera with that lens (a new episode's
        camera costs nothing then; building it takes ~20 ms)."""
        cfg = self.cfg
        key = (cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.k1, cfg.k2)
        if key not in _LENS_CACHE:
            _LENS_CACHE[key] = self._lens_map()
        self._map, self._margin = _LENS_CACHE[key]

    def _lens_map(self) -> tuple:
        cfg = self.cfg
        w, h = cfg.width, cfg.height
        if cfg.k1 == 0 and cfg.k2 == 0:
            return None, (0, 0)
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        dist = np.array([cfg.k1, cfg.k2, 0, 0, 0], float)
        und = cv2.undistortPoints(pts, self.K, dist, None, None, None,
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6)).reshape(-1, 2)
        su = und[:, 0] * cfg.fx + w / 2
        sv = und[:, 1] * cfg.fy + h / 2
        mx = int(math.ceil(max(0.0, -su.min(), su.max() - (w - 1)))) + 2
        my = int(math.ceil(max(0.0, -sv.min(), sv.max() - (h - 1)))) + 2
        # Fixed-point maps: remap runs ~1.4x faster than with float maps, to 1/32 pixel.
        maps = cv2.convertMaps((su + mx).reshape(h, w).astype(np.float32),
                               (sv + my).reshape(h, w).astype(np.float32), cv2.CV_16SC2)
        for m in maps:
            m.flags.writeable = False
        return maps, (mx, my)

    def _scene(self, background: list[Primitive], objects: list[Primitive]) -> "_Scene":
        """Every polygon of the primitives stacked into one array, for one projection per
        frame; cached for the last list of primitives (held, so their ids stay theirs)."""
        prims = [p for p in list(background) + list(objects) if p.sphere is None and p.polygons]
        key = tuple(map(id, prims))
        c = self._scene_cache  # read once: another thread may render another scene meanwhile
        if c is None or c[0] != key:
            c = self._scene_cache = (key, prims, _Scene(prims))
        return c[2]

    def response(self, bgr) -> tuple:
        c = np.clip(self._M @ np.asarray(bgr, float) + self._off, 0, 255)
        return tuple(float(a) for a in c)

    def project(self, pose, pw: np.ndarray) -> np.ndarray:
        """World points (n, 3) -> camera frame (n, 3)."""
        R = rotation(pose[3], pose[4], pose[5] if len(pose) > 5 else 0.0)
        return (np.asarray(pw, float) - np.asarray(pose[:3], float)) @ R.T

    def pixel(self, pose, pw) -> tuple[float, float] | None:
        """Ideal (undistorted) pixel of one world point, or None behind the camera."""
        pc = self.project(pose, np.asarray(pw, float).reshape(1, 3))[0]
        if pc[2] < NEAR:
            return None
        return self.cfg.fx * pc[0] / pc[2] + self.cfg.width / 2, self.cfg.fy * pc[1] / pc[2] + self.cfg.height / 2

    def render(self, pose, background: list[Primitive], objects: list[Primitive], noise=True,
               only: str | None = None) -> np.ndarray:
        """BGR uint8 image. `only=name` renders a noise-free 0/255 mask of that object
        (with occlusion by nearer objects), for ground-truth checks. `noise`: True draws the
        frame's noise from the generator, False renders none, a (bank, jitter) pair applies that
        draw (one `Views.noise` says was used)."""
        fr = _Frame(self, pose, background, objects, only)
        img = fr.paint(0, 0, fr.W, fr.H)
        if self._map is not None:
            img = cv2.remap(img, self._map[0], self._map[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if only is not None:
            return img
        draw = self._noise_of(noise)
        return img if draw is None else self._apply_noise(img, draw, 0, 0)

    def draw_noise(self):
        """The next frame's noise draw from the generator, (bank frame, jitter) or None for a
        noise-free sensor: what `render` and `views` take as `noise` to give that frame."""
        return self._draw_noise()

    def _noise_of(self, noise):
        if noise is True:
            return self._draw_noise()
        if noise is False or noise is None:
            return None
        self._load_bank()
        k, jitter = noise
        if not 0 <= int(k) < self.cfg.noise_bank:
            raise ValueError(f"noise bank frame {k} of a sensor with {self.cfg.noise_bank}")
        return int(k), float(jitter)

    # ---- the parts of a frame a detector needs ----------------------------------------------
    def views(self, pose, background: list[Primitive], objects: list[Primitive], names, noise: bool = True,
              full: bool = False) -> "Views":
        """Per object of `names`, the part of the frame `render` would give that can show it:
        the output pixels whose lens footprint touches the object's projected extent (a
        superset, from the lens map's tiles; None where the object is nowhere in the frame),
        each exactly the same pixels as that crop of `render`'s frame. The scene is rasterised
        whole (OpenCV draws a polygon's outline clipped to the canvas, so a smaller canvas
        would move edges that cross it), but only those parts are remapped through the lens
        and given noise, unless `full`, which renders the whole frame (then `Views.frame`) and
        crops it. Both draw the same noise from the generator, as `render` does."""
        fr = _Frame(self, pose, background, objects, None)
        rois = {name: self._roi(fr, name) for name in names}
        draw = self._noise_of(noise)
        if full:
            v = Views.of(self.render(pose, background, objects, draw if draw is not None else False),
                         {n: r and r[0] for n, r in rois.items()})
            v.noise = draw
            return v
        src = fr.paint(0, 0, fr.W, fr.H, [r[1] for r in rois.values() if r is not None])
        return Views(self.cfg.width, self.cfg.height,
                     {n: None if r is None else (r[0][0], r[0][1], self._part(src, r[0], draw)) for n, r in rois.items()},
                     noise=draw)

    def coverage(self, pose, background: list[Primitive], objects: list[Primitive], name: str) -> int:
        """Pixels of `render(..., only=name)` above 127 in its first channel, counted on the
        object's part of the frame alone (every other pixel of that mask is 0)."""
        fr = _Frame(self, pose, background, objects, name)
        r = self._roi(fr, name)
        if r is None:
            return 0
        return int(np.count_nonzero(self._part(fr.paint(0, 0, fr.W, fr.H, [r[1]]), r[0], None)[:, :, 0] > 127))

    def _roi(self, fr: "_Frame", name: str):
        """((x, y, w, h) of the output pixels that read any source pixel of the object's extent,
        (x0, y0, x1, y1) of the source pixels those read, inclusive), or None."""
        box = None
        for p in fr.objects + fr.background:
            if p.name == name:
                e = fr.extent(p)
                if e is not None:
                    box = e if box is None else (min(box[0], e[0]), min(box[1], e[1]), max(box[2], e[2]), max(box[3], e[3]))
        if box is None:
            return None
        x0, y0, x1, y1 = max(0, box[0]), max(0, box[1]), min(fr.W - 1, box[2]), min(fr.H - 1, box[3])
        if x0 > x1 or y0 > y1:
            return None
        # A margin: the pixels around the object's are in its view too, so that a pixel of
        # another primitive that the noise puts in the object's colour box, touching its blob,
        # is in the blob here as in the whole frame.
        m = VIEW_MARGIN_PX
        x0, y0, x1, y1 = max(0, x0 - m), max(0, y0 - m), min(fr.W - 1, x1 + m), min(fr.H - 1, y1 + m)
        if self._map is None:
            return (x0, y0, x1 - x0 + 1, y1 - y0 + 1), (x0, y0, x1, y1)
        t = self._tiles
        hit = (t.x1 >= x0) & (t.x0 <= x1) & (t.y1 >= y0) & (t.y0 <= y1)
        rows, cols = np.flatnonzero(hit.any(axis=1)), np.flatnonzero(hit.any(axis=0))
        if not len(rows):
            return None
        r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        ox, oy = c0 * _TILE, r0 * _TILE
        out = (ox, oy, min(c1 * _TILE, self.cfg.width) - ox, min(r1 * _TILE, self.cfg.height) - oy)
        # What those output pixels read (BORDER_REPLICATE clamps a read beyond the source).
        src = (max(0, int(t.x0[r0:r1, c0:c1].min())), max(0, int(t.y0[r0:r1, c0:c1].min())),
               min(fr.W - 1, int(t.x1[r0:r1, c0:c1].max())), min(fr.H - 1, int(t.y1[r0:r1, c0:c1].max())))
        return out, src

    def _part(self, src: np.ndarray, roi, draw) -> np.ndarray:
        """The output pixels of `roi` from the whole source render `src`: through the lens, and
        with this frame's noise when `draw` is not None."""
        x, y, w, h = roi
        if self._map is not None:
            img = cv2.remap(src, self._map[0][y:y + h, x:x + w], self._map[1][y:y + h, x:x + w], cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
        else:
            img = src[y:y + h, x:x + w].copy()
        return img if draw is None else self._apply_noise(img, draw, x, y)

    @property
    def _tiles(self) -> "_Tiles":
        cfg = self.cfg
        key = (cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.k1, cfg.k2)
        t = _TILE_CACHE.get(key)
        if t is None:
            t = _TILE_CACHE[key] = _Tiles(self._map[0])
        return t

    def _add_noise(self, img: np.ndarray) -> np.ndarray:
        draw = self._draw_noise()
        return img if draw is None else self._apply_noise(img, draw, 0, 0)

    def _draw_noise(self):
        """This frame's pick of the noise bank and its brightness jitter, drawn from the
        generator (None for a noise-free sensor, which draws nothing)."""
        cfg = self.cfg
        if cfg.noise_std <= 0 and cfg.brightness_jitter <= 0:
            return None
        self._load_bank()
        k = int(self.rng.integers(cfg.noise_bank))
        jitter = float(np.round(self.rng.normal(0, cfg.brightness_jitter)))
        return k, jitter

    def _load_bank(self) -> None:
        cfg = self.cfg
        if self._bank is None:
            # Drawing 230k normals per frame costs ~3 ms; a seeded bank of frames, picked
            # at random per frame, keeps the noise i.i.d. enough for a blob detector. Split
            # into positive and negative parts so saturating uint8 add/subtract apply it.
            # Drawn from seed 0, so a property of the sensor: built once per process (~80 ms)
            # and shared, read-only, by the cameras of that sensor.
            shape = (cfg.noise_bank, cfg.height, cfg.width, 3)
            key = (shape, cfg.noise_std)
            if key not in _NOISE_CACHE:
                n = np.clip(np.round(np.random.default_rng(0).normal(0, cfg.noise_std, shape)), -255, 255)
                bank = (np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8))
                for b in bank:
                    b.flags.writeable = False
                _NOISE_CACHE[key] = bank
            self._bank = _NOISE_CACHE[key]

    def _apply_noise(self, img: np.ndarray, draw, ox: int, oy: int) -> np.ndarray:
        """`img` is the frame's pixels from (ox, oy) on: the bank's same pixels are added."""
        k, jitter = draw
        h, w = img.shape[:2]
        out = cv2.subtract(cv2.add(img, self._bank[0][k][oy:oy + h, ox:ox + w]), self._bank[1][k][oy:oy + h, ox:ox + w])
        if jitter > 0:
            out = cv2.add(out, (jitter, jitter, jitter, 0))
        elif jitter < 0:
            out = cv2.subtract(out, (-jitter, -jitter, -jitter, 0))
        return out


_TILE = 8  # output pixels a side of the lens map's tiles (the views' granularity)
_TILE_CACHE: dict = {}  # lens -> _Tiles


class _Tiles:
    """Per tile of the output image, the source pixels its bilinear lookups read: x0..x1, y0..y1
    (inclusive) of every pixel's 2x2 footprint. A fixed-point map holds round(32 x) >> 5, the
    integer part of where a pixel reads; the interpolation reads it and the next one."""

    def __init__(self, map1: np.ndarray):
        h, w = map1.shape[:2]
        ix, iy = map1[..., 0].astype(np.int32), map1[..., 1].astype(np.int32)
        rows, cols = np.arange(0, h, _TILE), np.arange(0, w, _TILE)

        def red(a, f):
            return f.reduceat(f.reduceat(a, rows, axis=0), cols, axis=1)
        self.x0, self.x1 = red(ix, np.minimum), red(ix, np.maximum) + 1
        self.y0, self.y1 = red(iy, np.minimum), red(iy, np.maximum) + 1


@dataclass
class Views:
    """What a colour-blob detector needs of a frame: per object name, (x, y, pixels) of the part
    of the width x height frame that can show it, or None where nothing of it is in the frame.
    `frame` is the whole frame when it was rendered too (recording, viewers)."""
    width: int
    height: int
    crops: dict
    frame: np.ndarray | None = None
    noise: tuple | None = None
    """(noise bank frame, brightness jitter) the frame was given, None: none"""

    @classmethod
    def of(cls, frame: np.ndarray, rois: dict) -> "Views":
        """The views of a whole frame: `rois` maps each object to its (x, y, w, h) or None."""
        h, w = frame.shape[:2]
        crops = {}
        for name, r in rois.items():
            if r is None:
                crops[name] = None
                continue
            x, y, rw, rh = (int(v) for v in r)
            if x < 0 or y < 0 or rw < 1 or rh < 1 or x + rw > w or y + rh > h:
                raise ValueError(f"view of {name!r} at {r} is not inside the {w}x{h} frame")
            crops[name] = (x, y, frame[y:y + rh, x:x + rw])
        return cls(w, h, crops, frame)

    def rois(self) -> dict:
        """name -> (x, y, w, h) or None: what `of` takes back."""
        return {n: None if c is None else (c[0], c[1], c[2].shape[1], c[2].shape[0]) for n, c in self.crops.items()}


class _Frame:
    """One frame's primitives, projected once: the whole render and each view draw from it."""

    def __init__(self, cam: Camera, pose, background, objects, only):
        cfg = cam.cfg
        mx, my = cam._margin
        self.cam, self.only, self.background = cam, only, list(background)
        self.W, self.H = cfg.width + 2 * mx, cfg.height + 2 * my
        R = rotation(pose[3], pose[4], pose[5] if len(pose) > 5 else 0.0)
        c = np.asarray(pose[:3], float)
        self.R, self.c = R, c
        self.cx, self.cy = self.W / 2, self.H / 2
        # Every polygon of the scene projected at once (the same arithmetic, element by
        # element, as one polygon at a time); those that cross the near plane are clipped
        # and projected again on their own when drawn.
        scene = self.scene = cam._scene(background, objects)
        rel = scene.verts - c  # (n_poly, n_vert, 3)
        # Back faces: the camera is behind the face's plane. Two-sided polygons (no normal)
        # always pass.
        front = np.einsum("ij,ij->i", rel[:, 0, :], scene.normals) < 0
        front |= scene.two_sided
        self.front = front
        self.pcs = pcs = rel @ R.T
        # Rows behind the camera come out as garbage here and are clipped and redone when drawn.
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            self.polys = self.to_px(pcs)
        self.behind = pcs[..., 2].min(axis=1) < NEAR
        with np.errstate(invalid="ignore"):
            # Each row's pixel box, for the rows drawn as projected (the others: `box`).
            self._boxes = np.concatenate([(self.polys.min(axis=1) >> Camera.SHIFT) - 1,
                                          (self.polys.max(axis=1) >> Camera.SHIFT) + 1], axis=1).tolist()
        self._clipped = {}
        self.only_in = None
        # Painter's algorithm: nearer objects occlude farther ones.
        self.objects = sorted(objects, key=lambda p: -float(np.linalg.norm(p.centre() - c)))

    def to_px(self, pc: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) -> fixed-point pixel coordinates (..., 2). No clipping
        needed for int32: with z >= NEAR and a world tens of metres across, |uv| stays
        below 1e6 px, far from 2**31 / 2**SHIFT."""
        cfg = self.cam.cfg
        uv = np.empty(pc.shape[:-1] + (2,))
        uv[..., 0] = self.cx + cfg.fx * pc[..., 0] / pc[..., 2]
        uv[..., 1] = self.cy + cfg.fy * pc[..., 1] / pc[..., 2]
        return np.round(uv * (1 << Camera.SHIFT)).astype(np.int32)

    def colour(self, p: Primitive):
        if self.only is not None:
            return (255, 255, 255) if p.name == self.only else (0, 0, 0)
        cam = self.cam
        col = cam._colours.get(p.colour)
        if col is None:
            col = cam._colours[p.colour] = cam.response(p.colour)
        return col

    def poly(self, i: int):
        """Fixed-point outline of polygon row i, clipped at the near plane; None if nothing is left."""
        if not self.behind[i]:
            return self.polys[i]
        if i not in self._clipped:
            pc = _clip_near(self.pcs[i])
            self._clipped[i] = self.to_px(pc) if len(pc) >= 3 else None
        return self._clipped[i]

    def box(self, i: int):
        """(x0, y0, x1, y1): the pixels polygon row i (as `poly` gives it) can touch."""
        if not self.behind[i]:
            return self._boxes[i]
        q = self.poly(i)
        S = Camera.SHIFT
        lo, hi = q.min(axis=0) >> S, q.max(axis=0) >> S
        return int(lo[0]) - 1, int(lo[1]) - 1, int(hi[0]) + 1, int(hi[1]) + 1

    def circle(self, p: Primitive):
        """Fixed-point centre and radius of a sphere's silhouette, or None where it is not drawn."""
        cfg = self.cam.cfg
        centre, r = p.sphere
        pc = (np.asarray(centre, float) - self.c) @ self.R.T
        if pc[2] < NEAR + r:
            return None
        u, v = self.cx + cfg.fx * pc[0] / pc[2], self.cy + cfg.fy * pc[1] / pc[2]
        # The silhouette of a sphere is an ellipse; at these fields of view a circle
        # of the angular radius is within a pixel of it.
        rad = cfg.fx * r / math.sqrt(max(pc[2] ** 2 - r * r, 1e-9)) if pc[2] > r else 0
        if abs(u) > 4 * self.W or abs(v) > 4 * self.H:
            return None
        scale = 1 << Camera.SHIFT
        return int(round(u * scale)), int(round(v * scale)), max(1, int(round(rad * scale)))

    def extent(self, p: Primitive):
        """(x0, y0, x1, y1), inclusive source pixels, that drawing `p` can touch; None: none."""
        S = Camera.SHIFT
        if p.sphere is not None:
            c = self.circle(p)
            if c is None:
                return None
            u, v, r = c
            return ((u - r) >> S) - 1, ((v - r) >> S) - 1, ((u + r) >> S) + 1, ((v + r) >> S) + 1
        if id(p) not in self.scene.span:
            return None
        a, b = self.scene.span[id(p)]
        boxes = [self.box(i) for i in range(a, b) if self.front[i] and self.poly(i) is not None]
        if not boxes:
            return None
        return (min(b_[0] for b_ in boxes), min(b_[1] for b_ in boxes), max(b_[2] for b_ in boxes),
                max(b_[3] for b_ in boxes))

    def draw(self, img: np.ndarray, p: Primitive, ox: int, oy: int) -> None:
        """Draw `p` on `img`, whose pixel (0, 0) is the source render's (ox, oy): every outline
        moved by whole pixels, which rasterises the same pixels as the whole render's."""
        S = Camera.SHIFT
        col = self.colour(p)
        if p.sphere is not None:
            c = self.circle(p)
            if c is not None and self._wanted(((c[0] - c[2]) >> S) - 1, ((c[1] - c[2]) >> S) - 1,
                                              ((c[0] + c[2]) >> S) + 1, ((c[1] + c[2]) >> S) + 1):
                cv2.circle(img, (c[0] - (ox << S), c[1] - (oy << S)), c[2], col, -1, lineType=cv2.LINE_8, shift=S)
            return
        if id(p) not in self.scene.span:
            return
        a, b = self.scene.span[id(p)]
        shift = None if not (ox or oy) else np.array([ox << S, oy << S], np.int32)
        for i in range(a, b):
            if not self.front[i]:
                continue
            poly = self.poly(i)
            if poly is None:
                continue
            if self.only_in is not None and not self._wanted(*self.box(i)):
                continue
            # One fillPoly per polygon: several contours in one call would XOR where they overlap.
            cv2.fillPoly(img, [poly if shift is None else poly - shift], col, lineType=cv2.LINE_8, shift=S)

    def _wanted(self, x0: int, y0: int, x1: int, y1: int) -> bool:
        """Whether a primitive within (x0, y0) .. (x1, y1) can touch a wanted pixel."""
        if self.only_in is None:
            return True
        return any(x0 <= b[2] and b[0] <= x1 and y0 <= b[3] and b[1] <= y1 for b in self.only_in)

    def paint(self, ox: int, oy: int, w: int, h: int, only_in=None) -> np.ndarray:
        """The source render's pixels (ox, oy) .. (ox + w - 1, oy + h - 1), before the lens.
        `only_in`: a list of (x0, y0, x1, y1) source rectangles, inclusive, the only pixels
        wanted (the whole canvas is drawn on, so that every outline is clipped as in the whole
        render; a primitive that touches none of them is left out, the pixels elsewhere are
        undefined)."""
        self.only_in = only_in
        img = None  # the ceiling's canvas, or zeros if a world has no ceiling
        for p in self.background:
            if p.name == "ceiling":
                # Nothing is above it: start from a canvas of its colour (a copy is ~20x
                # cheaper than a broadcast fill) instead of rasterising it.
                col = self.colour(p)
                canvas = self.cam._canvas.get((col, self.H, self.W))
                if canvas is None:
                    canvas = self.cam._canvas[(col, self.H, self.W)] = np.full((self.H, self.W, 3), col, np.uint8)
                if only_in is None:
                    img = canvas[oy:oy + h, ox:ox + w].copy()
                else:
                    img = np.empty((h, w, 3), np.uint8)
                    for x0, y0, x1, y1 in only_in:
                        img[y0 - oy:y1 - oy + 1, x0 - ox:x1 - ox + 1] = canvas[y0:y1 + 1, x0:x1 + 1]
                continue
            if img is None:
                img = np.zeros((h, w, 3), np.uint8)
            self.draw(img, p, ox, oy)
        if img is None:
            img = np.zeros((h, w, 3), np.uint8)
        for p in self.objects:
            self.draw(img, p, ox, oy)
        return img
