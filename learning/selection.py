"""The rules that choose a model from what the candidates did on validation episodes.

Each is a pure function of numbers (success rates, errors, inputs seen), so that a test can
hand it rates whose right answer is known, ties included (tests/test_choices.py). The
procedures that call them (experiments/ch3/lfd.py, select.py, adapt.py, migrate.py, envelope.py)
only gather the numbers and write down what was chosen.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np


def _checked(values: Mapping, what: str) -> None:
    if not values:
        raise ValueError(f"no {what} to choose from")
    bad = {k: v for k, v in values.items()
           if v is None or isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)}
    if bad:
        raise ValueError(f"{what} must be finite numbers; got {bad}")


def highest_rate(rates: Mapping) -> object:
    """The candidate with the highest success rate; ties: the first in `rates`' order (the
    order the candidates were listed in), so a re-run with the same rates chooses the same."""
    _checked(rates, "success rates")
    best = None
    for k, r in rates.items():
        if best is None or r > rates[best]:
            best = k
    return best


def best_controller_stage(stages: Sequence[Mapping]) -> int:
    """Index of the combined controller (plain or after DAgger, any seed) that ships as
    controller-best: the highest validation rate; ties: fewer DAgger iterations (less
    training on its own mistakes to explain), then the lower seed, then the first listed.
    Each stage is {"rate", "iter", "seed"}."""
    if not stages:
        raise ValueError("no controller stages to choose from")
    _checked({i: s["rate"] for i, s in enumerate(stages)}, "success rates")
    best = 0
    for i, s in enumerate(stages):
        b = stages[best]
        if (s["rate"], -s["iter"], -s["seed"]) > (b["rate"], -b["iter"], -b["seed"]):
            best = i
    return best


def lowest_error_size(errors: Mapping[int, float]) -> int:
    """The net size with the lowest test error (table 4.1's choice of adapter net); ties: the
    smaller net."""
    _checked(errors, "test errors")
    return min(errors, key=lambda h: (errors[h], h))


def best_mapper_size(rates: Mapping, errors: Mapping) -> object:
    """Within one mapper method, the size whose mapper carries the controllers best in closed
    loop; ties: the lower error on the exploration's held-out transitions (None counts as 0),
    then the first listed."""
    _checked(rates, "success rates")
    best = None
    for h, r in rates.items():
        key = (r, -(errors.get(h) or 0.0))
        if best is None or key > (rates[best], -(errors.get(best) or 0.0)):
            best = h
    return best


PREFERRED_METHOD = "effect"
"""the thesis's own mapper (5.3.4): it takes a tie between methods"""


def best_mapper_method(rates: Mapping[str, float], preferred: str = PREFERRED_METHOD) -> str:
    """The mapper method whose best size has the highest mean validation rate; ties: the
    `preferred` method if it is among them, else the first listed."""
    _checked(rates, "success rates")
    top = max(rates.values())
    tied = [m for m, r in rates.items() if r == top]
    return preferred if preferred in tied else tied[0]


def choose_mapper(validated: Mapping[str, Mapping], rates: Mapping[str, float]) -> tuple[dict, str]:
    """Chapter 5's choice of mapper. `validated`: {method: {size: held-out error or None}}, the
    sizes run in closed loop; `rates`: {"<method>-<size>": mean validation rate}. Returns each
    method's size (`best_mapper_size`) and the method of them all (`best_mapper_method`)."""
    if not validated or not all(validated.values()):
        raise ValueError(f"every method needs a validated size to choose from; got {dict(validated)}")
    sizes = {m: best_mapper_size({h: rates[f"{m}-{h}"] for h in hs}, hs) for m, hs in validated.items()}
    return sizes, best_mapper_method({m: rates[f"{m}-{sizes[m]}"] for m in sizes})


def mapper_ships(learned_rate: float, modelled_rate: float) -> bool:
    """Whether the best learned mapper becomes the default (models/mapper-best): when it
    carries the controllers at least as well as the modelled mapper (ties: the learned one)."""
    _checked({"learned": learned_rate, "modelled": modelled_rate}, "success rates")
    return learned_rate >= modelled_rate


def envelope_ranges(seen, quantile: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Per column of `seen` (ticks x input fields), the range an enveloped controller holds
    that input in: the `1 - quantile` and `quantile` quantiles of what its own robot fed it
    (1.0: the minimum and the maximum)."""
    X = np.asarray(seen, dtype=float)
    if X.ndim != 2 or len(X) == 0:
        raise ValueError(f"an envelope needs inputs of at least one tick (ticks x fields); got shape {X.shape}")
    if not np.isfinite(X).all():
        raise ValueError("an envelope is measured on finite inputs; these hold NaN or infinity")
    if not (0.5 < quantile <= 1.0):
        raise ValueError(f"quantile must be in (0.5, 1], not {quantile!r}")
    return np.quantile(X, 1.0 - quantile, axis=0), np.quantile(X, quantile, axis=0)
