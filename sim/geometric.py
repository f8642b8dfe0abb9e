"""The detections computed from the scene's geometry (the fast path): per object, the blob a colour
detector finds of it in `Camera.render`'s frame, from its polygons through the lens rather than
from rendered pixels (tests/test_geometric.py states the tolerance)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from sim.camera import NEAR, Camera, CameraConfig, Primitive, _clip_near, _Scene, rotation

GEOMETRIC_EDGE_STEPS = 8  # points per polygon edge: a straight edge bends through the lens
GEOMETRIC_CIRCLE_POINTS = 32  # points on a sphere's silhouette


@dataclass
class Blobs:
    """The largest blob per object name, computed from the scene's geometry rather than found in
    rendered pixels: (cx, cy, area_px, (x, y, w, h)) in frame pixels, or None where nothing of the
    object is in the frame. What `Detector.blobs` gives for a frame, within the tolerance that
    tests/test_geometric.py states; `frame` is the whole rendered frame when it was asked for."""
    width: int
    height: int
    blobs: dict
    frame: np.ndarray | None = None
    noise: tuple | None = None


class _Lens:
    """An ideal (pinhole) point -> where the lens puts it in the output frame, the forward model
    of the distortion `Camera._lens_map` inverts. Beyond the frame's own radius the radial map is
    continued along its tangent: the polynomial folds back far outside the field of view, which
    would bring a point behind the frame's edge into it."""

    def __init__(self, cfg: CameraConfig):
        self.k1, self.k2 = cfg.k1, cfg.k2
        self.fx, self.fy, self.cx, self.cy = cfg.fx, cfg.fy, cfg.width / 2, cfg.height / 2
        r = math.hypot(cfg.width / 2 / cfg.fx, cfg.height / 2 / cfg.fy)
        # the ideal radius of the frame's corner: the distorted one is r, so solve d(rl) = r
        rl = r
        for _ in range(50):
            d, dd = self._d(rl), self._dd(rl)
            if dd <= 0:
                break
            rl -= (d - r) / dd
        self.r_lim = 1.25 * max(rl, r)
        self.d_lim, self.dd_lim = self._d(self.r_lim), max(self._dd(self.r_lim), 1e-3)

    def _d(self, r):
        return r * (1 + self.k1 * r * r + self.k2 * r ** 4)

    def _dd(self, r):
        return 1 + 3 * self.k1 * r * r + 5 * self.k2 * r ** 4

    def pixels(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised ideal coordinates (x/z, y/z) -> output pixel coordinates."""
        if self.k1 or self.k2:
            r2 = xn * xn + yn * yn
            f = 1 + self.k1 * r2 + self.k2 * r2 * r2
            far = r2 > self.r_lim * self.r_lim
            if far.any():
                r = np.sqrt(r2[far])
                f[far] = (self.d_lim + self.dd_lim * (r - self.r_lim)) / r
            xn, yn = xn * f, yn * f
        return self.cx + self.fx * xn, self.cy + self.fy * yn


_FORWARD_LENS: dict = {}  # lens -> _Lens


def _lens_of(cam: Camera) -> _Lens:
    cfg = cam.cfg
    key = (cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.k1, cfg.k2)
    lens = _FORWARD_LENS.get(key)
    if lens is None:
        lens = _FORWARD_LENS[key] = _Lens(cfg)
    return lens


class _Solids:
    """The polygons of a list of objects stacked, as _Scene stacks a whole scene, with each
    edge's points for the lens: one projection per frame for every polygon of every object."""

    def __init__(self, prims: list[Primitive]):
        self.scene = _Scene([p for p in prims if p.sphere is None and p.polygons])
        n = self.scene.verts.shape[1]
        k = GEOMETRIC_EDGE_STEPS
        # (n * k, n) weights: point j of edge i is (1 - t) v_i + t v_(i+1)
        T = np.zeros((n * k, n))
        for i in range(n):
            for j in range(k):
                t = j / k
                T[i * k + j, i] += 1 - t
                T[i * k + j, (i + 1) % n] += t
        self.T = T
        self.owner = [None] * len(self.scene.verts)
        for p in prims:
            if id(p) in self.scene.span:
                a, b = self.scene.span[id(p)]
                self.owner[a:b] = [id(p)] * (b - a)


def _outlines(cam: Camera, objects: list[Primitive], R: np.ndarray, c: np.ndarray) -> dict:
    """id(primitive) -> (outlines, box) of what drawing it covers in the output frame: its front
    faces, clipped at the near plane, their edges bent through the lens, or a sphere's silhouette,
    as fixed-point (Camera.SHIFT) int32 outlines; box (x0, y0, x1, y1) the pixels they span.
    Primitives with nothing in front of the camera are left out."""
    key = tuple(map(id, objects))
    cached = cam._solids
    if cached is None or cached[0] != key:
        cached = cam._solids = (key, list(objects), _Solids(objects))
    sol = cached[2]
    sc, lens = sol.scene, _lens_of(cam)
    scale = float(1 << Camera.SHIFT)
    polys: dict = {}
    if len(sc.verts):
        fixed = np.empty((len(sc.verts), sol.T.shape[0], 2), np.int32)
        state = np.empty(len(sc.verts), np.int8)
        pcs = np.empty(sc.verts.shape)
        pboxes = np.empty((len(sc.verts), 4), np.int64)
        _project_solids(sc.verts, sc.normals, sc.two_sided, c, R, sol.T, lens.fx, lens.fy, lens.cx, lens.cy,
                        lens.k1, lens.k2, lens.r_lim, lens.d_lim, lens.dd_lim, scale, Camera.SHIFT, fixed, state, pcs,
                        pboxes)
        owner = sol.owner
        pb = pboxes.tolist()
        for i, st in enumerate(state.tolist()):
            if st == 0:  # a back face
                continue
            if st == 1:
                polys.setdefault(owner[i], []).append((fixed[i], pb[i]))
                continue
            pc = _clip_near(pcs[i])
            if len(pc) < 3:
                continue
            k = GEOMETRIC_EDGE_STEPS
            t = np.arange(k)[:, None] / k
            q = (pc[:, None, :] + t * (np.roll(pc, -1, axis=0) - pc)[:, None, :]).reshape(-1, 3)
            qu, qv = lens.pixels(q[:, 0] / q[:, 2], q[:, 1] / q[:, 2])
            polys.setdefault(owner[i], []).append(_with_box(np.round(np.stack([qu, qv], axis=1) * scale)))
    for p in objects:
        if p.sphere is None:
            continue
        centre, r = p.sphere
        pc = (np.asarray(centre, float) - c) @ R.T
        if pc[2] < NEAR + r:
            continue
        # the angular radius, as _Frame.circle draws it, as a circle of ideal coordinates
        rad = r / math.sqrt(max(pc[2] ** 2 - r * r, 1e-9))
        u, v = lens.pixels(pc[0] / pc[2] + rad * _CIRCLE[0], pc[1] / pc[2] + rad * _CIRCLE[1] * cam.cfg.fx / cam.cfg.fy)
        polys[id(p)] = [_with_box(np.round(np.stack([u, v], axis=1) * scale))]
    out = {}
    for k_, ol in polys.items():
        bs = [b for _, b in ol]
        out[k_] = ([q for q, _ in ol], (min(b[0] for b in bs), min(b[1] for b in bs), max(b[2] for b in bs),
                                        max(b[3] for b in bs)))
    return out


def _with_box(q: np.ndarray) -> tuple:
    """A fixed-point outline and the pixels (x0, y0, x1, y1) it spans."""
    q = q.astype(np.int32)
    S = Camera.SHIFT
    lo, hi = (q.min(axis=0) >> S).tolist(), (q.max(axis=0) >> S).tolist()
    return q, (lo[0], lo[1], hi[0] + 1, hi[1] + 1)


@njit(cache=True)
def _project_solids(verts, normals, two_sided, c, R, T, fx, fy, cx, cy, k1, k2, r_lim, d_lim, dd_lim, scale,
                    shift, fixed, state, pcs, boxes):
    """Every polygon's points through the lens, as `_Lens.pixels` (compiled: the same arithmetic
    as numpy's, without its per-call cost on arrays this small). state: 0 a back face, 1 drawn as
    projected (fixed holds its outline, boxes the pixels it spans), 2 crossing the near plane (pcs holds its camera-frame
    corners, to be clipped)."""
    n, m = verts.shape[0], verts.shape[1]
    k = T.shape[0]
    distort = k1 != 0.0 or k2 != 0.0
    for i in range(n):
        d0 = (verts[i, 0, 0] - c[0]) * normals[i, 0] + (verts[i, 0, 1] - c[1]) * normals[i, 1] + \
            (verts[i, 0, 2] - c[2]) * normals[i, 2]
        if not (d0 < 0.0 or two_sided[i]):
            state[i] = 0
            continue
        zmin = 1e300
        for j in range(m):
            rx, ry, rz = verts[i, j, 0] - c[0], verts[i, j, 1] - c[1], verts[i, j, 2] - c[2]
            for a in range(3):
                pcs[i, j, a] = rx * R[a, 0] + ry * R[a, 1] + rz * R[a, 2]
            zmin = min(zmin, pcs[i, j, 2])
        if zmin < NEAR:
            state[i] = 2
            continue
        state[i] = 1
        for p in range(k):
            x = y = z = 0.0
            for j in range(m):
                w = T[p, j]
                if w != 0.0:
                    x += w * pcs[i, j, 0]
                    y += w * pcs[i, j, 1]
                    z += w * pcs[i, j, 2]
            xn, yn = x / z, y / z
            if distort:
                r2 = xn * xn + yn * yn
                if r2 > r_lim * r_lim:
                    r = math.sqrt(r2)
                    f = (d_lim + dd_lim * (r - r_lim)) / r
                else:
                    f = 1.0 + k1 * r2 + k2 * r2 * r2
                xn, yn = xn * f, yn * f
            fixed[i, p, 0] = np.int32(np.round((cx + fx * xn) * scale))
            fixed[i, p, 1] = np.int32(np.round((cy + fy * yn) * scale))
        boxes[i, 0], boxes[i, 1] = fixed[i, :, 0].min() >> shift, fixed[i, :, 1].min() >> shift
        boxes[i, 2], boxes[i, 3] = (fixed[i, :, 0].max() >> shift) + 1, (fixed[i, :, 1].max() >> shift) + 1


_CIRCLE = (np.cos(np.linspace(0, 2 * math.pi, GEOMETRIC_CIRCLE_POINTS, endpoint=False)),
           np.sin(np.linspace(0, 2 * math.pi, GEOMETRIC_CIRCLE_POINTS, endpoint=False)))


def geometric_blobs(cam: Camera, pose, objects: list[Primitive], names, noise=True, frame: bool = False,
                    background: list[Primitive] = ()) -> Blobs:
    """Per object of `names`, the blob a colour detector finds of it, from the geometry: the
    object's front faces filled as a mask at the output resolution, through the lens, minus the
    objects drawn over it (painter's order, as `render`), its largest 8-connected component. The
    noise draw is taken from the generator as `render` takes it (so the episode's other draws do
    not move) and changes no pixel of the mask: the detector's colour boxes are tuned to hold an
    object's colour under the noise. `frame`: the whole frame rendered too, with that draw."""
    cfg = cam.cfg
    W, H = cfg.width, cfg.height
    R = rotation(pose[3], pose[4], pose[5] if len(pose) > 5 else 0.0)
    c = np.asarray(pose[:3], float)
    draw = cam._noise_of(noise)
    shapes = _outlines(cam, objects, R, c)
    cx, cy, cz = c.tolist()

    def dist(p):
        q = p.centre()
        return -math.sqrt((q[0] - cx) ** 2 + (q[1] - cy) ** 2 + (q[2] - cz) ** 2)
    order = [p for p in sorted(objects, key=dist) if id(p) in shapes]  # painter's order, as _Frame
    S = Camera.SHIFT
    out = {}
    for name in names:
        idx = [i for i, p in enumerate(order) if p.name == name]
        if not idx:
            out[name] = None
            continue
        bx = [shapes[id(order[i])][1] for i in idx]
        x0, y0 = max(0, min(b[0] for b in bx)), max(0, min(b[1] for b in bx))
        x1, y1 = min(W - 1, max(b[2] for b in bx)), min(H - 1, max(b[3] for b in bx))
        if x0 > x1 or y0 > y1:
            out[name] = None
            continue
        mask = np.zeros((y1 - y0 + 1, x1 - x0 + 1), np.uint8)
        off = np.array([x0 << S, y0 << S], np.int32)
        # the object's own faces, then what is drawn over them; an occluder that took no pixel
        # cannot have split the blob, so only one that did asks for the components
        drawn, occluded = 0, False
        for p in order[idx[0]:]:
            ol, b = shapes[id(p)]
            if b[2] < x0 or b[0] > x1 or b[3] < y0 or b[1] > y1:
                continue
            mine = p.name == name
            if not mine and not drawn:
                drawn = cv2.countNonZero(mask)
            # one fillPoly per polygon: several contours in one call would XOR where they overlap
            for q in ol:
                cv2.fillPoly(mask, [q - off], 255 if mine else 0, lineType=cv2.LINE_8, shift=S)
            if mine and drawn:
                drawn = 0  # a later part of the object: count again before the next occluder
            elif not mine:
                occluded |= cv2.countNonZero(mask) != drawn
        out[name] = _largest_of(mask, x0, y0, occluded)
    b = Blobs(W, H, out, noise=draw)
    if frame:
        b.frame = cam.render(pose, background, objects, draw if draw is not None else False)
    return b


def _largest_of(mask: np.ndarray, x0: int, y0: int, occluded: bool):
    """(cx, cy, area, (x, y, w, h)) of the largest 8-connected blob of `mask`, in frame pixels."""
    bx, by, bw, bh = cv2.boundingRect(mask)
    if bw == 0:
        return None
    sub = mask[by:by + bh, bx:bx + bw]
    # One outer contour is one blob (a convex occluder leaves no piece inside a hole): then the
    # mask's sums are the blob's, at a thirtieth of the cost of labelling its components.
    if occluded and len(cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)[0]) > 1:
        n, _, stats, cents = cv2.connectedComponentsWithStats(sub, connectivity=8)
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x, y, w, h, area = (int(v) for v in stats[k])
        return (x0 + bx + float(cents[k][0]), y0 + by + float(cents[k][1]), area, (x0 + bx + x, y0 + by + y, w, h))
    cols = cv2.reduce(sub, 0, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel()
    rows = cv2.reduce(sub, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel()
    total = int(cols.sum())
    area = total // 255
    cx = float(cols @ np.arange(bw)) / total
    cy = float(rows @ np.arange(bh)) / total
    return (x0 + bx + cx, y0 + by + cy, area, (x0 + bx, y0 + by, bw, bh))
