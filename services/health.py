"""What a supervised service does for its supervisor, and what the simulator needs to know of
the others: the shell (services/runtime.py) wires the first two into every service.

- `Heartbeat`: a beat on rg/<robot>/@health/<service>/<instance> every period, sent only
  when the beat thread can take the service lock. Handlers run under that lock, so a
  handler stuck in a loop stops the beats while zenoh still holds the liveliness token:
  the supervisor (robograft/supervisor.py) sees the missed deadline and treats the
  service as dead.
- `die_with_parent`: a service started by a launcher ends when the launcher ends, however
  it ends (SIGKILL included): Linux's parent-death signal (prctl PR_SET_PDEATHSIG, SIGTERM,
  so the usual clean shutdown runs and the recorder finishes its file) and a watch on the
  parent pid, which also catches a launcher that died before the prctl. A service still up
  `GRACE_S` after its launcher died (a stuck handler holds the lock the stop hooks need)
  exits hard.
- `Presence`: which services of a robot hold a liveliness token, kept up to date by a
  liveliness subscriber (the simulator holds the lockstep tick while one it needs is down).
"""
from __future__ import annotations

import ctypes
import logging
import os
import signal
import threading
import time

from bus_schema import Heartbeat as HeartbeatSample
from bus_schema import alive_pattern, encode, health_key, parse_key_or_none

log = logging.getLogger("robograft")

PR_SET_PDEATHSIG = 1  # linux/prctl.h
GRACE_S = 3.0
"""Seconds a service has, once its launcher is gone, to stop cleanly before it exits hard."""
HEARTBEAT_S = 0.25
"""Default beat period; the stack file's deadline (robograft/supervisor.py) is several of these."""


def die_with_parent(parent_pid: int | None, stop_event: threading.Event) -> None:
    """End this process with `parent_pid`: SIGTERM on its death (Linux), and a watch on
    the pid that sets `stop_event` and, `GRACE_S` later, exits hard. None: not supervised."""
    if not parent_pid:
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed (errno %d): the parent watch alone ends this service",
                        ctypes.get_errno())
    except (OSError, AttributeError):  # not Linux: the watch below alone
        pass

    def hard_exit():
        time.sleep(GRACE_S)
        os.write(2, f"still up {GRACE_S:.0f} s after the launcher died: exiting hard\n".encode())
        os._exit(70)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.2)
        # The hard exit first: it must not depend on anything the stop below might wait on.
        threading.Thread(target=hard_exit, daemon=True, name="hard-exit").start()
        log.warning("launcher (pid %d) is gone: stopping", parent_pid)
        stop_event.set()
    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def stop_on_signals(stop_event: threading.Event, signals=(signal.SIGINT, signal.SIGTERM)) -> None:
    """`stop_event` is set on any of `signals` (call from the main thread). The handler only
    writes a byte to a pipe and a thread sets the event: a handler that set it itself could
    deadlock on the event's lock, taken by the very code the signal interrupted (seen: a
    service left running for ever after its launcher's death, every thread on that lock)."""
    r, w = os.pipe()
    os.set_blocking(w, False)

    def on_signal(signum, frame):
        try:
            os.write(w, b"s")
        except OSError:  # the pipe is full: a stop is already on its way
            pass

    def relay():
        os.read(r, 1)
        stop_event.set()
    threading.Thread(target=relay, daemon=True, name="signal-relay").start()
    for sig in signals:
        signal.signal(sig, on_signal)


class Heartbeat:
    """Beats for `svc` (a runtime.Service) every `period_s` while it can take its lock."""

    def __init__(self, svc, period_s: float = HEARTBEAT_S):
        self.svc, self.period_s = svc, period_s
        self.seq = 0
        self.key = health_key(svc.robot, svc.name, svc.instance)
        import zenoh
        # Ahead of the camera frames, and never dropped for a full queue: a beat that does not
        # arrive looks like a hang.
        self.pub = svc.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                 priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
        self.thread = threading.Thread(target=self._loop, daemon=True, name=f"{svc.name}-heartbeat")
        self.thread.start()

    def _loop(self) -> None:
        svc = self.svc
        while not svc.stop_event.is_set():  # the first beat at once: a restarted service is seen back sooner
            with svc.lock:  # a handler stuck in a loop holds it: no beat
                if svc.stop_event.is_set():
                    # The lock came after the stop (close() may have given up waiting for this
                    # thread): no put on a session that is closing.
                    return
                beat = HeartbeatSample(source=svc.source, seq=self.seq, pid=os.getpid(),
                                       uptime_s=min(time.monotonic() - svc.started, 1e7), processed=svc.processed,
                                       last_tick=max(-1, svc.last_tick))
            try:
                self.pub.put(encode(self.key, beat))
            except Exception:  # noqa: BLE001 - a closed session at shutdown ends the beats
                return
            self.seq += 1
            svc.stop_event.wait(self.period_s)


class Presence:
    """Which of `services` hold a liveliness token on rg/<robot>/@alive/...; `on_change()`
    runs (on zenoh's thread) whenever one comes or goes."""

    def __init__(self, session, robot: str, services, on_change=None):
        self.services = [s for s in services if s]
        self.on_change = on_change
        self._lock = threading.Lock()
        self._alive: dict[str, set] = {s: set() for s in self.services}
        self._sub = session.liveliness().declare_subscriber(alive_pattern(robot), self._on_token, history=True)

    def _on_token(self, s) -> None:
        import zenoh
        t = parse_key_or_none(str(s.key_expr))
        if t is None or t.get("service") not in self._alive:
            return
        with self._lock:
            insts = self._alive[t["service"]]
            if s.kind == zenoh.SampleKind.PUT:
                insts.add(t["instance"])
            else:
                insts.discard(t["instance"])
        if self.on_change is not None:
            self.on_change()

    def missing(self) -> list[str]:
        """The services with no live instance right now (a swap keeps one alive throughout)."""
        with self._lock:
            return [s for s in self.services if not self._alive[s]]
