"""Presenter: the action mapper plus the thesis's human who moves things in front of the robot.

For the extended demonstrations of thesis 3.3 ("Combining behaviours") a person took the
target out of the robot's view to the left and to the right, and presented the obstacle from
various distances until it left the view, while the demonstrator controller reacted. The
simulated world is static, so the presenter produces the same relative motion by moving the
robot instead of the object: in scripted windows of each episode it overrides the API
command's v and/or w (the robot is swung away from the target, held turned away, or carried
towards and past the ball). Outside the windows the command is the plain action mapper's.
The controller never knows: it decides on what the camera shows, and its decisions (the
demonstrator's labels, rg/<robot>/decision) are recorded as always. Only the executed
command (rg/<robot>/cmd) differs from mapper(decision) inside a window.

Scripts live in the scenario file, per scenario (ignored by everything else)::

    "presenter": [{"from": 1.0, "to": 1.8, "w": -1.2},          # swing right: target leaves left
                  {"from": 1.8, "to": 33.0, "v": 0.0, "w": -0.1}] # keep it out of view

``from``/``to`` are seconds since the episode's first tick (tick-exact, dt = 0.1 s), ``v``
(m/s) and ``w`` (rad/s) replace the mapper's values; a missing one is left alone.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from services.action_mapper import make_mapper
from sim.world import WorldConfig
from userfile import refuse_unknown


class Presenter:
    """Pure core: (decision, ticks since the episode started, script) -> API command."""

    def __init__(self, kind: str = "pioneer", dt: float = WorldConfig().dt):
        if kind != "pioneer":
            raise ValueError(f"the presenter scripts Pioneer commands (v, w); got a {kind}")
        self.mapper = make_mapper(kind)
        self.dt = dt

    def reset(self) -> None:
        self.mapper.reset()

    def step(self, decision: dict, n: int, script: list[dict]) -> dict:
        cmd = self.mapper.step(decision)
        for w in script:
            if round(w["from"] / self.dt) <= n < round(w["to"] / self.dt):
                for k in ("v", "w"):
                    if w.get(k) is not None:
                        cmd[k] = float(w[k])
        return cmd


WINDOW_KEYS = ("from", "to", "v", "w")


def check_script(script, where: str) -> list[dict]:
    if not isinstance(script, list):
        raise ValueError(f"{where}: presenter script must be a list of windows, got {script!r}")
    for w in script:
        if isinstance(w, dict):
            refuse_unknown(w, WINDOW_KEYS, f"{where}: presenter window")
        if not isinstance(w, dict) or not {"from", "to"} <= set(w):
            raise ValueError(f"{where}: window {w!r} needs from, to and optionally v, w")
        if not 0 <= w["from"] < w["to"]:
            raise ValueError(f"{where}: window {w!r} needs 0 <= from < to")
    return script


def scripts(scenarios: str | Path, episodes: int) -> list[list[dict]]:
    """The script of every episode of the run, in the simulator's order (scenario-major)."""
    from sim.scenario import resolve
    p, one = resolve(scenarios)
    spec = [s for s in json.loads(p.read_text())["scenarios"] if one is None or s.get("name") == one]
    out = []
    for s in spec:
        sc = check_script(s.get("presenter", []), f"{p.name}: {s.get('name')}")
        out += [sc] * episodes
    return out


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-presenter", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--kind", default=None, help="robot kind (default: the robot name without digits)")
    p.add_argument("--scenarios", required=True, help="the simulator's scenario set (holds the scripts)")
    p.add_argument("--episodes", type=int, default=1, help="the simulator's episodes per scenario")
    args = p.parse_args(argv)
    kind = runtime.robot_kind(args)
    core = Presenter(kind)
    plan = scripts(args.scenarios, args.episodes)
    # It stands in for the action mapper (same role, same name), so stacks need no change.
    svc = runtime.Service("action_mapper", args, {"kind": kind, "mapper": "PioneerMapper+Presenter",
                                                  "scenarios": args.scenarios})
    out = svc.publisher("cmd")
    state = {"tick0": 0}

    def new_episode(d):
        # The script's windows count from the episode's first tick.
        core.reset()
        state["tick0"] = d["tick"]

    svc.on_episode(new_episode)

    def on_decision(d):
        ep = d["episode"]
        cmd = core.step(d, d["tick"] - state["tick0"], plan[ep] if 0 <= ep < len(plan) else [])
        out.put(cmd, d["stamp"], d["tick"], ep)

    svc.subscribe("decision", on_decision)
    return svc.run()


if __name__ == "__main__":
    from services.runtime import service_main
    service_main(main)  # exits without the interpreter's finalization: services/runtime.exit_process
