"""The chaos run's checks and its report (robograft/chaos.py runs it): every round's recording read
back, the episodes, ticks and segments checked, the faults' recovery times summed up."""
from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

# (robot, mode, the sim host's services): the two bodies, one in each mode.
STACKS = (("pioneer", "lockstep"), ("nao", "realtime"))


def percentile(xs: list[float], q: float) -> float | None:
    """The q-th percentile (nearest rank) of xs; None when empty."""
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, math.ceil(q / 100.0 * len(s)) - 1))]


def read_segments(run_dir: Path, robot: str):
    """(segment reports, every message (key, dict) of the run in segment order)."""
    from services.recorder import read_messages, segments
    segs, msgs = [], []
    for seg in segments(run_dir / f"{robot}.mcap"):
        try:
            got = list(read_messages(seg, frames=False))
            segs.append({"file": seg.name, "messages": len(got), "readable": True})
            msgs += [(k, d) for k, d, _ in got]
        except Exception as e:  # noqa: BLE001 - an unreadable segment is what this check is for
            segs.append({"file": seg.name, "messages": 0, "readable": False, "error": f"{type(e).__name__}: {e}"})
    return segs, msgs


def tick_problems(msgs, robot: str) -> list[str]:
    """Lockstep: per episode, the poses' ticks (the run's tick count, on from the episode
    before) run from its first to its last with none missing, and none twice: a tick whose
    poses differ was simulated twice. A frame re-sent while the tick is held carries the same
    pose again, and is one tick."""
    from bus_schema import key
    pose = key(robot, "pose")
    per: dict[int, dict[int, set]] = {}
    for k, d in msgs:
        if k == pose and isinstance(d.get("tick"), int):
            per.setdefault(d["episode"], {}).setdefault(d["tick"], set()).add((d.get("x"), d.get("y")))
    out = []
    for ep, ticks in sorted(per.items()):
        lost = sorted(set(range(min(ticks), max(ticks) + 1)) - set(ticks))
        doubled = sorted(t for t, poses in ticks.items() if len(poses) > 1)
        if lost:
            out.append(f"episode {ep}: {len(lost)} tick(s) missing, from {lost[0]}")
        if doubled:
            out.append(f"episode {ep}: {len(doubled)} tick(s) twice, from {doubled[0]}")
    return out


def report(ch, t0: float, ended: float) -> dict:
    """The run's report; `ch` is the finished robograft.chaos.Chaos (its rounds, faults, monitor)."""
    mon = ch.mon
    rounds_out, episodes_missing, episodes_stated, tick_bad, segs_bad, held, stale = [], [], [], [], [], {}, {}
    windows = []  # (robot, start, end) of every episode the monitor saw
    with mon.lock:
        evs = list(mon.events)
    for rd in ch.rounds:
        segs, msgs = read_segments(rd.run_dir, rd.robot)
        starts = {(d["data"]["scenario"], d["data"]["index"]) for k, d in msgs
                  if k.endswith("/events") and d.get("event") == "episode_start" and isinstance(d.get("data"), dict)}
        starts |= {(e["data"]["scenario"], e["data"]["index"]) for e in evs
                   if e.get("r") == rd.robot and e.get("e") == "episode_start" and rd.started_t <= e["t"]
                   and (rd.ended_t is None or e["t"] <= rd.ended_t) and isinstance(e.get("data"), dict)}
        tabled = {(s, i) for s, i, _ in rd.results}
        missing = sorted(starts - tabled)
        if missing and not rd.error:
            episodes_missing += [f"{rd.robot} round {rd.k}: {s} #{i}" for s, i in missing]
        elif missing:  # accounted for: the part said why the run ended (its round is a failed one)
            episodes_stated += [f"{rd.robot} round {rd.k}: {s} #{i} ({rd.error[:200]})" for s, i in missing]
        mode = dict(STACKS)[rd.robot]
        if mode == "lockstep":
            tick_bad += [f"{rd.robot} round {rd.k}: {p}" for p in tick_problems(msgs, rd.robot)]
        segs_bad += [f"{rd.robot} round {rd.k}: {s['file']}: {s.get('error')}" for s in segs if not s["readable"]]
        for k, d in msgs:
            if k.endswith("/events") and d.get("event") == "run_end" and isinstance(d.get("data"), dict):
                held[rd.robot] = held.get(rd.robot, 0) + int(d["data"].get("held_ticks", 0) or 0)
                stale[rd.robot] = stale.get(rd.robot, 0) + int(d["data"].get("stale_stops", 0) or 0)
        rounds_out.append({"robot": rd.robot, "mode": mode, "round": rd.k, "episodes": len(rd.results),
                           "outcomes": {o: sum(1 for *_, x in rd.results if x == o) for o in
                                        sorted({x for *_, x in rd.results})},
                           "exit": rd.rc, "error": rd.error, "ended_on_its_own": not rd.killed,
                           "segments": segs})
    open_ep: dict[tuple, float] = {}
    for e in evs:
        if e.get("e") == "episode_start":
            open_ep[(e["r"], e.get("ep"))] = e["t"]
        elif e.get("e") == "episode_end" and (e["r"], e.get("ep")) in open_ep:
            windows.append((e["r"], open_ep.pop((e["r"], e.get("ep"))), e["t"]))
    windows += [(r, t, ended) for (r, _), t in open_ep.items()]
    fault_windows = [(f.injected_t, f.recovered_t or f.ended_t or f.injected_t) for f in ch.faults
                     if f.injected_t is not None and f.kind != "hostile"]
    affected = sum(1 for _, a, b in windows if any(a <= fe and fs <= b for fs, fe in fault_windows))
    leftover_ns = {h: p for h, p in ch.hosts.pids().items() if p} if ch.hosts is not None else {}
    leftover = ch.teardown()
    rec = [f.recovery_s for f in ch.faults if f.survived and f.recovery_s is not None and f.kind != "hostile"]
    by_kind = {}
    for f in ch.faults:
        k = by_kind.setdefault(f.kind, {"injected": 0, "survived": 0, "recovery_s": []})
        k["injected"] += 1
        k["survived"] += bool(f.survived)
        if f.survived and f.recovery_s is not None:
            k["recovery_s"].append(f.recovery_s)
    for k in by_kind.values():
        xs = k.pop("recovery_s")
        k.update(p50_s=percentile(xs, 50), p99_s=percentile(xs, 99), max_s=max(xs) if xs else None)
    not_survived = [f"fault {f.n} ({f.kind}, {f.target or '-'}, at {f.at_s:.0f} s): {f.why}"
                    for f in ch.faults if not f.survived]
    checks = {
        "episodes_unaccounted": episodes_missing,
        "lockstep_ticks_lost_or_doubled": tick_bad,
        "segments_unreadable": segs_bad,
        "processes_left": ([f"{h}: pids {p}" for h, p in leftover_ns.items()]
                           + ([f"pids {', '.join(leftover)} named this run"] if leftover else [])),
        "rounds_not_ending_on_their_own": [f"{r['robot']} round {r['round']}" for r in rounds_out
                                           if not r["ended_on_its_own"]],
        "rounds_failed": [f"{r['robot']} round {r['round']}: {r['error']}" for r in rounds_out if r["error"]],
    }
    ok = not not_survived and not any(checks.values())
    return {"seed": ch.args.seed, "minutes": ch.minutes, "interval_s": list(ch.interval), "kinds": list(ch.kinds),
            "wall_s": round(ended - t0, 1), "stacks": [{"robot": r, "mode": m} for r, m in STACKS],
            "scenarios": ch.args.scenarios, "rounds": rounds_out,
            "episodes": sum(r["episodes"] for r in rounds_out), "episodes_affected": affected,
            "episodes_with_a_stated_fault": episodes_stated,
            "faults_injected": len(ch.faults), "faults_survived": sum(1 for f in ch.faults if f.survived),
            "recovery_s": {"n": len(rec), "p50": percentile(rec, 50), "p99": percentile(rec, 99),
                           "max": max(rec) if rec else None},
            "by_kind": by_kind, "realtime_held_ticks": {r: held.get(r, 0) for r, m in STACKS if m == "realtime"},
            "realtime_stale_stops": {r: stale.get(r, 0) for r, m in STACKS if m == "realtime"},
            "not_survived": not_survived, "checks": checks, "ok": ok,
            "faults": [asdict(f) for f in ch.faults], "work_dir": str(ch.root)}


def _s(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def format_report(r: dict) -> str:
    lines = [f"chaos: {r['minutes']:g} min (seed {r['seed']}, a fault every {r['interval_s'][0]:g}-"
             f"{r['interval_s'][1]:g} s), {r['wall_s']:.0f} s wall; "
             + ", ".join(f"{s['robot']} {s['mode']}" for s in r["stacks"]) + f" on {r['scenarios']}",
             f"episodes {r['episodes']} in {len(r['rounds'])} round(s), {r['episodes_affected']} overlapped a fault; "
             f"realtime held ticks {r['realtime_held_ticks']}, stale stops {r['realtime_stale_stops']}",
             f"faults injected {r['faults_injected']}, survived {r['faults_survived']}; time to recover "
             f"p50 {_s(r['recovery_s']['p50'])} s, p99 {_s(r['recovery_s']['p99'])} s, max {_s(r['recovery_s']['max'])} s"
             f" (n={r['recovery_s']['n']})", "",
             f"{'kind':<9}{'injected':>9}{'survived':>9}{'p50 s':>8}{'p99 s':>8}{'max s':>8}"]
    for k, v in sorted(r["by_kind"].items()):
        lines.append(f"{k:<9}{v['injected']:>9}{v['survived']:>9}{_s(v['p50_s']):>8}{_s(v['p99_s']):>8}"
                     f"{_s(v['max_s']):>8}")
    lines.append("")
    if r["episodes_with_a_stated_fault"]:
        lines.append(f"episodes ended by a stated fault: {len(r['episodes_with_a_stated_fault'])}  "
                     f"({'; '.join(r['episodes_with_a_stated_fault'][:2])})")
    for name, bad in r["checks"].items():
        lines.append(f"{name.replace('_', ' ')}: {len(bad)}" + (f"  ({'; '.join(bad[:3])})" if bad else ""))
    for n in r["not_survived"]:
        lines.append(f"NOT SURVIVED: {n}")
    lines.append("every fault survived, nothing lost" if r["ok"] else "FAILED: see above")
    return "\n".join(lines)
