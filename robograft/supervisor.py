"""Supervision of a stack's services: restart policies, heartbeat deadlines, no orphans.

Each service of a stack file may say how it is supervised (defaults in `RestartPolicy`)::

    - name: controller
      module: services.controller
      restart: {policy: on-failure, backoff_s: 0.2, limit: 3, window_s: 60}   # or just: restart: always
      deadline_s: 3.0     # heartbeat deadline: silent this long = hung

`policy`: `never` (a service that ends ends the run), `on-failure` (restarted when it dies
or hangs, not when it exits 0) or `always` (restarted whenever it ends). A restart waits
`backoff_s`, doubled for every restart already made in the last `window_s`, at most
`MAX_BACKOFF_S`; once `limit` restarts were made in `window_s`, the next failure ends the
run. A service that ends and is not restarted ends the run too, within a second, with a
message naming it (`Stack.check_processes` raises it): a stack whose service is gone cannot
go on, and must not stall.

Health: every service beats on rg/<robot>/@health/<service>/<instance> from its own loop
(services/health.py); a service whose beats stop for `deadline_s` gets a `health` event and
has `PROBE_S` to answer its @status (which needs the same lock); if it does not, it is hung
(zenoh still holds its liveliness token): it is killed and treated as dead.

Events on rg/<robot>/events, from launcher/launcher: `health` (a missed deadline), `restart`
(a service back: its reason, restart count and the seconds it was down) and `failed` (a
service that cannot come back). The simulator holds the lockstep tick while a required
service has no liveliness token (services/simulator.py), so a restart costs no tick.

No orphans: every child is started from one thread that lives as long as the launcher
(`popen`) and is told the launcher's pid (`--parent-pid`): Linux's parent-death signal is
sent when the *thread* that forked a child ends, so a child started from a short-lived
thread (a swap's, a restart's) would die with that thread.
"""
from __future__ import annotations

import concurrent.futures
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, fields

from bus_schema import DecodeError, decode_heartbeat, health_pattern, parse_key_or_none
from userfile import refuse_unknown

POLICIES = ("never", "on-failure", "always")
MAX_BACKOFF_S = 10.0
START_TIMEOUT_S = 60.0  # a restarted service must beat within this
PERIOD_S = 0.05  # the supervisor's check period
PROBE_S = 0.5  # how long a service that missed its heartbeat deadline has to answer its @status
REJOIN_S = 30.0
"""seconds past its deadline a silent service without a token at the router (a part across
hosts: the router restarting, a link down) is waited for before it counts as hung"""


@dataclass(frozen=True)
class RestartPolicy:
    policy: str = "on-failure"
    """never | on-failure | always"""
    backoff_s: float = 0.1
    """wait before the first restart (doubled for each restart in the window)"""
    limit: int = 3
    """restarts allowed within window_s; the next failure ends the run"""
    window_s: float = 60.0
    """the window restarts are counted in"""
    deadline_s: float = 3.0
    """heartbeat deadline: a service silent this long is hung (its beats come every 0.25 s)"""

    @classmethod
    def of(cls, svc: dict, where: str = "stack") -> "RestartPolicy":
        """The policy of one service entry of a stack file; StackError-worthy ValueError naming
        the service and the field on anything wrong."""
        name = svc.get("name", "?")
        spec = svc.get("restart", {})
        if isinstance(spec, str):
            spec = {"policy": spec}
        if not isinstance(spec, dict):
            raise ValueError(f"{where}: service {name}: 'restart' must be one of {', '.join(POLICIES)} or a map "
                             f"with policy, backoff_s, limit, window_s (got {spec!r})")
        known = {f.name for f in fields(cls)} - {"deadline_s"}
        refuse_unknown(spec, known, f"{where}: service {name}: restart")
        vals = dict(spec)
        if "deadline_s" in svc:
            vals["deadline_s"] = svc["deadline_s"]
        pol = vals.get("policy", cls.policy)
        if pol not in POLICIES:
            raise ValueError(f"{where}: service {name}: restart policy {pol!r} is not one of {', '.join(POLICIES)}")
        for f, lo in (("backoff_s", 0.0), ("window_s", 0.0), ("deadline_s", 0.0)):
            v = vals.get(f, getattr(cls, f))
            if type(v) not in (int, float) or not math.isfinite(v) or v < lo or (f == "deadline_s" and v == 0):
                raise ValueError(f"{where}: service {name}: {f} must be a number of seconds > 0 (got {v!r})")
            vals[f] = float(v)
        lim = vals.get("limit", cls.limit)
        if type(lim) is not int or lim < 0:
            raise ValueError(f"{where}: service {name}: restart limit must be an integer >= 0 (got {lim!r})")
        return cls(**vals)

    def backoff(self, recent: int) -> float:
        return min(MAX_BACKOFF_S, self.backoff_s * 2 ** recent)


def check_stack(spec: dict, where: str) -> None:
    """Every service's supervision fields are valid (raises ValueError naming the first that is not)."""
    for s in spec["services"]:
        RestartPolicy.of(s, where)


# ---- one thread starts every child ------------------------------------------------------
_spawn_q: queue.Queue = queue.Queue()
_spawn_lock = threading.Lock()
_spawner: threading.Thread | None = None


def _spawn_loop() -> None:
    while True:
        args, kwargs, fut = _spawn_q.get()
        try:
            fut.set_result(subprocess.Popen(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 - handed to the caller
            fut.set_exception(e)


def popen(*args, **kwargs) -> subprocess.Popen:
    """subprocess.Popen, run on the one long-lived spawner thread (see the module docstring)."""
    global _spawner
    with _spawn_lock:
        if _spawner is None:
            _spawner = threading.Thread(target=_spawn_loop, daemon=True, name="spawner")
            _spawner.start()
    fut: concurrent.futures.Future = concurrent.futures.Future()
    _spawn_q.put((args, kwargs, fut))
    return fut.result()


def stop_group(p: subprocess.Popen | None, timeout: float = 5.0) -> None:
    """Stop a process started with `start_new_session=True` and whatever it started: SIGTERM to
    its process group, SIGKILL after `timeout` s. A leader that already exited is left alone:
    once reaped, its pid (and so the group id) may belong to someone else's process."""
    if p is None or p.poll() is not None:
        return
    try:
        os.killpg(p.pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    try:
        p.wait(timeout)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(5)


# ---- the supervisor ------------------------------------------------------------------------
def exit_text(rc: int | None) -> str:
    if rc is None:
        return "hung"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exited with code {rc}"


@dataclass
class Life:
    """What the supervisor knows of one role's active instance."""
    service: str
    instance: str
    policy: RestartPolicy
    state: str = "up"  # up | backoff | starting | failed
    since: float = field(default_factory=time.monotonic)  # of the current state
    up_wall: float = field(default_factory=time.time)  # when the current process came up
    restarts: list = field(default_factory=list)  # monotonic times of the restarts made
    last_beat: float = field(default_factory=time.monotonic)
    pid: int | None = None
    down_since: float | None = None
    reason: str = ""  # why it last went down

    def info(self) -> dict:
        return {"state": self.state, "restarts": len(self.restarts), "policy": self.policy.policy,
                "up_since": self.up_wall if self.state == "up" else None, "last_failure": self.reason or None}


class Supervisor:
    """Watches the active instance of every role of `stack` (a launcher.Stack) from its own
    thread: restarts it by its policy, or records why the run cannot go on (`failure`)."""

    def __init__(self, stack):
        self.stack = stack
        self.lives: dict[str, Life] = {}  # service -> its active instance's life
        self.failure: str | None = None
        self.beats: dict[str, tuple[float, int]] = {}  # instance -> (monotonic time, pid) of its last beat
        self.bad_beats = 0
        self.cut_off: set[str] = set()  # instances silent without a token at the router: held (REJOIN_S)
        self.cut_seen: dict[str, float] = {}  # instance -> when it was last seen cut off
        self._stop = threading.Event()
        self._sub = stack.session.declare_subscriber(health_pattern(stack.robot), self._on_beat)
        self._thread = threading.Thread(target=self._loop, daemon=True, name="supervisor")
        self._thread.start()

    def _on_beat(self, s) -> None:
        t = parse_key_or_none(str(s.key_expr))
        try:
            hb = decode_heartbeat(s.payload.to_bytes())
        except DecodeError:
            self.bad_beats += 1
            return
        if t is not None and hb.source == f"{t['service']}/{t['instance']}":
            self.beats[t["instance"]] = (time.monotonic(), hb.pid)

    def info(self, service: str) -> dict:
        life = self.lives.get(service)
        return {} if life is None else life.info()

    def stop(self) -> None:
        """No restarts from now on (the launcher is stopping the stack)."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(5)
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001 - a closed session
            pass

    # ---- the loop ------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.wait(PERIOD_S):
            try:
                self._check()
            except Exception as e:  # noqa: BLE001 - the supervisor itself must not die silently
                self.failure = self.failure or f"supervisor error: {type(e).__name__}: {e}"
                return

    def _spec(self, service: str) -> dict:
        return next(s for s in self.stack.spec["services"] if s["name"] == service)

    def _tokens_at_router(self) -> set[str]:
        """The instances of this robot whose liveliness token the router holds now (none when
        the router is down or this host's link to it is cut)."""
        from bus_schema import alive_pattern
        try:
            got = self.stack.session.liveliness().get(alive_pattern(self.stack.robot), timeout=1.0)
            return {t["instance"] for t in (parse_key_or_none(str(r.ok.key_expr)) for r in got if r.ok) if t}
        except Exception:  # noqa: BLE001 - a session that cannot even ask is cut off too
            return set()

    def _check(self) -> None:
        now = time.monotonic()
        missed = []
        for service, inst in list(self.stack.active.items()):
            proc = self.stack.procs.get(inst)
            life = self.lives.get(service)
            if life is None or life.instance != inst:  # a new role, or one swapped to a new instance
                if proc is None:
                    continue
                life = self.lives[service] = Life(service, inst, RestartPolicy.of(self._spec(service)),
                                                  pid=proc.popen.pid)
            if life.state == "failed" or self._stop.is_set():
                continue
            if life.state == "up":
                rc = proc.popen.poll()
                beat_t, beat_pid = self.beats.get(inst, (0.0, None))
                if beat_pid == life.pid:
                    life.last_beat = max(life.last_beat, beat_t)
                if rc is not None:
                    if self.stack.active.get(service) == inst:  # not an instance a swap has just retired
                        self._down(life, exit_text(rc), rc)
                elif now - life.last_beat > life.policy.deadline_s:
                    missed.append((life, proc, now - life.last_beat))
            elif life.state == "backoff" and now >= life.since:
                self._respawn(life, proc)
            elif life.state == "starting":
                rc = proc.popen.poll()
                beat_t, beat_pid = self.beats.get(inst, (0.0, None))
                if rc is not None:
                    self._down(life, f"{exit_text(rc)} while restarting", rc)
                elif beat_pid == proc.popen.pid and beat_t >= life.since:
                    self._up(life, proc)
                elif now - life.since > START_TIMEOUT_S:
                    proc.popen.kill()
                    proc.popen.wait(5)
                    self._down(life, f"not up within {START_TIMEOUT_S:.0f} s of its restart", None)
        if missed and self.stack.connect:
            # A part across hosts hears its services' beats through the router. A hung service
            # keeps its token there (zenoh's own threads still run); one without a token is cut
            # off (the router restarting, a link down: every service of the host at once) and
            # rejoins by itself, so it is held, for REJOIN_S at most.
            # Once seen cut off, a service stays held for REJOIN_S: after a link comes back, this
            # launcher's session may be through while the service's is still stalled (TCP backs
            # off its retransmissions), its old token still at the router (found in a chaos run).
            tokens = self._tokens_at_router()
            now = time.monotonic()
            for life, _, _ in missed:
                if life.instance not in tokens:
                    self.cut_seen[life.instance] = now
            held = [(life, proc, silent) for life, proc, silent in missed
                    if now - self.cut_seen.get(life.instance, -math.inf) < REJOIN_S
                    and silent < life.policy.deadline_s + REJOIN_S]
            for life, _, silent in held:
                if life.instance not in self.cut_off:
                    print(f"[health] {life.instance} silent {silent:.1f} s and lately cut off from the router "
                          f"{self.stack.connect}: not hung; waiting up to {REJOIN_S:.0f} s for it to rejoin",
                          file=sys.stderr, flush=True)
            self.cut_off = {life.instance for life, _, _ in held}
            missed = [m for m in missed if m not in held]
        for life, proc, silent in missed:
            self._missed(life, proc, silent)

    def _missed(self, life: Life, proc, silent: float) -> None:
        """A missed heartbeat deadline: a health event; then the instance's @status is asked
        (its handler takes the same lock as the beat): no answer, it is hung, killed and treated
        as dead; an answer, its beats were late or lost, and it goes on."""
        from bus_schema import status_key
        from services.runtime import query_status
        st = self.stack
        answered = bool(query_status(st.session, status_key(st.robot, life.service, life.instance), timeout=PROBE_S))
        verdict = "answered its @status: late, not hung" if answered else "no answer to @status either: hung, killed"
        st._event("health", f"{life.instance} missed its heartbeat deadline: silent {silent:.1f} s (deadline "
                  f"{life.policy.deadline_s:g} s); {verdict}", service=life.service, instance=life.instance,
                  silent_s=silent, deadline_s=life.policy.deadline_s, hung=not answered, pid=life.pid)
        if answered:
            life.last_beat = time.monotonic()
            return
        proc.popen.kill()
        proc.popen.wait(5)
        self._down(life, f"hung (no heartbeat for {silent:.1f} s)", None)

    def _down(self, life: Life, reason: str, rc: int | None) -> None:
        now = time.monotonic()
        life.reason, life.down_since = reason, life.down_since or now
        pol = life.policy
        recent = [t for t in life.restarts if now - t < pol.window_s]
        if pol.policy == "never":
            return self._fail(life, f"service {life.instance} {reason}; its restart policy is 'never'")
        if pol.policy == "on-failure" and rc == 0:
            return self._fail(life, f"service {life.instance} {reason} (a clean exit, or told to stop); its restart "
                                    "policy 'on-failure' does not restart a clean exit")
        if len(recent) >= pol.limit:
            return self._fail(life, f"service {life.instance} {reason}; it was restarted {len(recent)} time(s) in "
                                    f"the last {pol.window_s:g} s, its limit ({pol.limit}): not restarted again")
        life.state, life.since = "backoff", now + pol.backoff(len(recent))

    def _respawn(self, life: Life, old) -> None:
        st = self.stack
        with open(old.log_path, "ab") as f:
            f.write(f"\n--- {time.strftime('%H:%M:%S')} supervisor: {life.instance} {life.reason}: restart "
                    f"{len(life.restarts) + 1} ---\n".encode())
        proc = st.spawn(old.spec, life.instance, standby=False, extra=old.extra)
        life.restarts.append(time.monotonic())
        life.state, life.since, life.pid = "starting", time.monotonic(), proc.popen.pid

    def _up(self, life: Life, proc) -> None:
        now = time.monotonic()
        down_s = now - (life.down_since or now)
        life.state, life.since, life.up_wall, life.last_beat = "up", now, time.time(), now
        life.down_since = None
        self.stack._event("restart", f"{life.instance} restarted ({life.reason}): back after {down_s:.2f} s "
                          f"(restart {len(life.restarts)}, limit {life.policy.limit} in {life.policy.window_s:g} s)",
                          service=life.service, instance=life.instance, reason=life.reason, restarts=len(life.restarts),
                          down_s=down_s, pid=proc.popen.pid)

    def _fail(self, life: Life, msg: str) -> None:
        life.state = "failed"
        proc = self.stack.procs.get(life.instance)
        tail = proc.tail(8) if proc is not None else ""
        self.failure = msg + (f"\nlast lines of its log ({proc.log_path}):\n{tail}" if tail else "")
        try:
            self.stack._event("failed", msg, service=life.service, instance=life.instance, reason=life.reason,
                              restarts=len(life.restarts))
        except Exception:  # noqa: BLE001 - the failure is kept either way
            print(f"[failed] {msg}", file=sys.stderr)


# ---- robograft ps ------------------------------------------------------------------------------
def ps_rows(session, robot: str = "*") -> list[dict]:
    """One row per live service instance of `robot` ("*": every robot) and per supervised role
    that is down: liveliness, each instance's @status and the launcher's @active replies."""
    import msgpack

    from bus_schema import active_pattern, alive_pattern, parse_key_or_none, status_pattern
    from services.runtime import query_status
    tokens = [parse_key_or_none(str(r.ok.key_expr)) for r in session.liveliness().get(alive_pattern(robot), timeout=2.0)
              if r.ok]
    alive = sorted((t["robot"], t["service"], t["instance"]) for t in tokens if t)
    status = {(st.get("robot"), st.get("service"), st.get("instance")): st
              for st in query_status(session, status_pattern(robot))}
    roles = {}
    for r in session.get(active_pattern(robot), timeout=2.0):
        if r.ok is not None:
            try:
                a = msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
                roles[(parse_key_or_none(str(r.ok.key_expr)) or {}).get("robot"), a["service"]] = a
            except Exception:  # noqa: BLE001 - a broken reply is skipped
                pass
    rows = []
    for rb, service, instance in alive:
        st = status.get((rb, service, instance), {})
        role = roles.get((rb, service), {})
        mine = role.get("instance") == instance
        state = ("active" if st.get("active", True) else "standby") if role.get("state", "up") == "up" or not mine \
            else role["state"]
        rows.append({"robot": rb, "service": service, "instance": instance, "state": state,
                     "session": st.get("session", "?"), "pid": st.get("pid", "?"), "uptime_s": st.get("uptime_s"),
                     "restarts": role.get("restarts", 0) if mine else 0,
                     "in": sum(st.get("received", {}).values()), "rej": sum(st.get("rejected", {}).values()),
                     "out": sum(st.get("published", {}).values()), "model": st.get("model"),
                     "counters": (st.get("config") or {}).get("counters") or {}, "status": st})
    live = {(r["robot"], r["instance"]) for r in rows}
    for (rb, service), role in sorted(roles.items(), key=lambda kv: str(kv[0])):
        if (rb, role.get("instance")) not in live:
            state = {"backoff": "restarting", "starting": "restarting"}.get(role.get("state"), role.get("state") or "down")
            rows.append({"robot": rb, "service": service, "instance": role.get("instance", "?"), "state": state,
                         "session": "-", "pid": "-", "uptime_s": None, "restarts": role.get("restarts", 0),
                         "in": 0, "rej": 0, "out": 0, "model": None, "counters": {},
                         "last_failure": role.get("last_failure"), "status": {}})
    return rows


def _duration(s) -> str:
    if s is None:
        return "-"
    s = int(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


def format_ps(rows: list[dict]) -> str:
    lines = [f"{'robot':<10} {'service':<14} {'instance':<18} {'state':<10} {'session':<7} {'pid':>7} {'up':>7} "
             f"{'restarts':>8} {'in':>8} {'rej':>5} {'out':>8}  model / counters"]
    for r in rows:
        extra = " ".join(f"{k}={v}" for k, v in r["counters"].items())
        if r.get("last_failure"):
            extra = f"last: {r['last_failure']}"
        lines.append(f"{r['robot']:<10} {r['service']:<14} {r['instance']:<18} {r['state']:<10} {r['session']:<7} "
                     f"{r['pid']:>7} {_duration(r['uptime_s']):>7} {r['restarts']:>8} {r['in']:>8} {r['rej']:>5} "
                     f"{r['out']:>8}  {r['model'] or '-'}{'  ' + extra if extra else ''}")
    return "\n".join(lines)
