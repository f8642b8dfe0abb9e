"""A standalone zenoh router: the meeting point of one stack spread over several hosts.

`robograft router --listen tcp/0.0.0.0:7447` runs it on one host; every other host runs its
part of the stack against it with `robograft up ROBOT --connect tcp/<router host>:7447
--only svc1,svc2` (see robograft/hosts.py). The router carries no robograft logic: it routes
samples, queries and liveliness between the parts, so a part can start, stop or move to
another host without the others being told. (zenoh-python has no zenohd; a session opened
in router mode is one, as the launcher's embedded router is.)
"""
from __future__ import annotations

import signal
import sys
import threading

import zenoh

from services.runtime import zenoh_config


def open_router(listen: list[str], cfg=()) -> zenoh.Session:
    """A zenoh session in router mode listening on `listen` (multicast scouting off: parts
    find the router they are given, never a stranger's on the same LAN)."""
    if not listen:
        raise ValueError("a router needs at least one --listen endpoint, e.g. tcp/0.0.0.0:7447")
    try:
        return zenoh.open(zenoh_config("router", listen=list(listen), extra=cfg))
    except zenoh.ZError as e:
        raise RuntimeError(f"cannot listen on {', '.join(listen)}: {e}") from None


def cmd_router(args) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    from robograft.access import AccessError, check_listen
    try:
        for ep in args.listen:
            check_listen(ep, secure=False, insecure=args.insecure)
    except AccessError as e:
        print(f"robograft router: {e} (a standalone router has no --secure yet: parts on other hosts would "
              "need the run's credentials)", file=sys.stderr)
        return 2
    session = open_router(args.listen, args.cfg)
    try:
        # The line a test or an orchestrator waits for before starting the parts.
        print(f"router listening on {', '.join(args.listen)} (zid {session.info.zid()})", flush=True)
        stop.wait()
    finally:
        session.close()
    print("router stopped", file=sys.stderr)
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("router", help="a standalone zenoh router for a stack spread over hosts")
    p.add_argument("--listen", action="append", required=True, metavar="EP",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", help="zenoh config entry, VALUE as JSON5")
    p.add_argument("--insecure", action="store_true",
                   help="listen beyond loopback without access control (a private network you trust; "
                        "refused otherwise)")
    p.set_defaults(fn=cmd_router)
