"""The shutdown abort (issue 27, item 4): a service that aborted (SIGABRT) at its SIGTERM stop.

What it was: the interpreter's finalization. When a service's main returned, Python finalized
while threads of the process could still be inside zenoh: the heartbeat (close() waits 2 s for
it, then goes on; a beat that got the service lock after the stop still put), an `every` timer,
a handler's put on zenoh's own callback thread. Finalization ends such a thread with
`pthread_exit` as it takes the GIL back, the unwinding runs into zenoh's Rust frames, and glibc
aborts: "FATAL: exception not rethrown", rc -6. The first test shows it deterministically with
two putting threads; every service now ends through services.runtime.exit_process (no
finalization once its stop has run) and the heartbeat puts nothing once the stop is set.

`python -m tests.test_shutdown --stops 500` runs the second test's loop for a count of stops
instead of a time budget (the issue's target: 0 aborts in 500 stops).
"""
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from bus_schema import header
from services.runtime import zenoh_config

ROOT = Path(__file__).resolve().parent.parent
ABORT_WORDS = ("FATAL: exception not rethrown", "Fatal Python error", "panicked at")


@pytest.mark.bus
def test_a_thread_inside_zenoh_at_finalization_aborts_the_process_and_exit_process_does_not(endpoint):
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    try:
        got = {}
        for how in ("finalize", "exit_process"):
            runs = [subprocess.run([sys.executable, str(ROOT / "tests" / "shutdown_child.py"), endpoint, how],
                                   capture_output=True, text=True, timeout=60) for _ in range(5)]
            assert all("closed" in r.stdout for r in runs), [r.stderr[-500:] for r in runs]
            got[how] = [(r.returncode, any(w in r.stderr for w in ABORT_WORDS)) for r in runs]
    finally:
        router.close()
    # The cause, reproduced: finalization with a thread in a put aborts (10 of 10 on this machine).
    assert (-signal.SIGABRT, True) in got["finalize"], got
    # The fix: no finalization, no abort, the code asked for.
    assert got["exit_process"] == [(0, False)] * 5, got


def test_every_service_ends_its_process_through_exit_process():
    mains = [p for p in sorted((ROOT / "services").glob("*.py"))
             if p.name != "runtime.py" and "Service(" in p.read_text() and '__name__ == "__main__"' in p.read_text()]
    assert len(mains) >= 8, mains
    for p in mains:
        text = p.read_text()
        tail = text[text.index('if __name__ == "__main__":'):]
        assert "service_main(main)" in tail and "SystemExit(main())" not in tail, p.name


class Flood:
    """Decisions for rg/t1/ as fast as one thread puts them, from the test's router session."""

    def __init__(self, session):
        self.stop = threading.Event()
        self.pub = session.declare_publisher("rg/t1/decision")
        self.thread = threading.Thread(target=self._run, daemon=True, name="flood")
        self.thread.start()

    def _run(self):
        i = 0
        while not self.stop.is_set():
            self.pub.put(msgpack.packb({**header(i, 0.1, i, 0, "test/flood"), "forward": 1.0, "turn": 0.1}))
            i += 1
            self.stop.wait(0.0005)

    def close(self):
        # Joined, never left putting: this very process would abort at its own exit otherwise.
        self.stop.set()
        self.thread.join(10)


def stop_loop(endpoint: str, budget_s: float | None = None, stops: int | None = None, log=None) -> dict:
    """Start the action mapper (heartbeat every 10 ms, decisions flooding in, a launcher's
    --parent-pid) and SIGTERM it, again and again: for `budget_s` seconds or `stops` stops.
    Returns the count, the exit codes and the output of any stop that aborted or was not clean."""
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    flood = Flood(router)
    out = {"stops": 0, "codes": {}, "aborts": [], "unclean": []}
    t_end = None if budget_s is None else time.monotonic() + budget_s
    try:
        k = 0
        while (stops is None or k < stops) and (t_end is None or time.monotonic() < t_end):
            up = threading.Event()
            tok = router.liveliness().declare_subscriber(f"rg/t1/@alive/action_mapper/x{k}", lambda s: up.set(),
                                                         history=True)
            p = subprocess.Popen([sys.executable, "-m", "services.action_mapper", "--robot", "t1", "--kind", "pioneer",
                                  "--instance", f"x{k}", "--connect", endpoint, "--heartbeat", "0.01",
                                  "--parent-pid", str(os.getpid())], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 text=True, cwd=ROOT)
            try:
                assert up.wait(60), "the action mapper did not come up"
                # a stop at a different point of its work each time: 0 to 60 ms after it is up
                up.wait(0.01 * (k % 7))
                p.send_signal(signal.SIGTERM)
                text, _ = p.communicate(timeout=60)
            finally:
                if p.poll() is None:
                    p.kill()
                    p.wait(10)
                tok.undeclare()
            out["stops"] += 1
            out["codes"][p.returncode] = out["codes"].get(p.returncode, 0) + 1
            if p.returncode == -signal.SIGABRT or any(w in text for w in ABORT_WORDS):
                out["aborts"].append((k, p.returncode, text[-2000:]))
            elif p.returncode != 0:
                out["unclean"].append((k, p.returncode, text[-2000:]))
            if log is not None:
                print(f"stop {k}: rc {p.returncode}", file=log, flush=True)
            k += 1
    finally:
        flood.close()
        router.close()
    return out


@pytest.mark.bus
def test_the_stop_path_under_load_never_aborts(endpoint):
    got = stop_loop(endpoint, budget_s=45)
    assert got["stops"] >= 5, got  # the loop ran the stop path, not just its set-up
    # No abort, ever. (500 stops of this loop on this machine: 0 aborts; 498 exited 0 and 2 were
    # ended by the SIGTERM itself, rc -15, with no output: another matter, not explained yet, and
    # what `python -m tests.test_shutdown --stops N` reports apart.)
    assert got["aborts"] == [], got["aborts"][:3]


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser(description="the stop loop of test_the_stop_path_under_load_never_aborts, for a count")
    ap.add_argument("--stops", type=int, required=True)
    a = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from robograft.launcher import free_port
    t0 = time.monotonic()
    res = stop_loop(f"tcp/127.0.0.1:{free_port()}", stops=a.stops, log=sys.stdout)
    print(f"{res['stops']} stops in {time.monotonic() - t0:.0f} s: exit codes {res['codes']}, "
          f"{len(res['aborts'])} aborted, {len(res['unclean'])} other unclean")
    for k, rc, text in res["aborts"] + res["unclean"]:
        print(f"--- stop {k} rc {rc}\n{text}")
    raise SystemExit(1 if res["aborts"] or res["unclean"] else 0)
