"""A standalone zenoh router: the meeting point of one stack spread over several hosts.

`robograft router --listen tcp/0.0.0.0:7447` runs it on one host; every other host runs its
part of the stack against it with `robograft up ROBOT --connect tcp/<router host>:7447
--only svc1,svc2` (see robograft/hosts.py). The router carries no robograft logic: it routes
samples, queries and liveliness between the parts, so a part can start, stop or move to
another host without the others being told. (zenoh-python has no zenohd; a session opened
in router mode is one, as the launcher's embedded router is.)

`--secure --access-dir DIR` gives it what `up --secure` gives the embedded router
(robograft/access.py): user/password authentication and the ACL, for the robots of the
stacks it serves (`--stack`, default pioneer), with the credentials in DIR, which each host
gets a copy of (`up ROBOT --connect EP --access DIR`). DIR outlives the router: started again
on it, the router keeps its passwords, so the copies stay good. `--tls DIR` makes its
`tls/HOST:PORT` listeners mutual TLS with DIR's ca.pem, cert.pem and key.pem.
"""
from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

import zenoh

from services.runtime import zenoh_config


def open_router(listen: list[str], cfg=(), access_dir: Path | None = None, tls=None) -> zenoh.Session:
    """A zenoh session in router mode listening on `listen` (multicast scouting off: parts
    find the router they are given, never a stranger's on the same LAN); held to the
    credentials and ACL in `access_dir` when given, its TLS links to the certificates in `tls`."""
    from robograft.access import router_entries
    if not listen:
        raise ValueError("a router needs at least one --listen endpoint, e.g. tcp/0.0.0.0:7447")
    entries = [f"{k}:{v}" for k, v in router_entries(access_dir)] if access_dir is not None else []
    conf = zenoh_config("router", listen=list(listen), extra=[*entries, *cfg], tls=tls)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        from robograft.errors import zenoh_words
        raise RuntimeError(f"cannot listen on {', '.join(listen)}: {zenoh_words(str(e))}") from None


def served_stacks(names: list[str]) -> dict[str, list[str]]:
    """robot -> the services of the stacks named (two stacks of one robot: the union)."""
    from robograft.errors import check_stack
    out: dict[str, list[str]] = {}
    for name in names:
        spec = check_stack(name, "--stack")
        robot = spec.get("robot", "pioneer")
        out[robot] = sorted(set(out.get(robot, [])) | {s["name"] for s in spec["services"]})
    return out


def cmd_router(args) -> int:
    from robograft import access
    from robograft.errors import UsageError, parse_endpoint
    for ep in args.listen:
        parse_endpoint(ep, "--listen")
    if args.secure != (args.access_dir is not None):
        raise UsageError("--secure and --access-dir DIR go together: DIR is where the router writes the "
                         "credentials and ACL that each host gets a copy of")
    if args.stack and not args.secure:
        raise UsageError("--stack names the robots whose roles a --secure router holds; without --secure it "
                         "serves any robot as it is")
    try:
        access.check_tls(args.listen, args.tls, "--listen")
        for ep in args.listen:  # mutual TLS keeps out hosts without a certificate of the CA
            access.check_listen(ep, secure=args.secure or ep.startswith("tls/"), insecure=args.insecure, how=(
                "Add --secure --access-dir DIR (zenoh user/password and ACL for the robots of --stack: only the "
                "simulator puts sensors, only the action mapper cmd, only the launcher @ctl), listen on "
                "tls/HOST:PORT with --tls DIR (mutual TLS: only hosts with a certificate of your CA)"))
    except access.AccessError as e:
        print(f"robograft router: {e}", file=sys.stderr)
        return 2
    acc = None
    if args.secure:
        stacks = served_stacks(args.stack or ["pioneer"])
        acc = access.write(access.Layout(Path(args.access_dir), stacks, per_robot=True), args.listen[0], args.tls)
    stop = threading.Event()
    got: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda n, _f: (got.append(n), stop.set()))
    session = open_router(args.listen, args.cfg, acc, args.tls)
    try:
        # The line a test or an orchestrator waits for before starting the parts.
        print(f"router listening on {', '.join(args.listen)} (zid {session.info.zid()})", flush=True)
        if acc is not None:
            print(f"credentials for {', '.join(stacks)} in {acc}: copy it to each host and run "
                  f"`robograft up ROBOT --connect EP --access {acc}`; observers read with {acc / 'observer.json5'}",
                  file=sys.stderr, flush=True)
        stop.wait()
    finally:
        session.close()
    print("router stopped", file=sys.stderr)
    return 128 + got[0] if got else 0  # as the shell reports a process a signal ended: 143 for SIGTERM


def add_parser(sub) -> None:
    p = sub.add_parser("router", help="a standalone zenoh router for a stack spread over hosts")
    p.add_argument("--listen", action="append", required=True, metavar="EP",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7447 (repeatable)")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", help="zenoh config entry, VALUE as JSON5")
    p.add_argument("--secure", action="store_true",
                   help="user/password and ACL, as `up --secure`: credentials written to --access-dir for the "
                        "robots of --stack (only the simulator puts sensors, only the action mapper cmd, only "
                        "the launcher @ctl)")
    p.add_argument("--access-dir", default=None, metavar="DIR",
                   help="with --secure: where the credentials go (kept if there: a router restarted on it keeps "
                        "its passwords); copy DIR to each host, `up ROBOT --connect EP --access DIR`")
    p.add_argument("--stack", action="append", default=None, metavar="NAME",
                   help="with --secure: a stack whose robot the router serves (repeatable; default pioneer)")
    p.add_argument("--tls", default=None, metavar="DIR",
                   help="mutual TLS on tls/ endpoints with DIR/ca.pem, cert.pem (naming this host) and key.pem")
    p.add_argument("--insecure", action="store_true",
                   help="listen beyond loopback without access control (a private network you trust; "
                        "refused otherwise)")
    p.set_defaults(fn=cmd_router)
