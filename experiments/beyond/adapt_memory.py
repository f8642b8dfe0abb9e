"""`robograft adapt-memory`: an input adapter that learns visibility and memory itself (issue 10
item 3), the learned alternative to the hand-written `PioneerHold` rule of services/adapter.py.

  robograft adapt-memory [--quick] [--hidden 10,20] [--seeds 0] [--calibration DIR] [--jobs 2]

The feed-forward adapters of thesis 4.3.1 (`robograft adapt`) map one Nao observation to one
Pioneer observation; whether the adapted object is visible, and what is held while it is not,
is decided after them by `PioneerHold` (visible only while the Nao sees it, else the last
adapted values). The thesis set out to learn such things, not to model them. Here one Elman
RNN per object (thesis 2.3.2) reads the Nao's observation stream, x, y, size, yaw, pitch,
visible and time (seconds since the Nao last saw it), and is trained to say what the Pioneer's
detector reports at the same place: x, y, size and visible, the Pioneer's visible included
(it sees the object or not whatever the Nao's head does). The two nets are saved as one model
(a `concat` composite, `visibility` "learned" in its json), which the adapter service and the
pipeline load like any other `--model models/...`; numpy at run time, the RNN's state reset
at every episode.

Data: the chapter 4 calibration (`robograft calibrate`, 4.3.2), each position's Nao sweep as
one sequence in the order the head visited the angles, each frame paired with the Pioneer's
i mod n-th observation there. One label is changed: rows in which the Nao has not yet seen the
object at that position say "not visible, zeros", what a Pioneer that never saw it reports.
The Pioneer there may well see it (looking down it sees the ball at once, the Nao looks up
first), but nothing in the Nao's stream can tell, and a net taught to guess there says
"visible, ahead" for a ball the Nao has never seen: the very failure `PioneerHold` was added
for (docs/chapter4.md).

Training: Adam, truncated BPTT, the epoch chosen on 3 training positions held out (modern
mode of learning/train.py): the test positions are only reported. Candidates (hidden sizes x
seeds) are then compared in closed loop, the Nao running the combined task in-process with the
defined controller and the modelled action mapper, on `combined_val`; the one with the highest
success there is `models/adapter-memory` (its json has `selected_on`), and its rate, beside
`models/adapter-best` (PioneerHold), on `combined_report`, episodes no choice used.

Writes docs/chapter4-memory.json (every number) and the section "A learned alternative to
PioneerHold" of docs/chapter4.md, and docs/figures/ch4-memory-size.png.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from experiments.common import QUICK_DIR
from experiments.ch4 import calibrate as cal_mod
from experiments.beyond.adapt_memory_report import patch_doc, section

NAO_IN = ("x", "y", "size", "yaw", "pitch", "visible", "time")
PIO_OUT = ("x", "y", "size", "visible")
OBJECTS = ("target", "obstacle")


VARIANTS = ("calibration", "moving", "moving-time")
"""what a candidate learns from, and whether it says `time`:
calibration  the calibration's sweeps only (4.3.2); time passes through from the Nao
moving       the sweeps and the moving calibration (both robots' views along closed-loop paths)
moving-time  the same data; the net also says the Pioneer's `time` (seconds since it last saw)"""


@dataclass(frozen=True)
class MemoryConfig:
    variants: tuple = VARIANTS
    hidden: tuple = (20,)
    """RNN hidden units per object (the candidates: variants x hidden x seeds)"""
    seeds: tuple = (0,)
    """training seeds per hidden size (each a candidate)"""
    epochs: int = 100
    patience: int = 15
    """epochs without a lower validation error before stopping"""
    bptt_len: int = 50
    """steps per truncated-BPTT window (5 s at 0.1 s a frame)"""
    adam_lr: float = 3e-3
    val_demos: int = 3
    """calibration positions held out to choose the epoch (and 20 % of the moving episodes)"""
    moving_sets: tuple = (("combined", 10), ("approach", 3), ("avoid", 3))
    """(scenario set, episodes a scenario) driven for the moving calibration: the training sets
    of chapter 3, none of combined_val / combined_report"""
    moving_driver: str = "models/adapter-best"
    """the adapter that drives the Nao while the moving calibration records"""
    dagger_rounds: int = 1
    dagger_variants: tuple = ("moving",)
    """rounds in which each moving candidate drives the Nao itself over the same scenarios, the
    episodes are added to its data (labelled by the Pioneer's detector, as before) and it is
    trained again (DAgger): the states its own mistakes lead to, which another driver never
    visits (the first driver rarely walks head-on into the notebook; the net never learned
    what the Pioneer sees there)"""
    val_scenarios: str = "combined_val"
    val_indices: tuple = (0, 1, 2)
    report_scenarios: str = "combined_report"
    report_indices: tuple = (0, 1, 2, 3, 4)
    scenario_limit: int | None = None
    jobs: int = 2
    baseline: str = "models/adapter-best"
    """the feed-forward adapters behind PioneerHold, compared on the same episodes"""


QUICK = MemoryConfig(hidden=(10,), epochs=8, moving_sets=(("combined", 1),), val_indices=(0,), report_indices=(0,),
                     scenario_limit=4)


# ---- data -------------------------------------------------------------------------------------
def sequences(cal: dict, obj: str, split: str, relabel_unseen: bool = True, outputs: tuple = PIO_OUT) -> list[dict]:
    """One demonstration per position of `split`: the Nao's stream (NAO_IN) and the Pioneer's
    report at the same place (PIO_OUT), rows in sweep order; before the Nao's first sight of
    the object, the target is "not visible, zeros" (relabel_unseen)."""
    out = []
    for n, p in cal.items():
        if p.split != split or not p.nao:
            continue
        rows = cal_mod.pairs(cal, numbers=[n])
        X = np.array([[float(d[obj][f]) for f in NAO_IN] for d, *_ in rows])
        Y = np.array([[float(pio[obj][f]) for f in outputs] for _, _, pio, _ in rows])
        if relabel_unseen:
            seen = np.maximum.accumulate(X[:, NAO_IN.index("visible")] > 0)
            Y[~seen] = 0.0
            if "time" in outputs:
                from services.adapter import TIME_CAP
                Y[~seen, outputs.index("time")] = TIME_CAP
        out.append({"demo": f"{obj}-{n}", "X": X, "Y": Y})
    return out


_COLLECT = None


def _collect_init(driver: str) -> None:
    global _COLLECT
    from robograft.pipeline import Pipeline
    _COLLECT = Pipeline("nao", "defined", "combined", adapter=driver)


def _collect_episode(task) -> dict:
    """One closed-loop Nao episode; per tick the Nao's observation and what the Pioneer's
    detector reports through a Pioneer camera at the Nao's body pose (the episode judge's)."""
    from services.detector import Detector
    from sim.scenario import parse
    sc, i = task
    s = parse({"scenarios": [sc]})[0]
    det = Detector("pioneer")
    nao, pio = [], []

    def on_tick(ep, img, obs, dec, cmd):
        frame = ep.judge_camera.render(ep.judge_pose(), ep.world.background, ep.world.objects, True, None)
        nao.append(obs)
        pio.append(det.step(frame, ep.t))
    r = _COLLECT.run(s, i, on_tick=on_tick)
    return {"demo": f"{s.name}#{i}", "outcome": r.outcome, "nao": nao, "pioneer": pio}


def moving_calibration(cfg: MemoryConfig, progress: bool = True, driver: str | None = None) -> list[dict]:
    """The moving calibration: closed-loop episodes of the Nao (driven by `driver`, default
    cfg.moving_driver) with both robots' observations of every tick."""
    from tqdm import tqdm

    from robograft import pool
    from sim import scenario as scenario_mod
    tasks = [(sc.to_dict(), i) for name, n in cfg.moving_sets for sc in scenario_mod.load(name) for i in range(n)]
    bar = tqdm(total=len(tasks), desc="moving calibration", unit="ep", disable=not progress, file=sys.stderr,
               leave=False)
    try:
        return pool.current(max(1, cfg.jobs)).map(_collect_episode, tasks, init=_collect_init,
                                                  initargs=(driver or cfg.moving_driver,), done=lambda i, d: bar.update())
    finally:
        bar.close()


def moving_sequences(eps: list[dict], obj: str, outputs: tuple) -> list[dict]:
    return [{"demo": f"{obj}-{e['demo']}", "X": np.array([[float(o[obj][f]) for f in NAO_IN] for o in e["nao"]]),
             "Y": np.array([[float(o[obj][f]) for f in outputs] for o in e["pioneer"]])} for e in eps]


def train_object(cal: dict, obj: str, hidden: int, seed: int, cfg: MemoryConfig, recording: str, variant: str,
                 moving: list | None = None):
    from learning.data import split_demos
    from learning.train import TrainConfig, train_policy
    outs = PIO_OUT + (("time",) if variant == "moving-time" else ())
    tr, te = sequences(cal, obj, "train", outputs=outs), sequences(cal, obj, "test", outputs=outs)
    val_ids = None
    if variant != "calibration":
        mv = moving_sequences(moving, obj, outs)
        mv_tr, mv_val = split_demos(mv, n_test=max(1, round(0.2 * len(mv))), seed=seed)
        cal_tr, cal_val = split_demos(tr, n_test=cfg.val_demos, seed=seed)
        tr = cal_tr + mv_tr + cal_val + mv_val
        val_ids = [d["demo"] for d in cal_val + mv_val]
    tc = TrainConfig(family="rnn", hidden=hidden, mode="modern", epochs=cfg.epochs, patience=cfg.patience,
                     bptt_len=cfg.bptt_len, adam_lr=cfg.adam_lr, val_demos=cfg.val_demos, seed=seed, progress=False)
    if val_ids is not None:
        tc = replace(tc, val_demos=len(val_ids), val_ids=tuple(val_ids))
    return train_policy(tr, te, input_fields=[f"{obj}.{f}" for f in NAO_IN],
                        output_fields=[f"{obj}.{f}" for f in outs], recordings=[recording], config=tc)


def _train_job(job: dict) -> dict:
    """Both objects' nets of one candidate (in a worker process), saved as one model."""
    from learning.policy import make_composite, save_policy
    cfg = MemoryConfig(**job["cfg"])
    t0 = time.monotonic()
    parts, info = [], {}
    # Episodes of the same scenario and index in several rounds are other episodes: ids by file.
    moving = [{**e, "demo": f"{e['demo']}@{k}"} for k, f in enumerate(job.get("moving") or [])
              for e in json.loads(Path(f).read_text())] or None
    for obj in OBJECTS:
        cal = cal_mod.load_calibration(job["mcap"][obj])
        res = train_object(cal, obj, job["hidden"], job["seed"], cfg, job["mcap"][obj], job["variant"], moving)
        pol = res.policy
        hist = pol.meta.pop("history", {})
        info[obj] = {"best_epoch": res.best_epoch, "epochs_run": hist["epoch"][-1], "train_mse": pol.meta["train_mse"],
                     "val_mse": pol.meta.get("val_mse"), "test_mse": pol.meta["test_mse"],
                     "val_demos": pol.meta["demos"]["val"], "train_demos": len(pol.meta["demos"]["train"]),
                     "history": hist}
        parts.append(pol)
    comp = make_composite("concat", parts, meta={"name": job["name"]})
    save_policy(comp, job["save"], meta_extra={
        "kind": "adapter", "name": job["name"], "visibility": "learned", "variant": job["variant"],
        "time_passes_through": job["variant"] != "moving-time",
        "family_of_parts": "rnn", "hidden": job["hidden"], "seed": job["seed"],
        "training": {k: v for k, v in asdict(cfg).items() if k in ("epochs", "patience", "bptt_len", "adam_lr",
                                                                    "val_demos", "moving_sets", "moving_driver")},
        "relabel": "calibration rows before the Nao's first sight of the object: not visible, zeros",
        "per_object": {o: {k: v for k, v in d.items() if k != "history"} for o, d in info.items()},
        "dagger_round": job.get("round", 0),
        "recordings": list(job["mcap"].values()) + list(job.get("moving") or [])})
    return {"name": job["name"], "variant": job["variant"], "hidden": job["hidden"], "seed": job["seed"],
            "path": job["save"], "objects": info, "seconds": round(time.monotonic() - t0, 1),
            "round": job.get("round", 0), "moving_files": list(job.get("moving") or [])}


def train_candidates(cfg: MemoryConfig, mcap: dict, work: Path, progress: bool = True) -> dict:
    moving = None
    if any(v != "calibration" for v in cfg.variants):
        moving = work / "moving-calibration.json"
        key = json.dumps({"moving_sets": [list(x) for x in cfg.moving_sets], "driver": cfg.moving_driver,
                          "driver_sha": _sha(cfg.moving_driver)}, sort_keys=True)
        side = moving.with_suffix(".key")
        if not (moving.exists() and side.exists() and side.read_text() == key):
            moving.write_text(json.dumps(moving_calibration(cfg, progress)))
            side.write_text(key)
    jobs = [{"name": f"memory-{v}-{h}-s{s}", "variant": v, "hidden": h, "seed": s, "mcap": mcap,
             "moving": [str(moving)] if moving and v != "calibration" else None,
             "save": str(work / f"memory-{v}-{h}-s{s}"), "cfg": asdict(cfg), "round": 0}
            for v in cfg.variants for h in cfg.hidden for s in cfg.seeds]
    out = _run_jobs(jobs, cfg, progress, "memory adapters")
    for rnd in range(1, cfg.dagger_rounds + 1):
        again = []
        for j in jobs:
            if j["variant"] not in cfg.dagger_variants:
                continue
            name = f"{j['name']}-r{rnd}"
            f = work / f"moving-calibration-{name}.json"
            f.write_text(json.dumps(moving_calibration(cfg, progress, driver=out[j["name"]]["path"])))
            again.append({**j, "name": name, "moving": j["moving"] + [str(f)], "save": str(work / name), "round": rnd})
        out.update(_run_jobs(again, cfg, progress, f"memory adapters, DAgger round {rnd}"))
        jobs = [j for j in jobs if j["variant"] not in cfg.dagger_variants] + again
    # The candidates: the calibration-only nets and each moving net after its last round.
    final = {j["name"] for j in jobs}
    for name, r in out.items():
        r["candidate"] = name in final
    return dict(sorted(out.items()))


def _sha(stem: str) -> str:
    import hashlib
    p = Path(stem).with_suffix(".pt")
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16] if p.exists() else str(stem)


def _job_key(job: dict) -> str:
    """What a trained net depends on: the job (config, data files by content), not when it ran."""
    import hashlib
    files = {f: hashlib.sha256(Path(f).read_bytes()).hexdigest()[:16] for f in
             list(job["mcap"].values()) + list(job.get("moving") or [])}
    train = {k: job["cfg"][k] for k in ("epochs", "patience", "bptt_len", "adam_lr", "val_demos")}
    rest = {k: v for k, v in job.items() if k not in ("save", "cfg")}
    return json.dumps({**rest, "training": train, "files": files}, sort_keys=True, default=str)


def _run_jobs(jobs: list, cfg: MemoryConfig, progress: bool, desc: str) -> dict:
    """Train the jobs' nets; a net trained before from the same job and data is kept
    (<save>.job.json beside it holds the job and its summary)."""
    from tqdm import tqdm

    from robograft import pool
    out, todo = {}, []
    for j in jobs:
        side = Path(j["save"] + ".job.json")
        key = _job_key(j)
        if side.exists() and Path(j["save"] + ".pt").exists():
            d = json.loads(side.read_text())
            if d.get("key") == key:
                out[j["name"]] = {**d["summary"], "reused": True}
                continue
        todo.append((j, key))
    jobs = [j for j, _ in todo]
    keys = {j["name"]: k for j, k in todo}

    def keep(r):
        Path(r["path"] + ".job.json").write_text(json.dumps({"key": keys[r["name"]], "summary": r}))
        out[r["name"]] = r
    bar = tqdm(total=len(jobs), desc=desc, unit="net", disable=not progress, file=sys.stderr, leave=False)
    def done(i, r):
        keep(r)
        bar.update()
    try:
        pool.current(max(1, cfg.jobs)).map(_train_job, jobs, done=done)
    finally:
        bar.close()
    return out


# ---- open loop: table 4.1's error, on the test positions --------------------------------------
def open_loop(cal_by_obj: dict, spec: str) -> dict:
    """Per object, MSE of the adapted (x, y, size, visible) against the Pioneer's, each test
    position run as one sequence from a reset adapter: against the Pioneer's report as
    recorded (table 4.1's target) and against the relabelled one (never-seen rows zeros)."""
    from services.adapter import Adapter
    ad = Adapter(spec)
    out = {}
    for obj, cal in cal_by_obj.items():
        raw, rel, vis_agree = [], [], []
        for n, p in cal.items():
            if p.split != "test":
                continue
            ad.reset()
            seen = False
            for d, _, pio, _ in cal_mod.pairs(cal, numbers=[n]):
                a = ad.step(d)[obj]
                seen = seen or bool(d[obj]["visible"])
                e = [(float(a[f]) - float(pio[obj][f])) ** 2 for f in PIO_OUT]
                raw.append(e)
                rel.append(e if seen else [float(a[f]) ** 2 for f in PIO_OUT])
                vis_agree.append(int(a["visible"]) == int(pio[obj]["visible"]))
        raw, rel = np.array(raw), np.array(rel)
        out[obj] = {"mse": float(raw.mean()), "mse_per_field": dict(zip(PIO_OUT, map(float, raw.mean(0)))),
                    "mse_relabelled": float(rel.mean()), "visible_agrees": float(np.mean(vis_agree)),
                    "observations": len(raw)}
    return out


# ---- closed loop -------------------------------------------------------------------------------
def _plan(cfg: MemoryConfig, which: str) -> list:
    from experiments.common.evaluate import plan
    name, idx = ((cfg.val_scenarios, cfg.val_indices) if which == "val" else (cfg.report_scenarios, cfg.report_indices))
    return plan(name, idx, cfg.scenario_limit)


def closed_loop(adapter: str, tasks: list, cfg: MemoryConfig, progress: bool, desc: str,
                controller: str = "defined") -> dict:
    from experiments.common.evaluate import Row, run_row
    from experiments.common.evaluate import summary as _summary
    t0 = time.monotonic()
    eps = run_row(Row("nao", controller, adapter), tasks, jobs=cfg.jobs, progress=progress, desc=desc)
    s = _summary(eps)
    s["crash_with"] = {w: sum(1 for e in eps if e.get("crash_with") == w) for w in
                       sorted({e.get("crash_with") for e in eps if e.get("crash_with")})}
    s["wall_s"] = round(time.monotonic() - t0, 1)
    return {"summary": s, "episodes": eps}


def size_trace(adapter: str, scenarios: str = "approach", limit: int | None = None) -> dict:
    """The adapted target size against the geometric adapter's, tick by tick, where the Nao
    sees the notebook, over the approach starts (defined approach controller driving with
    `adapter`): does the learned size saturate as the Nao gets close?"""
    from robograft.pipeline import Pipeline
    from services.adapter import Adapter
    from sim import scenario as scenario_mod
    pipe = Pipeline("nao", "defined", "approach", adapter=adapter)
    twin, geo = Adapter(adapter), Adapter("geometric")
    rows, outcomes = [], {}
    for s in scenario_mod.load(scenarios)[:limit]:
        twin.reset()
        geo.reset()

        def on_tick(ep, img, obs, dec, cmd):
            a, g = twin.step(obs)["target"], geo.step(obs)["target"]
            if obs["target"]["visible"]:
                rows.append((ep.distance_to_target(), a["size"], g["size"], ep.fraction("target", pioneer_eyes=True)))
        r = pipe.run(s, 0, on_tick=on_tick)
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
    R = np.array(rows).reshape(-1, 4)
    near = R[:, 0] < np.quantile(R[:, 0], 0.1) if len(R) else np.zeros(0, bool)
    return {"outcomes": outcomes, "ticks": len(R), "rows": R.tolist(),
            "max_size": float(R[:, 1].max()) if len(R) else None,
            "nearest_decile": {"distance_max": float(R[near, 0].max()) if near.any() else None,
                               "adapted_mean": float(R[near, 1].mean()) if near.any() else None,
                               "geometric_mean": float(R[near, 2].mean()) if near.any() else None,
                               "pioneer_eyes_mean": float(R[near, 3].mean()) if near.any() else None}}


def shared_observations(specs: dict, driver: str, scenarios: str, indices, limit: int | None = None) -> dict:
    """Every adapter in `specs` on the same observations: the Nao driven by `driver` (defined
    controller, combined task), each adapter a twin stepping through the Nao's observations of
    every tick, beside what the Pioneer's detector reports through a Pioneer camera at the Nao's
    body pose. Per adapter: how often its `visible` is the Pioneer's, per object; and its target
    size where the Pioneer's camera sees the notebook large (near it), by the Pioneer's size."""
    from robograft.pipeline import Pipeline
    from services.adapter import Adapter
    from services.detector import Detector
    from sim import scenario as scenario_mod
    pipe = Pipeline("nao", "defined", "combined", adapter=driver)
    twins = {k: Adapter(v) for k, v in specs.items()}
    det = Detector("pioneer")
    agree = {k: {o: [] for o in OBJECTS} for k in specs}
    near = {k: [] for k in specs}
    bins = (0.35, 0.5, 0.65, 1.01)
    episodes = 0
    for sc in scenario_mod.load(scenarios)[:limit]:
        for i in indices:
            for t in twins.values():
                t.reset()
            det.reset()

            def on_tick(ep, img, obs, dec, cmd):
                frame = ep.judge_camera.render(ep.judge_pose(), ep.world.background, ep.world.objects, True, None)
                pio = det.step(frame, ep.t)
                for k, t in twins.items():
                    a = t.step(obs)
                    for o in OBJECTS:
                        agree[k][o].append(a[o]["visible"] == pio[o]["visible"])
                    if pio["target"]["visible"] and pio["target"]["size"] >= bins[0]:
                        near[k].append((pio["target"]["size"], a["target"]["size"]))
            pipe.run(sc, i, on_tick=on_tick)
            episodes += 1
    out = {"driver": driver, "scenarios": scenarios, "indices": list(indices), "episodes": episodes, "adapters": {}}
    for k in specs:
        N = np.array(near[k]).reshape(-1, 2)
        by_bin = {}
        for lo, hi in zip(bins, bins[1:]):
            m = (N[:, 0] >= lo) & (N[:, 0] < hi)
            by_bin[f"{lo:.2f}-{min(hi, 1.0):.2f}"] = {"ticks": int(m.sum()),
                                                     "pioneer_mean": float(N[m, 0].mean()) if m.any() else None,
                                                     "adapted_mean": float(N[m, 1].mean()) if m.any() else None}
        out["adapters"][k] = {"visible_agrees": {o: float(np.mean(v)) for o, v in agree[k].items()},
                              "ticks": len(agree[k]["target"]), "target_size_near": by_bin}
    return out


def plot_sizes(traces: dict, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.2))
    first = next(iter(traces.values()))
    R0 = np.array(first["rows"]).reshape(-1, 4)
    if len(R0):
        ax.scatter(R0[:, 0], R0[:, 3], s=4, c="k", alpha=0.35, label="the Pioneer's camera at the Nao's pose")
        ax.scatter(R0[:, 0], R0[:, 2], s=4, c="tab:green", alpha=0.35, label="geometric adapter")
    for (label, tr), c in zip(traces.items(), ("tab:red", "tab:blue", "tab:orange")):
        R = np.array(tr["rows"]).reshape(-1, 4)
        if len(R):
            ax.scatter(R[:, 0], R[:, 1], s=4, c=c, alpha=0.5, label=f"{label} (its own run)")
    ax.axhspan(0.35, 0.50, color="0.85", zorder=0, label="approach band (stop)")
    ax.set_xlabel("camera distance to the notebook's face (m)")
    ax.set_ylabel("adapted target size")
    ax.set_title("Adapted notebook size as the Nao approaches (9 approach starts)", fontsize=10)
    ax.legend(fontsize=7, markerscale=3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---- the run -------------------------------------------------------------------------------------
def run(cfg: MemoryConfig, calibration: Path, models_dir: Path, docs_dir: Path, quick: bool, progress: bool = True
        ) -> dict:
    from experiments.common.evaluate import episode_seeds
    from experiments.common.shipping import ship
    t_start = time.monotonic()
    mcap = {o: str(calibration / f"calibration-{o}.mcap") for o in OBJECTS}
    missing = [p for p in mcap.values() if not Path(p).exists()]
    if missing:
        raise SystemExit(f"no calibration at {missing}: run `robograft calibrate{' --quick' if quick else ''}` first")
    work = Path(QUICK_DIR if quick else "recordings") / "adapt-memory"
    work.mkdir(parents=True, exist_ok=True)
    R: dict = {"config": asdict(cfg), "calibration": mcap, "quick": quick, "timing": {}}
    t0 = time.monotonic()
    R["training"] = train_candidates(cfg, mcap, work, progress)
    R["timing"]["training_s"] = round(time.monotonic() - t0, 1)
    cal_by_obj = {o: cal_mod.load_calibration(p) for o, p in mcap.items()}
    cands = {name: r["path"] for name, r in R["training"].items() if r.get("candidate", True)}
    specs = {**cands, "adapter-best (PioneerHold)": cfg.baseline, "geometric": "geometric"}
    t0 = time.monotonic()
    R["open_loop"] = {label: open_loop(cal_by_obj, spec) for label, spec in specs.items()}
    R["timing"]["open_loop_s"] = round(time.monotonic() - t0, 1)
    # Choose on validation episodes only.
    t0 = time.monotonic()
    val_tasks = _plan(cfg, "val")
    R["validation"] = {label: closed_loop(spec, val_tasks, cfg, progress, f"val {label}")["summary"]
                       for label, spec in {**cands, "adapter-best (PioneerHold)": cfg.baseline}.items()}
    R["timing"]["validation_s"] = round(time.monotonic() - t0, 1)
    rates = {n: R["validation"][n]["rate"] for n in cands}
    chosen = max(cands, key=lambda n: (rates[n], -list(cands).index(n)))
    sel = {"scenarios": cfg.val_scenarios, "indices": list(cfg.val_indices), "scenario_limit": cfg.scenario_limit,
           "episode_seeds": episode_seeds(cfg.val_scenarios, cfg.val_indices, cfg.scenario_limit),
           "metric": "success rate, Nao, combined behaviour, defined controller, modelled mapper",
           "value": rates[chosen], "candidates": rates, "chosen": chosen,
           "never_used_for": f"any reported rate ({cfg.report_scenarios})"}
    R["chosen"] = {"from": chosen, "selected_on": sel}
    dst = (Path(QUICK_DIR) / "models" if quick else models_dir) / "adapter-memory"
    dst.parent.mkdir(parents=True, exist_ok=True)
    ship(cands[chosen], dst, sel)
    R["chosen"]["path"] = str(dst)
    # Report on episodes no choice used.
    t0 = time.monotonic()
    rep_tasks = _plan(cfg, "report")
    R["report"] = {}
    for label, spec in (("adapter-memory (learned visibility)", str(dst)), ("adapter-best (PioneerHold)", cfg.baseline),
                        ("geometric", "geometric")):
        r = closed_loop(spec, rep_tasks, cfg, progress, f"report {label}")
        R["report"][label] = r["summary"]
        R["report"][label]["outcome_by_episode"] = [e["outcome"] for e in r["episodes"]]
    R["timing"]["report_s"] = round(time.monotonic() - t0, 1)
    R["report_plan"] = {"scenarios": cfg.report_scenarios, "indices": list(cfg.report_indices),
                        "scenario_limit": cfg.scenario_limit}
    R["paired"] = paired(R["report"]["adapter-memory (learned visibility)"]["outcome_by_episode"],
                         R["report"]["adapter-best (PioneerHold)"]["outcome_by_episode"])
    t0 = time.monotonic()
    lim = 3 if quick else None
    R["size_trace"] = {"adapter-memory": size_trace(str(dst), limit=lim),
                       "adapter-best (PioneerHold)": size_trace(cfg.baseline, limit=lim)}
    R["timing"]["size_trace_s"] = round(time.monotonic() - t0, 1)
    t0 = time.monotonic()
    R["shared"] = shared_observations({"adapter-memory": str(dst), "adapter-best (PioneerHold)": cfg.baseline,
                                       "geometric": "geometric"}, cfg.baseline, cfg.report_scenarios, (0,),
                                      4 if quick else None)
    R["timing"]["shared_s"] = round(time.monotonic() - t0, 1)
    R["timing"]["total_s"] = round(time.monotonic() - t_start, 1)
    out_docs = Path(QUICK_DIR) / "docs" if quick else docs_dir
    plot_sizes({k: v for k, v in R["size_trace"].items()}, out_docs / "figures" / "ch4-memory-size.png")
    slim = json.loads(json.dumps(R))
    for v in slim["size_trace"].values():
        v.pop("rows")
    for v in slim["training"].values():
        for o in v["objects"].values():
            o["history"] = {k: [round(x, 6) for x in vals] for k, vals in o["history"].items()}
    (out_docs / "chapter4-memory.json").write_text(json.dumps(slim, indent=1) + "\n")
    return slim


def write_docs(R: dict, docs_dir: Path) -> None:
    from experiments.ch4.adapt import thesis_values
    md = docs_dir / "chapter4.md"
    if md.exists():
        patch_doc(md, section(R, thesis_values()["table41"]))


def paired(a: list, b: list) -> dict:
    """Episode by episode (the same seeds): successes of one only, and an exact two-sided
    McNemar (sign) test on the discordant pairs. Both runs hold the same episodes, all of them:
    a pairing over the shorter would drop the other's last episodes unseen."""
    if len(a) != len(b):
        raise ValueError(f"paired runs hold {len(a)} and {len(b)} episodes: not the same episodes")
    ab = sum(1 for x, y in zip(a, b, strict=True) if x == "success" and y != "success")
    ba = sum(1 for x, y in zip(a, b, strict=True) if x != "success" and y == "success")
    n = ab + ba
    p = min(1.0, 2 * sum(math.comb(n, k) for k in range(0, min(ab, ba) + 1)) / 2 ** n) if n else 1.0
    return {"only_first": ab, "only_second": ba, "mcnemar_p": p, "episodes": len(a)}


def cmd_adapt_memory(args) -> int:
    if args.controller_rows:
        # The migration with the learned combined controller (models/controller-best) on the report
        # episodes: measured only, nothing is chosen on it.
        f = Path(args.out_dir) / "chapter4-memory.json"
        R = json.loads(f.read_text())
        c = MemoryConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in R["config"].items()
                            if k in MemoryConfig.__dataclass_fields__})
        c = replace(c, jobs=args.jobs)
        tasks = _plan(c, "report")
        R["report_controller_best"] = {}
        runs = {}
        for label, spec in (("adapter-memory (learned visibility)", R["chosen"]["path"]),
                            ("adapter-best (PioneerHold)", c.baseline)):
            r = closed_loop(spec, tasks, c, True, f"controller-best, {label}", controller="models/controller-best")
            R["report_controller_best"][label] = r["summary"]
            runs[label] = [e["outcome"] for e in r["episodes"]]
        R["report_controller_best_paired"] = paired(*runs.values())
        f.write_text(json.dumps(R, indent=1) + "\n")
        args.report_only = True
    if args.shared_only:
        f = Path(args.out_dir) / "chapter4-memory.json"
        R = json.loads(f.read_text())
        c = MemoryConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in R["config"].items()
                            if k in MemoryConfig.__dataclass_fields__})
        t0 = time.monotonic()
        R["shared"] = shared_observations({"adapter-memory": R["chosen"]["path"], "adapter-best (PioneerHold)": c.baseline,
                                           "geometric": "geometric"}, c.baseline, c.report_scenarios, (0,))
        R["timing"]["shared_s"] = round(time.monotonic() - t0, 1)
        traces = {"adapter-memory": size_trace(R["chosen"]["path"]), "adapter-best (PioneerHold)": size_trace(c.baseline)}
        plot_sizes(traces, Path(args.out_dir) / "figures" / "ch4-memory-size.png")
        for k, v in traces.items():
            v.pop("rows")
            assert v == R["size_trace"][k], (k, "the size traces came out other than the run's")
        f.write_text(json.dumps(R, indent=1) + "\n")
        args.report_only = True
    if args.report_only:
        write_docs(json.loads((Path(args.out_dir) / "chapter4-memory.json").read_text()), Path(args.out_dir))
        print(f"{Path(args.out_dir) / 'chapter4.md'}: section rewritten")
        return 0
    cfg = QUICK if args.quick else MemoryConfig()
    if args.hidden:
        cfg = replace(cfg, hidden=tuple(int(h) for h in args.hidden.split(",")))
    if args.seeds:
        cfg = replace(cfg, seeds=tuple(int(s) for s in args.seeds.split(",")))
    cfg = replace(cfg, jobs=args.jobs)
    calib = Path(args.calibration or cal_mod.calibration_dir(args.quick))
    R = run(cfg, calib, Path(args.models_dir), Path(args.out_dir), args.quick)
    if not args.quick:
        write_docs(R, Path(args.out_dir))
    print(f"chosen on {cfg.val_scenarios}: {R['chosen']['from']} -> {R['chosen']['path']}")
    for label, s in R["report"].items():
        lo, hi = s["ci95"]
        print(f"{label:<40} {s['successes']}/{s['episodes']} {s['rate']:.0%} [{lo:.0%}, {hi:.0%}] {s['outcomes']}")
    print(f"total {R['timing']['total_s']:.0f} s")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("adapt-memory", help="issue 10: an adapter that learns visibility and memory (RNN), against "
                       "PioneerHold", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="one small net, 8 epochs, 4 scenarios (smoke run; writes under "
                   f"{QUICK_DIR})")
    p.add_argument("--hidden", default=None, help="comma-separated RNN sizes (default 10,20)")
    p.add_argument("--seeds", default=None, help="comma-separated training seeds (default 0)")
    p.add_argument("--calibration", default=None, help="calibration dir (default recordings/calibration)")
    p.add_argument("--models-dir", default="models", help="where models/adapter-memory goes")
    p.add_argument("--out-dir", default="docs", help="where chapter4-memory.json and the figure go")
    p.add_argument("--jobs", type=int, default=2, help="processes for training and episodes")
    p.add_argument("--report-only", action="store_true", help="measure nothing: rewrite the section of "
                   "docs/chapter4.md from docs/chapter4-memory.json")
    p.add_argument("--controller-rows", action="store_true", help="measure the report rows with the learned "
                   "combined controller (models/controller-best) too (into docs/chapter4-memory.json), then rewrite")
    p.add_argument("--shared-only", action="store_true", help="measure only the adapters on the same observations "
                   "(into docs/chapter4-memory.json), then rewrite the section")
    p.set_defaults(fn=cmd_adapt_memory)


