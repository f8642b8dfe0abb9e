"""Sections 4-6 of `make bench`: the Pioneer stack over the bus in realtime and in lockstep,
the in-process pipeline's ticks/s and where a tick goes, and the hooks (bench.nao, bench.policy,
...) each returning a dict."""
from __future__ import annotations

import importlib.util
import json
import os
import time

import numpy as np

from bench.harness import _median_us, BenchError, Ctx, fmt_us, log, note_load, Observer, ROOT, sim_counters


# ---- the Pioneer stack ------------------------------------------------------------------------
def _stack(ctx: Ctx, mode: str, session_mode: str, episodes: int, tag: str):
    from robograft.launcher import Stack, free_endpoint
    run_dir = ctx.tmp / f"stack-{tag}-{len(list(ctx.tmp.glob('stack-*')))}"
    return Stack("pioneer", endpoint=free_endpoint(), rerun="off", run_dir=run_dir, quiet=True,
                 params={"scenarios": "approach", "episodes": episodes, "mode": mode, "behaviour": "combined",
                         "policy": "defined"}, session_mode=session_mode)


def stack_realtime(ctx: Ctx, session_mode: str = "client") -> dict:
    """Frame-to-command latency: camera tick k arriving here -> cmd tick k arriving here."""
    st = _stack(ctx, "realtime", session_mode, 1, f"realtime-{session_mode}")
    obs = Observer(st.endpoint, session_mode)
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
           "wall_s": time.monotonic() - t0, "sim_counters": sim_counters(status), "segments": obs.segments(False)}
    log(f"  realtime ({session_mode}) frame->cmd {fmt_us(res['lat'])} µs; {res['frames']} frames, "
        f"{len(episodes)} episodes")
    return res


def stack_lockstep(ctx: Ctx, session_mode: str = "client") -> dict:
    st = _stack(ctx, "lockstep", session_mode, ctx.cfg.lockstep_episodes, f"lockstep-{session_mode}")
    obs = Observer(st.endpoint, session_mode)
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
    """Ticks/s of the in-process pipeline, where the tick goes, and what every core of the machine gives."""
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
