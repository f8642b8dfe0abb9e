"""LeRobot datasets in and out of robograft's recordings.

  robograft export lerobot RUN.mcap [...] --out DIR   recordings -> a LeRobotDataset v3
  robograft import lerobot DIR --out FILE.mcap        a LeRobotDataset -> demonstrations `robograft lfd` reads

Export: one LeRobot episode per recorded episode; per tick where the recording holds the
detector's observation, the action and the camera frame (matched by episode and tick, the
first of a re-sent tick): `observation.state` the observation (the body's observation format,
"target.x" ... "obstacle.visible"), `action` the controller's decision (forward, turn) or, with
`--action cmd`, the body's command (its API fields), `observation.images.camera` the frame as
video (RGB). Features, fps (1 / the simulator's tick: 10) and `robot_type` come from the body's
declaration (sim/bodies/<name>.yaml); the task is the episode's scenario.

Import: a dataset whose `observation.state` names are a body's observation fields and whose
`action` names are the decision's (or the body's command fields) becomes an MCAP of raw
channels: per frame an observation and a decision (or command) sample, and each episode framed
by episode_start / episode_end events, which is what learning.datasets.read_episodes (and so
`robograft lfd`) trains on. Frames are not imported.

lerobot itself runs in its own venv (`make lerobot-venv`; the Makefile says why it cannot live
in .venv): this module reads and writes the recordings and hands lerobot's side, in
robograft/lerobot_env/bridge.py, arrays through a work directory. Both directions go through
lerobot's own LeRobotDataset.
"""
from __future__ import annotations

import contextlib
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from bus_schema import encode, header, key, obs_vector, parse_key_or_none
from bus_schema.samples import OBJECTS, OBS_FIELDS

ROOT = Path(__file__).resolve().parent.parent
BRIDGE = Path(__file__).resolve().parent / "lerobot_env" / "bridge.py"
DEFAULT_PYTHON = ROOT / ".venv-lerobot" / "bin" / "python"
DECISION_FIELDS = ("forward", "turn")
CAMERA = "observation.images.camera"
IMPORT_SOURCE = "import/lerobot"
VCODECS = ("libsvtav1", "h264", "hevc")
"""the software codecs lerobot 0.4.4 encodes with (libsvtav1: AV1, its default)"""


class LeRobotError(ValueError):
    pass


def fps() -> int:
    from sim.world import WorldConfig
    return round(1.0 / WorldConfig().dt)


def obs_names(body) -> list[str]:
    return [f"{o}.{f}" for o in OBJECTS for f in OBS_FIELDS[body.obs_format]]


def action_names(body, action: str) -> list[str]:
    return list(DECISION_FIELDS) if action == "decision" else list(body.command_fields)


def features(body, action: str) -> dict:
    """The LeRobot features of a body's recordings (names and shapes from its declaration)."""
    o, a = obs_names(body), action_names(body, action)
    return {"observation.state": {"dtype": "float32", "shape": [len(o)], "names": o},
            "action": {"dtype": "float32", "shape": [len(a)], "names": a},
            CAMERA: {"dtype": "video", "shape": [body.camera.height, body.camera.width, 3],
                     "names": ["height", "width", "channels"]}}


def lerobot_python(path=None) -> Path:
    p = Path(path) if path else DEFAULT_PYTHON
    if not p.exists():
        raise LeRobotError(f"no lerobot environment at {p}: `make lerobot-venv` makes it (lerobot needs a venv "
                           "of its own, the Makefile says why), or give --lerobot-python")
    return p


def _bridge(python: Path, *args) -> dict:
    r = subprocess.run([str(python), str(BRIDGE), *map(str, args)], capture_output=True, text=True)
    if r.returncode != 0:
        raise LeRobotError(f"lerobot ({python}) failed on `{' '.join(map(str, args))}`:\n{r.stderr.strip()[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# ---- export --------------------------------------------------------------------------------

def recorded_robot(paths) -> str:
    robots = set()
    from services.recorder import read_messages
    for p in paths:
        for k, _d, _t in read_messages(p, topics=None, frames=False):
            pk = parse_key_or_none(k) or {}
            if pk.get("topic") == "obs":
                robots.add(pk["robot"])
                break
    if len(robots) != 1:
        raise LeRobotError(f"recordings of {sorted(robots) or 'no'} robot(s) with observations: name one with --robot")
    return robots.pop()


def read_episodes(path, robot: str, body, action: str) -> list[dict]:
    """The episodes of one recording as arrays: per (episode, tick) with an observation, an
    action and a frame (the first of each), in tick order."""
    return list(iter_episodes(path, robot, body, action))


def iter_episodes(path, robot: str, body, action: str):
    """read_episodes one episode at a time: the file is read once with its frames left as
    recorded (JPEG), and each episode's frames are decoded only when it is yielded, so that a
    consumer (the export's lerobot process) works on one episode while the next is decoded."""
    import cv2

    from bus_schema import DecodeError, validate
    from services.recorder import decompress_frame, read_messages
    act_topic = "decision" if action == "decision" else "cmd"
    keys = {key(robot, "obs"): "obs", key(robot, act_topic): "action", key(robot, "camera"): "camera",
            key(robot, "events"): "events"}
    cam_key = key(robot, "camera")
    got: dict = {"obs": {}, "action": {}, "camera": {}}
    tasks: dict = {}
    onames, anames = obs_names(body), action_names(body, action)
    for k, d, _t in read_messages(path, topics=list(keys), frames=False):
        what = keys[k]
        if what == "camera":
            # Validated once decoded (below); every copy of a re-sent tick kept till then.
            got["camera"].setdefault(d.get("episode"), {}).setdefault(d.get("tick"), []).append(d)
            continue
        try:
            validate(k, d)
        except DecodeError:
            continue  # a recording keeps what was sent; a dataset what validates
        if what == "events":
            if d["event"] in ("episode_start", "episode_end") and "scenario" in d["data"]:
                tasks[d["episode"]] = str(d["data"]["scenario"])
            continue
        slot = got[what].setdefault(d["episode"], {})
        if d["tick"] in slot:
            continue  # a re-sent tick: the first
        slot[d["tick"]] = obs_vector(d, onames) if what == "obs" else [float(d[f]) for f in anames]

    def frame(copies):
        """The first copy of a tick's frame that decodes and validates, as RGB; or None."""
        for d in copies:
            d = decompress_frame(d)
            if d is None:
                continue
            try:
                validate(cam_key, d)
            except DecodeError:
                continue
            img = np.frombuffer(d["data"], np.uint8).reshape(d["height"], d["width"], 3)
            return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return None

    want = (body.camera.height, body.camera.width, 3)
    for ep in sorted(got["obs"]):
        ticks = sorted(set(got["obs"][ep]) & set(got["action"].get(ep, {})) & set(got["camera"].get(ep, {})))
        imgs = {t: frame(got["camera"][ep][t]) for t in ticks}
        ticks = [t for t in ticks if imgs[t] is not None]
        if not ticks:
            continue
        frames = np.stack([imgs[t] for t in ticks])
        if frames.shape[1:] != want:
            raise LeRobotError(f"{path}: episode {ep}'s frames are {frames.shape[2]}x{frames.shape[1]}, "
                               f"body {body.name} declares {want[1]}x{want[0]}")
        yield {"episode": ep, "ticks": ticks, "task": tasks.get(ep, f"robograft episode {ep}"),
               "state": np.asarray([got["obs"][ep][t] for t in ticks], np.float32),
               "action": np.asarray([got["action"][ep][t] for t in ticks], np.float32), "frames": frames}
        del got["camera"][ep]  # its JPEGs: what is left to decode is the rest


def _work_dir():
    """Where episodes wait for lerobot: in memory (/dev/shm) where there is one, since each is
    written once and read once (a Nao episode's frames are some 30 MB)."""
    shm = Path("/dev/shm")
    return tempfile.TemporaryDirectory(prefix="rg-lerobot-", dir=shm if shm.is_dir() else None)


def export_lerobot(paths, out, robot: str | None = None, body_name: str | None = None, action: str = "decision",
                   repo_id: str | None = None, python=None, vcodec: str = "libsvtav1") -> dict:
    """Recordings -> a LeRobotDataset v3 at `out` (which must not exist yet).

    lerobot's process is started first and imports lerobot while the recordings are read; then
    it is handed one episode at a time (a line on its stdin naming the episode's file) and adds
    it while the next one is decoded here."""
    from sim.bodies import load_body
    paths = [Path(p) for p in paths]
    out = Path(out)
    if out.exists():
        raise LeRobotError(f"{out} exists: a dataset is written into a new directory")
    if action not in ("decision", "cmd"):
        raise LeRobotError(f"--action {action!r}: decision or cmd")
    if vcodec not in VCODECS:
        raise LeRobotError(f"--vcodec {vcodec!r}: one of {', '.join(VCODECS)}")
    py = lerobot_python(python)
    t0 = time.monotonic()
    robot = robot or recorded_robot(paths)
    body = load_body(body_name or robot)
    with _work_dir() as work:
        work = Path(work)
        spec = {"repo_id": repo_id or f"robograft/{out.name}", "fps": fps(), "robot_type": body.name,
                "features": features(body, action), "vcodec": vcodec}
        (work / "spec.json").write_text(json.dumps(spec))
        log = open(work / "lerobot.log", "w+")
        proc = subprocess.Popen([str(py), str(BRIDGE), "write", str(work), str(out), "--stream"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True)
        episodes, frames, ticks = [], 0, 0
        try:
            for p in paths:
                for ep in iter_episodes(p, robot, body, action):
                    f = f"episode-{len(episodes):04d}.npz"
                    tmp = work / f"{f}.part"
                    with open(tmp, "wb") as fh:
                        np.savez(fh, state=ep["state"], action=ep["action"], frames=ep["frames"])
                    tmp.rename(work / f)  # whole before lerobot hears of it
                    entry = {"file": f, "task": ep["task"], "recording": str(p), "recorded_episode": ep["episode"],
                             "frames": len(ep["ticks"])}
                    episodes.append(entry)
                    frames += len(ep["ticks"])
                    ticks += ep["ticks"][-1] - ep["ticks"][0] + 1
                    try:
                        proc.stdin.write(json.dumps(entry) + "\n")
                        proc.stdin.flush()
                    except BrokenPipeError:
                        break  # lerobot stopped: its log says why (below)
            if not episodes:
                proc.kill()
                raise LeRobotError(f"no tick with an observation, a {action} and a camera frame of robot {robot!r} in "
                                   f"{', '.join(map(str, paths))} (a --record no-camera run has no frames)")
            with contextlib.suppress(BrokenPipeError):
                proc.stdin.close()
            res_line = proc.stdout.read()
            rc = proc.wait()
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        finally:
            log.seek(0)
            err = log.read()
            log.close()
        if rc != 0:
            raise LeRobotError(f"lerobot ({py}) failed writing {out}:\n{err.strip()[-3000:]}")
        res = json.loads(res_line.strip().splitlines()[-1])
    wall = time.monotonic() - t0
    recorded_s = ticks / fps()
    return {"out": str(out), "robot_type": body.name, "episodes": len(episodes), "frames": frames,
            "recorded_s": round(recorded_s, 1), "seconds": round(wall, 2),
            "times_real_time": round(recorded_s / wall, 1) if wall > 0 else None, "lerobot_s": res["seconds"],
            "vcodec": res["vcodec"]}


# ---- import --------------------------------------------------------------------------------

def read_lerobot(dataset, python=None, frames: bool = False) -> tuple[dict, list[dict]]:
    """A LeRobotDataset through lerobot: (its spec: fps, robot_type, features; episodes with
    their arrays: state, action, frame_index and, with `frames`, the decoded camera frames)."""
    py = lerobot_python(python)
    with tempfile.TemporaryDirectory(prefix="rg-lerobot-") as work:
        work = Path(work)
        _bridge(py, "read", Path(dataset).resolve(), work, *(["--frames"] if frames else []))
        spec = json.loads((work / "spec.json").read_text())
        eps = []
        for e in spec["episodes"]:
            z = np.load(work / e["file"])
            eps.append({**e, **{k: z[k] for k in z.files}})
    return spec, eps


def _fit(spec: dict, body) -> tuple[list[int], str, list[int]]:
    """Which dataset columns give the body's observation and which topic its action is."""
    feats = spec["features"]
    for f in ("observation.state", "action"):
        if f not in feats:
            raise LeRobotError(f"the dataset has no {f!r} feature (it has {', '.join(sorted(feats))})")
    names = list(feats["observation.state"].get("names") or [])
    want = obs_names(body)
    if sorted(names) != sorted(want):
        raise LeRobotError(f"observation.state names {names} do not fit body {body.name}: it observes {want}")
    anames = list(feats["action"].get("names") or [])
    for topic, fields in (("decision", list(DECISION_FIELDS)), ("cmd", list(body.command_fields))):
        if sorted(anames) == sorted(fields):
            return [names.index(n) for n in want], topic, [anames.index(n) for n in fields]
    raise LeRobotError(f"action names {anames} fit neither the decision {list(DECISION_FIELDS)} nor body "
                       f"{body.name}'s command {list(body.command_fields)}")


def import_lerobot(dataset, out, robot: str | None = None, body_name: str | None = None, python=None) -> dict:
    """A LeRobotDataset -> an MCAP of demonstrations (raw channels) at `out`."""
    from services.recorder import McapRecorder
    from sim.bodies import load_body
    info = Path(dataset) / "meta" / "info.json"
    if not info.exists():
        raise LeRobotError(f"{dataset} is not a LeRobot dataset: no meta/info.json in it")
    declared = json.loads(info.read_text())
    body = load_body(body_name or declared.get("robot_type") or "")
    _fit(declared, body)  # what the dataset declares, before lerobot is started to read it
    spec, eps = read_lerobot(dataset, python)
    robot = robot or body.name
    cols, topic, acols = _fit(spec, body)
    rate = float(spec["fps"])
    fields = OBS_FIELDS[body.obs_format]
    kind = body.obs_format
    rec = McapRecorder(out, metadata={"robot": robot, "what": f"imported from the LeRobot dataset {dataset}",
                                      "lerobot_repo_id": spec.get("repo_id", "")}, fsync_s=0)
    seq: dict = {}

    def put(t: str, body_: dict, stamp: float, tick: int, episode: int) -> None:
        k = key(robot, t)
        d = header(seq.get(k, 0), stamp, tick, episode, IMPORT_SOURCE)
        d.update(body_)
        seq[k] = seq.get(k, 0) + 1
        if not rec.write(k, encode(k, d, check=True), time.time_ns(), head=d):
            raise LeRobotError(f"writing {out} failed: {rec.fault or rec.last_refusal}")

    afields = list(DECISION_FIELDS) if topic == "decision" else list(body.command_fields)
    n = 0
    try:
        for i, e in enumerate(eps):
            task = e.get("task") or f"lerobot episode {e['episode']}"
            put("events", {"event": "episode_start", "text": task,
                           "data": {"scenario": task, "index": int(e["episode"]), "episode": i}}, 0.0, 0, i)
            for row, fi in zip(range(len(e["state"])), e["frame_index"]):
                t, stamp = int(fi), float(fi) / rate
                v = e["state"][row][cols]
                o, j = {}, 0
                for obj in OBJECTS:
                    o[obj] = {}
                    for f in fields:
                        o[obj][f] = bool(v[j] >= 0.5) if f == "visible" else float(v[j])
                        j += 1
                put("obs", {"kind": kind, **o}, stamp, t, i)
                a = e["action"][row][acols]
                act = {f: float(x) for f, x in zip(afields, a)}
                if topic == "cmd":
                    act["kind"] = body.cmd_format
                put(topic, act, stamp, t, i)
                n += 1
            last = int(e["frame_index"][-1]) if len(e["frame_index"]) else 0
            put("events", {"event": "episode_end", "text": task,
                           "data": {"scenario": task, "index": int(e["episode"]), "episode": i, "outcome": "imported"}},
                last / rate, last, i)
    finally:
        rec.close()
    return {"out": str(out), "robot": robot, "body": body.name, "episodes": len(eps), "pairs": n, "action": topic}


# ---- the commands --------------------------------------------------------------------------

def add_parser(subparsers) -> None:
    ex = subparsers.add_parser("export", help="recordings -> a LeRobot dataset (v3): robograft export lerobot RUN.mcap --out DIR")
    ex.add_argument("format", choices=["lerobot"], help="the dataset format: lerobot (LeRobotDataset v3)")
    ex.add_argument("mcap", nargs="+", help="recordings (any up/eval run, demonstrations, explorations)")
    ex.add_argument("--out", required=True, help="the dataset's directory (new)")
    ex.add_argument("--robot", default=None, help="the recorded robot (default: the one that observed)")
    ex.add_argument("--body", default=None, help="its body declaration, a name or a YAML file (default: the robot's name)")
    ex.add_argument("--action", choices=["decision", "cmd"], default="decision",
                    help="the dataset's action: the controller's decision (default) or the body's command")
    ex.add_argument("--vcodec", choices=list(VCODECS), default="libsvtav1",
                    help="the camera's video codec (lerobot's software encoders; default libsvtav1, AV1)")
    ex.add_argument("--repo-id", default=None, help="the dataset's repo id (default robograft/<out's name>)")
    ex.add_argument("--lerobot-python", default=None, help=f"lerobot's Python (default {DEFAULT_PYTHON.relative_to(ROOT)})")
    ex.set_defaults(fn=_cmd_export)
    im = subparsers.add_parser("import", help="a LeRobot dataset -> demonstrations: robograft import lerobot DIR --out FILE.mcap")
    im.add_argument("format", choices=["lerobot"], help="the dataset format: lerobot (LeRobotDataset v3)")
    im.add_argument("dataset", help="the dataset's directory (meta/info.json in it)")
    im.add_argument("--out", required=True, help="the MCAP to write (robograft lfd reads it as demonstrations)")
    im.add_argument("--robot", default=None, help="robot name of the samples (default: the body's)")
    im.add_argument("--body", default=None, help="the body it must fit (default: the dataset's robot_type)")
    im.add_argument("--lerobot-python", default=None, help=f"lerobot's Python (default {DEFAULT_PYTHON.relative_to(ROOT)})")
    im.set_defaults(fn=_cmd_import)


def _cmd_export(args) -> int:
    res = export_lerobot(args.mcap, args.out, args.robot, args.body, args.action, args.repo_id, args.lerobot_python,
                         args.vcodec)
    print(json.dumps(res, indent=1))
    return 0


def _cmd_import(args) -> int:
    res = import_lerobot(args.dataset, args.out, args.robot, args.body, args.lerobot_python)
    print(json.dumps(res, indent=1))
    return 0

