"""Chapter 5's pieces without the bus: the explorer core, transitions, the matching metrics,
the compiled online SGD, splits, and the scenario task that never succeeds."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from learning import mappers as mapper
from experiments.ch5.explore import Transitions
from services.explorer import Explorer, ExplorerConfig
from sim.scenario import ScenarioError, parse


def test_explorer_cycles_command_stop_opposite_stop_and_is_seeded():
    ex = Explorer("nao", ExplorerConfig(hold_s=0.4, seed=3))  # 4 ticks a phase
    ex.reset(7)
    acts = [ex.step(t) for t in range(32)]
    first = np.array([acts[0][k] for k in ("forward", "strafe", "turn")])
    assert np.all(np.abs(first) <= 1.0) and np.any(first != 0)
    for t in range(4):
        assert [acts[t][k] for k in ("forward", "strafe", "turn")] == pytest.approx(first)
        assert [acts[8 + t][k] for k in ("forward", "strafe", "turn")] == pytest.approx(-first)
        assert all(acts[4 + t][k] == 0.0 and acts[12 + t][k] == 0.0 for k in ("forward", "strafe", "turn"))
    second = np.array([acts[16][k] for k in ("forward", "strafe", "turn")])
    assert not np.allclose(first, second), "a new cycle draws a new command"
    again = Explorer("nao", ExplorerConfig(hold_s=0.4, seed=3))
    again.reset(7)
    assert [again.step(t) for t in range(32)] == acts
    again.reset(8)
    assert [again.step(t) for t in range(32)] != acts, "another episode explores differently"


def test_pioneer_explorer_draws_decisions_with_unit_variance():
    ex = Explorer("pioneer", ExplorerConfig(hold_s=0.1))
    ex.reset(0)
    draws = np.array([[ex.step(t)["forward"], ex.step(t)["turn"]] for t in range(0, 40000, 4)])
    assert draws.std(0) == pytest.approx([1.0, 1.0], abs=0.05)
    assert draws.mean(0) == pytest.approx([0.0, 0.0], abs=0.05)
    with pytest.raises(ValueError, match="no exploration for robot kind 'dog'"):
        Explorer("dog")


def test_an_exploration_scenario_never_succeeds_and_unknown_tasks_are_refused():
    from sim.episode import Episode
    from sim.robots import make_robot
    d = {"name": "x", "start": [0.9, 0.0, 0.0], "target": [1.6, 0.0, 3.1416], "obstacle": None, "seed": 1,
         "timeout_s": 3.0}
    outcomes = {}
    for task in ("approach", "explore"):
        s = parse({"scenarios": [{**d, "task": task}]})[0]
        ep = Episode(*make_robot("pioneer"))
        ep.reset(s, 0)
        while ep.outcome is None:  # standing still where the notebook fills the band
            ep.step({"kind": "pioneer", "v": 0.0, "w": 0.0})
        outcomes[task] = ep.outcome
    assert outcomes == {"approach": "success", "explore": "timeout"}
    assert json.loads(json.dumps(parse({"scenarios": [{**d, "task": "explore"}]})[0].to_dict()))["task"] == "explore"
    with pytest.raises(ScenarioError, match="task: expected one of approach, explore"):
        parse({"scenarios": [{**d, "task": "dance"}]})


def _tr(o, a, episode, tick, held, o2=None):
    o = np.asarray(o, float)
    return Transitions("nao", o, np.asarray(a, float), o if o2 is None else np.asarray(o2, float),
                       np.zeros(len(o), int), np.asarray(episode), np.asarray(held), np.asarray(tick))


def test_horizon_joins_only_runs_of_one_held_action_within_an_episode():
    n = 6
    o = np.arange(n * 4, dtype=float).reshape(n, 4)
    o2 = o + 100
    # ticks 0..5 of one episode; the action changes at row 3 (held restarts at 0)
    tr = _tr(o, np.ones((n, 3)), [0] * n, list(range(n)), [0, 1, 2, 0, 1, 2], o2)
    h = tr.horizon(3)
    assert len(h) == 2
    assert np.array_equal(h.o, o[[0, 3]]) and np.array_equal(h.o2, o2[[2, 5]])
    assert tr.horizon(1) is tr


def test_euclid_and_product_find_the_matching_transition():
    rng = np.random.default_rng(0)
    P = _tr(rng.uniform(-1, 1, (50, 4)), rng.standard_normal((50, 2)), np.arange(50), np.zeros(50, int), np.zeros(50, int))
    P.o2 = P.o + rng.normal(0, 0.05, P.o.shape)
    pick = np.array([3, 17, 42])
    N = _tr(P.o[pick] + 1e-4, rng.standard_normal((3, 3)), [0, 1, 2], [0, 0, 0], [0, 0, 0], P.o2[pick] + 1e-4)
    j, d = mapper.match_euclid(N, P)
    assert np.array_equal(j, pick) and np.all(d < 1e-3)
    # product: the change most aligned (and longest) wins
    N2 = _tr(np.zeros((3, 4)), np.zeros((3, 3)), [0, 1, 2], [0] * 3, [0] * 3, 10 * (P.o2 - P.o)[pick])
    j2, s2 = mapper.match_product(N2, P)
    prods = (N2.o2 - N2.o) @ (P.o2 - P.o).T / 4
    assert np.array_equal(j2, prods.argmax(1)) and np.allclose(s2, prods.max(1))
    kept = mapper.matched_pairs(N, P, "euclid")
    assert kept["kept"].sum() == np.sum(d < d.mean())
    with pytest.raises(ValueError, match="unknown metric"):
        mapper.matched_pairs(N, P, "cosine")


def test_split_by_episode_puts_each_episode_on_one_side():
    eps = np.repeat(np.arange(30), np.random.default_rng(1).integers(5, 50, 30))
    tr, va, te = mapper.split_by_episode(eps, (0.45, 0.15, 0.40), seed=3)
    sides = [set(eps[i]) for i in (tr, va, te)]
    assert all(sides) and not (sides[0] & sides[1] or sides[0] & sides[2] or sides[1] & sides[2])
    assert len(tr) + len(va) + len(te) == len(eps)


def test_compiled_online_sgd_is_torch_sgd_net_by_net():
    rng = np.random.default_rng(0)
    X, Y = rng.standard_normal((60, 5)), rng.standard_normal((60, 2))
    sizes = (3, 7)
    net = mapper.StackedFFNN(5, sizes, 2, seed=4)
    starts = [net.state(k) for k in range(2)]
    order = rng.permutation(60)
    for _ in range(3):
        net.epoch(X, Y, order, 0.02)
    from learning.nets import FFNN
    for k, h in enumerate(sizes):
        t = FFNN(5, h, 2).double()
        t.load_state_dict({n: torch.tensor(v) for n, v in starts[k].items()})
        opt = torch.optim.SGD(t.parameters(), lr=0.02)
        for _ in range(3):
            for i in order:
                opt.zero_grad()
                (0.5 * ((t(torch.tensor(X[i])) - torch.tensor(Y[i])) ** 2).sum()).backward()
                opt.step()
        got = net.state(k)
        for n, v in t.state_dict().items():
            assert np.allclose(got[n], v.numpy(), atol=1e-10), f"net {h}h, {n}"


def test_a_saved_mapper_loads_torch_free_with_the_nao_api_fields(tmp_path):
    from learning.policy import load_policy
    net = mapper.StackedFFNN(2, (4,), 3, seed=0)
    norm = mapper._norm(np.random.default_rng(0).standard_normal((20, 2)), np.zeros((20, 3)), np.arange(20))
    stem = mapper.save_mapper(tmp_path / "mapper-x", net.state(0), 4, norm, {"mapper": {"method": "test"}})
    pol = load_policy(stem, expect_inputs=list(mapper.DEC), expect_outputs=list(mapper.API))
    y = pol.step(np.array([0.5, -0.2]))
    assert y.shape == (3,) and np.all(np.isfinite(y))
    b = mapper.describe(stem)
    assert len(b["forward"]) == 4 and all(len(row) == 5 for row in b["forward"] + b["turn"])


def _held_runs(B: np.ndarray, n_eps: int, seed: int) -> Transitions:
    """Transitions of a robot whose view changes by B a over every 10 ticks an action a is held
    (per tick B a / 10), 8 held actions an episode."""
    rng = np.random.default_rng(seed)
    o, o2, a, ep, tick, held = [], [], [], [], [], []
    for e in range(n_eps):
        cur = rng.uniform(-0.5, 0.5, 4)
        cur[3] = 1.0
        t = 0
        for _ in range(8):
            act = rng.standard_normal(B.shape[1])
            for k in range(10):
                o.append(cur.copy())
                cur[:3] += B @ act / 10
                o2.append(cur.copy())
                a.append(act)
                ep.append(e)
                tick.append(t)
                held.append(k)
                t += 1
    return _tr(o, a, ep, tick, held, o2)


def test_reach_matching_asks_a_slower_robot_for_the_same_share_of_what_it_can_do():
    # The Pioneer: forward grows the size by 0.05 a second and moves y, turn moves x by 0.6.
    BP = np.array([[0.0, 0.6], [0.08, 0.0], [0.05, 0.0]])
    # The Nao: a walk five times slower (size 0.01), a turn half as fast (x 0.3), and y moved
    # only by strafing. Matching in the Pioneer's units saturates: forward would be 5.
    BN = np.array([[0.0, 0.0, 0.3], [0.0, 0.02, 0.0], [0.01, 0.0, 0.0]])
    P, N = _held_runs(BP, 40, 0), _held_runs(BN, 40, 1)
    P.robot = "pioneer"
    r = mapper.reach_effect(P, N, mapper.MapperConfig())
    xs, xys = (np.array(r["results"][k]["A"]) for k in (2, 3))
    assert r["results"][2]["components"] == ["x", "size"] and r["results"][3]["components"] == ["x", "y", "size"]
    assert np.allclose(r["change_models"]["nao"]["reach"], [0.3, 0.02, 0.01], atol=1e-3)
    # x and size matched: full forward -> full forward, full turn -> full turn, no strafe
    # (the least-effort ridge shrinks each a little)
    assert np.allclose(xs, [[1, 0], [0, 0], [0, 1]], atol=0.1), xs
    # y matched too: forward also strafes, as much of the Nao's y reach as the Pioneer's
    assert xys[1, 0] > 0.8 and np.allclose(xys[[0, 2]], [[1, 0], [0, 1]], atol=0.1), xys
    # errors are in reach units over all three components: the set that matches y has less
    assert r["results"][3]["test"] < r["results"][2]["test"]
    # the linear mapper in the Pioneer's units asks the impossible: forward saturated, and y by strafing
    lin = np.array(mapper.linear_effect(P, N, mapper.MapperConfig())["A"])
    assert lin[0, 0] > 2


def test_reach_mappers_save_as_linear_maps_that_say_what_they_matched(tmp_path):
    from learning.policy import load_policy
    BP = np.array([[0.0, 0.6], [0.08, 0.0], [0.05, 0.0]])
    BN = np.array([[0.0, 0.0, 0.3], [0.0, 0.02, 0.0], [0.01, 0.0, 0.0]])
    P, N = _held_runs(BP, 30, 2), _held_runs(BN, 30, 3)
    r = mapper.reach_effect(P, N, mapper.MapperConfig())
    res = r["results"][2]
    stem = tmp_path / "mapper-reach-2"
    mapper.save_mapper(stem, res["state"], 0, r["dnorm"], {"mapper": {"method": "reach", "components_matched": res["components"]}})
    pol = load_policy(stem)
    assert pol.input_fields == list(mapper.DEC) and pol.output_fields == list(mapper.API)
    assert np.allclose(pol.step(np.array([1.0, 0.0])), np.array(res["A"])[:, 0], atol=1e-6)
    assert json.loads(stem.with_suffix(".json").read_text())["mapper"]["components_matched"] == ["x", "size"]
