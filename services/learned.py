"""The learned controller: a net trained from demonstrations, as a drop-in for the defined one.

It takes the same observation sample and gives the same decision (forward, turn). The
model's input field names ("target.x", ...) must all exist in the observation it is
wired to and its outputs must be exactly the decision fields; anything else is refused
at load with a message naming the fields, before the service announces itself.

A model may carry an `input_envelope` (`robograft envelope`): per input field the range of
values the controller saw on its own robot (`ranges`: {"target.time": [lo, hi], ...}), and
each such input is held inside it before the net. A net answers anywhere, but only where its
demonstrations went does its answer copy the demonstrator's: on a new body, a memory input
such as "seconds since the target was seen" runs far beyond anything the source robot showed
(docs/migrations.md), and the net then extrapolates. The envelope is data of the model file,
checked at load like its fields (a range on a field the net does not read, a reversed or
non-finite range, is refused naming it).

What happens to an object whose memory input (`<object>.time`) runs past its range is the
envelope's `beyond`: "hold" (the default, and every envelope made before it was a choice) holds
it at the bound with everything else the object shows, so a ball out of view for 27 s on a slow
body reads as a ball seen 4.3 s ago, with its last size, for ever; "forget" presents such an
object as gone: its time at the bound and its size 0, so the net's memory of it lets go at the
same point on every body, whatever the body's own time out of view.
"""
from __future__ import annotations

from pathlib import Path

import math

import numpy as np

from bus_schema import obs_field_names
from learning.policy import FieldMismatch, load_policy

DECISION_FIELDS = ["forward", "turn"]
BEYOND = ("hold", "forget")


def resolve_model(stem: str | Path, what: str = "model", make_with: str = "`robograft lfd`") -> Path:
    """The path stem of a .pt/.json model pair, or a FileNotFoundError saying how to make one."""
    p = Path(stem)
    if p.suffix in (".pt", ".json"):
        p = p.with_suffix("")
    if not p.with_suffix(".json").exists() or not p.with_suffix(".pt").exists():
        raise FileNotFoundError(f"no {what} {str(stem)!r}: expected {p}.pt and {p}.json (make one with {make_with})")
    return p


def model_exists(stem: str | Path) -> bool:
    """Whether `stem` names a whole .pt/.json model pair (what resolve_model accepts)."""
    try:
        resolve_model(stem)
    except FileNotFoundError:
        return False
    return True


class LearnedController:
    def __init__(self, stem: str | Path, obs_kind: str = "pioneer"):
        self.stem = resolve_model(stem)
        self.policy = load_policy(self.stem, expect_outputs=DECISION_FIELDS)
        available = obs_field_names(obs_kind)
        missing = [f for f in self.policy.input_fields if f not in available]
        if missing:
            raise FieldMismatch(f"model {self.stem} expects input fields {list(self.policy.input_fields)} but a "
                                f"{obs_kind} observation provides {available}: missing {missing}")
        self.fields = list(self.policy.input_fields)
        self._x = np.zeros(len(self.fields))
        self.envelope = parse_envelope(self.policy.meta.get("input_envelope"), self.fields, str(self.stem))
        self._lo = np.array([self.envelope.get(f, (-math.inf, math.inf))[0] for f in self.fields])
        self._hi = np.array([self.envelope.get(f, (-math.inf, math.inf))[1] for f in self.fields])
        self.beyond = parse_beyond(self.policy.meta.get("input_envelope"), str(self.stem))
        # forget: (index of an object's time input, index of its size input) for each object
        # whose time has a range and whose size the net reads
        self._forget = []
        if self.beyond == "forget":
            for f in self.envelope:
                obj, _, name = f.partition(".")
                if name == "time" and f"{obj}.size" in self.fields:
                    self._forget.append((self.fields.index(f), self.fields.index(f"{obj}.size")))
        self.reset_clamps()

    def reset(self) -> None:
        self.policy.reset()

    def reset_clamps(self) -> None:
        """What the envelope did since: ticks seen, and per field the ticks it held the input."""
        self.ticks, self.clamped = 0, {f: 0 for f in self.envelope}
        self._clamped = np.zeros(len(self.fields), dtype=np.int64)

    def clamp_counts(self) -> dict:
        return {"ticks": self.ticks, **{f: int(self._clamped[self.fields.index(f)]) for f in self.envelope}}

    def step(self, obs: dict) -> dict:
        x = self._x
        for i, f in enumerate(self.fields):
            obj, _, name = f.partition(".")
            x[i] = obs[obj][name]
        self.ticks += 1
        if self.envelope:
            self._clamped += (x < self._lo) | (x > self._hi)
            for it, isz in self._forget:
                if x[it] > self._hi[it]:
                    x[isz] = 0.0
            np.clip(x, self._lo, self._hi, out=x)
        y = self.policy.step(x)
        return {"forward": float(y[0]), "turn": float(y[1])}


def parse_beyond(env, model: str) -> str:
    """A model's `input_envelope.beyond`: "hold" when absent; anything else but BEYOND is refused."""
    b = env.get("beyond", "hold") if isinstance(env, dict) else "hold"
    if b not in BEYOND:
        raise ValueError(f"model {model}: input_envelope beyond must be one of {', '.join(BEYOND)}, not {b!r}")
    return b


def parse_envelope(env, fields: list[str], model: str) -> dict[str, tuple[float, float]]:
    """A model's `input_envelope` -> {field: (lo, hi)}; {} when it has none. Refuses, naming
    the field, a range on a field the model does not read, or one not of two finite numbers
    lo <= hi."""
    if env is None:
        return {}
    ranges = env.get("ranges") if isinstance(env, dict) else None
    if not isinstance(ranges, dict):
        raise ValueError(f"model {model}: input_envelope must be a map with 'ranges' ({{field: [lo, hi]}}), "
                         f"not {type(env).__name__}")
    out = {}
    for f, r in ranges.items():
        if f not in fields:
            raise FieldMismatch(f"model {model}: input_envelope has a range for {f!r}, which the model does not "
                                f"read (its inputs: {fields})")
        ok = (isinstance(r, (list, tuple)) and len(r) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in r))
        if not ok or r[0] > r[1]:
            raise ValueError(f"model {model}: input_envelope range of {f!r} must be [lo, hi], two finite numbers "
                             f"with lo <= hi; got {r!r}")
        out[f] = (float(r[0]), float(r[1]))
    return out
