"""Zenoh endpoints (`tcp/HOST:PORT`), read in one place, and the two words for what goes wrong
that every command uses: :class:`UsageError` and :class:`NotRunning`.

A leaf: it imports nothing of the project, so the launcher, the access control, the parts of a
stack across hosts and the run files all read endpoints the same way without importing each
other (robograft.errors re-exports these names for the CLI's checks).
"""
from __future__ import annotations

import errno
import re
import socket

ENDPOINT_FORM = "tcp/HOST:PORT"
_PROTOCOLS = ("tcp", "udp", "tls", "quic")
_HOST = re.compile(r"\[[0-9a-fA-F:.]+\]|[^/:\[\]]+")
_PORT = re.compile(r"\d{1,5}")


class UsageError(ValueError):
    """An argument the command cannot take: exit code 2."""
    exit_code = 2


class NotRunning(RuntimeError):
    """Nothing answers where the command looked (no stack, no router): exit code 1."""
    exit_code = 1


def split_endpoint(ep: str) -> tuple[str, str, str]:
    """'proto/HOST:PORT' -> ('proto', 'HOST', 'PORT') as written (an IPv6 host in its brackets),
    nothing checked; a part that is not there is ''."""
    proto, _, addr = ep.partition("/") if "/" in ep else ("", "", ep)
    host, _, port = addr.rpartition(":") if ":" in addr else (addr, "", "")
    return proto, host, port


def host_of(endpoint: str) -> str:
    """`tcp/HOST:PORT` -> HOST (brackets kept off an IPv6 host)."""
    return split_endpoint(endpoint)[1].strip("[]")


def join(proto: str, host: str, port: int | str) -> str:
    """(protocol, host, port) -> the endpoint, an IPv6 host in brackets."""
    return f"{proto}/{'[' + host + ']' if ':' in host else host}:{port}"


def parse_endpoint(ep: str, flag: str, any_port: bool = False) -> tuple[str, str, int]:
    """(protocol, host, port) of a zenoh endpoint such as tcp/127.0.0.1:7447; port 0 (the
    system picks one) only with `any_port`."""
    proto, host, port = split_endpoint(ep or "")
    well_formed = proto in _PROTOCOLS and _HOST.fullmatch(host) and _PORT.fullmatch(port)
    if not well_formed or not (0 if any_port else 1) <= int(port) < 65536:
        hint = f"tcp/127.0.0.1:{ep}" if (ep or "").isdigit() else "tcp/127.0.0.1:7447"
        raise UsageError(f"{flag} {ep!r} is not an endpoint: the form is {ENDPOINT_FORM}, e.g. {hint}")
    return proto, host.strip("[]"), int(port)


def reachable_host(host: str) -> str:
    """Where to connect to a router listening on `host` (a wildcard listens on loopback too)."""
    return {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(host, host)


def connect_endpoint(listen: str) -> str:
    """The endpoint a client on this machine connects to for a router listening at `listen`."""
    proto, host, port = parse_endpoint(listen, "endpoint")
    return join(proto, reachable_host(host), port)


def _family(host: str) -> int:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def check_listen(ep: str, flag: str = "--listen") -> None:
    """The embedded router can listen at `ep`: a well-formed endpoint whose TCP port is free."""
    proto, host, port = parse_endpoint(ep, flag)
    if proto != "tcp":
        return
    with socket.socket(_family(host), socket.SOCK_STREAM) as s:
        # As the router will: a port held only by connections in TIME_WAIT is free.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise UsageError(f"{flag} {ep}: port {port} is in use (another stack? `robograft ps` lists the "
                                 f"running ones); pick another port, e.g. {flag} {proto}/{host}:{port + 1}") from None
            if e.errno in (errno.EADDRNOTAVAIL, errno.EAFNOSUPPORT) or isinstance(e, socket.gaierror):
                raise UsageError(f"{flag} {ep}: {host} is not an address of this machine; listen on one of its "
                                 "own (127.0.0.1, 0.0.0.0 for every interface)") from None
            if e.errno == errno.EACCES:
                raise UsageError(f"{flag} {ep}: port {port} needs privileges; take one above 1023") from None
            raise UsageError(f"{flag} {ep}: cannot listen there ({e.strerror or e})") from None


def check_connect(ep: str, flag: str = "--connect", timeout: float = 2.0,
                  hint: str = "Start one with `robograft up pioneer`, or give the --connect of a running one") -> None:
    """Something listens at `ep` (a TCP connect answers: tls/ runs over TCP); else says so, and `hint`."""
    proto, host, port = parse_endpoint(ep, flag)
    if proto not in ("tcp", "tls"):
        return
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as e:
        why = "connection refused" if e.errno == errno.ECONNREFUSED else (e.strerror or str(e) or "no answer")
        raise NotRunning(f"nothing listens at {ep} ({why}): no router runs there. {hint}") from None
