"""The service shell: everything a service does that is not its core.

One set of connection flags for every service (--connect/--listen/--mode/--cfg, as in
zenoh-python's examples), typed publish/subscribe through the one codec, a liveliness
token, the `@status` queryable, Rerun logging, active/standby for hot swap, and a clean
shutdown on SIGINT/SIGTERM with the service's `on_stop` (actuators) run in `finally`.

Handlers run on zenoh's callback threads, serialised by one lock per service: a core is
never entered twice at once, and no extra thread hop is paid on the hot path. Before a
sample reaches a handler the shell sets the Rerun time to its tick and, when it is the
first of a new episode, runs the service's `on_episode` callbacks (the cores' resets).
`join` pairs samples of several keys by (episode, tick). services/README.md has the
skeleton of a service.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections import Counter, deque
from functools import partial
from pathlib import Path

import msgpack
import zenoh

from bus_schema import DEFAULT_ENDPOINT, DecodeError, active_key, alive_key, decode, encode, header, key, status_key
from bus_schema import robot_kind as bus_robot_kind
from services import health
from userfile import refuse_unknown

log = logging.getLogger("robograft")
RERUN_URL = "rerun+http://127.0.0.1:9876/proxy"  # the viewer of --rerun connect: a Rerun viewer on this host


def add_common_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    g = p.add_argument_group("bus")
    g.add_argument("--robot", default="pioneer", help="robot instance name: keys live under rg/<robot>/")
    g.add_argument("--instance", default=None, help="instance name of this service (default: <service>-<pid>)")
    g.add_argument("--mode", choices=("client", "peer"), default="client", help="zenoh session mode")
    g.add_argument("--connect", action="append", default=None, help=f"endpoint to connect to (default {DEFAULT_ENDPOINT})")
    g.add_argument("--listen", action="append", default=None, help="endpoint to listen on")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", help="zenoh config entry, VALUE as JSON5")
    g.add_argument("--standby", action="store_true", help="start inactive (hot swap): compute, do not publish")
    r = p.add_argument_group("rerun")
    r.add_argument("--rerun", choices=("off", "save", "connect"), default="off")
    r.add_argument("--rerun-dir", default="recordings/run", help="where --rerun save writes <service>-<instance>.rrd")
    r.add_argument("--rerun-url", default=RERUN_URL, help="viewer for --rerun connect")
    r.add_argument("--recording-id", default=None, help="shared by every service of a run: one timeline")
    r.add_argument("--record", choices=("all", "no-camera", "none"), default="all",
                   help="what the recordings (MCAP and .rrd) keep: all, all but the camera frames, or nothing "
                        "(default all)")
    s = p.add_argument_group("supervision")
    s.add_argument("--parent-pid", type=int, default=None, help="end when this process (the launcher) ends")
    s.add_argument("--heartbeat", type=float, default=health.HEARTBEAT_S, metavar="S",
                   help="seconds between heartbeats on rg/<robot>/@health/... (0: none)")
    p.add_argument("--log-level", default="INFO")
    return p


def robot_kind(args) -> str:
    """The robot kind: the service's `--kind` when it has one and it is given, else the robot
    instance name without its trailing digits (rg/nao2/... is a nao)."""
    return getattr(args, "kind", None) or bus_robot_kind(args.robot)


AUTH_ENV = "RG_ZENOH_AUTH"
"""names a file {"user", "password"}: the session authenticates with it (robograft/access.py)"""
TLS_ENV = "RG_ZENOH_TLS"
"""names a directory of ca.pem, cert.pem and key.pem: the session's TLS links use them (robograft/access.py)"""
TLS_FILES = ("ca.pem", "cert.pem", "key.pem")
_CERT = (b"-----BEGIN CERTIFICATE-----", "a certificate", "-----BEGIN CERTIFICATE-----")
_PEM_OF = {"ca.pem": _CERT, "cert.pem": _CERT,
           "key.pem": (b"PRIVATE KEY-----", "a private key", "-----BEGIN ... PRIVATE KEY-----")}
"""what each file holds: (the bytes it has, what it is, the line it starts with)"""


def session_credentials(path=None) -> dict | None:
    """The credentials in the file `path`, else in the one RG_ZENOH_AUTH names (a secure
    stack's launcher sets it), or None."""
    where = str(path) if path else f"{AUTH_ENV}={os.environ.get(AUTH_ENV)}"
    path = path or os.environ.get(AUTH_ENV)
    if not path:
        return None
    try:
        d = json.loads(Path(path).read_text())
    except OSError as e:
        raise ValueError(f"{where}: cannot read the credentials ({(e.strerror or str(e)).lower()})") from None
    except ValueError as e:
        raise ValueError(f"{where}: cannot read the credentials (not JSON: {e})") from None
    if not (isinstance(d, dict) and isinstance(d.get("user"), str) and isinstance(d.get("password"), str)):
        raise ValueError(f"{where}: expected {{\"user\": ..., \"password\": ...}}")
    refuse_unknown(d, ("user", "password"), where)
    return {"user": d["user"], "password": d["password"]}


def check_key_private(key: Path, where: str) -> None:
    """A private key that anyone but its owner may read (or write) is refused, as ssh refuses
    one: whoever read it can pose as this host to every router of the CA."""
    mode = key.stat().st_mode & 0o777
    if mode & 0o077:
        raise ValueError(f"{where}: {key} has mode {mode:04o}: others than its owner can read or change this "
                         f"private key; make it the owner's alone (chmod 600 {key})")


def tls_config(tls_dir) -> dict:
    """zenoh's transport/link/tls section for the certificates in `tls_dir`: links verified
    against its ca.pem both ways (mutual TLS: a router accepts only sessions whose cert.pem the
    CA signed, a session only a router whose certificate the CA signed for the address it
    dials); a file missing, unreadable, encrypted or not what it should be is named."""
    d = Path(tls_dir)
    for name in TLS_FILES:
        f = d / name
        try:
            head = f.read_bytes()[:4096]
        except OSError as e:
            raise ValueError(f"--tls {tls_dir}: {f}: {(e.strerror or str(e)).lower()} (the directory holds "
                             f"{', '.join(TLS_FILES)}; README 'Across hosts' makes them)") from None
        if b"ENCRYPTED PRIVATE KEY" in head:
            raise ValueError(f"--tls {tls_dir}: {f} is encrypted; zenoh reads unencrypted keys only (openssl ... -nodes)")
        marker, what, line = _PEM_OF[name]
        if marker not in head:
            raise ValueError(f"--tls {tls_dir}: {f} is not {what} in PEM (no {line} line)")
        if name == "key.pem":
            check_key_private(f, f"--tls {tls_dir}")
    ca, cert, key = (str((d / n).resolve()) for n in TLS_FILES)
    return {"root_ca_certificate": ca, "enable_mtls": True, "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key}


CLIENT_RETRY = {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 1.5}


def zenoh_config(mode: str = "client", connect=None, listen=None, extra=(), auth=None, tls=None) -> zenoh.Config:
    """A session's configuration; `auth` (a credentials file) and `tls` (a certificates
    directory) default to what RG_ZENOH_AUTH and RG_ZENOH_TLS name: the launcher hands its
    services their part of a secure run that way, never on a command line."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    creds = session_credentials(auth) if mode != "router" else None
    if creds:
        c.insert_json5("transport/auth/usrpwd", json.dumps(creds))
    tls = tls or os.environ.get(TLS_ENV)
    if tls:
        c.insert_json5("transport/link/tls", json.dumps(tls_config(tls)))
    # No multicast scouting: stacks find each other through the router they are given,
    # never a stranger's on the same LAN.
    c.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if mode == "client":
            # A client whose router went away (restarted, a link cut) dials it again every 0.2 s
            # growing to 1 s, not zenoh's 1 s growing to 4 s: measured here, the first sample
            # after a router restart came 0.02 s after it was up instead of 2.7 s (issue 27).
            c.insert_json5("connect/retry", json.dumps(CLIENT_RETRY))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    for kv in extra:
        k, sep, v = kv.partition(":")
        if not sep:
            raise ValueError(f"--cfg {kv!r}: expected KEY:VALUE")
        c.insert_json5(k, v)
    return c


class Rerun:
    """Rerun logging of one service, or nothing when off. Entity paths mirror keys."""

    def __init__(self, service: str, instance: str, args):
        mode, record = getattr(args, "rerun", "off"), getattr(args, "record", "all")
        # `--record none` keeps nothing on disk; a live viewer (connect) still gets everything.
        self.on = mode == "connect" or (mode == "save" and record != "none")
        self.camera = record != "no-camera"  # log camera frames at all
        self.rr = None
        self._named = set()
        if not self.on:
            return
        import rerun as rr
        self.rr = rr
        rid = args.recording_id or f"run-{os.getpid()}"
        rr.init("robograft", recording_id=rid, spawn=False)
        if args.rerun == "save":
            d = Path(args.rerun_dir)
            d.mkdir(parents=True, exist_ok=True)
            # One file per process: two processes writing one .rrd corrupt it. The launcher merges.
            rr.save(str(d / f"{service}-{instance}.rrd"))
        else:
            rr.connect_grpc(args.rerun_url)

    def time(self, tick: int, stamp: float, episode: int | None = None) -> None:
        if self.on:
            self.rr.set_time("tick", sequence=int(tick))
            self.rr.set_time("sim_time", duration=float(stamp))
            if episode is not None:
                self.rr.set_time("episode", sequence=int(episode))

    def log(self, path: str, obj, static: bool = False) -> None:
        if self.on:
            self.rr.log(path, obj, static=static)

    def scalars(self, prefix: str, values: dict) -> None:
        if self.on:
            for k, v in values.items():
                if isinstance(v, (int, float)):  # bools too, as 0/1
                    path = f"{prefix}/{k}"
                    if path not in self._named:  # the line's name and colour, once (services.rerun_view)
                        from services.rerun_view import series_colour, series_name
                        self.rr.log(path, self.rr.SeriesLines(names=series_name(path), colors=[series_colour(path)]),
                                    static=True)
                        self._named.add(path)
                    self.rr.log(path, self.rr.Scalars(float(v)))

    def text(self, path: str, msg: str, level: str = "INFO") -> None:
        if self.on:
            self.rr.log(path, self.rr.TextLog(msg, level=level))

    def close(self) -> None:
        if self.on:
            try:
                self.rr.disconnect()
            except Exception as e:  # a viewer gone away must not block shutdown
                log.warning("rerun disconnect: %s", e)


class RecentMap(dict):
    """A dict that keeps only its `cap` most recently set keys (`put`), dropping the least
    recently set: per-sender state that a stream of forged senders or ticks cannot grow
    without bound, while the senders that are live, set again and again, stay in it.

    `put` may run on several zenoh callback threads at once; a plain ``dict(m)`` copy of it
    stays atomic (no iteration method is overridden)."""

    def __init__(self, cap: int):
        super().__init__()
        self.cap = cap
        self.dropped = 0
        self._lock = threading.Lock()

    def put(self, k, v) -> None:
        with self._lock:
            self.pop(k, None)  # re-inserted last: most recent
            self[k] = v
            while len(self) > self.cap:
                del self[next(iter(self))]
                self.dropped += 1


JOIN_WINDOW = 20
"""Ticks a sample waits in a join for the other keys of its tick: entries of ticks more than
this before the newest sample's are dropped. Ticks count through the whole run, so age is by
tick, not by episode: the next episode's first joints (a few bytes) can overtake this one's
last frame (a whole image), and that frame still meets its joints. Two seconds of sim time
at dt = 0.1 s: far more than keys of one tick drift apart on a live stack, and a sample
whose partner never comes does not wait for ever."""


class TickJoin:
    """Samples of several keys paired by (episode, tick); no I/O (the shell runs it under the
    service lock). `pending` gives each key's bound on samples waiting for their partners (a
    frame is a whole image, so fewer of those): bounded, least recently set dropped first, so
    forged samples of thousands of made-up ticks cannot grow it, and the tick being paired is
    always among the most recent. The answer to each paired tick is kept (as long as pending
    entries), so a sample the simulator re-sends gets the same one."""

    def __init__(self, pending: dict, window: int = JOIN_WINDOW):
        if len(pending) < 2:
            raise ValueError(f"a join pairs two keys or more, got {list(pending)}")
        self.topics = tuple(pending)
        self.window = int(window)
        self.pending = {t: RecentMap(int(cap)) for t, cap in pending.items()}
        self.answered = RecentMap(max(int(cap) for cap in pending.values()))

    def offer(self, topic: str, d: dict):
        """-> ("pair", {topic: sample}) when `d` completes its tick, ("again", answer) when its
        tick is already answered, (None, None) while it waits for the other keys."""
        k = (d["episode"], d["tick"])
        oldest = d["tick"] - self.window
        for m in (*self.pending.values(), self.answered):
            for old in [e for e in m if e[1] < oldest]:
                del m[old]
        if k in self.answered:
            return "again", self.answered[k]
        self.pending[topic].put(k, d)
        if all(k in self.pending[t] for t in self.topics):
            return "pair", {t: self.pending[t].pop(k) for t in self.topics}
        return None, None

    def answer(self, d: dict, value) -> None:
        self.answered.put((d["episode"], d["tick"]), value)


class Publisher:
    """Typed publisher: adds the header, counts, and obeys the service's active window."""

    BUFFER = 64  # standby outputs kept for the handover (ticks)

    def __init__(self, svc: "Service", k: str):
        self.svc, self.key = svc, k
        self.pub = svc.session.declare_publisher(k, encoding=zenoh.Encoding("application/msgpack"),
                                                 congestion_control=zenoh.CongestionControl.BLOCK,
                                                 priority=zenoh.Priority.DATA_HIGH)
        self.seq = 0
        self.standby_out = deque(maxlen=self.BUFFER)

    def put(self, body: dict, stamp: float, tick: int, episode: int) -> bool:
        """Publish a sample (header added) if this instance owns `tick`; returns whether it did.

        In standby the output is computed and kept: at the handover the new instance
        publishes the ticks after the old one's last, so no tick is lost or doubled.
        """
        if not self.svc.owns(tick):
            self.svc.suppressed[self.key] += 1
            if self.svc.active_from is None:
                self.standby_out.append((body, stamp, tick, episode))
            return False
        self._send(body, stamp, tick, episode)
        return True

    def _send(self, body, stamp, tick, episode) -> None:
        d = header(self.seq, stamp, tick, episode, self.svc.source)
        d.update(body)
        self.pub.put(encode(self.key, d))
        self.seq += 1
        self.svc.published[self.key] += 1

    def flush_from(self, tick: int) -> int:
        """Publish the kept standby outputs of ticks >= `tick`, in order."""
        n = 0
        for body, stamp, t, ep in self.standby_out:
            if t >= tick:
                self._send(body, stamp, t, ep)
                n += 1
        self.standby_out.clear()
        return n


class Service:
    """A running service: session, counters, liveliness, status, rerun, shutdown."""

    SENDERS = 1024  # (key, sender) pairs whose last seq is kept
    LOG_DROPS = 20  # dropped samples logged one by one; then one line a second
    ERRORS = 50  # errors in words kept (the latest; @status shows the last 10 of them)

    def __init__(self, name: str, args, config: dict | None = None):
        logging.basicConfig(level=getattr(args, "log_level", "INFO"), stream=sys.stderr,
                            format=f"%(asctime)s {name} %(levelname)s %(message)s")
        self.name = name
        self.robot = args.robot
        self.kind = robot_kind(args)
        self.instance = args.instance or f"{name}-{os.getpid()}"
        self.source = f"{name}/{self.instance}"
        self.config = dict(config or {})
        self.received, self.rejected, self.published, self.suppressed = Counter(), Counter(), Counter(), Counter()
        self.handled = Counter()  # samples whose handling is over (used or rejected): a stop drains to it
        # "key|source" -> last seq handled from that sender. A stack has a few dozen senders;
        # a stranger can make up thousands: the least recently heard are dropped first, so a
        # live sender (heard every tick) keeps its entry for the stop's drain.
        self.seen_seq = RecentMap(self.SENDERS)
        self._drops, self._drop_logged = 0, 0.0  # samples dropped; when that was last logged
        self.session_mode = args.mode
        self.errors: deque = deque(maxlen=self.ERRORS)  # through note_error only
        # Active window in ticks: this instance publishes outputs of ticks in
        # [active_from, active_until]. A standby instance has active_from None.
        self.active_from = None if getattr(args, "standby", False) else -1
        self.active_until = None
        self.last_tick = -1
        self.first_tick = None  # the first tick this instance heard: a swap hands over no earlier
        self.processed = 0
        self.episode = None  # of the last sample handed to a handler
        self._on_episode = []
        self.fatal = None  # why this instance cannot serve (e.g. a model that does not fit)
        self.ready = False
        self.model = None
        self.lock = threading.RLock()
        self.stop_event = threading.Event()
        self.started = time.monotonic()
        health.die_with_parent(getattr(args, "parent_pid", None), self.stop_event)
        self._heartbeat_s = getattr(args, "heartbeat", 0)
        self.on_stop = []
        self._subs, self._pubs = [], {}
        # A peer keeps the router as its gossip point (scouting is off) and listens on loopback
        # only: zenoh's own default for a peer is tcp/[::]:0, every interface.
        connect = args.connect or [DEFAULT_ENDPOINT]
        listen = args.listen or (["tcp/127.0.0.1:0"] if args.mode == "peer" else None)
        self.session = _open_session(lambda: zenoh_config(args.mode, connect, listen, args.cfg), args.mode)
        self.rerun = Rerun(name, self.instance, args)
        self._status_key = status_key(self.robot, name, self.instance)
        self._status_q = self.session.declare_queryable(self._status_key, self._on_status)
        self._active_sub = None
        self._token = None
        self._own_threads: list[threading.Thread] = []  # the heartbeat and `every` timers, joined by close()

    # ---- wiring -------------------------------------------------------------------
    def publisher(self, topic: str, kind: str | None = None) -> Publisher:
        k = key(self.robot, topic, kind)
        if k not in self._pubs:
            self._pubs[k] = Publisher(self, k)
        return self._pubs[k]

    def on_episode(self, fn) -> None:
        """fn(first_sample) runs under the service lock before the first sample of a new
        episode (the header's `episode` differs from the last handled one) reaches any
        handler: once per episode, whichever key brings it. The cores' resets go here."""
        self._on_episode.append(fn)

    def _begin(self, d: dict) -> None:
        if d["episode"] != self.episode:
            for fn in self._on_episode:
                fn(d)
            self.episode = d["episode"]
        self.rerun.time(d["tick"], d["stamp"], d["episode"])

    def subscribe(self, topic: str, handler, kind: str | None = None, robot: str | None = None) -> None:
        """handler(sample: dict) runs under the service lock for every valid sample."""
        def run(d):
            self._begin(d)
            handler(d)
        self._subscribe(topic, run, kind, robot)

    def join(self, pending: dict, handler, window: int = JOIN_WINDOW, again=None, kind: str | None = None) -> TickJoin:
        """handler({topic: sample}) runs under the service lock once every key of `pending`
        (topic -> how many of its samples may wait) has a sample of one (episode, tick);
        whichever comes last completes the pair. Its return value is the tick's answer:
        again(topic, sample, answer), when given, gets a later sample of an answered tick."""
        j = TickJoin(pending, window)

        def arrive(topic, d):
            what, got = j.offer(topic, d)
            if what == "pair":
                self._begin(d)
                j.answer(d, handler(got))
            elif what == "again" and again is not None:
                again(topic, d, got)
        for t in j.topics:
            self._subscribe(t, partial(arrive, t), kind)
        return j

    def _subscribe(self, topic: str, handler, kind: str | None = None, robot: str | None = None) -> None:
        k = key(robot or self.robot, topic, kind)

        def on_sample(s):
            ks = str(s.key_expr)
            self.received[self._counted(self.received, ks)] += 1
            d = None
            try:
                d = handle(ks, s)
            finally:
                if d is not None:
                    self.note_seen(ks, d)
                self.handled[self._counted(self.handled, ks)] += 1

        def handle(ks, s):
            try:
                d = decode(ks, s.payload.to_bytes())
            except DecodeError as e:
                self._reject(ks, s, str(e))
                return None
            try:
                with self.lock:
                    if self.first_tick is None:
                        self.first_tick = d["tick"]
                    if d["tick"] > self.last_tick:
                        self.last_tick = d["tick"]
                    handler(d)
                    self.processed += 1
            except (KeyError, TypeError, ValueError) as e:
                # A sample that validates but that the core cannot use (wrong robot kind,
                # a model wired to other fields) is bad input too, not a reason to die.
                self._reject(ks, s, f"{type(e).__name__}: {e}")
            except Exception as e:  # noqa: BLE001 - a service never dies of one sample
                log.exception("handler failed on %s", ks)
                self._reject(ks, s, f"handler error {type(e).__name__}: {e}")
            return d

        self._subs.append(self.session.declare_subscriber(k, on_sample))

    KEYS = 1024  # keys counted one by one in @status; beyond, under OTHER_KEYS
    OTHER_KEYS = "<other keys>"

    def _counted(self, counter: Counter, ks: str) -> str:
        """The counter's entry for key `ks`: itself, or OTHER_KEYS once KEYS distinct keys are
        counted (a flood over made-up keys must not grow the per-key counters without bound)."""
        return ks if ks in counter or len(counter) < self.KEYS else self.OTHER_KEYS

    def note_seen(self, ks: str, d: dict) -> None:
        """The last seq handled from each (key, sender): a stop drains until every live
        sender's last sample is handled (a late joiner knows nothing of earlier ones)."""
        self.seen_seq.put(f"{ks}|{d['source']}", d["seq"])

    def note_error(self, msg: str) -> None:
        """Keep `msg` among this service's latest ERRORS errors, the oldest dropped: the latest,
        not the first, so that a flood of one fault never freezes the list before the next."""
        self.errors.append(msg)

    def _reject(self, ks: str, s, reason: str) -> None:
        self.rejected[self._counted(self.rejected, ks)] += 1
        sender = "?"
        try:
            sender = msgpack.unpackb(s.payload.to_bytes()).get("source", "?")
        except Exception:  # noqa: BLE001 - undecodable: the sender stays unknown
            pass
        msg = f"dropped sample on {ks} from {sender}: {reason}"
        self.note_error(msg)
        # Logged in words up to LOG_DROPS, then one line a second with the count: a flood of bad
        # samples (on any number of keys) must not become a flood of log lines (CPU and disk),
        # while @status still counts every one (`rejected`, per key).
        self._drops += 1
        if self._drops <= self.LOG_DROPS:
            log.warning(msg)
            return
        now = time.monotonic()
        if now - self._drop_logged >= 1.0:
            self._drop_logged = now
            log.warning("%d sample(s) dropped so far (%d keys); the latest: %s", self._drops, len(self.rejected), msg)

    def announce(self) -> None:
        """Declare the liveliness token: call once the core is loaded and subscriptions exist."""
        self._token = self.session.liveliness().declare_token(alive_key(self.robot, self.name, self.instance))
        self.ready = True
        log.info("%s up as %s on rg/%s (%s)", self.name, self.instance, self.robot, "active" if self.active else "standby")

    # ---- control plane -------------------------------------------------------------
    @property
    def active(self) -> bool:
        return self.active_from is not None and self.active_until is None

    def owns(self, tick: int) -> bool:
        return (self.active_from is not None and tick >= self.active_from
                and (self.active_until is None or tick <= self.active_until))

    def status(self) -> dict:
        return {"service": self.name, "instance": self.instance, "robot": self.robot, "kind": self.kind,
                "pid": os.getpid(), "uptime_s": time.monotonic() - self.started,
                "session": self.session_mode,
                "active": self.active, "ready": self.ready and self.processed > 0 and self.fatal is None,
                "processed": self.processed, "episode": self.episode, "last_tick": self.last_tick, "first_tick": self.first_tick,
                "fatal": self.fatal,
                "active_from": self.active_from, "active_until": self.active_until,
                "model": self.model, "config": self.config,
                "received": dict(self.received), "handled": dict(self.handled), "rejected": dict(self.rejected),
                "published": dict(self.published), "suppressed": dict(self.suppressed),
                "source": self.source, "next_seq": {k: p.seq for k, p in self._pubs.items()},
                "seen_seq": dict(self.seen_seq),
                "errors": list(self.errors)[-10:]}

    def _on_status(self, q) -> None:
        with q:
            params = dict(q.parameters)
            cmd = params.get("cmd")
            with self.lock:
                if cmd == "deactivate":
                    # Hand over after the last tick this instance has already served, and no
                    # earlier than `until`: the ticks before the first one its successor
                    # heard are still this instance's to serve (they may be in flight here).
                    until = params.get("until")
                    self.active_until = max(self.last_tick, int(until)) if until is not None else self.last_tick
                    self._swap_log(f"{self.instance} hands over after tick {self.active_until}")
                elif cmd == "activate":
                    start = int(params.get("from_tick", self.last_tick + 1))
                    flushed = sum(p.flush_from(start) for p in self._pubs.values())
                    self.active_from, self.active_until = start, None
                    self._swap_log(f"{self.instance} active from tick {start} ({flushed} kept output(s) sent)")
                elif cmd == "stop":
                    self.stop_event.set()
            # Reply on our own key: replies on the query's (wildcard) key would be
            # consolidated into one.
            q.reply(self._status_key, msgpack.packb(self.status(), use_bin_type=True))

    def _swap_log(self, msg: str) -> None:
        log.info(msg)
        if self.rerun.on:
            self.rerun.text(f"{self.robot}/events", f"swap: {msg}", "WARN")

    def every(self, period_s: float, fn) -> None:
        """Run fn() under the lock every period (wall clock) until stop."""
        def loop():
            while not self.stop_event.wait(period_s):
                with self.lock:
                    fn()
        t = threading.Thread(target=loop, daemon=True, name=f"{self.name}-timer")
        self._own_threads.append(t)
        t.start()

    # ---- life -----------------------------------------------------------------------
    def run(self, body=None) -> int:
        """Block until SIGINT/SIGTERM (or `body()` returns), then shut down cleanly."""
        health.stop_on_signals(self.stop_event)
        rc = 0
        try:
            if self._token is None:
                self.announce()
            if self._heartbeat_s and self._heartbeat_s > 0:
                self._own_threads.append(health.Heartbeat(self, self._heartbeat_s).thread)
            if body is not None:
                rc = body() or 0
            else:
                while not self.stop_event.wait(0.5):
                    pass
        except KeyboardInterrupt:
            pass
        finally:
            for fn in self.on_stop:
                try:
                    with self.lock:
                        fn()
                except Exception:  # noqa: BLE001 - run every stop hook, whatever happens
                    log.exception("on_stop failed")
            self.close()
        return rc

    def close(self) -> None:
        # The shell's own threads (heartbeat, timers) publish on the session: they end before it
        # closes, not during (a put racing the close can abort the process at its exit).
        self.stop_event.set()
        for t in self._own_threads:
            if t is not threading.current_thread():
                t.join(2.0)
        try:
            if self._token is not None:
                self._token.undeclare()
        except Exception:  # noqa: BLE001
            pass
        self.rerun.close()
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
        log.info("%s %s stopped", self.name, self.instance)


OPEN_RETRY_S = 30.0
"""seconds a client service retries its first connection: its router may be restarting (issue 27)"""


def _open_session(make_config, mode: str):
    """zenoh.open, retried for OPEN_RETRY_S in client mode: a service started (or restarted by its
    launcher) while the router is down or its host's link is cut waits for it instead of dying."""
    t_end = time.monotonic() + OPEN_RETRY_S
    told = False
    while True:
        try:
            return zenoh.open(make_config())  # a Config is consumed by one open
        except zenoh.ZError:
            if mode != "client" or time.monotonic() > t_end:
                raise
            if not told:
                log.warning("no router at the endpoint given yet: trying again for %.0f s", OPEN_RETRY_S)
                told = True
            time.sleep(0.2)  # the router is not reachable yet


def exit_process(rc) -> None:
    """End a service's process with `rc` without the interpreter's finalization.

    Finalization ends every thread that is still running by `pthread_exit` when it next
    takes the GIL; a thread inside zenoh then (a heartbeat's or handler's put returning, a
    callback on zenoh's own thread) is unwound through zenoh's Rust frames, and glibc aborts
    the process: SIGABRT, "FATAL: exception not rethrown" (issue 27: the mapper's shutdown
    abort; tests/test_shutdown.py reproduces it). By the time a service's main returns, its
    stop hooks have run, its files are closed and its session is; what is left to do is
    flush stdio and the log, done here."""
    code = rc if isinstance(rc, int) else (0 if rc is None else 1)
    try:
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
    except Exception:  # noqa: BLE001 - a closed pipe: nothing left to say, exit all the same
        pass
    os._exit(code)


def service_main(main) -> None:
    """`main()` of a service run as its own process, then `exit_process` with its code (an
    argparse error's 2 included; an exception's traceback printed, 1)."""
    try:
        rc = main()
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, (int, type(None))):
            print(e.code, file=sys.stderr)
    except KeyboardInterrupt:
        rc = 130
    except BaseException:  # noqa: BLE001 - said as the interpreter would, then the same exit
        import traceback
        traceback.print_exc()
        rc = 1
    exit_process(rc)


def query_status(session, pattern: str, timeout: float = 2.0) -> list[dict]:
    out = []
    # Every matching queryable, not only the best-matching one (zenoh's default).
    for r in session.get(pattern, timeout=timeout, target=zenoh.QueryTarget.ALL,
                         consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            try:
                out.append(msgpack.unpackb(r.ok.payload.to_bytes(), raw=False))
            except Exception:  # noqa: BLE001 - a broken status reply is skipped, not fatal
                pass
    return out


__all__ = ["Service", "TickJoin", "JOIN_WINDOW", "robot_kind", "add_common_args", "zenoh_config", "query_status", "DEFAULT_ENDPOINT", "active_key",
           "service_main", "exit_process"]
