"""The Gymnasium environments: registered by `import robograft.envs`, pass gymnasium's own
checker, are deterministic for a seed, survive a pickle round-trip, and replay exactly
the episode the in-process pipeline runs."""
from __future__ import annotations

import math
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from robograft.envs import RewardConfig, register_envs  # the import registers the environments
from robograft.pipeline import Pipeline
from sim import scenario as scenario_mod
from sim.scenario import Scenario

IDS = ["robograft/NaoNav-v0", "robograft/OmniNav-v0", "robograft/PioneerNav-v0"]  # one per sim/bodies/*.yaml


def test_import_registers_and_registering_again_is_harmless():
    assert set(IDS) <= set(gym.registry)
    assert register_envs() == IDS and register_envs() == IDS
    # the module-qualified id, gymnasium's own way to a package's envs, and the plugin entry point
    assert gym.make("robograft.envs:robograft/NaoNav-v0").unwrapped.kind == "nao"
    from importlib.metadata import entry_points
    (plugin,) = [ep for ep in entry_points(group="gymnasium.envs") if ep.name == "robograft"]
    assert plugin.load() is register_envs
    env = gym.make("robograft/NaoNav-v0")
    assert env.unwrapped.kind == "nao" and env.observation_space.shape == (14,)
    assert gym.make("robograft/PioneerNav-v0").observation_space.shape == (10,)
    omni = gym.make("robograft/OmniNav-v0")
    assert omni.observation_space.shape == (10,) and omni.action_space.shape == (3,)
    assert omni.unwrapped.command_fields == ("forward", "strafe", "turn")


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("kwargs", [{}, {"obs_mode": "dict", "render_mode": "rgb_array"}])
def test_gymnasium_env_checker(env_id, kwargs):
    env = gym.make(env_id, **kwargs).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    # The Pioneer's action is its API command in m/s and rad/s, on purpose not [-1, 1].
    other = [str(w.message) for w in caught if "symmetric and normalized" not in str(w.message)]
    assert not other, other
    if kwargs:
        assert env.render().shape == (240, 320, 3)


def rollout(env, seed, n=40, action_seed=0):
    obs, info = env.reset(seed=seed)
    env.action_space.seed(action_seed)
    out = [(obs, info["scenario"], info["seed"])]
    for _ in range(n):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        out.append((obs, r, term, trunc, info["pose"]))
        if term or trunc:
            break
    return out


def same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return a == b


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_rollout(env_id):
    a = rollout(gym.make(env_id).unwrapped, seed=11)
    b = rollout(gym.make(env_id).unwrapped, seed=11)
    c = rollout(gym.make(env_id).unwrapped, seed=12)
    assert same(a, b)
    assert not same(a, c)


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_round_trip_continues_identically(env_id):
    env = gym.make(env_id).unwrapped
    env.reset(seed=5)
    env.action_space.seed(1)
    for _ in range(15):
        env.step(env.action_space.sample())
    twin = pickle.loads(pickle.dumps(env))
    actions = [env.action_space.sample() for _ in range(30)]
    for a in actions:
        ra, rb = env.step(a), twin.step(a)
        assert same(ra[:4], rb[:4]) and same(ra[4]["pose"], rb[4]["pose"])
        if ra[2] or ra[3]:
            break


def test_pickled_env_still_detects_crashes():
    env = gym.make("robograft/NaoNav-v0").unwrapped
    env.reset(seed=0, options={"scenario": Scenario("wall", (1.9, 1.6, math.pi / 2), (1.6, 0.0, math.pi), None, 1, 60.0)})
    env.step(np.array([1.0, 0.0, 0.0], np.float32))
    twin = pickle.loads(pickle.dumps(env))
    for _ in range(100):
        obs, r, term, trunc, info = twin.step(np.array([1.0, 0.0, 0.0], np.float32))
        if term:
            break
    assert term and info["outcome"] == "crash" and info["crash_with"] == "wall"
    assert r == pytest.approx(RewardConfig().per_tick + RewardConfig().crash)


def test_timeout_truncates():
    env = gym.make("robograft/PioneerNav-v0").unwrapped
    env.reset(seed=0, options={"scenario": Scenario("short", (-1.0, 0.0, 0.0), (1.6, 0.0, math.pi), None, 1, 0.5)})
    steps = [env.step(np.array([0.0, 0.3], np.float32)) for _ in range(5)]
    assert [s[3] for s in steps] == [False] * 4 + [True] and not any(s[2] for s in steps)
    assert all(s[1] == pytest.approx(-0.01) for s in steps)


@pytest.mark.parametrize("robot, env_id", [("pioneer", "robograft/PioneerNav-v0"), ("nao", "robograft/NaoNav-v0"),
                                           ("omni", "robograft/OmniNav-v0")])
def test_env_replays_the_pipeline_episode(robot, env_id):
    """Fed the pipeline's commands, the env runs the same episode, tick for tick: the same
    composition of Episode, Detector (and on the Nao the gaze) in the same order."""
    s = scenario_mod.load("approach")[4]
    local = Pipeline(robot, "defined", "approach").run(s, 0, record=True)
    env = gym.make(env_id).unwrapped
    obs, info = env.reset(seed=0, options={"scenario": s.name, "index": 0})
    fields = [f for o in ("target", "obstacle") for f in env.unwrapped.field_names if f.startswith(o)]
    path = [(info["pose"]["x"], info["pose"]["y"])]
    for tick, o, dec, cmd in local.steps:
        want = np.array([o[f.split(".")[0]][f.split(".")[1]] for f in fields], np.float32)
        assert np.array_equal(obs, np.clip(want, env.observation_space.low, env.observation_space.high)), tick
        action = [cmd[f] for f in env.command_fields]
        obs, r, term, trunc, info = env.step(np.array(action, np.float64))
        path.append((info["pose"]["x"], info["pose"]["y"]))
    assert info["outcome"] == local.outcome == "success" and term and r == pytest.approx(1.0 - 0.01)
    assert path == [tuple(p) for p in local.path]


def test_nao_head_as_part_of_the_action():
    env = gym.make("robograft/NaoNav-v0", head="action").unwrapped
    assert env.action_space.shape == (5,)
    env.reset(seed=0)
    for _ in range(20):
        _, _, _, _, info = env.step(np.array([0.0, 0.0, 0.0, -0.6, -0.2], np.float32))
    assert info["joints"] == {"yaw": pytest.approx(-0.6), "pitch": pytest.approx(-0.2)}
    with pytest.raises(ValueError, match="a pioneer has none"):
        gym.make("robograft/PioneerNav-v0", head="action")
