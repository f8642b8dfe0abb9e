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
from dataclasses import dataclass
from pathlib import Path

from bus_schema import plane_pattern, topic_pattern
from robograft.endpoints import connect_endpoint, host_of
from services.runtime import AUTH_ENV as ENV  # the variable naming a process's credentials file
SENSORS = ("camera", "pose", "joints")
OBSERVER = "observer"
LAUNCHER = "launcher"
_LOOPBACK_HOSTS = ("localhost", "::1", "[::1]")


class AccessError(ValueError):
    """A stack asked to listen openly beyond loopback, or a secure stack that cannot be one."""


def is_loopback(endpoint: str) -> bool:
    h = host_of(endpoint)
    return h.startswith("127.") or h in _LOOPBACK_HOSTS


SECURE_HOW = ("Add --secure (zenoh user/password and ACL: only the simulator puts sensors, only the action mapper "
              "cmd, only the launcher @ctl; observers read with <run>/access/observer.json5)")


def check_listen(endpoint: str, secure: bool, insecure: bool, flag: str = "--listen", how: str = SECURE_HOW) -> None:
    """Refuse an open listener beyond loopback, saying `how` to turn access control on."""
    if secure or insecure or is_loopback(endpoint):
        return
    raise AccessError(
        f"{flag} {endpoint} listens beyond loopback ({host_of(endpoint)}), where anyone who reaches it "
        f"could put rg/<robot>/cmd, stop services or start swaps. {how}, or --insecure on a private network "
        "you trust.")


def _rule(rid: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": "deny", "flows": ["ingress"], "messages": messages, "key_exprs": keys}


OWNERS = {"camera": ("simulator",), "pose": ("simulator",), "joints": ("simulator",), "obs": ("detector",),
          "obs_as": ("adapter",), "decision": ("controller", "explorer"), "head_cmd": ("gaze",),
          "cmd": ("action_mapper", "explorer")}
"""who may put each data key of a robot (the explorer of `robograft explore` stands in for the
controller, or for the controller and mapper); events stay open to the services (a fault is any
service's), the launcher believing an episode's events from the active simulator only"""


@dataclass(frozen=True)
class Layout:
    """Where a bus's credentials live and what its users are called.

    A run's embedded router (`up --secure`) serves one robot: users are the roles (a
    service's name, `launcher`, `observer`), `<root>/<role>.json`. A standalone router
    (`robograft router --secure`) may serve several: users are `<robot>.<role>` in
    `<root>/<robot>/<role>.json` (the same service of two robots holds two rights), with one
    `observer` reading every robot's keys. Both have `<root>/users.txt` (the router's
    dictionary), `acl.json` and `observer.json5`."""
    root: Path
    stacks: dict  # robot -> its services
    per_robot: bool = False

    def roles(self, robot: str) -> list[str]:
        return sorted(set(self.stacks[robot]) | {LAUNCHER, OBSERVER})

    def user(self, robot: str, role: str) -> str:
        return role if role == OBSERVER or not self.per_robot else f"{robot}.{role}"

    def file(self, robot: str, role: str) -> Path:
        return self.root / (robot if self.per_robot and role != OBSERVER else "") / f"{role}.json"

    def users(self) -> dict[str, tuple[str, str]]:
        """user -> (robot, role)"""
        return {self.user(r, role): (r, role) for r in sorted(self.stacks) for role in self.roles(r)}


def acl_of(layout: Layout) -> dict:
    """A router's access_control section (deny rules over a default allow for authenticated
    sessions: anyone else cannot open a session at all). On each robot's keys, every user but
    the owner is denied: another robot's simulator cannot put this robot's camera either."""
    everyone = sorted(layout.users())
    rules, who = [], {}
    for robot in sorted(layout.stacks):
        pre = f"{robot}:" if layout.per_robot else ""
        others = lambda owners: [u for u in everyone if u not in {layout.user(robot, o) for o in owners}]  # noqa: E731
        for topic, owners in OWNERS.items():
            rid = f"{pre}put-{topic}"
            rules.append(_rule(rid, ["put", "delete"], [topic_pattern(robot, topic)]))
            who[rid] = others(owners)
        rules += [_rule(f"{pre}control", ["query"], [plane_pattern(robot, "ctl"), plane_pattern(robot, "status")]),
                  _rule(f"{pre}control-queryable", ["declare_queryable"], [plane_pattern(robot, "ctl")])]
        who[f"{pre}control"] = who[f"{pre}control-queryable"] = others((LAUNCHER,))
    rules.append(_rule("read-only", ["put", "delete", "query", "declare_queryable", "liveliness_token"], ["**"]))
    who["read-only"] = [OBSERVER]
    subjects, policies = [], []
    for rid, users in who.items():
        if not users:
            continue
        subjects.append({"id": f"denied-{rid}", "usernames": users})
        policies.append({"rules": [rid], "subjects": [f"denied-{rid}"]})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects,
            "policies": policies}


def acl(robot: str, services: list[str]) -> dict:
    """The ACL of one robot's stack on its run's embedded router."""
    return acl_of(Layout(Path("."), {robot: services}))


def _write_private(path: Path, text: str) -> None:
    """Write `text` to `path`, mode 0600, whole or not at all: a part starting while its router
    restarts on the same directory reads the old file or the new one, never an empty one
    (seen in a chaos run: `launcher.json: not JSON` from a file truncated for rewriting)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _private_dir(d: Path) -> None:
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)


def _passwords_in(users_txt: Path) -> dict[str, str]:
    """The passwords a dictionary already holds (a standalone router restarted keeps them, so
    the parts on other hosts need no new copy)."""
    if not users_txt.exists():
        return {}
    out = {}
    for line in users_txt.read_text().splitlines():
        user, sep, pw = line.partition(":")
        if sep and user and pw:
            out[user] = pw
    return out


def write(layout: Layout, endpoint: str, tls_dir=None) -> Path:
    """Write the credentials of `layout` (new passwords for users it does not hold yet), its
    ACL and the observer's client configuration; returns its root."""
    d = layout.root
    if d.is_dir() and any(d.iterdir()) and not (d / "users.txt").exists():
        # Its modes are about to become 0700/0600: only for a directory of credentials.
        raise AccessError(f"--access-dir {d}: the directory holds other files and no users.txt; give a new or "
                          "empty directory, or one a router wrote")
    _private_dir(d)
    old = _passwords_in(d / "users.txt")
    users = layout.users()
    passwords = {u: old.get(u) or secrets.token_urlsafe(18) for u in users}
    _write_private(d / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    for u, (robot, role) in users.items():
        f = layout.file(robot, role)
        _private_dir(f.parent)
        _write_private(f, json.dumps({"user": u, "password": passwords[u]}))
    observer = {"mode": "client", "connect": {"endpoints": [connect_endpoint(endpoint)]},
                "scouting": {"multicast": {"enabled": False}},
                "transport": {"auth": {"usrpwd": {"user": OBSERVER, "password": passwords[OBSERVER]}}}}
    if tls_dir is not None:
        from services.runtime import tls_config
        observer["transport"]["link"] = {"tls": tls_config(tls_dir)}
    _write_private(d / "observer.json5", json.dumps(observer, indent=1))
    _write_private(d / "acl.json", json.dumps(acl_of(layout), indent=1))
    return d


def create(run_dir: Path, robot: str, services: list[str], endpoint: str) -> Path:
    """Write a run's credentials and the observer's client configuration; returns the directory."""
    return write(Layout(Path(run_dir) / "access", {robot: services}), endpoint)


def router_entries(access_dir: Path) -> list[tuple[str, str]]:
    """(config key, JSON5 value) pairs that make a router of this run's access."""
    return [("transport/auth/usrpwd", json.dumps({"dictionary_file": str(Path(access_dir) / "users.txt")})),
            ("access_control", (Path(access_dir) / "acl.json").read_text())]


def role_file(access_dir: Path | None, role: str) -> str | None:
    """The credentials file of `role` in a run's (or a part's) access directory; None for an open stack."""
    return None if access_dir is None else str((Path(access_dir) / f"{role}.json").resolve())


def env_for(access_dir: Path | None, role: str) -> dict:
    """The environment entry that hands `role` its credentials (nothing for an open stack)."""
    return {} if access_dir is None else {ENV: role_file(access_dir, role)}


def part_access(access_dir, robot: str, roles: list[str]) -> Path:
    """The directory of `robot`'s credentials in a standalone router's access directory (a
    copy on this host), every role of `roles` and the launcher readable there; else an
    AccessError naming what is missing."""
    from services.runtime import session_credentials
    root = Path(access_dir)
    if not root.is_dir():
        raise AccessError(f"--access {access_dir}: no such directory (copy the one `robograft router --secure "
                          "--access-dir DIR` wrote to this host)")
    d = root / robot
    if not d.is_dir():
        has = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise AccessError(f"--access {access_dir}: no credentials for robot {robot} (it has: {', '.join(has) or 'none'}); "
                          f"start the router with --stack {robot}")
    for role in [LAUNCHER, *roles]:
        try:
            session_credentials(d / f"{role}.json")
        except ValueError as e:
            raise AccessError(f"--access {access_dir}: {e}") from None
    return d


def check_tls(endpoints: list[str], tls_dir, flag: str) -> None:
    """`tls/` endpoints come with a certificates directory, and one comes with them; its
    files are there and PEM (else the file is named)."""
    from services.runtime import TLS_FILES, tls_config
    tls_eps = [ep for ep in endpoints if ep.startswith("tls/")]
    if tls_dir is None:
        if tls_eps:
            raise AccessError(f"{flag} {tls_eps[0]} is a TLS endpoint: give --tls DIR ({', '.join(TLS_FILES)}; "
                              "README 'Across hosts' makes them)")
        return
    if not tls_eps:
        raise AccessError(f"--tls {tls_dir}: {flag} {', '.join(endpoints)} has no tls/HOST:PORT endpoint "
                          "(TLS runs on tls/ links only)")
    try:
        tls_config(tls_dir)
    except ValueError as e:
        raise AccessError(str(e)) from None


def refused_what(auth, tls) -> str:
    """What a router may refuse of a session that brings credentials or a certificate."""
    return " or ".join(w for w, given in (
        ("credentials (--access: a copy of the router's access directory as it is now?)", auth),
        ("certificate (--tls: signed by the router's CA?)", tls)) if given)


def refused_hint(auth, tls) -> str:
    """What else a router that does not answer may be doing (zenoh reports a refused session
    as one it could not connect)."""
    what = refused_what(auth, tls)
    return f", or it refused this session's {what}" if what else ""
