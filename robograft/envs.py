"""Gymnasium environments, one per declared body (sim/bodies/): `robograft/PioneerNav-v0`,
`robograft/NaoNav-v0`, `robograft/OmniNav-v0`; `NavEnv(robot="path/to/body.yaml")` for any other.

One episode of one scenario (sim.episode.Episode), seen through the robot's own detector
(services.detector.Detector): the agent stands where the thesis's controller stands,
between the processed-data layer and the robot's API.

Observation (default `obs_mode="vector"`): the robot's native observation, float32, in
bus_schema's field order, objects `target` then `obstacle`:

| robot   | per object                                  | shape |
|---------|---------------------------------------------|-------|
| pioneer, omni (no head) | x, y, size, time, visible   | (10,) |
| nao (a head)            | x, y, size, yaw, pitch, time, visible | (14,) |

x, y in [-1, 1] (image centre 0, -1 left / top), size in [0, 1], time in [0, 60] s since
last seen (held values while out of view), visible in {0, 1}, yaw in [-119.5, 119.5] deg
and pitch in [-38.5, 29.5] deg (rad) the head angles the object was last seen at.
`obs_mode="dict"` adds the camera image: {"obs": that vector, "image": (H, W, 3) uint8 BGR}.

Action: the robot's API command as its body file declares it (`api:`), float32.

| robot   | action                                  | bounds                      |
|---------|-----------------------------------------|-----------------------------|
| pioneer | v (m/s), w (rad/s)                      | [-0.75, 0.75], [-2, 2]      |
| nao, omni | forward, strafe, turn                 | [-1, 1] each                |
| nao, head="action" | ... + head yaw, pitch (rad)  | the joint limits            |

On the Nao the head follows the target by the gaze core (thesis 4.3.2: a tenth of the way
each observation) unless `head="action"` hands it to the agent.

Reward, from the scenario's outcome (sim/episode.py): -0.01 every tick (the thesis
measures a behaviour by the time it takes), and at the end +1 for success (stopped with
the target in the 35-50 % band), -1 for a crash, -0.5 for lost. `terminated` on success,
crash and lost; `truncated` at the scenario's timeout.

`reset(seed=..., options={"scenario": name or Scenario, "index": i})`: without options a
scenario of the env's set is drawn with the env's generator, and so is the episode index
that seeds the episode (start jitter, camera noise, gait); `index` fixes it, so that the
env replays exactly the episode Pipeline.run(scenario, index) runs.

Pickling: the pymunk space pickles with its collision handlers (they are methods of the
pickled world), so an env pickles as it is and the copy continues bit-identically
(tests/test_envs.py holds that).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from bus_schema import OBS_FIELDS, obs_field_names
from services.detector import TIME_CAP, Detector
from services.gaze import Gaze, GazeConfig, head_optics
from sim import scenario as scenario_mod
from sim.episode import Episode
from sim.robots import make_robot
from sim.scenario import Scenario

def _env_ids() -> dict:
    """One environment per declared body (sim/bodies/<name>.yaml): robograft/<Name>Nav-v0."""
    from sim.bodies import known_bodies
    return {f"robograft/{name.capitalize()}Nav-v0": name for name in known_bodies()}


ENV_IDS = _env_ids()


@dataclass(frozen=True)
class RewardConfig:
    per_tick: float = -0.01
    success: float = 1.0
    crash: float = -1.0
    lost: float = -0.5


def _bounds(kind: str, bot) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the observation vector of format `kind` ('nao' carries the head angles)."""
    per = {"x": (-1.0, 1.0), "y": (-1.0, 1.0), "size": (0.0, 1.0), "time": (0.0, TIME_CAP), "visible": (0.0, 1.0)}
    if kind == "nao":
        c = bot.cfg
        per["yaw"] = tuple(math.radians(a) for a in c.yaw_limits_deg)
        per["pitch"] = tuple(math.radians(a) for a in c.pitch_limits_deg)
    lo = [per[f][0] for _ in ("target", "obstacle") for f in OBS_FIELDS[kind]]
    hi = [per[f][1] for _ in ("target", "obstacle") for f in OBS_FIELDS[kind]]
    return np.array(lo, np.float32), np.array(hi, np.float32)


def find_scenario(name: str) -> list[Scenario]:
    """A scenario by name from the shipped sets, or every scenario of a set name or file."""
    return scenario_mod.load(name)


class NavEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, robot: str = "pioneer", scenarios: str = "combined", obs_mode: str = "vector",
                 head: str = "gaze", gaze: GazeConfig | None = None, reward: RewardConfig = RewardConfig(),
                 render_mode: str | None = None):
        if obs_mode not in ("vector", "dict"):
            raise ValueError(f"obs_mode={obs_mode!r}; expected 'vector' or 'dict'")
        if head not in ("gaze", "action"):
            raise ValueError(f"head={head!r}; expected 'gaze' or 'action'")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}; supported: rgb_array")
        from sim.bodies import load_body
        self.body = body = load_body(robot)
        robot = body.name
        self.kind = body.obs_format  # the observation's format: the Nao's with a head, else the Pioneer's
        bot, cam = make_robot(body)
        self.has_head = body.head
        if head == "action" and not self.has_head:
            raise ValueError(f"head='action' needs a robot with a head; a {robot} has none")
        self.head_mode = head if self.has_head else None
        self.obs_mode, self.render_mode, self.reward_cfg = obs_mode, render_mode, reward
        self.scenario_list = find_scenario(scenarios)
        self.episode = Episode(bot, cam)
        self.detector = Detector(body)
        self.gaze = Gaze(gaze or GazeConfig(**head_optics(body))) if self.head_mode == "gaze" else None
        self.field_names = obs_field_names(self.kind)
        lo, hi = _bounds(self.kind, bot)
        self._lo, self._hi = lo, hi
        vec = spaces.Box(lo, hi, dtype=np.float32)
        if obs_mode == "dict":
            self.observation_space = spaces.Dict(
                {"obs": vec, "image": spaces.Box(0, 255, (cam.height, cam.width, 3), dtype=np.uint8)})
        else:
            self.observation_space = vec
        # the body's API as it declares it (names, ranges), then the head's joints where it acts
        self.command_fields = body.command_fields
        alo, ahi = [f.min for f in body.api], [f.max for f in body.api]
        if self.head_mode == "action":
            alo += [math.radians(bot.cfg.yaw_limits_deg[0]), math.radians(bot.cfg.pitch_limits_deg[0])]
            ahi += [math.radians(bot.cfg.yaw_limits_deg[1]), math.radians(bot.cfg.pitch_limits_deg[1])]
        self.action_space = spaces.Box(np.array(alo, np.float32), np.array(ahi, np.float32), dtype=np.float32)
        self._obs = None
        self._img = None

    # ---- gymnasium API -----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        s = options.get("scenario")
        if s is None:
            choices = self.scenario_list
        elif isinstance(s, Scenario):
            choices = [s]
        elif isinstance(s, str):
            choices = find_scenario(s)
        else:
            raise ValueError(f"options['scenario'] = {s!r}; expected a scenario name, set name, file or Scenario")
        scenario = choices[int(self.np_random.integers(len(choices)))] if len(choices) > 1 else choices[0]
        index = options.get("index")
        index = int(self.np_random.integers(2**31 - 1)) if index is None else int(index)
        self.episode.reset(scenario, index)
        self.detector.reset()
        if self.gaze is not None:
            self.gaze.reset()
        self._observe()
        return self._observation(), self._info(None)

    def step(self, action):
        ep = self.episode
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), self.action_space.low, self.action_space.high)
        n = len(self.command_fields)
        cmd = {"kind": self.body.cmd_format, **{f: float(v) for f, v in zip(self.command_fields, a[:n])}}
        if self.head_mode == "action":
            ep.robot.set_head(float(a[n]), float(a[n + 1]))
        elif self.head_mode == "gaze":
            h = self.gaze.step(self._obs, self._joints, ep.t)
            ep.robot.set_head(h["yaw"], h["pitch"])
        applied = ep.step(cmd)
        self._observe()
        r = self.reward_cfg
        reward = r.per_tick
        outcome = ep.outcome
        if outcome in ("success", "crash", "lost"):
            reward += getattr(r, outcome)
        terminated = outcome in ("success", "crash", "lost")
        truncated = outcome == "timeout"
        return self._observation(), float(reward), terminated, truncated, self._info(applied)

    def render(self):
        if self.render_mode == "rgb_array":
            return np.ascontiguousarray(self._img[:, :, ::-1])
        return None

    # ---- internals ------------------------------------------------------------------------
    def _observe(self) -> None:
        ep = self.episode
        # The whole picture only where someone looks at it (rgb_array, the dict observation): the
        # detector reads its views, the same pixels either way, and a training run (robograft
        # finetune) spends half its tick on a frame nobody would see.
        views = ep.views(full=self.render_mode is not None or self.obs_mode == "dict")
        self._img = views.frame
        self._joints = ep.robot.joints() if self.has_head else None
        self._obs = self.detector.step(views, ep.t, self._joints)

    def _observation(self):
        v = np.array([self._obs[o][f] for o in ("target", "obstacle") for f in OBS_FIELDS[self.kind]], np.float32)
        v = np.clip(v, self._lo, self._hi)
        if self.obs_mode == "dict":
            return {"obs": v, "image": self._img.copy()}
        return v

    def _info(self, applied) -> dict:
        ep = self.episode
        info = {"scenario": ep.scenario.name, "index": ep.index, "seed": ep.seed, "tick": ep.tick, "t": ep.t,
                "pose": ep.robot.pose(), "outcome": ep.outcome, "obs": self._obs}
        if ep.outcome == "crash":
            info["crash_with"] = getattr(ep, "crash_with", None)
        if applied is not None:
            info["applied"] = applied
        if self.has_head:
            info["joints"] = dict(self._joints)
        return info


def register_envs() -> list[str]:
    """Register one environment per declared body with gymnasium (again: a no-op). Returns their ids."""
    for env_id, robot in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="robograft.envs:NavEnv", kwargs={"robot": robot})
    return list(ENV_IDS)


# Registered when this module is imported, not `robograft` (whose CLI starts without gymnasium):
# `gym.make("robograft.envs:robograft/NaoNav-v0")` imports it itself; the `gymnasium.envs`
# entry point (pyproject.toml) names register_envs for loaders that read that plugin group.
register_envs()
