"""Four robots at once (issue 12, item 7): two Pioneer and two Nao stacks in realtime at 10 Hz on
this machine, each around its own embedded router, every service its own process.

  from bench.load import bench_load; bench_load()
  python -m bench.load [--seconds S] [--pioneers N] [--naos N]

Per stack, from a session attached like any service's (bench.harness.Observer): frames seen and the
rate they came at, frame -> command latency (camera tick k arriving -> cmd tick k arriving) p50 and
p99, and missed command deadlines: ticks whose command came more than one period (100 ms) after
their frame, or never; the simulator's own count of stale commands (`stale_stops`: the robot
stopped because the latest command was too old). CPU per service: its process's user + system
time over the window, in % of one core. The target (no missed deadline) is reported, not tuned.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

PERIOD_S = 0.1
RUNS = {"pioneer": ("combined", "combined"), "nao": ("approach", "approach")}


def _cpu_s(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _missed(obs) -> tuple[int, int]:
    """(ticks seen, ticks whose cmd came later than a period after the frame, or not at all)."""
    with obs.lock:
        cam, cmd = dict(obs.t["camera"]), dict(obs.t["cmd"])
    last = max(cam) if cam else None
    n = missed = 0
    for k, t in cam.items():
        if k == last:
            continue  # the window closed on it
        n += 1
        if k not in cmd or cmd[k] - t > PERIOD_S * 1e9:
            missed += 1
    return n, missed


def bench_load(seconds: float = 40.0, pioneers: int = 2, naos: int = 2) -> dict:
    from bench.harness import Observer, other_load, sim_counters
    from robograft.launcher import Stack, free_endpoint
    robots = ["pioneer"] * pioneers + ["nao"] * naos
    out = {"name": "load", "seconds": seconds, "period_ms": PERIOD_S * 1e3, "cpus": os.cpu_count(), "stacks": []}
    with tempfile.TemporaryDirectory(prefix="bench-load-") as tmp:
        stacks, observers = [], []
        try:
            for i, robot in enumerate(robots):
                scen, behaviour = RUNS[robot]
                st = Stack(robot, endpoint=free_endpoint(), rerun="off", record="no-camera",
                           run_dir=Path(tmp) / f"{robot}-{i}", quiet=True,
                           params={"scenarios": scen, "episodes": 20, "mode": "realtime", "behaviour": behaviour,
                                   "policy": "defined"})
                ob = Observer(st.endpoint, "client", robot)
                st.start(before_simulator=ob.attach)
                stacks.append(st)
                observers.append(ob)
            for ob in observers:  # the window starts with every robot running
                with ob.lock:
                    for v in ob.t.values():
                        v.clear()
            cpu0 = {(i, p.name): _cpu_s(p.popen.pid) for i, st in enumerate(stacks) for p in st.procs.values()}
            load0 = other_load(1.0)
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                for st in stacks:
                    while st.next_event(0.0) is not None:
                        pass  # drained: the launchers' queues stay short
                    st.check_processes()
                time.sleep(0.2)  # polling the launchers' queues, nothing waited on
            wall = time.monotonic() - t0
            cpu1 = {(i, p.name): _cpu_s(p.popen.pid) for i, st in enumerate(stacks) for p in st.procs.values()}
            status = [st.status() for st in stacks]
        finally:
            for ob in observers:
                ob.close()
            for st in stacks:
                try:
                    st.stop()
                except Exception:  # noqa: BLE001 - one stack's stop must not leave the others running
                    pass
        for i, (robot, ob) in enumerate(zip(robots, observers)):
            n, missed = _missed(ob)
            cpu = {name: round(100 * (cpu1[(j, name)] - cpu0[(j, name)]) / wall, 1)
                   for (j, name) in cpu1 if j == i and cpu1[(j, name)] is not None and cpu0.get((j, name)) is not None}
            out["stacks"].append({"robot": robot, "frames": len(ob.t["camera"]),
                                  "frames_per_s": round(len(ob.t["camera"]) / wall, 2),
                                  "frame_to_cmd": ob.segment("camera", "cmd"), "ticks": n, "missed_deadlines": missed,
                                  "stale_stops": sim_counters(status[i]).get("stale_stops", 0), "cpu_pct": cpu})
        out["wall_s"] = round(wall, 1)
        out["load_before"] = load0
    total = sum(s["missed_deadlines"] for s in out["stacks"])
    out["missed_deadlines"] = total
    out["meets_target"] = total == 0
    out["cpu_pct_by_service"] = {}
    for s in out["stacks"]:
        for name, v in s["cpu_pct"].items():
            out["cpu_pct_by_service"].setdefault(f"{s['robot']}/{name}", []).append(v)
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=40.0, help="measurement window (default 40)")
    p.add_argument("--pioneers", type=int, default=2, help="Pioneer stacks (default 2)")
    p.add_argument("--naos", type=int, default=2, help="Nao stacks (default 2)")
    a = p.parse_args()
    print(json.dumps(bench_load(a.seconds, a.pioneers, a.naos), indent=1, default=str))
