"""A process that ends while threads of its own are inside zenoh calls (tests/test_shutdown.py).

    python tests/shutdown_child.py ENDPOINT finalize|exit_process

Two threads put without pause on a client session of the router at ENDPOINT (on and after
the session's close, as a heartbeat or a handler can at a service's stop); the main thread
closes the session and ends the process: `finalize` by returning to the interpreter, which
finalizes, `exit_process` by services.runtime.exit_process, as every service now does.
"""
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import zenoh  # noqa: E402

from services.runtime import exit_process, zenoh_config  # noqa: E402


def main() -> None:
    endpoint, how = sys.argv[1], sys.argv[2]
    if how not in ("finalize", "exit_process"):
        raise SystemExit(f"shutdown_child: how to end is finalize or exit_process, not {how!r}")
    session = zenoh.open(zenoh_config("client", connect=[endpoint]))
    pub = session.declare_publisher("rg/t1/shutdown", congestion_control=zenoh.CongestionControl.BLOCK)
    putting = threading.Barrier(3)

    def spam():
        putting.wait()
        while True:
            try:
                pub.put(b"x" * 64)
            except zenoh.ZError:  # the session closed under it: a service's thread goes on until it sees the stop
                pass
    for _ in range(2):
        threading.Thread(target=spam, daemon=True).start()
    putting.wait(10)
    time.sleep(0.05)  # both threads in their put loop
    session.close()
    print("closed", flush=True)
    if how == "exit_process":
        exit_process(0)


if __name__ == "__main__":
    main()
