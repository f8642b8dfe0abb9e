"""Section 10 of docs/benchmarks.md: the fast path, the bus tick against its raw hops, memory per
service, Ray against the local pool, and migrate's wall time; each measured in this run.

- **geometric vs exact**: in-process ticks/s per body with either render (bench.ticks, one core).
- **lockstep over the bus per body** (`robograft up BODY`, lockstep, peer and client sessions):
  ticks/s from the first printed episode end to the last, so that the stack's start-up is left
  out; beside it the in-process compute per tick and the raw zenoh hop (a bare relay, `python -m
  bench worker relay`, half the median round trip of an observation-sized sample), measured in
  the same run: budget = compute + hops x raw hop, where hops is the chain simulator -> detector
  -> (adapter) -> controller -> mapper -> simulator.
- **memory per service** of each body's stack, sampled from /proc during the peer run (the peak
  RSS and PSS per process), and the RSS of a bare interpreter after each heavy import, which says
  where a service's memory goes.
- **Ray against the local pool** on the same sweep (experiments.common.evaluate.run_row, the Pioneer on
  the approach set): wall time, Ray on this machine (`ray.init`, its CPUs), and whether the
  episodes are the same.
- **migrate** for an existing controller (`robograft migrate --quick`, or the full budget with
  `--migrate full`): its wall time; off by default (minutes).

    python -m bench.scale [--bodies pioneer,nao,omni] [--skip lockstep,...] [--migrate quick|full] [--out docs/benchmarks.md]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BEGIN, END = "<!-- bench.scale -->", "<!-- /bench.scale -->"
HEAVY = ("numpy", "cv2", "zenoh", "msgspec", "pymunk", "torch", "rerun")
SECTIONS = ("ticks", "lockstep", "pool", "migrate")


def _robograft(*args) -> list[str]:
    return [sys.executable, "-m", "robograft", *args]


def _free_endpoint() -> str:
    """A loopback endpoint of our own, so that benches and tests can run side by side."""
    import socket
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sk.getsockname()[1]}"


# ---- the fast path ------------------------------------------------------------------------------
def bench_renders(bodies, passes: int) -> list[dict]:
    """bench.ticks in a child pinned to one core: the same as section 9, with each render."""
    out = []
    with tempfile.TemporaryDirectory() as d:
        for render in ("exact", "geometric"):
            f = Path(d) / f"{render}.json"
            subprocess.run([sys.executable, "-c", _TICKS, ",".join(bodies), render, str(passes), str(f)],
                           check=True, cwd=ROOT)
            out += json.loads(f.read_text())
    return out


_TICKS = """
import json, sys
from bench.ticks import bench_body, one_core
one_core()
bodies, render, passes, out = sys.argv[1].split(","), sys.argv[2], int(sys.argv[3]), sys.argv[4]
json.dump([bench_body(b, ["approach", "combined"], passes, render) for b in bodies], open(out, "w"))
"""


# ---- lockstep over the bus, and its raw hops ------------------------------------------------------
def raw_hop(n: int = 300) -> dict:
    """Half the round trip of an observation-sized sample through a bare zenoh relay in another
    process, both peer sessions linked through a router here: what one service hop costs at least."""
    import zenoh

    from bench.run import PEER_LISTEN, _wait_matching, open_router
    from services.runtime import zenoh_config
    endpoint = _free_endpoint()
    router = open_router(endpoint)
    from bus_schema import key
    spec = {"mode": "peer", "connect": endpoint, "key": key("bench-scale", "obs"), "key_out": key("bench-scale-out", "obs")}
    relay = subprocess.Popen([sys.executable, "-m", "bench", "worker", "relay", json.dumps(spec)], cwd=ROOT,
                             stdout=subprocess.PIPE, text=True)
    try:
        if relay.stdout.readline().strip() != "READY":
            raise RuntimeError("the relay did not start")
        with zenoh.open(zenoh_config("peer", [endpoint], [PEER_LISTEN])) as s:
            got, lock = threading.Event(), threading.Lock()
            s.declare_subscriber(spec["key_out"], lambda _s: got.set())
            pub = s.declare_publisher(spec["key"], congestion_control=zenoh.CongestionControl.BLOCK)
            _wait_matching(pub)
            payload = os.urandom(220)  # an observation sample is about 200 bytes of msgpack
            rtts = []
            for i in range(n + 30):
                with lock:
                    got.clear()
                    t = time.perf_counter()
                    pub.put(payload)
                    if not got.wait(5.0):
                        raise RuntimeError(f"ping {i}: no pong within 5 s")
                    if i >= 30:  # the first ones open the links
                        rtts.append(time.perf_counter() - t)
    finally:
        relay.terminate()
        relay.wait(10)
        router.close()
    rtts.sort()
    return {"n": n, "hop_us_median": rtts[len(rtts) // 2] / 2 * 1e6, "hop_us_p90": rtts[int(0.9 * len(rtts))] / 2 * 1e6}


EPISODE_LINE = re.compile(r"^\S+\s+#\d+\s+(success|crash|lost|timeout)\s+([0-9.]+) s")


def _mem_kb(pid: int) -> tuple[int, int] | None:
    """(RSS, PSS) of a process in kB: PSS shares each shared page (torch's libraries, say) among
    the processes that map it, so a stack's PSS adds up to what it takes."""
    try:
        rss = pss = None
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Rss:"):
                rss = int(line.split()[1])
            elif line.startswith("Pss:"):
                pss = int(line.split()[1])
        return (rss, pss) if rss is not None and pss is not None else None
    except OSError:
        return None


def _up(body: str, session: str, dt: float = 0.1) -> dict:
    """One `robograft up BODY` on the approach set in lockstep: ticks/s between the first and the
    last episode's end as printed (the stack's start-up left out), and the peak RSS / PSS of the
    launcher and of each service, sampled every 0.2 s from /proc."""
    p = subprocess.Popen(_robograft("up", body, "--scenarios", "approach", "--rerun", "off", "--record", "none",
                                    "--session", session, "--listen", _free_endpoint()),
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1)
    ends, peak = [], {}

    def sample():
        while p.poll() is None:
            for pid, name in [(p.pid, "launcher")] + [(c, _name(c)) for c in _children(p.pid)]:
                m = _mem_kb(pid) if name else None
                if m:
                    old = peak.get(name, (0, 0))
                    peak[name] = (max(old[0], m[0]), max(old[1], m[1]))
            time.sleep(0.2)
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    for line in p.stdout:
        m = EPISODE_LINE.match(line.strip())
        if m:
            ends.append((time.monotonic(), round(float(m.group(2)) / dt)))
    p.wait()
    th.join(5)
    if p.returncode != 0 or len(ends) < 2:
        raise RuntimeError(f"robograft up {body} --session {session} exited {p.returncode} after {len(ends)} episodes")
    ticks = sum(t for _, t in ends[1:])
    return {"episodes": len(ends), "ticks": ticks, "ticks_per_s": ticks / (ends[-1][0] - ends[0][0]),
            "mem_mb": {k: (v[0] / 1024, v[1] / 1024) for k, v in sorted(peak.items(), key=lambda kv: -kv[1][1])}}


def bench_lockstep(bodies, hop: dict, inproc: dict) -> tuple[list[dict], list[dict]]:
    """Per body, lockstep over the bus on peer and client sessions against the budget; and the
    memory of the peer run's stack (what a local stack runs by default)."""
    from sim.bodies import SOURCE
    out, mem = [], []
    for body in bodies:
        hops = 4 if body == SOURCE else 5  # + the adapter into the source body's observation
        row = {"body": body, "hops": hops}
        for session in ("peer", "client"):
            r = _up(body, session)
            if session == "peer":
                mm = r.pop("mem_mb")
                mem.append({"body": body, "session": session, "mem_mb": mm,
                            "total_rss_mb": sum(v[0] for v in mm.values()),
                            "total_pss_mb": sum(v[1] for v in mm.values())})
            else:
                r.pop("mem_mb")
            row[session] = r
        us = inproc.get(body)
        row["inprocess_us_per_tick"] = us
        if us is not None:
            budget = us + hops * hop["hop_us_median"]
            row["budget_us"] = budget
            for session in ("peer", "client"):
                rate = row[session]["ticks_per_s"]
                row[session]["over_budget"] = (1e6 / rate) / budget
                row[session]["vs_inprocess"] = rate / (1e6 / us)
        out.append(row)
    return out, mem


# ---- memory per service ----------------------------------------------------------------------------
def _children(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        q = todo.pop()
        for t in Path(f"/proc/{q}/task").glob("*"):
            try:
                kids = [int(k) for k in (t / "children").read_text().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


def _name(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    argv = [a.decode() for a in argv if a]
    if "-m" in argv:
        return argv[argv.index("-m") + 1]
    return None


_IMPORTS = """
import sys
def rss():
    return int(next(l for l in open("/proc/self/status") if l.startswith("VmRSS:")).split()[1]) / 1024
print("python", rss())
for m in sys.argv[1:]:
    __import__(m)
    print(m, rss())
"""


def import_rss() -> dict:
    """RSS of one interpreter after each heavy import in turn (MB, cumulative)."""
    r = subprocess.run([sys.executable, "-c", _IMPORTS, *HEAVY], capture_output=True, text=True, check=True)
    return {k: float(v) for k, v in (line.split() for line in r.stdout.splitlines())}


def service_imports() -> dict:
    """Which heavy modules each service's module imports, read from a fresh interpreter."""
    out = {}
    for m in ("services.simulator", "services.detector", "services.gaze", "services.adapter", "services.controller",
              "services.action_mapper", "services.recorder"):
        code = f"import sys, {m}; print(' '.join(h for h in {HEAVY!r} if h in sys.modules))"
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
        out[m] = r.stdout.split() if r.returncode == 0 else [f"error: {r.stderr.strip().splitlines()[-1:]}"]
    return out


# ---- Ray against the local pool -------------------------------------------------------------------
_POOL = """
import json, sys, time
from experiments.common.evaluate import Row, plan, run_row
from robograft import pool
backend, out = sys.argv[1], sys.argv[2]
tasks = plan("approach", range(int(sys.argv[3])))
t = time.monotonic()
if backend == "ray":
    import ray
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    init_s = time.monotonic() - t
    pool.use_ray(None)
else:
    init_s = 0.0
t1 = time.monotonic()
eps = run_row(Row("pioneer"), tasks, jobs=2, progress=False)
json.dump({"init_s": init_s, "sweep_s": time.monotonic() - t1, "episodes": eps}, open(out, "w"))
"""


def bench_pool(episodes: int) -> dict:
    res = {}
    with tempfile.TemporaryDirectory() as d:
        for backend in ("local", "ray"):
            f = Path(d) / f"{backend}.json"
            t = time.monotonic()
            subprocess.run([sys.executable, "-c", _POOL, backend, str(f), str(episodes)], check=True, cwd=ROOT,
                           stderr=subprocess.DEVNULL)
            r = json.loads(f.read_text())
            res[backend] = {"wall_s": time.monotonic() - t, "init_s": r["init_s"], "sweep_s": r["sweep_s"],
                            "episodes": len(r["episodes"]), "_eps": r["episodes"]}
    res["same_episodes"] = res["local"].pop("_eps") == res["ray"].pop("_eps")
    return res


def bench_migrate(budget: str) -> dict:
    with tempfile.TemporaryDirectory() as d:
        # the shipped controller (models/controller-best), everything it makes under d
        args = ["migrate", "--out-dir", f"{d}/docs", "--models-dir", f"{d}/models", "--recordings", f"{d}/rec",
                "--no-progress"] + (["--quick"] if budget == "quick" else [])
        t = time.monotonic()
        r = subprocess.run(_robograft(*args), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall = time.monotonic() - t
    return {"budget": budget, "command": "robograft " + " ".join(a.replace(d, "DIR") for a in args),
            "wall_s": wall, "returncode": r.returncode, "error": r.stderr[-400:] if r.returncode else None}


# ---- the section ------------------------------------------------------------------------------------
def render(res: dict) -> str:
    from bench.ticks import TARGET, machine
    L = [BEGIN, "## 10. The fast path, the bus tick against its hops, memory, Ray, migrate", "",
         f"`python -m bench.scale --out docs/benchmarks.md` ({res['when']}; {machine()}). Each table is measured in "
         "this one run; a table that was skipped says so.", ""]
    if "ticks" in res:
        L += ["In-process ticks/s on one core, the defined controller on the shipped `approach,combined` sets (as "
              f"section 9), with each render: `exact` (the default) and `geometric` (`Pipeline(render='geometric')`, "
              f"detections from the geometry, within the tolerance of tests/test_geometric.py). Target {TARGET:.0f}.",
              "", "| body | render | ticks/s | passes | render + detect us/tick | where a tick's time goes (us) |",
              "|---|---|---|---|---|---|"]
        for r in sorted(res["ticks"], key=lambda r: (r["body"], r["render"])):
            st = r["stages_us_per_tick"]
            split = ", ".join(f"{k} {v:.0f}" for k, v in sorted(st.items(), key=lambda kv: -kv[1]))
            L.append(f"| {r['body']} | {r['render']} | {r['ticks_per_s']:.0f} | {r['passes']} | "
                     f"{st.get('render', 0) + st.get('detect', 0):.0f} | {split} |")
        L.append("")
    if "lockstep" in res:
        h = res["hop"]
        L += [f"Lockstep over the bus (`robograft up BODY --scenarios approach --rerun off --record none`, 9 episodes): "
              "ticks/s from the first episode's end to the last's, as printed (the stack's start-up left out; ticks "
              "from each episode's printed time). Raw hop: half the median round trip of a 220-byte sample through a "
              f"bare zenoh relay, peer sessions: {h['hop_us_median']:.0f} us (p90 {h['hop_us_p90']:.0f}, {h['n']} "
              "pings). Budget = in-process us/tick (exact render, above) + hops x raw hop; targets: bus >= 0.5x "
              "in-process, bus tick <= 1.2x the budget.", "",
              "| body | hops | session | ticks/s | x in-process | tick / budget |", "|---|---|---|---|---|---|"]
        for r in res["lockstep"]:
            for s in ("peer", "client"):
                x = r[s]
                vs = f"{x['vs_inprocess']:.2f}" if x.get("vs_inprocess") is not None else "-"
                ob = f"{x['over_budget']:.2f}" if x.get("over_budget") is not None else "-"
                L.append(f"| {r['body']} | {r['hops']} | {s} | {x['ticks_per_s']:.0f} | {vs} | {ob} |")
        L += ["", "Memory of each stack in the peer run above: the peak per process, RSS and PSS (PSS shares a shared "
              "page among the processes that map it, so it adds up; RSS counts torch's libraries once a process). "
              "Target: a Nao stack under 400 MB.", "",
              "| body | total RSS MB | total PSS MB | per process, PSS (RSS) MB |", "|---|---|---|---|"]
        for r in res["rss"]:
            sv = ", ".join(f"{k.rsplit('.', 1)[-1]} {v[1]:.0f} ({v[0]:.0f})" for k, v in r["mem_mb"].items())
            L.append(f"| {r['body']} | {r['total_rss_mb']:.0f} | {r['total_pss_mb']:.0f} | {sv} |")
        imp = res["imports"]
        prev, steps = None, []
        for k, v in imp.items():
            steps.append(f"{k} {v:.0f}" if prev is None else f"{k} {v - prev:+.0f}")
            prev = v
        L += ["", "Where a service's memory goes: one interpreter's RSS after each import in turn (MB): "
              + ", ".join(steps) + ". Heavy modules each service's module imports at start-up (a learned "
              "model's torch comes later, when it loads): "
              + "; ".join(f"`{k}` {', '.join(v) or 'none'}" for k, v in res["service_imports"].items()) + ".", ""]
    if "pool" in res:
        p = res["pool"]
        L += [f"Ray against the local pool: the same sweep ({p['local']['episodes']} Pioneer episodes of the approach "
              "set, `experiments.common.evaluate.run_row`), each in a fresh process; Ray on this machine (`ray.init`, 2 CPUs). "
              f"Same episodes: {'yes' if p['same_episodes'] else '**no**'}.", "",
              "| pool | process wall s | Ray start s | sweep s |", "|---|---|---|---|"]
        for k in ("local", "ray"):
            L.append(f"| {k} | {p[k]['wall_s']:.1f} | {p[k]['init_s']:.1f} | {p[k]['sweep_s']:.1f} |")
        L.append("")
    if "migrate" in res:
        m = res["migrate"]
        ok = "" if m["returncode"] == 0 else f" (exit {m['returncode']}: {m['error']})"
        L += [f"`{m['command']}`: {m['wall_s'] / 60:.1f} min wall{ok}. Target: under 6 minutes on 2 cores (full budget).", ""]
    else:
        L += ["`migrate`'s wall time: not measured in this run (`--migrate quick|full` measures it).", ""]
    L.append(END)
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    from sim.bodies import known_bodies
    p = argparse.ArgumentParser(prog="python -m bench.scale", description=__doc__.split("\n")[0])
    p.add_argument("--bodies", default=",".join(known_bodies()), help="comma-separated declared bodies")
    p.add_argument("--skip", default="", help=f"comma-separated sections to leave out, of {','.join(SECTIONS[:-1])}")
    p.add_argument("--passes", type=int, default=3, help="timed in-process passes per body and render")
    p.add_argument("--pool-episodes", type=int, default=4, help="episodes per approach scenario in the pool sweep")
    p.add_argument("--migrate", choices=("quick", "full"), default=None, help="also time robograft migrate")
    p.add_argument("--json", default=None, help="also write the results to this file")
    p.add_argument("--out", default=None, help="write section 10 of this markdown file (docs/benchmarks.md)")
    args = p.parse_args(argv)
    skip = {s for s in args.skip.split(",") if s}
    if bad := skip - set(SECTIONS):
        p.error(f"--skip {','.join(sorted(bad))}: expected some of {','.join(SECTIONS[:-1])}")
    if args.passes < 1 or args.pool_episodes < 1:
        p.error("--passes and --pool-episodes must be >= 1")
    bodies = [b for b in args.bodies.split(",") if b]
    res: dict = {"when": time.strftime("%Y-%m-%d %H:%M")}

    def say(msg):
        print(msg, file=sys.stderr, flush=True)
    if "ticks" not in skip:
        res["ticks"] = bench_renders(bodies, args.passes)
        say("ticks: " + ", ".join(f"{r['body']} {r['render']} {r['ticks_per_s']:.0f}" for r in res["ticks"]))
    if "lockstep" not in skip:
        res["hop"] = raw_hop()
        say(f"raw hop {res['hop']['hop_us_median']:.0f} us")
        inproc = {r["body"]: r["us_per_tick"] for r in res.get("ticks", []) if r["render"] == "exact"}
        res["lockstep"], res["rss"] = bench_lockstep(bodies, res["hop"], inproc)
        say("lockstep: " + ", ".join(f"{r['body']} peer {r['peer']['ticks_per_s']:.0f} client "
                                     f"{r['client']['ticks_per_s']:.0f}" for r in res["lockstep"]))
        say("memory: " + ", ".join(f"{r['body']} RSS {r['total_rss_mb']:.0f} MB, PSS {r['total_pss_mb']:.0f} MB"
                                   for r in res["rss"]))
        res["imports"] = import_rss()
        res["service_imports"] = service_imports()
    if "pool" not in skip:
        res["pool"] = bench_pool(args.pool_episodes)
        say(f"pool: {res['pool']}")
    if args.migrate:
        res["migrate"] = bench_migrate(args.migrate)
        say(f"migrate: {res['migrate']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=str))
    if args.out:
        from bench.mutations import write_section
        write_section(render(res), Path(args.out), BEGIN, END)
        say(f"wrote section 10 of {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
