"""`robograft calibrate`: the calibration of thesis 4.3.2, recorded to MCAP.

  robograft calibrate [--quick] [--out DIR] [--objects target,obstacle]

Both robots are placed, one after the other, at the same positions in front of one object
(figure 4.1), with the same heading:

  training  13 positions: 12 in a grid 30 cm apart (4 rows from far to near x 3 columns
            from left to right as the robots see it, numbered 1-12 row by row: position 5
            stands straight in front of the object, facing it) and position 13, facing a
            side wall, where nothing can be seen whichever way the Nao turns its head;
  test      9 other positions (14-22): 3 rows half-way between the training rows x 3
            columns 15 cm apart.

At each position the Pioneer records 10 observations, 1 s apart, standing still (only its
camera's noise changes them); the Nao sweeps its head in 2.9 deg steps from 29 deg up to
23 deg down (pitch) and from 52 deg left to 52 deg right (yaw), both ends included and the
last step shorter: 19 x 37 = 703 observations a position (the thesis writes "a total of
720"; its 6480 test points / 9 positions = 720 too, but no count of 2.9 deg steps over
these ranges gives 720 — 36 x 20 would — so the ranges and the step are kept). The head
goes row by row, left to right then right to left (no 104 deg jump back), and reaches each
angle before the frame is taken. Where the Nao's shell limits the pitch (|yaw| > 28 deg),
the head stops at the limit, and the observation carries the angles really reached.
The sweep's observations are paired with the Pioneer's at the same position, the i-th
with the (i mod 10)-th, so the training set has one pair per Nao observation: 13 x 703 =
9139 (thesis: 9320), the test set 9 x 703 = 6327 (thesis: 6480).

This runs in-process, with the simulator's and detector's cores (a calibration is a
placement procedure, not a control loop: nothing on the bus would decide anything), and
writes what a recorder on the bus would have: one MCAP file per object with rg/pioneer/obs,
rg/nao/obs and rg/nao/joints (the head angles of each frame), every sample with its full
header and validated against the bus schema, the header's `episode` = the position number,
and a `calibration_position` event on rg/<robot>/events at each position. The adapter's
datasets are read back from these files (`load_calibration`).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bus_schema import encode, header, key, parse_key_or_none

OBJECTS = ("target", "obstacle")
# The notebook's stand centre at (1.6, 0), its face at x = 1.45 facing the robots; or the
# ball at (1.7, 0.1) (0.7 m ahead of the nearest row, where the Pioneer's camera, tilted
# down, still has it in view): 10 cm off the grid's middle column, so that no position has it dead
# ahead, where the avoid behaviour's turn flips its sign on a pixel of noise (which side
# to turn is then a coin toss for the Pioneer too). In the ball's scene the notebook stands
# in a corner behind every position, out of the Nao's reach even with its head turned.
SCENES = {
    "target": {"target": (1.6, 0.0, math.pi), "obstacle": None},
    "obstacle": {"target": (-2.2, 1.7, -math.pi / 2), "obstacle": (1.7, 0.1)},
}


@dataclass(frozen=True)
class Position:
    number: int
    split: str  # train | test
    x: float
    y: float
    heading: float


@dataclass(frozen=True)
class CalibrationConfig:
    spacing: float = 0.30
    """m between neighbouring training positions (thesis: "roughly 30cm apart")"""
    rows_x: tuple = (0.0, 0.3, 0.6, 0.9)
    """body x of the training rows, far to near: the nearest puts the Pioneer's camera 0.45 m
    from the notebook's face, inside its approach band (35-50 % of the image), so that the
    adapters learn the sizes at which the controller stops"""
    sweep_step_deg: float = 2.9
    pitch_deg: tuple = (-29.0, 23.0)
    """head pitch from (negative: up) to (positive: down), thesis 4.3.2"""
    yaw_deg: tuple = (52.0, -52.0)
    """head yaw from (positive: left) to (negative: right)"""
    pioneer_samples: int = 10
    pioneer_interval_s: float = 1.0
    seed: int = 4


QUICK = CalibrationConfig(sweep_step_deg=8.7, pioneer_samples=5)



def calibration_dir(quick: bool = False) -> str:
    return "recordings/calibration-quick" if quick else "recordings/calibration"


def positions(cfg: CalibrationConfig = CalibrationConfig()) -> list[Position]:
    """The 13 training and 9 test positions (figure 4.1), numbered 1-22."""
    s = cfg.spacing
    cols = (s, 0.0, -s)  # left to right as the robot sees it
    out = []
    for r, x in enumerate(cfg.rows_x):
        for c, y in enumerate(cols):
            out.append(Position(r * 3 + c + 1, "train", x, y, 0.0))
    out.append(Position(13, "train", 0.0, -1.5, -math.pi / 2))  # facing the side wall: nothing to see
    mids = [(a + b) / 2 for a, b in zip(cfg.rows_x, cfg.rows_x[1:])]
    k = 14
    for x in mids:
        for y in (s / 2, 0.0, -s / 2):
            out.append(Position(k, "test", x, y, 0.0))
            k += 1
    return out


def sweep_values(start: float, end: float, step: float) -> list[float]:
    """start, start +- step, ... up to end, both ends included (the last step may be shorter)."""
    n = int(math.floor(abs(end - start) / step + 1e-9))
    sign = 1.0 if end >= start else -1.0
    vals = [start + sign * step * i for i in range(n + 1)]
    if abs(vals[-1] - end) > 1e-9:
        vals.append(end)
    return vals


def sweep(cfg: CalibrationConfig = CalibrationConfig()) -> list[tuple[float, float]]:
    """Head targets (yaw, pitch) in degrees, in the order the head visits them."""
    yaws = sweep_values(cfg.yaw_deg[0], cfg.yaw_deg[1], cfg.sweep_step_deg)
    out = []
    for i, p in enumerate(sweep_values(cfg.pitch_deg[0], cfg.pitch_deg[1], cfg.sweep_step_deg)):
        row = yaws if i % 2 == 0 else yaws[::-1]
        out += [(y, p) for y in row]
    return out


def _episode(kind: str, obj: str, pos: Position, seed: int):
    from sim.episode import Episode, JudgeConfig
    from sim.robots import make_robot
    from sim.scenario import Scenario
    from sim.world import WorldConfig
    bot, cam = make_robot(kind)
    # Placed exactly (no start jitter), and a judge that never ends the stay.
    ep = Episode(bot, cam, WorldConfig(start_jitter=(0.0, 0.0)), JudgeConfig(stop_s=1e9, lost_s=1e9))
    scene = SCENES[obj]
    ep.reset(Scenario(f"calibration-{obj}-{pos.number}", (pos.x, pos.y, pos.heading), scene["target"],
                      scene["obstacle"], seed, 3599.0))
    return ep


class _Writer:
    """Samples of one robot with running seq / tick / stamp, into the shared MCAP file."""

    def __init__(self, rec, robot: str):
        self.rec, self.robot = rec, robot
        self.seq = {}
        self.tick0, self.t0 = 0, 0.0
        self.source = f"calibrate/{robot}"

    def put(self, topic: str, body: dict, ep, position: int) -> None:
        k = key(self.robot, topic)
        n = self.seq.get(k, 0)
        d = header(n, round(self.t0 + ep.t, 9), self.tick0 + ep.tick, position, self.source)
        d.update(body)
        self.rec.write(k, encode(k, d, check=True), log_time_ns=int(round((self.t0 + ep.t) * 1e9)))
        self.seq[k] = n + 1

    def next_position(self, ep) -> None:
        self.tick0 += ep.tick + 1
        self.t0 = round(self.t0 + ep.t + ep.cfg.dt, 9)


def _event(w: _Writer, ep, pos: Position, obj: str, text: str, **data) -> None:
    w.put("events", {"event": "calibration_position", "text": text,
                     "data": {"position": pos.number, "set": pos.split, "object": obj,
                              "pose": [pos.x, pos.y, pos.heading], **data}}, ep, pos.number)


def record_pioneer(w: _Writer, obj: str, pos: Position, cfg: CalibrationConfig) -> int:
    from services.detector import Detector
    ep = _episode("pioneer", obj, pos, cfg.seed * 100_003 + pos.number * 2)
    det = Detector("pioneer")
    _event(w, ep, pos, obj, f"pioneer at position {pos.number} ({pos.split}) before the {obj}",
           samples=cfg.pioneer_samples)
    stop = {"v": 0.0, "w": 0.0}
    ticks = max(1, round(cfg.pioneer_interval_s / ep.cfg.dt))
    for i in range(cfg.pioneer_samples):
        if i:
            for _ in range(ticks):
                ep.step(stop)
        w.put("obs", det.step(ep.render(), ep.t), ep, pos.number)
    w.next_position(ep)
    return cfg.pioneer_samples


def record_nao(w: _Writer, obj: str, pos: Position, cfg: CalibrationConfig) -> int:
    from services.detector import Detector
    ep = _episode("nao", obj, pos, cfg.seed * 100_003 + pos.number * 2 + 1)
    det = Detector("nao")
    plan = sweep(cfg)
    _event(w, ep, pos, obj, f"nao at position {pos.number} ({pos.split}) before the {obj}: {len(plan)} head angles",
           samples=len(plan))
    robot = ep.robot
    stop = {"forward": 0.0, "strafe": 0.0, "turn": 0.0}
    for yaw_d, pitch_d in plan:
        target = robot.set_head(math.radians(yaw_d), math.radians(pitch_d))
        for _ in range(50):  # the head gets there at its joint speed; a 2.9 deg step takes one tick
            ep.step(stop)
            j = robot.joints()
            if abs(j["yaw"] - target["yaw"]) < 1e-9 and abs(j["pitch"] - target["pitch"]) < 1e-9:
                break
        joints = robot.joints()
        w.put("joints", {"yaw": float(joints["yaw"]), "pitch": float(joints["pitch"])}, ep, pos.number)
        w.put("obs", det.step(ep.render(), ep.t, joints), ep, pos.number)
    w.next_position(ep)
    return len(plan)


def calibrate(out_dir: str | Path, cfg: CalibrationConfig = CalibrationConfig(), objects=OBJECTS,
              progress: bool = True, only_positions=None) -> dict:
    """Run the calibration for each object into <out_dir>/calibration-<object>.mcap.

    Returns {object: {"mcap": path, "pioneer": n, "nao": n, "seconds": wall}}.
    """
    from tqdm import tqdm

    from services.recorder import McapRecorder
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plan = [p for p in positions(cfg) if only_positions is None or p.number in only_positions]
    res = {}
    for obj in objects:
        if obj not in SCENES:
            raise ValueError(f"unknown object {obj!r}; known: {', '.join(SCENES)}")
        path = out_dir / f"calibration-{obj}.mcap"
        meta = {"procedure": "thesis 4.3.2 calibration", "object": obj,
                "config": json.dumps(dataclasses.asdict(cfg)),
                "positions": json.dumps([dataclasses.asdict(p) for p in plan]),
                "scene": json.dumps(SCENES[obj])}
        rec = McapRecorder(path, metadata=meta)
        t0 = time.monotonic()
        n_p = n_n = 0
        try:
            wp, wn = _Writer(rec, "pioneer"), _Writer(rec, "nao")
            for pos in tqdm(plan, desc=f"calibrate {obj}", unit="pos", disable=not progress, file=sys.stderr,
                            leave=False):
                n_p += record_pioneer(wp, obj, pos, cfg)
                n_n += record_nao(wn, obj, pos, cfg)
        finally:
            rec.close()
        res[obj] = {"mcap": str(path), "pioneer": n_p, "nao": n_n, "seconds": round(time.monotonic() - t0, 1)}
    return res


# ---- reading the datasets back ----------------------------------------------------------------
@dataclass
class PositionData:
    number: int
    split: str
    pose: tuple
    pioneer: list  # Pioneer observation samples, in order
    nao: list  # Nao observation samples, in sweep order
    joints: list  # the head angles of each Nao frame (dicts yaw, pitch)


def load_calibration(path: str | Path) -> dict[int, PositionData]:
    """Per position number, the Pioneer's and the Nao's observations of one calibration file."""
    from services.recorder import read_messages
    pos: dict[int, PositionData] = {}
    joints_by_tick = {}
    # frames=False: no camera frame is used here, so none is decoded from its JPEG.
    for k, d, _ in read_messages(path, frames=False):
        if (parse_key_or_none(k) or {}).get("topic") == "events" and d.get("event") == "calibration_position":
            data = d["data"]
            pos.setdefault(data["position"], PositionData(data["position"], data["set"], tuple(data["pose"]), [], [], []))
    for k, d, _ in read_messages(path, frames=False):
        p = pos.get(d.get("episode"))
        if p is None:
            continue
        if k == key("pioneer", "obs"):
            p.pioneer.append(d)
        elif k == key("nao", "obs"):
            p.nao.append(d)
        elif k == key("nao", "joints"):
            joints_by_tick[d["tick"]] = d
    for p in pos.values():
        p.joints = [joints_by_tick[d["tick"]] for d in p.nao]
    return dict(sorted(pos.items()))


def recorded_config(path: str | Path) -> CalibrationConfig | None:
    """The CalibrationConfig a calibration file was recorded with (its MCAP metadata)."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "robograft" and "config" in m.metadata:
                d = json.loads(m.metadata["config"])
                return CalibrationConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
    return None


def pairs(cal: dict[int, PositionData], split: str | None = None, numbers=None):
    """(Nao sample, its head joints, the paired Pioneer sample, position number) for every Nao
    observation: the i-th of a position with the Pioneer's (i mod n)-th there."""
    out = []
    for n, p in cal.items():
        if (split is not None and p.split != split) or (numbers is not None and n not in numbers):
            continue
        if not p.pioneer:
            raise ValueError(f"position {n}: no Pioneer observation to pair the Nao's with")
        for i, (d, j) in enumerate(zip(p.nao, p.joints)):
            out.append((d, j, p.pioneer[i % len(p.pioneer)], n))
    return out


def dataset(cal: dict[int, PositionData], obj: str, split: str | None = None, numbers=None, source_obj: str | None = None,
            with_time: bool = False):
    """X (Nao: x, y, size, yaw, pitch, visible[, time]) and Y (Pioneer: x, y, size, visible) of one
    object, with the position of every row. `source_obj` reads the Nao's fields of another
    object (the "both" adapter trains one net on the two objects' data)."""
    from services.adapter import NAO_INPUTS, PIONEER_OUTPUTS
    fin = NAO_INPUTS + (("time",) if with_time else ())
    rows = pairs(cal, split, numbers)
    src = source_obj or obj
    X = np.array([[float(d[src][f]) for f in fin] for d, _, _, _ in rows]).reshape(-1, len(fin))
    Y = np.array([[float(p[obj][f]) for f in PIONEER_OUTPUTS] for _, _, p, _ in rows]).reshape(-1, len(PIONEER_OUTPUTS))
    where = np.array([n for *_, n in rows])
    return X, Y, where


# ---- CLI ------------------------------------------------------------------------------------------
def cmd_calibrate(args) -> int:
    cfg = QUICK if args.quick else CalibrationConfig()
    args.out = args.out or calibration_dir(args.quick)
    objects = [o for o in args.objects.split(",") if o]
    n_sweep = len(sweep(cfg))
    ps = positions(cfg)
    print(f"calibration: {sum(p.split == 'train' for p in ps)} training + {sum(p.split == 'test' for p in ps)} test "
          f"positions; Pioneer {cfg.pioneer_samples} observations, Nao {n_sweep} head angles a position "
          f"({cfg.sweep_step_deg} deg steps)")
    res = calibrate(args.out, cfg, objects)
    for obj, r in res.items():
        print(f"{obj:<9} {r['mcap']}: {r['pioneer']} Pioneer + {r['nao']} Nao observations ({r['seconds']:.0f} s)")
    where = "" if args.out == calibration_dir(args.quick) else f" --calibration {args.out}"
    print(f"next: robograft adapt{' --quick' if args.quick else ''}{where}")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="thesis 4.3.2: both robots at the calibration positions -> MCAP",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="8.7 deg head steps (91 a position), 5 Pioneer observations")
    p.add_argument("--out", default=None, help="where calibration-<object>.mcap go (default recordings/calibration; "
                   "--quick recordings/calibration-quick, where `robograft adapt --quick` reads it)")
    p.add_argument("--objects", default="target,obstacle", help="comma-separated objects to calibrate")
    p.set_defaults(fn=cmd_calibrate)
