"""`robograft chaos`: a long run across hosts under injected faults, and what it lost (issue 27).

    robograft chaos --minutes M --seed S [--json FILE]

Three network namespaces as tests/test_multihost.py lays them out (robograft/netns.py): a
standalone secure router (`robograft router --secure`, user/password and ACL for both robots)
on 192.0.2.1, and on each of two hosts a part of two stacks, the Pioneer's in lockstep and the
Nao's in realtime: `--only recorder,simulator` on the sim host (192.0.2.2), the rest on the ctl
host (192.0.2.3), every part with its copy of the router's access directory. Each stack runs
rounds of episodes (one `robograft up` per part) until M minutes are up; the last round ends
on its own. A monitor in the router's namespace reads, with the observer's credentials, every
service's heartbeat and every event (`rg/*/@health/**`, `rg/*/events`) into `monitor.jsonl`.

The faults come from a schedule drawn from the seed (one every `--interval` seconds, default
20-40), each of a kind drawn from:

    kill     SIGKILL of a service (the recorder included; a new recorder segment starts)
    stop     SIGSTOP for longer than the service's heartbeat deadline, then SIGCONT
    router   the router SIGKILLed and started again on the same access directory
    link     a host's link down for 1-10 s
    loss     5-30 % of what a host receives dropped for 5-15 s (nftables; no `tc netem` here)
    disk     the recorders' disk (a tmpfs of the run) filled for 2-5 s
    hostile  a sender with stolen-looking credentials (a real user name, a wrong password)

A fault is survived when what it hit is back (a heartbeat of the service, from a new process
after a kill; of every service it cut off after a router restart, a cut link or a loss)
within `RECOVERY_TIMEOUT_S`, and for the hostile sender when the router refused it. The
simulator is not a target of kill or stop: it owns the episodes, and a new one would start
the run over (its restart policy is `never`).

After the run, "nothing lost" is checked: every episode a simulator started is in its part's
results table (or the part stated a fault); in lockstep no tick is missing or doubled in the
recording's segments; every segment reads back with the mcap library; no process is left in
any namespace; every round ended on its own. The report (table; `--json FILE`) gives the
faults injected and recovered, time to recover p50 / p99 / max, the episodes a fault overlapped,
the realtime held ticks, and names each fault not survived. Exit code 0 only when every fault
was survived and every check holds; 1 otherwise; 2 when the machine cannot run it (root and
network namespaces are needed).
"""
from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from robograft.chaos_report import STACKS, format_report, report

KINDS = ("kill", "stop", "router", "link", "loss", "disk", "hostile")
PORT = 7447
RECOVERY_TIMEOUT_S = 30.0
ROUTER_UP_S = 30.0
DISK_MB = 256
ORPHAN_S = 45.0  # a part still waiting this long after the other part of its round failed is stopped
SIM_PART = ("recorder", "simulator")
RESULT_LINE = re.compile(r"^(\S+)\s+#(\d+)\s+(success|crash|lost|timeout)\b", re.M)


class ChaosError(RuntimeError):
    pass


# ---- the schedule ---------------------------------------------------------------------------
@dataclass
class Fault:
    n: int
    at_s: float  # seconds after the start
    kind: str
    seed: int  # what the fault picks (target, duration) at its time comes from this
    target: str = ""
    duration_s: float = 0.0
    injected_t: float | None = None  # wall clock
    ended_t: float | None = None  # the fault's end (SIGCONT, link up, ...)
    recovered_t: float | None = None
    recovery_s: float | None = None
    survived: bool | None = None
    why: str = ""


def schedule(seed: int, minutes: float, interval: tuple[float, float], kinds=KINDS) -> list[Fault]:
    """The faults of a run: one every `interval` seconds (uniform), each of a kind of `kinds`,
    cycled through a shuffled order so that every kind comes up; the last one no later than
    the run's end less `interval[1]`, so that its recovery is seen."""
    rng = random.Random(seed)
    out, t, order = [], 0.0, []
    horizon = minutes * 60.0 - interval[1]
    while True:
        t += rng.uniform(*interval)
        if t > horizon:
            return out
        if not order:
            order = list(kinds)
            rng.shuffle(order)
        out.append(Fault(len(out), round(t, 2), order.pop(), rng.randrange(1 << 30)))


# ---- the monitor (runs in the router's namespace) ----------------------------------------------
def monitor_main(argv: list[str]) -> None:
    """python -m robograft.chaos --monitor ENDPOINT AUTH OUT: heartbeats and events as JSON lines."""
    import msgpack
    import zenoh

    from bus_schema import decode_heartbeat, health_pattern, parse_key_or_none, topic_pattern
    from bus_schema.keys import ANY
    from services.runtime import exit_process, zenoh_config
    endpoint, auth, out = argv
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    f = open(out, "a", buffering=1)
    lock = threading.Lock()
    last = {"t": time.time()}

    def write(d):
        last["t"] = d["t"]
        with lock:
            f.write(json.dumps(d, separators=(",", ":")) + "\n")

    def on_health(s):
        t = parse_key_or_none(str(s.key_expr)) or {}
        try:
            hb = decode_heartbeat(s.payload.to_bytes())
            pid = hb.pid
        except Exception:  # noqa: BLE001 - a broken beat is not one
            return
        write({"t": time.time(), "k": "hb", "r": t.get("robot"), "s": t.get("service"), "i": t.get("instance"),
               "pid": pid})

    def on_event(s):
        try:
            d = msgpack.unpackb(s.payload.to_bytes(), raw=False)
            write({"t": time.time(), "k": "ev", "r": (parse_key_or_none(str(s.key_expr)) or {}).get("robot"),
                   "e": d.get("event"),
                   "src": d.get("source"), "ep": d.get("episode"), "tick": d.get("tick"), "data": d.get("data"),
                   "text": d.get("text")})
        except Exception:  # noqa: BLE001 - garbage on the events key is the recording's business
            pass

    def open_session():
        while not stop.is_set():
            try:
                s = zenoh.open(zenoh_config("client", connect=[endpoint], auth=auth))
                subs = [s.declare_subscriber(health_pattern(), on_health),
                        s.declare_subscriber(topic_pattern(ANY, "events"), on_event)]
                return s, subs
            except zenoh.ZError:
                stop.wait(0.2)  # the router is down (restarting): try again
        return None, []

    session, subs = open_session()
    write({"t": time.time(), "k": "monitor", "text": "up"})
    while not stop.wait(0.5):
        # A session whose router went away comes back by itself (zenoh clients reconnect); one
        # silent for long is opened anew all the same, so the monitor never misses a rejoin.
        if time.time() - last["t"] > 5.0 and session is not None:
            write({"t": time.time(), "k": "monitor", "text": "silent 5 s: reopening"})
            try:
                session.close()
            except Exception:  # noqa: BLE001
                pass
            session, subs = open_session()
    try:
        if session is not None:
            session.close()
    except Exception:  # noqa: BLE001
        pass
    f.close()
    exit_process(0)


class Monitor:
    """The monitor's lines, read as they come: heartbeats per (robot, service) and events."""

    def __init__(self, path: Path):
        self.path = path
        self.lock = threading.Lock()
        self.beats: dict[tuple, list[tuple[float, int]]] = {}  # (robot, service) -> [(t, pid)]
        self.events: list[dict] = []
        self._pos = 0
        self._buf = ""

    def poll(self) -> None:
        if not self.path.exists():
            return
        with open(self.path) as f:
            f.seek(self._pos)
            chunk = f.read()
            self._pos = f.tell()
        data = self._buf + chunk
        lines = data.split("\n")
        self._buf = lines.pop()
        with self.lock:
            for ln in lines:
                try:
                    d = json.loads(ln)
                except ValueError:
                    continue
                if d.get("k") == "hb":
                    self.beats.setdefault((d["r"], d["s"]), []).append((d["t"], d["pid"]))
                elif d.get("k") == "ev":
                    self.events.append(d)

    def beat_after(self, robot: str, service: str, t: float, not_pid: int | None = None) -> float | None:
        self.poll()
        with self.lock:
            for bt, pid in self.beats.get((robot, service), []):
                if bt > t and pid != not_pid:
                    return bt
        return None

    def beating(self, since: float, until: float) -> set[tuple]:
        """(robot, service) with a beat in [since, until]."""
        self.poll()
        with self.lock:
            return {k for k, bs in self.beats.items() if any(since <= bt <= until for bt, _ in bs)}


# ---- processes of the run ----------------------------------------------------------------------
def service_pids(tag: str) -> list[tuple[int, str, str]]:
    """(pid, robot, service) of the services of this run (their command lines name its run
    directories, which hold `tag`): other runs on the machine are never touched."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if "-m" not in args or not any(tag in a for a in args):
            continue
        mod = args[args.index("-m") + 1] if args.index("-m") + 1 < len(args) else ""
        if not mod.startswith("services.") or "--robot" not in args:
            continue
        try:
            st = (d / "stat").read_text()
        except OSError:
            continue
        if st.rsplit(")", 1)[1].split()[0] == "Z":
            continue
        out.append((int(d.name), args[args.index("--robot") + 1], mod.split(".", 1)[1]))
    return out


def run_processes(tag: str) -> list[int]:
    """Every process whose command line names this run's directory."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if tag.encode() in (d / "cmdline").read_bytes():
                    st = (d / "stat").read_text()
                    if st.rsplit(")", 1)[1].split()[0] != "Z":
                        out.append(int(d.name))
            except OSError:
                pass
    return out


def chaos_stack(robot: str, dest: Path) -> Path:
    """The robot's stack file with the recorder restarted when it dies (a new segment), as the
    chaos run needs; every other line as shipped."""
    from robograft.launcher import STACK_DIR
    text = (STACK_DIR / f"{robot}.yaml").read_text()
    lines, out, in_rec = text.splitlines(), [], False
    for ln in lines:
        if ln.strip().startswith("- name:"):
            in_rec = ln.strip() == "- name: recorder"
        if in_rec and ln.strip().startswith("restart:"):
            ln = ln[: len(ln) - len(ln.lstrip())] + "restart: on-failure   # chaos: a killed recorder comes back, " \
                                                    "into a new segment"
        out.append(ln)
    new = "\n".join(out) + "\n"
    if "chaos: a killed recorder" not in new:
        raise ChaosError(f"stacks/{robot}.yaml: no `restart:` line for its recorder to change")
    dest.mkdir(parents=True, exist_ok=True)
    p = dest / f"{robot}.yaml"
    p.write_text(new)
    return p


def _signal_groups(procs, sig) -> None:
    for p in procs:
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:  # ended meanwhile
            pass


@dataclass
class Round:
    robot: str
    k: int
    run_dir: Path
    started_t: float
    ended_t: float | None = None
    rc: dict = field(default_factory=dict)
    results: list = field(default_factory=list)
    error: str = ""
    killed: bool = False
    stopped_after_failure: bool = False  # the other part failed: this one was stopped (ORPHAN_S)


class Chaos:
    def __init__(self, args):
        self.args = args
        self.minutes = args.minutes
        self.kinds = tuple(args.faults)
        self.interval = args.interval
        self.work = Path(args.workdir or tempfile.mkdtemp(prefix="rg-chaos-")).resolve()
        self.tag = f"rgchaos-{os.getpid()}"
        self.root = self.work / self.tag  # every run dir sits here: the tag finds the run's processes
        self.runs = self.root / "runs"
        self.acc = self.root / "access"
        self.hosts = None
        self.router = None
        self.router_lock = threading.Lock()
        self.routers_started = 0
        self.monitor_proc = None
        self.rounds: list[Round] = []
        self.rounds_lock = threading.Lock()
        self.faults: list[Fault] = []
        self.stopping = threading.Event()
        self.mounted = False
        self.live_parts: dict[str, list[subprocess.Popen]] = {}
        self.env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))

    # -- set-up --
    @property
    def endpoint(self) -> str:
        from robograft.netns import address
        return f"tcp/{address('router')}:{PORT}"

    def py(self, *args) -> list[str]:
        return [sys.executable, "-m", *args]

    def log(self, msg: str) -> None:
        print(f"[chaos {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    def start_router(self) -> None:
        from robograft.netns import address  # noqa: F401
        self.routers_started += 1
        log = self.root / f"router-{self.routers_started}.log"
        cmd = self.py("robograft.cli", "router", "--listen", self.endpoint, "--secure", "--access-dir", str(self.acc))
        for robot, _ in STACKS:
            cmd += ["--stack", str(self.root / "stacks" / f"{robot}.yaml")]
        self.router = self.hosts.run("router", cmd, log, env=self.env)
        t_end = time.monotonic() + ROUTER_UP_S
        while "router listening" not in log.read_text(errors="replace"):
            if self.router.poll() is not None or time.monotonic() > t_end:
                raise ChaosError(f"the router did not come up (log {log}):\n{log.read_text()[-2000:]}")
            time.sleep(0.05)  # polling the router's log for its line

    def setup(self) -> None:
        from robograft import netns
        self.root.mkdir(parents=True)
        self.runs.mkdir()
        if "disk" in self.kinds:
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_MB}m", "tmpfs", str(self.runs)],
                               capture_output=True, text=True)
            if r.returncode != 0:
                raise ChaosError(f"cannot mount a tmpfs for the recordings' disk: {r.stderr.strip()}")
            self.mounted = True
        for robot, _ in STACKS:
            chaos_stack(robot, self.root / "stacks")
        self.hosts = netns.Hosts()
        self.start_router()
        self.monitor_proc = self.hosts.run("router", self.py("robograft.chaos", "--monitor", self.endpoint,
                                                             str(self.acc / "observer.json"),
                                                             str(self.root / "monitor.jsonl")),
                                           self.root / "monitor.log", env=self.env)
        self.mon = Monitor(self.root / "monitor.jsonl")

    # -- rounds --
    def part_cmd(self, robot: str, mode: str, only: list[str], run_dir: Path) -> list[str]:
        cmd = self.py("robograft.cli", "up", str(self.root / "stacks" / f"{robot}.yaml"), "--connect", self.endpoint,
                      "--access", str(self.acc), "--only", ",".join(only), "--mode", mode, "--scenarios",
                      self.args.scenarios, "--episodes", "1", "--behaviour", "approach", "--controller", "defined",
                      "--rerun", "off", "--record", "no-camera", "--run-dir", str(run_dir),
                      "--run-timeout", str(int(self.minutes * 60 + 900)))
        if robot == "nao":
            cmd += ["--adapter", "geometric", "--mapper", "modelled"]
        return cmd

    def run_rounds(self, robot: str, mode: str, deadline: float) -> None:
        from robograft.launcher import load_stack
        services = [s["name"] for s in load_stack(str(self.root / "stacks" / f"{robot}.yaml"))["services"]]
        ctl = [s for s in services if s not in SIM_PART]
        k = 0
        while time.time() < deadline and not self.stopping.is_set():
            run_dir = self.runs / f"{robot}-{k}"
            rd = Round(robot, k, run_dir, time.time())
            with self.rounds_lock:
                self.rounds.append(rd)
            logs = {h: self.root / f"{robot}-{k}-{h}.log" for h in ("sim", "ctl")}
            parts = {"ctl": self.hosts.run("ctl", self.part_cmd(robot, mode, ctl, run_dir), logs["ctl"], env=self.env),
                     "sim": self.hosts.run("sim", self.part_cmd(robot, mode, list(SIM_PART), run_dir), logs["sim"],
                                           env=self.env)}
            self.live_parts[robot] = list(parts.values())
            # A round ends on its own; one still going long after the run's end is stopped, and
            # said; so is a part left waiting once the other has failed (a part without the
            # simulator serves until the run's end, and that end will not come).
            limit = deadline + max(600.0, self.minutes * 20.0)
            orphan_at = None
            while any(p.poll() is None for p in parts.values()):
                now = time.time()
                running = [p for p in parts.values() if p.poll() is None]
                if orphan_at is None and not rd.stopped_after_failure and \
                        any(p.poll() not in (None, 0) for p in parts.values()):
                    orphan_at = now + ORPHAN_S
                if now > limit:
                    rd.killed = True
                    _signal_groups(running, signal.SIGKILL)
                elif orphan_at is not None and now > orphan_at:
                    rd.stopped_after_failure, orphan_at = True, None
                    limit = min(limit, now + 30.0)  # SIGKILL if SIGTERM is not enough
                    _signal_groups(running, signal.SIGTERM)
                time.sleep(0.2)  # the parts run their episodes
            for h, p in parts.items():
                rd.rc[h] = p.returncode
            rd.ended_t = time.time()
            sim_log = logs["sim"].read_text(errors="replace")
            rd.results = [(m.group(1), int(m.group(2)), m.group(3)) for m in RESULT_LINE.finditer(sim_log)]
            if any(rc != 0 for rc in rd.rc.values()):
                errs = [ln for h in logs for ln in logs[h].read_text(errors="replace").splitlines()
                        if "error" in ln.lower() or "fault" in ln.lower() or "failed" in ln.lower()]
                rd.error = f"parts exited {rd.rc}: " + (" | ".join(errs[-3:]) if errs else "(no error line)")
            self.log(f"{robot} round {k}: {len(rd.results)} episode(s), exit {rd.rc}{' ' + rd.error if rd.error else ''}")
            k += 1
        self.live_parts[robot] = []

    # -- faults --
    def expected(self, t: float, robots=None, services=None) -> set[tuple]:
        got = self.mon.beating(t - 2.0, t)
        return {(r, s) for r, s in got if (robots is None or r in robots) and (services is None or s in services)}

    def _rejoin(self, f: Fault, want: set[tuple], t0: float) -> None:
        """Recovered once every (robot, service) of `want` beats after t0, or its round ended."""
        t_end = time.time() + RECOVERY_TIMEOUT_S
        rounds_then = {r: self._round_of(r, f.injected_t or t0) for r, _ in want}  # the rounds it hit
        while True:
            back, missing = [], []
            for r, s in sorted(want):
                bt = self.mon.beat_after(r, s, t0)
                rd = rounds_then.get(r)
                if bt is not None:
                    back.append(bt)
                elif rd is not None and rd.ended_t is not None:
                    pass  # its round ended: nothing left to rejoin, and no time to recover to count
                else:
                    missing.append(f"{r}/{s}")
            if not missing:
                f.recovered_t = max(back) if back else t0
                f.recovery_s = round(max(0.0, f.recovered_t - t0), 3) if back else None
                f.survived = True
                if not want:
                    f.why = "nothing was running where it hit (between rounds)"
                elif not back:
                    f.why = "every round it hit ended (cleanly) before its services were back"
                return
            if time.time() > t_end:
                f.survived = False
                f.why = f"not back within {RECOVERY_TIMEOUT_S:.0f} s: {', '.join(missing)}"
                return
            time.sleep(0.1)  # the monitor's file grows as heartbeats come

    def _round_of(self, robot: str, t: float) -> Round | None:
        with self.rounds_lock:
            mine = [r for r in self.rounds if r.robot == robot and r.started_t <= t]
        return mine[-1] if mine else None

    def inject(self, f: Fault) -> None:
        rng = random.Random(f.seed)
        try:
            getattr(self, f"fault_{f.kind}")(f, rng)
        except Exception as e:  # noqa: BLE001 - a fault that could not be injected is said, not hidden
            f.survived = False
            f.why = f"could not inject: {type(e).__name__}: {e}"
        self.log(f"fault {f.n} {f.kind} {f.target}: " + ("survived" if f.survived else f"NOT survived ({f.why})")
                 + (f", back in {f.recovery_s:.2f} s" if f.recovery_s is not None else ""))

    def _pick_service(self, f: Fault, rng) -> tuple[int, str, str] | None:
        # A running service: up and beating (one its launcher is still starting is not yet
        # supervised: a death then fails the start, which is the launcher's business).
        now = time.time()
        self.mon.poll()
        with self.mon.lock:
            beating = {(r, s, pid) for (r, s), bs in self.mon.beats.items() for t, pid in bs[-8:] if now - t < 1.0}
        cands = sorted(p for p in service_pids(self.tag) if p[2] != "simulator" and (p[1], p[2], p[0]) in beating)
        if not cands:
            f.survived, f.why = True, "no service was running (between rounds): nothing to hit"
            f.target = "-"
            return None
        return rng.choice(cands)

    def fault_kill(self, f: Fault, rng) -> None:
        got = self._pick_service(f, rng)
        if got is None:
            return
        pid, robot, svc = got
        f.target = f"{robot}/{svc} (pid {pid})"
        f.injected_t = f.ended_t = time.time()
        os.kill(pid, signal.SIGKILL)
        self._back_from(f, robot, svc, f.injected_t, not_pid=pid)

    def _back_from(self, f: Fault, robot: str, svc: str, t0: float, not_pid: int | None = None) -> None:
        t_end = time.time() + RECOVERY_TIMEOUT_S
        rd = self._round_of(robot, f.injected_t or t0)  # the round it hit
        while True:
            bt = self.mon.beat_after(robot, svc, t0, not_pid=not_pid)
            if bt is not None:
                f.recovered_t, f.recovery_s, f.survived = bt, round(bt - t0, 3), True
                return
            if rd is not None and rd.ended_t is not None:
                if rd.error:
                    f.survived, f.why = False, f"its round ended with an error: {rd.error}"
                else:
                    f.survived, f.why = True, "its round ended before it was back (a clean end)"
                return
            if time.time() > t_end:
                f.survived, f.why = False, f"{robot}/{svc} not back within {RECOVERY_TIMEOUT_S:.0f} s"
                return
            time.sleep(0.05)  # the monitor's file grows as heartbeats come

    def fault_stop(self, f: Fault, rng) -> None:
        from robograft.launcher import load_stack
        got = self._pick_service(f, rng)
        if got is None:
            return
        pid, robot, svc = got
        spec = next(s for s in load_stack(str(self.root / "stacks" / f"{robot}.yaml"))["services"] if s["name"] == svc)
        deadline = float(spec.get("deadline_s", 3.0))
        f.duration_s = round(deadline + rng.uniform(1.0, 3.0), 2)
        f.target = f"{robot}/{svc} (pid {pid}, deadline {deadline:g} s)"
        f.injected_t = time.time()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(f.duration_s)  # the fault itself: the process stays stopped this long
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass  # the supervisor took it for hung and killed it
        f.ended_t = time.time()
        self._back_from(f, robot, svc, f.ended_t)

    def fault_router(self, f: Fault, rng) -> None:
        f.target = "router"
        f.injected_t = time.time()
        want = self.expected(f.injected_t)
        with self.router_lock:
            self.router.kill()
            self.router.wait(10)
            self.start_router()
        f.ended_t = time.time()
        self._rejoin(f, want, f.ended_t)

    def fault_link(self, f: Fault, rng) -> None:
        from robograft.netns import HOSTS
        host = rng.choice(sorted(HOSTS))
        f.duration_s = round(rng.uniform(1.0, 10.0), 2)
        f.target = f"{host} link"
        f.injected_t = time.time()
        want = self._on_host(host, f.injected_t)
        self.hosts.link(host, False)
        try:
            time.sleep(f.duration_s)  # the fault itself: the link stays down this long
        finally:
            self.hosts.link(host, True)
        f.ended_t = time.time()
        self._rejoin(f, want, f.ended_t)

    def _on_host(self, host: str, t: float) -> set[tuple]:
        if host == "router":
            return self.expected(t)
        if host == "sim":
            return self.expected(t, services=set(SIM_PART))
        return {(r, s) for r, s in self.expected(t) if s not in SIM_PART}

    def fault_loss(self, f: Fault, rng) -> None:
        host = rng.choice(["sim", "ctl"])
        pct = rng.randint(5, 30)
        f.duration_s = round(rng.uniform(5.0, 15.0), 2)
        f.target = f"{host} {pct} % loss"
        f.injected_t = time.time()
        want = self._on_host(host, f.injected_t)
        self.hosts.loss(host, pct)
        try:
            time.sleep(f.duration_s)  # the fault itself: the loss lasts this long
        finally:
            self.hosts.loss(host, None)
        f.ended_t = time.time()
        self._rejoin(f, want, f.ended_t)

    def fault_disk(self, f: Fault, rng) -> None:
        if not self.mounted:
            f.survived, f.why, f.target = False, "no tmpfs for the recordings (disk not among --faults)", "-"
            return
        f.duration_s = round(rng.uniform(2.0, 5.0), 2)
        f.target = f"recordings' disk ({DISK_MB} MB tmpfs) full"
        filler = self.runs / "filler"
        f.injected_t = time.time()
        faults_before = self._recorder_faults()
        try:
            with open(filler, "wb") as fh:
                block = b"\0" * (1 << 20)
                try:
                    while True:
                        fh.write(block)
                        fh.flush()
                except OSError:
                    pass  # full
            time.sleep(f.duration_s)  # the fault itself: the disk stays full this long
        finally:
            filler.unlink(missing_ok=True)
        f.ended_t = time.time()
        time.sleep(2.0)  # the recorders' events of the fault reach the monitor
        new = self._recorder_faults()[len(faults_before):]
        if new:
            f.survived = False
            f.why = "a recorder stopped recording: " + "; ".join(new[:2])
        else:
            self._rejoin(f, self.expected(f.injected_t, services={"recorder"}), f.ended_t)

    def _recorder_faults(self) -> list[str]:
        self.mon.poll()
        with self.mon.lock:
            return [f"{e['r']}: {e.get('text')}" for e in self.mon.events
                    if e.get("e") == "fault" and "recorder" in str(e.get("src"))]

    def fault_hostile(self, f: Fault, rng) -> None:
        from bus_schema import key
        robot = rng.choice([r for r, _ in STACKS])
        user = f"{robot}.action_mapper"
        f.target = f"a sender as {user} with a wrong password"
        creds = self.root / f"hostile-{f.n}.json"
        creds.write_text(json.dumps({"user": user, "password": "%032x" % rng.getrandbits(128)}))
        os.chmod(creds, 0o600)
        code = ("import sys, zenoh, msgpack\n"
                "from services.runtime import zenoh_config\n"
                "c = zenoh_config('client', connect=[sys.argv[1]], auth=sys.argv[2])\n"
                "c.insert_json5('connect/timeout_ms', '3000')\n"
                "try:\n    s = zenoh.open(c)\n"
                "except zenoh.ZError:\n    print('refused'); raise SystemExit(0)\n"
                f"for i in range(20):\n    s.put({key(robot, 'cmd')!r}, msgpack.packb({{'stop': 1}}))\n"
                "print('let in'); s.close(); raise SystemExit(3)\n")
        f.injected_t = time.time()
        r = subprocess.run(self.hosts.argv("ctl", [sys.executable, "-c", code, self.endpoint, str(creds)]),
                           capture_output=True, text=True, timeout=60, env=self.env)
        f.ended_t = f.recovered_t = time.time()
        if r.returncode == 0 and "refused" in r.stdout:
            f.survived = True
        else:
            f.survived = False
            f.why = f"the router let it in (exit {r.returncode}: {(r.stdout + r.stderr).strip()[-300:]})"

    # -- the run --
    def run(self) -> dict:
        t0 = time.time()
        deadline = t0 + self.minutes * 60.0
        self.faults = schedule(self.args.seed, self.minutes, self.interval, self.kinds)
        self.log(f"{len(self.faults)} fault(s) scheduled over {self.minutes:g} min (seed {self.args.seed}); "
                 f"work dir {self.root}")
        self.setup()
        runners = [threading.Thread(target=self.run_rounds, args=(robot, mode, deadline), name=f"rounds-{robot}")
                   for robot, mode in STACKS]
        for th in runners:
            th.start()
        injectors = []
        for f in self.faults:
            while time.time() < t0 + f.at_s:
                time.sleep(0.1)  # until the fault's time in the schedule
            th = threading.Thread(target=self.inject, args=(f,), name=f"fault-{f.n}")
            th.start()
            injectors.append(th)
        for th in injectors:
            th.join()
        for th in runners:
            th.join()
        ended = time.time()
        return self.finish(t0, ended)

    def finish(self, t0: float, ended: float) -> dict:
        time.sleep(1.0)  # the monitor's last lines
        self.mon.poll()
        for p in (self.monitor_proc, self.router):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in (self.monitor_proc, self.router):
            if p is not None:
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(5)
        return report(self, t0, ended)

    def teardown(self) -> list[str]:
        """Whatever is left is ended and named (a leftover is a failed check, not a secret)."""
        left = []
        for pid in run_processes(self.tag):
            left.append(str(pid))
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.hosts is not None:
            self.hosts.close()
        if self.mounted:
            if self.args.keep:  # the tmpfs goes: its recordings are copied out first
                shutil.copytree(self.runs, self.root / "runs-kept", dirs_exist_ok=True)
            subprocess.run(["umount", "-l", str(self.runs)], capture_output=True)
            self.mounted = False
        return left


# ---- the command ------------------------------------------------------------------------------
def _interval(text: str) -> tuple[float, float]:
    import argparse
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: LO,HI seconds, e.g. 20,40") from None
    if not (0 < lo <= hi < 3600):
        raise argparse.ArgumentTypeError(f"{text!r}: 0 < LO <= HI < 3600 seconds")
    return lo, hi


def _kinds(text: str) -> list[str]:
    import argparse
    got = [k for k in text.split(",") if k]
    bad = [k for k in got if k not in KINDS]
    if bad or not got:
        raise argparse.ArgumentTypeError(f"{text!r}: fault kinds are {', '.join(KINDS)}")
    return got


def cmd_chaos(args) -> int:
    from robograft import netns
    from sim.scenario import ScenarioError, load
    try:
        load(args.scenarios)
    except ScenarioError as e:
        print(f"robograft chaos: --scenarios: {e}", file=sys.stderr)
        return 2
    why = netns.problem()
    if why is None and "loss" in args.faults and shutil.which("nft") is None:
        why = "no `nft` command (nftables) for the packet-loss fault; install nftables or leave loss out of --faults"
    if why is not None:
        print(f"robograft chaos: cannot run here: {why}", file=sys.stderr)
        return 2
    ch = Chaos(args)
    try:
        r = ch.run()
    except BaseException:
        ch.stopping.set()
        ch.teardown()
        raise
    print(format_report(r))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(r, indent=1) + "\n")
        print(f"json: {args.json}")
    if not args.keep:
        shutil.rmtree(ch.root, ignore_errors=True)
    return 0 if r["ok"] else 1


def add_parser(sub) -> None:
    from robograft.options import positive_float
    p = sub.add_parser("chaos", help="a run across three network namespaces under seeded faults, and what it lost")
    p.add_argument("--minutes", type=positive_float, required=True, help="how long faults come (the last round then ends)")
    p.add_argument("--seed", type=int, required=True, help="seeds the schedule: kinds, times, targets, durations")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the report here")
    p.add_argument("--interval", type=_interval, default=(20.0, 40.0), metavar="LO,HI",
                   help="seconds between faults, drawn uniformly (default 20,40)")
    p.add_argument("--faults", type=_kinds, default=list(KINDS), metavar="KIND,...",
                   help=f"the kinds to draw from (default all: {','.join(KINDS)})")
    p.add_argument("--scenarios", default="approach", help="the scenario set of every round (default approach)")
    p.add_argument("--workdir", default=None, metavar="DIR", help="where the run's files go (default a temporary dir)")
    p.add_argument("--keep", action="store_true", help="keep the run's logs and recordings (default: removed)")
    p.set_defaults(fn=cmd_chaos)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--monitor"]:
        monitor_main(sys.argv[2:])
