"""The data of the simulator's events on rg/<robot>/events: the ones that steer a run (its
results, its end, the benchmarks' counts), declared as msgspec Structs.

Every event's envelope is `samples.Event` (a map of scalars, checked as it is decoded). The
launcher believes `episode_start`, `episode_end`, `run_end` and `cmd_timeout` from the run's
active simulator only, and only with data of the shape below: `event_data_problem` says
why a map is not one. Unknown fields are ignored, as everywhere on the wire.
"""
from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from msgspec import Meta, Struct

OUTCOMES = ("success", "crash", "lost", "timeout")

Nat = Annotated[int, Meta(ge=0)]
Name = Annotated[str, Meta(min_length=1, max_length=256)]
Elapsed = Annotated[float, Meta(ge=0.0, le=1.7976931348623157e308)]  # NaN and +inf fail a bound
Outcome = Literal[OUTCOMES]


class EpisodeStart(Struct, kw_only=True):
    scenario: Name
    index: Nat
    seed: int
    episode: Nat


class EpisodeEnd(EpisodeStart, kw_only=True):
    outcome: Outcome
    time_s: Elapsed
    ticks: Nat
    crash_with: str | None = None
    # optional: a simulator from before them sends neither
    cmd_timeouts: Nat = 0
    holds: Nat = 0


class RunEnd(Struct, kw_only=True):
    episodes: Nat


class CmdTimeout(Struct, kw_only=True):
    tick: Nat


SIMULATOR_EVENTS = {"episode_start": EpisodeStart, "episode_end": EpisodeEnd, "run_end": RunEnd,
                    "cmd_timeout": CmdTimeout}

# How a problem with a field of each type is put: "expected <this>" (None: "is not a string").
_EXPECTED = {int: "int", Nat: "int >= 0", Name: "string", Elapsed: "seconds >= 0",
             Outcome: f"one of {', '.join(OUTCOMES)}", str | None: None}


def event_data_problem(name: str, data) -> str | None:
    """Why `data` is not what a simulator's `name` event carries; None if it is (or `name` is
    no simulator event). The first field at fault in the Struct's order is named."""
    cls = SIMULATOR_EVENTS.get(name)
    if cls is None:
        return None
    if not isinstance(data, dict):
        return f"data is {type(data).__name__}, not a map"
    try:
        msgspec.convert(data, cls, strict=True)
        return None
    except msgspec.ValidationError:
        pass
    for f in msgspec.structs.fields(cls):
        if f.name not in data:
            if f.required:
                return f"data has no {f.name!r}"
            continue
        v = data[f.name]
        try:
            msgspec.convert(v, f.type, strict=True)
        except msgspec.ValidationError:
            expected = _EXPECTED[f.type]
            if expected is None:
                return f"data {f.name!r} is not a string"
            return f"data {f.name!r} = {str(v)[:40]!r}, expected {expected}"
    return None  # every field is right; the map's fault is elsewhere (a key that is no string), not ours to judge
