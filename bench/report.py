"""The report of `make bench`: the analysis of the figures (verdicts against the targets) and
docs/benchmarks.md written from the results alone, so a results file re-renders the same page."""
from __future__ import annotations

import json
from pathlib import Path

from bench.harness import (
    BUS_TICKS_TARGET, Ctx, DORA_FRAME_REF_US, fmt_us, INPROC_TICKS_TARGET, PAYLOADS, PEER_LISTEN, ROOT,
    SERVICE_RATIO_TARGET, verdict)
from bench.stats import stats_us

from bench.hops import NO_BATCH, NO_SHM
from bench.stacks import HOOKS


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
        w(f"**The machine was not quiet: up to {busy:.2f} of its {m['cores']} cores were busy with other processes "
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
    w(f"- The machine has {m['cores']} cores: sender, receiver, relays and router share them, as the services of a stack "
      "do.")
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
