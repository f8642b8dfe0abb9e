"""Adapter inference per step, and the live swap of the adapter service: command -> new active.

  from bench.swap import bench_swap; bench_swap()
  python -m bench.swap

inference  the adapter core's `step` on a Nao observation (the service's whole per-sample
           work besides decode/encode), for the geometric adapter and for a learned
           full-observation model (models/adapter-best if it exists, else a random net of
           the same shape: the cost does not depend on the weights); target <= 50 us.
swap       a Nao stack in realtime mode (10 ticks/s) with the geometric adapter; each swap
           is asked for the way `robograft swap adapter --model M` does (a query to the
           launcher's rg/nao/@ctl/swap), alternating a learned model and the geometric
           adapter. Measured: from the query to the first adapted observation published by
           the new instance (what a controller sees), and the launcher's own figures
           (spawn -> ready, spawn -> active). Target < 2 s. A new instance is a new Python
           process: interpreter, zenoh session and the model; the model's weights are read
           by learning.ptfile without importing torch (which alone took ~1.4 s here).
"""
from __future__ import annotations

import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.stats import summary_us
from bus_schema import ctl_key, key


def _obs(rng) -> dict:
    o = {}
    for obj in ("target", "obstacle"):
        o[obj] = {"x": float(rng.uniform(-1, 1)), "y": float(rng.uniform(-1, 1)), "size": float(rng.uniform(0, 0.3)),
                  "yaw": float(rng.uniform(-0.9, 0.9)), "pitch": float(rng.uniform(-0.5, 0.4)),
                  "time": 0.0, "visible": 1}
    return {"kind": "nao", **o}


def _model(tmp: Path) -> str:
    best = Path("models/adapter-best")
    if best.with_suffix(".json").exists() and best.with_suffix(".pt").exists():
        return str(best)
    from learning.data import Normalization
    from learning.policy import make_policy, save_policy
    from services.adapter import adapter_input_fields, adapter_output_fields
    fin = adapter_input_fields("target") + adapter_input_fields("obstacle")
    fout = adapter_output_fields("target") + adapter_output_fields("obstacle")
    rng = np.random.default_rng(0)
    h = 15
    state = {"hidden.weight": rng.normal(0, 0.3, (h, len(fin))).astype(np.float32), "hidden.bias": np.zeros(h, np.float32),
             "out.weight": rng.normal(0, 0.3, (len(fout), h)).astype(np.float32), "out.bias": np.zeros(len(fout), np.float32)}
    norm = Normalization(np.zeros(len(fin)), np.ones(len(fin)), np.zeros(len(fout)), np.ones(len(fout)), 1.0)
    pol = make_policy("ffnn", {"n_in": len(fin), "n_hidden": h, "n_out": len(fout)}, state, fin, fout, norm)
    save_policy(pol, tmp / "adapter-random")
    return str(tmp / "adapter-random")


def bench_inference(model: str, steps: int = 5000) -> dict:
    from services.adapter import Adapter
    rng = np.random.default_rng(1)
    obs = [_obs(rng) for _ in range(256)]
    out = {}
    for name, spec in (("geometric", "geometric"), ("learned", model)):
        core = Adapter(spec)
        for o in obs[:50]:
            core.step(o)
        us = []
        for i in range(steps):
            t = time.perf_counter_ns()
            core.step(obs[i % len(obs)])
            us.append((time.perf_counter_ns() - t) / 1e3)
        out[name] = {**summary_us(us, 1), "meets_target": float(np.percentile(us, 50)) <= 50.0}
    out["model"] = model
    return out


def bench_swaps(model: str, swaps: int = 4, tmp: Path | None = None) -> dict:
    import msgpack
    import zenoh

    from robograft.launcher import Stack
    from services.runtime import zenoh_config
    from sim import scenario as scenario_mod
    tmp = Path(tmp or tempfile.mkdtemp(prefix="bench-swap-"))
    s = next(x for x in scenario_mod.load("approach") if x.name == "approach-5").to_dict()
    s["timeout_s"] = 600.0
    scen = tmp / "scen.json"
    scen.write_text(json.dumps({"scenarios": [s]}))
    from robograft.launcher import free_port
    port = free_port()
    st = Stack("nao", endpoint=f"tcp/127.0.0.1:{port}", rerun="off", run_dir=tmp / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "realtime", "behaviour": "approach",
                       "policy": "defined"})
    first_from: dict[str, float] = {}
    cond = threading.Condition()

    def on_adapted(sample):
        src = msgpack.unpackb(sample.payload.to_bytes())["source"]
        with cond:
            if src not in first_from:
                first_from[src] = time.monotonic()
                cond.notify_all()

    rows = []
    try:
        st.start()
        client = zenoh.open(zenoh_config("client", connect=[st.endpoint]))
        sub = client.declare_subscriber(key("nao", "obs_as", "pioneer"), on_adapted)
        with cond:
            cond.wait_for(lambda: first_from, 30)
        for k in range(swaps):
            spec = model if k % 2 == 0 else "geometric"
            req = {"service": "adapter", "model": spec, "args": [], "timeout": 30.0}
            t0 = time.monotonic()
            replies = list(client.get(ctl_key("nao", "swap"), payload=msgpack.packb(req), timeout=45))
            t_reply = time.monotonic()
            res = msgpack.unpackb(replies[0].ok.payload.to_bytes(), raw=False)
            if not res.get("ok"):
                rows.append({"model": spec, "error": res.get("error")})
                continue
            src = f"adapter/{res['new']}"
            with cond:
                cond.wait_for(lambda: src in first_from, 10)
            t_first = first_from.get(src)
            rows.append({"model": spec, "command_to_first_output_s": None if t_first is None else round(t_first - t0, 3),
                         "command_to_reply_s": round(t_reply - t0, 3), "spawn_to_ready_s": round(res["ready_s"], 3),
                         "spawn_to_active_s": round(res["swap_s"], 3), "from_tick": res["from_tick"]})
        sub.undeclare()
        client.close()
    finally:
        st.stop()
    ok = [r for r in rows if r.get("command_to_first_output_s") is not None]
    worst = max((r["command_to_first_output_s"] for r in ok), default=None)
    learned = [r["command_to_first_output_s"] for r in ok if r["model"] != "geometric"]
    return {"swaps": rows, "worst_command_to_first_output_s": worst,
            "learned_mean_s": round(float(np.mean(learned)), 3) if learned else None,
            "geometric_mean_s": round(float(np.mean([r["command_to_first_output_s"] for r in ok
                                                     if r["model"] == "geometric"])), 3) if len(ok) > len(learned) else None,
            "target_s": 2.0, "meets_target": worst is not None and worst < 2.0 and len(ok) == len(rows)}


def bench_swap(steps: int = 5000, swaps: int = 4) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-swap-") as d:
        model = _model(Path(d))
        inf = bench_inference(model, steps)
        sw = bench_swaps(model, swaps, Path(d))
    return {"name": "adapter_swap", "inference": inf, "swap": sw,
            "us_per_step_learned": inf["learned"]["p50_us"], "us_per_step_geometric": inf["geometric"]["p50_us"],
            "swap_s": sw["worst_command_to_first_output_s"],
            "meets_target": inf["learned"]["meets_target"] and inf["geometric"]["meets_target"] and sw["meets_target"]}


if __name__ == "__main__":
    print(json.dumps(bench_swap(), indent=1))
