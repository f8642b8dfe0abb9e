"""Controller: the decision layer that migrates between robots (thesis 3.3.2).

Defined (hand-coded) behaviours, in the thesis's words:
  approach  keep the target in the middle of the image, taking up 35-50 % of it: turn
            towards it; forward when smaller than 35 %, slowly back when larger than 50 %.
  avoid     turn away from the obstacle, faster the larger it is (with the square of its
            size) and the nearer to the image centre; the direction flips at the middle line.
  combined  the sum of both outputs (thesis 3.3, "Combining behaviours").
Memory extension: the target is held 30 s after it was last seen; the obstacle 5 s while
its turning decays x0.95 every 100 ms; after that a behaviour outputs zeros. The memory
lives in the observation (`time` since last seen), so the controller is a pure function
of the observation — which is also what makes it learnable by a feed-forward net.

Decision units: forward in [-1, 1] (1 = approach speed), turn in [-1, 1] (positive = left).
A learned controller (`--policy models/NAME`) takes the same observation and gives the
same decision.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

BEHAVIOURS = ("approach", "avoid", "combined")
DECISION_FIELDS = ("forward", "turn")


@dataclass(frozen=True)
class ControllerConfig:
    behaviour: str = "combined"
    band: tuple = (0.35, 0.50)
    forward_far: float = 1.0  # ~0.3 m/s through the Pioneer's original conversion
    forward_near: float = -0.2  # ~0.06 m/s backwards
    approach_turn_gain: float = 1.0
    avoid_gain: float = 4.0
    avoid_ref_size: float = 0.004  # obstacle size at which the squared-size term saturates
    target_memory_s: float = 30.0
    obstacle_memory_s: float = 5.0
    obstacle_decay: float = 0.95  # per 100 ms
    object_key: str = "target"  # which object approach uses
    obstacle_key: str = "obstacle"


def approach(o: dict, cfg: ControllerConfig) -> tuple[float, float]:
    if not o["visible"] and o["time"] >= cfg.target_memory_s:
        return 0.0, 0.0
    size = o["size"]
    if size < cfg.band[0]:
        fwd = cfg.forward_far
    elif size > cfg.band[1]:
        fwd = cfg.forward_near
    else:
        fwd = 0.0
    return fwd, -cfg.approach_turn_gain * o["x"]


def avoid(o: dict, cfg: ControllerConfig) -> tuple[float, float]:
    if not o["visible"]:
        if o["time"] >= cfg.obstacle_memory_s:
            return 0.0, 0.0
        decay = cfg.obstacle_decay ** (o["time"] / 0.1)
    else:
        decay = 1.0
    x = o["x"]
    side = 1.0 if x >= 0 else -1.0  # obstacle right (x > 0) -> turn left (positive)
    strength = min(1.0, (o["size"] / cfg.avoid_ref_size) ** 2)
    return 0.0, decay * side * cfg.avoid_gain * (1.0 - abs(x)) * strength


class DefinedController:
    """Pure core: observation (Pioneer format) -> decision."""

    input_fields = None  # takes the observation map itself

    def __init__(self, cfg: ControllerConfig = ControllerConfig()):
        if cfg.behaviour not in BEHAVIOURS:
            raise ValueError(f"unknown behaviour {cfg.behaviour!r}; known: {', '.join(BEHAVIOURS)}")
        self.cfg = cfg

    def reset(self) -> None:
        pass

    def step(self, obs: dict) -> dict:
        cfg = self.cfg
        fwd = turn = 0.0
        if cfg.behaviour in ("approach", "combined"):
            f, t = approach(obs[cfg.object_key], cfg)
            fwd, turn = fwd + f, turn + t
        if cfg.behaviour in ("avoid", "combined"):
            f, t = avoid(obs[cfg.obstacle_key], cfg)
            fwd, turn = fwd + f, turn + t
        return {"forward": fwd, "turn": turn}


def make_controller(spec: str = "defined", behaviour: str = "combined", obs_kind: str = "pioneer"):
    """'defined' or a model path stem ('models/NAME') -> a core with reset() and step(obs)."""
    if spec == "defined":
        return DefinedController(ControllerConfig(behaviour=behaviour))
    from services.learned import LearnedController
    return LearnedController(spec, obs_kind=obs_kind)


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-controller", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--behaviour", choices=BEHAVIOURS, default=ControllerConfig.behaviour,
                   help="the defined controller's behaviour (thesis 3.3.2)")
    p.add_argument("--policy", default="defined", help="'defined' or models/NAME (a learned controller)")
    p.add_argument("--input", default="obs", help="observation topic: 'obs' or 'obs_as/pioneer' (adapted)")
    p.add_argument("--stale-s", type=float, default=0.5,
                   help="wall seconds without a new observation after which the decision goes to zero (realtime)")
    p.add_argument("--sim-mode", choices=("lockstep", "realtime"), default="realtime",
                   help="lockstep: no wall-clock staleness (the simulator waits for every tick)")
    args = p.parse_args(argv)
    topic, _, kind = args.input.partition("/")
    try:
        core = make_controller(args.policy, args.behaviour)
    except (OSError, ValueError) as e:
        # Refused before announcing: a swap to this instance fails and the old one stays.
        print(f"controller: cannot use policy {args.policy!r}: {e}", file=sys.stderr)
        return 1
    svc = runtime.Service("controller", args, {"behaviour": args.behaviour, "policy": args.policy, "input": args.input})
    svc.model = None if args.policy == "defined" else args.policy
    out = svc.publisher("decision")
    svc.on_episode(lambda d: core.reset())
    state = {"last_wall": None, "last": None}

    def on_obs(d):
        dec = core.step(d)
        out.put(dec, d["stamp"], d["tick"], d["episode"])
        state["last_wall"], state["last"] = time.monotonic(), d
        if svc.rerun.on:
            svc.rerun.scalars(f"{svc.robot}/decision", dec)

    def watchdog():
        # A stale observation must not keep the robot acting: decide zero once, then wait.
        if state["last_wall"] is not None and time.monotonic() - state["last_wall"] > args.stale_s:
            d = state["last"]
            out.put({"forward": 0.0, "turn": 0.0}, d["stamp"], d["tick"], d["episode"])
            state["last_wall"] = None
            runtime.log.warning("observation stale for %.2f s: decision set to zero", args.stale_s)

    svc.subscribe(topic, on_obs, kind=kind or None)
    if args.sim_mode == "realtime" and args.stale_s > 0:
        svc.every(args.stale_s / 2, watchdog)
    return svc.run()


if __name__ == "__main__":
    from services.runtime import service_main
    service_main(main)  # exits without the interpreter's finalization: services/runtime.exit_process
