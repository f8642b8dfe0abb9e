"""`robograft drive`: move a robot by API commands in the simulation, in-process.

  robograft drive --robot nao --cmd 1,0,0 --seconds 5          forward, strafe, turn in [-1, 1]
  robograft drive --robot pioneer --cmd 0.3,0.2 --seconds 4     v (m/s), w (rad/s)
  robograft drive --robot nao --script steps.json --rerun save  [{"cmd": [1, 0, 0], "seconds": 4}, ...]

The robot starts at --start in the arena of --scenario (its target and obstacle) and is
driven open-loop: no controller, and the episode's judge is off, so stopping in front of
the target or losing sight of it does not end the drive; a crash does. The Nao's head
stays where --head puts it, or follows the target with --gaze (the gaze core, thesis
4.3.2). Prints the final pose; with --rerun save, the camera, head angles, gait and path
go to a .rrd file.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from userfile import UnknownKeyError, refuse_unknown

CMD_FIELDS = {"pioneer": ("v", "w"), "nao": ("forward", "strafe", "turn")}


def cmd_limits(kind: str) -> dict[str, float]:
    """The largest magnitude of each command field the robot takes: the Nao's API is in
    [-1, 1]; the Pioneer's are its top speeds (m/s, rad/s), beyond which it clips."""
    if kind == "pioneer":
        from sim.pioneer import PioneerConfig
        c = PioneerConfig()
        return {"v": c.max_v, "w": c.max_w}
    return {f: 1.0 for f in CMD_FIELDS[kind]}


@dataclass(frozen=True)
class DriveStep:
    cmd: dict
    seconds: float


class DriveError(ValueError):
    pass


def parse_cmd(kind: str, values, where: str) -> dict:
    fields = CMD_FIELDS[kind]
    if isinstance(values, str):
        try:
            values = [float(v) for v in values.split(",")]
        except ValueError:
            raise DriveError(f"{where}: expected {len(fields)} comma-separated numbers "
                             f"({','.join(fields)}), got {values!r}") from None
    if (not isinstance(values, (list, tuple)) or len(values) != len(fields)
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)):
        raise DriveError(f"{where}: a {kind} command is [{', '.join(fields)}], got {values!r}")
    limits = cmd_limits(kind)
    over = [f"{f} = {v:g} (in [-{limits[f]:g}, {limits[f]:g}])" for f, v in zip(fields, values) if abs(v) > limits[f]]
    if over:
        raise DriveError(f"{where}: out of range: {', '.join(over)}; a {kind} command is "
                         + ", ".join(f"{f} in [-{limits[f]:g}, {limits[f]:g}]" for f in fields))
    return {"kind": kind, **{f: float(v) for f, v in zip(fields, values)}}


def load_script(kind: str, path: str) -> list[DriveStep]:
    try:
        steps = json.loads(Path(path).read_text())
    except OSError as e:
        raise DriveError(f"--script {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise DriveError(f"--script {path}: not valid JSON ({e})") from None
    if not isinstance(steps, list) or not steps:
        raise DriveError(f"--script {path}: expected a non-empty JSON list of {{\"cmd\": [...], \"seconds\": s}}")
    out = []
    for i, st in enumerate(steps):
        where = f"--script {path}: step {i}"
        if not isinstance(st, dict):
            raise DriveError(f"{where}: expected {{\"cmd\": [...], \"seconds\": s}}, got {st!r}")
        try:
            refuse_unknown(st, ("cmd", "seconds"), where)
        except UnknownKeyError as e:
            raise DriveError(str(e)) from None
        if set(st) != {"cmd", "seconds"}:
            raise DriveError(f"{where}: expected {{\"cmd\": [...], \"seconds\": s}}, got {st!r}")
        s = st["seconds"]
        if not isinstance(s, (int, float)) or isinstance(s, bool) or not 0 <= s < 3600:
            raise DriveError(f"{where}: seconds must be in [0, 3600), got {s!r}")
        out.append(DriveStep(parse_cmd(kind, st["cmd"], where), float(s)))
    return out


def _scenario(name: str | None, start):
    from sim import scenario as scenario_mod
    from sim.scenario import Scenario
    if name is None:
        s = Scenario("drive", (-1.0, 0.0, 0.0), (1.6, 0.0, math.pi), None, 0, 3599.0)
    else:
        s = scenario_mod.load(name)[0]  # one scenario by its name, or a set's or a file's first
    if start is not None:
        from sim.scenario import START_MARGIN, check_inside
        check_inside("--start", start, START_MARGIN)
        s = Scenario(s.name, tuple(start), s.target, s.obstacle, s.seed, s.timeout_s)
    return Scenario(s.name, s.start, s.target, s.obstacle, s.seed, 3599.0)


class Driver:
    """An episode driven by API commands, with the judge off; optionally a gaze on the head."""

    def __init__(self, robot: str, scenario=None, start=None, gaze: str | None = None, head=None, seed: int = 0):
        from services.detector import Detector
        from services.gaze import Gaze, GazeConfig
        from sim.episode import Episode, JudgeConfig
        from sim.robots import make_robot
        from sim.world import WorldConfig
        if robot not in CMD_FIELDS:
            raise DriveError(f"unknown robot {robot!r}; known: {', '.join(CMD_FIELDS)}")
        self.kind = robot
        bot, cam = make_robot(robot)
        self.has_head = hasattr(bot, "joints")
        if (gaze or head is not None) and not self.has_head:
            raise DriveError(f"--gaze and --head need a robot with a head; a {robot} has none")
        # A judge that never sees the robot stopped: only a crash (or the hour) ends the drive.
        self.episode = Episode(bot, cam, WorldConfig(start_jitter=(0.0, 0.0)), JudgeConfig(stop_s=1e9, lost_s=1e9))
        self.episode.reset(_scenario(scenario, start), seed)
        self.detector = Detector(robot) if gaze else None
        self.gaze = Gaze(GazeConfig(lost=gaze)) if gaze else None
        if head is not None:
            bot.set_head(math.radians(head[0]), math.radians(head[1]))
        self.distance = 0.0

    def tick(self, cmd: dict) -> dict:
        ep = self.episode
        if self.gaze is not None:
            joints = ep.robot.joints()
            obs = self.detector.step(ep.render(), ep.t, joints)
            h = self.gaze.step(obs, joints, ep.t)
            ep.robot.set_head(h["yaw"], h["pitch"])
        x0, y0 = ep.path[-1]
        applied = ep.step(cmd)
        x1, y1 = ep.path[-1]
        self.distance += math.hypot(x1 - x0, y1 - y0)
        return applied

    def run(self, steps: list[DriveStep], on_tick=None) -> dict:
        ep = self.episode
        for st in steps:
            for _ in range(round(st.seconds / ep.cfg.dt)):
                if ep.outcome is not None:
                    break
                applied = self.tick(st.cmd)
                if on_tick is not None:
                    on_tick(self, applied)
        return self.summary()

    def summary(self) -> dict:
        ep = self.episode
        p = ep.robot.pose()
        out = {"robot": self.kind, "t": ep.t, "ticks": ep.tick, "x": p["x"], "y": p["y"],
               "heading_deg": math.degrees(p["heading"]), "distance": self.distance,
               "crash_with": getattr(ep, "crash_with", None) if ep.outcome == "crash" else None}
        if self.has_head:
            j = ep.robot.joints()
            out.update(head_yaw_deg=math.degrees(j["yaw"]), head_pitch_deg=math.degrees(j["pitch"]))
        return out


class RerunLog:
    """The drive on a Rerun timeline: scene once, then per tick the camera, pose, path,
    command, and on a Nao the head angles and the gait's torso offsets."""

    def __init__(self, driver: Driver, path: Path):
        import rerun as rr
        self.rr, self.d = rr, driver
        from services import rerun_view
        self.view = rerun_view
        rr.init("robograft", recording_id=f"drive-{driver.kind}-{time.strftime('%Y%m%d-%H%M%S')}", spawn=False)
        path.parent.mkdir(parents=True, exist_ok=True)
        rr.save(str(path), default_blueprint=rerun_view.blueprint(driver.kind, services=("drive",)))
        rr.set_time("tick", sequence=0)
        rerun_view.log_scene(rr, rr.log, driver.episode.world)
        self.log(None)

    def log(self, applied) -> None:
        rr, d = self.rr, self.d
        ep, k = d.episode, d.kind
        rr.set_time("tick", sequence=ep.tick)
        rr.set_time("sim_time", duration=ep.t)
        p = ep.robot.pose()
        self.view.log_pose(rr, rr.log, k, 0, p, ep.robot.camera_pose(), ep.camera.cfg.hfov_deg, ep.path)
        rr.log(f"{k}/camera", rr.Image(ep.render(), color_model="BGR").compress(jpeg_quality=80))
        for f, v in p.items():
            rr.log(f"{k}/pose/{f}", rr.Scalars(float(v)))
        if applied is not None:
            for f in CMD_FIELDS[k]:
                rr.log(f"{k}/cmd/{f}", rr.Scalars(float(applied[f])))
        if d.has_head:
            for f, v in ep.robot.joints().items():
                rr.log(f"{k}/joints/{f}", rr.Scalars(float(v)))
            for f, v in ep.robot.gait().items():
                rr.log(f"{k}/gait/{f}", rr.Scalars(float(v)))
            rr.log(f"{k}/gait/phase", rr.Scalars(float(ep.robot.phase())))
            rr.log(f"{k}/camera_pose/z", rr.Scalars(float(ep.robot.camera_pose()[2])))

    def close(self) -> None:
        self.rr.disconnect()


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("drive", help="move a robot by API commands in the simulation",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", choices=tuple(CMD_FIELDS), default="nao", help="the robot to drive")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--cmd", help="one command: F,S,T for the Nao, V,W for the Pioneer")
    what.add_argument("--script", help="JSON list of {\"cmd\": [...], \"seconds\": s} steps")
    p.add_argument("--seconds", type=float, default=5.0, help="how long --cmd is held")
    p.add_argument("--scenario", default=None,
                   help="arena of a shipped scenario (e.g. combined-2) or a scenario file's first; "
                        "default: the notebook 2.45 m ahead, no obstacle")
    p.add_argument("--start", default=None, help="X,Y,HEADING_DEG start pose (default: the scenario's)")
    p.add_argument("--head", default=None, help="Nao: YAW_DEG,PITCH_DEG head angles held during the drive")
    p.add_argument("--gaze", choices=("hold", "centre", "scan"), default=None,
                   help="Nao: the head follows the target; the argument is what it does when it is lost")
    p.add_argument("--seed", type=int, default=0, help="episode index: seeds the camera noise and the gait")
    p.add_argument("--rerun", choices=("off", "save"), default="off", help="save the drive to a .rrd file, or not")
    p.add_argument("--rerun-out", default=None, help="the .rrd file (default recordings/drive-<robot>-<time>.rrd)")
    p.set_defaults(fn=cmd_drive)


def _floats(s: str | None, n: int, flag: str):
    if s is None:
        return None
    try:
        v = [float(a) for a in s.split(",")]
    except ValueError:
        v = []
    if len(v) != n:
        raise DriveError(f"{flag}: expected {n} comma-separated numbers, got {s!r}")
    return v


def cmd_drive(args) -> int:
    from sim.scenario import ScenarioError
    try:
        if args.script:
            steps = load_script(args.robot, args.script)
        else:
            if not 0 <= args.seconds < 3600:
                raise DriveError(f"--seconds must be in [0, 3600), got {args.seconds}")
            steps = [DriveStep(parse_cmd(args.robot, args.cmd, "--cmd"), args.seconds)]
        start = _floats(args.start, 3, "--start")
        if start is not None:
            start[2] = math.radians(start[2])
        head = _floats(args.head, 2, "--head")
        driver = Driver(args.robot, args.scenario, start, args.gaze, head, args.seed)
    except (DriveError, ScenarioError) as e:
        print(f"robograft drive: error: {e}", file=sys.stderr)
        return 2
    log = None
    if args.rerun == "save":
        out = Path(args.rerun_out or f"recordings/drive-{args.robot}-{time.strftime('%Y%m%d-%H%M%S')}.rrd")
        log = RerunLog(driver, out)
    try:
        res = driver.run(steps, (lambda d, applied: log.log(applied)) if log else None)
    finally:
        if log is not None:
            log.close()
    line = (f"{res['robot']} after {res['t']:.1f} s ({res['ticks']} ticks): x {res['x']:+.3f} m  y {res['y']:+.3f} m  "
            f"heading {res['heading_deg']:+.1f} deg  walked {res['distance']:.3f} m")
    if "head_yaw_deg" in res:
        line += f"  head yaw {res['head_yaw_deg']:+.1f} pitch {res['head_pitch_deg']:+.1f} deg"
    print(line)
    if res["crash_with"]:
        print(f"crashed into the {res['crash_with']}: the drive stopped there")
    if log is not None:
        print(f"rrd: {out}")
    return 1 if res["crash_with"] else 0
