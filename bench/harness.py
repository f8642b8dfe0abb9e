"""The bench's harness: its configuration and context, the processes it starts and stops, the
machine it runs on (described as measured: CPU, cores, memory, versions, other load, jitter),
the payloads, and the observer a stack's ticks are timed with."""
from __future__ import annotations

import datetime
import os
import platform
import select
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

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


# ---- observing a stack -----------------------------------------------------------------------
class _TickOf(msgspec.Struct):
    """What the observer reads of a sample: msgspec skips the rest (a frame's pixels unread)."""
    episode: int
    tick: int


_TICK_OF = msgspec.msgpack.Decoder(_TickOf)


class Observer:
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


def sim_counters(status: list) -> dict:
    for s in status:
        if s.get("service") == "simulator":
            return s.get("config", {}).get("counters", {})
    return {}


# ---- the machine ---------------------------------------------------------------------------------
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


def _median_us(fn, n: int = 200) -> float:
    fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter_ns()
        fn()
        ts.append(time.perf_counter_ns() - t)
    return float(np.median(ts)) / 1e3


# ---- workers (run as `python -m bench worker ROLE SPEC_JSON`) ----------------------
PEER_LISTEN = "tcp/127.0.0.1:0"
