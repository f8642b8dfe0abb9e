"""Who may do what on a stack's bus: zenoh's user/password authentication and ACL (issue 12, item 6).

On loopback the bus is open (development). A router that listens anywhere else is refused unless
the stack runs `--secure` or the user says `--insecure` (a private network they trust), as
Jupyter and Redis refuse to listen openly by default.

`--secure` (client sessions only: peers talk to each other directly, past the router's ACL):

* every service, the launcher and one observer get a user name (the service's name) and a
  random password, fresh for every run, in `<run>/access/` (mode 0600): `users.txt` is the
  router's dictionary, `<role>.json` a role's credentials, handed to its process by the
  environment variable `RG_ZENOH_AUTH` (its path; never on a command line `ps` shows);
* the embedded router accepts no session without a name and password of that run, and its ACL
  denies, on what it receives:
    - `put`/`delete` on each data key to all but its producer (`OWNERS`): camera, pose and
      joints the simulator's, obs the detector's, obs_as the adapter's, decision the
      controller's, head_cmd the gaze's, cmd the action mapper's;
    - queries of `rg/<robot>/@ctl/**` and `@status/**` (a swap; `?cmd=stop`) and declaring a
      queryable on `@ctl/**` to all but the launcher;
    - to the observer every put, delete, query, queryable and liveliness token: it reads;
* `<run>/access/observer.json5` is a zenoh client configuration with the observer's
  credentials and the router's endpoint: any zenoh client opens it (`zenoh.Config.from_file`)
  and reads the run's samples; `robograft ps` and `swap` use the launcher's credentials from the
  run's directory (found through its run file).

The ACL is enforced by the router on what reaches it; a sample a session puts is still
delivered to that session's own subscribers (zenoh delivers locally first).
"""
from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from services.runtime import AUTH_ENV as ENV  # the variable naming a process's credentials file
SENSORS = ("camera", "pose", "joints")
OBSERVER = "observer"
LAUNCHER = "launcher"
_LOOPBACK_HOSTS = ("localhost", "::1", "[::1]")


class AccessError(ValueError):
    """A stack asked to listen openly beyond loopback, or a secure stack that cannot be one."""


def host_of(endpoint: str) -> str:
    """`tcp/HOST:PORT` -> HOST (brackets kept off an IPv6 host)."""
    rest = endpoint.split("/", 1)[-1]
    host = rest.rsplit(":", 1)[0] if ":" in rest else rest
    return host.strip("[]")


def is_loopback(endpoint: str) -> bool:
    h = host_of(endpoint)
    return h.startswith("127.") or h in _LOOPBACK_HOSTS


def check_listen(endpoint: str, secure: bool, insecure: bool, flag: str = "--listen") -> None:
    """Refuse an open listener beyond loopback, saying how to turn access control on."""
    if secure or insecure or is_loopback(endpoint):
        return
    raise AccessError(
        f"{flag} {endpoint} listens beyond loopback ({host_of(endpoint)}), where anyone who reaches it "
        "could put rg/<robot>/cmd, stop services or start swaps. Add --secure (zenoh user/password and "
        "ACL: only the simulator puts sensors, only the action mapper cmd, only the launcher @ctl; "
        "observers read with <run>/access/observer.json5), or --insecure on a private network you trust.")


def _rule(rid: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": "deny", "flows": ["ingress"], "messages": messages, "key_exprs": keys}


OWNERS = {"camera": ("simulator",), "pose": ("simulator",), "joints": ("simulator",), "obs": ("detector",),
          "obs_as/**": ("adapter",), "decision": ("controller", "explorer"), "head_cmd": ("gaze",),
          "cmd": ("action_mapper", "explorer")}
"""who may put each data key of a robot (the explorer of `robograft explore` stands in for the
controller, or for the controller and mapper); events stay open to the services (a fault is any
service's), the launcher believing an episode's events from the active simulator only"""


def acl(robot: str, services: list[str]) -> dict:
    """The router's access_control section for one robot's stack (deny rules over a default
    allow for authenticated sessions: anyone else cannot open a session at all)."""
    roles = sorted(set(services) | {LAUNCHER, OBSERVER})
    others = lambda owners: [r for r in roles if r not in owners]  # noqa: E731
    r = f"rg/{robot}"
    rules, who = [], {}
    for topic, owners in OWNERS.items():
        rid = f"put-{topic.split('/')[0]}"
        rules.append(_rule(rid, ["put", "delete"], [f"{r}/{topic}"]))
        who[rid] = others(owners)
    rules += [_rule("control", ["query"], [f"{r}/@ctl/**", f"{r}/@status/**"]),
              _rule("control-queryable", ["declare_queryable"], [f"{r}/@ctl/**"]),
              _rule("read-only", ["put", "delete", "query", "declare_queryable", "liveliness_token"], ["**"])]
    who["control"] = who["control-queryable"] = others((LAUNCHER,))
    who["read-only"] = [OBSERVER]
    subjects, policies = [], []
    for rid, users in who.items():
        if not users:
            continue
        subjects.append({"id": f"denied-{rid}", "usernames": users})
        policies.append({"rules": [rid], "subjects": [f"denied-{rid}"]})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects,
            "policies": policies}


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def create(run_dir: Path, robot: str, services: list[str], endpoint: str) -> Path:
    """Write a run's credentials and the observer's client configuration; returns the directory."""
    d = Path(run_dir) / "access"
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    roles = sorted(set(services) | {LAUNCHER, OBSERVER})
    passwords = {role: secrets.token_urlsafe(18) for role in roles}
    _write_private(d / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    for role, pw in passwords.items():
        _write_private(d / f"{role}.json", json.dumps({"user": role, "password": pw}))
    from robograft.errors import connect_endpoint
    observer = {"mode": "client", "connect": {"endpoints": [connect_endpoint(endpoint)]},
                "scouting": {"multicast": {"enabled": False}},
                "transport": {"auth": {"usrpwd": {"user": OBSERVER, "password": passwords[OBSERVER]}}}}
    _write_private(d / "observer.json5", json.dumps(observer, indent=1))
    _write_private(d / "acl.json", json.dumps(acl(robot, services), indent=1))
    return d


def router_entries(access_dir: Path) -> list[tuple[str, str]]:
    """(config key, JSON5 value) pairs that make a router of this run's access."""
    return [("transport/auth/usrpwd", json.dumps({"dictionary_file": str(Path(access_dir) / "users.txt")})),
            ("access_control", (Path(access_dir) / "acl.json").read_text())]


def env_for(access_dir: Path | None, role: str) -> dict:
    """The environment entry that hands `role` its credentials (nothing for an open stack)."""
    return {} if access_dir is None else {ENV: str(Path(access_dir) / f"{role}.json")}
