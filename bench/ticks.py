"""In-process ticks per second on one core, per body, and where a tick's time goes.

Each declared body runs the shipped scenario sets (`--sets`, default approach and combined)
with the defined controller, one seeded episode per scenario, in this process pinned to one
CPU with OpenCV and torch on one thread. A run's rate is ticks over the process's CPU time, so
that other work on a shared machine slows it less than a wall clock would (a busy machine
still costs caches and memory bandwidth); the median of `--passes` runs is reported.

The split by stage times one more run with each stage's method wrapped (exclusive times: a
stage inside another, the Nao's camera pose inside the render, counts once, as itself):
render (the detector's views of the frame), camera pose (the body's gait and head), detect,
gaze, adapter, controller, mapper, walk / drive (the body's own sub-steps), physics (pymunk),
judge (the outcome monitor and its mask counts), and the loop's remainder.

    python -m bench.ticks [--bodies pioneer,nao,omni] [--sets approach,combined] [--passes 3] [--json F]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

TARGET = 2000.0  # ticks/s in-process on one core, every body (issue 21)


def one_core() -> None:
    import cv2
    cv2.setNumThreads(1)
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})


def _plan(sets):
    from sim import scenario
    return [(s, 0) for name in sets for s in scenario.load(name)]


def rate(pipe, plan) -> tuple[float, int]:
    t = time.process_time()
    ticks = sum(pipe.run(s, i).ticks for s, i in plan)
    return ticks / (time.process_time() - t), ticks


class _Timer:
    """Exclusive CPU time per label of wrapped methods (a wrapped call inside another counts once)."""

    def __init__(self):
        self.total, self.calls, self.stack = {}, {}, []

    def wrap(self, obj, name: str, label: str) -> None:
        f = getattr(obj, name)
        clock = time.thread_time_ns

        def w(*a, **k):
            self.stack.append(0)
            t = clock()
            try:
                return f(*a, **k)
            finally:
                dt = clock() - t
                inner = self.stack.pop()
                self.total[label] = self.total.get(label, 0) + dt - inner
                self.calls[label] = self.calls.get(label, 0) + 1
                if self.stack:
                    self.stack[-1] += dt
        setattr(obj, name, w)


def stages(pipe, plan) -> dict:
    ep, tm = pipe.episode, _Timer()
    bot = ep.robot
    # the render: the detector's views (Episode.views), or a whole frame on a build without them
    render = "blobs" if getattr(pipe, "render", "exact") == "geometric" else "views" if hasattr(ep, "views") else "render"
    hooks = [(ep, render, "render"), (bot, "camera_pose", "camera pose"),
             (pipe.detector, "step", "detect"),
             (pipe.controller, "step", "controller"), (pipe.mapper, "step", "mapper"),
             (bot, "substep", "walk / drive"), (ep, "_judge", "judge")]
    if pipe.adapter is not None:
        hooks.append((pipe.adapter, "step", "adapter"))
    if pipe.gaze is not None:
        hooks.append((pipe.gaze, "step", "gaze"))
    for obj, name, label in hooks:
        tm.wrap(obj, name, label)
    # the world's space is made anew each episode: wrap World.step, which steps it
    tm.wrap(ep.world, "step", "physics")
    try:
        t = time.thread_time_ns()
        ticks = sum(pipe.run(s, i).ticks for s, i in plan)
        wall = time.thread_time_ns() - t
    finally:
        for obj, name, _ in hooks + [(ep.world, "step", None)]:
            delattr(obj, name)
    out = {k: v / 1e3 / ticks for k, v in tm.total.items()}
    out["loop + other"] = wall / 1e3 / ticks - sum(out.values())
    return {"us_per_tick": wall / 1e3 / ticks, "stages_us_per_tick": out}


def bench_body(body: str, sets, passes: int, render: str = "exact") -> dict:
    from robograft.pipeline import Pipeline
    plan = _plan(sets)
    pipe = Pipeline(body, "defined", "combined", render=render)
    pipe.run(*plan[0])  # warm: the camera's noise bank and lens tiles
    rates = []
    for _ in range(passes):
        r, ticks = rate(pipe, plan)
        rates.append(r)
    return {"body": body, "render": render, "sets": list(sets), "episodes": len(plan), "ticks": ticks,
            "ticks_per_s": statistics.median(rates), "passes": [round(r) for r in rates],
            "meets_target": statistics.median(rates) >= TARGET, **stages(pipe, plan)}


def main(argv=None) -> int:
    from sim.bodies import known_bodies
    p = argparse.ArgumentParser(prog="python -m bench.ticks", description=__doc__.split("\n")[0])
    p.add_argument("--bodies", default=",".join(known_bodies()), help="comma-separated declared bodies")
    p.add_argument("--sets", default="approach,combined", help="comma-separated shipped scenario sets")
    p.add_argument("--passes", type=int, default=3, help="timed runs per body (the median is reported)")
    p.add_argument("--json", default=None, help="also write the results to this file")
    p.add_argument("--out", default=None,
                   help="write section 9 of this markdown file (docs/benchmarks.md for `make bench`), with the CLI's "
                        "start-up (bench.startup) measured in the same run")
    args = p.parse_args(argv)
    if args.passes < 1:
        p.error(f"--passes {args.passes}: expected >= 1")
    one_core()
    out = []
    for body in [b for b in args.bodies.split(",") if b]:
        r = bench_body(body, [s for s in args.sets.split(",") if s], args.passes)
        out.append(r)
        split = ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["stages_us_per_tick"].items(), key=lambda kv: -kv[1]))
        print(f"{body:8s} {r['ticks_per_s']:6.0f} ticks/s ({r['ticks']} ticks, passes {r['passes']}; "
              f"target {TARGET:.0f}: {'met' if r['meets_target'] else 'NOT met'})")
        print(f"         {r['us_per_tick']:.0f} us/tick: {split}")
        sys.stdout.flush()
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"target_ticks_per_s": TARGET, "bodies": out}, f, indent=1)
    if args.out:
        from bench.mutations import write_section
        from bench.startup import bench_startup
        write_section(render(out, bench_startup(), args.sets), Path(args.out), BEGIN, END)
        print(f"wrote section 9 of {args.out}", file=sys.stderr)
    return 0


BEGIN, END = "<!-- bench.ticks -->", "<!-- /bench.ticks -->"


def machine() -> str:
    """The machine as measured now: CPU model, cores, load."""
    import platform
    model = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
                 platform.processor() or "unknown CPU")
    return f"{model}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start"


def render(bodies: list, startup: dict, sets: str) -> str:
    L = [BEGIN, "## 9. In-process ticks per body, and the CLI's start-up", "",
         f"`python -m bench.ticks --out docs/benchmarks.md` ({time.strftime('%Y-%m-%d %H:%M')}; {machine()}). "
         f"One core (pinned), the defined controller on the shipped `{sets}` sets, in-process; the median of "
         f"the timed passes, measured in CPU time. Target {TARGET:.0f} ticks/s a body.", "",
         "| body | ticks/s | passes | target | where a tick's time goes (us) |", "|---|---|---|---|---|"]
    for r in bodies:
        split = ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["stages_us_per_tick"].items(), key=lambda kv: -kv[1]))
        L.append(f"| {r['body']} | {r['ticks_per_s']:.0f} | {r['passes']} | {'met' if r['meets_target'] else 'missed'} "
                 f"| {split} |")
    L += ["", f"`robograft` start-up (`bench/startup.py`, {startup['runs']} runs each, target {startup['target_s']} s "
              "for `--help`):", "", "| command | wall median (min-max) s | CPU median s | heavy modules imported |",
          "|---|---|---|---|"]
    for name, v in startup.items():
        if isinstance(v, dict):
            L.append(f"| `robograft {name}` | {v['median_s']} ({v['min_s']}-{v['max_s']}) | {v['cpu_median_s']} | "
                     f"{', '.join(v['heavy_imports']) or 'none'} |")
    L += ["", END]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
