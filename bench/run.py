"""`make bench`: what robograft's bus costs on this machine, beside its peer, in one run.

  python -m bench [--quick] [--out docs/benchmarks.md] [--json F] [--skip zenoh,dora,...]

Sections (each figure with p50 / p99 / n, its target and PASS / MISS), written to
docs/benchmarks.md with the machine they were measured on:
  1. raw zenoh-python hop between two spawned processes through a router embedded here
     (client sessions), beside the alternatives for the camera frame: peer sessions (gossip
     through the router, then direct links), express publishers, explicit zenoh shared
     memory, and shared memory switched off;
  2. the hop of a robograft service that only re-publishes (services.runtime.Service:
     decode + validate + encode), against the direct hop and a bare zenoh relay;
  3. dora-rs 1.1 (in its own venv, `.bench-venv/`): a sender and a receiver node, same payloads;
  4. the Pioneer stack's frame-to-command latency in realtime mode, observed from here;
  5. lockstep ticks per second over the bus, and in-process, with where the tick goes;
  6. hooks: bench.nao, bench.policy, bench.swap, bench.mapper, bench.recording, bench.load,
     bench.supervise, bench.startup.

Latency is one-way: the sender stamps `time.monotonic_ns()` into the sample just before it
packs and publishes it, the receiver reads the clock once it has unpacked it (same machine,
same clock), so every hop includes msgpack pack + unpack. The variants of a comparison run
interleaved, sample by sample, so a busy moment of the machine hits them alike. Workers are
started with subprocess (never fork), each in its own process group, and all are stopped
in `finally`, whatever happens.
"""
from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import os
import platform
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import msgspec
import numpy as np

from bench.stats import stats_us
from bus_schema import key
from robograft.supervisor import stop_group

ROOT = Path(__file__).resolve().parent.parent
BENCH_VENV = ROOT / ".bench-venv"
DOCS = ROOT / "docs" / "benchmarks.md"
DORA_PACKAGES = ("dora-rs==1.1.*", "dora-rs-cli==1.1.*", "msgpack")
DORA_NODE = Path(__file__).resolve().parent / "dora_node.py"

SERVICE_RATIO_TARGET = 1.3  # service hop p50 <= 1.3 x raw hop p50, same payload
BUS_TICKS_TARGET = 200.0  # lockstep ticks/s over the bus
INPROC_TICKS_TARGET = 2000.0  # ticks/s in-process
DORA_FRAME_REF_US = 400.0  # what dora was seen to do on this kind of machine (the brief)

# The two payloads, real sample types: name -> (a key it is valid on, the key a relay
# re-publishes it on, seconds between two samples of an experiment).
PAYLOADS = {
    "small": (key("bench", "obs"), key("bench", "obs_as", "pioneer"), 0.002),
    "frame": (key("bench", "camera"), key("bench-out", "camera"), 0.004),
}


class BenchError(RuntimeError):
    pass


@dataclass
class BenchConfig:
    """How much to measure; the defaults keep the whole bench under ~5 minutes."""
    n_small: int = 1000  # measured samples per small-payload variant
    n_frame: int = 500  # measured samples per frame variant
    warmup: int = 100  # samples per variant sent first and not measured (links, caches, peer gossip)
    realtime_s: float = 25.0  # cap on each realtime stack run (10 ticks/s)
    lockstep_episodes: int = 1  # per lockstep run (the approach set: 9 episodes, ~390 ticks)
    lockstep_reps: int = 3  # lockstep runs per session mode, alternating client / peer
    service_reps: int = 3  # rounds of the service-hop experiments (one after another); the verdict is the median
    skip: frozenset = frozenset()
    quick: bool = False
    wait_quiet_s: float = 30.0  # total time the run may wait for other processes to go quiet

    @classmethod
    def quick_config(cls, skip=frozenset()) -> "BenchConfig":
        return cls(n_small=60, n_frame=40, warmup=20, realtime_s=8.0, lockstep_reps=1, service_reps=1, skip=skip, quick=True,
                   wait_quiet_s=0.0)


# ---- statistics ------------------------------------------------------------------------
def fmt_us(s: dict | None) -> str:
    if not s or not s.get("n"):
        return "—"
    return f"{s['p50']:.0f} / {s['p99']:.0f} (n={s['n']})"


def verdict(ok: bool | None) -> str:
    return "—" if ok is None else ("PASS" if ok else "MISS")


def log(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---- processes ------------------------------------------------------------------------
class Procs:
    """Every subprocess the bench starts, each in its own process group, all stopped at the end."""

    def __init__(self):
        self.items: list[subprocess.Popen] = []

    def spawn(self, cmd: list[str], log_path: Path, env: dict | None = None, stdout_pipe: bool = False,
              cwd: Path | None = None) -> subprocess.Popen:
        e = dict(os.environ if env is None else env)
        e.setdefault("PYTHONUNBUFFERED", "1")
        e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
        logf = open(log_path, "ab")
        try:
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE if stdout_pipe else logf, stderr=logf, env=e,
                                 cwd=str(cwd or ROOT), start_new_session=True)
        finally:
            logf.close()
        p.log_path = log_path  # type: ignore[attr-defined]
        self.items.append(p)
        return p

    @staticmethod
    def stop(p: subprocess.Popen, timeout: float = 5.0) -> None:
        stop_group(p, timeout)
        if p.stdout:
            p.stdout.close()

    def stop_all(self) -> None:
        for p in reversed(self.items):
            self.stop(p)
        self.items.clear()


def tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(Path(path).read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def wait_ready(p: subprocess.Popen, timeout: float, what: str) -> None:
    """Block until the worker prints READY on stdout (it has declared what it needs)."""
    t_end = time.monotonic() + timeout
    while True:
        left = t_end - time.monotonic()
        if left <= 0:
            raise BenchError(f"{what}: not ready after {timeout:.0f} s\n{tail(p.log_path)}")
        r, _, _ = select.select([p.stdout], [], [], left)
        if not r:
            continue
        line = p.stdout.readline()
        if not line:
            p.wait(2)
            raise BenchError(f"{what}: exited with {p.returncode} before it was ready\n{tail(p.log_path)}")
        if line.strip() == b"READY":
            return


def wait_exit(p: subprocess.Popen, timeout: float, what: str) -> int:
    try:
        return p.wait(timeout)
    except subprocess.TimeoutExpired:
        raise BenchError(f"{what}: still running after {timeout:.0f} s\n{tail(p.log_path)}") from None



def _proc_times() -> dict:
    """pid -> (utime + stime in ticks, command name) for every process."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            raw = (d / "stat").read_text()
            name = raw[raw.index("(") + 1:raw.rindex(")")]
            f = raw[raw.rindex(")") + 2:].split()
            out[int(d.name)] = (int(f[11]) + int(f[12]), name)
        except (OSError, ValueError, IndexError):
            continue
    return out


def other_load(window: float = 1.0) -> dict:
    """CPU used by other processes while the bench idles: the figures are only as clean as this."""
    try:
        hz = os.sysconf("SC_CLK_TCK")
        a = _proc_times()
        time.sleep(window)
        b = _proc_times()
    except OSError:
        return {"busy_cores": float("nan"), "top": []}
    me = os.getpid()
    use = {}
    for pid, (t, name) in b.items():
        if pid == me or pid not in a:
            continue
        dt = (t - a[pid][0]) / hz / window
        if dt > 0:
            use[name] = use.get(name, 0.0) + dt
    top = sorted(use.items(), key=lambda kv: -kv[1])[:3]
    return {"busy_cores": sum(use.values()), "top": [(n, round(c, 2)) for n, c in top if c >= 0.05]}


def cpu_ticks() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs: steal is time the hypervisor ran something else."""
    try:
        f = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return 0, 0
    return (f[7] if len(f) > 7 else 0), sum(f[:8])


def sleep_jitter(seconds: float = 3.0) -> dict:
    """Oversleep of `time.sleep(1 ms)` in a bare Python loop: the floor under every p99 here."""
    over, t_end = [], time.monotonic() + seconds
    while time.monotonic() < t_end:
        t = time.monotonic_ns()
        time.sleep(0.001)
        over.append(time.monotonic_ns() - t - 1_000_000)
    s = stats_us(over)
    s["over_5ms"] = int(sum(1 for x in over if x > 5_000_000))
    s["seconds"] = seconds
    return s


QUIET_CORES = 0.25  # other processes' CPU below which the machine counts as quiet


def note_load(ctx: "Ctx", where: str) -> None:
    """Sample the other processes' load; while it is high, wait (from a budget for the whole run)."""
    ld = other_load(1.0)
    waited = 0.0
    while ld["busy_cores"] > QUIET_CORES and ctx.quiet_budget > 0:
        if waited == 0.0:
            log(f"  machine busy ({where}): other processes use {ld['busy_cores']:.2f} cores ("
                + ", ".join(f"{n} {c:.2f}" for n, c in ld["top"]) + f"); waiting up to {ctx.quiet_budget:.0f} s")
        t = time.monotonic()
        ld = other_load(1.0)
        dt = time.monotonic() - t
        waited += dt
        ctx.quiet_budget -= dt
    ctx.results.setdefault("load", []).append({"where": where, "waited_s": round(waited, 1), **ld})
    if ld["busy_cores"] > QUIET_CORES:
        log(f"  note: other processes use {ld['busy_cores']:.2f} cores ({where}): "
            + ", ".join(f"{n} {c:.2f}" for n, c in ld["top"]) + " - figures are disturbed")


# ---- payloads -------------------------------------------------------------------------
def make_templates(d: Path) -> dict:
    """Write one msgpack template per payload; returns {name: (path, size in bytes)}."""
    from bus_schema import header
    from bus_schema.samples import encode
    rng = np.random.default_rng(0)
    small = header(0, 0.0, 0, 0, "bench/sender")
    small.update({"kind": "pioneer",
                  "target": {"x": 0.12, "y": -0.05, "size": 0.21, "time": 0.0, "visible": 1},
                  "obstacle": {"x": -0.4, "y": 0.3, "size": 0.004, "time": 0.0, "visible": 1}})
    frame = header(0, 0.0, 0, 0, "bench/sender")
    frame.update({"width": 320, "height": 240, "encoding": "bgr8",
                  "data": rng.integers(0, 256, 320 * 240 * 3, dtype=np.uint8).tobytes(),
                  "camera_pose": [0.1, 0.2, 0.7, 0.3, 0.38, 0.0]})
    out = {}
    for name, body in (("small", small), ("frame", frame)):
        body.update({"i": 0, "t_ns": time.monotonic_ns()})  # uint64 like every real stamp
        b = encode(PAYLOADS[name][0], body, check=True)
        p = d / f"{name}.msgpack"
        p.write_bytes(b)
        out[name] = (p, len(b))
    return out


# ---- workers (run as `python -m bench worker ROLE SPEC_JSON`) ----------------------
PEER_LISTEN = "tcp/127.0.0.1:0"


def _session_config(spec: dict):
    from services.runtime import zenoh_config
    listen = [PEER_LISTEN] if spec["mode"] == "peer" else None
    return zenoh_config(spec["mode"], [spec["connect"]], listen, spec.get("cfg", []))


class _Sessions:
    """One zenoh session per distinct (mode, --cfg) of the variants a worker serves."""

    def __init__(self, connect: str):
        import zenoh
        self.zenoh, self.connect, self.open = zenoh, connect, {}

    def get(self, v: dict):
        k = (v["mode"], tuple(v.get("cfg", ())))
        if k not in self.open:
            self.open[k] = self.zenoh.open(_session_config({"mode": v["mode"], "connect": self.connect,
                                                             "cfg": list(v.get("cfg", ()))}))
        return self.open[k]

    def close(self) -> None:
        for s in self.open.values():
            s.close()


def _wait_matching(pub, timeout: float = 10.0) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pub.matching_status.matching:
            return True
        time.sleep(0.01)
    return False


def _stop_event() -> threading.Event:
    ev = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: ev.set())
    signal.signal(signal.SIGINT, lambda *_: ev.set())
    return ev


def _w_recv(spec: dict) -> None:
    """Receives every variant of an experiment; per variant: one-way latencies after the warm-up."""
    warmup, total = spec["warmup"], spec["warmup"] + spec["n"]
    res = {v["name"]: {"lat_ns": [], "seen": set(), "shm": 0, "received": 0} for v in spec["variants"]}
    pending = set(res)
    lock, done = threading.Lock(), threading.Event()

    def handler(name):
        r = res[name]

        def on_sample(s):
            zb = s.payload
            is_shm = zb.as_shm() is not None
            d = msgpack.unpackb(zb.to_bytes(), raw=False)
            t = time.monotonic_ns()
            i = d["i"]
            r["received"] += 1
            if i < total:
                r["seen"].add(i)
                r["shm"] += is_shm
                if i >= warmup:
                    r["lat_ns"].append((i, t - d["t_ns"]))
            if i >= total - 1:
                with lock:
                    pending.discard(name)
                    if not pending:
                        done.set()
        return on_sample

    sessions = _Sessions(spec["connect"])
    try:
        subs = [sessions.get(v).declare_subscriber(v["sub"], handler(v["name"])) for v in spec["variants"]]
        print("READY", flush=True)
        done.wait(spec["timeout"])
        time.sleep(0.05)
        for s in subs:
            s.undeclare()
    finally:
        sessions.close()
    Path(spec["out"]).write_text(json.dumps({k: {"lat_ns": r["lat_ns"], "delivered": len(r["seen"]), "expected": total,
                                                 "shm": r["shm"], "received": r["received"]} for k, r in res.items()}))


def _w_send(spec: dict) -> None:
    """Round-robin over the variants: sample i of every variant, one every `period`."""
    import zenoh
    d = msgpack.unpackb(Path(spec["template"]).read_bytes(), raw=False)
    total = spec["warmup"] + spec["n"] + spec.get("tail", 10)
    period = spec["period"]
    sessions = _Sessions(spec["connect"])
    try:
        pubs = []
        for v in spec["variants"]:
            pub = sessions.get(v).declare_publisher(v["pub"], encoding=zenoh.Encoding("application/msgpack"),
                                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                                    express=bool(v.get("express")))
            pubs.append((v, pub))
        for v, pub in pubs:
            if not _wait_matching(pub, 15.0):
                raise SystemExit(f"sender: no subscriber matched {v['pub']} within 15 s")
        # Peers link directly only after gossip: give it time, the warm-up covers the rest.
        time.sleep(0.5 if any(v["mode"] == "peer" for v in spec["variants"]) else 0.2)
        provider = policy = None
        if any(v.get("shm") for v in spec["variants"]):
            from zenoh import shm
            size = len(msgpack.packb(d, use_bin_type=True)) + 64
            provider = shm.ShmProvider.default_backend(size * 32)
            policy = shm.BlockOn(shm.GarbageCollect())
        t_next = time.monotonic()
        for i in range(total):
            for v, pub in pubs:
                t_next += period
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                d["i"] = i
                d["t_ns"] = time.monotonic_ns()
                b = msgpack.packb(d, use_bin_type=True)
                if v.get("shm"):
                    buf = provider.alloc(len(b), policy=policy)
                    buf[:] = b
                    pub.put(buf)
                else:
                    pub.put(b)
        time.sleep(0.3)  # let the tail drain before close
    finally:
        sessions.close()


def _w_relay(spec: dict) -> None:
    """A bare zenoh-python relay: forwards the payload as it came, no decode."""
    import zenoh
    stop = _stop_event()
    with zenoh.open(_session_config(spec)) as session:
        pub = session.declare_publisher(spec["key_out"], encoding=zenoh.Encoding("application/msgpack"),
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        express=bool(spec.get("express")))
        session.declare_subscriber(spec["key"], lambda s: pub.put(s.payload))
        _wait_matching(pub)
        print("READY", flush=True)
        stop.wait()


def _w_srelay(spec: dict) -> None:
    """A robograft service that only re-publishes: the shell's decode + validate + encode."""
    from bus_schema import parse_key
    from bus_schema.samples import HEADER
    from services import runtime
    p = argparse.ArgumentParser()
    runtime.add_common_args(p)
    argv = ["--robot", spec["robot"], "--instance", "relay", "--mode", spec["mode"], "--connect", spec["connect"],
            "--log-level", "WARNING"]
    if spec["mode"] == "peer":
        argv += ["--listen", PEER_LISTEN]
    for c in spec.get("cfg", []):
        argv += ["--cfg", c]
    args = p.parse_args(argv)
    svc = runtime.Service("relay", args, {"bench": True})
    k_in, k_out = parse_key(spec["key"]), parse_key(spec["key_out"])
    pub = svc.publisher(k_out["topic"], k_out["kind"])
    if pub.key != spec["key_out"]:
        raise SystemExit(f"relay publishes {pub.key}, expected {spec['key_out']}")
    if spec.get("express"):
        # runtime.Publisher with express=True, applied here: the same publisher, no batching.
        import zenoh
        pub.pub.undeclare()
        pub.pub = svc.session.declare_publisher(pub.key, encoding=zenoh.Encoding("application/msgpack"),
                                                congestion_control=zenoh.CongestionControl.BLOCK, express=True)

    def on_sample(d):
        body = {k: v for k, v in d.items() if k not in HEADER}
        pub.put(body, d["stamp"], d["tick"], d["episode"])

    svc.subscribe(k_in["topic"], on_sample, kind=k_in["kind"], robot=k_in["robot"])
    svc.announce()
    _wait_matching(pub.pub)
    print("READY", flush=True)
    svc.run()
    Path(spec["out"]).write_text(json.dumps(svc.status()))


WORKERS = {"recv": _w_recv, "send": _w_send, "relay": _w_relay, "srelay": _w_srelay}


# ---- the run --------------------------------------------------------------------------
@dataclass
class Ctx:
    cfg: BenchConfig
    tmp: Path
    procs: Procs
    endpoint: str = ""
    templates: dict = field(default_factory=dict)
    results: dict = field(default_factory=dict)
    quiet_budget: float = 0.0  # seconds the run may still spend waiting for a quiet machine


def _worker_cmd(role: str, spec: dict) -> list[str]:
    return [sys.executable, "-m", "bench", "worker", role, json.dumps(spec)]


def variant(name: str, payload: str, mode: str = "client", express: bool = False, shm: bool = False,
            cfg: tuple = (), via: str | None = None) -> dict:
    """One path of an experiment, on keys of its own: rg/bench-<name>/obs or .../camera.

    via None: sender -> receiver. via "raw" / "service": sender -> relay -> receiver, the relay
    re-publishing on obs_as/pioneer (small) or on the robot `<robot>-out` (frame): real keys.
    """
    robot = f"bench-{name}"
    topic = "obs" if payload == "small" else "camera"
    pub = key(robot, topic)
    sub, relay_robot = pub, None
    if via:
        if payload == "small":
            sub, relay_robot = key(robot, "obs_as", "pioneer"), robot
        else:
            sub, relay_robot = key(f"{robot}-out", "camera"), f"{robot}-out"
    return {"name": name, "payload": payload, "mode": mode, "express": express, "shm": shm, "cfg": list(cfg),
            "via": via, "pub": pub, "sub": sub, "relay_robot": relay_robot}


def experiment(ctx: Ctx, title: str, payload: str, variants: list[dict]) -> dict:
    """Sender, receiver and the relays of `variants` as processes; the variants interleaved.

    The sender sends sample i of every variant in turn, one sample every payload period, so
    every variant sees the same machine at the same time: a busy moment hits them all.
    """
    period = PAYLOADS[payload][2]
    n = ctx.cfg.n_small if payload == "small" else ctx.cfg.n_frame
    total = ctx.cfg.warmup + n
    slug = title.replace(" ", "-")
    out = ctx.tmp / f"{slug}.json"
    base = {"connect": ctx.endpoint, "n": n, "warmup": ctx.cfg.warmup, "variants": variants}
    run_s = total * period * len(variants)
    recv = ctx.procs.spawn(_worker_cmd("recv", dict(base, out=str(out), timeout=run_s + 30)),
                           ctx.tmp / f"{slug}-recv.log", stdout_pipe=True)
    relays = []
    try:
        wait_ready(recv, 30, f"{title} receiver")
        for v in variants:
            if not v["via"]:
                continue
            role = "srelay" if v["via"] == "service" else "relay"
            spec = {"connect": ctx.endpoint, "mode": v["mode"], "cfg": v["cfg"], "express": v["express"],
                    "key": v["pub"], "key_out": v["sub"], "robot": v["relay_robot"],
                    "out": str(ctx.tmp / f"{slug}-{v['name']}-relay.json")}
            r = ctx.procs.spawn(_worker_cmd(role, spec), ctx.tmp / f"{slug}-{v['name']}-relay.log", stdout_pipe=True)
            relays.append((v, r))
            wait_ready(r, 30, f"{title} relay {v['name']}")
        send = ctx.procs.spawn(_worker_cmd("send", dict(base, period=period, template=str(ctx.templates[payload][0]))),
                               ctx.tmp / f"{slug}-send.log")
        rc = wait_exit(send, run_s + 60, f"{title} sender")
        if rc != 0:
            raise BenchError(f"{title} sender exited {rc}\n{tail(send.log_path)}")
        wait_exit(recv, 40, f"{title} receiver")
    finally:
        for _, r in relays:
            Procs.stop(r)
        Procs.stop(recv)
    if not out.exists():
        raise BenchError(f"{title}: the receiver wrote no result\n{tail(recv.log_path)}")
    got = json.loads(out.read_text())
    res = {}
    for v in variants:
        r = got[v["name"]]
        e = dict(v, label=v["name"], experiment=title, bytes=ctx.templates[payload][1],
                 lat=stats_us([x for _, x in r["lat_ns"]]), by_i={int(i): x for i, x in r["lat_ns"]},
                 delivered=r["delivered"], expected=r["expected"], shm_received=r["shm"])
        st = ctx.tmp / f"{slug}-{v['name']}-relay.json"
        if v["via"] == "service" and st.exists():
            status = json.loads(st.read_text())
            e["relay_rejected"] = sum(status.get("rejected", {}).values())
            e["relay_published"] = sum(status.get("published", {}).values())
        res[v["name"]] = e
        log(f"  {v['name']:<26} {fmt_us(e['lat'])} µs  delivered {e['delivered']}/{e['expected']}"
            f"{'  shm rx ' + str(e['shm_received']) if e['shm_received'] else ''}")
    return res


def codec_costs(ctx: Ctx) -> dict:
    """What the service shell does to one sample, in this process: decode + validate, encode.

    `decode` is bus_schema's: a typed msgspec decode that validates (the "validate" column
    alone), then the same bytes decoded untyped into the dict a handler gets."""
    import msgspec

    from bus_schema import decode, header
    from bus_schema.samples import HEADER, encode, sample_type_for_key
    out = {}
    for name, (path, size) in ctx.templates.items():
        k_in, k_out = PAYLOADS[name][0], PAYLOADS[name][1]
        b = path.read_bytes()
        d = decode(k_in, b)
        body = {k: v for k, v in d.items() if k not in HEADER}
        typed = msgspec.msgpack.Decoder(sample_type_for_key(k_in))

        def republish():
            h = header(1, d["stamp"], d["tick"], d["episode"], "relay/relay")
            h.update(body)
            return encode(k_out, h)
        out[name] = {"bytes": size,
                     "unpackb": _median_us(lambda: msgpack.unpackb(b, raw=False), 300),
                     "validate (typed decode)": _median_us(lambda: typed.decode(b), 300),
                     "decode (validate + dict)": _median_us(lambda: decode(k_in, b), 300),
                     "header + encode": _median_us(republish, 300),
                     "packb": _median_us(lambda: msgpack.packb(d, use_bin_type=True), 300),
                     "bytes copy": _median_us(lambda: bytearray(b), 300)}
    log("  codec: " + "; ".join(f"{k} decode {v['decode (validate + dict)']:.1f} µs, encode "
                               f"{v['header + encode']:.1f} µs" for k, v in out.items()))
    return out


def open_router(endpoint: str):
    import zenoh

    from services.runtime import zenoh_config
    return zenoh.open(zenoh_config("router", listen=[endpoint]))


NO_SHM = ("transport/shared_memory/enabled:false",)
NO_BATCH = ("transport/link/tx/queue/batching/enabled:false",)


def experiments() -> list[tuple[str, str, list[dict]]]:
    """Sections 1 and 2 as interleaved experiments: (title, payload, variants)."""
    s, f = "small", "frame"
    return [
        ("transport small", s, [variant("client", s), variant("peer", s, "peer"),
                                variant("client-express", s, express=True),
                                variant("peer-express", s, "peer", express=True),
                                variant("client-nobatch", s, cfg=NO_BATCH)]),
        ("transport frame", f, [variant("client", f), variant("peer", f, "peer"),
                                variant("client-express", f, express=True),
                                variant("peer-express", f, "peer", express=True),
                                variant("client-shm", f, shm=True), variant("peer-shm", f, "peer", shm=True),
                                variant("client-noshm", f, cfg=NO_SHM), variant("peer-noshm", f, "peer", cfg=NO_SHM)]),
        ("service small client", s, [variant("direct", s), variant("bare-relay", s, via="raw"),
                                     variant("service", s, via="service"),
                                     variant("direct-express", s, express=True),
                                     variant("service-express", s, express=True, via="service")]),
        ("service small peer", s, [variant("direct", s, "peer"), variant("bare-relay", s, "peer", via="raw"),
                                   variant("service", s, "peer", via="service")]),
        ("service frame client", f, [variant("direct", f), variant("bare-relay", f, via="raw"),
                                     variant("service", f, via="service")]),
        ("service frame peer", f, [variant("direct", f, "peer"), variant("bare-relay", f, "peer", via="raw"),
                                   variant("service", f, "peer", via="service"),
                                   variant("direct-express", f, "peer", express=True),
                                   variant("service-express", f, "peer", express=True, via="service")]),
    ]


def bench_zenoh(ctx: Ctx) -> None:
    """Sections 1 and 2: raw hops, the frame-path alternatives, the service relay.

    The service experiments run `service_reps` rounds, one round after another (a ratio near
    the target moves by 0.2-0.4x from one run to the next here); `experiments` keeps the
    first round of each, `experiment_runs` every round."""
    ctx.results["codec"] = codec_costs(ctx)
    exps = ctx.results.setdefault("experiments", {})
    runs = ctx.results.setdefault("experiment_runs", {})
    plan = experiments()
    rounds = [(r, *x) for r in range(ctx.cfg.service_reps) for x in plan if r == 0 or x[0].startswith("service")]
    for i, (rep, title, payload, variants) in enumerate(rounds, 1):
        note_load(ctx, title)
        log(f"[zenoh {i}/{len(rounds)}] {title}{f' (round {rep + 1})' if rep else ''}: "
            f"{', '.join(v['name'] for v in variants)} (interleaved)")
        try:
            res = experiment(ctx, title, payload, variants)
        except BenchError as e:
            log(f"  {title} FAILED: {e}")
            res = {"error": str(e).splitlines()[0]}
        runs.setdefault(title, []).append(res)
        exps.setdefault(title, res)


# ---- dora ---------------------------------------------------------------------------------
def ensure_bench_venv() -> tuple[Path | None, str]:
    """The bench's own venv with dora-rs 1.1; returns (dora binary, version) or (None, reason)."""
    py, dora = BENCH_VENV / "bin" / "python", BENCH_VENV / "bin" / "dora"
    probe = [str(py), "-c", "import dora, msgpack, importlib.metadata as m; print(m.version('dora-rs'))"]

    def version() -> str | None:
        if not (py.exists() and dora.exists()):
            return None
        r = subprocess.run(probe, capture_output=True, text=True, timeout=60)
        v = r.stdout.strip()
        return v if r.returncode == 0 and v.startswith("1.1") else None

    v = version()
    if v:
        return dora, v
    log(f"creating {BENCH_VENV.name}/ with {' '.join(DORA_PACKAGES)} (first run only)")
    try:
        if not py.exists():
            subprocess.run([sys.executable, "-m", "venv", str(BENCH_VENV)], check=True, capture_output=True,
                           timeout=120)
        r = subprocess.run([str(py), "-m", "pip", "install", "--quiet", *DORA_PACKAGES], capture_output=True, text=True,
                           timeout=600)
        if r.returncode != 0:
            lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("WARNING")]
            return None, f"pip install failed: {(lines or ['?'])[-1][:200]}"
    except (subprocess.SubprocessError, OSError) as e:
        return None, f"could not create {BENCH_VENV.name}: {e}"
    v = version()
    return (dora, v) if v else (None, "dora-rs 1.1 not importable after install")


DATAFLOW = """\
# written by bench: a sender and a receiver node, the receiver says when it is ready
nodes:
  - id: receiver
    path: {node}
    args: receiver {out} {n} {warmup}
    inputs:
      sample:
        source: sender/sample
        queue_size: 64
    outputs: [ready]
  - id: sender
    path: {node}
    args: sender {template} {n} {warmup} {period}
    inputs:
      ready: receiver/ready
    outputs: [sample]
"""


def dora_hop(ctx: Ctx, dora: Path, payload: str) -> dict:
    period = PAYLOADS[payload][2]
    n = ctx.cfg.n_small if payload == "small" else ctx.cfg.n_frame
    d = ctx.tmp / f"dora-{payload}"
    d.mkdir(exist_ok=True)
    out = d / "result.json"
    yml = d / "dataflow.yml"
    yml.write_text(DATAFLOW.format(node=DORA_NODE, out=out, n=n, warmup=ctx.cfg.warmup, period=period,
                                   template=ctx.templates[payload][0]))
    env = dict(os.environ)
    env["PATH"] = str(BENCH_VENV / "bin") + os.pathsep + env.get("PATH", "")
    env.pop("PYTHONPATH", None)
    env["VIRTUAL_ENV"] = str(BENCH_VENV)
    budget = (ctx.cfg.warmup + n) * period + 40
    p = ctx.procs.spawn([str(dora), "run", str(yml), "--stop-after", f"{int(budget)}s", "--log-level", "warn"],
                        d / "dora.log", env=env, cwd=d)
    try:
        wait_exit(p, budget + 15, f"dora {payload}")
    finally:
        Procs.stop(p)
    if not out.exists():
        raise BenchError(f"dora {payload}: the receiver wrote no result\n{tail(d / 'dora.log')}")
    r = json.loads(out.read_text())
    res = {"label": f"dora-{payload}", "payload": payload, "bytes": ctx.templates[payload][1],
           "lat": stats_us(r["lat_ns"]), "delivered": r["received"], "expected": r["expected"]}
    log(f"  dora-{payload:<23} {fmt_us(res['lat'])} µs  delivered {res['delivered']}/{res['expected']}")
    return res


def bench_dora(ctx: Ctx) -> None:
    log("[dora] dora-rs 1.1 sender -> receiver")
    dora, info = ensure_bench_venv()
    if dora is None:
        ctx.results["dora"] = {"error": info}
        log(f"  dora: not measured ({info})")
        return
    res = {"version": info}
    for payload in ("small", "frame"):
        try:
            res[payload] = dora_hop(ctx, dora, payload)
        except BenchError as e:
            res[payload] = {"error": str(e).splitlines()[0]}
            log(f"  dora {payload} FAILED: {e}")
    ctx.results["dora"] = res


# ---- the Pioneer stack ------------------------------------------------------------------------
def _stack(ctx: Ctx, mode: str, session_mode: str, episodes: int, tag: str):
    from robograft.launcher import Stack, free_endpoint
    run_dir = ctx.tmp / f"stack-{tag}-{len(list(ctx.tmp.glob('stack-*')))}"
    return Stack("pioneer", endpoint=free_endpoint(), rerun="off", run_dir=run_dir, quiet=True,
                 params={"scenarios": "approach", "episodes": episodes, "mode": mode, "behaviour": "combined",
                         "policy": "defined"}, session_mode=session_mode)


class _TickOf(msgspec.Struct):
    """What the observer reads of a sample: msgspec skips the rest (a frame's pixels unread)."""
    episode: int
    tick: int


_TICK_OF = msgspec.msgpack.Decoder(_TickOf)


class _Observer:
    """Arrival times here of every tick on the pipeline's keys: where a tick's time goes.

    A session like any service's (not a callback in the launcher's router session), so a
    camera sample reaches it the way it reaches the detector; attached before the simulator
    starts (`Stack.start(before_simulator=...)`), it sees tick 0. First arrival per
    (episode, tick) and key: the lockstep simulator re-sends a frame it got no command for,
    and the controller's watchdog may repeat a tick.
    """

    TOPICS = ("camera", "obs", "decision", "cmd")

    def __init__(self, endpoint: str, session_mode: str, robot: str = "pioneer"):
        self.endpoint, self.mode, self.robot = endpoint, session_mode, robot
        self.t = {k: {} for k in self.TOPICS}
        self.lock = threading.Lock()
        self.session, self.subs = None, []

    def attach(self) -> None:
        import zenoh

        from services.runtime import zenoh_config
        listen = [PEER_LISTEN] if self.mode == "peer" else None
        self.session = zenoh.open(zenoh_config(self.mode, [self.endpoint], listen))
        for topic in self.TOPICS:
            self.subs.append(self.session.declare_subscriber(key(self.robot, topic), self._on(self.t[topic])))
        time.sleep(0.3)  # declarations propagate asynchronously

    def _on(self, store: dict):
        def cb(s):
            t = time.monotonic_ns()
            h = _TICK_OF.decode(s.payload.to_bytes())
            k = (h.episode, h.tick)
            with self.lock:
                store.setdefault(k, t)
        return cb

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        if self.session is not None:
            self.session.close()

    def segment(self, a: str, b: str, next_tick: bool = False) -> dict:
        """b's arrival minus a's, per tick (b of the next tick: the simulator's share in lockstep)."""
        with self.lock:
            ta, tb = dict(self.t[a]), dict(self.t[b])
        d = [tb[(e, k + next_tick)] - t for (e, k), t in ta.items() if (e, k + next_tick) in tb]
        return stats_us([x for x in d if x >= 0])

    def segments(self, lockstep: bool) -> dict:
        out = {"camera -> obs (camera hop + detector + obs hop)": self.segment("camera", "obs"),
               "obs -> decision (controller + hop)": self.segment("obs", "decision"),
               "decision -> cmd (action mapper + hop)": self.segment("decision", "cmd")}
        if lockstep:
            out["cmd k -> camera k+1 (cmd hop + simulator step, render, publish + camera hop)"] = \
                self.segment("cmd", "camera", next_tick=True)
        return out


def _sim_counters(status: list) -> dict:
    for s in status:
        if s.get("service") == "simulator":
            return s.get("config", {}).get("counters", {})
    return {}


def stack_realtime(ctx: Ctx, session_mode: str = "client") -> dict:
    """Frame-to-command latency: camera tick k arriving here -> cmd tick k arriving here."""
    st = _stack(ctx, "realtime", session_mode, 1, f"realtime-{session_mode}")
    obs = _Observer(st.endpoint, session_mode)
    episodes, t0, status = [], time.monotonic(), []
    try:
        st.start(before_simulator=obs.attach)
        t0 = time.monotonic()
        while time.monotonic() - t0 < ctx.cfg.realtime_s:
            ev = st.next_event(0.5)
            if ev is None:
                st.check_processes()
                continue
            if ev["event"] == "episode_end":
                episodes.append(ev["data"])
            elif ev["event"] == "run_end":
                break
        status = st.status()
    finally:
        obs.close()
        st.stop()
    res = {"session_mode": session_mode, "lat": obs.segment("camera", "cmd"), "frames": len(obs.t["camera"]),
           "episodes": len(episodes), "outcomes": [e.get("outcome") for e in episodes],
           "wall_s": time.monotonic() - t0, "sim_counters": _sim_counters(status), "segments": obs.segments(False)}
    log(f"  realtime ({session_mode}) frame->cmd {fmt_us(res['lat'])} µs; {res['frames']} frames, "
        f"{len(episodes)} episodes")
    return res


def stack_lockstep(ctx: Ctx, session_mode: str = "client") -> dict:
    st = _stack(ctx, "lockstep", session_mode, ctx.cfg.lockstep_episodes, f"lockstep-{session_mode}")
    obs = _Observer(st.endpoint, session_mode)
    ticks, t_first, t_end, outcomes, timeouts = 0, None, None, [], 0
    try:
        st.start(before_simulator=obs.attach)
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            ev = st.next_event(0.5)
            now = time.monotonic()
            if ev is None:
                st.check_processes()
                continue
            if ev["event"] == "episode_start" and t_first is None:
                t_first = now
            elif ev["event"] == "episode_end":
                ticks += int(ev["data"]["ticks"])
                outcomes.append(ev["data"]["outcome"])
            elif ev["event"] == "cmd_timeout":
                timeouts += 1
            elif ev["event"] == "run_end":
                t_end = now
                break
    finally:
        obs.close()
        st.stop()
    if t_first is None or t_end is None:
        raise BenchError("lockstep run did not finish within 180 s")
    wall = t_end - t_first
    res = {"session_mode": session_mode, "ticks": ticks, "wall_s": wall, "ticks_per_s": ticks / wall,
           "episodes": len(outcomes), "outcomes": outcomes, "cmd_timeouts": timeouts, "segments": obs.segments(True)}
    log(f"  lockstep ({session_mode}) {ticks} ticks in {wall:.2f} s = {ticks / wall:.0f} ticks/s, "
        f"{timeouts} cmd timeouts")
    return res


def bench_stack(ctx: Ctx) -> None:
    """Lockstep runs alternate client / peer stacks (the machine drifts; the median is kept),
    then one realtime run each."""
    out = ctx.results.setdefault("stack", {})
    modes = ("client",) if ctx.cfg.quick else ("client", "peer")
    runs: dict[str, list] = {m: [] for m in modes}
    for rep in range(ctx.cfg.lockstep_reps):
        for sm in modes:
            name = f"lockstep-{sm}"
            note_load(ctx, f"{name} #{rep + 1}")
            log(f"[stack] {name} #{rep + 1}/{ctx.cfg.lockstep_reps}")
            try:
                runs[sm].append(stack_lockstep(ctx, sm))
            except Exception as e:  # noqa: BLE001 - one failed run must not lose the others
                log(f"  {name} FAILED: {e}")
                runs[sm].append({"error": str(e).splitlines()[0] if str(e) else type(e).__name__})
    for sm, rs in runs.items():
        ok = sorted((r for r in rs if "ticks_per_s" in r), key=lambda r: r["ticks_per_s"])
        if ok:
            med = dict(ok[len(ok) // 2])
            med["runs"] = [round(r["ticks_per_s"]) for r in rs if "ticks_per_s" in r]
            out[f"lockstep-{sm}"] = med
        else:
            out[f"lockstep-{sm}"] = rs[-1]
    for sm in modes:
        name = f"realtime-{sm}"
        note_load(ctx, name)
        log(f"[stack] {name}")
        try:
            out[name] = stack_realtime(ctx, sm)
        except Exception as e:  # noqa: BLE001
            log(f"  {name} FAILED: {e}")
            out[name] = {"error": str(e).splitlines()[0] if str(e) else type(e).__name__}


# ---- in-process --------------------------------------------------------------------------------
def _run_plan(pipe, plan) -> tuple[int, float, list]:
    t = time.perf_counter()
    res = [pipe.run(s, i) for s, i in plan]
    return sum(r.ticks for r in res), time.perf_counter() - t, res


def _rate(pipe, plan, passes: int) -> tuple[float, list, list]:
    """Median ticks/s over `passes` runs of the plan (a 1 s run is at the mercy of the machine)."""
    rates, res = [], None
    for _ in range(passes):
        ticks, wall, res = _run_plan(pipe, plan)
        rates.append(ticks / wall)
    return float(np.median(rates)), rates, res


def _median_us(fn, n: int = 200) -> float:
    fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter_ns()
        fn()
        ts.append(time.perf_counter_ns() - t)
    return float(np.median(ts)) / 1e3


def _stages(pipe, plan) -> dict:
    """Where a tick goes, over a real run: instance attributes shadow the methods the pipeline calls."""
    acc: dict[str, list] = {}
    ep = pipe.episode

    def timed(obj, name, label):
        f = getattr(obj, name)

        def w(*a, **k):
            t = time.perf_counter_ns()
            r = f(*a, **k)
            # The judge renders a noise-free mask of the target: Episode.target_fraction.
            lab = "render (judge mask)" if name == "render" and k.get("only") else label
            acc.setdefault(lab, []).append(time.perf_counter_ns() - t)
            return r
        setattr(obj, name, w)
    # The pipeline renders the detector's views of the frame (Episode.views), the judge counts
    # its mask with Camera.coverage; a whole frame is rendered only for a caller that wants it.
    hooks = [(ep, "views", "render (camera views)"), (ep, "render", "render (camera frame)"),
             (ep.judge_camera, "coverage", "render (judge mask)"), (pipe.detector, "step", "detect"),
             (pipe.controller, "step", "controller"), (pipe.mapper, "step", "action mapper"),
             (ep, "step", "episode step (physics + judge)")]
    for obj, name, label in hooks:
        timed(obj, name, label)
    try:
        ticks, wall, _ = _run_plan(pipe, plan)
    finally:
        for obj, name, _ in hooks:
            delattr(obj, name)
    per_tick = wall / ticks * 1e6
    st = {k: {"us_per_call": float(np.mean(v)) / 1e3, "median_us": float(np.median(v)) / 1e3, "calls": len(v),
              "us_per_tick": float(np.sum(v)) / 1e3 / ticks} for k, v in acc.items()}
    # The judge's mask renders happen inside the episode step: count them once.
    if "render (judge mask)" in st:
        st["episode step (physics + judge)"]["us_per_tick"] -= st["render (judge mask)"]["us_per_tick"]
    st["loop + other"] = {"us_per_tick": per_tick - sum(s["us_per_tick"] for s in st.values())}
    return {"stages": st, "us_per_tick": per_tick}


def _inner(pipe, scenario) -> dict:
    """Median µs of the steps inside render and detect, on one frame. Reaches into the camera's
    and detector's internals: a step those no longer have is skipped, not an error."""
    import cv2
    ep = pipe.episode
    ep.reset(scenario, 0)
    cam, det = ep.camera, pipe.detector
    pose = ep.robot.camera_pose()
    bg, obj = ep.world.background, ep.world.objects
    frame = ep.render()
    out = {"render total": _median_us(lambda: cam.render(pose, bg, obj)),
           "render without noise": _median_us(lambda: cam.render(pose, bg, obj, noise=False))}
    steps = []
    lens = getattr(cam, "_map", None)
    if lens is not None:
        def no_lens():
            cam._map = None
            try:
                return _median_us(lambda: cam.render(pose, bg, obj, noise=False))
            finally:
                cam._map = lens
        steps.append(("rasterise only (no lens remap, no noise)", no_lens))
        mx, my = cam._margin
        src = np.random.default_rng(1).integers(0, 256, (cam.cfg.height + 2 * my, cam.cfg.width + 2 * mx, 3),
                                                dtype=np.uint8)
        kind = "fixed-point" if lens[0].dtype == np.int16 else str(lens[0].dtype)
        steps.append((f"  lens remap, {src.shape[1]}x{src.shape[0]} -> {cam.cfg.width}x{cam.cfg.height}, "
                      f"{kind} maps, bilinear", lambda: _median_us(
                          lambda: cv2.remap(src, lens[0], lens[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))))
        steps.append(("  (the same remap, nearest neighbour: not bit-identical)", lambda: _median_us(
            lambda: cv2.remap(src, lens[0], lens[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE))))
    steps.append(("  noise (bank add/subtract)", lambda: _median_us(lambda: cam._add_noise(frame))))
    steps.append(("detect total (blobs)", lambda: _median_us(lambda: det.blobs(frame))))
    steps.append(("  cvtColor BGR->HSV", lambda: _median_us(lambda: cv2.cvtColor(frame, cv2.COLOR_BGR2HSV))))
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    masks = []
    for name, cr in getattr(det.profile, "colours", {}).items():
        label = f"  inRange mask, {name} ({len(cr.boxes)} box{'es' if len(cr.boxes) > 1 else ''})"
        steps.append((label, lambda cr=cr: _median_us(lambda: cr.mask(hsv))))
        masks.append(label)
    for name, fn in steps:
        try:
            out[name] = fn()
        except Exception as e:  # noqa: BLE001 - internals move; the bench reports what it can
            log(f"  (skipped '{name.strip()}': {type(e).__name__}: {e})")
    parts = ["  cvtColor BGR->HSV"] + masks
    if "detect total (blobs)" in out and all(k in out for k in parts):
        out["  the rest: bounding boxes, labelling, stats, Python"] = (
            out["detect total (blobs)"] - sum(out[k] for k in parts))
    return out


def _parallel_worker(args):
    """One spawn worker's share of a plan: (ticks, seconds of work), the import not counted."""
    names, episodes = args
    from robograft.pipeline import Pipeline
    from sim import scenario
    by_name = {s.name: s for s in scenario.load("approach")}
    pipe = Pipeline("pioneer", "defined", "combined")
    pipe.run(by_name[names[0]], 0)  # warm: the camera's noise bank
    t = time.perf_counter()
    ticks = sum(pipe.run(by_name[n], i).ticks for n in names for i in range(episodes))
    return ticks, time.perf_counter() - t


def _parallel(workers: int, episodes: int) -> dict:
    """In-process pipelines in `workers` spawned processes (one per core): total ticks/s."""
    import multiprocessing as mp

    from sim import scenario
    names = [s.name for s in scenario.load("approach")]
    shares = [(names[i::workers], episodes) for i in range(workers)]
    with mp.get_context("spawn").Pool(workers) as pool:
        res = pool.map(_parallel_worker, shares)
    ticks = sum(r[0] for r in res)
    wall = max(r[1] for r in res)
    return {"workers": workers, "ticks": ticks, "wall_s": wall, "ticks_per_s": ticks / wall}


def bench_inprocess(ctx: Ctx) -> dict:
    """Ticks/s of the in-process pipeline, where the tick goes, and what both cores give."""
    import cProfile
    import io
    import pstats

    from robograft.pipeline import Pipeline
    from sim import scenario
    plan = [(s, 0) for s in scenario.load("approach")]
    pipe = Pipeline("pioneer", "defined", "combined")
    passes = 1 if ctx.cfg.quick else 3
    cold_ticks, cold_s, _ = _run_plan(pipe, plan)  # first run pays the camera's noise bank
    rate, rates, ref = _rate(pipe, plan, passes)
    ticks = sum(r.ticks for r in ref)
    res = {"ticks": ticks, "wall_s": ticks / rate, "ticks_per_s": rate, "passes": [round(r) for r in rates],
           "cold_ticks_per_s": cold_ticks / cold_s, "episodes": len(plan)}
    log(f"  in-process {ticks} ticks: {rate:.0f} ticks/s (median of {passes}: {', '.join(f'{r:.0f}' for r in rates)};"
        f" cold {cold_ticks / cold_s:.0f})")
    res["now"] = _stages(pipe, plan)
    res["inner_us"] = _inner(pipe, plan[0][0])

    pr = cProfile.Profile()
    pr.enable()
    _run_plan(pipe, plan)
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(14)
    lines = [ln for ln in s.getvalue().splitlines() if ln.strip()]
    start = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("ncalls")), 0)
    res["profile"] = "\n".join(ln.replace(str(ROOT) + "/", "") for ln in lines[start:start + 15])
    try:
        res["parallel"] = _parallel(os.cpu_count() or 2, 1 if ctx.cfg.quick else 3)
        log(f"  in-process on {res['parallel']['workers']} processes: {res['parallel']['ticks_per_s']:.0f} ticks/s")
    except Exception as e:  # noqa: BLE001
        res["parallel"] = {"error": f"{type(e).__name__}: {e}"}
    return res


# ---- hooks ------------------------------------------------------------------------------------------
HOOKS = (("bench_nao", "bench_nao", "Nao stack"), ("bench_policy", "bench_policy", "learned-policy inference"),
         ("bench_swap", "bench_swap", "hot swap"), ("bench_mapper", "bench_mapper", "learned action mapper inference"),
         ("bench_recording", "bench_recording", "recording bytes per episode"),
         ("bench_load", "bench_load", "four robots at once in realtime (2 Pioneers, 2 Naos)"),
         ("bench_supervise", "bench_supervise", "a SIGKILLed controller's restart in lockstep"),
         ("bench_startup", "bench_startup", "the CLI's start-up: `robograft --help`, `--version`, `ps` wall time"))


def bench_hooks(ctx: Ctx) -> None:
    out = ctx.results.setdefault("hooks", {})
    for mod, fn, what in HOOKS:
        name = f"bench.{mod.removeprefix('bench_')}"
        if importlib.util.find_spec(name) is None:
            log(f"[hook] {name}: not present")
            out[mod] = {"present": False}
            continue
        log(f"[hook] {name}.{fn}()")
        try:
            m = __import__(name, fromlist=[fn])
            f = getattr(m, fn, None)
            if f is None:
                out[mod] = {"present": True, "error": f"{name} has no {fn}()"}
                continue
            t = time.monotonic()
            r = f()
            out[mod] = {"present": True, "result": r, "wall_s": time.monotonic() - t}
            log(f"  {name}: {json.dumps(r, default=str)[:300]}")
        except Exception as e:  # noqa: BLE001 - another engineer's hook must not sink the bench
            out[mod] = {"present": True, "error": f"{type(e).__name__}: {e}"}
            log(f"  {name} FAILED: {type(e).__name__}: {e}")


# ---- machine and report ----------------------------------------------------------------------------
def machine() -> dict:
    import importlib.metadata as md
    cpu = "?"
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = "?"
    try:
        line = next(ln for ln in Path("/proc/meminfo").read_text().splitlines() if ln.startswith("MemTotal"))
        kb = int(line.split()[1])
        mem = f"{kb / 1024 / 1024:.1f} GiB"
    except (OSError, StopIteration, ValueError):
        pass

    def ver(pkg):
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return "-"
    return {"cpu": cpu, "cores": os.cpu_count(), "ram": mem, "python": platform.python_version(),
            "os": f"{platform.system()} {platform.release()}", "zenoh": ver("eclipse-zenoh"),
            "msgpack": ver("msgpack"), "numpy": ver("numpy"), "opencv": ver("opencv-python-headless"),
            "pymunk": ver("pymunk"), "date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")}


def _exp(ctx: Ctx, title: str) -> dict:
    e = ctx.results.get("experiments", {}).get(title, {})
    return {} if "error" in e else e


def _ok(v: dict | None) -> bool:
    return bool(v and v.get("lat", {}).get("n"))


def _service_row(title: str, ex: dict, direct: str, svc: str, bare: str | None, express: bool) -> dict | None:
    """One round's service-hop figures: the chain through `svc` against the `direct` path."""
    raw, chain, rr = ex.get(direct), ex.get(svc), ex.get(bare) if bare else None
    if not (_ok(raw) and _ok(chain)):
        return None
    # Sample i of the chain minus sample i of the direct path: sent one period apart,
    # in the same round, so the pair saw the same machine.
    hop = stats_us([chain["by_i"][i] - raw["by_i"][i] for i in chain["by_i"] if i in raw["by_i"]])
    e = {"experiment": title, "payload": chain["payload"], "mode": chain["mode"], "express": express,
         "raw": raw["lat"], "chain": chain["lat"], "hop": hop,
         "delivered": (chain["delivered"], chain["expected"]), "rejected": chain.get("relay_rejected")}
    e["ratio"] = hop["p50"] / raw["lat"]["p50"]
    e["ok"] = e["ratio"] <= SERVICE_RATIO_TARGET
    if _ok(rr):
        e["bare_chain"] = rr["lat"]
        e["bare_hop"] = stats_us([rr["by_i"][i] - raw["by_i"][i] for i in rr["by_i"] if i in raw["by_i"]])
        e["bare_ratio"] = e["bare_hop"]["p50"] / raw["lat"]["p50"]
        e["shell_cost_p50"] = chain["lat"]["p50"] - rr["lat"]["p50"]
        e["chain_ratio"] = chain["lat"]["p50"] / rr["lat"]["p50"]
    return e


def _rounds(e: dict) -> str:
    rs = e.get("round_ratios", [])
    return f" ({', '.join(f'{r:.2f}' for r in rs)})" if len(rs) > 1 else ""


def _round_spread(an: dict) -> str:
    """How far one row's rounds lie apart in this run, the widest row named: computed, not said."""
    rows = [e for e in an.get("service", []) if len(e.get("round_ratios", [])) > 1]
    if not rows:
        return ""
    e = max(rows, key=lambda e: max(e["round_ratios"]) - min(e["round_ratios"]))
    spread = max(e["round_ratios"]) - min(e["round_ratios"])
    return (f" In this run the rounds of one row lie up to {spread:.2f}x apart ({e['payload']}, {e['mode']}"
            f"{', express' if e['express'] else ''}).")


def _service_rounds(ctx: Ctx, title: str) -> list[dict]:
    runs = ctx.results.get("experiment_runs", {}).get(title) or [_exp(ctx, title)]
    return [r for r in runs if "error" not in r]


def analyse(ctx: Ctx) -> dict:
    """Ratios and verdicts, from figures measured in this run (within one interleaved experiment).

    A service hop's row is its median round by ratio, with every round's ratio beside it."""
    a = {"service": []}
    for title in ("service small client", "service small peer", "service frame client", "service frame peer"):
        for direct, svc, bare, express in (("direct", "service", "bare-relay", False),
                                           ("direct-express", "service-express", None, True)):
            rows = [e for ex in _service_rounds(ctx, title)
                    if (e := _service_row(title, ex, direct, svc, bare, express)) is not None]
            if rows:
                med = dict(sorted(rows, key=lambda e: e["ratio"])[(len(rows) - 1) // 2])
                med["round_ratios"] = [e["ratio"] for e in rows]
                a["service"].append(med)
    for payload in ("small", "frame"):
        ex = {k: v for k, v in _exp(ctx, f"transport {payload}").items() if _ok(v)}
        if not ex:
            continue
        best = min(ex.values(), key=lambda v: v["lat"]["p50"])
        a[f"best_{payload}"] = best["name"]
        if "client" in ex:
            a[f"vs_client_{payload}"] = {k: v["lat"]["p50"] / ex["client"]["lat"]["p50"] for k, v in ex.items()}
        d = ctx.results.get("dora", {}).get(payload, {})
        if _ok(d):
            a[f"vs_dora_{payload}"] = {k: v["lat"]["p50"] / d["lat"]["p50"] for k, v in ex.items()}
    return a


def _session_desc(v: dict) -> str:
    parts = [v["mode"] + (" (direct peer links)" if v["mode"] == "peer" else " (via router)")]
    if v.get("express"):
        parts.append("express publisher")
    if v.get("shm"):
        parts.append("sender's ShmProvider buffers")
    if NO_SHM[0] in v.get("cfg", []):
        parts.append("`" + NO_SHM[0] + "`")
    if NO_BATCH[0] in v.get("cfg", []):
        parts.append("`" + NO_BATCH[0] + "`")
    return " + ".join(parts)


def write_report(ctx: Ctx, path: Path) -> str:
    R, m, an = ctx.results, ctx.results["machine"], ctx.results.get("analysis", {})
    L = []
    w = L.append
    w("# robograft benchmarks")
    w("")
    w(f"Written by `make bench` (`python -m bench{' --quick' if ctx.cfg.quick else ''}`) on "
      f"{m['date']}; total bench time {R.get('total_s', 0):.0f} s. Every ratio below compares figures "
      "measured in this same run. Latencies are in µs, as **p50 / p99 (n)**.")
    if ctx.cfg.quick:
        w("")
        w("**Quick run (`--quick`): small n, for a smoke check only; percentiles are not reliable.**")
    w("")
    w("## Machine")
    w("")
    w("| | |")
    w("|---|---|")
    for k, label in (("cpu", "CPU"), ("cores", "cores"), ("ram", "RAM"), ("os", "OS"), ("python", "Python"),
                     ("zenoh", "eclipse-zenoh"), ("msgpack", "msgpack"), ("numpy", "numpy"), ("opencv", "opencv"),
                     ("pymunk", "pymunk")):
        w(f"| {label} | {m[k]} |")
    w(f"| dora-rs | {R.get('dora', {}).get('version', 'not measured')} |")
    loads = R.get("load", [])
    if loads:
        busy = sorted(x["busy_cores"] for x in loads)
        names = sorted({n for x in loads for n, _ in x["top"]})
        waited = sum(x.get("waited_s", 0) for x in loads)
        w(f"| other load: cores busy outside the bench, {len(loads)} samples of 1 s taken between sections | "
          f"min {busy[0]:.2f}, median {busy[len(busy) // 2]:.2f}, max {busy[-1]:.2f}"
          + (f" ({', '.join(names)})" if names else "") + (f"; waited {waited:.0f} s for quiet" if waited else "")
          + " |")
    j = R.get("jitter")
    if j:
        w(f"| scheduling jitter: `time.sleep(1 ms)` oversleep in a bare Python loop, {j['seconds']:.0f} s before "
          f"the run | p50 {j['p50']:.0f} µs, p99 {j['p99']:.0f} µs, max {j['max'] / 1e3:.1f} ms; "
          f"{j['over_5ms']} sleeps overslept by > 5 ms |")
    if "steal" in R:
        w(f"| CPU steal during the run (`/proc/stat`: time the hypervisor gave to others) | {R['steal']:.1%} |")
    w("")
    if j and j["max"] > 5_000:
        w(f"This machine is a VM whose own scheduling stalls a bare Python loop for up to {j['max'] / 1e3:.0f} ms: "
          "such stalls hit every variant of an interleaved experiment at the same moment, and they, not the "
          "transports, make the p99s below. Compare p50s; read p99s as this machine's floor.")
        w("")
    busy = max((x["busy_cores"] for x in loads), default=0.0)
    if busy > 0.2:
        w(f"**The machine was not quiet: up to {busy:.2f} of its 2 cores were busy with other processes "
          "between sections. The interleaved comparisons (sections 1-2) stay fair, but absolute figures, tails "
          "(p99) and the sections that are not interleaved (3-5) are disturbed; re-run `make bench` on an idle "
          "machine before quoting them.**")
        w("")
    w("## Method")
    w("")
    sizes = {k: v[1] for k, v in ctx.templates.items()}
    w(f"- Payloads: **small** = an `Observation` sample ({sizes.get('small', '?')} B of msgpack), **frame** = an "
      f"`Image` sample, 320x240 bgr8 ({sizes.get('frame', '?')} B). Keys are real bus keys, one robot name per "
      "variant: `rg/bench-<variant>/obs` (relayed to `.../obs_as/pioneer`), `rg/bench-<variant>/camera` (relayed "
      "to `rg/bench-<variant>-out/camera`).")
    w("- **One-way latency**, not RTT/2: the sender puts `time.monotonic_ns()` into the sample (`t_ns`) just "
      "before `msgpack.packb` + `put`; the receiver reads the clock after `to_bytes()` + `msgpack.unpackb` "
      "(same machine, same clock). So every figure includes pack + unpack of the payload.")
    w(f"- Sender, receiver and relays are separate processes started with `subprocess`. **Variants are "
      f"interleaved**: the sender sends sample i of every variant of an experiment in turn, one sample every "
      f"{PAYLOADS['small'][2] * 1e3:.0f} ms (small) or {PAYLOADS['frame'][2] * 1e3:.0f} ms (frame), so a busy "
      f"moment of the machine hits every variant alike; each process opens one session per distinct session "
      f"config. The first {ctx.cfg.warmup} samples of each variant are not measured. The router is embedded in "
      "the bench process (`zenoh.open` with mode `router`, tcp on 127.0.0.1); publishers use "
      "`CongestionControl.BLOCK` like the service shell; sessions come from `services.runtime.zenoh_config`.")
    w("- `client`: client sessions, every sample through the router. `peer`: peer sessions that connect to the "
      "router, listen on `tcp/127.0.0.1:0`, learn of each other by gossip and link directly. `express`: "
      "`declare_publisher(..., express=True)` (no batching). `shm`: the sender copies each sample into a "
      "`zenoh.shm.ShmProvider` buffer (unstable API) and publishes that. `noshm`: "
      "`transport/shared_memory/enabled:false`. Without either, zenoh 1.10's default "
      "`transport/shared_memory/transport_optimization` (threshold 3 KB) moves large payloads through shared "
      "memory by itself: *shm rx* counts the samples that arrived as SHM buffers.")
    w("- The machine has 2 cores: sender, receiver, relays and router share them, as the services of a stack do.")
    if m.get("nice"):
        w(f"- This run was started with `--nice {m['nice']}`: the bench and every process it started ran at that "
          "scheduling priority, ahead of the other work on the machine (see *other load* above).")
    w("")

    w("## 1. Raw zenoh-python hop (two processes)")
    w("")
    for payload in ("small", "frame"):
        title = f"transport {payload}"
        ex = R.get("experiments", {}).get(title)
        if ex is None:
            continue
        w(f"### {payload} ({sizes.get(payload, '?')} B), one interleaved experiment")
        w("")
        if "error" in ex:
            w(f"error: {ex['error']}")
            w("")
            continue
        rel = an.get(f"vs_client_{payload}", {})
        w("| variant | sessions | p50 / p99 (n) µs | p50 vs client | delivered | shm rx |")
        w("|---|---|---|---|---|---|")
        for k, v in ex.items():
            star = " **(best)**" if an.get(f"best_{payload}") == k else ""
            w(f"| {k}{star} | {_session_desc(v)} | {fmt_us(v['lat'])} | {rel.get(k, float('nan')):.2f}x | "
              f"{v['delivered']}/{v['expected']} | {v['shm_received']} |")
        w("")
    if an.get("best_frame"):
        ex = _exp(ctx, "transport frame")
        best, cl = ex[an["best_frame"]], ex.get("client")
        ties = [k for k, v in ex.items() if _ok(v) and k != an["best_frame"]
                and v["lat"]["p50"] <= 1.1 * best["lat"]["p50"]]
        w(f"**Frame path winner: `{an['best_frame']}`** ({_session_desc(best)}) at {best['lat']['p50']:.0f} µs "
          f"p50" + (f", {cl['lat']['p50'] / best['lat']['p50']:.2f}x faster than the client/router hop "
                    f"({cl['lat']['p50']:.0f} µs)." if _ok(cl) else ".")
          + (f" Within 10 % of it (a tie at this n): {', '.join(f'`{k}`' for k in ties)}." if ties else ""))
        w("")

    w("## 2. Service hop: a robograft service that only re-publishes")
    w("")
    w("A `services.runtime.Service` relay subscribes the key, decodes + validates the sample, and re-publishes the "
      "same fields through its `Publisher` (new header, encode) on the other key. Each experiment interleaves "
      "the direct hop (sender -> receiver), the chain through a bare zenoh-python relay (forwards the payload, "
      "no decode: it forwards the received `ZBytes`, shared-memory reference included) and the chain through the "
      "service. **Service hop = service chain − direct hop, per sample**: sample i of the chain minus sample i "
      "of the direct path (sent one period apart in the same round), i.e. what one service in a path adds: "
      f"its shell plus its outgoing hop. Target: service hop p50 <= {SERVICE_RATIO_TARGET}x direct hop p50, "
      "same payload. *service / bare chain* isolates the shell: what decode + validate + encode + a new `put` "
      "cost over forwarding the payload as it came. "
      f"**Rounds:** the service experiments run {ctx.cfg.service_reps} time(s), one round after another; a row is "
      f"the median round by ratio, with every round's ratio in brackets in the order they ran.{_round_spread(an)}")
    w("")
    w("| payload, sessions | direct hop | service chain | service hop p50 / p99 (n) | ratio | target | "
      "bare-relay chain | bare hop ratio | service / bare chain | delivered, rejected |")
    w("|---|---|---|---|---|---|---|---|---|---|")
    for e in an.get("service", []):
        w(f"| {e['payload']}, {e['mode']}{', express publishers' if e['express'] else ''} | {fmt_us(e['raw'])} | "
          f"{fmt_us(e['chain'])} | {fmt_us(e['hop'])} | **{e['ratio']:.2f}x**{_rounds(e)} | "
          f"<= {SERVICE_RATIO_TARGET}x **{verdict(e['ok'])}** | {fmt_us(e.get('bare_chain'))} | "
          + (f"{e['bare_ratio']:.2f}x | {e['chain_ratio']:.2f}x (+{e['shell_cost_p50']:.0f} µs) | "
             if "bare_ratio" in e else "— | — | ")
          + f"{e['delivered'][0]}/{e['delivered'][1]}, {e['rejected']} |")
    for title, rs in (R.get("experiment_runs") or {k: [v] for k, v in R.get("experiments", {}).items()}).items():
        for n, ex in enumerate(rs, 1):
            if title.startswith("service") and "error" in ex:
                w(f"| {title} (round {n}) | error: {ex['error']} | | | | | | | | |")
    w("")
    codec = R.get("codec")
    if codec:
        w("What the shell does to one sample, timed in one process (median µs). A relay pays `to_bytes` (a copy), "
          "decode, header + encode, then zenoh's own copy on `put`:")
        w("")
        keys = list(next(iter(codec.values())).keys())[1:]
        w("| payload | " + " | ".join(keys) + " |")
        w("|---|" + "---|" * len(keys))
        for name, c in codec.items():
            w(f"| {name} ({c['bytes']} B) | " + " | ".join(f"{c[k]:.1f}" for k in keys) + " |")
        w("")

    w("## 3. The peer to beat: dora-rs")
    w("")
    d = R.get("dora", {})
    if "error" in d:
        w(f"dora: not measured ({d['error']})")
        w("")
    elif d:
        w(f"dora-rs {d.get('version')} from PyPI in `.bench-venv/`, `dora run` (no coordinator), a Python sender "
          "node and a Python receiver node (`bench/dora_node.py`); same payload bytes, same stamping, "
          "same period, input `queue_size` 64. Measured right after section 1, not interleaved with it (another "
          "framework); compare with care when the machine was busy.")
        w("")
        w("| payload | dora p50 / p99 (n) µs | delivered | "
          "zenoh variants of section 1: p50 / dora p50 (< 1: faster than dora) |")
        w("|---|---|---|---|")
        for payload in ("small", "frame"):
            x = d.get(payload, {})
            if not x:
                continue
            if "error" in x:
                w(f"| {payload} | error: {x['error']} | | |")
                continue
            cmp = an.get(f"vs_dora_{payload}", {})
            cs = ", ".join(f"{k} {v:.2f}x" for k, v in sorted(cmp.items(), key=lambda kv: kv[1]))
            w(f"| {payload} | {fmt_us(x['lat'])} | {x['delivered']}/{x['expected']} | {cs} |")
        w("")
        fr = d.get("frame", {})
        if _ok(fr) and an.get("best_frame"):
            best = _exp(ctx, "transport frame")[an["best_frame"]]
            tf = _exp(ctx, "transport frame")
            hops = [("a local stack's default (`auto`: peer) hop", tf.get("peer")),
                    ("the client/router hop (secure or multi-host stacks)", tf.get("client"))]
            w(f"Frame: best zenoh path `{an['best_frame']}` {best['lat']['p50']:.0f} µs vs dora "
              f"{fr['lat']['p50']:.0f} µs p50 -> beats dora: **{verdict(best['lat']['p50'] <= fr['lat']['p50'])}**"
              + "".join(f"; {what} {h['lat']['p50']:.0f} µs -> **{verdict(h['lat']['p50'] <= fr['lat']['p50'])}**"
                        for what, h in hops if _ok(h))
              + f" (the brief's reference: dora ~{DORA_FRAME_REF_US:.0f} µs, router hop ~570 µs).")
            w("")

    # 4/5. stack
    st = R.get("stack", {})

    def segments_table(keys: tuple, title: str) -> None:
        runs = [(k, st[k]) for k in keys if k in st and "segments" in st[k]]
        if not runs:
            return
        w(title)
        w("")
        heads = " | ".join(f"{x['session_mode']} p50 / p99 (n) µs" for _, x in runs)
        w(f"| segment (arrivals here, per tick) | {heads} |")
        w("|---|" + "---|" * len(runs))
        for seg in runs[0][1]["segments"]:
            w(f"| {seg} | " + " | ".join(fmt_us(x["segments"].get(seg)) for _, x in runs) + " |")
        w("")

    w("## 4. Pioneer stack, realtime: frame-to-command latency")
    w("")
    w("`robograft.launcher.Stack` (scenarios approach, 1 episode, mode realtime, behaviour combined, policy "
      "defined, rerun off) on a router port of its own, with `session_mode` `client` or `peer` (every service "
      f"`--mode peer --listen {PEER_LISTEN}`; `peer` is what the default, `auto`, gives a stack on loopback). "
      "This process subscribes to `rg/pioneer/camera`, `obs`, `decision` and `cmd` with a session of its own (client, or peer for the peer stack, like a service), "
      "attached before the simulator starts, and pairs arrivals by (episode, tick): **frame->cmd = camera "
      "arrival here -> cmd arrival here**, which approximates simulator publish -> simulator receive (the "
      "observer's legs are hops like the simulator's). The recorder is part of the stack and receives every "
      f"sample too. The run is capped at {ctx.cfg.realtime_s:.0f} s (10 ticks/s).")
    w("")
    w("| sessions | frame->cmd p50 / p99 (n) µs | frames seen | episodes | outcomes | sim counters |")
    w("|---|---|---|---|---|---|")
    for k in ("realtime-client", "realtime-peer"):
        x = st.get(k)
        if not x:
            continue
        if "error" in x:
            w(f"| {k} | error: {x['error']} | | | | |")
            continue
        w(f"| {x['session_mode']} | {fmt_us(x['lat'])} | {x['frames']} | {x['episodes']} | "
          f"{', '.join(o or '?' for o in x['outcomes'])} | {x['sim_counters']} |")
    w("")
    segments_table(("realtime-client", "realtime-peer"), "Where frame->cmd goes:")
    w("## 5. Lockstep ticks per second")
    w("")
    w("Over the bus: ticks = sum of `ticks` of the `episode_end` events, wall time from the first "
      "`episode_start` to `run_end` as received here (the same observer as in section 4 is attached). "
      "In-process: `robograft.pipeline.Pipeline('pioneer', 'defined', 'combined')` over the same approach "
      "scenarios, after one warm-up pass.")
    w("")
    w("| where | ticks | wall s | ticks/s | target | verdict |")
    w("|---|---|---|---|---|---|")
    for k in ("lockstep-client", "lockstep-peer"):
        x = st.get(k)
        if not x:
            continue
        if "error" in x:
            w(f"| bus, {k} | error: {x['error']} | | | | |")
            continue
        reps = f"; median of runs {x['runs']}" if len(x.get("runs", [])) > 1 else ""
        w(f"| bus, {x['session_mode']} sessions ({x['episodes']} episodes, {x['cmd_timeouts']} cmd timeouts{reps}) | "
          f"{x['ticks']} | {x['wall_s']:.2f} | {x['ticks_per_s']:.0f} | >= {BUS_TICKS_TARGET:.0f} | "
          f"**{verdict(x['ticks_per_s'] >= BUS_TICKS_TARGET)}** |")
    ip = R.get("inprocess")
    if ip and "error" not in ip:
        w(f"| in-process ({ip['episodes']} episodes, median of passes {ip['passes']}) | {ip['ticks']} | "
          f"{ip['wall_s']:.2f} | {ip['ticks_per_s']:.0f} | "
          f">= {INPROC_TICKS_TARGET:.0f} | **{verdict(ip['ticks_per_s'] >= INPROC_TICKS_TARGET)}** |")
        par = ip.get("parallel", {})
        if "ticks_per_s" in par:
            w(f"| in-process, {par['workers']} spawned processes (one per core) | "
              f"{par['ticks']} | {par['wall_s']:.2f} | {par['ticks_per_s']:.0f} | >= {INPROC_TICKS_TARGET:.0f} | "
              f"**{verdict(par['ticks_per_s'] >= INPROC_TICKS_TARGET)}** |")
    elif ip:
        w(f"| in-process | error: {ip['error']} | | | | |")
    w("")
    segments_table(("lockstep-client", "lockstep-peer"), "Where a lockstep tick over the bus goes (the segments "
                   "add up to the tick: compare with 1e6 / ticks per s):")
    if ip and "error" not in ip:
        now = ip["now"]
        w(f"### Where the in-process tick goes: {now['us_per_tick']:.0f} µs per tick "
          f"(the {INPROC_TICKS_TARGET:.0f} ticks/s target is {1e6 / INPROC_TICKS_TARGET:.0f} µs)")
        w("")
        w("| stage | µs per tick | share | µs per call: mean / median (calls) |")
        w("|---|---|---|---|")
        for k, s in sorted(now["stages"].items(), key=lambda kv: -kv[1]["us_per_tick"]):
            per_call = f"{s['us_per_call']:.0f} / {s['median_us']:.0f} ({s['calls']})" if "calls" in s else ""
            w(f"| {k} | {s['us_per_tick']:.0f} | {s['us_per_tick'] / now['us_per_tick']:.0%} | {per_call} |")
        w("")
        w("Inside render and detect (median µs of one call, on one frame of scenario approach-1):")
        w("")
        w("| step | µs |")
        w("|---|---|")
        for k, v in ip["inner_us"].items():
            w(f"| {k.replace('  ', '&nbsp;&nbsp;')} | {v:.0f} |")
        w("")
        w("cProfile of one in-process run over the approach set (top by own time; the profiler inflates small "
          "calls):")
        w("")
        w("```")
        w(ip["profile"])
        w("```")
        w("")

    # 6. hooks
    w("## 6. Other benches")
    w("")
    for mod, fn, what in HOOKS:
        h = R.get("hooks", {}).get(mod)
        if h is None:
            continue
        if not h.get("present"):
            w(f"- `bench.{mod.removeprefix('bench_')}` ({what}): not present")
        elif "error" in h:
            w(f"- `bench.{mod.removeprefix('bench_')}` ({what}): **error** {h['error']}")
        else:
            w(f"- `bench.{mod.removeprefix('bench_')}` ({what}), {h['wall_s']:.1f} s:")
            w("")
            w("```json")
            w(json.dumps(h["result"], indent=1, default=str))
            w("```")
    w("")
    from experiments.reproduce import budget_lines  # the reproduction's budget, from the results files
    L += budget_lines(ROOT / "docs")
    text = "\n".join(L) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return text


def summary_lines(ctx: Ctx) -> list[str]:
    R, an, out = ctx.results, ctx.results.get("analysis", {}), []
    for payload in ("small", "frame"):
        for k, v in _exp(ctx, f"transport {payload}").items():
            if _ok(v):
                out.append(f"{payload} {k:<20} {fmt_us(v['lat'])} µs")
    for e in an.get("service", []):
        out.append(f"service hop {e['payload']} {e['mode']}{' express' if e['express'] else ''}: "
                   f"{e['hop']['p50']:.0f} µs = {e['ratio']:.2f}x direct{_rounds(e)} (<= {SERVICE_RATIO_TARGET}x "
                   f"{verdict(e['ok'])})")
    d = R.get("dora", {})
    if "error" in d:
        out.append(f"dora: not measured ({d['error']})")
    for payload in ("small", "frame"):
        x = d.get(payload, {})
        if x.get("lat", {}).get("n"):
            out.append(f"dora-{payload:<19} {fmt_us(x['lat'])} µs")
    if an.get("best_frame"):
        out.append(f"frame path winner: {an['best_frame']}")
    for k, x in R.get("stack", {}).items():
        if "ticks_per_s" in x:
            out.append(f"{k:<24} {x['ticks_per_s']:.0f} ticks/s (>= {BUS_TICKS_TARGET:.0f} "
                       f"{verdict(x['ticks_per_s'] >= BUS_TICKS_TARGET)})")
        elif "lat" in x:
            out.append(f"{k:<24} frame->cmd {fmt_us(x['lat'])} µs")
        else:
            out.append(f"{k:<24} error: {x.get('error')}")
    ip = R.get("inprocess", {})
    if "ticks_per_s" in ip:
        par = ip.get("parallel", {})
        out.append(f"in-process               {ip['ticks_per_s']:.0f} ticks/s (>= {INPROC_TICKS_TARGET:.0f} "
                   f"{verdict(ip['ticks_per_s'] >= INPROC_TICKS_TARGET)})"
                   + (f"; on {par['workers']} processes {par['ticks_per_s']:.0f}" if "ticks_per_s" in par else ""))
    return out


def run(cfg: BenchConfig, out_path: Path = DOCS, json_path: Path | None = None) -> dict:
    t0 = time.monotonic()
    procs = Procs()
    tmp = Path(tempfile.mkdtemp(prefix="robograft-bench-"))
    ctx = Ctx(cfg, tmp, procs, quiet_budget=cfg.wait_quiet_s)
    ctx.results["machine"] = machine()
    ctx.results["machine"]["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
    ctx.results["config"] = {k: (sorted(v) if isinstance(v, frozenset) else v) for k, v in cfg.__dict__.items()}
    log(f"machine: {ctx.results['machine']['cpu']}, {ctx.results['machine']['cores']} cores; scratch {tmp}")
    steal0 = cpu_ticks()
    ctx.results["jitter"] = sleep_jitter(1.0 if cfg.quick else 3.0)
    j = ctx.results["jitter"]
    log(f"  sleep(1 ms) oversleep: p50 {j['p50']:.0f} µs, p99 {j['p99']:.0f} µs, max {j['max'] / 1e3:.1f} ms, "
        f"{j['over_5ms']} over 5 ms in {j['seconds']:.0f} s")

    def on_signal(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_signal)
    router = None
    try:
        ctx.templates = make_templates(tmp)
        if "zenoh" not in cfg.skip or "dora" not in cfg.skip:
            from robograft.launcher import free_endpoint
            ctx.endpoint = free_endpoint()
            router = open_router(ctx.endpoint)
            log(f"router on {ctx.endpoint}")
        if "zenoh" not in cfg.skip:
            bench_zenoh(ctx)
        if "dora" not in cfg.skip:
            note_load(ctx, "dora")
            bench_dora(ctx)
        if router is not None:
            router.close()
            router = None
        if "stack" not in cfg.skip:
            bench_stack(ctx)
        if "inprocess" not in cfg.skip:
            note_load(ctx, "in-process")
            log("[in-process] pipeline ticks/s and profile")
            try:
                ctx.results["inprocess"] = bench_inprocess(ctx)
            except Exception as e:  # noqa: BLE001
                log(f"  in-process FAILED: {type(e).__name__}: {e}")
                ctx.results["inprocess"] = {"error": f"{type(e).__name__}: {e}"}
        if "hooks" not in cfg.skip:
            bench_hooks(ctx)
    finally:
        procs.stop_all()
        if router is not None:
            router.close()
        signal.signal(signal.SIGTERM, old)
    steal1 = cpu_ticks()
    if steal1[1] > steal0[1]:
        ctx.results["steal"] = (steal1[0] - steal0[0]) / (steal1[1] - steal0[1])
    ctx.results["analysis"] = analyse(ctx)
    ctx.results["total_s"] = time.monotonic() - t0
    if out_path is not None:
        write_report(ctx, out_path)
        log(f"wrote {out_path}")
    if json_path is not None:
        json_path.write_text(json.dumps(ctx.results, indent=1, default=str))
    print("\n".join(["", "== summary =="] + summary_lines(ctx)), flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    return ctx.results


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["worker"]:
        WORKERS[argv[1]](json.loads(argv[2]))
        return 0
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small n everywhere: a smoke run, not a measurement")
    p.add_argument("--out", default=str(DOCS), help="markdown report (default docs/benchmarks.md)")
    p.add_argument("--json", default=None, help="also write every figure as JSON here")
    p.add_argument("--skip", default="", help="comma-separated sections to skip: zenoh,dora,stack,inprocess,hooks")
    p.add_argument("--nice", type=int, default=0,
                   help="scheduling priority for the bench and everything it starts (negative: ahead of other "
                        "work on a shared machine; needs root); the report says so")
    args = p.parse_args(argv)
    if args.nice:
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)  # inherited by every worker and service
    skip = frozenset(s for s in args.skip.split(",") if s)
    cfg = BenchConfig.quick_config(skip) if args.quick else BenchConfig(skip=skip)
    try:
        run(cfg, Path(args.out), Path(args.json) if args.json else None)
    except KeyboardInterrupt:
        print("\nbench interrupted: every subprocess stopped", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
