"""Supervision: how long a SIGKILLed controller keeps a lockstep Pioneer run waiting.

  from bench.supervise import bench_supervise; bench_supervise()
  python -m bench.supervise

The Pioneer stack in lockstep on the approach set, the controller SIGKILLed `kills` times
mid-run (each time once the previous restart is done). Measured per kill, from the kill:
`resume` (the simulator's held tick goes on: the new controller's liveliness token is up)
and `restart` (the launcher's event: its first heartbeat), and the launcher's own `down_s`
(death seen -> first heartbeat). Target: back within 2 s. Also whether the run still
completed every episode with no cmd_timeout.
"""
from __future__ import annotations

import json
import os
import signal
import tempfile
import time
from pathlib import Path

import numpy as np


def bench_supervise(kills: int = 5, target_s: float = 2.0) -> dict:
    from bus_schema import status_key
    from robograft.launcher import Stack, free_endpoint
    from services.runtime import query_status
    with tempfile.TemporaryDirectory() as tmp:
        st = Stack("pioneer", endpoint=free_endpoint(), rerun="off", run_dir=Path(tmp) / "run", quiet=True,
                   params={"scenarios": "approach", "episodes": 3, "mode": "lockstep", "behaviour": "combined",
                           "policy": "defined"})
        # Room for every kill: the shipped limit is 3 restarts a minute.
        for s in st.spec["services"]:
            if s["name"] == "controller":
                s["restart"] = {"policy": "on-failure", "limit": kills + 1}
        resume, restart, down, episodes, ended = [], [], [], [], []
        try:
            st.start()
            ctl = status_key("pioneer", "controller", "controller")
            last = 0
            for _ in range(kills):
                if ended:
                    break
                t_end = time.monotonic() + 30
                sts = []
                while time.monotonic() < t_end and not sts:  # mid-run: 30 ticks after the last restart
                    sts = [x for x in query_status(st.session, ctl, timeout=1.0) if x["last_tick"] >= last + 30]
                if not sts:
                    break
                last = sts[0]["last_tick"]
                t_kill = time.monotonic()
                os.kill(sts[0]["pid"], signal.SIGKILL)
                got = set()
                while len(got) < 2 and time.monotonic() < t_kill + 30:
                    ev = st.next_event(0.5)
                    st.check_processes()
                    if ev is None:
                        continue
                    now = time.monotonic()
                    if ev["event"] == "resume" and "resume" not in got:
                        resume.append(now - t_kill)
                        got.add("resume")
                    elif ev["event"] == "restart":
                        restart.append(now - t_kill)
                        down.append(ev["data"]["down_s"])
                        got.add("restart")
                    elif ev["event"] == "episode_end":
                        episodes.append(ev["data"])
                    elif ev["event"] == "run_end":
                        ended.append(now)
            t_end = time.monotonic() + 120
            while not ended and time.monotonic() < t_end:
                ev = st.next_event(1.0)
                st.check_processes()
                if ev is not None and ev["event"] == "episode_end":
                    episodes.append(ev["data"])
                elif ev is not None and ev["event"] == "run_end":
                    ended.append(time.monotonic())
        finally:
            st.stop()

    def stats(xs):
        return {"p50_s": round(float(np.median(xs)), 3), "max_s": round(float(max(xs)), 3)} if xs else {}
    worst = max(resume + restart) if resume and restart else None
    return {"kills": len(restart), "kill_to_resume": stats(resume), "kill_to_restart_event": stats(restart),
            "launcher_down_s": stats(down), "target_s": target_s, "met": worst is not None and worst <= target_s,
            "run_completed": bool(ended), "episodes": len(episodes), "episodes_with_cmd_timeouts": sum(1 for e in episodes if e.get("cmd_timeouts")),
            "episodes_held": sum(1 for e in episodes if e.get("holds"))}


if __name__ == "__main__":
    print(json.dumps(bench_supervise(), indent=1))
