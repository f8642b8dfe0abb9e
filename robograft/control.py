"""`robograft ps` and `robograft swap`: a running stack, found without flags.

Without `--connect` both look at the run files of the stacks running now
(:mod:`robograft.runs`); `--connect EP` asks the router at EP instead (a stack started on
another host, or by a program of its own). `swap SERVICE` without `--robot` picks the only
running robot whose stack has that service. When the robot asked for is not up, the
message lists the ones that are.

`--connect EP` reaches a secure router with `--access DIR` (a copy of a `robograft router
--secure` access directory, or a secure run's `<run>/access`: the launcher's credentials of
the robot) and a TLS one with `--tls DIR`; `robograft replay` takes the same two, as the role
that owns the keys it republishes (`credentials_file`).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from robograft.errors import NotRunning, UsageError, check_connect, parse_endpoint
from robograft.runs import LiveRun, human, live_runs


@dataclass
class Target:
    connect: str
    robot: str | None  # None: every robot at that router
    run: LiveRun | None = None
    auth: str | None = None  # with --connect: a credentials file from --access
    tls: str | None = None  # with --connect: --tls


def _robots_in(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.is_dir() and any(p.glob("*.json")))


def credentials_file(access_dir, robot: str | None, role: str, flag: str = "--access") -> tuple[str, str]:
    """(robot, the credentials file of `role`) in an access directory: a standalone router's
    (`<DIR>/<robot>/<role>.json`) or a secure run's (`<DIR>/<role>.json`); `robot` None takes
    the only robot it holds. Else a UsageError naming what is missing."""
    from services.runtime import session_credentials
    root = Path(access_dir)
    if not root.is_dir():
        raise UsageError(f"{flag} {access_dir}: no such directory (a copy of the one `robograft router --secure "
                         "--access-dir DIR` wrote, or a secure run's <run>/access)")
    robots = _robots_in(root)
    if (root / f"{role}.json").is_file() and not robots:  # a run's embedded router: one robot
        f = root / f"{role}.json"
    else:
        if robot is None:
            if len(robots) != 1:
                raise UsageError(f"{flag} {access_dir} holds credentials for "
                                 f"{', '.join(robots) or 'no robot'}: say which with --robot NAME")
            robot = robots[0]
        if robot not in robots:
            raise UsageError(f"{flag} {access_dir}: no credentials for robot {robot} (it has: "
                             f"{', '.join(robots) or 'none'})")
        f = root / robot / f"{role}.json"
    try:
        session_credentials(f)
    except ValueError as e:
        raise UsageError(f"{flag} {access_dir}: {e}") from None
    return robot, str(f.resolve())


def check_remote_flags(connect: str | None, access_dir, tls) -> None:
    """--access and --tls say how to reach the router of --connect: without it, the run files do."""
    for flag, v in (("--access", access_dir), ("--tls", tls)):
        if v is not None and connect is None:
            raise UsageError(f"{flag} {v} goes with --connect EP (a stack found through its run file brings "
                             "its own credentials and certificates)")
    if connect is not None:
        from robograft import access
        try:
            access.check_tls([connect], tls, "--connect")
        except access.AccessError as e:
            raise UsageError(str(e)) from None


def _none_running() -> NotRunning:
    return NotRunning("no stack is running. Start one with `robograft up pioneer` (or `robograft up nao`); "
                      "a stack started elsewhere is reached with --connect tcp/HOST:PORT")


def _up_list(runs: list[LiveRun]) -> str:
    return "; ".join(r.describe() for r in runs)


def find_targets(connect: str | None, robot: str | None, service: str | None = None, access_dir=None,
                 tls=None) -> list[Target]:
    """Where to ask: the router given (with the launcher's credentials of `access_dir` and the
    certificates of `tls`), else the running stacks (for `robot`, with `service`)."""
    if connect is not None:
        parse_endpoint(connect, "--connect")
    check_remote_flags(connect, access_dir, tls)
    if connect is not None:
        auth = None
        if access_dir is not None:
            from robograft.access import LAUNCHER
            robot, auth = credentials_file(access_dir, robot, LAUNCHER)
        check_connect(connect)
        return [Target(connect, robot, auth=auth, tls=str(tls) if tls else None)]
    runs = live_runs()
    if not runs:
        raise _none_running()
    if robot is not None:
        mine = [r for r in runs if r.robot == robot]
        if not mine:
            raise NotRunning(f"no stack for robot {robot!r} is running; up: {_up_list(runs)}")
        runs = mine
    if service is not None:
        having = [r for r in runs if service in r.services]
        if not having:
            raise NotRunning(f"no running stack has the service {service}; up: "
                             + "; ".join(f"{r.robot} ({', '.join(r.services)})" for r in runs))
        runs = having
    return [Target(r.connect, r.robot, r) for r in runs]


def _open(connect: str, run=None, auth=None, tls=None):
    """A client session to a stack; to a secure one with its launcher's credentials (the
    run's access directory, or the `up --access` copy its run file names, readable by whoever
    started it: robograft/access.py), over TLS with the certificates of its `up --tls`; or,
    with --connect, with the `auth` and `tls` given."""
    import zenoh

    from robograft import access
    from services.runtime import zenoh_config
    if run is not None:
        own = Path(run.run_dir) / "access" / f"{access.LAUNCHER}.json"
        auth = run.auth or (str(own) if own.exists() else None)
        tls = run.tls
    try:
        return zenoh.open(zenoh_config("client", connect=[connect], auth=auth, tls=tls))
    except zenoh.ZError:
        if not (auth or tls):
            raise  # explained as no router there
        raise NotRunning(f"cannot reach the router of {run.run_id if run else 'the stack'} at {connect}"
                         f"{access.refused_hint(auth, tls)}") from None


def _details(st: dict) -> list[str]:
    """`ps -v`: what a service's @status says beyond the counters."""
    out = [f"session {st.get('session', '?')}, episode {st.get('episode', '?')}, last tick {st.get('last_tick', '?')}, "
           f"processed {st.get('processed', 0)}, ready {st.get('ready')}"]
    if st.get("fatal"):
        out.append(f"FATAL: {st['fatal']}")
    cfg = st.get("config") or {}
    counters = cfg.get("counters")
    if counters:
        out.append("counters: " + ", ".join(f"{k} {v}" for k, v in counters.items()))
    rec = cfg.get("recording")
    if isinstance(rec, dict):
        out.append(f"recording {rec.get('path')}: {rec.get('records', 0)} records, {human(rec.get('bytes', 0))}"
                   + (f", FAULT {rec['fault']}" if rec.get("fault") else ""))
    rej = {k: n for k, n in (st.get("rejected") or {}).items() if n}
    if rej:
        out.append("rejected: " + ", ".join(f"{k} {n}" for k, n in rej.items()))
    sup = {k: n for k, n in (st.get("suppressed") or {}).items() if n}
    if sup:
        out.append("suppressed (standby): " + ", ".join(f"{k} {n}" for k, n in sup.items()))
    for e in (st.get("errors") or [])[-5:]:
        out.append(f"error: {e}")
    if st.get("active_from") not in (None, -1) or st.get("active_until") is not None:  # a swap's instance
        out.append(f"active from tick {st.get('active_from')} until {st.get('active_until')}")
    return out


def cmd_ps(args) -> int:
    from robograft.supervisor import format_ps, ps_rows
    targets = find_targets(args.connect, None if args.robot in (None, "*") else args.robot, access_dir=args.access,
                           tls=args.tls)
    found = 0
    parts: dict[tuple, list[Target]] = {}  # the parts of one stack over hosts share a router: list it once
    for t in targets:
        parts.setdefault((t.connect, t.robot), []).append(t)
    for ts in parts.values():
        t = ts[0]
        where = " + ".join(x.run.describe() for x in ts) if t.run else t.connect
        if t.run is not None:  # a run file: its launcher lives, but its router may not answer (starting, stuck)
            try:
                check_connect(t.connect)
            except NotRunning:
                print(f"{where}: its router does not answer at {t.connect}")
                continue
        with _open(t.connect, t.run, t.auth, t.tls) as s:
            rows = ps_rows(s, t.robot or "*")
        if not rows:
            print(f"{where}: no live services")
            continue
        print(f"{where}:")
        lines = format_ps(rows).splitlines()
        print(lines[0])
        for row, line in zip(rows, lines[1:]):
            found += 1
            print(line)
            if args.verbose and row["status"]:
                for detail in _details(row["status"]):
                    print(f"{'':<12}{detail}")
    if not found:
        return 1
    return 0


def _robots_with(session, service: str) -> list[str]:
    from bus_schema import alive_pattern, parse_key_or_none
    tokens = [parse_key_or_none(str(r.ok.key_expr))
              for r in session.liveliness().get(alive_pattern("*", service), timeout=2.0) if r.ok]
    return sorted({t["robot"] for t in tokens if t})


def cmd_swap(args) -> int:
    import msgpack

    from bus_schema import ctl_key
    if args.model is not None:
        from robograft.errors import check_model
        check_model(args.model, "--model", args.service,
                    {"action_mapper": ("modelled",), "adapter": ("geometric", "geometric-hold", "identity"), "controller": ("defined",)}.get(args.service, ()))
    targets = find_targets(args.connect, args.robot, service=None if args.connect else args.service,
                           access_dir=args.access, tls=args.tls)
    if len(targets) > 1:
        raise UsageError(f"{len(targets)} running stacks have a {args.service}: {_up_list([t.run for t in targets])}; "
                         "say which with --robot NAME")
    t = targets[0]
    req = {"service": args.service, "model": args.model, "timeout": args.timeout}
    with _open(t.connect, t.run, t.auth, t.tls) as s:
        robot = t.robot
        if robot is None:  # --connect without --robot: the only robot there with that service
            robots = _robots_with(s, args.service)
            if len(robots) != 1:
                raise (UsageError(f"robots with a {args.service} at {t.connect}: {', '.join(robots)}; say which with "
                                  "--robot NAME") if robots else
                       NotRunning(f"no live {args.service} at {t.connect}"))
            robot = robots[0]
        replies = list(s.get(ctl_key(robot, "swap"), payload=msgpack.packb(req), timeout=args.timeout + 10))
    oks = [msgpack.unpackb(r.ok.payload.to_bytes(), raw=False) for r in replies if r.ok is not None]
    if not oks:
        raise NotRunning(f"no stack answers {ctl_key(robot, 'swap')} at {t.connect} (is `robograft up {robot}` "
                         "running? `robograft ps` lists what is)")
    res = oks[0]
    if not res["ok"]:
        print(f"robograft: {res['error']}\nthe running {args.service} stays active", file=sys.stderr)
        return 1
    print(f"{robot} {res['service']}: {res['old']} -> {res['new']}, active from tick {res['from_tick']} "
          f"(ready in {res['ready_s']:.2f} s, swapped in {res['swap_s']:.2f} s)")
    return 0


def add_parsers(subparsers) -> None:
    ps = subparsers.add_parser("ps", help="list the live services of the running stack(s)")
    ps.add_argument("--connect", default=None,
                    help="a router to ask (tcp/HOST:PORT); default: every stack `robograft up` runs on this machine")
    ps.add_argument("--robot", default=None, help="only this robot's services; default: every robot")
    ps.add_argument("-v", "--verbose", action="store_true",
                    help="each service's @status details: session, ticks, timeouts, rejections, last errors")
    add_remote_flags(ps)
    ps.set_defaults(fn=cmd_ps)
    sw = subparsers.add_parser("swap", help="hot-swap a service of a running stack (adapter, controller, ...)")
    sw.add_argument("service", help="service role, e.g. adapter, controller or action_mapper")
    sw.add_argument("--robot", default=None,
                    help="the robot whose service to swap; default: the only running robot whose stack has it")
    sw.add_argument("--model", default=None, help="models/NAME (or a built-in: modelled, geometric) for the new instance")
    sw.add_argument("--connect", default=None,
                    help="the running stack's router (tcp/HOST:PORT); default: found from the running stacks")
    from robograft.options import positive_float
    sw.add_argument("--timeout", type=positive_float, default=30.0, help="seconds the new instance has to prove ready")
    add_remote_flags(sw)
    sw.set_defaults(fn=cmd_swap)


def add_remote_flags(p, role: str = "the launcher's") -> None:
    p.add_argument("--access", default=None, metavar="DIR",
                   help=f"with --connect: a copy of a secure router's access directory (or a secure run's "
                        f"<run>/access); {role} credentials of the robot there authenticate this session")
    p.add_argument("--tls", default=None, metavar="DIR",
                   help="with --connect tls/HOST:PORT: mutual TLS with DIR/ca.pem, cert.pem and key.pem")
