"""Bytes a run leaves on disk, per episode: the MCAP and the merged .rrd of both robots.

  from bench.recording import bench_recording; bench_recording()
  python -m bench.recording [--record all,no-camera] [--scenarios N]

Runs the demo's stacks over the bus in lockstep with `--rerun save` — the Pioneer on the
combined set, the Nao on the approach set, one seeded episode per scenario — for each
`--record` choice, and reports each file's bytes, per episode and per tick, and what else
was left in the run directory (the per-service .rrd files before they were merged and
removed). Target: the `all` recording of an episode (MCAP + .rrd) 10x smaller than the raw
frames made it before (docs/benchmarks.md has both).
"""
from __future__ import annotations

import argparse
import inspect
import json
import tempfile
from pathlib import Path

# Bytes per episode (MCAP + .rrd) of the same runs before the frames were compressed
# (commit c641a30, measured with this hook on this machine): the 10x target is against these.
BEFORE = {"pioneer": {"mcap": 12_311_733, "rrd": 12_508_901, "left_over": 12_509_760},
          "nao": {"mcap": 25_225_971, "rrd": 25_933_134, "left_over": 25_925_318}}
TARGET_RATIO = 10.0

RUNS = {"pioneer": ("pioneer", "combined", {"behaviour": "combined"}),
        "nao": ("nao", "approach", {"behaviour": "approach"})}


def _dir_bytes(d: Path) -> int:
    return sum(p.stat().st_size for p in d.rglob("*") if p.is_file()) if d.exists() else 0


def measure(robot: str, record: str, tmp: Path, scenarios: int | None = None) -> dict:
    from robograft.launcher import Stack, free_endpoint
    from sim import scenario as scenario_mod
    stack, scen, params = RUNS[robot]
    if scenarios is not None:  # the first N scenarios of the set, for a quick run
        from sim.scenario import SCENARIO_DIR
        spec = json.loads((SCENARIO_DIR / f"{scen}.json").read_text())
        spec["scenarios"] = spec["scenarios"][:scenarios]
        scen = str(tmp / f"{robot}-{scen}.json")
        Path(scen).write_text(json.dumps(spec))
    n_eps = len(scenario_mod.load(scen))
    run_dir = tmp / f"{robot}-{record}"
    kw = {"record": record} if "record" in inspect.signature(Stack).parameters else {}
    if not kw and record != "all":
        return {"error": "this version of the launcher has no record choice"}
    st = Stack(stack, endpoint=free_endpoint(), rerun="save", run_dir=run_dir, quiet=True,
               params={"scenarios": scen, "episodes": 1, "mode": "lockstep", "policy": "defined", **params}, **kw)
    try:
        st.start()
        results = st.run_episodes(timeout=600)
    finally:
        paths = st.stop()
    ticks = sum(r["ticks"] for r in results)
    out = {"episodes": len(results), "ticks": ticks, "outcomes": sorted({r["outcome"] for r in results})}
    assert len(results) == n_eps, f"{robot}: {len(results)} of {n_eps} episodes ran"
    for kind in ("mcap", "rrd"):
        p = paths.get(kind)
        b = Path(p).stat().st_size if p else 0
        out[kind] = {"bytes": b, "per_episode": round(b / len(results)), "per_tick": round(b / max(1, ticks))}
    kept = {paths.get("mcap"), paths.get("rrd")}
    out["other_bytes"] = sum(p.stat().st_size for p in run_dir.rglob("*")
                             if p.is_file() and str(p) not in kept and p.parent.name != "logs")
    out["run_dir_bytes"] = _dir_bytes(run_dir)
    return out


def bench_recording(records=("all", "no-camera"), scenarios: int | None = None) -> dict:
    res = {"before_per_episode": BEFORE, "target_ratio": TARGET_RATIO}
    with tempfile.TemporaryDirectory(prefix="rg-bench-rec-") as tmp:
        for robot in RUNS:
            for record in records:
                res[f"{robot}/{record}"] = m = measure(robot, record, Path(tmp), scenarios)
                if record == "all" and "mcap" in m:
                    b = BEFORE[robot]
                    now = m["mcap"]["per_episode"] + m["rrd"]["per_episode"]
                    ratio = (b["mcap"] + b["rrd"]) / max(1, now)
                    m["ratio_to_before"] = round(ratio, 1)
                    m["verdict"] = "PASS" if ratio >= TARGET_RATIO else "MISS"
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.recording", description=__doc__.split("\n")[0])
    p.add_argument("--record", default="all,no-camera", help="record choices to measure (default all,no-camera)")
    p.add_argument("--scenarios", type=int, default=None, help="only the first N scenarios of each set")
    a = p.parse_args(argv)
    print(json.dumps(bench_recording(tuple(a.record.split(",")), a.scenarios), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
