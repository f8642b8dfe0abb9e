"""Random exploration of both robots over the bus, to MCAP (thesis 5.3.3).

Each robot stands at 0.3, 0.8, 1.3 and 1.8 m (camera to the notebook's face) in a line before
the red target and explores (services/explorer.py): a Gaussian command held 4 s, stop 4 s,
the opposite command 4 s, stop 4 s, again and again, an observation every 0.1 s. A position
ends when its share of the data is in (the episode's timeout) or when the target is lost or
the robot crashes; then the next position. Positions that came up short are run again with a
fresh seed ("as many runs as it took"), up to `max_rounds` rounds of the stack.

The Pioneer's commands are in controller-output space (forward, turn), through its original
conversion; the Nao's are API vectors (forward, strafe, turn), its head follows the target
(gaze) and its observation goes through the chapter 4 adapter: the mappers are learned on
rg/nao/obs_as/pioneer, the Pioneer's format.

Any declared body explores the same way, read from its declaration (sim/bodies): the source
(sim.bodies.SOURCE, the Pioneer) explores its decisions, every other body its own API (its
command fields) through an adapter into the source's observation; the camera-forward offset
of the positions is the body's. The Pioneer and the Nao run their hand-written stacks
(stacks/explore-*.yaml); another body runs a stack derived from its declaration
(`explore_stack`: recorder, detector, gaze where it has a head, adapter, explorer, simulator).

A transition is (o_t, a_t, o_t+1) of one episode with the target seen at both ticks (a pair of
the thesis's observation-action pairs): o = target (x, y, size, visible) in the Pioneer's
format, a = the action of tick t. The MCAP files are the dataset; `load` reads them back.
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bus_schema import key

ROBOTS = ("pioneer", "nao")
"""the thesis's two robots (each has a hand-written stack, stacks/explore-<robot>.yaml)"""
OBS = ("x", "y", "size", "visible")  # the thesis's exploration observation (5.3.3): the target's
DECISIONS = ("forward", "turn")
"""what the source explores: the controller's output, through its own conversion"""
THESIS_TARGET = "nao"
"""whose pair count a target without one of its own collects (ExploreConfig.pairs)"""
FACE_X = 1.45  # the notebook's face (sim/scenarios/generate.py: the stand at 1.6, facing -x)
TARGET = [1.6, 0.0, math.pi]


@dataclass(frozen=True)
class ExploreConfig:
    distances: tuple = (0.3, 0.8, 1.3, 1.8)
    """m from the robot's camera to the notebook's face (thesis 5.3.3)"""
    pairs: dict = field(default_factory=lambda: {"pioneer": 6203, "nao": 5770})
    """transitions wanted per robot (the thesis's counts), shared equally by the positions"""
    max_rounds: int = 4
    """runs of the stack at most; a round re-runs only the positions still short of data"""
    max_copies: int = 40
    """episodes of one position in one round at most"""
    hold_s: float = 4.0
    seed: int = 5


QUICK = ExploreConfig(pairs={"pioneer": 240, "nao": 240}, max_rounds=3, max_copies=8)


def body_of(robot):
    """The declared body `robot` (a name, a body file or a Body), as a ValueError naming it if
    there is none."""
    from sim.bodies import BodyError, load_body
    try:
        return load_body(robot)
    except BodyError as e:
        raise ValueError(f"no exploration for robot {str(robot)!r}: {e}") from None


def is_source(robot) -> bool:
    from sim.bodies import SOURCE
    return body_of(robot).name == SOURCE


def in_decisions(robot) -> bool:
    """Whether a robot explores decisions through its own conversion (a differential body, the
    Pioneer: as services/explorer.py decides) rather than its API."""
    return body_of(robot).model == "differential"


def actions(robot) -> tuple:
    """The action fields a robot explores: the Pioneer its decisions, a body with normalised
    commands its API (its body file's fields)."""
    return DECISIONS if in_decisions(robot) else body_of(robot).command_fields


def pairs_wanted(cfg: "ExploreConfig", robot) -> int:
    """Transitions wanted of `robot`: its own count in cfg.pairs, else the thesis's target's."""
    name = body_of(robot).name
    if name in cfg.pairs:
        return cfg.pairs[name]
    if is_source(name) or THESIS_TARGET not in cfg.pairs:
        raise ValueError(f"no pair count for robot {name!r} in ExploreConfig.pairs ({cfg.pairs})")
    return cfg.pairs[THESIS_TARGET]


def camera_forward(robot) -> float:
    """The body's camera ahead of its reference point (m): the positions are camera distances."""
    return body_of(robot).config.camera_forward


def scenarios(robot: str, cfg: ExploreConfig, need: dict[int, int], copies: dict[int, int], rnd: int) -> dict:
    """The scenario file of one round: each position still short of data, `copies[i]` times
    with its own seed, each copy allowed the time its missing transitions take."""
    dt = 0.1
    out = []
    src, forward = is_source(robot), camera_forward(robot)
    robot = body_of(robot).name
    for i, d in enumerate(cfg.distances):
        if need.get(i, 0) <= 0:
            continue
        x = FACE_X - d - forward
        ticks = need[i] + round(4 * cfg.hold_s / dt)
        for c in range(copies[i]):
            out.append({"name": f"explore-{robot}-r{rnd}c{c}-{i + 1}", "start": [round(x, 4), 0.0, 0.0],
                        "target": TARGET, "obstacle": None,
                        "seed": 5000 + 10000 * rnd + 100 * c + 10 * i + (0 if src else 1),
                        "timeout_s": round(min(3599.0, ticks * dt), 1), "task": "explore",
                        "start_jitter": [0.02, 0.02]})
    return {"scenarios": out}


@dataclass
class Transitions:
    """Transitions of one robot: o (N, 4), a (N, n_a), o2 (N, 4); position and episode per row."""
    robot: str
    o: np.ndarray
    a: np.ndarray
    o2: np.ndarray
    position: np.ndarray
    episode: np.ndarray
    held: np.ndarray
    """ticks the action had been held when it was taken (0 at a change): multi-tick effects"""
    tick: np.ndarray

    def __len__(self) -> int:
        return len(self.o)

    def take(self, idx) -> "Transitions":
        return Transitions(self.robot, self.o[idx], self.a[idx], self.o2[idx], self.position[idx],
                           self.episode[idx], self.held[idx], self.tick[idx])

    def horizon(self, h: int) -> "Transitions":
        """Transitions over `h` ticks under one held action: (o_t, a_t, o_t+h), from runs of h
        one-tick transitions of one episode, consecutive, with the same action throughout."""
        if h == 1:
            return self
        j = np.arange(len(self) - h + 1) + h - 1
        i = np.arange(len(j))
        ok = ((self.episode[j] == self.episode[i]) & (self.tick[j] - self.tick[i] == h - 1)
              & (self.held[j] - self.held[i] == h - 1))
        i, j = i[ok], j[ok]
        return Transitions(self.robot, self.o[i], self.a[i], self.o2[j], self.position[i], self.episode[i],
                           self.held[i], self.tick[i])

    @classmethod
    def concat(cls, parts: list["Transitions"]) -> "Transitions":
        r = parts[0].robot
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
        return cls(r, cat("o"), cat("a"), cat("o2"), cat("position"), cat("episode"), cat("held"), cat("tick"))


def read_transitions(mcap: str | Path, robot: str, episode_offset: int = 0) -> Transitions:
    """The transitions of one exploration recording, matched by (episode, tick)."""
    from bus_schema import DecodeError, validate
    from sim.bodies import SOURCE
    src, dec, fields = is_source(robot), in_decisions(robot), actions(robot)
    robot = body_of(robot).name
    obs_key = key(robot, "obs") if src else key(robot, "obs_as", SOURCE)
    act_key = key(robot, "decision") if dec else key(robot, "cmd")
    ev_key = key(robot, "events")
    from services.recorder import read_messages
    obs, act, position = {}, {}, {}
    for k, d, _t in read_messages(mcap, topics=(obs_key, act_key, ev_key)):
        try:
            validate(k, d)
        except DecodeError:
            continue  # a recording holds what was sent; the dataset keeps what validates
        if k == obs_key:
            t = d["target"]
            obs[(d["episode"], d["tick"])] = [t["x"], t["y"], t["size"], float(t["visible"])]
        elif k == act_key:
            act[(d["episode"], d["tick"])] = [d[f] for f in fields]
        elif d["event"] == "episode_end":
            name = str(d["data"].get("scenario", ""))
            position[d["episode"]] = int(name.rsplit("-", 1)[-1]) - 1 if name[-1:].isdigit() else -1
    rows = {"o": [], "a": [], "o2": [], "position": [], "episode": [], "held": [], "tick": []}
    by_ep: dict[int, list[int]] = {}
    for (ep, tick) in obs:
        by_ep.setdefault(ep, []).append(tick)
    for ep, ticks in sorted(by_ep.items()):
        ticks.sort()
        held, last = 0, None
        for t0, t1 in zip(ticks, ticks[1:]):
            a = act.get((ep, t0))
            if a is None or t1 != t0 + 1:
                held, last = 0, None
                continue
            held = held + 1 if a == last else 0
            last = a
            o, o2 = obs[(ep, t0)], obs[(ep, t1)]
            if o[3] < 0.5 or o2[3] < 0.5:
                continue  # the thesis's pairs see the target
            for name, v in (("o", o), ("a", a), ("o2", o2), ("position", position.get(ep, -1)),
                            ("episode", ep + episode_offset), ("held", held), ("tick", t0)):
                rows[name].append(v)
    n_a = len(fields)
    return Transitions(robot, np.array(rows["o"], float).reshape(-1, 4), np.array(rows["a"], float).reshape(-1, n_a),
                       np.array(rows["o2"], float).reshape(-1, 4), np.array(rows["position"], int),
                       np.array(rows["episode"], int), np.array(rows["held"], int), np.array(rows["tick"], int))


def explore_stack(robot) -> dict:
    """The exploration stack of a body without a hand-written one, derived from its declaration
    as robograft/bodystack.py derives its running stack: the explorer in place of controller and
    mapper. Every service that models the body is told which declaration it is (`--kind`)."""
    from robograft.bodystack import RECORDER
    from sim.bodies import SOURCE, body_path
    body = body_of(robot)
    kind = str(body_path(robot).resolve()) if Path(str(robot)).suffix in (".yaml", ".yml") else body.name
    k = ["--kind", kind]
    services = [dict(RECORDER), {"name": "detector", "module": "services.detector", "args": list(k)}]
    if body.head:
        services.append({"name": "gaze", "module": "services.gaze", "args": list(k)})
    src = is_source(body)
    if not src:
        services.append({"name": "adapter", "module": "services.adapter", "args": ["--model", "{adapter}", *k]})
    # clocked by the observation recorded: the adapted one of a body other than the source
    clock = [] if src else ["--input", f"obs_as/{SOURCE}"]
    services.append({"name": "explorer", "module": "services.explorer", "args": ["--seed", "{seed}", *clock, *k]})
    if in_decisions(body):  # the decisions go through the body's own conversion
        services.append({"name": "action_mapper", "module": "services.action_mapper", "args": list(k)})
    sim_args = ["--scenarios", "{scenarios}", "--episodes", "{episodes}", "--sim-mode", "{mode}", *k]
    if body.head:
        sim_args += ["--await", "head_cmd"]
    required = [s["name"] for s in services]
    services.append({"name": "simulator", "module": "services.simulator", "restart": "never",
                     "args": sim_args + ["--require", ",".join(required)]})
    return {"robot": body.name, "services": services}


def stack_of(robot, run_dir: Path) -> str:
    """What Stack runs for `robot`'s exploration: the thesis robots' hand-written stack, else the
    derived one, written beside the round's recording (what ran is kept with what it recorded)."""
    import yaml
    if str(robot) in ROBOTS:
        return f"explore-{robot}"
    path = Path(run_dir) / "explore-stack.yaml"
    path.write_text(f"# derived from {body_of(robot).source} (experiments/ch5/explore.py explore_stack)\n"
                    + yaml.safe_dump(explore_stack(robot), sort_keys=False))
    return str(path)


def explore(robot: str, out_dir: str | Path, cfg: ExploreConfig = ExploreConfig(), adapter: str = "models/adapter-best",
            progress: bool = True, listen: str | None = None) -> dict:
    """Explore one robot (a declared body's name or a body file) over the bus; writes and
    returns ``<out_dir>/<name>/explore.json``. `adapter` is the one a body other than the
    source sees through (models/NAME, or 'geometric' for a body without a head)."""
    from robograft.launcher import free_endpoint
    from robograft.launcher import Stack
    body = body_of(robot)
    src = is_source(body)
    name = body.name
    out = Path(out_dir) / name
    per_pos = math.ceil(pairs_wanted(cfg, body) / len(cfg.distances))
    out.mkdir(parents=True, exist_ok=True)
    have = {i: 0 for i in range(len(cfg.distances))}
    rounds, t0 = [], time.monotonic()
    per_episode = {i: None for i in have}  # transitions one episode of a position gave
    bar = tqdm(total=per_pos * len(cfg.distances), desc=f"explore {name}", unit="pair", file=sys.stderr,
               leave=False, disable=not progress, dynamic_ncols=True)
    for rnd in range(cfg.max_rounds):
        need = {i: per_pos - n for i, n in have.items() if n < per_pos}
        if not need:
            break
        run_dir = out / f"round-{rnd}"
        scen = run_dir / "scenarios.json"
        run_dir.mkdir(parents=True, exist_ok=True)
        # Positions whose episodes end early (the target lost, a crash) run as many copies as
        # their last yield says the missing data takes.
        copies = {i: 1 if not per_episode[i] else min(cfg.max_copies, math.ceil(need[i] / per_episode[i]))
                  for i in need}
        scen.write_text(json.dumps(scenarios(robot, cfg, need, copies, rnd), indent=1))
        params = {"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "seed": cfg.seed + rnd}
        if not src:
            params["adapter"] = adapter
        st = Stack(stack_of(robot, run_dir), endpoint=listen or free_endpoint(), rerun="off", run_dir=run_dir,
                   quiet=True, params=params)
        try:
            st.start()
            results = st.run_episodes(timeout=600.0 + 0.5 * sum(need.values()),
                                      expect=len(json.loads(scen.read_text())["scenarios"]))
        finally:
            paths = st.stop()
        if not paths.get("mcap"):
            raise RuntimeError(f"explore {name}, round {rnd}: the recorder wrote no MCAP (logs: {run_dir}/logs)")
        tr = read_transitions(paths["mcap"], robot)
        names = [s["name"] for s in json.loads(scen.read_text())["scenarios"]]
        got = {}
        for i in need:
            n = int(np.sum(tr.position == i))
            got[i] = n
            per_episode[i] = max(1.0, n / copies[i])
            bar.update(min(n, need[i]))
            have[i] += n
        rounds.append({"round": rnd, "mcap": paths["mcap"], "scenarios": str(scen), "positions": names,
                       "transitions": {str(i): got[i] for i in got},
                       "outcomes": [r.get("outcome") for r in results]})
    bar.close()
    manifest = {"robot": robot if isinstance(robot, str) else name, "config": asdict(cfg),
                "adapter": None if src else adapter,
                "per_position": per_pos, "transitions": {str(i): n for i, n in have.items()},
                "total": int(sum(have.values())), "rounds": rounds, "wall_s": round(time.monotonic() - t0, 1),
                "created": time.strftime("%Y-%m-%d %H:%M:%S")}
    path = out / "explore.json"
    path.write_text(json.dumps(manifest, indent=1) + "\n")
    manifest["path"] = str(path)
    return manifest


def load(manifest: str | Path | dict, limit: bool = True) -> Transitions:
    """All transitions of an exploration manifest; `limit` keeps each position's share only
    (a position ends when enough data is in)."""
    m = manifest if isinstance(manifest, dict) else json.loads(Path(manifest).read_text())
    parts = [read_transitions(r["mcap"], m["robot"], episode_offset=1000 * r["round"]) for r in m["rounds"]]
    tr = Transitions.concat(parts)
    if not limit:
        return tr
    keep = np.concatenate([np.flatnonzero(tr.position == i)[:m["per_position"]] for i in np.unique(tr.position)])
    return tr.take(np.sort(keep))


def cmd_explore(args) -> int:
    from experiments.common import QUICK_DIR
    cfg = QUICK if args.quick else ExploreConfig()
    if args.pairs:
        cfg = ExploreConfig(**{**asdict(cfg), "pairs": {**cfg.pairs, body_of(args.robot).name: args.pairs}})
    out = args.out or (f"{QUICK_DIR}/explore" if args.quick else "recordings/explore")
    adapter = args.adapter or ("models/adapter-best" if body_of(args.robot).head else "geometric")
    m = explore(args.robot, out, cfg, adapter=adapter, progress=not args.no_progress)
    print(f"{args.robot}: {m['total']} transitions from {len(m['rounds'])} round(s) in {m['wall_s']:.0f} s "
          f"(positions: {m['transitions']}); manifest {m['path']}")
    return 0


def add_parser(sub) -> None:
    from robograft.options import positive_int
    p = sub.add_parser("explore", help="random exploration of a robot over the bus, to MCAP (thesis 5.3.3)")
    p.add_argument("--robot", required=True,
                   help="the robot that explores: a declared body's name (sim/bodies: pioneer, nao, omni) or a body file")
    p.add_argument("--quick", action="store_true", help="240 transitions, under recordings/quick/explore")
    p.add_argument("--pairs", type=positive_int, default=None, help="transitions to collect (default: the thesis's count)")
    p.add_argument("--out", default=None, help="where <robot>/round-N/<robot>.mcap go (default recordings/explore)")
    p.add_argument("--adapter", default=None,
                   help="a body other than the Pioneer: the adapter its observations go through (default "
                        "models/adapter-best on a body with a head, geometric on one without)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(fn=cmd_explore)
