"""Scenario files: JSON {"scenarios": [{name, start, target, obstacle, seed, timeout_s}]}.

Metres and radians, world frame, heading 0 along +x, counter-clockwise positive; the
target heading is the direction its face points. Optional per scenario: "start_jitter":
[m, rad], the std of the seeded noise on the start pose of each episode, so that many
seeded episodes of one scenario sample the neighbourhood of its start. "task": "approach"
(the default: success is stopping in the approach band) or "explore" (random exploration,
thesis 5.3.3: an episode never succeeds; it ends when the target is lost, on a crash, or at
its timeout, i.e. when enough data is in). "presenter": the scripted pushes of
services/presenter.py (demonstration sets). Any other key is refused (userfile), so a typo
such as "obstacles" cannot run a scenario without its ball.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from userfile import UnknownKeyError, refuse_unknown

SCENARIO_DIR = Path(__file__).parent / "scenarios"


TASKS = ("approach", "explore")
ARENA = (-2.5, -2.0, 2.5, 2.0)  # the walls: x0, y0, x1, y1 (m); sim.world builds them here
START_MARGIN = 0.25  # m: a robot's centre this far inside the walls (the Pioneer's footprint is 0.22)


class ScenarioError(ValueError):
    pass


class ScenarioKeyError(UnknownKeyError, ScenarioError):
    """A key a scenario file does not have."""


FILE_KEYS = ("scenarios", "source")  # source: optional text, where the scenarios were taken from
SCENARIO_KEYS = ("name", "start", "target", "obstacle", "seed", "timeout_s", "start_jitter", "task", "presenter")


@dataclass(frozen=True)
class Scenario:
    name: str
    start: tuple  # x, y, heading
    target: tuple  # x, y, heading (face direction)
    obstacle: tuple | None  # x, y
    seed: int
    timeout_s: float
    # Optional: std of the seeded start noise per episode (m, rad); None = the world's default.
    start_jitter: tuple | None = None
    # "approach" (success = stopped in the band) or "explore" (never succeeds: thesis 5.3.3).
    task: str = "approach"

    def to_dict(self) -> dict:
        d = {"name": self.name, "start": list(self.start), "target": list(self.target),
             "obstacle": None if self.obstacle is None else list(self.obstacle),
             "seed": self.seed, "timeout_s": self.timeout_s}
        if self.task != "approach":
            d["task"] = self.task
        if self.start_jitter is not None:
            d["start_jitter"] = list(self.start_jitter)
        return d


def _vec(where: str, v, n: int) -> tuple:
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in v):
        raise ScenarioError(f"{where}: expected a list of {n} finite numbers, got {v!r}")
    return tuple(float(a) for a in v)


def check_inside(where: str, xy, margin: float = 0.0, arena: tuple = ARENA) -> None:
    """`xy` lies inside the arena's walls, `margin` metres in; else a ScenarioError saying where they are."""
    x0, y0, x1, y1 = arena
    x, y = xy[0], xy[1]
    if not (x0 + margin <= x <= x1 - margin and y0 + margin <= y <= y1 - margin):
        room = f"x in [{x0 + margin:g}, {x1 - margin:g}], y in [{y0 + margin:g}, {y1 - margin:g}]"
        raise ScenarioError(f"{where}: ({x:g}, {y:g}) is outside the arena: {room} m"
                            + (f" (a robot's centre {margin:g} m inside the walls)" if margin else ""))


def parse(d: dict, source: str = "<dict>") -> list[Scenario]:
    if not isinstance(d, dict) or not isinstance(d.get("scenarios"), list) or not d["scenarios"]:
        raise ScenarioError(f"{source}: expected {{\"scenarios\": [...]}} with at least one scenario")
    refuse_unknown(d, FILE_KEYS, source, ScenarioKeyError)
    out = []
    for i, s in enumerate(d["scenarios"]):
        where = f"{source}: scenarios[{i}]"
        if not isinstance(s, dict):
            raise ScenarioError(f"{where}: expected an object, got {type(s).__name__}")
        refuse_unknown(s, SCENARIO_KEYS, where, ScenarioKeyError)
        missing = {"name", "start", "target", "seed", "timeout_s"} - set(s)
        if missing:
            raise ScenarioError(f"{where}: missing {sorted(missing)}")
        name = s["name"]
        if not isinstance(name, str) or not name:
            raise ScenarioError(f"{where}.name: expected a non-empty string, got {name!r}")
        where = f"{source}: scenario {name!r}"
        obstacle = s.get("obstacle")
        seed = s["seed"]
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ScenarioError(f"{where}.seed: expected an integer >= 0, got {seed!r}")
        t = s["timeout_s"]
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not (0 < t < 3600):
            raise ScenarioError(f"{where}.timeout_s: expected seconds in (0, 3600), got {t!r}")
        jitter = s.get("start_jitter")
        if jitter is not None:
            jitter = _vec(f"{where}.start_jitter", jitter, 2)
            if min(jitter) < 0:
                raise ScenarioError(f"{where}.start_jitter: expected [m, rad] >= 0, got {list(jitter)}")
        task = s.get("task", "approach")
        if task not in TASKS:
            raise ScenarioError(f"{where}.task: expected one of {', '.join(TASKS)}, got {task!r}")
        start, target = _vec(f"{where}.start", s["start"], 3), _vec(f"{where}.target", s["target"], 3)
        obstacle = None if obstacle is None else _vec(f"{where}.obstacle", obstacle, 2)
        check_inside(f"{where}.start", start, START_MARGIN)
        check_inside(f"{where}.target", target)
        if obstacle is not None:
            check_inside(f"{where}.obstacle", obstacle)
        out.append(Scenario(name, start, target, obstacle, seed, float(t), jitter, task))
    return out


def resolve(name_or_path: str | Path) -> tuple[Path, str | None]:
    """The file a `--scenarios` value means, and the scenario's name when it names one scenario
    of a shipped set (e.g. combined-2) rather than a set (combined) or a file."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = SCENARIO_DIR / f"{name_or_path}.json"
    if p.exists():
        return p, None
    if not Path(name_or_path).suffix:
        for q in sorted(SCENARIO_DIR.glob("*.json")):
            try:
                names = [s.get("name") for s in json.loads(q.read_text())["scenarios"]]
            except (ValueError, KeyError, TypeError, AttributeError):
                continue
            if str(name_or_path) in names:
                return q, str(name_or_path)
    shipped = ", ".join(sorted(q.stem for q in SCENARIO_DIR.glob("*.json")))
    raise ScenarioError(f"no scenario file {str(name_or_path)!r} (no shipped set or scenario has that name; shipped sets: {shipped})")


def load(name_or_path: str | Path) -> list[Scenario]:
    """A shipped set by name (approach, avoid, combined), one scenario of one by its name
    (combined-2), or a JSON file path."""
    p, one = resolve(name_or_path)
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ScenarioError(f"{p}: not valid JSON ({e})") from None
    out = parse(d, str(p.name))
    return [s for s in out if s.name == one] if one else out
