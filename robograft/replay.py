"""Replay: a recording republished on the bus, so recorded sensors drive a new chain.

`robograft replay FILE.mcap` reads the recording with `services.recorder.read_messages` and
publishes each sample again on its key, header and all (seq, stamp, tick, episode, source
as recorded), so the services of a stack cannot tell it from the run that was recorded:

- timed (the default): with the recording's own timing, from the samples' sim-time stamps
  (the only clock in samples), `--speed` times as fast, starting at sim time `--from`;
- tick by tick (`--lockstep KEY`): publish tick k's samples, wait for KEY of tick k from the
  chain (re-sending the tick's samples if it does not come, as a lockstep simulator re-sends
  a frame), then tick k+1: as deterministic as the lockstep run that was recorded.

By default the simulator's outputs are replayed (camera, joints, pose, and the events, so
that a part of a stack run with `robograft up ... --only` sees the recorded `run_end` and
ends); `--keys` picks others, e.g. `--keys obs` feeds recorded observations to a new
adapter with no detector. `--as ROBOT` republishes under rg/<ROBOT>/ instead.

Without `--connect` it finds the running stack of the robot through its run file (as `ps`
does), with the credentials and certificates of that run; `--connect EP` takes `--access DIR`
and `--tls DIR` for a secure or TLS router. On a secure bus it authenticates as the role that
owns the keys it republishes (the simulator's for the default keys: the ACL lets only the
owner of a key put it), so keys of two owners cannot be replayed in one go.
"""
from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import zenoh

from bus_schema import (DEFAULT_ENDPOINT, DecodeError, alive_pattern, data_topic, encode, key, parse_key_or_none,
                        rebase)
from services.runtime import zenoh_config

DEFAULT_KEYS = ("joints", "camera", "pose", "events")
# Samples that never ask for an answer: a tick holding only these is not waited on.
NO_ANSWER = {"events", "pose", "joints"}


class ReplayError(RuntimeError):
    pass


@dataclass
class Sample:
    key: str  # as it will be published (after --as)
    topic: str  # the key below rg/<robot>/
    body: dict


@dataclass
class Replayed:
    published: int = 0
    ticks: int = 0  # ticks that ask for an answer (hold more than events, poses, joints)
    answered: int = 0
    resent: int = 0
    timeouts: list = field(default_factory=list)  # (episode, tick) never answered
    invalid: int = 0  # recorded samples that do not validate: not sent


MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_mcap(path) -> None:
    """`path` is an MCAP file; else a ReplayError that says what it is and what replay reads
    (a run's .rrd sits beside its .mcap, and reading one as the other looked like a corrupt file)."""
    from pathlib import Path
    p = Path(path)
    with open(p, "rb") as f:  # a missing file: the OSError says so
        head = f.read(len(MCAP_MAGIC))
    if head == MCAP_MAGIC:
        return
    if p.suffix == ".rrd" or head.startswith(b"RRF"):
        beside = sorted(str(q) for q in p.parent.glob("*.mcap"))
        raise ReplayError(f"{p} is a Rerun recording (open it with `rerun {p}`); replay reads a run's MCAP file"
                          + (f": {', '.join(beside)}" if beside else ", recordings/<run>/<robot>.mcap"))
    raise ReplayError(f"{p} is not an MCAP file (it does not start with MCAP's magic bytes); replay reads a run's "
                      "recordings/<run>/<robot>.mcap")


def recording_robot(path) -> str:
    """The robot a recording is of, from its first sample's key."""
    from services.recorder import read_messages
    for k, _, _ in read_messages(path):
        t = parse_key_or_none(k)
        if t is not None:
            return t["robot"]
    raise ReplayError(f"{path}: no robograft sample in it")


def load(path, keys=DEFAULT_KEYS, robot_as: str | None = None, start: float = 0.0) -> list[Sample]:
    """The samples of `keys` (topics like 'camera', or full keys) from sim time `start` on,
    in recorded order."""
    from services.recorder import read_messages
    robot = recording_robot(path)
    full = [k if parse_key_or_none(k) else key(robot, *k.split("/", 1)) for k in keys]
    out = []
    for k, d, _ in read_messages(path, topics=full):
        stamp = d.get("stamp")
        if not isinstance(stamp, (int, float)) or stamp < start:
            continue
        out.append(Sample(rebase(k, robot_as) if robot_as else k, data_topic(k), d))
    if not out:
        raise ReplayError(f"{path}: no samples of {', '.join(full)} at or after sim time {start:g} s")
    return out


def timed_plan(samples: list[Sample], speed: float = 1.0) -> list[tuple[float, Sample]]:
    """(wall offset in seconds, sample): the recording's sim-time spacing over `speed`; an
    out-of-order stamp goes out with its predecessor, never back in time."""
    if not speed > 0:
        raise ReplayError(f"--speed {speed}: must be > 0 (use --lockstep KEY for as fast as the chain answers)")
    t0 = samples[0].body["stamp"]
    plan, last = [], 0.0
    for s in samples:
        last = max(last, (s.body["stamp"] - t0) / speed)
        plan.append((last, s))
    return plan


def ticks(samples: list[Sample]) -> list[tuple[tuple[int, int], list[Sample]]]:
    """Samples grouped by (episode, tick) in order of first appearance; of a key sent more
    than once in a tick (a lockstep simulator's re-sent frame) only the first is kept."""
    groups: dict[tuple[int, int], list[Sample]] = {}
    seen = set()
    for s in samples:
        k = (s.body.get("episode"), s.body.get("tick"))
        if (k, s.key) in seen and s.topic != "events":
            continue
        seen.add((k, s.key))
        groups.setdefault(k, []).append(s)
    return list(groups.items())


class Replayer:
    """Publishes samples on a zenoh session (a client of the router at `connect`)."""

    def __init__(self, connect: str = DEFAULT_ENDPOINT, quiet: bool = False, auth=None, tls=None):
        try:
            self.session = zenoh.open(zenoh_config("client", connect=[connect], auth=auth, tls=tls))
        except zenoh.ZError as e:
            from robograft.access import refused_hint
            raise ReplayError(f"no router at {connect}{refused_hint(auth, tls)}: {e}") from None
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.quiet = quiet
        self.stats = Replayed()

    def close(self) -> None:
        self.session.close()

    def _pub(self, k: str):
        if k not in self.pubs:
            self.pubs[k] = self.session.declare_publisher(k, encoding=zenoh.Encoding("application/msgpack"),
                                                          congestion_control=zenoh.CongestionControl.BLOCK)
        return self.pubs[k]

    def put(self, s: Sample) -> None:
        try:
            payload = encode(s.key, s.body)
        except DecodeError as e:  # a recording keeps what was sent, garbage too: not sent again
            self.stats.invalid += 1
            if self.stats.invalid <= 3 and not self.quiet:
                print(f"[replay] not sent: {e}", file=sys.stderr)
            return
        self._pub(s.key).put(payload)
        self.stats.published += 1

    def wait_for(self, robot: str, services: list[str], timeout: float = 30.0) -> None:
        """Until every service named is alive on rg/<robot>/ (its subscriptions declared)."""
        t_end = time.monotonic() + timeout
        while services:
            alive = {t["service"] for t in (parse_key_or_none(str(r.ok.key_expr)) for r in
                     self.session.liveliness().get(alive_pattern(robot), timeout=1.0) if r.ok) if t}
            missing = [s for s in services if s not in alive]
            if not missing:
                return
            if time.monotonic() > t_end:
                raise ReplayError(f"services not alive on rg/{robot} after {timeout:.0f} s: {', '.join(missing)}")
            time.sleep(0.05)  # polling liveliness; each get already waits on the router

    def timed(self, samples: list[Sample], speed: float = 1.0) -> Replayed:
        t_start = time.monotonic()
        for offset, s in timed_plan(samples, speed):
            delay = t_start + offset - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # the recording's own spacing
            self.put(s)
        return self.stats

    def lockstep(self, samples: list[Sample], answer: str, timeout: float = 2.0, retries: int = 3,
                 on_tick=None) -> Replayed:
        """Tick by tick: tick k's samples, then wait for `answer` (a topic, e.g. 'decision') of
        tick k from the chain, re-sending them `retries` times before counting a timeout."""
        robot = samples[0].key.split("/")[1]
        got: set[tuple[int, int]] = set()
        cond = threading.Condition()

        def on_answer(z):
            try:
                import msgpack
                d = msgpack.unpackb(z.payload.to_bytes(), raw=False)
                k = (d["episode"], d["tick"])
            except Exception:  # noqa: BLE001 - not an answer we can place: ignored
                return
            with cond:
                got.add(k)
                cond.notify_all()

        sub = self.session.declare_subscriber(key(robot, *answer.split("/", 1)), on_answer)
        # A round trip through the router after the declaration (one link keeps its order):
        # the router knows the subscriber before tick 0's answer can come back.
        list(self.session.liveliness().get(alive_pattern(robot), timeout=1.0))
        try:
            for k, group in ticks(samples):
                for s in group:
                    self.put(s)
                if all(s.topic in NO_ANSWER for s in group):
                    continue
                self.stats.ticks += 1
                for attempt in range(1 + retries):
                    if attempt:
                        self.stats.resent += 1
                        for s in group:
                            if s.topic != "events":
                                self.put(s)
                    with cond:
                        if cond.wait_for(lambda: k in got, timeout):
                            self.stats.answered += 1
                            break
                else:
                    self.stats.timeouts.append(k)
                    if not self.quiet:
                        print(f"[replay] no {answer} for episode {k[0]} tick {k[1]} after {1 + retries} tries",
                              file=sys.stderr)
                if on_tick is not None:
                    on_tick(k)
        finally:
            sub.undeclare()
        return self.stats


def replay_role(topics) -> str:
    """The role whose credentials may put every topic of `topics` on a secure bus."""
    from robograft.access import OWNERS
    owners = {OWNERS[t] for t in topics if t in OWNERS}
    if len(owners) > 1:
        raise ReplayError(f"--keys {','.join(topics)}: on a secure bus each key is put by its owner only "
                          f"({'; '.join(f'{t}: {OWNERS[t][0]}' for t in topics if t in OWNERS)}); replay the keys "
                          "of one owner at a time")
    return next(iter(owners))[0] if owners else "simulator"  # events alone: any service may put them


def where_to(args, robot: str, topics) -> tuple[str, str | None, str | None]:
    """(endpoint, credentials file, certificates directory) to replay through."""
    from robograft.control import check_remote_flags, credentials_file
    from robograft.runs import live_runs
    check_remote_flags(args.connect, args.access, args.tls)
    role = replay_role(topics)
    if args.connect is not None:
        from robograft.errors import parse_endpoint
        parse_endpoint(args.connect, "--connect")
        auth = credentials_file(args.access, robot, role)[1] if args.access is not None else None
        return args.connect, auth, args.tls
    mine = [r for r in live_runs() if r.robot == robot]
    if not mine:
        return DEFAULT_ENDPOINT, None, None  # no run file: the default stack's router, as `up` starts it
    if len({r.connect for r in mine}) > 1:
        raise ReplayError(f"{len(mine)} stacks of robot {robot} run: "
                          f"{'; '.join(r.describe() for r in mine)}; say which with --connect EP")
    run = mine[0]  # the parts of one stack share its router and one access directory
    from pathlib import Path
    own = Path(run.run_dir) / "access" / f"{role}.json"
    auth = str(Path(run.auth).with_name(f"{role}.json")) if run.auth else (str(own) if own.exists() else None)
    return run.connect, auth, run.tls


def cmd_replay(args) -> int:
    keys = [k for k in args.keys.split(",") if k] if args.keys else list(DEFAULT_KEYS)
    try:
        check_mcap(args.file)
        samples = load(args.file, keys, args.robot_as, args.start)
    except (OSError, ValueError) as e:
        raise ReplayError(f"cannot read {args.file}: {e}") from None
    if not args.lockstep:
        timed_plan(samples[:1], args.speed)  # a bad --speed before any connection
    robot = samples[0].key.split("/")[1]
    connect, auth, tls = where_to(args, robot, sorted({s.topic for s in samples}))
    rp = Replayer(connect, auth=auth, tls=tls)
    try:
        rp.wait_for(robot, [s for s in (args.require or "").split(",") if s], args.start_timeout)
        t0 = time.monotonic()
        if args.lockstep:
            st = rp.lockstep(samples, args.lockstep, args.timeout, args.retries)
        else:
            st = rp.timed(samples, args.speed)
        took = time.monotonic() - t0
    finally:
        rp.close()
    how = f"tick by tick, {st.answered} of {st.ticks} ticks answered with {args.lockstep}" if args.lockstep else \
        f"at {args.speed:g}x"
    print(f"replayed {st.published} samples of {args.file} onto rg/{robot}/ in {took:.1f} s ({how}"
          f"{f', {len(st.timeouts)} unanswered' if st.timeouts else ''}"
          f"{f', {st.invalid} invalid ones not sent' if st.invalid else ''})")
    return 1 if st.timeouts else 0


def add_parser(sub) -> None:
    p = sub.add_parser("replay", help="republish a recording (timed or tick by tick) to drive a new chain")
    p.add_argument("file", help="an MCAP recording (recordings/<run>/<robot>.mcap)")
    p.add_argument("--connect", default=None, metavar="EP",
                   help=f"the router to publish through (default: the running stack of the recording's robot, "
                        f"found through its run file; {DEFAULT_ENDPOINT} when none runs)")
    p.add_argument("--keys", default=None, metavar="TOPIC,...",
                   help=f"topics (or full keys) to replay (default {','.join(DEFAULT_KEYS)})")
    p.add_argument("--speed", type=float, default=1.0, help="timed: this many times the recorded pace")
    p.add_argument("--from", dest="start", type=float, default=0.0, metavar="T", help="start at sim time T (s)")
    p.add_argument("--lockstep", default=None, metavar="KEY",
                   help="tick by tick: wait for KEY (e.g. decision, cmd) of each tick before the next")
    p.add_argument("--timeout", type=float, default=2.0, help="lockstep: seconds to wait for a tick's answer")
    p.add_argument("--retries", type=int, default=3, help="lockstep: re-sends of a tick before it counts as unanswered")
    p.add_argument("--as", dest="robot_as", default=None, metavar="ROBOT", help="publish under rg/ROBOT/ instead")
    p.add_argument("--require", default=None, metavar="SVC,...", help="wait for these services' liveliness first")
    p.add_argument("--start-timeout", type=float, default=30.0, help="seconds to wait for the --require services")
    from robograft.control import add_remote_flags
    add_remote_flags(p, role="the role owning the replayed keys (the simulator's by default):")
    p.set_defaults(fn=cmd_replay)
