"""Sections 1-3 of `make bench`: the raw zenoh hop and its alternatives, a robograft service's
hop, the codec's costs, and dora-rs's node hop; each with the worker processes it starts
(`python -m bench worker ROLE SPEC_JSON`)."""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack

from bench.harness import (
    BENCH_VENV, BenchError, Ctx, DORA_NODE, DORA_PACKAGES, fmt_us, log, _median_us, note_load, PAYLOADS,
    PEER_LISTEN, Procs, tail, wait_exit, wait_ready)
from bench.stats import stats_us
from bus_schema import key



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
