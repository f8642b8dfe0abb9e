"""`robograft adapt`: thesis chapter 4's measurements — learned adapters, and the Pioneer's
controller on the Nao's eyes.

  robograft adapt [--quick] [--out-dir docs] [--calibration recordings/calibration] [--models-dir models]

1. The calibration (experiments/ch4/calibrate.py, 4.3.2) is read from its MCAP files, recorded
   first when they are missing (or with --recalibrate).
2. Adapters (4.3.1): one feed-forward net per object and hidden size (5, 7, 10), Nao
   (x, y, size, yaw, pitch, visible) -> Pioneer (x, y, size, visible), with the thesis's
   settings: online SGD, learning rate 0.1, momentum 0.8, learning-rate decay x0.99 per
   epoch, 1000 epochs, the epoch with the lowest test error kept ("the networks with the
   best testing error were saved"). The inputs and outputs are centred but not scaled (raw
   units, as pybrain took them): scaled to unit variance, lr 0.1 with momentum 0.8 diverges
   within ten epochs. Beside them: one net on both objects' data pooled, a modern net per
   object (Adam, early stopping on held-out training positions), the hand-modelled
   geometric adapter and no adapter at all (identity). Saved as models/adapter-<object>-<size>,
   models/adapter-both-<size> (the pooled net for both objects), and models/adapter-best
   (the best net of each object side by side: a full Nao observation in, a full Pioneer one
   out).
3. Tables 4.2 / 4.3 (4.3.2, 4.4): controller output error against the defined controller on
   the Pioneer's observation at the same position, approach on the notebook, avoid on the
   ball: the learned controller on the Pioneer, and the Nao with the correct adapter (its
   object's), the wrong one (the other object's) and the geometric one, each with the
   defined and the learned controller. On the 13 training positions as the thesis did, and
   on the 9 test positions.
4. Figure 4.3: that error over the Nao's head yaw x pitch at position 5, as PNG heat maps.

Writes <out-dir>/chapter4.md and <out-dir>/figures/ch4-*.png, and the numbers as JSON beside
the calibration (<calibration>/adapt-results.json).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments.common import QUICK_DIR
from experiments.ch4 import calibrate as cal_mod
from experiments.ch4.adapt_report import write_report
from learning.combine import combine
from learning.selection import lowest_error_size

ROOT = Path(__file__).resolve().parent.parent.parent
DECISION = ("forward", "turn")
BEHAVIOUR_OF = {"target": "approach", "obstacle": "avoid"}


@dataclass(frozen=True)
class AdaptConfig:
    sizes: tuple = (5, 7, 10)
    """hidden units of the adapters (thesis: 5, 7, 10)"""
    epochs: int = 1000
    """adapter training epochs (thesis: 1000)"""
    lr: float = 0.1
    momentum: float = 0.8
    lr_decay: float = 0.99
    std_floor: float = 1.0
    """normalisation: centre every column, scale none whose std is below this (raw units)"""
    both_size: int = 10
    both_epochs: int = 300
    """the pooled net trains on twice the data; by epoch 300 its learning rate is 5 % of the
    start (x0.99 an epoch) and the test error has settled"""
    modern: bool = True
    modern_size: int = 10
    modern_epochs: int = 500
    """the modern net's cap (Adam stops earlier, 20 epochs without a lower validation error)"""
    seed: int = 0
    workers: int = 2
    """training processes (spawned): the nets are independent"""
    figure_position: int = 5
    controller_epochs: int = 100
    migration_runs: int = 5
    """seeded episodes per combined scenario and (robot, adapter, controller) in the migration table"""
    migration_scenarios: int | None = None
    """the first N scenarios of combined_report only (quick runs); None: all 40"""
    chapter_report: bool = True
    """False: stop once models/adapter-best is saved (no tables 4.1-4.3, figures, closed loop
    or migration table, no chapter4.md): what `robograft migrate` needs when it makes the
    adapter itself"""


QUICK = AdaptConfig(epochs=60, both_epochs=30, modern_epochs=60, controller_epochs=40, migration_runs=1,
                    migration_scenarios=3)
"""minutes, not the thesis's budget: `robograft adapt --quick` and `robograft reproduce --quick`.
The modern net stops at 60 epochs as the thesis-mode ones do (before, its full cap of 500: the
early stop came after 85-210 epochs and it was most of the quick training time), and the
migration table has 3 combined starts, not 9 (72 in-process episodes were a third of the quick
run; `robograft select` re-measures those rows on report seeds anyway)."""


# ---- datasets ---------------------------------------------------------------------------------
def demos(cal, obj: str, split: str, source_obj: str | None = None, tag: str | None = None) -> list[dict]:
    """One demonstration per calibration position (whole positions on either side of a split)."""
    out = []
    for n, p in cal.items():
        if p.split != split or not p.nao:
            continue
        X, Y, _ = cal_mod.dataset(cal, obj, numbers=[n], source_obj=source_obj)
        out.append({"demo": f"{tag or obj}-{n}", "X": X, "Y": Y})
    return out


def _train_job(job: dict) -> dict:
    """One adapter net (runs in a worker process); saves it and returns its summary."""
    from learning.policy import save_policy
    from learning.train import TrainConfig, train_policy
    t0 = time.monotonic()
    cfg = TrainConfig(**job["config"])
    res = train_policy(job["train"], job["test"], input_fields=job["inputs"], output_fields=job["outputs"],
                       config=cfg, recordings=job["recordings"])
    pol = res.policy
    hist = pol.meta.get("history", {})
    keep = sorted(set(range(0, len(hist.get("epoch", [])), 10)) | {len(hist.get("epoch", [])) - 1, res.best_epoch})
    pol.meta["history"] = {k: [v[i] for i in keep if i < len(v)] for k, v in hist.items()}
    out = {"name": job["name"], "object": job["object"], "hidden": cfg.hidden, "mode": cfg.mode,
           "best_epoch": res.best_epoch, "train_mse": pol.meta["train_mse"], "test_mse": pol.meta["test_mse"],
           "val_mse": pol.meta.get("val_mse"), "seconds": round(time.monotonic() - t0, 1),
           "history": {k: list(res.history[k]) for k in ("epoch", "train", "test", "val")}}
    if job.get("save"):
        save_policy(pol, job["save"], meta_extra={"kind": "adapter", "object": job["object"],
                                                  "name": job["name"], "time_passes_through": True})
        out["path"] = job["save"]
    return out


def train_all(cal_by_obj: dict, cfg: AdaptConfig, models_dir: Path, recordings: dict, progress: bool = True,
              scratch_dir: Path | None = None) -> dict:
    """Train every net; the thesis-mode adapters are saved to models_dir, the others (modern,
    pooled) to scratch_dir."""
    from tqdm import tqdm

    from services.adapter import adapter_input_fields, adapter_output_fields
    thesis = {"family": "ffnn", "epochs": cfg.epochs, "lr": cfg.lr, "momentum": cfg.momentum,
              "lr_decay": cfg.lr_decay, "std_floor": cfg.std_floor, "seed": cfg.seed, "progress": False}
    jobs = []
    for obj, cal in cal_by_obj.items():
        tr, te = demos(cal, obj, "train"), demos(cal, obj, "test")
        common = {"object": obj, "train": tr, "test": te, "inputs": adapter_input_fields(obj),
                  "outputs": adapter_output_fields(obj), "recordings": [recordings[obj]]}
        for h in cfg.sizes:
            jobs.append({**common, "name": f"adapter-{obj}-{h}", "config": {**thesis, "hidden": h},
                         "save": str(models_dir / f"adapter-{obj}-{h}")})
        if cfg.modern:
            jobs.append({**common, "name": f"modern-{obj}-{cfg.modern_size}",
                         "config": {"family": "ffnn", "mode": "modern", "hidden": cfg.modern_size,
                                    "epochs": cfg.modern_epochs,
                                    "seed": cfg.seed, "progress": False, "val_demos": 3},
                         "save": str(scratch_dir / f"modern-{obj}-{cfg.modern_size}") if scratch_dir else None})
    if len(cal_by_obj) == 2 and cfg.both_size:
        # One net for both objects: the obstacle's rows are fed under the target's field names.
        tr = demos(cal_by_obj["target"], "target", "train") + demos(cal_by_obj["obstacle"], "obstacle", "train", tag="ball")
        te = demos(cal_by_obj["target"], "target", "test") + demos(cal_by_obj["obstacle"], "obstacle", "test", tag="ball")
        jobs.append({"object": "both", "train": tr, "test": te, "inputs": adapter_input_fields("target"),
                     "outputs": adapter_output_fields("target"), "recordings": list(recordings.values()),
                     "name": f"pooled-{cfg.both_size}", "config": {**thesis, "hidden": cfg.both_size,
                                                                   "epochs": cfg.both_epochs},
                     "save": str(scratch_dir / f"pooled-{cfg.both_size}") if scratch_dir else None})
    # Longest first, so that the pool is not left waiting on one long net at the end.
    jobs.sort(key=lambda j: -j["config"]["epochs"] * sum(len(d["X"]) for d in j["train"]) * (j["config"]["hidden"] + 4))
    results = {}
    bar = tqdm(total=len(jobs), desc="adapters", unit="net", disable=not progress, file=sys.stderr, leave=False)
    from robograft import pool

    def done(i, r):
        results[r["name"]] = r
        bar.set_postfix_str(f"{r['name']} test {r['test_mse']:.4g}")
        bar.update()
    try:
        pool.current(cfg.workers).map(_train_job, jobs, done=done)
    finally:
        bar.close()
    return results


# ---- controllers ------------------------------------------------------------------------------
STATIC_FAMILIES = ("ffnn", "mffnn")


def find_learned_controller(behaviour: str, models_dir: Path) -> Path | None:
    """The best learned controller for `behaviour` in models/, as the thesis took "the best
    controller for the approach behaviour obtained in chapter 3": <behaviour>-best if there is
    one, else the feed-forward net of that behaviour with the lowest test MSE. Feed-forward
    only: the tables feed it one observation at a time, positions in no temporal order, which
    a recurrent net or an echo state network was not trained to take."""
    from bus_schema import obs_field_names
    fields = set(obs_field_names("pioneer"))
    cands = []
    for js in sorted(Path(models_dir).glob("*.json")):
        if js.stem.startswith("adapter-") or not js.with_suffix(".pt").exists():
            continue
        try:
            meta = json.loads(js.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if meta.get("output_fields") != list(DECISION) or not set(meta.get("input_fields", [])) <= fields:
            continue
        if meta.get("family") not in STATIC_FAMILIES:
            continue
        name = js.stem
        if name == f"{behaviour}-best":
            cands.append((0, 0.0, name, js.with_suffix("")))
        elif name.startswith(f"{behaviour}-") or meta.get("behaviour") == behaviour:
            err = meta.get("test_mse")
            cands.append((1, float(err) if isinstance(err, (int, float)) else math.inf, name, js.with_suffix("")))
    return min(cands)[3] if cands else None


def train_quick_controller(behaviour: str, out_stem: Path, cfg: AdaptConfig, progress: bool = True) -> Path:
    """No learned controller in models/: learn one from the defined controller's demonstrations
    in-process (Pioneer, the shipped scenario set of the behaviour, 3 runs each), FFNN-10,
    the thesis's chapter 3 settings (lr 0.05, momentum 0.8, 100 epochs), inputs centred and
    not scaled like the adapters': the demonstrations hardly vary `time` and `visible` (the
    robot keeps its object in view), and scaled by their tiny spread those inputs blow the
    net up at the calibration's positions where the object is out of view."""
    from tqdm import tqdm

    from learning.policy import save_policy
    from learning.train import TrainConfig, train_policy
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    obj = "target" if behaviour == "approach" else "obstacle"
    fields = [f"{obj}.{f}" for f in ("x", "y", "size", "time", "visible")]
    pipe = Pipeline("pioneer", "defined", behaviour)
    plan = [(s, i) for s in scenario_mod.load(behaviour) for i in range(3)]
    ds = []
    for s, i in tqdm(plan, desc=f"{behaviour} demos", unit="ep", disable=not progress, file=sys.stderr, leave=False):
        r = pipe.run(s, i, record=True)
        X = np.array([[float(o[obj][f.partition('.')[2]]) for f in fields] for _, o, _, _ in r.steps])
        Y = np.array([[d[k] for k in DECISION] for _, _, d, _ in r.steps])
        ds.append({"demo": f"{s.name}#{i}", "X": X, "Y": Y})
    test = [d for d in ds if d["demo"].endswith("#2")]
    train = [d for d in ds if not d["demo"].endswith("#2")]
    res = train_policy(train, test, input_fields=fields, output_fields=list(DECISION),
                       config=TrainConfig(family="ffnn", hidden=10, epochs=cfg.controller_epochs, seed=cfg.seed,
                                          std_floor=cfg.std_floor, progress=False))
    res.policy.meta.pop("history", None)
    save_policy(res.policy, out_stem, meta_extra={"behaviour": behaviour,
                                                  "note": "made by robograft adapt: no learned controller in models/"})
    return out_stem


# ---- evaluation -------------------------------------------------------------------------------
CLIP = 1.0  # the decision's documented range (services/controller.py); the Nao's mapper clips there too


def _err(a: dict, b: dict, clip: float | None = CLIP) -> float:
    if clip is None:
        return float(np.mean([(a[k] - b[k]) ** 2 for k in DECISION]))
    c = lambda v: max(-clip, min(clip, v))  # noqa: E731
    return float(np.mean([(c(a[k]) - c(b[k])) ** 2 for k in DECISION]))


def controller_errors(cal, numbers, controller, reference, adapter=None, clip: float | None = CLIP) -> np.ndarray:
    """Per Nao observation: the mean squared difference (over forward, turn) between the
    controller on the adapted observation and the reference on the paired Pioneer one.
    adapter None: the controller on the Pioneer's own observations (each once)."""
    out = []
    for n in numbers:
        p = cal[n]
        controller.reset()
        reference.reset()
        if adapter is None:
            for d in p.pioneer:
                out.append(_err(controller.step(d), reference.step(d), clip))
            continue
        adapter.reset()
        for d, _, pio, _ in cal_mod.pairs(cal, numbers=[n]):
            out.append(_err(controller.step(adapter.step(d)), reference.step(pio), clip))
    return np.array(out)


def adapter_mse(cal, obj: str, adapter, numbers) -> float:
    """MSE of one object's adapted (x, y, size, visible) against the Pioneer's, as table 4.1."""
    from services.adapter import PIONEER_OUTPUTS
    errs = []
    for d, _, p, _ in cal_mod.pairs(cal, numbers=numbers):
        a = adapter.step(d)[obj]
        errs.append([(float(a[f]) - float(p[obj][f])) ** 2 for f in PIONEER_OUTPUTS])
    return float(np.mean(errs))


# ---- the thesis's numbers ---------------------------------------------------------------------
THESIS_FALLBACK = {
    "table41": {"target": [0.0074, 0.0090, 0.0087], "obstacle": [0.0093, 0.0096, 0.0077]},
    "table42": {"error": [0.0017, 0.0449, 0.0657, 0.0497, 0.0535], "std": [0.0038, 0.1439, 0.2076, 0.1518, 0.1648]},
    "table43": {"error": [0.0722, 0.0478, 0.1692, 0.2697, 0.5319], "std": [0.1142, 0.0916, 0.2153, 0.2252, 0.5316]},
}


def thesis_values(path: Path | None = None) -> dict:
    """Tables 4.1-4.3 read from the thesis text (its tab-separated rows), else the copy above."""
    cands = [path] if path else [ROOT.parent / "shared" / "thesis.txt"]
    for p in cands:
        if p and p.exists():
            text = p.read_text(errors="replace")
            break
    else:
        return {**THESIS_FALLBACK, "source": "built-in copy (thesis.txt not found)"}

    def nums(line):
        return [float(v) for v in re.findall(r"\d+\.\d+", line)]
    red = re.search(r"^Red target\t(.*)$", text, re.M)
    green = re.search(r"^Green target\t(.*)$", text, re.M)
    errs = re.findall(r"^Error\t(.*)$", text, re.M)
    stds = re.findall(r"^STD\t(.*)$", text, re.M)
    if not (red and green and len(errs) >= 2 and len(stds) >= 2):
        return {**THESIS_FALLBACK, "source": f"built-in copy ({p} has no tables 4.1-4.3)"}
    return {"table41": {"target": nums(red.group(1)), "obstacle": nums(green.group(1))},
            "table42": {"error": nums(errs[0]), "std": nums(stds[0])},
            "table43": {"error": nums(errs[1]), "std": nums(stds[1])}, "source": str(p)}


def closed_loop(adapters: dict, scenarios: str = "approach", progress: bool = True) -> dict:
    """Beyond chapter 4: the defined approach controller driving the Nao through each adapter,
    in-process, from the 9 approach starts; and the Pioneer itself. Where each one stops (its
    camera's distance to the notebook's face) and how the episode's judge scores it."""
    from tqdm import tqdm

    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    plan = scenario_mod.load(scenarios)
    runs = {"Pioneer (its own camera)": ("pioneer", None), **{f"Nao, {k}": ("nao", v) for k, v in adapters.items()}}
    out = {}
    bar = tqdm(total=len(plan) * len(runs), desc="closed loop", unit="ep", disable=not progress, file=sys.stderr,
               leave=False)
    for label, (robot, spec) in runs.items():
        pipe = Pipeline(robot, "defined", "approach", adapter=spec)
        outcomes, dist = {}, []
        for s in plan:
            r = pipe.run(s, 0)
            outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
            dist.append(pipe.episode.distance_to_target())
            bar.update()
        out[label] = {"outcomes": outcomes, "stop_distance_m": [round(float(np.mean(dist)), 3),
                                                                 round(float(np.min(dist)), 3), round(float(np.max(dist)), 3)]}
    bar.close()
    return out


def migration(adapters: dict, controllers: dict, scenarios: str = "combined_report", runs: int = 3,
              progress: bool = True, limit: int | None = None) -> dict:
    """Beyond chapter 4: the whole combined task (approach the notebook, avoid the ball) on the
    Nao through each adapter, for each of the Pioneer's controllers (defined, and learned in
    chapter 3), beside the Pioneer itself; in-process, seeded, success with its 95 % Wilson
    interval and the outcome counts."""
    from tqdm import tqdm

    from robograft.evaluation import wilson
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    plan = [(s, i) for s in scenario_mod.load(scenarios)[:limit] for i in range(runs)]
    rows = [(c, "Pioneer (its own camera)", "pioneer", None) for c in controllers]
    rows += [(c, f"Nao, {a}", "nao", spec) for c in controllers for a, spec in adapters.items()]
    bar = tqdm(total=len(plan) * len(rows), desc="migration", unit="ep", disable=not progress, file=sys.stderr,
               leave=False)
    out = {}
    for ctl, label, robot, spec in rows:
        pipe = Pipeline(robot, controllers[ctl], "combined", adapter=spec)
        outcomes = {}
        for s, i in plan:
            r = pipe.run(s, i)
            outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
            bar.update()
        k, n = outcomes.get("success", 0), len(plan)
        out[f"{ctl} | {label}"] = {"controller": ctl, "run": label, "episodes": n, "successes": k,
                                  "rate": k / n, "ci95": list(wilson(k, n)), "outcomes": outcomes}
    bar.close()
    return out


# ---- figures ----------------------------------------------------------------------------------
def landscape(cal, number: int, controller, reference, adapter, ccfg) -> tuple[np.ndarray, np.ndarray, list, list]:
    """Error and Nao-visibility over the head sweep at one position: arrays [pitch, yaw]."""
    plan = cal_mod.sweep(ccfg)
    yaws = cal_mod.sweep_values(ccfg.yaw_deg[0], ccfg.yaw_deg[1], ccfg.sweep_step_deg)
    pitches = cal_mod.sweep_values(ccfg.pitch_deg[0], ccfg.pitch_deg[1], ccfg.sweep_step_deg)
    E = np.full((len(pitches), len(yaws)), np.nan)
    V = np.zeros_like(E)
    rows = cal_mod.pairs(cal, numbers=[number])
    controller.reset(), reference.reset(), adapter.reset()
    obj = "target"
    for (yd, pd), (d, _, pio, _) in zip(plan, rows):
        i, j = pitches.index(pd), yaws.index(yd)
        E[i, j] = _err(controller.step(adapter.step(d)), reference.step(pio))
        V[i, j] = d[obj]["visible"]
    return E, V, yaws, pitches


def plot_landscapes(panels: list, path: Path, title: str) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure
    fig = Figure(figsize=(5.2 * len(panels), 4.4), dpi=100)
    FigureCanvasAgg(fig)
    allv = np.concatenate([p[1][np.isfinite(p[1])].ravel() for p in panels])
    pos = allv[allv > 0]
    lo = max(1e-6, float(pos.min()) if len(pos) else 1e-6)
    hi = max(lo * 10, float(allv.max()) if len(allv) else 1.0)
    for k, (label, E, V, yaws, pitches) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        m = ax.pcolormesh(yaws, pitches, np.clip(E, lo, None), norm=LogNorm(lo, hi), shading="nearest", cmap="viridis")
        if V.any() and not V.all():
            ax.contour(yaws, pitches, V, levels=[0.5], colors="w", linewidths=1.0)
        ax.set_xlabel("head yaw (deg, > 0 left)")
        ax.set_ylabel("head pitch (deg, < 0 up)")
        ax.invert_xaxis()
        ax.invert_yaxis()
        ax.set_title(label, fontsize=9)
        fig.colorbar(m, ax=ax, label="controller output error (MSE)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def plot_positions(ccfg, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(6.4, 4.6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for p in cal_mod.positions(ccfg):
        c = "tab:blue" if p.split == "train" else "tab:orange"
        ax.plot(p.x, p.y, "o", color=c)
        ax.arrow(p.x, p.y, 0.12 * math.cos(p.heading), 0.12 * math.sin(p.heading), head_width=0.04, color=c)
        ax.annotate(str(p.number), (p.x, p.y), textcoords="offset points", xytext=(5, 5), fontsize=8)
    ax.add_patch(__import__("matplotlib.patches", fromlist=["Rectangle"]).Rectangle((1.45, -0.23), 0.03, 0.46, color="tab:red"))
    bx, by = cal_mod.SCENES["obstacle"]["obstacle"]
    ax.plot(bx, by, "o", color="tab:green", ms=4)
    ax.set_aspect("equal")
    ax.set_xlim(-0.5, 2.0)
    ax.set_ylim(-1.8, 0.8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("calibration positions: training (blue, 1-13) and test (orange, 14-22);\n"
                 "the notebook's face (red) or, in the other scene, the ball (green)", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def plot_training(results: dict, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(10, 4), dpi=100)
    FigureCanvasAgg(fig)
    for k, obj in enumerate(("target", "obstacle")):
        ax = fig.add_subplot(1, 2, k + 1)
        for name, r in sorted(results.items()):
            if r["object"] != obj or r["mode"] != "thesis":
                continue
            h = r["history"]
            ax.plot(h["epoch"], h["test"], label=f"FFNN-{r['hidden']}h test", lw=1)
            ax.plot(h["epoch"], h["train"], ls=":", lw=1, label=f"FFNN-{r['hidden']}h train")
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel("MSE")
        ax.set_title(f"{obj} adapter ({'red notebook' if obj == 'target' else 'green ball'})", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


# ---- the whole procedure ----------------------------------------------------------------------
def saved_results(cfg: AdaptConfig, models_dir: Path, scratch_dir: Path) -> dict:
    """The training summaries of nets saved by an earlier run (for --evaluate-only)."""
    want = [(f"adapter-{o}-{h}", o, models_dir) for o in cal_mod.OBJECTS for h in cfg.sizes]
    if cfg.modern:
        want += [(f"modern-{o}-{cfg.modern_size}", o, scratch_dir) for o in cal_mod.OBJECTS]
    if cfg.both_size:
        want.append((f"pooled-{cfg.both_size}", "both", scratch_dir))
    out = {}
    for name, obj, d in want:
        js = d / f"{name}.json"
        if not js.exists():
            raise FileNotFoundError(f"--evaluate-only: no {js} (run `robograft adapt` without it first)")
        m = json.loads(js.read_text())
        tr = m.get("training", {})
        out[name] = {"name": name, "object": obj, "hidden": m["arch"]["n_hidden"], "mode": tr.get("mode", "thesis"),
                     "best_epoch": tr.get("best_epoch"), "train_mse": m.get("train_mse"), "test_mse": m.get("test_mse"),
                     "val_mse": m.get("val_mse"), "seconds": None, "path": str(d / name),
                     "history": m.get("history", {"epoch": [], "train": [], "test": [], "val": []})}
    return out


def run(cfg: AdaptConfig, ccfg, calibration_dir: Path, models_dir: Path, out_dir: Path, recalibrate: bool = False,
        progress: bool = True, log=print, thesis_path: Path | None = None, train: bool = True) -> dict:
    from learning.policy import load_policy, save_policy
    from services.adapter import GeometricAdapter, IdentityAdapter, LearnedAdapter
    from services.controller import ControllerConfig, DefinedController
    from services.learned import LearnedController
    t_start = time.monotonic()
    calibration_dir, models_dir, out_dir = Path(calibration_dir), Path(models_dir), Path(out_dir)
    files = {o: calibration_dir / f"calibration-{o}.mcap" for o in cal_mod.OBJECTS}
    timing = {}
    if recalibrate or not all(f.exists() for f in files.values()):
        log(f"calibrating into {calibration_dir} ...")
        t = time.monotonic()
        cal_mod.calibrate(calibration_dir, ccfg, progress=progress)
        timing["calibration_s"] = round(time.monotonic() - t, 1)
    cals = {o: cal_mod.load_calibration(f) for o, f in files.items()}
    recorded = cal_mod.recorded_config(files["target"])
    if recorded is not None and recorded != ccfg:
        log(f"the calibration in {calibration_dir} was recorded with {recorded}: using that")
        ccfg = recorded
    counts = {o: {"train_positions": sum(p.split == "train" for p in c.values()),
                  "test_positions": sum(p.split == "test" for p in c.values()),
                  "nao_per_position": sorted({len(p.nao) for p in c.values()}),
                  "pioneer_per_position": sorted({len(p.pioneer) for p in c.values()}),
                  "train_pairs": len(cal_mod.pairs(c, "train")), "test_pairs": len(cal_mod.pairs(c, "test"))}
              for o, c in cals.items()}
    log(f"calibration: {json.dumps(counts)}")
    t = time.monotonic()
    if train:
        results = train_all(cals, cfg, models_dir, {o: str(f) for o, f in files.items()}, progress,
                            scratch_dir=calibration_dir / "nets")
        timing["training_s"] = round(time.monotonic() - t, 1)
    else:
        results = saved_results(cfg, models_dir, calibration_dir / "nets")
        prev = calibration_dir / "adapt-results.json"
        if prev.exists():
            # The report keeps the wall times of the run that trained the nets.
            old = json.loads(prev.read_text()).get("timing", {})
            timing.update({k: v for k, v in old.items() if k in ("calibration_s", "training_s")})
            if "training_s" in old:
                timing["training_run_total_s"] = old.get("training_run_total_s", old.get("total_s"))
            for name, t in json.loads(prev.read_text()).get("training", {}).items():
                if name in results and t.get("seconds") is not None:
                    results[name]["seconds"] = t["seconds"]
    nets = {name: load_policy(r["path"]) for name, r in results.items() if r.get("path")}
    best = {}
    for obj in cal_mod.OBJECTS:
        best[obj] = lowest_error_size({h: results[f"adapter-{obj}-{h}"]["test_mse"] for h in cfg.sizes})
    best_pol = combine({o: (nets[f"adapter-{o}-{best[o]}"], o) for o in cal_mod.OBJECTS}, "adapter-best")
    save_policy(best_pol, models_dir / "adapter-best", meta_extra={
        "recordings": [str(f) for f in files.values()], "time_passes_through": True,
        "note": "the best net of each object by test MSE (table 4.1), side by side"})
    both_name = f"pooled-{cfg.both_size}"
    if both_name in results:
        # The pooled net, for both objects at once: its fields are the target's, applied to each.
        pooled = load_policy(results[both_name]["path"])
        pol = combine({"target": (pooled, "target"), "obstacle": (pooled, "target")}, f"adapter-both-{cfg.both_size}")
        save_policy(pol, models_dir / f"adapter-both-{cfg.both_size}", meta_extra={
            "recordings": [str(f) for f in files.values()], "time_passes_through": True,
            "note": "one net trained on both objects' calibration data, applied to each object"})
        nets[f"adapter-both-{cfg.both_size}"] = load_policy(models_dir / f"adapter-both-{cfg.both_size}")
    if not cfg.chapter_report:
        timing["total_s"] = round(time.monotonic() - t_start, 1)
        return {"adapter": str(models_dir / "adapter-best"), "best": best, "timing": timing, "counts": counts}

    # Table 4.1: test MSE per object and adapter.
    geo, ident = GeometricAdapter(), IdentityAdapter()
    test_n = {o: [n for n, p in c.items() if p.split == "test"] for o, c in cals.items()}
    train_n = {o: [n for n, p in c.items() if p.split == "train"] for o, c in cals.items()}
    t41 = {}
    for obj in cal_mod.OBJECTS:
        row = {f"FFNN-{h}h": results[f"adapter-{obj}-{h}"]["test_mse"] for h in cfg.sizes}
        if cfg.modern:
            row[f"modern FFNN-{cfg.modern_size}h"] = results[f"modern-{obj}-{cfg.modern_size}"]["test_mse"]
        if both_name in results:
            row[f"pooled FFNN-{cfg.both_size}h"] = adapter_mse(cals[obj], obj, LearnedAdapter([nets[f"adapter-both-{cfg.both_size}"]], hold=False), test_n[obj])
        other = "obstacle" if obj == "target" else "target"
        # Table 4.1 scores the mapping, one observation at a time, as the nets' own test MSE
        # above: no PioneerHold (a runtime rule with memory, in tables 4.2 / 4.3 and the loops).
        wrong = LearnedAdapter([nets[f"adapter-{other}-{best[other]}"], nets[f"adapter-{obj}-{best[obj]}"]],
                               rename={other: obj, obj: other}, hold=False)
        row["wrong (the other object's best)"] = adapter_mse(cals[obj], obj, wrong, test_n[obj])
        row["geometric"] = adapter_mse(cals[obj], obj, geo, test_n[obj])
        row["identity (no adapter)"] = adapter_mse(cals[obj], obj, ident, test_n[obj])
        t41[obj] = row
    log(f"table 4.1: {json.dumps(t41)}")

    # The controllers: defined reference, learned from models/ or made here.
    learned, learned_src = {}, {}
    for obj, beh in BEHAVIOUR_OF.items():
        stem = find_learned_controller(beh, models_dir)
        if stem is None:
            stem = calibration_dir / "controllers" / f"{beh}-ffnn10"
            if train or not stem.with_suffix(".json").exists():
                train_quick_controller(beh, stem, cfg, progress)
            learned_src[beh] = f"{stem} (made by `robograft adapt`: no learned {beh} controller in {models_dir}/)"
        else:
            learned_src[beh] = str(stem)
        learned[beh] = LearnedController(stem, obs_kind="pioneer")
    adapters = {
        "correct": LearnedAdapter([nets[f"adapter-{o}-{best[o]}"] for o in cal_mod.OBJECTS]),
        "wrong": LearnedAdapter([nets[f"adapter-{o}-{best[o]}"] for o in cal_mod.OBJECTS],
                                rename={"target": "obstacle", "obstacle": "target"}),
        "geometric": geo, "identity": ident}
    if both_name in results:
        adapters["pooled"] = LearnedAdapter([nets[f"adapter-both-{cfg.both_size}"]])
    tables = {}
    for obj, beh in BEHAVIOUR_OF.items():
        ref = DefinedController(ControllerConfig(behaviour=beh))
        defined = DefinedController(ControllerConfig(behaviour=beh))
        rows = {}
        for split, numbers in (("train13", train_n[obj]), ("test9", test_n[obj])):
            c = cals[obj]
            r = {"learned on Pioneer": (learned[beh], None)}
            for a in adapters:
                r[f"{a} adapter, defined"] = (defined, adapters[a])
                r[f"{a} adapter, learned"] = (learned[beh], adapters[a])
            rows[split] = {}
            for k, (ctrl, ad) in r.items():
                v = controller_errors(c, numbers, ctrl, ref, ad)
                raw = controller_errors(c, numbers, ctrl, ref, ad, clip=None)
                rows[split][k] = {"error": float(v.mean()), "std": float(v.std()), "n": int(len(v)),
                                  "error_unclipped": float(raw.mean()), "std_unclipped": float(raw.std())}
        per = {n: float(controller_errors(cals[obj], [n], learned[beh], ref).mean()) for n in train_n[obj]}
        rows["learned_on_pioneer_by_position"] = per
        tables[beh] = rows
    log(f"tables 4.2/4.3: {json.dumps({b: {k: round(v['error'], 4) for k, v in t['train13'].items()} for b, t in tables.items()})}")

    # Figure 4.3.
    figs = out_dir / "figures"
    pos = cfg.figure_position
    ref = DefinedController(ControllerConfig(behaviour="approach"))
    thesis_ad = LearnedAdapter([nets["adapter-target-5" if 5 in cfg.sizes else f"adapter-target-{best['target']}"],
                                nets[f"adapter-obstacle-{best['obstacle']}"]])
    panels = []
    fig_stats = {}
    for label, ctrl, ad in ((f"FFNN-{5 if 5 in cfg.sizes else best['target']}h adapter + learned approach controller (thesis fig. 4.3)", learned["approach"], thesis_ad),
                            (f"best adapter (FFNN-{best['target']}h) + defined controller", DefinedController(ControllerConfig(behaviour="approach")), adapters["correct"]),
                            ("geometric adapter + defined controller", DefinedController(ControllerConfig(behaviour="approach")), geo)):
        E, V, yaws, pitches = landscape(cals["target"], pos, ctrl, ref, ad, ccfg)
        panels.append((label, E, V, yaws, pitches))
        seen, unseen = E[V > 0.5], E[(V < 0.5) & np.isfinite(E)]
        fig_stats[label] = {"min_visible": float(seen.min()) if len(seen) else None,
                            "median_visible": float(np.median(seen)) if len(seen) else None,
                            "median_not_visible": float(np.median(unseen)) if len(unseen) else None,
                            "max": float(np.nanmax(E)), "visible_fraction": float(V.mean())}
    f43 = plot_landscapes(panels, figs / "ch4-error-landscape.png",
                          f"controller output error over the Nao's head angles at position {pos} (the white line: "
                          f"where the Nao sees the notebook)")
    f41 = plot_positions(ccfg, figs / "ch4-positions.png")
    ftr = plot_training(results, figs / "ch4-training.png")
    t = time.monotonic()
    loop = closed_loop({"identity (no adapter)": "identity", "geometric": "geometric",
                        "learned (adapter-best)": str(models_dir / "adapter-best")}, progress=progress)
    timing["closed_loop_s"] = round(time.monotonic() - t, 1)
    t = time.monotonic()
    ctls = {"defined": "defined"}
    best_ctl = models_dir / "controller-best"  # what `robograft lfd` saves and users run
    if best_ctl.with_suffix(".json").exists():
        ctls[f"learned ({best_ctl.name})"] = str(best_ctl)
    moves = migration({"identity (no adapter)": "identity", "geometric": "geometric",
                       "learned (adapter-best)": str(models_dir / "adapter-best")}, ctls,
                      scenarios="combined_report", runs=cfg.migration_runs, progress=progress,
                      limit=cfg.migration_scenarios)
    timing["migration_s"] = round(time.monotonic() - t, 1)
    timing["total_s"] = round(time.monotonic() - t_start, 1)
    out = {"closed_loop": loop, "migration": moves, "config": dataclasses.asdict(cfg), "calibration_config": dataclasses.asdict(ccfg), "counts": counts,
           "files": {o: str(f) for o, f in files.items()}, "best_size": best,
           "training": {k: {kk: vv for kk, vv in v.items() if kk != "history"} for k, v in results.items()},
           "table41": t41, "tables": tables, "controllers": learned_src, "figure43": fig_stats,
           "figures": [str(f43), str(f41), str(ftr)], "timing": timing, "thesis": thesis_values(thesis_path)}
    (calibration_dir / "adapt-results.json").write_text(json.dumps(out, indent=1, default=str) + "\n")
    write_report(out, out_dir / "chapter4.md")
    return out


# ---- CLI ------------------------------------------------------------------------------------------
def cmd_adapt(args) -> int:
    from robograft.options import config_from_args
    # A quick run never writes over the shipped docs/ and models/ unless told to.
    base = Path(QUICK_DIR) if args.quick else Path(".")
    args.out_dir = args.out_dir or str(base / "docs")
    args.models_dir = args.models_dir or str(base / "models")
    cfg = QUICK if args.quick else AdaptConfig()
    cfg = config_from_args(cfg, args, FLAGS)
    ccfg = cal_mod.QUICK if args.quick else cal_mod.CalibrationConfig()
    cal_dir = Path(args.calibration or cal_mod.calibration_dir(args.quick))
    r = run(cfg, ccfg, cal_dir, Path(args.models_dir), Path(args.out_dir), recalibrate=args.recalibrate,
            thesis_path=Path(args.thesis) if args.thesis else None, train=not args.evaluate_only)
    print(f"report: {Path(args.out_dir) / 'chapter4.md'}")
    for f in r["figures"]:
        print(f"figure: {f}")
    print(f"models: {args.models_dir}/adapter-* (best: target FFNN-{r['best_size']['target']}h, "
          f"obstacle FFNN-{r['best_size']['obstacle']}h -> {args.models_dir}/adapter-best)")
    print(f"wall: {r['timing']}")
    return 0


FLAGS = {"epochs": "--epochs", "workers": "--jobs"}
"""AdaptConfig's fields that are options of `robograft adapt`"""


def add_parser(sub) -> None:
    from robograft.options import config_flags
    p = sub.add_parser("adapt", help="thesis chapter 4: train the adapters, measure tables 4.1-4.3 and figure 4.3",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="quick calibration and 60 epochs (minutes, not the thesis's budget)")
    p.add_argument("--out-dir", default=None,
                   help="where chapter4.md and figures/ch4-*.png go (default docs; --quick recordings/quick/docs)")
    p.add_argument("--calibration", default=None, help="calibration directory (default recordings/calibration[-quick])")
    p.add_argument("--recalibrate", action="store_true", help="record the calibration again even if its files exist")
    p.add_argument("--models-dir", default=None,
                   help="where adapter-* are saved and learned controllers looked for (default models; "
                        "--quick recordings/quick/models, where `robograft lfd --quick` puts its controllers)")
    config_flags(p, AdaptConfig, FLAGS, quick=QUICK)
    p.add_argument("--thesis", default=None, help="thesis.txt to read tables 4.1-4.3 from")
    p.add_argument("--evaluate-only", action="store_true",
                   help="use the nets an earlier run saved (models/adapter-*, <calibration>/nets/) instead of training")
    p.set_defaults(fn=cmd_adapt)
