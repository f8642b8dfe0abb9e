"""The Pioneer's action mapper whose handler gets stuck in a loop once, at one tick: a hung
service for tests/test_supervision.py. Its process, its zenoh session and its liveliness token
stay up; only its own loop (the handler, under the service lock) is stuck.

    python -m tests.hanging_mapper --hang-in-episode E --hang-after N --hang-flag PATH [mapper args]

It hangs on the N-th decision of episode E.

The flag file makes it hang once per run: the instance restarted after it is not stuck again
at the tick the simulator holds.
"""
import argparse
import os
import sys
import time

from services import action_mapper


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--hang-in-episode", type=int, required=True)
    p.add_argument("--hang-after", type=int, required=True)
    p.add_argument("--hang-flag", required=True)
    ours, rest = p.parse_known_args(argv)
    step = action_mapper.PioneerMapper.step
    seen = []

    def stuck_once(self, decision):
        if decision.get("episode") == ours.hang_in_episode:
            seen.append(decision["tick"])
        if len(seen) >= ours.hang_after and not os.path.exists(ours.hang_flag):
            open(ours.hang_flag, "w").close()
            while True:  # stuck in a loop, holding the service lock
                time.sleep(0.01)
        return step(self, decision)

    action_mapper.PioneerMapper.step = stuck_once
    return action_mapper.main(rest)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
