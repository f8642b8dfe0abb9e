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
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from experiments.common import QUICK_DIR  # where a --quick run writes unless told otherwise
from experiments.ch3.lfd_kit import (A4, A5, APPROACH_EVAL_INDEX, BLAS_ENV, DAGGER_INDEX, O4, O5, OUT, THESIS,
                                 Budget, _jsonable, _mean_sd, _tick, label, parse_arch, run_tasks, train_arch, watch_config)
from experiments.ch3.lfd_report import WATCH_BEGIN, WATCH_END, watch_tables, write_doc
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
