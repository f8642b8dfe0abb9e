"""Key expressions of the bus: builders and one parser, so no key is spelled twice.

Data keys:    rg/<robot>/<topic>            (topic: camera, joints, pose, obs, obs_as/<kind>,
                                             decision, cmd, head_cmd, events)
Control keys: rg/<robot>/@alive/<service>/<instance>   liveliness token
              rg/<robot>/@status/<service>/<instance>  queryable
              rg/<robot>/@health/<service>/<instance>  heartbeats from the service's own loop
              rg/<robot>/@active/<service>             which instance of a role publishes
              rg/<robot>/@ctl/<verb>                   launcher control (verb: swap)

Chunks that start with '@' are verbatim in zenoh: `rg/**` does not match them, so a
recorder on `rg/**` records data and never the control plane. A pattern builder
(`data_pattern`, `alive_pattern`, ...) takes "*" for any part it is not given.
"""
from __future__ import annotations

import re

ROOT = "rg"
TOPICS = ("camera", "joints", "pose", "obs", "obs_as", "decision", "cmd", "head_cmd", "events", "world")
CTL_VERBS = ("swap",)
PLANES = ("alive", "status", "health", "active", "ctl")
# The router a service, the CLI and the launcher use when not told otherwise.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LAUNCHER_SOURCE = "launcher/launcher"
"""the `source` of the launcher's own events on rg/<robot>/events (restart, health, failed, swap, run_interrupted)"""
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_\-]*$")
ANY = "*"


class KeyError_(ValueError):
    """A key that is not part of the bus contract."""


def _check_name(what: str, name: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise KeyError_(f"invalid {what} name {name!r}: use letters, digits, '_' or '-'")
    return name


def _check_part(what: str, name: str) -> str:
    """A name, or "*" (any) in a pattern."""
    return name if name == ANY else _check_name(what, name)


def key(robot: str, topic: str, kind: str | None = None) -> str:
    """The data key of `topic` for `robot`; `kind` only for obs_as (the adapted-to robot kind)."""
    _check_name("robot", robot)
    if topic not in TOPICS:
        raise KeyError_(f"unknown topic {topic!r}; known: {', '.join(TOPICS)}")
    if topic == "obs_as":
        if kind is None:
            raise KeyError_("topic 'obs_as' needs the robot kind it is adapted to, e.g. 'pioneer'")
        return f"{ROOT}/{robot}/obs_as/{_check_name('kind', kind)}"
    if kind is not None:
        raise KeyError_(f"topic {topic!r} takes no kind (got {kind!r})")
    return f"{ROOT}/{robot}/{topic}"


def robot_kind(robot: str) -> str:
    """The robot kind a robot instance name implies: the name without its trailing digits
    (rg/nao2/... is a nao, rg/pioneer/... a pioneer)."""
    return _check_name("robot", robot).rstrip("0123456789")


def alive_key(robot: str, service: str, instance: str) -> str:
    return f"{ROOT}/{_check_name('robot', robot)}/@alive/{_check_name('service', service)}/{_check_name('instance', instance)}"


def status_key(robot: str, service: str, instance: str) -> str:
    return f"{ROOT}/{_check_name('robot', robot)}/@status/{_check_name('service', service)}/{_check_name('instance', instance)}"


def health_key(robot: str, service: str, instance: str) -> str:
    """Where a service puts its heartbeats (`bus_schema.samples.Heartbeat`), for its supervisor."""
    return f"{ROOT}/{_check_name('robot', robot)}/@health/{_check_name('service', service)}/{_check_name('instance', instance)}"


def active_key(robot: str, service: str) -> str:
    return f"{ROOT}/{_check_name('robot', robot)}/@active/{_check_name('service', service)}"


def ctl_key(robot: str, verb: str) -> str:
    """The launcher's control queryable for `verb` (swap): a request names a model, never free-form arguments."""
    if verb not in CTL_VERBS:
        raise KeyError_(f"unknown control verb {verb!r}; known: {', '.join(CTL_VERBS)}")
    return f"{ROOT}/{_check_name('robot', robot)}/@ctl/{verb}"


# ---- patterns (subscriptions, liveliness and status queries) ----------------------------
def data_pattern(robot: str = ANY) -> str:
    """Every data key of `robot` (never the '@' control plane)."""
    return f"{ROOT}/{_check_part('robot', robot)}/**"


def topic_pattern(robot: str, topic: str) -> str:
    """The key of `topic` for `robot` as a pattern: obs_as covers every kind (`obs_as/**`)."""
    if topic == "obs_as":
        return f"{ROOT}/{_check_part('robot', robot)}/obs_as/**"
    if topic not in TOPICS:
        raise KeyError_(f"unknown topic {topic!r}; known: {', '.join(TOPICS)}")
    return f"{ROOT}/{_check_part('robot', robot)}/{topic}"


def plane_pattern(robot: str, plane: str) -> str:
    """Everything under one control plane of `robot` (`rg/<robot>/@ctl/**`): ACL rules."""
    if plane not in PLANES:
        raise KeyError_(f"unknown control plane {plane!r}; known: {', '.join(PLANES)}")
    return f"{ROOT}/{_check_part('robot', robot)}/@{plane}/**"


def alive_pattern(robot: str = ANY, service: str = ANY, instance: str = ANY) -> str:
    return f"{ROOT}/{_check_part('robot', robot)}/@alive/{_check_part('service', service)}/{_check_part('instance', instance)}"


def status_pattern(robot: str = ANY, service: str = ANY, instance: str = ANY) -> str:
    return f"{ROOT}/{_check_part('robot', robot)}/@status/{_check_part('service', service)}/{_check_part('instance', instance)}"


def health_pattern(robot: str = ANY, service: str = ANY, instance: str = ANY) -> str:
    return f"{ROOT}/{_check_part('robot', robot)}/@health/{_check_part('service', service)}/{_check_part('instance', instance)}"


def active_pattern(robot: str = ANY, service: str = ANY) -> str:
    return f"{ROOT}/{_check_part('robot', robot)}/@active/{_check_part('service', service)}"


def parse_key(k: str) -> dict:
    """Split a key into its parts.

    Data keys give {'robot', 'topic', 'kind'}; @alive/@status/@health keys {'robot', 'plane',
    'service', 'instance'}; @active keys {'robot', 'plane', 'service'}; @ctl keys {'robot',
    'plane', 'verb'}. Anything else raises KeyError_.
    """
    parts = str(k).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise KeyError_(f"key {k!r} is not under '{ROOT}/<robot>/...'")
    robot = parts[1]
    _check_name("robot", robot)
    rest = parts[2:]
    if rest[0] in ("@alive", "@status", "@health") and len(rest) == 3:
        return {"robot": robot, "plane": rest[0][1:], "service": _check_name("service", rest[1]),
                "instance": _check_name("instance", rest[2])}
    if rest[0] == "@active" and len(rest) == 2:
        return {"robot": robot, "plane": "active", "service": _check_name("service", rest[1])}
    if rest[0] == "@ctl" and len(rest) == 2 and rest[1] in CTL_VERBS:
        return {"robot": robot, "plane": "ctl", "verb": rest[1]}
    if rest[0] == "obs_as" and len(rest) == 2:
        return {"robot": robot, "topic": "obs_as", "kind": _check_name("kind", rest[1])}
    if len(rest) == 1 and rest[0] in TOPICS and rest[0] != "obs_as":
        return {"robot": robot, "topic": rest[0], "kind": None}
    raise KeyError_(f"key {k!r}: unknown topic {'/'.join(rest)!r}; known: {', '.join(TOPICS)}"
                    f" (or @alive, @status, @health, @active, @ctl/{'|'.join(CTL_VERBS)})")


def data_topic(k: str) -> str:
    """The topic part of a data key, kind included: 'camera', 'obs_as/pioneer'."""
    p = parse_key(k)
    if "topic" not in p:
        raise KeyError_(f"key {k!r} is a control key, not a data key")
    return p["topic"] + (f"/{p['kind']}" if p["kind"] else "")


def rebase(k: str, robot: str) -> str:
    """Data key `k` under another robot name: rg/nao/obs -> rg/<robot>/obs."""
    p = parse_key(k)
    if "topic" not in p:
        raise KeyError_(f"key {k!r} is a control key, not a data key")
    return key(robot, p["topic"], p["kind"])


def parse_key_or_none(k: str) -> dict | None:
    """parse_key, or None for a key that is not part of the contract (a stranger's token)."""
    try:
        return parse_key(k)
    except KeyError_:
        return None
