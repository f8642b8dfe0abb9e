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


# ---- chapter 5's mapper (experiments/ch5/migrate.py) ----------------------------------------------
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


def test_choose_mapper_takes_each_methods_best_size_then_the_best_method():
    validated = {"model": {"2": 0.1, "5": 0.05}, "effect": {"2": 0.3, "7": 0.2}, "reach": {"2": None, "3": None}}
    rates = {"model-2": 0.5, "model-5": 0.25, "effect-2": 0.5, "effect-7": 0.5, "reach-2": 0.25, "reach-3": 0.5,
             "modelled": 0.9}  # the modelled mapper's rate is no candidate's
    sizes, method = sel.choose_mapper(validated, rates)
    assert sizes == {"model": "2", "effect": "7", "reach": "3"}  # effect: a tie, the lower held-out error
    assert method == "effect"  # model and effect tie at 0.5: the thesis's effect
    rates["model-2"] = 0.75
    assert sel.choose_mapper(validated, rates) == ({"model": "2", "effect": "7", "reach": "3"}, "model")
    with pytest.raises(ValueError, match="validated size"):
        sel.choose_mapper({"model": {}}, rates)


@pytest.mark.parametrize("learned, modelled, ships", [
    (0.5, 0.4, True), (0.4, 0.5, False), (0.45, 0.45, True),  # tie: the learned one ships
    (0.0, 0.0, True), (0.0, 0.025, False),
])
def test_mapper_ships(learned, modelled, ships):
    assert sel.mapper_ships(learned, modelled) is ships


# ---- the envelope (experiments/beyond/envelope.py): min/max, or quantiles, per input ------------------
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
    ("experiments/ch5/migrate.py", {"choose_mapper", "mapper_ships"}),
    ("experiments/select.py", {"highest_rate"}),
    ("experiments/ch3/lfd.py", {"best_controller_stage"}),
    ("experiments/ch4/adapt.py", {"lowest_error_size"}),
    ("experiments/beyond/envelope.py", {"envelope_ranges"}),
])
def test_each_procedure_calls_its_rule(module, rules):
    tree = ast.parse((ROOT / module).read_text())
    called = {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
    assert rules <= called, f"{module} does not call {sorted(rules - called)}"


def test_select_ships_the_candidates_its_rule_chooses_from_the_rows(tmp_path, monkeypatch):
    """`robograft select` end to end on made-up validation rows: the controller and the adapter
    pair with the best rate (a tie: the first listed) are what it records as chosen, with the
    candidates' rates beside them. Nothing is run: the rows are the test's."""
    from experiments import select as sel_mod
    ctl = {"a": 0.3, "b": 0.8, "c": 0.8}
    pairs = {"adapter-t10-o5": 0.2, "adapter-t5-o5": 0.6, "adapter-t10-o10": 0.4}

    class Rows:
        def __init__(self, cache, cfg, progress):
            pass

        def get(self, row, which, desc):
            rate = {"val": lambda: ctl[Path(row.controller).name],
                    "val_adapter": lambda: pairs[Path(str(row.adapter)).name]}.get(which, lambda: 0.5)()
            return {"summary": {"rate": rate}}
    monkeypatch.setattr(sel_mod, "Rows", Rows)
    monkeypatch.setattr(sel_mod, "make_adapter", lambda models_dir, pair, out: str(out))
    monkeypatch.setattr(sel_mod, "same_weights", lambda a, b: False)
    cfg = sel_mod.SelectConfig(controllers=("models/a", "models/b", "models/c"), nao_identity=False, nao_geometric=False,
                               scenario_limit=1)
    R = sel_mod.run(cfg, models_dir=tmp_path / "models", out=tmp_path / "selection.json", cache=tmp_path / "cache",
                    progress=False, ship_models=False)
    c, a = R["chosen"]["controller-best"], R["chosen"]["adapter-best"]
    assert (c["from"], c["val_rate"]) == ("b", 0.8)  # b and c tie: b is listed first
    assert c["selected_on"]["candidates"] == ctl and c["selected_on"]["chosen"] == "b"
    assert (a["from"], a["val_rate"]) == ("adapter-t5-o5", 0.6)
    assert a["selected_on"]["candidates"] == pairs


@pytest.mark.core
def test_the_mapper_calls_say_how_close_they_were():
    """migrate's two mapper calls (the method, and learned against modelled) with the counts
    summed over the controllers and whether their 95 % intervals separate."""
    from experiments.ch5.migrate import mapper_calls

    def row(k, n=100):
        return {"successes": k, "episodes": n, "rate": k / n}
    val = {"effect-7": {"model": "m/e", "a": row(17, 20), "b": row(16, 20), "mean_rate": 0.825},
           "model-5": {"model": "m/m", "a": row(16, 20), "b": row(14, 20), "mean_rate": 0.75},
           "modelled": {"model": "modelled", "a": row(60), "b": row(10), "mean_rate": 0.35}}
    per = {"effect": {"size": 7, **val["effect-7"]}, "model": {"size": 5, **val["model-5"]}}
    c = mapper_calls(val, per, "effect")
    assert c["counts"]["effect-7"] == {"successes": 33, "episodes": 40, "ci95": pytest.approx([0.6805, 0.9125], abs=1e-3)}
    assert c["method"]["between"] == ["effect", "model"] and c["method"]["separated"] is False  # 33/40 vs 30/40
    assert c["ships"]["between"] == ["effect", "modelled"] and c["ships"]["modelled"]["successes"] == 70
    assert c["ships"]["separated"] is True  # 33/40 vs 70/200
    assert "method" not in mapper_calls(val, {"effect": per["effect"]}, "effect")
