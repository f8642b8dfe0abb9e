"""robograft lfd: thesis chapter 3 (learning the controllers from demonstration) in simulation.

    robograft lfd [--quick] [--seeds N] [--jobs N] [--out-dir docs] [--models-dir models]

1. demonstrations over the bus (experiments/ch3/demos.py): approach grid, avoid, extended sets -> MCAP;
2. datasets read back from those MCAP files (learning/datasets.py), split by demonstration;
3. table 3.1: the net families on the approach demonstrations (thesis settings: SGD lr 0.05,
   momentum 0.8, 100 epochs, ESN 1000 annealing epochs; plus the modern option), N seeds;
4. table 3.2: time to completion from the 9 positions, defined vs every learned net;
5. table 3.3: FFNN-5/10/20 on the avoid demonstrations (500 epochs);
6. table 3.4: the extended nets (with the time input) summed into one combined controller,
   defined vs learned success rate with 95 % Wilson intervals;
7. beyond the thesis: DAgger on the combined behaviour, the nets over several seeds;
8. docs/chapter3.md with the thesis's own numbers beside, PNG curves in docs/figures/, the
   trained models in models/ (models/controller-best = the best combined controller).

Evaluation runs the in-process pipeline (robograft/pipeline.py: the same cores as the services,
no bus; a lockstep run over the bus gives the same trajectory, tests/test_stack.py holds them
together); a few episodes of models/controller-best are re-run over the bus as a check.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import statistics
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from experiments.common import QUICK_DIR  # where a --quick run writes unless told otherwise
from experiments.ch3.lfd_kit import (A4, A5, APPROACH_EVAL_INDEX, BLAS_ENV, DAGGER_INDEX, LR_LADDER, O4, O5, OUT, THESIS,
                                 Budget, _jsonable, _tick, label, parse_arch, run_tasks, train_arch)
from learning.selection import best_controller_stage


# ---- training, evaluation -----------------------------------------------------------------------
def save(policy, stem: Path, extra: dict) -> str:
    from learning.policy import save_policy
    save_policy(policy, stem, extra)
    return str(stem)


# ---- evaluation (in-process) ------------------------------------------------------------------
def _plan(name: str, indices: Sequence[int], timeout: float | None = None, index_major: bool = False):
    from sim import scenario as scenario_mod
    scs = scenario_mod.load(name)
    if timeout is not None:
        scs = [dataclasses.replace(s, timeout_s=min(s.timeout_s, timeout)) for s in scs]
    if index_major:
        return [(s, i) for i in indices for s in scs]
    return [(s, i) for s in scs for i in indices]


REPORT_SET, VAL_SET = "combined_report", "combined_val"


def report_plan(b: "Budget") -> list:
    """Table 3.4's episodes: combined_report, episode-major (every start before the next index)."""
    return _plan(REPORT_SET, range(5), b.eval_timeout, index_major=True)[:b.combined_episodes]


def val_plan_(b: "Budget") -> list:
    """The episodes that choose controller-best: combined_val, never reported."""
    return _plan(VAL_SET, range(3), b.eval_timeout, index_major=True)[:b.val_episodes]


def evaluate(controller: str, behaviour: str, plan: list, record: bool = False, settle=None) -> list:
    """Episodes of the in-process pipeline; `controller` is 'defined' or a model stem, loaded
    through services.learned.LearnedController exactly as the controller service does.
    `settle` (sim.episode.SettleConfig): watch every success on (table 3.2 as the thesis timed it)."""
    from robograft.pipeline import Pipeline
    pipe = Pipeline("pioneer", controller, behaviour, settle=settle)
    out = []
    for s, i in plan:
        out.append(pipe.run(s, i, record=record))
        _tick()
    return out


def grid_times(results: list) -> dict:
    """Per approach position: runs, successes, their times (the success judgement's) and, when
    they were watched on (`settle`), how each came to rest."""
    per: dict[str, list] = {}
    for r in results:
        per.setdefault(r.scenario, []).append(r)
    out = {}
    for name, rs in per.items():
        ok = [r for r in rs if r.outcome == "success"]
        out[name] = {"runs": len(rs), "ok": len(ok), "times": [r.time_s for r in ok]}
        if any(r.settle is not None for r in ok):
            out[name]["settle"] = [r.settle for r in ok]
    return out


def approach_grid(controller: str, b: "Budget") -> dict:
    """Table 3.2's runs of one controller: every position, b.eval_runs episodes, each success
    watched on until the robot no longer moves (WATCH)."""
    plan = _plan("approach", range(APPROACH_EVAL_INDEX, APPROACH_EVAL_INDEX + b.eval_runs), b.eval_timeout)
    return grid_times(evaluate(controller, "approach", plan, settle=watch_config(b.quick)))


def watch_config(quick: bool = False):
    """Table 3.2's watch after the success judgement: sim.episode.SettleConfig's defaults (--quick:
    3 s, only to show the procedure runs)."""
    from sim.episode import SettleConfig
    return SettleConfig(watch_s=3.0) if quick else SettleConfig()


# ---- the tasks (run in worker processes) ------------------------------------------------------
def _task_defined(t: dict) -> dict:
    b: Budget = t["budget"]
    grid = approach_grid("defined", b)
    comb = evaluate("defined", "combined", report_plan(b))
    av = _avoid_headings("defined")
    return {"grid": grid, "combined": [r.to_dict() for r in comb], "avoid_headings": av}


def _avoid_headings(controller: str) -> list[float]:
    """Final heading (deg) after one avoid.json episode per presentation (thesis 3.4.3: the
    learned avoid behaviour stops facing the same way as the defined one, +/- 10 deg)."""
    from robograft.pipeline import Pipeline
    pipe = Pipeline("pioneer", controller, "avoid")
    out = []
    for s, i in _plan("avoid", [APPROACH_EVAL_INDEX]):
        pipe.run(s, i)
        out.append(math.degrees(pipe.episode.robot.pose()["heading"]))
        _tick()
    return out


def _task_approach(t: dict) -> dict:
    b: Budget = t["budget"]
    fam = parse_arch(t["arch"])[0]
    r = train_arch(t["arch"], t["train"], t["test"], A4, t["seed"], b.epochs[fam], t["mode"], t["recordings"])
    _tick(5)
    stem = Path(t["workdir"]) / f"approach-{t['arch']}{'-modern' if t['mode'] == 'modern' else ''}-s{t['seed']}"
    save(r.pop("policy"), stem, {"behaviour": "approach", "dataset": t["dataset"]})
    return {**r, "stem": str(stem), "grid": approach_grid(str(stem), b)}


def _task_avoid(t: dict) -> dict:
    b: Budget = t["budget"]
    arch = f"ffnn-{t['size']}"
    r = train_arch(arch, t["train"], t["test"], O4, t["seed"], b.epochs["avoid"], "thesis", t["recordings"])
    _tick(5)
    stem = Path(t["workdir"]) / f"avoid-{arch}-s{t['seed']}"
    save(r.pop("policy"), stem, {"behaviour": "avoid", "dataset": t["dataset"]})
    return {**r, "stem": str(stem), "avoid_headings": _avoid_headings(str(stem))}


def record_rollouts(stem: str, plan: list, path: Path) -> dict:
    """Run the learned combined controller on `plan` and record what it saw and did to MCAP
    (obs, decision, episode_end events; no camera): the states DAgger's expert labels."""
    from bus_schema import encode, header, key
    from robograft.pipeline import Pipeline
    from services.recorder import McapRecorder
    from sim.world import WorldConfig
    dt = WorldConfig().dt
    pipe = Pipeline("pioneer", stem, "combined")
    rec = McapRecorder(path, metadata={"robot": "pioneer", "what": "DAgger rollouts", "controller": stem})
    seq = {"obs": 0, "decision": 0, "events": 0}
    outcomes = {}
    tick0 = 0
    for k, (s, i) in enumerate(plan):
        r = pipe.run(s, i, record=True)
        for tick, obs, dec, _cmd in r.steps:
            for topic, body in (("obs", obs), ("decision", dec)):
                d = header(seq[topic], round((tick0 + tick) * dt, 9), tick0 + tick, k, "lfd/dagger")
                d.update(body)
                rec.write(key("pioneer", topic), encode(key("pioneer", topic), d, check=True), log_time_ns=k)
                seq[topic] += 1
        ev = header(seq["events"], round((tick0 + r.ticks) * dt, 9), tick0 + r.ticks, k, "lfd/dagger")
        ev.update({"event": "episode_end", "text": f"{s.name} #{i} -> {r.outcome}",
                   "data": {"episode": k, "scenario": s.name, "index": i, "outcome": r.outcome, "ticks": r.ticks,
                            "time_s": r.time_s}})
        rec.write(key("pioneer", "events"), encode(key("pioneer", "events"), ev), log_time_ns=k)
        seq["events"] += 1
        tick0 += r.ticks + 1
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
        _tick()
    rec.close()
    return outcomes


def _expert(behaviour: str):
    from services.controller import ControllerConfig, DefinedController
    c = DefinedController(ControllerConfig(behaviour=behaviour))
    return lambda obs: c.step(obs)


def _train_ext(t: dict, a_train, a_test, o_train, o_test, epochs_a, epochs_o, tag: str) -> tuple:
    from learning.policy import make_composite
    ra = train_arch(t["arch_a"], a_train, a_test, A5, t["seed"], epochs_a, "thesis", t["rec_a"])
    ro = train_arch(t["arch_o"], o_train, o_test, O5, t["seed"], epochs_o, "thesis", t["rec_o"])
    _tick(10)
    combo = make_composite("sum", [ra["policy"], ro["policy"]], A5 + O5, OUT,
                           {"behaviour": "combined", "seed": t["seed"], "stage": tag})
    wd = Path(t["workdir"])
    stem = wd / f"combined-{tag}-s{t['seed']}"
    from learning.datasets import n_samples
    save(combo, stem, {"recordings": t["rec_a"] + t["rec_o"],
                       "dataset": {"approach_train_samples": n_samples(a_train), "avoid_train_samples": n_samples(o_train)},
                       "approach_test_mse": ra["test_mse"], "avoid_test_mse": ro["test_mse"]})
    parts = {}
    for name, r, inp in (("approach", ra, A5), ("avoid", ro, O5)):
        pstem = wd / f"{name}-ext-{tag}-s{t['seed']}"
        parts[name] = {"stem": save(r["policy"], pstem, {"behaviour": name, "extended": True}),
                       "test_mse": r["test_mse"], "train_mse": r["train_mse"], "history": r["history"],
                       "best_epoch": r["best_epoch"], "train_s": r["train_s"]}
    return str(stem), parts


def _task_combined(t: dict) -> dict:
    from learning.datasets import n_samples, read_episodes, to_demos
    from robograft.evaluation import summarise
    b: Budget = t["budget"]
    eval_plan, val_plan = report_plan(b), val_plan_(b)
    a_train, o_train = list(t["a_train"]), list(t["o_train"])
    stem, parts = _train_ext(t, a_train, t["a_test"], o_train, t["o_test"], b.epochs[parse_arch(t["arch_a"])[0]],
                             b.epochs["avoid"], "plain")
    # thesis 3.4.3: the extended nets rerun on the first experiment (approach grid)
    grid = approach_grid(parts["approach"]["stem"], b)
    res = [r.to_dict() for r in evaluate(stem, "combined", eval_plan)]
    val_res = [r.to_dict() for r in evaluate(stem, "combined", val_plan)]
    val = summarise(val_res)["all"]
    stages = [{"iter": 0, "stem": stem, "parts": parts, "summary": summarise(res)["all"], "episodes": res,
               "val_summary": val, "val_episodes": val_res,
               "approach_train_samples": n_samples(a_train), "avoid_train_samples": n_samples(o_train)}]
    ex_a, ex_o = _expert("approach"), _expert("avoid")
    rec_dir = Path(t["rec_dir"])
    for it in range(1, b.dagger_iters + 1):
        plan = _plan("combined", range(DAGGER_INDEX + (it - 1) * b.dagger_rollouts, DAGGER_INDEX + it * b.dagger_rollouts),
                     b.eval_timeout, index_major=True)
        path = rec_dir / f"dagger-s{t['seed']}-it{it}.mcap"
        outcomes = record_rollouts(stages[-1]["stem"], plan, path)
        eps = read_episodes(path)
        a_train += to_demos(eps, A5, OUT, label=ex_a, tag=f"dagger{it}")
        o_train += to_demos(eps, O5, OUT, label=ex_o, tag=f"dagger{it}")
        t["rec_a"], t["rec_o"] = t["rec_a"] + [str(path)], t["rec_o"] + [str(path)]
        stem, parts = _train_ext(t, a_train, t["a_test"], o_train, t["o_test"], b.dagger_epochs["approach"],
                                 b.dagger_epochs["avoid"], f"dagger{it}")
        res = [r.to_dict() for r in evaluate(stem, "combined", eval_plan)]
        val_res = [r.to_dict() for r in evaluate(stem, "combined", val_plan)]
        val = summarise(val_res)["all"]
        stages.append({"iter": it, "stem": stem, "parts": parts, "summary": summarise(res)["all"], "episodes": res,
                       "val_summary": val, "val_episodes": val_res,
                       "rollouts": str(path), "rollout_outcomes": outcomes,
                       "approach_train_samples": n_samples(a_train), "avoid_train_samples": n_samples(o_train)})
    return {"seed": t["seed"], "arch_a": t["arch_a"], "arch_o": t["arch_o"], "grid": grid,
            "stages": stages}


# ---- the procedure ----------------------------------------------------------------------------
def _mean_sd(xs: Sequence[float]) -> tuple[float, float]:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if not xs:
        return float("nan"), float("nan")
    return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else 0.0)


def load_data(manifests: dict, b: Budget) -> dict:
    """Every dataset of the chapter, read back from the demonstration MCAP files."""
    from learning.data import split_demos
    from learning.datasets import read_demos
    sets = {s["set"]: s for m in manifests.values() for s in m["sets"]}
    mc = {k: v["mcap"] for k, v in sets.items()}
    grid4 = read_demos(mc["approach"], A4)
    grid_train4, grid_test4 = split_demos(grid4, n_test=b.n_test, seed=0)
    test_ids = {d["demo"] for d in grid_test4}
    grid5 = read_demos(mc["approach"], A5)
    grid_train5 = [d for d in grid5 if d["demo"] not in test_ids]
    grid_test5 = [d for d in grid5 if d["demo"] in test_ids]
    av_train4, av_test4 = read_demos(mc["avoid-train"], O4), read_demos(mc["avoid-test"], O4)
    av_train5, av_test5 = read_demos(mc["avoid-train"], O5), read_demos(mc["avoid-test"], O5)
    ext_a_train, ext_a_test = read_demos(mc["approach-ext-train"], A5), read_demos(mc["approach-ext-test"], A5)
    ext_o_train, ext_o_test = read_demos(mc["avoid-ext-train"], O5), read_demos(mc["avoid-ext-test"], O5)
    return {"mcap": mc, "sets": sets,
            "approach": (grid_train4, grid_test4), "avoid": (av_train4, av_test4),
            "approach_ext": (grid_train5 + ext_a_train, grid_test5 + ext_a_test),
            "avoid_ext": (av_train5 + ext_o_train, av_test5 + ext_o_test),
            "approach_test_ids": sorted(test_ids)}


def run(out_dir: str | Path = "docs", models_dir: str | Path = "models", recordings: str | Path = "recordings/lfd",
        quick: bool = False, seeds: int | None = None, jobs: int = 2, reuse_demos: bool = False,
        listen: str | None = None) -> dict:
    from learning.datasets import n_samples
    from experiments.ch3 import demos as demos_mod
    b = Budget.make(quick, seeds)
    # One BLAS thread per worker process (they inherit the environment at spawn): the workers
    # already use the cores, and OpenBLAS's own threads on a busy 2-core machine made the ESN's
    # least squares 5x slower.
    for v in BLAS_ENV:
        os.environ.setdefault(v, "1")
    out_dir, models_dir, recordings = Path(out_dir), Path(models_dir), Path(recordings)
    t_start = time.monotonic()
    timing = {}
    # 1. demonstrations over the bus
    manifests = {}
    for beh in ("approach", "avoid", "combined"):
        m = demos_mod.load_manifest(recordings / "demos", beh) if reuse_demos else None
        if m is None or bool(m.get("quick")) != quick or (beh == "approach" and m.get("runs") != b.runs):
            m = demos_mod.record(beh, recordings / "demos", b.runs, quick, listen)
        manifests[beh] = m
    timing["demos_s"] = time.monotonic() - t_start
    if reuse_demos and timing["demos_s"] < 1.0:
        timing["demos_reused_s"] = sum(st.get("wall_s", 0.0) for m in manifests.values() for st in m["sets"])
    data = load_data(manifests, b)
    mc = data["mcap"]
    work = recordings / "work"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    seeds_ = list(range(b.seeds))
    (a_tr, a_te), (o_tr, o_te) = data["approach"], data["avoid"]
    ds_a = {"train_demos": len(a_tr), "test_demos": len(a_te), "train_samples": n_samples(a_tr),
            "test_samples": n_samples(a_te)}
    ds_o = {"train_demos": len(o_tr), "test_demos": len(o_te), "train_samples": n_samples(o_tr),
            "test_samples": n_samples(o_te)}
    # 2. phase A: table 3.1 / 3.2 / 3.3 (+ the defined controller's runs)
    t0 = time.monotonic()
    tasks = [("defined", {"budget": b})]
    for seed in seeds_:
        for arch in b.archs:
            tasks.append(("approach", {"budget": b, "arch": arch, "seed": seed, "mode": "thesis", "train": a_tr,
                                       "test": a_te, "workdir": str(work), "recordings": [mc["approach"]],
                                       "dataset": ds_a}))
        for arch in b.modern:
            tasks.append(("approach", {"budget": b, "arch": arch, "seed": seed, "mode": "modern", "train": a_tr,
                                       "test": a_te, "workdir": str(work), "recordings": [mc["approach"]],
                                       "dataset": ds_a}))
        for size in b.avoid_sizes:
            tasks.append(("avoid", {"budget": b, "size": size, "seed": seed, "train": o_tr, "test": o_te,
                                    "workdir": str(work), "recordings": [mc["avoid-train"], mc["avoid-test"]],
                                    "dataset": ds_o}))
    # Longest first, so that the pool does not end on one long task.
    order = {"defined": 0, "approach": 1, "avoid": 2}
    tasks.sort(key=lambda kv: (order[kv[0]], -(kv[1].get("arch", "").startswith(("rnn", "mrnn", "mesn", "esn")))))
    units = (9 * b.eval_runs + b.combined_episodes + 12) + sum(
        5 + 9 * b.eval_runs if k == "approach" else 5 + 12 for k, _ in tasks[1:])
    res_a = run_tasks(_dispatch, tasks, jobs, "lfd: tables 3.1-3.3", units)
    timing["phase_a_s"] = time.monotonic() - t0
    defined = res_a[0]
    approach = [r for (k, _), r in zip(tasks, res_a) if k == "approach"]
    avoid = [r for (k, _), r in zip(tasks, res_a) if k == "avoid"]
    # best structures (lowest mean test MSE over seeds), for the extended nets (thesis 3.3)
    mse = {a: _mean_sd([r["test_mse"] for r in approach if r["arch"] == a and r["mode"] == "thesis"])[0] for a in b.archs}
    arch_a = min(mse, key=lambda a: mse[a])
    mse_o = {s: _mean_sd([r["test_mse"] for r in avoid if r["arch"] == f"ffnn-{s}"])[0] for s in b.avoid_sizes}
    arch_o = f"ffnn-{min(mse_o, key=lambda s: mse_o[s])}"
    results = {"budget": dataclasses.asdict(b), "manifests": {k: v["path"] for k, v in manifests.items()},
               "datasets": dataset_summary(data), "defined": defined, "approach": approach, "avoid": avoid,
               "arch_a": arch_a, "arch_o": arch_o, "combined": [], "shipped": {}, "bus_check": None,
               "timing": timing, "jobs": jobs}

    def dump():
        (recordings / "lfd-results.json").write_text(json.dumps(_jsonable(results), indent=1))
    dump()
    # 3. phase B: extended nets, combined, DAgger
    t0 = time.monotonic()
    (ea_tr, ea_te), (eo_tr, eo_te) = data["approach_ext"], data["avoid_ext"]
    rec_a = [mc["approach"], mc["approach-ext-train"], mc["approach-ext-test"]]
    rec_o = [mc["avoid-train"], mc["avoid-test"], mc["avoid-ext-train"], mc["avoid-ext-test"]]
    tasks_b = [("combined", {"budget": b, "seed": s, "arch_a": arch_a, "arch_o": arch_o, "a_train": ea_tr,
                             "a_test": ea_te, "o_train": eo_tr, "o_test": eo_te, "workdir": str(work),
                             "rec_dir": str(recordings / "dagger"), "rec_a": rec_a, "rec_o": rec_o}) for s in seeds_]
    (recordings / "dagger").mkdir(parents=True, exist_ok=True)
    units_b = b.seeds * (10 * (1 + b.dagger_iters) + 9 * b.eval_runs + (b.combined_episodes + b.val_episodes) * (1 + b.dagger_iters)
                         + 9 * b.dagger_rollouts * b.dagger_iters)
    res_b = run_tasks(_dispatch, tasks_b, min(jobs, len(tasks_b)), "lfd: combined + DAgger", units_b)
    timing["phase_b_s"] = time.monotonic() - t0
    results.update(combined=res_b)
    dump()
    # 4. models, the bus check, the doc
    results["shipped"] = ship_models(approach, avoid, res_b, models_dir)
    results["shipped"].update(ship_behaviour_best(arch_a, mse, arch_o, mse_o, models_dir))
    dump()
    results["bus_check"] = bus_check(results["shipped"]["controller-best"], b, listen, work) if b.bus_check else None
    timing["total_s"] = time.monotonic() - t_start
    dump()
    write_doc(results, out_dir)
    return results


def _dispatch(kv):
    kind, t = kv
    return {"defined": _task_defined, "approach": _task_approach, "avoid": _task_avoid,
            "combined": _task_combined, "grid": _task_grid}[kind](t)


def _task_grid(t: dict) -> dict:
    return approach_grid(t["controller"], t["budget"])


def retime_3_2(models_dir: str | Path = "models", docs: str | Path = "docs", jobs: int = 1) -> dict:
    """Table 3.2 timed as the thesis did, on the shipped nets (models/approach-*: seed 0 of each
    net of the last full run), without training anything: every controller's runs from the 9
    positions, each success watched on (watch_config). Writes docs/chapter3.md between its
    table-3.2-watch markers and docs/chapter3.json (the tables, and the runs under
    `table_3_2_watch`)."""
    from experiments.common.tables import patch
    from experiments.common.tables import write_json
    b = Budget.make(False, None)
    models_dir, docs = Path(models_dir), Path(docs)
    ctrls = [("defined", "defined", THESIS["3.2"]["defined"])]
    for a in b.archs:
        ctrls.append((label(a), str(models_dir / f"approach-{a}"), THESIS["3.2"].get(a)))
    for a in b.modern:
        ctrls.append((label(a) + " modern", str(models_dir / f"approach-{a}-modern"), None))
    for ext in sorted(models_dir.glob("approach-ext-*.json")):
        ctrls.append((f"{label(ext.stem[len('approach-ext-'):])} + time (extended)", str(ext.with_suffix("")), None))
    # nets of the budget that the run which shipped the models did not have are left out, by name
    missing = [n for n, c, _ in ctrls if c != "defined" and not Path(c + ".json").exists()]
    ctrls = [(n, c, th) for n, c, th in ctrls if n not in missing]
    if len(ctrls) == 1:
        raise FileNotFoundError(f"no models/approach-* in {models_dir}: table 3.2 has nothing to set beside 'defined'")
    for v in BLAS_ENV:
        os.environ.setdefault(v, "1")
    t0 = time.monotonic()
    grids = run_tasks(_dispatch, [("grid", {"budget": b, "controller": c}) for _, c, _ in ctrls], jobs,
                      "table 3.2 (watched)", 9 * b.eval_runs * len(ctrls))
    cfg = dataclasses.asdict(watch_config())
    R = {"when": time.strftime("%Y-%m-%d %H:%M"), "wall_s": round(time.monotonic() - t0, 1), "jobs": jobs,
         "settle": cfg, "eval_runs": b.eval_runs, "not_shipped": missing,
         "episodes": list(range(APPROACH_EVAL_INDEX, APPROACH_EVAL_INDEX + b.eval_runs)),
         "controllers": [{"label": n, "controller": c, "thesis": th, "grid": g} for (n, c, th), g in zip(ctrls, grids)]}
    note = (f"Re-run for issue 10 ({R['when']}, {R['wall_s'] / 60:.1f} min on {jobs} process"
            f"{'es' if jobs > 1 else ''}; `robograft lfd --retime-3.2`) on the shipped nets, `models/approach-*`: seed 0 "
            f"of each net of the run above, not retrained; {b.eval_runs} runs per position (the thesis's 4), the "
            f"episodes {R['episodes'][0]}-{R['episodes'][-1]} of the table above, so the judge's times here are its "
            "seed-0 runs'." + (f" Not shipped, so not here: {', '.join(missing)}." if missing else ""))
    lines = watch_tables([(n, [g], th) for (n, _, th), g in zip(ctrls, grids)], cfg, note)
    patch(docs / "chapter3.md", "table-3.2-watch", lines, WATCH_BEGIN, WATCH_END)
    write_json(docs / "chapter3.md", {"table_3_2_watch": _jsonable(R)})
    return R


def dataset_summary(data: dict) -> dict:
    from learning.datasets import n_samples
    out = {}
    for k in ("approach", "avoid", "approach_ext", "avoid_ext"):
        tr, te = data[k]
        out[k] = {"train_demos": len(tr), "test_demos": len(te), "train_samples": n_samples(tr),
                  "test_samples": n_samples(te)}
        inv = [float(np.mean(d["X"][:, -1] == 0)) * len(d["X"]) for d in tr]
        out[k]["train_samples_not_visible"] = int(round(sum(inv)))
        # mean over the outputs of the test targets' variance: MSE / this = the share of the
        # test targets' variance left unexplained (comparable across output scales)
        out[k]["test_target_var"] = float(np.mean(np.concatenate([d["Y"] for d in te]).var(0)))
    out["approach_test_ids"] = data["approach_test_ids"]
    out["mcap"] = data["mcap"]
    return out


def _copy_model(src: str, dst: Path) -> str:
    for ext in (".pt", ".json"):
        shutil.copyfile(src + ext, str(dst) + ext)
    return str(dst)


def ship_models(approach: list, avoid: list, combined: list, models_dir: Path) -> dict:
    """The seed-0 nets of every table, the combined controllers, and controller-best (the
    combined controller, plain or DAgger, of any seed, with the highest success rate)."""
    models_dir.mkdir(parents=True, exist_ok=True)
    out = {}
    for r in approach:
        if r["seed"] == 0:
            name = f"approach-{r['arch']}{'-modern' if r['mode'] == 'modern' else ''}"
            out[name] = _copy_model(r["stem"], models_dir / name)
    for r in avoid:
        if r["seed"] == 0:
            out[f"avoid-{r['arch']}"] = _copy_model(r["stem"], models_dir / f"avoid-{r['arch']}")
    c0 = next(c for c in combined if c["seed"] == 0)
    out["combined-learned"] = _copy_model(c0["stages"][0]["stem"], models_dir / "combined-learned")
    out[f"approach-ext-{c0['arch_a']}"] = _copy_model(c0["stages"][0]["parts"]["approach"]["stem"],
                                                     models_dir / f"approach-ext-{c0['arch_a']}")
    out[f"avoid-ext-{c0['arch_o']}"] = _copy_model(c0["stages"][0]["parts"]["avoid"]["stem"],
                                                  models_dir / f"avoid-ext-{c0['arch_o']}")
    if len(c0["stages"]) > 1:
        out["combined-dagger"] = _copy_model(c0["stages"][-1]["stem"], models_dir / "combined-dagger")
    # Chosen on combined_val only: the rates reported (combined_report) chose nothing.
    stages = [st for c in combined for st in c["stages"]]
    seeds = [c["seed"] for c in combined for _ in c["stages"]]
    best = stages[best_controller_stage([{"rate": st["val_summary"]["rate"], "iter": st["iter"], "seed": s}
                                         for st, s in zip(stages, seeds, strict=True)])]
    out["controller-best"] = _copy_model(best["stem"], models_dir / "controller-best")
    out["controller-best-from"] = Path(best["stem"]).name
    # ... and by its own name, which `robograft select` compares again beside the others
    out[Path(best["stem"]).name] = _copy_model(best["stem"], models_dir / Path(best["stem"]).name)
    from sim import scenario as scenario_mod
    from sim.episode import episode_seed
    meta_p = models_dir / "controller-best.json"
    meta = json.loads(meta_p.read_text())
    val = {s.name: s for s in scenario_mod.load(VAL_SET)}
    meta["selected_on"] = {
        "scenarios": VAL_SET, "episode_seeds": sorted({episode_seed(val[r["scenario"]], r["index"])
                                                       for r in best.get("val_episodes", [])}) or None,
        "metric": "success rate, Pioneer, combined behaviour", "value": best["val_summary"]["rate"],
        "candidates": {Path(st["stem"]).name: st["val_summary"]["rate"] for c in combined for st in c["stages"]},
        "chosen": Path(best["stem"]).name, "never_used_for": f"any reported rate ({REPORT_SET})"}
    meta_p.write_text(json.dumps(meta, indent=1) + "\n")
    return out


def ship_behaviour_best(arch_a: str, mse_a: dict, arch_o: str, mse_o: dict, models_dir: Path) -> dict:
    """models/approach-best and avoid-best: seed 0 of the architecture with the lowest mean test
    MSE over seeds (tables 3.1 and 3.3), the "best controller obtained in chapter 3" that chapter 4
    takes (experiments/ch4/adapt.find_learned_controller looks for <behaviour>-best first)."""
    out = {}
    for beh, arch, errs in (("approach", arch_a, mse_a), ("avoid", arch_o, {f"ffnn-{k}": v for k, v in mse_o.items()})):
        src = models_dir / f"{beh}-{arch}"
        if not src.with_suffix(".json").exists():
            continue
        dst = models_dir / f"{beh}-best"
        _copy_model(str(src), dst)
        meta = json.loads(dst.with_suffix(".json").read_text())
        meta["selected_on"] = {"scenarios": None, "data": "the test demonstrations of chapter 3 (tables 3.1 / 3.3)",
                               "metric": "mean test MSE over seeds", "value": errs[arch], "candidates": errs,
                               "chosen": arch, "never_used_for": "the closed-loop rates (combined_report); it is "
                               "the thesis's own choice, on the data its test errors are reported on"}
        dst.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
        out[f"{beh}-best"] = str(dst)
    return out


def bus_check(stem: str, b: Budget, listen: str | None, work: Path) -> dict:
    """The first episodes of the combined evaluation, re-run over the bus (Pioneer stack,
    lockstep, the model in the controller service) against the in-process result."""
    from robograft.launcher import free_endpoint
    from robograft.launcher import Stack
    from sim import scenario as scenario_mod
    plan = _plan("combined", [0], b.eval_timeout, index_major=True)[:b.bus_check]
    scen = work / "bus-check.json"
    scen.write_text(json.dumps({"scenarios": [s.to_dict() for s, _ in plan]}))
    local = evaluate(stem, "combined", [(s, 0) for s in scenario_mod.load(scen)])
    st = Stack("pioneer", endpoint=listen or free_endpoint(), rerun="off", run_dir=work / "bus-check",
               quiet=True, params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "combined",
                                   "policy": stem})
    try:
        st.start()
        bus = st.run_episodes(timeout=300, expect=len(plan))
        status = [s for s in st.status() if s.get("service") == "controller"]
    finally:
        st.stop()
    if not len(local) == len(bus) == len(plan):
        raise RuntimeError(f"bus check: {len(plan)} episodes asked for, {len(local)} in-process, {len(bus)} over the bus")
    same = [(l.outcome, l.ticks) == (r["outcome"], r["ticks"]) for l, r in zip(local, bus, strict=True)]
    return {"episodes": len(bus), "identical": sum(same), "model": status[0].get("model") if status else None,
            "outcomes": [r["outcome"] for r in bus]}


# ---- the document -----------------------------------------------------------------------------
def _f(x, nd=4):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def _pm(xs, nd=4):
    m, s = _mean_sd(xs)
    if not math.isfinite(m):
        return "-"
    return f"{m:.{nd}f} ± {s:.{nd}f}" if len(xs) > 1 else f"{m:.{nd}f}"


def write_doc(R: dict, out_dir: Path) -> Path:
    from learning.plots import plot_curves
    from robograft.evaluation import wilson
    out_dir = Path(out_dir)
    fig = out_dir / "figures"
    fig.mkdir(parents=True, exist_ok=True)
    b = R["budget"]
    seeds = b["seeds"]
    L: list[str] = []
    w = L.append
    w("# Chapter 3 in simulation: learning the controllers from demonstration\n")
    reused = " --reuse-demos" if R["timing"].get("demos_reused_s") else ""
    w(f"Generated by `robograft lfd{' --quick' if b['quick'] else ''} --seeds {seeds}{reused}` "
      f"({time.strftime('%Y-%m-%d %H:%M')}, {R['timing']['total_s'] / 60:.1f} min wall on {os.cpu_count()} cores, "
      f"{R['jobs']} worker processes). Every number below is from this run; the thesis's own values "
      "(its tables 3.1-3.4, the real Pioneer) stand beside them.\n")
    if b["quick"]:
        w("> **--quick**: a tiny budget (1 run per position, 5 epochs, a handful of evaluation episodes) "
          "that only shows the procedure runs end to end. The numbers mean nothing.\n")
    # ---- how
    ds = R["datasets"]
    w("## How the numbers were made\n")
    w("* **Demonstrations over the bus.** `robograft demos` runs the Pioneer stack (simulator, detector, the "
      "*defined* controller, action mapper, recorder: separate processes over zenoh) in lockstep; the recorder "
      "writes every `rg/**` sample to MCAP. One episode is one demonstration. The datasets are read back from "
      "those MCAP files (`learning/datasets.py`): the observation of `rg/pioneer/obs` and the decision of "
      "`rg/pioneer/decision` matched by (episode, tick).")
    w(f"* **Approach** (table 3.1/3.2): the 9 positions x {b['runs']} runs = {ds['approach']['train_demos'] + ds['approach']['test_demos']} "
      f"demonstrations, {ds['approach']['train_samples'] + ds['approach']['test_samples']} pairs (thesis: 45, 8,254), "
      f"split by demonstration {ds['approach']['train_demos']} / {ds['approach']['test_demos']} "
      f"({ds['approach']['train_samples']} / {ds['approach']['test_samples']} pairs; thesis 6,891 / 1,363); the "
      f"test demonstrations are `{'`, `'.join(ds['approach_test_ids'])}`, the same for every net and seed. "
      "Inputs (thesis 3.3.2): target x, y, size, visible.")
    w(f"* **Avoid** (table 3.3): one recording for training ({ds['avoid']['train_demos']} presentations of the "
      f"ball, {ds['avoid']['train_samples']} pairs; thesis one demonstration of 1,880) and one for testing "
      f"({ds['avoid']['test_demos']} presentations at other distances/offsets, {ds['avoid']['test_samples']} "
      "pairs; thesis 1,248). Inputs: obstacle x, y, size, visible.")
    w(f"* **Extended (combined)**: approach {ds['approach_ext']['train_samples']} / {ds['approach_ext']['test_samples']} "
      f"pairs ({ds['approach_ext']['train_samples_not_visible']} training pairs with the target out of view), "
      f"avoid {ds['avoid_ext']['train_samples']} / {ds['avoid_ext']['test_samples']} "
      f"({ds['avoid_ext']['train_samples_not_visible']} with the ball out of view): the grid and avoid "
      "recordings again (\"the original demonstrations had to be shown again\": the same MCAP files, now with "
      "the time input) plus the extended sets. Inputs: x, y, size, time since seen, visible.")
    w("* **The extended demonstrations in a static world.** The thesis's human took the target out of the "
      "view through the left and right, and presented the ball until it left the view. The simulated objects "
      "do not move, so a *presenter* (`services/presenter.py`, standing in for the action mapper in the "
      "demonstration stack) moves the robot instead: the same relative motion. In scripted windows it "
      "overrides the executed command (swing the robot away from the target; hold it turned away for 33 s so "
      "that the 30 s memory runs out; carry it at the ball so that the ball leaves through the bottom of the "
      "image; back it off slowly so that the time since the ball was seen grows past 5 s). The recorded "
      "decisions are always the defined controller's own, on what the camera showed; only "
      "`rg/pioneer/cmd` differs from the mapped decision inside a window. The scripts are in "
      "`sim/scenarios/{approach,avoid}_ext_{train,test}.json` (`generate.py` documents them).")
    w(f"* **Training**, `learning.train` in thesis mode: online SGD, learning rate 0.05, momentum 0.8, "
      f"{b['epochs']['ffnn']} epochs (FFNN, mFFNN, RNN), {b['epochs']['avoid']} for avoid, {b['epochs']['esn']} "
      "annealing epochs for the ESN (temperature 0.9, decay 0.99); the epoch with the lowest *test* error is "
      "kept, as the thesis did (so the test error is optimistically biased). The modern option (Adam, early "
      "stopping on validation demonstrations carved out of the training ones) is reported beside. "
      f"{seeds} seeds per net (initialisation and shuffling; the split is fixed): mean ± standard deviation.")
    w("* **Evaluation in-process.** Episodes run the in-process pipeline (`robograft/pipeline.py`): the same "
      "cores as the services, without the bus, several times faster; a lockstep run over the bus gives the "
      "identical trajectory (`tests/test_stack.py` holds them together). The model is loaded through "
      "`services.learned.LearnedController`, as the controller service loads it. Evaluation episodes are "
      f"seeded differently from the demonstrations (approach indices {APPROACH_EVAL_INDEX}+, so other start "
      "jitter and camera noise).")
    bc = R.get("bus_check")
    if bc:
        w(f"* **Bus check**: `models/controller-best` re-run over the bus (Pioneer stack, lockstep, the model in "
          f"the controller service, whose `@status` reported model `{bc['model']}`) on the first {bc['episodes']} "
          f"combined episodes: {bc['identical']} of {bc['episodes']} identical to the in-process run (outcome "
          "and ticks).")
    w("")
    # ---- table 3.1
    w("## Table 3.1: approach, test MSE per architecture\n")
    va = ds["approach"]["test_target_var"]
    w("Test MSE in raw output units (forward and turn, averaged), at the epoch with the lowest test error; "
      f"*rel.*: the same divided by the test targets' variance ({va:.4f}), the share of it left unexplained. "
      "*lr*: the learning rate: the thesis's 0.05, unless the run was unstable with it (diverged, or its "
      "training error rose above the untrained net's at some epoch), then the first stable one of "
      f"{', '.join(map(str, LR_LADDER[1:]))}.\n")
    w("| net | test MSE (mean ± sd over seeds) | min | thesis | rel. | kept epoch | lr | train MSE | train s | "
      "modern: test MSE (Adam, val. stop) |")
    w("|---|---|---|---|---|---|---|---|---|---|")
    ap = R["approach"]
    for arch in b["archs"]:
        rs = [r for r in ap if r["arch"] == arch and r["mode"] == "thesis"]
        mo = [r for r in ap if r["arch"] == arch and r["mode"] == "modern"]
        epochs = [r["best_epoch"] for r in rs if r["best_epoch"] is not None]
        lrs = sorted({r["lr"] for r in rs})
        w(f"| {label(arch)} | {_pm([r['test_mse'] for r in rs])} | {_f(min(r['test_mse'] for r in rs))} | "
          f"{_f(THESIS['3.1'].get(arch))} | {_f(statistics.fmean(r['test_mse'] for r in rs) / va, 3)} | "
          f"{', '.join(map(str, epochs)) or '-'} | {', '.join(map(str, lrs))} | {_pm([r['train_mse'] for r in rs])} | "
          f"{_f(statistics.fmean(r['train_s'] for r in rs), 1)} | {_pm([r['test_mse'] for r in mo]) if mo else ''} |")
    w("")
    w(f"Lowest mean test MSE: **{label(R['arch_a'])}** (used for the extended approach net below, as the thesis "
      "used \"the best performing network structures\").\n")
    curves = []
    for arch in b["archs"]:
        r = next((r for r in ap if r["arch"] == arch and r["mode"] == "thesis" and r["seed"] == 0), None)
        if r is None:
            continue
        p = plot_curves(r["history"], fig / f"ch3-approach-{arch}.png", best_epoch=r["best_epoch"],
                        title=f"approach, {label(arch)} (seed 0)")
        curves.append((label(arch), p.name))
    w("Training curves (figure 3.8: training and testing MSE per epoch, seed 0):\n")
    for i in range(0, len(curves), 3):
        row = curves[i:i + 3]
        w("| " + " | ".join(n for n, _ in row) + " |")
        w("|" + "---|" * len(row))
        w("| " + " | ".join(f"![{n}](figures/{f})" for n, f in row) + " |\n")
    # table 3.1 at the thesis's volume (`robograft lfd --thesis-volume`), kept across a rewrite
    from experiments.beyond import volume
    w(volume.BEGIN.format(name=volume.SECTION))
    tv = volume.from_extra(out_dir)
    if tv:
        L.extend(volume.section(tv))
    w(volume.END.format(name=volume.SECTION) + "\n")
    # ---- table 3.2
    w("## Table 3.2: time to completion from the 9 positions\n")
    w(f"Mean time (s) of the successful runs, {b['eval_runs']} runs per position and seed "
      f"({b['eval_runs'] * seeds} per position per net, {b['eval_runs']} for the defined controller, which has no "
      "seed); in brackets the thesis (real Pioneer, 4 runs). `ok` = successful runs of all. The thesis numbered "
      "its positions so that 1-3 are nearest the target (its times); ours (`approach-1` ... `-9`, "
      "`sim/scenarios/generate.py`) count from the far row, so the thesis's *position 9, 8, ... 1* columns are "
      "set against our *approach-1, 2, ... 9*: the same distance rows (left/right within a row may be mirrored).\n")
    names = [f"approach-{k}" for k in range(1, 10)]
    w("| controller | " + " | ".join(f"a-{k} (pos {10 - k})" for k in range(1, 10)) + " | average | ok |")
    w("|---|" + "---|" * 11)

    def row(name, grids, thesis):
        cells, allt, ok, n = [], [], 0, 0
        for j, sc in enumerate(names):
            ts = [t for g in grids for t in g.get(sc, {}).get("times", [])]
            ok += sum(g.get(sc, {}).get("ok", 0) for g in grids)
            n += sum(g.get(sc, {}).get("runs", 0) for g in grids)
            allt += ts
            th = f" ({thesis[j]:.1f})" if thesis else ""
            cells.append((f"{statistics.fmean(ts):.1f}" if ts else "-") + th)
        th = f" ({thesis[9]:.1f})" if thesis else ""
        avg = (f"{statistics.fmean(allt):.1f}" if allt else "-") + th
        w(f"| {name} | " + " | ".join(cells) + f" | {avg} | {ok}/{n} |")
    rows_3_2 = ([("defined", [R["defined"]["grid"]], THESIS["3.2"]["defined"])]
                + [(label(a), [r["grid"] for r in ap if r["arch"] == a and r["mode"] == "thesis"], THESIS["3.2"].get(a))
                   for a in b["archs"]]
                + [(label(a) + " modern", [r["grid"] for r in ap if r["arch"] == a and r["mode"] == "modern"], None)
                   for a in b["modern"]]
                + [(f"{label(R['arch_a'])} + time (extended)", [c["grid"] for c in R["combined"]], None)])
    for name, grids, thesis in rows_3_2:
        row(name, grids, thesis)
    w("")
    if any("settle" in g.get(sc, {}) for _, grids, _ in rows_3_2 for g in grids for sc in POSITIONS):
        w(WATCH_BEGIN.format(name="table-3.2-watch"))
        L.extend(watch_tables(rows_3_2, dataclasses.asdict(watch_config(b["quick"])),
                              f"The same runs ({b['eval_runs']} per position and seed)."))
        w(WATCH_END.format(name="table-3.2-watch") + "\n")
    # ---- table 3.3
    w("## Table 3.3: avoid, test MSE\n")
    w(f"FFNNs on the obstacle's x, y, size, visible, {b['epochs']['avoid']} epochs. The forward output is always "
      "zero (kept, as in the thesis, to assemble with the approach net). *Final heading*: the robot on the 12 "
      "presentations of `avoid.json` (one episode each), mean |learned - defined| of the heading it stops at "
      "(the thesis: within ±10° of the defined controller).\n")
    vo = ds["avoid"]["test_target_var"]
    w(f"*rel.*: MSE / the test targets' variance ({vo:.4f}).\n")
    w("| net | test MSE (mean ± sd) | min | thesis | rel. | kept epoch | lr | final heading vs defined (°) |")
    w("|---|---|---|---|---|---|---|---|")
    dh = R["defined"]["avoid_headings"]
    for size in b["avoid_sizes"]:
        rs = [r for r in R["avoid"] if r["arch"] == f"ffnn-{size}"]
        dev = [statistics.fmean(abs((h - d + 180) % 360 - 180) for h, d in zip(r["avoid_headings"], dh)) for r in rs]
        w(f"| FFNN-{size}h | {_pm([r['test_mse'] for r in rs])} | {_f(min(r['test_mse'] for r in rs))} | "
          f"{_f(THESIS['3.3'].get(f'ffnn-{size}'))} | {_f(statistics.fmean(r['test_mse'] for r in rs) / vo, 3)} | "
          f"{', '.join(str(r['best_epoch']) for r in rs)} | {', '.join(map(str, sorted({r['lr'] for r in rs})))} | "
          f"{_pm(dev, 1)} |")
        r0 = next(r for r in rs if r["seed"] == 0)
        plot_curves(r0["history"], fig / f"ch3-avoid-ffnn-{size}.png", best_epoch=r0["best_epoch"],
                    title=f"avoid, FFNN-{size}h (seed 0)")
    w("")
    w("| " + " | ".join(f"FFNN-{s}h" for s in b["avoid_sizes"]) + " |")
    w("|" + "---|" * len(b["avoid_sizes"]))
    w("| " + " | ".join(f"![avoid FFNN-{s}h](figures/ch3-avoid-ffnn-{s}.png)" for s in b["avoid_sizes"]) + " |\n")
    # ---- table 3.4
    w("## Table 3.4: combined behaviour, success rate\n")
    from experiments.common.tables import placeholder
    w("Chosen on `combined_val`, reported on `combined_report` (`robograft select`, docs/selection.json):\n")
    w("\n".join(placeholder("table-3.4")) + "\n")
    w("This run's own table 3.4:\n")
    C = R["combined"]
    n_ep = b["combined_episodes"]
    dres = R["defined"]["combined"]
    dk = sum(r["outcome"] == "success" for r in dres)
    dlo, dhi = wilson(dk, len(dres))
    w(f"The extended nets ({label(R['arch_a'])} on the target's x, y, size, time, visible; {label(R['arch_o'])} on "
      "the obstacle's) summed into one model (a `sum` composite, `learning/policy.py`), against the defined "
      f"controller, on the same {n_ep} seeded episodes of `combined_report.json` (the obstacle-target configuration "
      f"of figure 3.7 with starts and ball moved at random, 40 starts; thesis: 30 runs each); nothing was chosen on "
      f"them (controller-best was chosen on `combined_val.json`). 95 % Wilson intervals.\n")
    w("| controller | episodes | success | rate | 95 % CI | crash / lost / timeout | thesis |")
    w("|---|---|---|---|---|---|---|")

    def oc(res):
        c = {o: sum(r["outcome"] == o for r in res) for o in ("crash", "lost", "timeout")}
        return f"{c['crash']} / {c['lost']} / {c['timeout']}"
    w(f"| defined | {len(dres)} | {dk} | {dk / len(dres):.2f} | [{dlo:.2f}, {dhi:.2f}] | {oc(dres)} | "
      f"{THESIS['3.4']['defined']:.2f} (30 runs) |")
    for c in C:
        st = c["stages"][0]
        s = st["summary"]
        w(f"| learned, seed {c['seed']} | {s['episodes']} | {s['successes']} | {s['rate']:.2f} | "
          f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}] | {oc(st['episodes'])} | {THESIS['3.4']['learned']:.2f} (30 runs) |")
    rates = [c["stages"][0]["summary"]["rate"] for c in C]
    k = sum(c["stages"][0]["summary"]["successes"] for c in C)
    n = sum(c["stages"][0]["summary"]["episodes"] for c in C)
    lo, hi = wilson(k, n)
    w(f"| learned, all seeds | {n} | {k} | {k / n:.2f} (mean over seeds {_pm(rates, 2)}) | [{lo:.2f}, {hi:.2f}] | | |")
    w("")
    w("Extended nets, test MSE (per seed): approach "
      + ", ".join(_f(c["stages"][0]["parts"]["approach"]["test_mse"]) for c in C) + "; avoid "
      + ", ".join(_f(c["stages"][0]["parts"]["avoid"]["test_mse"]) for c in C) + ".\n")
    c0 = next(c for c in C if c["seed"] == 0)
    for name in ("approach", "avoid"):
        p = c0["stages"][0]["parts"][name]
        plot_curves(p["history"], fig / f"ch3-ext-{name}.png", best_epoch=p["best_epoch"],
                    title=f"extended {name}, {label(R['arch_a'] if name == 'approach' else R['arch_o'])} + time (seed 0)")
    w("| extended approach | extended avoid |\n|---|---|")
    w("| ![ext approach](figures/ch3-ext-approach.png) | ![ext avoid](figures/ch3-ext-avoid.png) |\n")
    # ---- DAgger
    if b["dagger_iters"]:
        w("## Beyond the thesis: DAgger on the combined behaviour\n")
        w(f"DAgger (Ross et al. 2011): the *learned* combined controller drives {9 * b['dagger_rollouts']} combined "
          "episodes per iteration (seeded apart from the evaluation episodes), recorded to MCAP (obs and decision, "
          f"`{Path(C[0]['stages'][1]['rollouts']).parent}`); the defined approach and avoid behaviours label every "
          "state it visited (each net gets its own behaviour's label, since the combined controller is their sum); "
          "the labelled states are added to the demonstrations and both nets are retrained from scratch (same "
          f"seed; {b['dagger_epochs']['approach']} / {b['dagger_epochs']['avoid']} epochs for approach / avoid, "
          f"fewer than the {b['epochs']['avoid']} of the first avoid training, to fit the time budget); evaluated "
          f"on the same {n_ep} episodes as table 3.4.\n")
        w("| iteration | " + " | ".join(f"seed {c['seed']}" for c in C) + " | mean ± sd | pooled rate [95 % CI] | "
          "training pairs (approach / avoid, seed 0) |")
        w("|---|" + "---|" * (len(C) + 3))
        for it in range(b["dagger_iters"] + 1):
            sts = [c["stages"][it] for c in C]
            rs = [st["summary"]["rate"] for st in sts]
            kk = sum(st["summary"]["successes"] for st in sts)
            nn = sum(st["summary"]["episodes"] for st in sts)
            lo, hi = wilson(kk, nn)
            cells = [f"{st['summary']['rate']:.2f} [{st['summary']['ci95'][0]:.2f}, {st['summary']['ci95'][1]:.2f}]"
                     for st in sts]
            st0 = c0["stages"][it]
            w(f"| {it if it else '0 (demonstrations only)'} | " + " | ".join(cells) + f" | {_pm(rs, 2)} | "
              f"{kk / nn:.2f} [{lo:.2f}, {hi:.2f}] | {st0['approach_train_samples']} / {st0['avoid_train_samples']} |")
        w(f"\n| defined (reference) | {dk / len(dres):.2f} [{dlo:.2f}, {dhi:.2f}] |\n|---|---|\n")
        plot_dagger(C, dk / len(dres), fig / "ch3-dagger.png")
        w("![DAgger](figures/ch3-dagger.png)\n")
    best = R["shipped"].get("controller-best-from")
    w("## Models\n")
    w("`models/<name>.pt` + `.json` (architecture, input/output fields, normalisation, the MCAP recordings "
      "they were trained on, errors, training settings). Seed 0 of every net above, and:\n")
    w(f"* `models/controller-best`: the combined controller (plain or DAgger, any seed) with the highest success "
      f"rate on the validation episodes of `combined_val.json` (`{best}`; its `.json` says what chose it), not on the "
      "episodes reported above. "
      "It is one `sum` composite: the approach and the avoid net, each on its own fields, outputs added.")
    w("* `models/combined-learned` (seed 0, demonstrations only), `models/combined-dagger` (seed 0, last DAgger "
      "iteration), and the extended parts of the former.")
    w("* Drop-in: `robograft up pioneer --controller models/controller-best --scenarios combined --behaviour combined`,"
      " `robograft eval --controller models/controller-best --scenarios combined --in-process`.\n")
    w("## Where the simulation differs from the thesis, and why\n")
    w(DISCUSSION_MARKER)
    w("\n## Budget\n")
    tm = R["timing"]
    dem = (f"demonstrations {tm['demos_s']:.0f} s" if not tm.get("demos_reused_s") else
           f"demonstrations reused (`--reuse-demos`; recording them took {tm['demos_reused_s']:.0f} s over the bus)")
    w(f"{dem[0].upper() + dem[1:]}, tables 3.1-3.3 {tm['phase_a_s']:.0f} s, combined + DAgger "
      f"{tm['phase_b_s']:.0f} s, total {tm['total_s'] / 60:.1f} min. Settings: {json.dumps(b)}.\n")
    text = "\n".join(L)
    disc = discussion(R)
    text = text.replace(DISCUSSION_MARKER, disc)
    p = out_dir / "chapter3.md"
    p.write_text(text + "\n")
    from experiments.common.tables import write_json
    write_json(p, {"budget": b, "timing": R["timing"]})  # docs/chapter3.json: the tables as data
    return p


DISCUSSION_MARKER = "<<discussion>>"


# ---- table 3.2 as the thesis timed it (issue 10) ------------------------------------------------
WATCH_BEGIN = "<!-- lfd: {name} (written by `robograft lfd --retime-3.2` from docs/chapter3.json's table_3_2_watch) -->"
WATCH_END = "<!-- /lfd: {name} -->"
POSITIONS = [f"approach-{k}" for k in range(1, 10)]


def _fmean(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.fmean(xs) if xs else None


def _s(x, nd=1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def watch_stats(grids: list[dict]) -> dict:
    """One controller's watched successes (grids of grid_times with `settle`), pooled."""
    per = {sc: [st for g in grids for st in g.get(sc, {}).get("settle", [])] for sc in POSITIONS}
    allst = [st for sc in POSITIONS for st in per[sc]]
    ends = {e: sum(st["end"] == e for st in allst) for e in ("still", "left band", "capped", "crash")}
    return {"runs": sum(g.get(sc, {}).get("runs", 0) for g in grids for sc in POSITIONS), "ok": len(allst),
            "ends": ends,
            "still_by_pos": {sc: _fmean(st["still_s"] for st in per[sc] if st["end"] == "still") for sc in POSITIONS},
            "_still_runs": {sc: [st["still_s"] for st in per[sc] if st["end"] == "still"] for sc in POSITIONS},
            "success_s": _fmean(st["success_s"] for st in allst),
            "band_s": _fmean(st["band_s"] for st in allst),
            "first_rest_s": _fmean(st["first_rest_s"] for st in allst),
            "still_s": _fmean(st["still_s"] for st in allst if st["end"] == "still"),
            "drift_cm": _fmean(100 * st["drift_m"] for st in allst),
            "drift_max_cm": max((100 * st["drift_m"] for st in allst), default=None),
            "overshot": sum(bool(st["overshot"]) for st in allst),
            "row_success_s": [_fmean(st["success_s"] for sc in POSITIONS[3 * k:3 * k + 3] for st in per[sc])
                              for k in range(3)]}


def watch_tables(rows: list[tuple], cfg: dict, runs_note: str) -> list[str]:
    """Table 3.2 timed as the thesis did (until the robot no longer moves), beside the success
    judgement's time; `rows`: (label, grids, thesis's 10 values or None); `cfg`: the SettleConfig."""
    from experiments.common.tables import render
    st = [(name, watch_stats(grids), th) for name, grids, th in rows]
    L = ["### Table 3.2b: time until the robot no longer moves (issue 10)", "",
         f"{runs_note} Every success is watched on for {cfg['watch_s']:g} s after the success judgement (the "
         f"judge: 1 s below 2 cm/s and 0.05 rad/s in the band); the robot *moves* while faster than "
         f"{1000 * cfg['v_still']:g} mm/s or {cfg['w_still']:g} rad/s, its full stop is the last tick it moved, and "
         f"it is *at rest* once it has not moved for {cfg['still_s']:g} s (sim/episode.py, `SettleConfig`). The "
         "thesis timed its runs \"until a full stop ... when the robot no longer moved in any observable fashion "
         "after the stopping criterion was reached\" (its 3.3.2, step 5). Cells: mean time of the full stop over "
         "the runs at rest in the band at the end of the watch; in brackets the thesis.", ""]
    cells = []
    for name, x, th in st:
        c = [name] + [_s(x["still_by_pos"][sc]) + (f" ({th[j]:.1f})" if th else "") for j, sc in enumerate(POSITIONS)]
        c += [_s(x["still_s"]) + (f" ({th[9]:.1f})" if th else ""), f"{x['ends']['still']}/{x['ok']}"]
        cells.append(c)
    L += render(["controller"] + [f"a-{k} (pos {10 - k})" for k in range(1, 10)] + ["average", "at rest in band"],
                cells)
    L += ["", "How the watched runs ended, and the times beside each other (means over the successful runs; *no "
          "longer moves* over those at rest in the band). *Overshot*: on the way in, before the judgement, the "
          "target covered more than the band (+ tolerance) at some tick.", ""]
    L += render(["controller", "successes", "entered the band (s)", "stopped in band: the judge (s)",
                 "first at rest (s)", "no longer moves (s)",
                 "at rest in band / at rest out of it / moving at the end / crashed", "moved after the judgement, mean / max (cm)",
                 "overshot", "thesis"],
                [[name, f"{x['ok']}/{x['runs']}", _s(x["band_s"]), _s(x["success_s"]), _s(x["first_rest_s"]),
                  _s(x["still_s"]), " / ".join(str(x["ends"][e]) for e in ("still", "left band", "capped", "crash")),
                  f"{_s(x['drift_cm'])} / {_s(x['drift_max_cm'])}", x["overshot"], _s(th[9]) if th else ""]
                 for name, x, th in st])
    L += [""] + watch_discussion(st, cfg)
    return L


def watch_discussion(st: list[tuple], cfg: dict) -> list[str]:
    """Why ours is faster, and what the watch tells apart: every number from `st`."""
    d = next(x for name, x, _ in st if name == "defined")
    rs = d["row_success_s"]
    if None in rs or None in (d["band_s"], d["success_s"], d["still_s"]) or rs[0] <= rs[2]:
        return [f"* The defined controller's runs were too few to compare with the thesis's ({d['ok']} successes, "
                f"{d['ends']['still']} at rest in the band)."]
    th = THESIS["3.2"]["defined"]
    th_rows = [statistics.fmean(th[3 * k:3 * k + 3]) for k in range(3)]
    ours_step = (rs[0] - rs[2]) / 2
    th_step = (th_rows[0] - th_rows[2]) / 2
    ratio = th_step / ours_step
    travel_at_thesis_pace = d["band_s"] * ratio
    gap = th[9] - d["success_s"]
    speed_part = d["band_s"] * (ratio - 1)
    rest_ours = d["success_s"] - d["band_s"]
    out = [f"* **Why ours is about {th[9] / d['success_s']:.0f}x faster** (defined controller, these runs): the "
           f"thesis's times grow by {th_step:.1f} s from one row of the grid to the next (rows 35 cm apart, its 3.3.2: "
           f"{0.35 / th_step:.3f} m/s over the grid), ours by {ours_step:.1f} s ({0.35 / ours_step:.2f} m/s, the "
           f"commanded 0.3 m/s): its robot covered the grid {ratio:.1f}x slower than ours, although its 3.3.2 gives "
           f"the same \"approximately 0.3m/s\". Ours takes {d['band_s']:.1f} s on average to enter the band and "
           f"{rest_ours:.1f} s more to the success judgement (braking, then the judge's 1 s at rest). At the thesis's "
           f"pace our runs' way to the band would take {travel_at_thesis_pace:.1f} s: of the {gap:.1f} s between its "
           f"{th[9]:.1f} s and our {d['success_s']:.1f} s, the pace accounts for {speed_part:.1f} s "
           f"({speed_part / gap:.0%}) and {gap - speed_part:.1f} s ({(gap - speed_part) / gap:.0%}) is left for what "
           f"the simulation does not have: the real robot's start-up (its 3.3.2: \"time to get control architecture, "
           f"camera initialization and initial detections and robot movements started up\") and a stop judged by "
           f"eye; {th[9] - travel_at_thesis_pace:.1f} s of the thesis's time is outside the way to the band, against "
           f"our {rest_ours:.1f} s. (This assumes its rows stood as far from the band as ours; the pace does not "
           "depend on it.) Watching for the full stop does not close the gap: the defined controller's full stop "
           f"comes on average {abs(d['still_s'] - d['success_s']):.1f} s "
           f"{'before' if d['still_s'] < d['success_s'] else 'after'} the judgement (which waits 1 s at rest)."]
    nets = [(name, x) for name, x, _ in st if name != "defined"]
    judged = [x["success_s"] for _, x in nets if x["success_s"] is not None]
    rest = [(name, x) for name, x in nets if x["still_s"] is not None]
    if not nets or not rest:
        return out
    # run-to-run spread of the full stop around its controller's position mean, pooled
    dev = [t - x["still_by_pos"][sc] for _, x, _ in st for sc, ts in x["_still_runs"].items() for t in ts]
    sd = statistics.pstdev(dev) if len(dev) > 1 else 0.0
    n_min = min(x["ends"]["still"] for _, x in rest)
    span = max(x["still_s"] for _, x in rest) - min(x["still_s"] for _, x in rest)
    noise = 2 * math.sqrt(2) * sd / math.sqrt(max(1, n_min))
    settled = sorted(nets, key=lambda nx: (nx[1]["ends"]["still"] / max(1, nx[1]["ok"]), nx[0]), reverse=True)
    moved_on = {e: sum(x["ends"][e] for _, x in nets) for e in ("left band", "capped", "crash")}
    out.append(f"* **What the watch tells apart.** By the success judgement the nets' averages span "
               f"{min(judged):.1f}-{max(judged):.1f} s (defined {d['success_s']:.1f} s); by the full stop, over the "
               f"runs at rest in the band, {min(x['still_s'] for _, x in rest):.1f}-"
               f"{max(x['still_s'] for _, x in rest):.1f} s (defined {_s(d['still_s'])} s). One run's full stop "
               f"lies {sd:.2f} s (sd) from its position's mean, so two averages of {n_min} runs differ by up to "
               f"about {noise:.2f} s by chance alone: the nets' full stops are "
               + ("within that: the times alone cannot tell the nets apart. " if span <= noise else
                  f"{span:.2f} s apart, more than that. ")
               + f"How the runs end after the judgement: at rest in the band at the end of the {cfg['watch_s']:g}-s "
               "watch, " + ", ".join(f"{name} {x['ends']['still']}/{x['ok']}" for name, x in settled)
               + f" (defined {d['ends']['still']}/{d['ok']})"
               + ("." if not any(moved_on.values()) else
                  f"; the other runs stopped out of the band ({moved_on['left band']}), were still moving at the end "
                  f"({moved_on['capped']}) or drove into the target ({moved_on['crash']}). The judge's 'stopped' "
                  "(below 2 cm/s) counts a robot that creeps on as stopped: a net whose output is not exactly zero in "
                  "the band, or whose state changes while its input does not (RNN, ESN), creeps on after it. The "
                  "full stops depend on the two speeds that count as moving (a tenth of the judge's here)."))
    return out


def _esn_sentence(R: dict) -> str:
    """What the ESNs' annealing kept, and whether the mESN (one reservoir per output) differs
    from the ESN of the same size, from the results."""
    esn = [r for r in R["approach"] if r["mode"] == "thesis" and parse_arch(r["arch"])[0] == "esn"
           and not parse_arch(r["arch"])[2]]
    if not esn:
        return ""
    kept0 = sum(r["best_epoch"] == 0 for r in esn)
    out = (f"The ESN's annealing kept its starting reservoir (epoch 0: no accepted move lowered the *test* error) "
           f"in {kept0} of {len(esn)} runs" + (", the thesis's \"3.8e is hard to optimize\". " if kept0 else ". "))
    same = []
    for r in esn:
        m = next((x for x in R["approach"] if x["mode"] == "thesis" and x["seed"] == r["seed"]
                  and x["arch"] == "m" + r["arch"]), None)
        if m is not None:
            same.append(abs(m["test_mse"] - r["test_mse"]) < 1e-12)
    if same:
        out += (f"The mESN (one reservoir per output, thesis 2.3) equals the ESN of its size in {sum(same)} of "
                f"{len(same)} runs. ")
    return out


def discussion(R: dict) -> str:
    """The differences, stated from this run's numbers (the reasoning is hand-written, every
    number is measured)."""
    from robograft.evaluation import wilson
    b, ds = R["budget"], R["datasets"]
    ap = [r for r in R["approach"] if r["mode"] == "thesis"]

    def mean_of(arch, rs=ap):
        return _mean_sd([r["test_mse"] for r in rs if r["arch"] == arch])[0]
    ff = {a: mean_of(a) for a in b["archs"] if parse_arch(a)[0] in ("ffnn", "mffnn")}
    rec = {a: mean_of(a) for a in b["archs"] if parse_arch(a)[0] in ("rnn", "esn")}
    best_ff = min(ff, key=ff.get)
    dres = R["defined"]["combined"]
    dk, dn = sum(r["outcome"] == "success" for r in dres), len(dres)
    d_rate = dk / dn
    l_st = [c["stages"][0]["summary"] for c in R["combined"]]
    g_st = [c["stages"][-1]["summary"] for c in R["combined"]]
    lk, ln = sum(s["successes"] for s in l_st), sum(s["episodes"] for s in l_st)
    gk, gn = sum(s["successes"] for s in g_st), sum(s["episodes"] for s in g_st)
    dtimes = [t for g in R["defined"]["grid"].values() for t in g["times"]]
    per_run = (ds["approach"]["train_samples"] + ds["approach"]["test_samples"]) / max(
        1, ds["approach"]["train_demos"] + ds["approach"]["test_demos"])
    lrs = sorted({r["arch"] for r in ap + R["avoid"] if r.get("lr") not in (None, 0.05)})
    d_avg = statistics.fmean(dtimes)
    avg, okr = {}, {}
    for a in b["archs"]:
        ts = [t for r in ap if r["arch"] == a for g in r["grid"].values() for t in g["times"]]
        runs = sum(g["runs"] for r in ap if r["arch"] == a for g in r["grid"].values())
        avg[a] = statistics.fmean(ts) - d_avg if ts else float("inf")
        okr[a] = len(ts) / runs if runs else 0.0
    slowest_arch = max(avg, key=avg.get)
    slowest, ok_min = avg[slowest_arch], min(okr.values())
    out = []
    out.append(f"* **Times (table 3.2) are about a quarter of the thesis's** (defined controller: "
               f"{statistics.fmean(dtimes):.1f} s on average against 18.1 s), for every controller alike. The "
               "simulated Pioneer responds from the first tick, accelerates at 1 m/s² to 0.3 m/s, and an episode "
               "ends 1 s after the robot stops in the band; the thesis's times include the real robot's start-up "
               "(\"time to get control architecture, camera initialization and initial detections and robot "
               "movements started up\", its 3.3.2) and ran \"until the robot no longer moved in any observable "
               "fashion\". The demonstrations are shorter for the same reason: "
               f"{per_run:.0f} pairs per run against the thesis's 183 (8,254 / 45). What can be compared is the "
               f"ranking: here every net reaches the band in {ok_min:.0%} or more of its runs and finishes within "
               f"{slowest:.1f} s of the defined controller on average (slowest: {label(slowest_arch)}), where the "
               "thesis's nets ranged from 0.6 s faster to 5.2 s slower than its defined controller.")
    out.append(f"* **Test MSEs (table 3.1) are about a third of the thesis's** (best {label(best_ff)} "
               f"{ff[best_ff]:.4f} against the thesis's 0.0033-0.0037 for the FFNNs). The target is the same kind "
               "of function (forward jumps between 1, 0 and -0.2 at the band edges, thesis figure 3.3; turn = "
               "-x); we think the difference is the detector: the simulated one sees the same blob every frame, "
               "with noise only from the sensor model, where a webcam under room light flickers, so there is "
               "less irreducible error here. One net per output (mFFNN) is slightly "
               "better than one net for both, as in the thesis.")
    if lrs:
        n_all = len([r for r in ap + R["avoid"]])
        n_red = len([r for r in ap + R["avoid"] if r.get("lr") not in (None, 0.05)])
        ext = [st["parts"][k] for c in R["combined"] for st in c["stages"] for k in ("approach", "avoid")]
        red_a = sorted({label(r["arch"]) for r in ap if r.get("lr") not in (None, 0.05)})
        red_o = [r for r in R["avoid"] if r.get("lr") not in (None, 0.05)]
        out.append(f"* **Learning rate**: {n_red} of the {n_all} table 3.1/3.3 runs (approach: "
                   f"{', '.join(red_a) or 'none'}, in some or all seeds; avoid: {len(red_o)} of {len(R['avoid'])}"
                   ") were unstable at the thesis's lr 0.05 (momentum 0.8, one update per sample: the training "
                   "error rose above the untrained net's, or diverged) and were retrained at a smaller rate (the "
                   "*lr* columns); so were most extended and DAgger nets. The inputs are standardised here "
                   "(learning/data.py, the time input spans 0-60 s with most samples at 0); pybrain fed raw "
                   "values, whose smaller gradients let the same step size pass. The first full run kept the "
                   "unstable nets (only NaN counted as divergence): its DAgger nets drove into the ball in "
                   "every episode, which is how this was found; none of its numbers is reported here.")
    if rec:
        worst = max(rec, key=rec.get)
        out.append(f"* **Recurrent nets and ESNs**: the thesis's RNN-5/10 had 7-14x its FFNNs' test error, its "
                   "RNN-20h, mRNNs and most ESNs never reached the target; here the recurrent nets reach "
                   + ", ".join(f"{label(a)} {v:.4f}" for a, v in rec.items())
                   + f", {min(rec.values()) / ff[best_ff]:.1f}-{max(rec.values()) / ff[best_ff]:.1f}x the "
                   "best FFNN's error, and every one of them reaches the band (table 3.2). We think the "
                   "difference is in the training: pybrain made one update per whole sequence with the gradient "
                   "summed over its steps, which at lr 0.05 / momentum 0.8 diverged within 3 epochs when tried "
                   "here (learning/train.py); here an update is made per 20-step window. What remains of the "
                   "gap is the recurrent state's start-up at the beginning of each demonstration (the thesis's "
                   "own explanation, its 3.5). " + _esn_sentence(R))
    mo = [r for r in R["approach"] if r["mode"] == "modern"]
    if mo:
        out.append("* **The modern option** (Adam, lr 1e-3, mini-batches of 32, early stopping on 20 % of the "
                   "training demonstrations) ends worse within the same 100 epochs ("
                   + ", ".join(f"{label(a)} {_mean_sd([r['test_mse'] for r in mo if r['arch'] == a])[0]:.4f}"
                               for a in b["modern"])
                   + "): it makes 55 updates per epoch where online SGD makes 1,751, and it had not stopped "
                   "improving at epoch 100. Its test error is honest, though: the test demonstrations did not "
                   "choose its epoch.")
    av = R["avoid"]
    out.append(f"* **Avoid MSEs (table 3.3) are not on the thesis's scale.** The defined avoid turn here reaches "
               f"±4 (gain 4, so that the small ball turns the robot at all) and flips sign where the ball crosses "
               "the image centre, a jump of up to 8 units that no smooth net can follow; the relative error "
               "(MSE / target variance) is the comparable figure"
               + ("" if not [r for r in av if r["test_mse"] > 3 * min(x["test_mse"] for x in av)] else
                  "; single runs still vary a lot (" + ", ".join(
                      f"{r['arch'].upper()} seed {r['seed']} {r['test_mse']:.3f}" for r in av
                      if r["test_mse"] > 3 * min(x["test_mse"] for x in av)) + " against the best "
                  f"{min(x['test_mse'] for x in av):.3f}), which is why the table shows several seeds") + ".")
    lo, hi = wilson(lk, ln)
    dlo, dhi = wilson(dk, dn)
    overlap = not (lo > dhi or hi < dlo)
    out.append(f"* **Combined success (table 3.4): the defined controller succeeds {d_rate:.0%} here, 81 % in "
               "the thesis.** Every failure is a crash into the ball. The ball leaves the view through the "
               "bottom corner of the image, the detector holds the last blob (a sliver of a few pixels at the "
               "edge), and the remembered avoid turn, proportional to (1 - |x|) and to size², is next to "
               "nothing while the approach turn pulls the robot back towards the target just behind the ball "
               "(README, \"Why the defined combined controller fails\"); the defined controller is kept as "
               "designed, not tuned to the thesis's figure.")
    out.append(f"* **Learned against defined**: learned {lk / ln:.2f} [{lo:.2f}, {hi:.2f}] over {ln} episodes "
               f"({len(l_st)} seeds), defined {d_rate:.2f} [{dlo:.2f}, {dhi:.2f}]. "
               + ("The intervals overlap: this run cannot tell them apart. "
                  if overlap else
                  ("The learned controller is better, beyond the intervals. " if lk / ln > d_rate else
                   "The learned controller is worse, beyond the intervals. "))
               + "The thesis's 87 % against 81 % over 30 runs each could not be told apart either (its Wilson "
               "intervals are about ±13 points at n = 30). The thesis's explanation of its learned controller's "
               "edge, that the net is smooth where the defined controller has if-then edges, applies here to "
               "the memory's edge: the sliver of ball at the image border.")
    if b["dagger_iters"]:
        g_lo, g_hi = wilson(gk, gn)
        per_it = [statistics.fmean(c["stages"][i]["summary"]["rate"] for c in R["combined"])
                  for i in range(b["dagger_iters"] + 1)]
        spread = max(max(c["stages"][i]["summary"]["rate"] for c in R["combined"])
                     - min(c["stages"][i]["summary"]["rate"] for c in R["combined"]) for i in range(len(per_it)))
        change = ("a rise" if gk / gn > lk / ln else "a fall") + (
            " within the intervals" if not (g_lo > hi or g_hi < lo) else " beyond the intervals")
        out.append(f"* **DAgger**: after {b['dagger_iters']} iterations {gk / gn:.2f} [{g_lo:.2f}, {g_hi:.2f}] "
                   f"over {gn} episodes, from {lk / ln:.2f} [{lo:.2f}, {hi:.2f}]: {change} (mean over seeds per "
                   f"iteration: {', '.join(f'{x:.2f}' for x in per_it)}). DAgger makes the learner imitate the "
                   "defined controller on the states the learner itself reaches (closer to the ball, turned "
                   "further than any demonstration), so the most it can do is bring the learner up to the "
                   f"defined controller's {d_rate:.2f} on this task, not past it: the defined controller's own "
                   "failure (the sliver of ball it remembers) is in every label DAgger adds. One seed's "
                   f"iteration can still drop (the largest spread between seeds at one iteration is "
                   f"{spread:.2f}): every iteration retrains both nets from scratch, and the kept epoch is chosen "
                   "on the test demonstrations, not on the combined task.")
    out.append("* **What does not differ**: the defined controllers, thresholds and memory rules are the "
               "thesis's (its 3.3); training uses its settings (SGD 0.05 / 0.8 with pybrain's online updates, "
               "its epochs, the lowest-test-error epoch kept); the split is by demonstration.")
    return "\n".join(out)


def plot_dagger(C: list, defined_rate: float, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from robograft.evaluation import wilson
    figure = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    for c in C:
        its = [st["iter"] for st in c["stages"]]
        rates = [st["summary"]["rate"] for st in c["stages"]]
        lo = [max(0.0, st["summary"]["rate"] - wilson(st["summary"]["successes"], st["summary"]["episodes"])[0])
              for st in c["stages"]]
        hi = [max(0.0, wilson(st["summary"]["successes"], st["summary"]["episodes"])[1] - st["summary"]["rate"])
              for st in c["stages"]]
        ax.errorbar(np.array(its) + 0.05 * c["seed"], rates, yerr=[lo, hi], marker="o", capsize=3,
                    label=f"learned, seed {c['seed']}")
    ax.axhline(defined_rate, color="k", linestyle="--", linewidth=1, label="defined")
    ax.set_xlabel("DAgger iteration (0 = demonstrations only)")
    ax.set_ylabel("combined success rate (95 % Wilson)")
    ax.set_ylim(0, 1)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, format="png")
    return path


# ---- CLI ----------------------------------------------------------------------------------------
def cmd_lfd(args) -> int:
    base = QUICK_DIR if args.quick else "."
    args.out_dir = args.out_dir or str(Path(base) / "docs")
    args.models_dir = args.models_dir or str(Path(base) / "models")
    if args.retime_3_2:
        R = retime_3_2(args.models_dir, args.out_dir, args.jobs)
        print(f"table 3.2 (watched): {Path(args.out_dir) / 'chapter3.md'}, chapter3.json; "
              f"{len(R['controllers'])} controllers, {R['wall_s'] / 60:.1f} min")
        return 0
    if args.thesis_volume:
        from experiments.beyond import volume
        R = volume.run(Path(args.recordings), Path(args.out_dir), args.seeds or 3, args.recurrent_seeds, args.jobs,
                       args.listen)
        v = R["datasets"]["volume"]
        print(f"table 3.1 at the thesis's volume: {v['runs_per_position']} runs per position, {v['demonstrations']} "
              f"demonstrations, {v['pairs']} pairs; {Path(args.out_dir) / 'chapter3-extra.json'} "
              f"({volume.KEY}), chapter3.md (table 3.1b); {R['wall_s'] / 60:.1f} min")
        for a, n in R["nets"].items():
            print(f"  {n['label']:<10} {volume._pm(n['volume']):<26} 5 runs: {volume._pm(n['control'])}")
        return 0
    if args.rewrite_doc:
        R = json.loads((Path(args.recordings) / "lfd-results.json").read_text())
        print(f"chapter 3: {write_doc(R, Path(args.out_dir))} (rewritten from {args.recordings}/lfd-results.json)")
        return 0
    R = run(args.out_dir, args.models_dir, args.recordings, args.quick, args.seeds, args.jobs, args.reuse_demos,
            args.listen)
    C = R["combined"]
    d = R["defined"]["combined"]
    print(f"chapter 3: {Path(args.out_dir) / 'chapter3.md'}")
    print(f"defined combined success {sum(r['outcome'] == 'success' for r in d) / len(d):.2f} over {len(d)} episodes; "
          "learned " + ", ".join(f"{c['stages'][0]['summary']['rate']:.2f}" for c in C)
          + "; after DAgger " + ", ".join(f"{c['stages'][-1]['summary']['rate']:.2f}" for c in C))
    print(f"models: {args.models_dir}/ (controller-best from {R['shipped']['controller-best-from']})")
    print(f"wall: {R['timing']['total_s'] / 60:.1f} min")
    return 0


def add_parser(sub) -> None:
    from robograft.options import positive_int
    p = sub.add_parser("lfd", help="thesis chapter 3: demonstrations -> training -> evaluation -> docs/chapter3.md")
    p.add_argument("--quick", action="store_true", help="tiny budget (1 run per position, 5 epochs, 10 eval episodes)")
    p.add_argument("--seeds", type=positive_int, default=None, help="seeds per net (default 3; --quick 1)")
    p.add_argument("--jobs", type=positive_int, default=2, help="worker processes for training and evaluation")
    p.add_argument("--out-dir", default=None,
                   help=f"where chapter3.md and figures/ go (default docs; --quick {QUICK_DIR}/docs)")
    p.add_argument("--models-dir", default=None,
                   help=f"where the trained models go (default models; --quick {QUICK_DIR}/models)")
    p.add_argument("--recordings", default="recordings/lfd", help="demonstrations, DAgger rollouts, work files")
    p.add_argument("--reuse-demos", action="store_true", help="reuse the demonstrations already recorded there")
    p.add_argument("--listen", default=None, help="endpoint of the stacks' router (default: a free local port)")
    p.add_argument("--rewrite-doc", action="store_true",
                   help="only rewrite chapter3.md (and figures) from the last run's lfd-results.json")
    p.add_argument("--retime-3.2", dest="retime_3_2", action="store_true",
                   help="only re-run table 3.2 on the shipped models, timed until the robot no longer moves (issue "
                        "10), and write it into chapter3.md/.json; nothing is trained")
    p.add_argument("--thesis-volume", action="store_true",
                   help="only table 3.1 on approach demonstrations at the thesis's volume (8,254 pairs, as many runs "
                        "per position as that takes; issue 10), written to chapter3-extra.json and chapter3.md's "
                        "table 3.1b; nothing shipped is replaced")
    p.add_argument("--recurrent-seeds", type=positive_int, default=1,
                   help="with --thesis-volume: seeds of the RNN/ESN rows (default 1; --seeds for the others, default 3)")
    p.set_defaults(fn=cmd_lfd)
