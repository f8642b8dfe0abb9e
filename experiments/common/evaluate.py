"""Closed-loop evaluation of one row (robot, controller, adapter, mapper) on a scenario set,
in-process on several processes: the cores of the stack, composed by robograft/pipeline.py,
so a row gives the same outcomes as the same episodes over the bus in lockstep.

Episode i of a scenario is seeded from the scenario's seed and i only (sim/episode.py), so a
row is a fixed set of episodes whatever the number of processes.
"""
from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from tqdm import tqdm

_PIPE = None


@dataclass(frozen=True)
class Row:
    robot: str
    controller: str = "defined"
    adapter: str | None = None
    mapper: str = "modelled"
    behaviour: str = "combined"
    footprint_of: str | None = None  # the robot given this body's footprint (sim.bodies.Body.with_footprint)

    def label(self) -> str:
        name = lambda spec: str(spec).rsplit("/", 1)[-1]  # noqa: E731 - models/NAME -> NAME
        if self.footprint_of is not None:
            return f"{self.robot.capitalize()} with the {self.footprint_of}'s footprint, {name(self.controller)}"
        if self.robot == "pioneer":
            return f"Pioneer, {name(self.controller)}"
        return (f"{Path(self.robot).stem.capitalize()}, {name(self.controller)}, adapter {name(self.adapter)}, "
                f"mapper {name(self.mapper)}")


@dataclass(frozen=True)
class ChainRow(Row):
    """A row of a chained migration (thesis 4.5): the robot through the `via` body, whose own
    adapter and mapper `adapter` and `mapper` are (Pipeline's via). A subclass, so that every
    Row's fields, and the caches keyed by them, stay as they were."""
    via: str = ""  # a body's name or file (a default only because Row's fields have them)

    def __post_init__(self):
        if not self.via:
            raise ValueError("a chained row names the body it goes through (via)")

    def label(self) -> str:
        name = lambda spec: str(spec).rsplit("/", 1)[-1]  # noqa: E731 - models/NAME -> NAME
        return (f"{Path(self.robot).stem.capitalize()} via the {Path(self.via).stem}, {name(self.controller)}, "
                f"its adapter {name(self.adapter)}, mapper {name(self.mapper)}")


def _init(row: dict) -> None:
    global _PIPE
    from robograft.pipeline import Pipeline
    r = ChainRow(**row) if "via" in row else Row(**row)
    kw = {"adapter": r.adapter} if r.robot != "pioneer" else {}
    robot = r.robot
    if r.footprint_of is not None:
        from sim.bodies import load_body
        robot = load_body(r.robot).with_footprint(load_body(r.footprint_of))
    _PIPE = Pipeline(robot, r.controller, r.behaviour, mapper=r.mapper, via=r.via if isinstance(r, ChainRow) else None, **kw)


def _episode(task) -> dict:
    from sim.scenario import parse
    sc, i = task
    s = parse({"scenarios": [sc]})[0]
    ctl = _PIPE.controller
    if getattr(ctl, "envelope", None):
        ctl.reset_clamps()
    res = _PIPE.run(s, i)
    d = res.to_dict()
    if getattr(ctl, "envelope", None):  # what the input envelope did on this body, this episode
        d["clamped"] = ctl.clamp_counts()
    # The side on which the robot passed the ball: the sign of its lateral offset from the
    # start-to-ball line where it was closest to the ball (left = +, as the world's y).
    if s.obstacle is not None and res.path:
        import math
        ox, oy = s.obstacle
        sx, sy = res.path[0]
        ux, uy = ox - sx, oy - sy
        n = math.hypot(ux, uy) or 1.0
        best = min(res.path, key=lambda p: math.hypot(p[0] - ox, p[1] - oy))
        cross = (ux * (best[1] - sy) - uy * (best[0] - sx)) / n
        d["ball_side"] = "left" if cross > 0 else "right"
        d["ball_clearance"] = round(math.hypot(best[0] - ox, best[1] - oy), 3)
    return d


def plan(scenarios: str, indices, limit: int | None = None) -> list:
    """(scenario, episode index) tasks: the first `limit` scenarios of the set (all: None)."""
    from sim import scenario
    return [(s.to_dict(), i) for s in scenario.load(scenarios)[:limit] for i in indices]


def run_row(row: Row, tasks: list, jobs: int = 2, progress: bool = True, desc: str | None = None) -> list[dict]:
    """The episodes of `tasks` ((scenario dict, index) pairs) for one row, in task order, on the
    sweep's pool (robograft.pool: `jobs` local processes, or Ray's workers after `--ray`)."""
    from robograft import pool
    bar = tqdm(total=len(tasks), desc=desc or row.label()[:60], unit="ep", file=sys.stderr, leave=False,
               disable=not progress, dynamic_ncols=True)
    # 4 tasks a process at least: a pool's start-up (seconds) is not worth a few episodes
    p = pool.current(jobs) if pool.ray_address() is not False else pool.LocalPool(jobs, min_per_job=4)
    try:
        return p.map(_episode, tasks, init=_init, initargs=(asdict(row),), done=lambda i, d: bar.update(1))
    finally:
        bar.close()


def row_summary(eps: list[dict]) -> dict:
    """robograft.evaluation's summary of a row's episodes (run_row's), with the crash kinds and
    the side the ball was passed on."""
    from robograft.evaluation import summarise
    allr = summarise(eps)["all"] if eps else {"episodes": 0, "successes": 0, "rate": 0.0, "ci95": [0.0, 1.0],
                                              "mean_time_s": None, "outcomes": {}}
    crash = [e.get("crash_with") for e in eps if e["outcome"] == "crash"]
    o = allr["outcomes"]
    kinds = {"success": allr["successes"], "crash: ball": crash.count("obstacle"), "crash: notebook": crash.count("target"),
             "crash: other": sum(c not in ("obstacle", "target") for c in crash),
             "lost": o.get("lost", 0), "timeout": o.get("timeout", 0)}
    sides = [e.get("ball_side") for e in eps if e["outcome"] == "success" and e.get("ball_side")]
    clamps = [e["clamped"] for e in eps if isinstance(e.get("clamped"), dict)]
    envelope = None
    if clamps:
        ticks = sum(c["ticks"] for c in clamps)
        envelope = {"ticks": ticks, **{f: {"held_ticks": sum(c[f] for c in clamps),
                                           "share": sum(c[f] for c in clamps) / ticks if ticks else 0.0,
                                           "episodes": sum(c[f] > 0 for c in clamps)}
                                       for f in clamps[0] if f != "ticks"}}
    return {k: allr[k] for k in ("episodes", "successes", "rate", "ci95", "mean_time_s")} | {
        "kinds": kinds, "passed_right": sides.count("right"), "passed_left": sides.count("left"),
        **({"envelope": envelope} if envelope else {})}


def episode_seeds(scenarios: str, indices, limit: int | None = None) -> list[int]:
    """The episode seeds (sim.episode.episode_seed) of a plan: what a model was chosen on."""
    from sim import scenario as scenario_mod
    from sim.episode import episode_seed
    return [episode_seed(s, i) for s in scenario_mod.load(scenarios)[:limit] for i in indices]


def summary(eps: list[dict]) -> dict:
    """The rate, its interval, the outcomes and the mean time of a run's episodes."""
    from robograft.evaluation import summarise
    s = summarise(eps)["all"]
    return {"episodes": s["episodes"], "successes": s["successes"], "rate": s["rate"], "ci95": s["ci95"],
            "outcomes": s["outcomes"], "mean_time_s": s["mean_time_s"]}


# ---- comparing rows (the fair score, the chained migration, fine-tuning) ---------------------
def retention(matched: list[dict], target: list[dict]) -> dict:
    """Of the (scenario, index) pairs where `matched` succeeded, the share where `target` did too.
    The two runs must be the same episodes: a missing or extra one is an error, not a smaller share."""
    key = lambda e: (e["scenario"], e["index"])  # noqa: E731
    a, b = {key(e): e for e in matched}, {key(e): e for e in target}
    if set(a) != set(b) or len(a) != len(matched) or len(b) != len(target):
        raise ValueError(f"retention compares the same episodes: {len(matched)} against {len(target)}, "
                         f"{len(set(a) ^ set(b))} not in both")
    wins = [k for k, e in a.items() if e["outcome"] == "success"]
    kept = sum(b[k]["outcome"] == "success" for k in wins)
    return {"source_successes": len(wins), "kept": kept, "retention": kept / len(wins) if wins else None}


def copied_from(stem) -> str | None:
    """The model a saved choice (models/<body>/.../adapter-best) is a copy of, from its selected_on."""
    if not stem:
        return None
    try:
        sel = json.loads(Path(stem).with_suffix(".json").read_text()).get("selected_on") or {}
    except (OSError, ValueError):
        return None
    c = sel.get("copied_from")
    return Path(c).name if isinstance(c, str) else None


def pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


OUTCOME_HEADER = ["| row | success | 95 % interval | crash: ball | crash: notebook | crash: other | lost | timeout "
                  "| retention |", "|---|---|---|---|---|---|---|---|---|"]
"""the head of a table of rows by outcome (outcome_row), as the fair score, the chained migration
and fine-tuning write it"""


def outcome_row(label: str, r: dict) -> str:
    """One row of an OUTCOME_HEADER table: a row_summary (with its retention, when it has one)."""
    k, ret = r["kinds"], r.get("retention")
    ret_s = "-" if ret is None else f"{pct(ret['retention'])} ({ret['kept']} of {ret['source_successes']})"
    return (f"| {label} | {pct(r['rate'])} ({r['successes']}/{r['episodes']}) | "
            f"{pct(r['ci95'][0])} - {pct(r['ci95'][1])} | {k['crash: ball']} | {k['crash: notebook']} | "
            f"{k['crash: other']} | {k['lost']} | {k['timeout']} | {ret_s} |")


def copies_said(spec: dict) -> str:
    """' (adapter = X, mapper = Y)' for the parts of `spec` that are saved choices (copies of a
    model, copied_from), else ''."""
    copies = [(part, copied_from(spec.get(part))) for part in ("adapter", "mapper")]
    return (" (" + ", ".join(f"{part} = {c}" for part, c in copies if c) + ")") if any(c for _, c in copies) else ""
