"""One stack across hosts: each host runs a part of it against a standalone router.

    host R:  robograft router --listen tcp/0.0.0.0:7447
    host A:  robograft up pioneer --connect tcp/R:7447 --only recorder,simulator
    host B:  robograft up pioneer --connect tcp/R:7447 --only detector,controller,action_mapper

Each part's launcher starts and stops only its own services; they find the others through
the router. The part holding the simulator runs the episodes, prints the table and stops the
run as a whole stack does: simulator first, then a drain that waits for every live service,
on any host, to have handled what it was sent. A part without the simulator serves until
the run has ended: it has seen the simulator's `run_end` (or the simulator, once seen, is
gone), and no simulator or recorder of another part is alive any more, so its services'
last outputs are in the other part's recording before they stop.

Every part names its services' instances after the service, as one launcher does; so the
events of another part's simulator (instance `simulator`) are believed here too.
"""
from __future__ import annotations

import os
import socket
import sys
import time
from pathlib import Path

from bus_schema import alive_pattern, parse_key_or_none
from robograft.endpoints import join, split_endpoint
from robograft.stackfile import StackError

# Values of a model argument that are built into a service (no file): `--policy defined`,
# `--model geometric|identity|modelled`. Anything else is a models/NAME pair on disk.
BUILT_IN_MODELS = {"defined", "geometric", "geometric-hold", "identity", "modelled"}


class PartError(RuntimeError):
    pass


def check_only(spec: dict, only) -> list[str]:
    """The services of the part, in the stack file's order; every name must be in the stack."""
    names = [s["name"] for s in spec["services"]]
    if only is None:
        return names
    wanted = [o for o in (only.split(",") if isinstance(only, str) else only) if o]
    unknown = [o for o in wanted if o not in names]
    if unknown or not wanted:
        raise PartError(f"--only {','.join(wanted) or '(nothing)'}: the stack {spec.get('robot', '?')} has no service "
                        f"{', '.join(unknown) or '(none given)'} (its services: {', '.join(names)})")
    return [n for n in names if n in wanted]


def open_client(connect: str, timeout: float, quiet: bool = False, auth=None, tls=None):
    """A client session of the router at `connect` (authenticated with the credentials file
    `auth`, its TLS links with the certificates in `tls`, when given), waiting up to `timeout` s
    for the router to come up: a part (a container) may well start before the router does."""
    import time

    import zenoh

    from robograft.access import refused_hint, refused_what
    from robograft.endpoints import NotRunning, check_connect
    from services.runtime import zenoh_config
    conf = lambda: zenoh_config("client", connect=[connect], auth=auth, tls=tls)  # noqa: E731 - a Config opens once
    t_end = time.monotonic() + timeout
    told = quiet
    refusals = 0
    while True:
        try:
            return zenoh.open(conf())
        except zenoh.ZError as e:
            if auth or tls:
                # zenoh's words are the same for a router not up and one that refuses this part: a
                # router whose port answers, three times running, is one that refuses.
                try:
                    check_connect(connect)
                    refusals += 1
                except NotRunning:
                    refusals = 0
                if refusals >= 3:
                    raise PartError(f"the router at {connect} answers but refuses this part's "
                                    f"{refused_what(auth, tls)}") from None
            if time.monotonic() > t_end:
                raise PartError(f"no router at {connect} after {timeout:.0f} s{refused_hint(auth, tls)} (start one "
                                f"with `robograft router --listen EP`): {e}") from None
        if not told and not refusals:
            print(f"waiting for the router at {connect}", file=sys.stderr)
            told = True
        time.sleep(0.1)  # the router is not up yet: try again


def peer_listen(stack) -> str:
    """Where a peer session of `stack` listens: `stack.peer_listen` when given, else port 0 on
    the host of the router endpoint (loopback by default), so a peer is reachable from where
    the router is."""
    if stack.peer_listen:
        return stack.peer_listen
    proto, host, _ = split_endpoint(stack.connect or stack.endpoint)
    return join(proto, host.strip("[]") or "127.0.0.1", 0)


def model_value(svc: dict, cmd: list[str]) -> str | None:
    """The model a service is started with: the last value of its `model_arg` in `cmd`."""
    flag = svc.get("model_arg")
    if not flag or flag not in cmd:
        return None
    i = len(cmd) - 1 - cmd[::-1].index(flag)
    return cmd[i + 1] if i + 1 < len(cmd) else None


def check_model_here(svc: dict, cmd: list[str]) -> None:
    """A model a service is to load must be on this host: a part started on a host without it
    (or a swap asked of it) fails here, saying so, instead of as a service that dies at load."""
    from services.learned import model_exists
    m = model_value(svc, cmd)
    if m is None or m in BUILT_IN_MODELS or model_exists(m):
        return
    raise PartError(f"{svc['name']}: model {m!r} is not on this host ({socket.gethostname()}, in {Path.cwd()}): "
                    f"expected {Path(m).with_suffix('')}.pt and .json there. Copy the pair to this host, or run "
                    f"{svc['name']} (--only) on the host that has it")


def swap_is_elsewhere(stack, q) -> bool:
    """Whether a swap query asks for a service of the stack that another host's part runs."""
    try:
        import msgpack
        service = msgpack.unpackb(q.payload.to_bytes(), raw=False).get("service")
    except Exception:  # noqa: BLE001 - a bad request: this launcher answers it with the error
        return False
    return service not in stack.only and service in {s["name"] for s in stack.spec["services"]}


def missing_model_note(spec: dict, proc) -> str:
    """For a swap's new instance that died: a line saying its model is not on this host, if so."""
    svc = next((s for s in spec["services"] if s["name"] == proc.name), None)
    try:
        if svc is not None:
            check_model_here(svc, [str(a) for a in proc.popen.args])
    except PartError as e:
        return f"\n{e}"
    return ""


REMIND_ENV = "RG_REMIND_S"
"""seconds between a part's reminders that it has seen no simulator (default 30)"""


def remind_interval() -> float:
    """RG_REMIND_S as seconds (> 0, finite; default 30), or a PartError naming the variable."""
    raw = os.environ.get(REMIND_ENV, "30")
    try:
        v = float(raw)
    except ValueError:
        v = float("nan")
    if not (0 < v < float("inf")):
        raise PartError(f"{REMIND_ENV}={raw!r}: seconds between reminders, a number above 0")
    return v


GONE_S = 15.0
"""seconds a simulator once seen must stay without a token before a part takes the run as ended
without its run_end: longer than a router restart or a cut link takes to heal"""


def serve_until_run_end(stack, poll: float = 0.5, quiet: bool = False, timeout: float | None = None,
                        remind_s: float | None = None) -> str:
    """Keep a part without the simulator running until the run has ended; returns how it ended.
    While no simulator of the robot has been seen it says so every `remind_s` seconds (the
    part with it may not have been started, or started against another router); after
    `timeout` seconds (`--run-timeout`) it gives up with a StackError."""
    remind_s = remind_s or remind_interval()
    own = set(stack.only)
    watch = {"simulator", "recorder"} - own  # the parts that end the run, and record it
    ended, seen, gone_since = None, set(), None
    t0 = next_reminder = time.monotonic()
    next_reminder += remind_s
    if not quiet:
        print(f"[{stack.robot}] serving {', '.join(stack.only)}; waiting for the run's end", file=sys.stderr)
    while True:
        now = time.monotonic()
        if timeout is not None and now - t0 > timeout:
            raise StackError(f"run did not finish within {timeout:g} s"
                             + ("" if "simulator" in seen else f" (no simulator of rg/{stack.robot} was ever seen "
                                f"at {stack.connect or stack.endpoint})"))
        if "simulator" not in seen and "simulator" not in own and now >= next_reminder:
            print(f"[{stack.robot}] no simulator of rg/{stack.robot} at {stack.connect or stack.endpoint} after "
                  f"{now - t0:.0f} s: start the part with it (`robograft up {stack.robot} --connect ... --only "
                  "simulator,...`) against the same router", file=sys.stderr)
            next_reminder = now + remind_s
        ev = stack.next_event(poll)
        if ev is not None and ev["event"] == "run_end":
            ended = ended or "run_end"
        stack.check_processes()
        alive = {t["service"] for t in (parse_key_or_none(str(r.ok.key_expr)) for r in
                 stack.session.liveliness().get(alive_pattern(stack.robot), timeout=2.0) if r.ok) if t}
        seen |= alive & watch
        if "simulator" in alive:
            gone_since = None
        elif "simulator" in seen and gone_since is None:
            gone_since = now
        # A simulator whose token is gone for a moment may be rejoining a restarted router (or
        # a link back up): gone only once it stays gone (issue 27).
        if ended is None and gone_since is not None and now - gone_since >= GONE_S:
            ended = "simulator gone"
        if ended is not None and not (alive & watch):
            return ended


def describe_end(stack, how: str) -> str:
    return f"{stack.robot}: {', '.join(stack.only)} served until the run ended ({how})"
