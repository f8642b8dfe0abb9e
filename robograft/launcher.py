"""The launcher: an embedded zenoh router plus one OS process per service of a stack.

`Stack.start()` opens the router (listening where outside clients can connect), spawns
every service of the stack file as `python -m <module>` (never fork: a zenoh session does
not survive it), waits for each one's liveliness token, and follows rg/<robot>/events
(episode events only from the run's own simulator instance, checked, into a bounded queue).
`Stack.stop()` stops the simulator first, lets the rest drain (each service, the recorder
among them, handles what it was sent), stops them, and the recorder last, then merges the
per-service Rerun files into one; a recording that stopped short makes it raise
`RecordingIncomplete`. While it runs, `robograft.supervisor` restarts what dies or hangs, by
each service's restart policy, and ends the run naming a service that cannot come back.
"""
from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import yaml
import zenoh

from bus_schema import (DEFAULT_ENDPOINT, LAUNCHER_SOURCE, active_key, active_pattern, alive_pattern, ctl_key, decode, encode, header,
                        key, parse_key_or_none, status_key, status_pattern)
# Events that steer a run are believed only from its active simulator, with data of these Structs; anything
# else on rg/<robot>/events (faults, swaps) only from a process of the stack.
from bus_schema.events import SIMULATOR_EVENTS, event_data_problem
from robograft import access, hosts, supervisor
from robograft.rrd import merge_rrd
from robograft.stackfile import StackError
from services.runtime import RERUN_URL, TLS_ENV, query_status, zenoh_config
from userfile import UnknownKeyError, refuse_unknown

ROOT = Path(__file__).resolve().parent.parent
STACK_DIR = ROOT / "stacks"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port the OS has free on `host` right now (tests, demos and benches each take
    their own, so several can run side by side, never on a shared default)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def free_endpoint(host: str = "127.0.0.1") -> str:
    """`tcp/<host>:<free port>`: the endpoint for a router of one's own."""
    return f"tcp/{host}:{free_port(host)}"


class StackKeyError(UnknownKeyError, StackError):
    """A key a stack file does not have (`restrat: never` would otherwise run as if unwritten)."""


STACK_KEYS = ("robot", "defaults", "services")
SERVICE_KEYS = ("name", "module", "args", "model_arg", "restart", "deadline_s")


class RecordingIncomplete(StackError):
    """The run's recording stopped short (disk full, a recorder killed): the run failed.
    `paths` holds what `Stack.stop` would have returned."""

    def __init__(self, msg: str, paths: dict):
        super().__init__(msg)
        self.paths = paths


EVENT_QUEUE = 4096  # accepted events not yet taken by run_episodes / next_event


def load_stack(name_or_path: str) -> dict:
    """stacks/<name>.yaml or a stack file; else the stack derived from a declared body or a body file."""
    p = Path(name_or_path)
    if not p.suffix:
        p = STACK_DIR / f"{name_or_path}.yaml"
    from robograft.bodystack import is_body_file, stack_for_body
    from sim.bodies import BodyError, body_path, known_bodies
    if (p.exists() and is_body_file(p)) or (not p.exists() and body_path(name_or_path).is_file()):
        try:
            d = stack_for_body(str(p) if p.exists() else name_or_path)
            supervisor.check_stack(d, f"the stack derived from body {name_or_path}")
        except (BodyError, ValueError) as e:
            raise StackError(str(e)) from None
        return d
    if not p.exists():
        known = ", ".join(sorted(q.stem for q in STACK_DIR.glob("*.yaml")))
        raise StackError(f"no stack {name_or_path!r} (stacks: {known}; bodies, whose stacks are derived: "
                         f"{', '.join(known_bodies())})")
    try:
        d = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise StackError(f"{p}: not valid YAML ({e})") from None
    if not isinstance(d, dict) or "services" not in d:
        raise StackError(f"{p}: expected a map with 'services'")
    refuse_unknown(d, STACK_KEYS, str(p), StackKeyError)
    if not isinstance(d["services"], list):
        raise StackError(f"{p}: 'services' must be a list of services (got {d['services']!r})")
    for i, s in enumerate(d["services"]):
        if not isinstance(s, dict) or "name" not in s or "module" not in s:
            raise StackError(f"{p}: every service needs 'name' and 'module' (got {s!r})")
        refuse_unknown(s, SERVICE_KEYS, f"{p}: services[{i}] ({s['name']})", StackKeyError)
    defaults = d.get("defaults") or {}
    if not isinstance(defaults, dict):
        raise StackError(f"{p}: 'defaults' must be a map of placeholder: value (got {defaults!r})")
    # A default fills a {placeholder} of some service's args: one that fills none is a typo.
    used = {m for s in d["services"] for a in s.get("args") or [] for m in re.findall(r"{(\w+)}", str(a))}
    refuse_unknown(defaults, used, f"{p}: defaults", StackKeyError)
    try:
        supervisor.check_stack(d, str(p))
    except ValueError as e:
        raise StackError(str(e)) from None
    return d


@dataclass
class Proc:
    name: str
    instance: str
    popen: subprocess.Popen
    log_path: Path
    spec: dict = field(default_factory=dict)  # its stack entry and extra arguments: what a restart starts again
    extra: tuple = ()

    def tail(self, n: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


SWAP_FIELDS = {"service", "model", "timeout", "args"}


def swap_request(spec: dict, payload: bytes) -> tuple[str, list[str], float]:
    """A swap asked for over the bus (`@ctl/swap`) -> (service, the new instance's extra
    arguments, timeout). It names a service of the stack and at most a model: never free-form
    arguments (a recorder's `--out` could truncate any file), nor a model that reads as an option."""
    try:
        req = msgpack.unpackb(payload, raw=False) if payload else {}
    except Exception as e:  # noqa: BLE001 - any undecodable payload is the caller's error
        raise StackError(f"swap refused: the request is not msgpack ({e})") from None
    if not isinstance(req, dict) or set(req) - SWAP_FIELDS:
        extra = sorted(map(str, set(req) - SWAP_FIELDS)) if isinstance(req, dict) else type(req).__name__
        raise StackError(f"swap refused: a request holds service, model and timeout only (got {extra})")
    if req.get("args"):
        raise StackError("swap refused: a swap takes a model, never free-form arguments")
    names = [x["name"] for x in spec["services"]]
    service = req.get("service")
    if service not in names:
        raise StackError(f"swap refused: {service!r} is not a service of this stack ({', '.join(names)})")
    args = []
    model = req.get("model")
    if model is not None:
        if not isinstance(model, str) or not 0 < len(model) <= 512 or model.startswith("-") or "\0" in model:
            raise StackError(f"swap refused: model {str(model)[:80]!r} is not a model name (models/NAME or a built-in)")
        svc = next(x for x in spec["services"] if x["name"] == service)
        args = [svc.get("model_arg", "--model"), model]
    timeout = req.get("timeout", 30.0)
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout <= 600:
        raise StackError(f"swap refused: timeout {timeout!r} is not a number of seconds in (0, 600]")
    return service, args, float(timeout)


SESSION_MODES = ("auto", "client", "peer")


def auto_session(st) -> str:
    """What `session_mode='auto'` means for stack `st` (see Stack.session_mode)."""
    local = not (st.secure or st.insecure or st.connect or st.router_access or st.tls)
    return "peer" if local and access.is_loopback(st.endpoint) else "client"


@dataclass
class Stack:
    stack: str = "pioneer"
    robot: str | None = None
    endpoint: str = DEFAULT_ENDPOINT
    params: dict = field(default_factory=dict)
    rerun: str = "off"  # off | save | connect
    rerun_url: str = RERUN_URL
    record: str = "all"  # all | no-camera | none: what the MCAP and .rrd keep (services.runtime --record)
    run_dir: Path | None = None
    extra_args: dict = field(default_factory=dict)  # service name -> extra CLI args
    quiet: bool = False
    session_mode: str = "auto"
    """zenoh session of every service: 'client' (through the embedded router), 'peer' (direct
    links between services, the router still their gossip point: the faster path in
    docs/benchmarks.md, sections 2, 4 and 5) or 'auto': peer for a stack on this host alone
    (the embedded router on loopback), client where the router guards access (`secure`,
    `router_access`), links are TLS, or the stack spans hosts (`connect`, a router endpoint
    beyond loopback): peers link past the router's ACL and listen where other hosts reach them."""
    connect: str | None = None
    """a router elsewhere (`robograft router`) to run against, instead of the embedded one:
    the stack, or the part of it in `only`, spans hosts (robograft/hosts.py)"""
    only: list[str] | None = None
    """the services of the stack this launcher starts (None: all of them)"""
    peer_listen: str | None = None
    """where peer sessions listen (`tcp/<addr>:0`); default the host of the router endpoint,
    loopback unless asked: other hosts' peers link to this address"""
    interrupted: str | None = None
    """Set by a caller whose run was cut short (Ctrl-C): `stop` makes it the text of the run's
    last event, `run_interrupted`, after the simulator's own run_end, with `{episodes}` filled
    in: the episodes that ended, counted once the simulator has stopped (one may end between
    the Ctrl-C and the stop; `pending_results` has it)."""
    secure: bool = False
    """user/password authentication and ACL on the embedded router (robograft/access.py)"""
    insecure: bool = False
    """listen beyond loopback without access control (a private network the user trusts)"""
    router_access: Path | None = None
    """with `connect`: this host's copy of a standalone router's access directory (`robograft
    router --secure --access-dir DIR`); each service, and the launcher, authenticates with its
    role's credentials in `<DIR>/<robot>/`"""
    tls: Path | None = None
    """with `connect` to a `tls/` endpoint: the directory of ca.pem, cert.pem and key.pem that
    every session of this launcher uses (RG_ZENOH_TLS for the services)"""

    def __post_init__(self):
        if self.session_mode not in SESSION_MODES:
            raise StackError(f"session_mode must be one of {', '.join(SESSION_MODES)}, not {self.session_mode!r}")
        if self.session_mode == "auto":
            self.session_mode = auto_session(self)
        if self.secure and (self.session_mode == "peer" or self.connect):
            raise StackError("--secure protects the embedded router; peer sessions link past it and a router "
                             "elsewhere has its own access (run client sessions on the embedded router; against "
                             "a `robograft router --secure`, give its credentials with --access DIR)")
        if self.router_access is not None and (self.session_mode == "peer" or not self.connect):
            raise StackError(f"--access {self.router_access}: the credentials of a standalone router are for a part "
                             "started with --connect and client sessions (peers link past the router's ACL; the "
                             "embedded router makes its own with --secure)")
        if self.tls is not None and self.session_mode == "peer":
            # Measured with zenoh 1.10.2: a peer's TLS link to a peer it learns of through the router
            # fails the name check (BadCertificate) though the certificate names the address dialled.
            raise StackError(f"--tls {self.tls} with --session peer: zenoh's TLS links between peers fail its name "
                             "check here; run client sessions (what --session auto gives with --tls) over TLS")
        try:
            if not self.connect:
                access.check_listen(self.endpoint, self.secure, self.insecure)
            if self.session_mode == "peer" and self.peer_listen:
                access.check_listen(self.peer_listen, self.secure, self.insecure, flag="peers' --listen")
            access.check_tls([self.connect] if self.connect else [], self.tls, "--connect")
        except access.AccessError as e:
            raise StackError(str(e)) from None
        self.access_dir: Path | None = None
        self.spec = load_stack(self.stack)
        self.only = hosts.check_only(self.spec, self.only)
        self.robot = self.robot or self.spec.get("robot", "pioneer")
        if self.router_access is not None:
            try:
                self.access_dir = access.part_access(self.router_access, self.robot, self.only)
            except access.AccessError as e:
                raise StackError(str(e)) from None
        self.run_id = f"{self.robot}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
        self.run_dir = Path(self.run_dir or (Path("recordings") / self.run_id))
        self.procs: dict[str, Proc] = {}
        self.events: queue.Queue = queue.Queue(maxsize=EVENT_QUEUE)
        self.rejected_events: Counter = Counter()  # reason -> events not believed
        self.event_errors: deque = deque(maxlen=20)  # the last few, in words
        self._last_episode_end = -1
        self.session = None
        self.active: dict[str, str] = {}  # service -> active instance (hot swap)
        self._swap_lock = threading.Lock()
        self._swap_n = 0
        self._ev_seq = 0
        self._run_ended = threading.Event()
        self._ev_lock = threading.Lock()
        self.supervisor = None

    # ---- start ------------------------------------------------------------------------
    def _fill(self, a: str) -> str:
        # A stack file's `defaults` fill the placeholders its callers need not all give
        # (e.g. the Nao's {mapper}); parameters given override them.
        given = {**(self.spec.get("defaults") or {}), **self.params}
        vals = {"robot": self.robot, "run_dir": str(self.run_dir), **{k: str(v) for k, v in given.items()}}
        try:
            return a.format(**vals)
        except KeyError as e:
            raise StackError(f"stack {self.stack}: argument {a!r} needs parameter {e} (give it on the command line)") from None

    def command(self, svc: dict, instance: str, standby: bool = False, extra=()) -> list[str]:
        cmd = [sys.executable, "-m", svc["module"], "--robot", self.robot, "--instance", instance,
               "--connect", self.connect or self.endpoint, "--rerun", self.rerun, "--rerun-dir", str(self.run_dir / "rrd"),
               "--rerun-url", self.rerun_url, "--recording-id", self.run_id, "--record", self.record,
               "--parent-pid", str(os.getpid())]
        if standby:
            cmd.append("--standby")
        if self.session_mode != "client":
            cmd += ["--mode", self.session_mode, "--listen", hosts.peer_listen(self)]
        cmd += [self._fill(str(a)) for a in svc.get("args", [])]
        cmd += list(self.extra_args.get(svc["name"], [])) + list(extra)
        return cmd

    def spawn(self, svc: dict, instance: str | None = None, standby: bool = False, extra=()) -> Proc:
        instance = instance or svc["name"]
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        log_path = self.run_dir / "logs" / f"{instance}.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        env.pop(access.ENV, None)
        env.update(access.env_for(self.access_dir, svc["name"]))
        env.pop(TLS_ENV, None)
        if self.tls is not None:
            env[TLS_ENV] = str(Path(self.tls).resolve())
        cmd = self.command(svc, instance, standby, extra)
        if not standby:  # a swap's standby that cannot load its model says so itself (_wait_ready)
            hosts.check_model_here(svc, cmd)
        with open(log_path, "ab") as logf:
            p = supervisor.popen(cmd, stdout=logf, stderr=subprocess.STDOUT,
                                 env=env, cwd=os.getcwd(), start_new_session=True)
        proc = Proc(svc["name"], instance, p, log_path, svc, tuple(extra))
        self.procs[instance] = proc
        return proc

    def start(self, wait_timeout: float = 60.0, before_simulator=None) -> None:
        """`before_simulator()` runs once the others are up and the simulator is not yet
        started: the moment to attach outside clients that must see tick 0."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._send_blueprint()
        if self.connect:
            self.session = hosts.open_client(self.connect, wait_timeout, self.quiet, tls=self.tls,
                                             auth=access.role_file(self.access_dir, access.LAUNCHER))
        else:
            extra = ()
            if self.secure:
                self.access_dir = access.create(self.run_dir, self.robot, [sv["name"] for sv in self.spec["services"]],
                                                self.endpoint)
                extra = [f"{k}:{v}" for k, v in access.router_entries(self.access_dir)]
            self.session = zenoh.open(zenoh_config("router", listen=[self.endpoint], extra=extra))
        self._ev_sub = self.session.declare_subscriber(key(self.robot, "events"), self._on_event)
        self._active_q = self.session.declare_queryable(active_pattern(self.robot), self._on_active)
        self._swap_q = self.session.declare_queryable(ctl_key(self.robot, "swap"), self._on_swap)
        services = [s for s in self.spec["services"] if s["name"] in self.only]
        # Everything but the simulator first: it waits for the others anyway, and starting
        # it last keeps tick 0 from racing the subscribers' declarations.
        first = [s for s in services if s["name"] != "simulator"]
        last = [s for s in services if s["name"] == "simulator"]
        for s in first:
            self.spawn(s)
            self.active[s["name"]] = s["name"]
        self.wait_alive([s["name"] for s in first], wait_timeout)
        if before_simulator is not None:
            before_simulator()
        for s in last:
            self.spawn(s)
            self.active[s["name"]] = s["name"]
        self.wait_alive([s["name"] for s in last], wait_timeout)
        self.supervisor = supervisor.Supervisor(self)

    def _send_blueprint(self) -> None:
        """The run's Rerun layout (services.rerun_view): into the .rrd, or to the viewer."""
        from services import rerun_view
        names = [s["name"] for s in self.spec["services"]]
        if self.rerun == "save" and self.record != "none":
            (self.run_dir / "rrd").mkdir(parents=True, exist_ok=True)
            rerun_view.save_blueprint(self.run_dir / "rrd" / "blueprint.rbl", self.robot, services=names)
        elif self.rerun == "connect":
            rerun_view.send_blueprint(self.rerun_url, self.run_id, self.robot, services=names)

    def alive(self) -> set[tuple[str, str]]:
        out = set()
        for r in self.session.liveliness().get(alive_pattern(self.robot), timeout=1.0):
            t = parse_key_or_none(str(r.ok.key_expr)) if r.ok is not None else None
            if t is not None:
                out.add((t["service"], t["instance"]))
        return out

    def wait_alive(self, instances: list[str], timeout: float) -> None:
        t_end = time.monotonic() + timeout
        while True:
            up = {inst for _, inst in self.alive()}
            missing = [i for i in instances if i not in up]
            if not missing:
                return
            for i in missing:
                p = self.procs[i]
                if p.popen.poll() is not None:
                    raise StackError(f"service {i} exited with code {p.popen.returncode} before it was up:\n{p.tail()}")
            if time.monotonic() > t_end:
                raise StackError(f"services not up after {timeout:.0f} s: {', '.join(missing)}")
            time.sleep(0.05)  # each liveliness get already waits on the router; this only paces retries

    # ---- events and control ----------------------------------------------------------
    def _on_event(self, s) -> None:
        try:
            ev = decode(str(s.key_expr), s.payload.to_bytes())
        except Exception as e:  # noqa: BLE001 - a bad event must not kill the launcher
            self._reject_event("undecodable", f"undecodable event: {e}")
            return
        try:
            why = self._event_problem(ev)
        except Exception as e:  # noqa: BLE001 - nor a well-formed one we cannot judge
            why = ("unjudgeable", f"{type(e).__name__}: {e}")
        if why is not None:
            self._reject_event(*why)
            return
        if ev["event"] == "episode_end":
            self._last_episode_end = ev["data"]["episode"]
        elif ev["event"] == "run_end":
            self._run_ended.set()
        try:
            self.events.put_nowait(ev)
        except queue.Full:
            self._reject_event("queue full", f"{ev['event']} from {ev['source']} dropped: {EVENT_QUEUE} events "
                                             "wait unread")

    def simulator_source(self) -> str | None:
        """`source` of the run's active simulator instance: the only one whose episode events count."""
        inst = self.active.get("simulator")
        if inst is None and "simulator" not in self.only:
            inst = "simulator"  # another host's part runs it, under the launcher's instance name
        return None if inst is None else f"simulator/{inst}"

    def _event_problem(self, ev: dict) -> tuple[str, str] | None:
        """(reason, text) if `ev` is not to be believed, None if it is."""
        name, src = ev.get("event"), ev.get("source")
        if name in SIMULATOR_EVENTS:
            if src != self.simulator_source():
                return "not from the simulator", (f"{name} from {src!r} ignored: episode events count only from "
                                                  f"the run's simulator {self.simulator_source()!r}")
            why = event_data_problem(name, ev.get("data"))
            if why is not None:
                return "bad data", f"{name} from {src} ignored: {why}"
            if name == "episode_end" and ev["data"]["episode"] <= self._last_episode_end:
                return "replayed", (f"episode_end of episode {ev['data']['episode']} from {src} ignored: episode "
                                    f"{self._last_episode_end} has already ended")
            return None
        ours = {LAUNCHER_SOURCE} | {f"{p.name}/{p.instance}" for p in list(self.procs.values())}
        ours |= {f"{s['name']}/{s['name']}" for s in self.spec["services"] if s["name"] not in self.only}
        if src not in ours:
            return "stranger", f"{name} from {src!r} ignored: not a process of this stack"
        return None

    def _reject_event(self, reason: str, text: str) -> None:
        self.rejected_events[reason] += 1
        self.event_errors.append(text)
        n = self.rejected_events[reason]
        # The first few of each kind, then one in a thousand: a flood must not flood the terminal.
        if not self.quiet and (n <= 3 or n % 1000 == 0):
            print(f"[launcher] rejected event ({n} {reason} so far): {text}", file=sys.stderr)

    def _on_active(self, q) -> None:
        with q:
            for svc, inst in list(self.active.items()):
                k = active_key(self.robot, svc)
                if zenoh.KeyExpr(k).intersects(q.key_expr):
                    sup = self.supervisor.info(svc) if self.supervisor is not None else {}
                    q.reply(k, msgpack.packb({"service": svc, "instance": inst, **sup}))

    def _on_swap(self, q) -> None:
        # A swap takes seconds (a process starts): answer from a worker thread, not
        # from zenoh's callback thread.
        if hosts.swap_is_elsewhere(self, q):
            with q:  # finalised unanswered: the part of the stack on another host that runs it answers
                return

        def work():
            with q:
                try:
                    service, args, timeout = swap_request(self.spec, q.payload.to_bytes() if q.payload is not None else b"")
                    res = self.swap(service, args, timeout)
                    q.reply(q.key_expr, msgpack.packb({"ok": True, **res}))
                except Exception as e:  # noqa: BLE001 - every failure goes back to the caller
                    q.reply(q.key_expr, msgpack.packb({"ok": False, "error": str(e)}))
        threading.Thread(target=work, daemon=True, name="swap").start()

    # ---- hot swap ---------------------------------------------------------------------
    def swap(self, service: str, args: list[str], timeout: float = 30.0) -> dict:
        """Replace the active instance of `service` by a new one started with `args` added.

        The new instance starts in standby and must prove ready (alive, one input
        processed, no fatal error) within `timeout`; only then does the old one hand over
        after its last served tick and the new one take the next. Any failure before
        that point leaves the old instance active and the new one stopped.
        """
        with self._swap_lock:
            spec = next((s for s in self.spec["services"] if s["name"] == service), None)
            if spec is None:
                raise StackError(f"stack {self.stack} has no service {service!r}")
            old = self.active.get(service)
            if old is None:
                raise StackError(f"no active instance of {service}")
            state = self.supervisor.info(service).get("state", "up") if self.supervisor is not None else "up"
            if state != "up":
                raise StackError(f"swap refused: {service} is not up (supervisor: {state}); try again once it is")
            self._swap_n += 1
            new = f"{service}-{self._swap_n}"
            t0 = time.monotonic()
            proc = self.spawn(spec, new, standby=True, extra=args)
            try:
                ready = self._wait_ready(proc, timeout)
            except Exception:
                self._terminate([proc], 5)
                self.procs.pop(new, None)
                raise
            t_ready = time.monotonic()
            # The old instance serves every tick before the first the new one heard (a new
            # subscriber hears nothing published before it joined), and everything it has
            # already served; the new one takes the ticks after that.
            first = ready.get("first_tick")  # set once, by the first sample it heard
            until = {"until": int(first) - 1} if first is not None else {}
            try:
                old_st = self._control(service, old, "deactivate", **until)
            except StackError:  # the old one died meanwhile (the supervisor restarts it): no swap
                self._terminate([proc], 5)
                self.procs.pop(new, None)
                raise
            last = int(old_st["active_until"])
            self._control(service, new, "activate", from_tick=last + 1)
            self.active[service] = new
            t_active = time.monotonic()
            self._event("swap", f"{service}: {old} -> {new} from tick {last + 1}", service=service, old=old, new=new,
                        from_tick=last + 1, ready_s=t_ready - t0, total_s=t_active - t0)
            self._wait_served(service, old, last)
            old_proc = self.procs.pop(old, None)
            if old_proc is not None:
                self._terminate([old_proc], 10)
            return {"service": service, "old": old, "new": new, "from_tick": last + 1,
                    "ready_s": t_ready - t0, "swap_s": t_active - t0}

    def _wait_ready(self, proc: Proc, timeout: float) -> dict:
        """The new instance's @status once it is ready; raises StackError if it never is."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if proc.popen.poll() is not None:
                raise StackError(f"swap refused: new {proc.name} exited (code {proc.popen.returncode}) before it was ready:\n"
                                 f"{proc.tail(8)}{hosts.missing_model_note(self.spec, proc)}")
            st = query_status(self.session, status_key(self.robot, proc.name, proc.instance), timeout=1.0)
            if st:
                if st[0].get("fatal"):
                    raise StackError(f"swap refused: new {proc.name} cannot serve: {st[0]['fatal']}")
                if st[0].get("processed", 0) > 0:
                    return st[0]
            time.sleep(0.02)  # polling the new instance's @status
        raise StackError(f"swap refused: new {proc.name} not ready within {timeout:.0f} s")

    def _wait_served(self, service: str, instance: str, last: int, timeout: float = 5.0) -> bool:
        """Until `instance` has heard tick `last` and is in the middle of no sample: its
        outputs up to the handover are out before it is stopped."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            st = query_status(self.session, status_key(self.robot, service, instance), timeout=2.0)
            if not st:
                return False
            st = st[0]
            if st.get("last_tick", -1) >= last and st.get("handled", {}) == st.get("received", {}):
                return True
            time.sleep(0.01)
        return False

    def _control(self, service: str, instance: str, cmd: str, **params) -> dict:
        q = ";".join([f"cmd={cmd}"] + [f"{k}={v}" for k, v in params.items()])  # zenoh separates with ';'
        st = query_status(self.session, f"{status_key(self.robot, service, instance)}?{q}", timeout=5.0)
        if not st:
            raise StackError(f"{service}/{instance} did not answer {cmd}")
        return st[0]

    def _event(self, name: str, text: str, say: bool = True, **data) -> None:
        with self._ev_lock:  # the supervisor's thread and a swap's put events too
            ev = header(self._ev_seq, 0.0, -1, -1, LAUNCHER_SOURCE)
            ev.update({"event": name, "text": text, "data": data})
            self._ev_seq += 1
            self.session.put(key(self.robot, "events"), encode(key(self.robot, "events"), ev))
        if say and not self.quiet:
            print(f"[{name}] {text}", file=sys.stderr)

    def pending_results(self) -> list[dict]:
        """The episode_end data still queued: after a run cut short and stopped, the episodes
        that ended after the caller stopped following events."""
        out = []
        while (ev := self.next_event(0.0)) is not None:
            if ev["event"] == "episode_end":
                out.append(ev["data"])
        return out

    def next_event(self, timeout: float = 1.0) -> dict | None:
        try:
            return self.events.get(timeout=timeout)
        except queue.Empty:
            return None

    def check_processes(self) -> None:
        """Raise StackError naming the service that ended and cannot come back (the supervisor
        restarts the others)."""
        if self.supervisor is not None and self.supervisor.failure:
            raise StackError(self.supervisor.failure)

    def run_episodes(self, on_episode=None, timeout: float | None = None, expect: int | None = None) -> list[dict]:
        """Follow events until run_end; returns the episode_end data, in order. The run's
        episodes are all there or it raises: as many episode_end events as run_end counts
        (an episode_end lost on the way would otherwise shorten every comparison made with
        the list), and, given `expect`, as many as were asked for."""
        results = []
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            ev = self.next_event(0.5)
            self.check_processes()
            if t_end is not None and time.monotonic() > t_end:
                raise StackError(f"run did not finish within {timeout:g} s ({len(results)} episode(s) ended)")
            if ev is None:
                continue
            if ev["event"] == "episode_end":
                results.append(ev["data"])
                if on_episode:
                    on_episode(ev["data"])
            elif ev["event"] in ("cmd_timeout", "fault", "hold", "resume") and not self.quiet:
                print(f"[{ev['event']}] {ev['text']}", file=sys.stderr)
            elif ev["event"] == "run_end":
                ended = ev["data"]["episodes"]
                if len(results) < ended:
                    results = self._fill_from_simulator(results, ended, on_episode)
                if len(results) != ended or (expect is not None and ended != expect):
                    raise StackError(f"run_end counts {ended} episode(s), {len(results)} episode_end event(s) came"
                                     + (f", {expect} were asked for" if expect is not None else "")
                                     + f" (episodes {[r['episode'] for r in results]})")
                return results

    def _fill_from_simulator(self, results: list[dict], ended: int, on_episode=None) -> list[dict]:
        """The episodes whose episode_end never came (published while the router was out of
        reach: restarting, a link cut), from the active simulator's @status, which keeps every
        episode's; the events that came stay as they came. Each found is said."""
        from bus_schema import event_data_problem
        inst = self.active.get("simulator", "simulator")
        got = {r["episode"] for r in results}
        kept = []
        try:
            for st in query_status(self.session, status_key(self.robot, "simulator", inst), timeout=2.0):
                kept = (st.get("config") or {}).get("results") or []
        except Exception:  # noqa: BLE001 - no session, no answer: the count stays short, and is said
            return results
        found = [d for d in kept if isinstance(d, dict) and d.get("episode") not in got and d.get("episode", ended) < ended
                 and event_data_problem("episode_end", d) is None]
        for d in sorted(found, key=lambda d: d["episode"]):
            got.add(d["episode"])
            if not self.quiet:
                print(f"[launcher] episode {d['episode']}'s episode_end did not come; taken from the simulator's "
                      "@status", file=sys.stderr)
            if on_episode:
                on_episode(d)
        return sorted(results + found, key=lambda d: d["episode"])

    def status(self) -> list[dict]:
        return query_status(self.session, status_pattern(self.robot))

    # ---- stop -------------------------------------------------------------------------
    def _terminate(self, procs: list[Proc], timeout: float = 10.0) -> None:
        for p in procs:
            if p.popen.poll() is None:
                p.popen.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait(5)

    @staticmethod
    def _last_sent(sts: list[dict]) -> dict[str, int]:
        """"key|sender" -> the seq of the sender's last sample on that key."""
        return {f"{k}|{st.get('source')}": n - 1 for st in sts for k, n in st.get("next_seq", {}).items()}

    def drain(self, timeout: float = 5.0, poll: float = 0.02, stopped: dict | None = None) -> bool:
        """Wait until every live service has handled every sample the others published.

        Quiet means: no service is in the middle of a sample (received == handled, per key);
        each has handled the last sample of every live sender it hears (the seq it saw last
        is the sender's last, per key and sender: exact for services swapped in late too);
        and nothing was published between two snapshots. Returns False, with
        ``drain_report`` saying who lags, if the stack was not quiet within ``timeout``.
        ``stopped``: the last seqs of senders stopped just before (``_last_sent`` of their
        status), whose last samples may still be in flight.
        """
        t_end = time.monotonic() + timeout
        last = None
        while True:
            sts = self.status()
            last_sent = {**(stopped or {}), **self._last_sent(sts)}
            behind = [(st.get("instance"), k, "in progress") for st in sts for k, r in st.get("received", {}).items()
                      if st.get("handled", {}).get(k, 0) < r]
            behind += [(st.get("instance"), ks, f"seq {seq} of {last_sent[ks]}") for st in sts
                       for ks, seq in st.get("seen_seq", {}).items() if ks in last_sent and seq < last_sent[ks]]
            if not behind and last_sent == last:
                return True
            if time.monotonic() >= t_end:
                moving = sorted(ks for ks in last_sent if last is not None and last_sent[ks] != last.get(ks))
                self.drain_report = {"behind": behind, "still_publishing": moving}
                return False
            last = last_sent
            time.sleep(poll)

    def stop(self) -> dict:
        """Stop everything; returns {'mcap': path or None, 'rrd': path or None, 'recording_faults': []}.

        Raises :class:`RecordingIncomplete` (a StackError), once everything is stopped, if a
        recording stopped short: a run whose recording is incomplete has failed.

        The simulator (the only service that acts on its own) stops first; then the stack
        drains, so the decision on the last frame is made and recorded before the rest stop.
        """
        out = {"mcap": None, "rrd": None}
        if self.session is None:
            return out
        if self.supervisor is not None:
            self.supervisor.stop()  # what stops now is not restarted
        recorders = [p for p in self.procs.values() if p.name == "recorder"]
        sources = [p for p in self.procs.values() if p.name == "simulator"]
        others = [p for p in self.procs.values() if p.name not in ("recorder", "simulator")]
        names = {p.instance for p in sources}
        stopped = self._last_sent([st for st in self.status() if st.get("instance") in names])
        self._terminate(sources)
        if self.interrupted:
            # Once the simulator's run_end has come through this router, every subscriber
            # (the recorder) hears this event after it: the run's last word.
            self._run_ended.wait(2.0 if sources else 0.0)
            self.interrupted = self.interrupted.replace("{episodes}", str(self._last_episode_end + 1))
            # Not echoed: the caller's table says it, once (issue 22: it was printed twice).
            self._event("run_interrupted", self.interrupted, say=False, episodes=self._last_episode_end + 1)
        if not self.drain(stopped=stopped):
            print(f"[launcher] stack {self.robot} did not drain within 5 s; stopping anyway "
                  f"({self.drain_report})", file=sys.stderr)
        published = {}
        for st in self.status():
            if st.get("service") != "recorder":
                for k, n in st.get("published", {}).items():
                    published[k] = published.get(k, 0) + n
        ev_key = key(self.robot, "events")  # and the launcher's own events (swaps, the interruption)
        published[ev_key] = published.get(ev_key, 0) + self._ev_seq
        self._terminate(others)
        incomplete = []
        if recorders:
            # The recorder goes last, once it holds what the others published before they
            # stopped. (Stopping it right after them, relying on the drain alone, once left
            # an MCAP file without its footer on a fresh-clone CI run: the recorder did not
            # exit within 10 s of its SIGTERM and was killed.)
            t_end = time.monotonic() + 10.0
            rec = []
            while time.monotonic() < t_end:
                rec = [s for s in self.status() if s.get("service") == "recorder"]
                got = rec[0].get("received", {}) if rec else {}
                if not rec or all(got.get(k, 0) >= n for k, n in published.items()):
                    break
                time.sleep(0.05)
            self._terminate(recorders)
            mc = self.run_dir / f"{self.robot}.mcap"
            out["mcap"] = str(mc) if mc.exists() else None
            incomplete = self._recording_faults(recorders, rec)
        out["recording_faults"] = incomplete
        self._say_late_events()
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
        self.session = None
        if self.rerun == "save":
            out["rrd"] = merge_rrd(self.run_dir / "rrd", self.run_dir / f"{self.robot}.rrd")
        if incomplete:
            raise RecordingIncomplete("; ".join(incomplete) + f". The run failed (logs: {self.run_dir}/logs)", out)
        return out

    def _say_late_events(self) -> None:
        """Faults that came after the run's events were followed (the recorder writes behind the
        simulator, so a full disk can come after run_end): said all the same, before the session
        closes. The rest stays queued, in order: a run cut short takes its last episode_end
        events from there (pending_results)."""
        kept = []
        while (ev := self.next_event(0.0)) is not None:
            if ev["event"] in ("cmd_timeout", "fault"):
                if not self.quiet:
                    print(f"[{ev['event']}] {ev['text']}", file=sys.stderr)
            else:
                kept.append(ev)
        for ev in kept:
            self.events.put(ev)

    @staticmethod
    def _recording_faults(recorders: list[Proc], sts: list[dict]) -> list[str]:
        """What went wrong with each recording, from the recorder's last status and how it exited."""
        by = {st.get("instance"): st for st in sts}
        faults = []
        for p in recorders:
            st = by.get(p.instance, {})
            rec = st.get("config", {}).get("recording") or {}
            path = rec.get("path") or st.get("config", {}).get("out") or "the recording"
            rc = p.popen.returncode
            if rec.get("fault"):
                faults.append(f"recording {path} is incomplete: {rec['fault']}")
            elif rc != 0:
                faults.append(f"recording {path} is incomplete: the recorder {p.instance} exited with code {rc} "
                              "before it finished the file (it has no summary; read_messages reads it up to its "
                              "last whole record)")
        return faults
