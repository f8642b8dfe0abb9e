"""Property-based fuzzing of the service cores (issue 12, item 2): every sample the wire contract
lets through — boundary values included (a 1e7 s `time`, head angles at +-pi, sizes of 0 and 1,
decisions of +-10) — gives an output the contract accepts, and never an exception. The decoders'
own fuzzing is in tests/test_bus_schema.py; this holds the cores behind them."""
from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_schema import DecodeError, encode, header, key, validate
from services.action_mapper import make_mapper
from services.adapter import Adapter
from services.controller import make_controller
from services.gaze import Gaze, GazeConfig
from robograft.drive import cmd_limits
from services.learned import model_exists

SETTINGS = settings(max_examples=150, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def edgy(lo: float, hi: float):
    """Floats in [lo, hi], the edges and zero drawn often."""
    return st.one_of(st.sampled_from([lo, hi, 0.0 if lo <= 0 <= hi else lo]),
                     st.floats(lo, hi, allow_nan=False, allow_infinity=False))


def obj(kind: str):
    f = {"x": edgy(-1, 1), "y": edgy(-1, 1), "size": edgy(0, 1), "time": edgy(0, 1e7),
         "visible": st.sampled_from([0, 1, True, False])}
    if kind == "nao":
        f.update(yaw=edgy(-math.pi, math.pi), pitch=edgy(-math.pi, math.pi))
    return st.fixed_dictionaries(f)


def observation(kind: str):
    return st.fixed_dictionaries({"target": obj(kind), "obstacle": obj(kind)}).map(
        lambda d: {**header(0, 1.0, 5, 0, "detector/detector"), "kind": kind, **d})


def decision():
    return st.fixed_dictionaries({"forward": edgy(-10, 10), "turn": edgy(-10, 10)})


def _accepted(robot: str, topic: str, body: dict, kind: str | None = None, to: str | None = None) -> dict:
    d = {**header(1, 1.0, 5, 0, f"{topic}/x"), **({"kind": kind} if kind else {}), **body}
    k = key(robot, topic, to)
    try:
        validate(k, d)
        encode(k, d, check=True)
    except DecodeError as e:  # the core made what the contract would drop downstream
        pytest.fail(f"{topic} output refused by the contract: {e}\n{body}")
    return d


def _valid_input(robot: str, topic: str, d: dict) -> bool:
    try:
        validate(key(robot, topic), d)
        return True
    except DecodeError:
        return False


# Every shipped model is a case whether it is there or not: a missing one skips, naming itself
# (and under CI a skip is an error: tests/conftest.py), rather than leaving the list unseen.
CONTROLLERS = ["defined", "models/controller-best", "models/controller-best-env"]
ADAPTERS = ["geometric", "geometric-hold", "identity", "models/adapter-best", "models/adapter-memory", "models/adapter-wide"]
MAPPERS = ["modelled", "models/mapper-effect-7", "models/mapper-linear-0", "models/mapper-via-wide"]


def _needs(spec: str) -> None:
    if spec.startswith("models/") and not model_exists(spec):
        pytest.skip(f"{spec}.pt/.json missing: this model's case is not run")


@pytest.mark.parametrize("spec", CONTROLLERS)
@SETTINGS
@given(obs=observation("pioneer"))
def test_controllers_answer_every_valid_observation_with_a_valid_decision(spec, obs):
    _needs(spec)
    assert _valid_input("pioneer", "obs", obs)
    c = _controller(spec)
    out = c.step(obs)
    _accepted("pioneer", "decision", {k: out[k] for k in ("forward", "turn")})


@pytest.mark.parametrize("spec", ADAPTERS)
@SETTINGS
@given(obs=observation("nao"), again=observation("nao"))
def test_adapters_answer_every_valid_nao_observation_with_a_valid_pioneer_one(spec, obs, again):
    _needs(spec)
    assert _valid_input("nao", "obs", obs)
    a = _adapter(spec)
    for o in (obs, again):  # twice: a learned adapter's memory of the last seen object
        out = a.step(o)
        _accepted("nao", "obs_as", {"target": out["target"], "obstacle": out["obstacle"]}, kind="pioneer", to="pioneer")


@pytest.mark.parametrize("robot, spec", [("pioneer", "modelled")] + [("nao", m) for m in MAPPERS])
@SETTINGS
@given(dec=decision())
def test_mappers_answer_every_valid_decision_with_a_command_in_range(robot, spec, dec):
    _needs(spec)
    m = _mapper(robot, spec)
    out = m.step(dec)
    body = {k: v for k, v in out.items() if k != "kind"}
    _accepted(robot, "cmd", body, kind=robot)
    # and within what the robot itself takes (the wire's range is wider: Pioneer v +-2, w +-5)
    limits = cmd_limits(robot)
    assert set(body) == set(limits) and all(abs(body[f]) <= limits[f] for f in limits), (body, limits)


def test_the_pioneers_command_limits_are_its_own_top_speeds():
    from sim.pioneer import PioneerConfig
    c = PioneerConfig()
    assert cmd_limits("pioneer") == {"v": c.max_v, "w": c.max_w} == {"v": 0.75, "w": 2.0}


@SETTINGS
@given(obs=observation("nao"), yaw=edgy(-math.pi, math.pi), pitch=edgy(-math.pi, math.pi), t=edgy(0, 1e7))
def test_gaze_answers_every_valid_observation_with_a_head_command_in_range(obs, yaw, pitch, t):
    g = _gaze()
    out = g.step(obs, {"yaw": yaw, "pitch": pitch}, t)
    _accepted("nao", "head_cmd", {"yaw": out["yaw"], "pitch": out["pitch"]})


# cores built once per spec: hypothesis calls the test body many times
_CACHE: dict = {}


def _cached(name, make):
    if name not in _CACHE:
        _CACHE[name] = make()
    return _CACHE[name]


def _controller(spec):
    return _cached(("c", spec), lambda: make_controller(spec, "combined"))


def _adapter(spec):
    a = _cached(("a", spec), lambda: Adapter(spec))
    a.reset()
    return a


def _mapper(robot, spec):
    return _cached(("m", robot, spec), lambda: make_mapper(robot, spec))


def _gaze():
    g = _cached("g", lambda: Gaze(GazeConfig()))
    g.reset()
    return g


def test_the_geometric_adapter_answers_a_sub_pixel_blob_with_a_finite_observation():
    """Found by the fuzz above (in one ordering of the suite): a remembered blob of 5e-324 of
    the image ranged the object at infinity and the adapter answered NaN, which the contract
    refuses (the tick would go unanswered). A blob under half a pixel cannot be ranged: unseen."""
    from services.adapter import Adapter
    edge = {"x": -1.0, "y": -1.0, "time": 0.0, "visible": 0, "yaw": -math.pi, "pitch": -math.pi}
    for size in (5e-324, 1e-300, 1e-9):
        out = Adapter("geometric").step({"kind": "nao", "target": {**edge, "size": size}, "obstacle": {**edge, "size": 0.0}})
        assert all(math.isfinite(v) for o in ("target", "obstacle") for v in out[o].values()), (size, out)
        _accepted("nao", "obs_as", out, to="pioneer")
