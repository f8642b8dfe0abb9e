"""Explorer: random exploration of a robot's actions (thesis 5.3.3), in place of controller + mapper.

Cycles of four phases of `hold_s` each: a Gaussian command (mean 0, unit variance), stop,
the opposite command, stop. On a differential body (the Pioneer) the command is drawn in
controller-output space (forward, turn) and published as a `decision`, so that its own action
mapper (the original conversion) turns it into (v, w); on a body with normalised commands (the
Nao, omni) it is drawn directly in its API's space (its body file's fields), clipped to [-1, 1],
and published as the `cmd`.

The command of tick k is published on the observation of tick k (the Nao's adapted one), so a
lockstep simulator waits for it, and every recorded observation has its action beside it.
Randomness comes only from the seed and the header's episode number: one exploration run
is reproducible sample for sample.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

PHASES = ("command", "stop", "opposite", "stop")


@dataclass(frozen=True)
class ExplorerConfig:
    hold_s: float = 4.0
    """seconds each phase lasts (thesis: 4 s command, 4 s stop, 4 s opposite, 4 s stop)"""
    dt: float = 0.1
    """the simulator's tick (s)"""
    clip_sd: float = 3.0
    """a controller-output draw is cut at this many standard deviations (the decision's range is +/-10)"""
    seed: int = 5


class Explorer:
    """Pure core: reset(episode) then step(tick) -> the action of that tick of the episode."""

    def __init__(self, kind, cfg: ExplorerConfig = ExplorerConfig()):
        """`kind`: a declared body (name, body file or Body). A differential body explores in
        controller-output space through its fixed conversion (the thesis's Pioneer); a body
        with normalised commands explores its own API."""
        from sim.bodies import BodyError, load_body
        try:
            body = load_body(kind)
        except BodyError as e:
            raise ValueError(f"no exploration for robot kind {kind!r}: {e}") from None
        self.kind, self.cfg = body.name, cfg
        self.in_decisions = body.model == "differential"
        self.dims = ("forward", "turn") if self.in_decisions else body.command_fields
        self.wire = body.cmd_format
        self.hold = max(1, round(cfg.hold_s / cfg.dt))
        self.reset(0)

    @property
    def topic(self) -> str:
        """Where its actions go: decisions to the body's mapper, or API commands to the body."""
        return "decision" if self.in_decisions else "cmd"

    def reset(self, episode: int) -> None:
        self.rng = np.random.default_rng([self.cfg.seed, 0 if self.in_decisions else 1, int(episode)])
        self.cycle, self.vector = -1, None

    def phase(self, tick: int) -> str:
        return PHASES[(tick // self.hold) % 4]

    def step(self, tick: int) -> dict:
        cycle = tick // (4 * self.hold)
        while self.cycle < cycle:  # one draw per cycle, in cycle order, whatever ticks were skipped
            v = self.rng.standard_normal(len(self.dims))
            lim = self.cfg.clip_sd if self.in_decisions else 1.0
            self.vector, self.cycle = np.clip(v, -lim, lim), self.cycle + 1
        sign = {"command": 1.0, "opposite": -1.0}.get(self.phase(tick), 0.0)
        out = {d: float(sign * x) + 0.0 for d, x in zip(self.dims, self.vector)}
        return out if self.in_decisions else {"kind": self.wire, **out}


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-explorer", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--kind", default=None, help="robot kind (default: the robot name without digits)")
    p.add_argument("--input", default=None,
                   help="observation topic that clocks the exploration (default: obs on the Pioneer, "
                        "obs_as/pioneer on the Nao: its adapted observation)")
    p.add_argument("--hold-s", type=float, default=ExplorerConfig.hold_s, help="seconds per phase")
    p.add_argument("--seed", type=int, default=ExplorerConfig.seed, help="exploration seed")
    args = p.parse_args(argv)
    kind = runtime.robot_kind(args)
    core = Explorer(kind, ExplorerConfig(hold_s=args.hold_s, seed=args.seed))
    topic, _, obs_kind = (args.input or ("obs" if core.in_decisions else "obs_as/pioneer")).partition("/")
    svc = runtime.Service("explorer", args, {"kind": kind, "hold_s": args.hold_s, "seed": args.seed,
                                             "input": args.input})
    out = svc.publisher(core.topic)
    state = {"tick0": 0}

    def new_episode(d):
        # Header ticks count through the whole run; the phases count from the episode's start.
        core.reset(d["episode"])
        state["tick0"] = d["tick"]

    svc.on_episode(new_episode)

    def on_obs(d):
        a = core.step(max(0, d["tick"] - state["tick0"]))
        out.put(a, d["stamp"], d["tick"], d["episode"])
        if svc.rerun.on:
            svc.rerun.scalars(f"{svc.robot}/explore", {k: v for k, v in a.items() if k != "kind"})

    svc.subscribe(topic, on_obs, kind=obs_kind or None)
    return svc.run()


if __name__ == "__main__":
    from services.runtime import service_main
    service_main(main)  # exits without the interpreter's finalization: services/runtime.exit_process
