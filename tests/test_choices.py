"""The selection rules (learning/selection.py) on made-up rates whose right answer is known,
ties included: the controller (robograft lfd, select), the adapter (adapt, select), the mapper
(migrate: size within a method, the method, whether it ships) and the envelope (envelope).
The procedures call these and nothing else to choose (checked below by name), so a rule
turned round (max -> min, a tie sent the other way) fails here in a second."""
from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from learning import selection as sel

pytestmark = pytest.mark.core
ROOT = Path(__file__).resolve().parent.parent


# ---- the controller and the adapter of `robograft select`: the highest rate, ties the first ----
@pytest.mark.parametrize("rates, want", [
    ({"a": 0.2, "b": 0.7, "c": 0.5}, "b"),
    ({"a": 0.9, "b": 0.7, "c": 0.5}, "a"),
    ({"a": 0.1, "b": 0.2, "c": 0.3}, "c"),
    ({"a": 0.5, "b": 0.7, "c": 0.7}, "b"),  # tie: the first listed
    ({"c": 0.7, "b": 0.7, "a": 0.5}, "c"),  # the same tie listed the other way round
    ({"only": 0.0}, "only"),
    ({"a": 0.0, "b": 0.0}, "a"),
])
def test_highest_rate(rates, want):
    assert sel.highest_rate(rates) == want


@pytest.mark.parametrize("bad", [{}, {"a": math.nan, "b": 0.5}, {"a": None}, {"a": True}])
def test_a_rate_that_is_no_number_is_refused_not_chosen_around(bad):
    with pytest.raises(ValueError, match="no success rates|finite numbers"):
        sel.highest_rate(bad)


# ---- controller-best of `robograft lfd`: rate, then fewer DAgger iterations, then lower seed --
def _st(rate, it, seed):
    return {"rate": rate, "iter": it, "seed": seed}


@pytest.mark.parametrize("stages, want", [
    ([_st(0.5, 0, 0), _st(0.8, 2, 1), _st(0.6, 1, 0)], 1),
    ([_st(0.8, 2, 0), _st(0.8, 0, 1)], 1),  # tie on rate: fewer iterations
    ([_st(0.8, 1, 2), _st(0.8, 1, 0), _st(0.8, 1, 1)], 1),  # and on iterations: the lower seed
    ([_st(0.8, 1, 0), _st(0.8, 1, 0)], 0),  # all equal: the first
    ([_st(0.1, 0, 0), _st(0.1, 0, 1), _st(0.2, 3, 5)], 2),  # a higher rate beats any tie-break
])
def test_best_controller_stage(stages, want):
    assert sel.best_controller_stage(stages) == want


# ---- adapter-best of `robograft adapt` (table 4.1): the lowest test MSE, ties the smaller net --
@pytest.mark.parametrize("errors, want", [
    ({5: 0.03, 7: 0.01, 10: 0.02}, 7),
    ({5: 0.01, 7: 0.02, 10: 0.03}, 5),
    ({10: 0.01, 5: 0.01, 7: 0.02}, 5),  # tie: the smaller net, whatever the order
    ({5: 0.2, 7: 0.2, 10: 0.1}, 10),
])
def test_lowest_error_size(errors, want):
    assert sel.lowest_error_size(errors) == want


# ---- chapter 5's mapper (experiments/migrate.py) ----------------------------------------------
@pytest.mark.parametrize("rates, errors, want", [
    ({"2": 0.25, "5": 0.75, "7": 0.5}, {"2": 0.1, "5": 0.3, "7": 0.2}, "5"),
    ({"2": 0.25, "5": 0.5, "7": 0.5}, {"2": 0.1, "5": 0.3, "7": 0.2}, "7"),  # tie: the lower held-out error
    ({"2": 0.5, "5": 0.5}, {"2": 0.2, "5": 0.2}, "2"),  # and then the first
    ({"2": 0.5, "5": 0.5}, {"2": None, "5": 0.1}, "2"),  # no error measured counts as 0
])
def test_best_mapper_size(rates, errors, want):
    assert sel.best_mapper_size(rates, errors) == want


@pytest.mark.parametrize("rates, want", [
    ({"model": 0.1, "euclid": 0.0, "product": 0.3, "effect": 0.2, "linear": 0.25}, "product"),
    ({"model": 0.0, "euclid": 0.0, "product": 0.0, "effect": 0.525, "linear": 0.25}, "effect"),
    ({"model": 0.4, "euclid": 0.4, "effect": 0.4, "linear": 0.1}, "effect"),  # tie: effect, the thesis's
    ({"model": 0.4, "euclid": 0.4, "effect": 0.3}, "model"),  # tie without effect: the first
    ({"model": 0.2, "reach": 0.775, "effect": 0.775}, "effect"),
    ({"model": 0.2, "reach": 0.776, "effect": 0.775}, "reach"),  # a hair above wins
])
def test_best_mapper_method(rates, want):
    assert sel.best_mapper_method(rates) == want


@pytest.mark.parametrize("learned, modelled, ships", [
    (0.5, 0.4, True), (0.4, 0.5, False), (0.45, 0.45, True),  # tie: the learned one ships
    (0.0, 0.0, True), (0.0, 0.025, False),
])
def test_mapper_ships(learned, modelled, ships):
    assert sel.mapper_ships(learned, modelled) is ships


# ---- the envelope (experiments/envelope.py): min/max, or quantiles, per input ------------------
def test_envelope_ranges_are_min_and_max_per_field():
    X = np.array([[0.0, 5.0], [3.0, -1.0], [1.0, 2.0], [2.0, 2.0]])
    lo, hi = sel.envelope_ranges(X)
    assert lo.tolist() == [0.0, -1.0] and hi.tolist() == [3.0, 5.0]


def test_envelope_ranges_by_quantile_leave_out_the_tails():
    X = np.arange(101, dtype=float)[:, None]  # 0 .. 100
    lo, hi = sel.envelope_ranges(X, 0.9)
    assert (lo[0], hi[0]) == pytest.approx((10.0, 90.0))
    lo, hi = sel.envelope_ranges(np.full((7, 2), 4.0), 0.95)  # every tick the same value: a point
    assert lo.tolist() == hi.tolist() == [4.0, 4.0]


@pytest.mark.parametrize("X, q, says", [
    (np.zeros((0, 2)), 1.0, "at least one tick"),
    (np.array([[0.0, math.nan]]), 1.0, "NaN"),
    (np.zeros((3, 2)), 0.5, "quantile"),
])
def test_envelope_ranges_refuse_what_bounds_nothing(X, q, says):
    with pytest.raises(ValueError, match=says):
        sel.envelope_ranges(X, q)


# ---- the procedures choose with these rules, not with a copy of them ----------------------------
@pytest.mark.parametrize("module, rules", [
    ("experiments/migrate.py", {"best_mapper_size", "best_mapper_method", "mapper_ships"}),
    ("experiments/select.py", {"highest_rate"}),
    ("experiments/lfd.py", {"best_controller_stage"}),
    ("experiments/adapt.py", {"lowest_error_size"}),
    ("experiments/envelope.py", {"envelope_ranges"}),
])
def test_each_procedure_calls_its_rule(module, rules):
    tree = ast.parse((ROOT / module).read_text())
    called = {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
    assert rules <= called, f"{module} does not call {sorted(rules - called)}"
