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

This module runs the sections in order; what they measure is in bench/hops.py (1-3) and
bench/stacks.py (4-6), the page is written by bench/report.py from the results alone, and
bench/harness.py holds what they share.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

from bench.harness import BenchConfig, cpu_ticks, Ctx, DOCS, log, machine, make_templates, note_load, Procs, sleep_jitter
from bench.hops import bench_dora, bench_zenoh, open_router, WORKERS
from bench.report import analyse, summary_lines, write_report
from bench.stacks import bench_hooks, bench_inprocess, bench_stack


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
