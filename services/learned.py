"""The learned controller: a net trained from demonstrations, as a drop-in for the defined one.

It takes the same observation sample and gives the same decision (forward, turn). The
model's input field names ("target.x", ...) must all exist in the observation it is
wired to and its outputs must be exactly the decision fields; anything else is refused
at load with a message naming the fields, before the service announces itself.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bus_schema import obs_field_names
from learning.policy import FieldMismatch, load_policy

DECISION_FIELDS = ["forward", "turn"]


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

    def reset(self) -> None:
        self.policy.reset()

    def step(self, obs: dict) -> dict:
        x = self._x
        for i, f in enumerate(self.fields):
            obj, _, name = f.partition(".")
            x[i] = obs[obj][name]
        y = self.policy.step(x)
        return {"forward": float(y[0]), "turn": float(y[1])}
