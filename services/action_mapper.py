"""Action mapper: the interpretation layer, decision (forward, turn) -> robot API command.

On the Pioneer this is the fixed 'original conversion' (v = 0.3 m/s x forward,
w = 0.6 rad/s x turn); on the Nao it is learned from exploration (thesis chapter 5) or,
as the modelled baseline, the hand-written forward -> forward, turn -> turn.

A learned mapper (`models/mapper-NAME`, saved by `learning.policy.save_policy`) is a
feedforward net (ffnn, mffnn, or a composite of them) whose inputs are exactly
["decision.forward", "decision.turn"] and whose outputs are exactly the body's command fields
(the Nao API ["forward", "strafe", "turn"]; any declared body with normalised commands, such
as omni, by its body file's `api`). Anything else is refused at load, with a message naming
the fields, before the service announces itself: a swap to it fails and the old mapper
stays active. A mapper whose metadata names the body it was learned for (`mapper.target`,
written by `robograft migrate`) is refused on another body. Its outputs are clipped to the
API's [-1, 1]; a non-finite output makes the robot stop (all zero) rather than act on it.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# The wiring of a learned Nao mapper: the decision sample's fields in, the Nao API out.
MAPPER_INPUTS = ["decision.forward", "decision.turn"]
NAO_API = ["forward", "strafe", "turn"]
FEEDFORWARD = ("ffnn", "mffnn", "linear")


@dataclass(frozen=True)
class PioneerConversion:
    v_per_forward: float = 0.30  # m/s: approach speed (thesis 3.3.2: about 0.3 m/s)
    w_per_turn: float = 0.60  # rad/s
    max_v: float = 0.75
    max_w: float = 2.0


class PioneerMapper:
    kind = "pioneer"

    def __init__(self, cfg: PioneerConversion = PioneerConversion()):
        self.cfg = cfg

    def reset(self) -> None:
        pass

    def step(self, decision: dict) -> dict:
        c = self.cfg
        v = max(-c.max_v, min(c.max_v, c.v_per_forward * decision["forward"]))
        w = max(-c.max_w, min(c.max_w, c.w_per_turn * decision["turn"]))
        return {"kind": "pioneer", "v": v, "w": w}


class NaoModelledMapper:
    """The hand-written baseline: forward -> forward, turn -> turn, no strafe."""
    kind = "nao"

    def reset(self) -> None:
        pass

    def step(self, decision: dict) -> dict:
        clip = lambda a: max(-1.0, min(1.0, float(a)))  # noqa: E731
        return {"kind": "nao", "forward": clip(decision["forward"]), "strafe": 0.0, "turn": clip(decision["turn"])}


class LearnedMapper:
    """A net learned from exploration: decision (forward, turn) -> the body's normalised API
    command (its command fields, in order), each clipped to [-1, 1]; a non-finite output is a
    stop, counted in `stops`. `body`: a declared body with normalised commands (name, body
    file or Body; default the Nao)."""

    def __init__(self, stem: str | Path, body="nao"):
        from learning.policy import load_policy
        from services.learned import resolve_model
        from sim.bodies import load_body
        body = load_body(body)
        if body.cmd_format != "nao":
            raise ValueError(f"a learned action mapper drives normalised commands (forward, strafe, turn); the "
                             f"{body.name}'s are {', '.join(body.command_fields)}: its mapper is its fixed conversion")
        self.body, self.kind, self.fields = body.name, body.cmd_format, list(body.command_fields)
        self.stem = resolve_model(stem, "action mapper model", "`robograft migrate`, thesis chapter 5")
        self.policy = load_policy(self.stem, expect_inputs=MAPPER_INPUTS, expect_outputs=self.fields)
        families = [p.family for p in getattr(self.policy, "parts", [self.policy])]
        if any(f not in FEEDFORWARD for f in families):
            # One decision -> one command: a recurrent net's state would make a mapper
            # swapped in mid-episode answer differently from the one it replaces.
            raise ValueError(f"action mapper model {self.stem} is a {self.policy.family} net "
                             f"(parts: {families}); a mapper is feedforward: {', '.join(FEEDFORWARD)} "
                             "or a composite of them")
        info = self.policy.meta.get("mapper")
        self.info = dict(info) if isinstance(info, dict) else {}
        learned_for = self.info.get("target")
        if learned_for is not None and learned_for != body.name:
            # Same field names, other speeds: a mapper learned for one body misdrives another.
            raise ValueError(f"action mapper model {self.stem} was learned for the {learned_for} "
                             f"(its json's mapper.target); this body is the {body.name}")
        self.method = self.info.get("method")
        self._x = np.zeros(len(MAPPER_INPUTS))
        self.stops = 0

    def reset(self) -> None:
        self.policy.reset()

    def step(self, decision: dict) -> dict:
        x = self._x
        x[0], x[1] = decision["forward"], decision["turn"]
        out = [float(v) for v in self.policy.step(x)]
        if not all(math.isfinite(v) for v in out):
            self.stops += 1
            return {"kind": self.kind, **{f: 0.0 for f in self.fields}}
        return {"kind": self.kind, **{f: _clip(v) for f, v in zip(self.fields, out)}}


class NaoLearnedMapper(LearnedMapper):
    """The Nao's learned mapper (thesis chapter 5): LearnedMapper on the Nao's declaration."""

    def __init__(self, stem: str | Path):
        super().__init__(stem, "nao")


def _clip(v: float) -> float:
    return -1.0 if v < -1.0 else 1.0 if v > 1.0 else v


class SpeedMatchedMapper:
    """The expert-modelled mapper of a declared body with normalised forward/strafe/turn commands,
    derived from two declarations: the speeds the Pioneer's own conversion would drive at
    (PioneerConversion), as fractions of this body's top speeds; no strafe."""

    def __init__(self, body, conv: PioneerConversion = PioneerConversion()):
        cfg = body.config
        self.kind = body.name
        self.wire = body.cmd_format
        self.per_forward = conv.v_per_forward / cfg.max_forward
        self.per_turn = conv.w_per_turn / cfg.max_turn

    def reset(self) -> None:
        pass

    def step(self, decision: dict) -> dict:
        return {"kind": self.wire, "forward": _clip(self.per_forward * float(decision["forward"])), "strafe": 0.0,
                "turn": _clip(self.per_turn * float(decision["turn"]))}


class ViaMapper:
    """Hand-modelled, the last link of a chained migration: body C's normalised command -> body
    B's, at the same speeds. Each field's fraction of C's top speed that way (forward, or the
    backward speed of a body that declares one) becomes a fraction of B's, clipped to [-1, 1];
    both bodies' speeds come from their declarations."""

    AXES = (("forward", "max_forward", "max_backward"), ("strafe", "max_strafe", None), ("turn", "max_turn", None))

    def __init__(self, via, target):
        from sim.bodies import load_body
        self.via, self.target = load_body(via), load_body(target)
        for b in (self.via, self.target):
            if b.cmd_format != "nao" or set(b.command_fields) != {a for a, _, _ in self.AXES}:
                raise ValueError(f"a chained mapper maps normalised forward/strafe/turn commands; the {b.name}'s "
                                 f"are {', '.join(b.command_fields)}")
        self.kind = self.target.cmd_format
        self.scale = {}
        c, t = self.via.config, self.target.config
        for axis, top, back in self.AXES:
            ahead = getattr(c, top) / getattr(t, top)
            behind = getattr(c, back, getattr(c, top)) / getattr(t, back, getattr(t, top)) if back else ahead
            self.scale[axis] = (ahead, behind)

    def reset(self) -> None:
        pass

    def step(self, cmd: dict) -> dict:
        out = {"kind": self.kind}
        for axis, (ahead, behind) in self.scale.items():
            v = float(cmd[axis])
            out[axis] = _clip(v * (ahead if v >= 0 else behind))
        return out


class ChainedMapper:
    """Mappers in series (a chained migration): C's own mapper from the decision, then
    ViaMapper from C's command to B's."""

    def __init__(self, *links):
        self.links = links

    def reset(self) -> None:
        for m in self.links:
            m.reset()

    def step(self, decision: dict) -> dict:
        for m in self.links:
            decision = m.step(decision)
        return decision


MAPPERS = {"pioneer": PioneerMapper, "nao": NaoModelledMapper}


def make_mapper(kind: str, model: str | Path | None = None):
    """The action mapper of robot `kind`: None or 'modelled' for today's (the Pioneer's fixed
    conversion, the Nao's modelled baseline, another declared body's speed-matched conversion),
    else a learned models/mapper-NAME on a body with normalised commands (the Nao's, or
    another's as `robograft migrate --to BODY` writes it)."""
    from sim.bodies import Body
    if isinstance(kind, Body):
        body, kind = kind, kind.name
    else:
        body = None
    if kind not in MAPPERS:
        from sim.bodies import BodyError, known_bodies, load_body
        try:
            body = body or load_body(kind)
        except BodyError:
            raise ValueError(f"no action mapper for robot kind {kind!r}; known: {', '.join(known_bodies())}") from None
        if body.model == "differential":  # the Pioneer's conversion, within this body's limits
            if model not in (None, "modelled"):
                raise ValueError(f"the {body.name}'s action mapper is its fixed conversion, derived from its "
                                 f"declaration: it takes no model (got {str(model)!r})")
            return PioneerMapper(PioneerConversion(max_v=body.config.max_v, max_w=body.config.max_w))
        if model not in (None, "modelled"):
            return LearnedMapper(model, body)
        return SpeedMatchedMapper(body)
    if model is None or str(model) == "modelled":
        return MAPPERS[kind]()
    if kind != "nao":
        raise ValueError(f"the {kind}'s action mapper is its fixed original conversion: it takes no model "
                         f"(got {str(model)!r}); learned mappers drive normalised commands (the Nao's, omni's)")
    return NaoLearnedMapper(model)


def _takes_model(kind) -> bool:
    """Whether robot `kind`'s mapper can be a learned one: a body with normalised commands."""
    from sim.bodies import BodyError, load_body
    try:
        return load_body(kind).cmd_format == "nao"
    except BodyError:
        return False  # make_mapper names what is wrong with the kind


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-action-mapper", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--kind", default=None, help="robot kind (default: the robot name without digits)")
    p.add_argument("--model", default=None,
                   help="a body with normalised commands (nao, omni): 'modelled' (the default) or models/mapper-NAME "
                        "(learned)")
    args = p.parse_args(argv)
    kind = runtime.robot_kind(args)
    if args.model is not None and not _takes_model(kind):
        p.error(f"--model {args.model!r}: the {kind}'s action mapper is its fixed original conversion and "
                "takes no model (learned mappers drive normalised commands: the Nao's, omni's)")
    try:
        core = make_mapper(kind, args.model)
    except (OSError, ValueError) as e:
        # Refused before announcing: a swap to this instance fails and the old one stays.
        print(f"action_mapper: cannot use model {args.model!r}: {e}", file=sys.stderr)
        return 1
    learned = isinstance(core, LearnedMapper)
    config = {"kind": kind, "mapper": type(core).__name__, "model": args.model or "modelled",
              "input": "decision", "output": "cmd"}
    if learned:
        config["method"] = core.method  # how it was learned (its json's "mapper" entry)
    svc = runtime.Service("action_mapper", args, config)
    svc.model = str(args.model) if learned else None
    out = svc.publisher("cmd")
    svc.on_episode(lambda d: core.reset())
    state = {"stops": 0}

    def on_decision(d):
        cmd = core.step(d)
        if learned and core.stops != state["stops"]:
            state["stops"] = core.stops
            msg = (f"non-finite output of {core.stem} for decision ({d['forward']}, {d['turn']}) at tick "
                   f"{d['tick']}: the robot stops instead ({core.stops} so far)")
            svc.note_error(msg)
            runtime.log.warning(msg)
        out.put(cmd, d["stamp"], d["tick"], d["episode"])
        if svc.rerun.on:
            svc.rerun.scalars(f"{svc.robot}/cmd", {k: v for k, v in cmd.items() if k != "kind"})

    svc.subscribe("decision", on_decision)
    return svc.run()


if __name__ == "__main__":
    from services.runtime import service_main
    service_main(main)  # exits without the interpreter's finalization: services/runtime.exit_process
