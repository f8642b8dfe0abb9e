"""Closed-loop evaluation of one row (robot, controller, adapter, mapper) on a scenario set,
in-process on several processes: the cores of the stack, composed by robograft/pipeline.py,
so a row gives the same outcomes as the same episodes over the bus in lockstep.

Episode i of a scenario is seeded from the scenario's seed and i only (sim/episode.py), so a
row is a fixed set of episodes whatever the number of processes.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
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


def _init(row: dict) -> None:
    global _PIPE
    import cv2

    from robograft.pipeline import Pipeline
    cv2.setNumThreads(1)  # one process a core: a thread pool per process only oversubscribes
    r = Row(**row)
    kw = {"adapter": r.adapter} if r.robot != "pioneer" else {}
    robot = r.robot
    if r.footprint_of is not None:
        from sim.bodies import load_body
        robot = load_body(r.robot).with_footprint(load_body(r.footprint_of))
    _PIPE = Pipeline(robot, r.controller, r.behaviour, mapper=r.mapper, **kw)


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
    """The episodes of `tasks` ((scenario dict, index) pairs) for one row, in task order."""
    bar = tqdm(total=len(tasks), desc=desc or row.label()[:60], unit="ep", file=sys.stderr, leave=False,
               disable=not progress, dynamic_ncols=True)
    if jobs <= 1 or len(tasks) < 4 * jobs:  # a pool's start-up (seconds) is not worth a few episodes
        _init(asdict(row))
        out = []
        for t in tasks:
            out.append(_episode(t))
            bar.update(1)
    else:
        # A process pool that fails, rather than waits, if a worker dies (multiprocessing.Pool
        # would wait for that worker's results for ever).
        with cf.ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn"), initializer=_init,
                                    initargs=(asdict(row),)) as pool:
            out = []
            for d in pool.map(_episode, tasks, chunksize=2):
                out.append(d)
                bar.update(1)
    bar.close()
    return out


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
