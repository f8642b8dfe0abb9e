"""Table 3.1 at the thesis's volume (issue 10): approach demonstrations until they hold as many
pairs as the thesis's (8,254: 45 demonstrations of 183 pairs at 10 Hz, thesis 3.3.2), as many
runs per position as that takes, and table 3.1's nets trained on them as `robograft lfd` trains
them.

    robograft lfd --thesis-volume [--seeds 3] [--recurrent-seeds 1] [--jobs 2]

Our simulated Pioneer crosses the grid about 4.5x faster than the thesis's robot, so a run gives
about a quarter of the thesis's pairs and chapter 3's 45 demonstrations hold 1,983 pairs. Here:

1. the approach grid is recorded over the bus as `robograft demos` records it (experiments/ch3/demos.py:
   the Pioneer stack, lockstep, MCAP), first with chapter 3's 5 runs per position (episodes 0-4:
   chapter 3's own demonstrations); `runs_needed` turns the pairs those gave into the runs per
   position the target takes, and the grid is recorded again with that many (episodes 0..n-1:
   the first 5 are chapter 3's, the rest new seeds), until the pairs reach the target;
2. the split is chapter 3's kind: whole demonstrations, the same test fraction (5 of 45), drawn
   by `learning.data.split_demos` with seed 0, fixed for every net and seed;
3. the nets of the thesis's table 3.1 are trained by `experiments.ch3.lfd_kit.train_arch` (thesis mode,
   lfd's epochs and learning-rate ladder), on the thesis-volume set and, as a control with the
   same code, on the 5-run set: the shipped table 3.1 was made by an earlier version of the code;
4. the results go to docs/chapter3-extra.json (`table_3_1_thesis_volume`) and docs/chapter3.md
   (section 3.1b, between its markers); docs/reproduction.md reads them from there.

Nothing shipped is replaced: no model is saved, chapter 3's tables stay as they are.
"""
from __future__ import annotations

import json
import math
import os
import statistics
import time
from pathlib import Path
from typing import Sequence

from experiments.ch3.lfd_kit import VOLUME_BEGIN, VOLUME_END, VOLUME_KEY, VOLUME_SECTION

THESIS_PAIRS = 8254
"""approach pairs of the thesis's 45 demonstrations (3.3.2: 6,891 training + 1,363 test)"""
THESIS_DEMOS = 45
TEST_FRACTION = 5 / 45
"""chapter 3's split: 5 of the 45 demonstrations to test (the thesis's too)"""
POSITIONS = 9
PILOT_RUNS = 5
"""chapter 3's runs per position: the first recording, whose pairs per run decide the rest"""
FEEDFORWARD = ("ffnn-5", "ffnn-10", "ffnn-20", "mffnn-5", "mffnn-10", "mffnn-20")
RECURRENT = ("rnn-5", "rnn-10", "rnn-20", "esn-100", "mesn-100")
NETS = FEEDFORWARD + RECURRENT
"""the thesis's table 3.1 (its RNN-20h and ESN-100h beside the ones it reports)"""
KEY, BEGIN, END, SECTION = VOLUME_KEY, VOLUME_BEGIN, VOLUME_END, VOLUME_SECTION  # chapter3.md's, lfd keeps them


def _max_runs() -> int:
    from experiments.ch3.lfd_kit import APPROACH_EVAL_INDEX
    return APPROACH_EVAL_INDEX


def runs_needed(pairs: Sequence[Sequence[int]], target: int = THESIS_PAIRS, max_runs: int | None = None) -> int:
    """Runs per position to record so that the demonstrations hold at least `target` pairs.

    `pairs[p][i]`: the pairs of position p's run i (episode i), recorded so far, the same number
    of runs at every position. If they reach the target: the fewest runs whose first runs reach
    it (episodes 0..n-1 record the same again, the runs are seeded). If not: the runs that reach
    it at the mean pairs per run so far, and at least one more than recorded, so that repeating
    record -> count -> decide ends. Demonstrations are episodes 0..runs-1 and evaluation starts at
    episode 100 (experiments.ch3.lfd_kit.APPROACH_EVAL_INDEX), so more than 100 runs is refused."""
    max_runs = _max_runs() if max_runs is None else max_runs
    if isinstance(target, bool) or not isinstance(target, int) or target < 1:
        raise ValueError(f"target={target!r}: the pairs to reach must be a positive integer")
    pairs = [list(p) for p in pairs]
    if not pairs or not all(pairs):
        raise ValueError("no run recorded at some position: the pairs per run are what decide the runs")
    runs = len(pairs[0])
    if any(len(p) != runs for p in pairs):
        raise ValueError(f"every position needs the same runs; got {[len(p) for p in pairs]} runs per position")
    bad = [x for p in pairs for x in p if isinstance(x, bool) or not isinstance(x, int) or x < 1]
    if bad:
        raise ValueError(f"pairs per run must be positive integers (a demonstration has at least one pair); "
                         f"got {bad[:5]}")
    total = sum(map(sum, pairs))
    if total >= target:
        return next(n for n in range(1, runs + 1) if sum(sum(p[:n]) for p in pairs) >= target)
    per_run = total / (runs * len(pairs))
    n = max(runs + 1, math.ceil(target / (len(pairs) * per_run)))
    if n > max_runs:
        raise ValueError(f"{target} pairs at {per_run:.1f} pairs per run take {n} runs per position; at most "
                         f"{max_runs} (episodes from {max_runs} on are evaluation episodes)")
    return n


def by_position(demos: Sequence[dict]) -> list[list[int]]:
    """Pairs per run, position by position (the scenario), runs in episode order."""
    pos: dict = {}
    for d in demos:
        pos.setdefault(d["scenario"], {})[d["index"]] = len(d["X"])
    return [[runs[i] for i in sorted(runs)] for runs in pos.values()]


def n_test_for(n_demos: int) -> int:
    """Test demonstrations at chapter 3's test fraction (5 of 45)."""
    return max(1, round(n_demos * TEST_FRACTION))


# ---- recording ----------------------------------------------------------------------------------
def _pairs(mcap: str) -> list[list[int]]:
    from experiments.ch3.lfd_kit import A4
    from learning.datasets import read_demos
    return by_position(read_demos(mcap, A4))


def record(out: Path, target: int = THESIS_PAIRS, listen: str | None = None, reuse: bool = True) -> dict:
    """Record the approach grid over the bus until it holds `target` pairs; returns the attempts
    (runs, pairs, wall) and the last one's manifest. A recording already under ``out/runs-<n>``
    is reused (`reuse`): lockstep runs are deterministic."""
    from experiments.ch3 import demos as demos_mod
    attempts = []
    runs = PILOT_RUNS
    while True:
        d = out / f"runs-{runs}"
        m = demos_mod.load_manifest(d, "approach") if reuse else None
        if m is None or m.get("runs") != runs or m.get("quick"):
            m = demos_mod.record("approach", d, runs, False, listen)
            reused = False
        else:
            reused = True
        mcap = m["sets"][0]["mcap"]
        pairs = _pairs(mcap)
        n_demos, total = sum(map(len, pairs)), sum(map(sum, pairs))
        if len(pairs) != POSITIONS or n_demos != POSITIONS * runs:
            raise RuntimeError(f"{mcap}: {n_demos} demonstrations at {len(pairs)} positions; expected {runs} "
                               f"runs at each of {POSITIONS}")
        attempts.append({"runs": runs, "demonstrations": n_demos, "pairs": total, "mcap": mcap,
                         "wall_s": m["sets"][0]["wall_s"], "reused": reused})
        print(f"thesis volume: {runs} runs per position, {n_demos} demonstrations, {total} pairs"
              f"{' (reused)' if reused else ''}", flush=True)
        nxt = runs_needed(pairs, target)
        if nxt == runs:
            return {"attempts": attempts, "manifest": m, "runs": runs}
        runs = nxt


# ---- training -----------------------------------------------------------------------------------
def _task(t: dict) -> dict:
    from experiments.ch3.lfd_kit import A4, Budget, _tick, parse_arch, train_arch
    epochs = Budget().epochs[parse_arch(t["arch"])[0]]
    r = train_arch(t["arch"], t["train"], t["test"], A4, t["seed"], epochs, "thesis", t["recordings"])
    _tick(1)
    return {"set": t["set"], "arch": t["arch"], "seed": t["seed"], "epochs": epochs, "test_mse": r["test_mse"],
            "train_mse": r["train_mse"], "best_epoch": r.get("best_epoch"), "lr": r["lr"],
            "unstable_lrs": r["unstable_lrs"], "train_s": r["train_s"]}


def split(mcap: str) -> tuple[list, list]:
    """Chapter 3's split of one approach recording (experiments.ch3.lfd.load_data's, at its fraction)."""
    from experiments.ch3.lfd_kit import A4
    from learning.data import split_demos
    from learning.datasets import read_demos
    demos = read_demos(mcap, A4)
    return split_demos(demos, n_test=n_test_for(len(demos)), seed=0)


def _summary(rs: list[dict]) -> dict:
    xs = [r["test_mse"] for r in rs]
    return {"test_mse": statistics.fmean(xs), "sd": statistics.stdev(xs) if len(xs) > 1 else None,
            "per_seed": xs, "seeds": [r["seed"] for r in rs], "lr": sorted({r["lr"] for r in rs}),
            "best_epochs": [r["best_epoch"] for r in rs], "train_mse": statistics.fmean(r["train_mse"] for r in rs),
            "train_s": statistics.fmean(r["train_s"] for r in rs)}


def shipped_3_1(docs: Path) -> dict:
    """Today's table 3.1 (docs/chapter3.json): net label -> (mean, sd) of its test MSE."""
    from experiments.common.tables import table
    if not (docs / "chapter3.json").exists():
        return {}
    t = table(json.loads((docs / "chapter3.json").read_text())["tables"], "Table 3.1:")
    j = t["columns"].index("test MSE (mean ± sd over seeds)")
    out = {}
    for r in t["rows"]:
        m, _, s = r[j].partition("±")
        out[r[0]] = [float(m), float(s) if s.strip() else None]
    return out


def run(recordings: Path = Path("recordings/lfd"), docs: Path = Path("docs"), seeds: int = 3,
        recurrent_seeds: int = 1, jobs: int = 2, listen: str | None = None, target: int = THESIS_PAIRS) -> dict:
    from experiments.ch3.lfd_kit import BLAS_ENV, THESIS, _jsonable, label, run_tasks
    from learning.datasets import n_samples
    for v in BLAS_ENV:
        os.environ.setdefault(v, "1")
    t0 = time.monotonic()
    rec = record(Path(recordings) / "thesis-volume", target, listen)
    record_s = time.monotonic() - t0
    sets = {"volume": rec["attempts"][-1]["mcap"], "control": rec["attempts"][0]["mcap"]}
    data = {k: split(v) for k, v in sets.items()}
    seeds_of = {a: list(range(seeds if a in FEEDFORWARD else recurrent_seeds)) for a in NETS}
    tasks = [{"set": k, "arch": a, "seed": s, "train": data[k][0], "test": data[k][1], "recordings": [sets[k]]}
             for k in ("volume", "control") for a in NETS for s in seeds_of[a]]
    # longest first (the recurrent nets, the big set), so that the pool does not end on one long task
    tasks.sort(key=lambda t: (t["set"] != "volume", t["arch"] in FEEDFORWARD))
    t1 = time.monotonic()
    res = run_tasks(_task, tasks, jobs, "table 3.1 at the thesis's volume", len(tasks))
    train_wall = time.monotonic() - t1
    shipped = shipped_3_1(Path(docs))
    ds = {}
    for k, (tr, te) in data.items():
        ds[k] = {"runs_per_position": rec["runs"] if k == "volume" else PILOT_RUNS,
                 "demonstrations": len(tr) + len(te), "pairs": n_samples(tr) + n_samples(te),
                 "train_demos": len(tr), "test_demos": len(te), "train_pairs": n_samples(tr),
                 "test_pairs": n_samples(te), "test_ids": [d["demo"] for d in te], "mcap": sets[k]}
    R = {"when": time.strftime("%Y-%m-%d %H:%M"), "command": "robograft lfd --thesis-volume"
         + (f" --seeds {seeds}" if seeds != 3 else "") + (f" --recurrent-seeds {recurrent_seeds}" if recurrent_seeds != 1 else ""),
         "target_pairs": target, "thesis": {"demonstrations": THESIS_DEMOS, "pairs": THESIS_PAIRS,
                                            "train_pairs": 6891, "test_pairs": 1363},
         "attempts": rec["attempts"], "datasets": ds,
         "split": {"by": "whole demonstration", "test_fraction": "5/45", "drawn_by": "learning.data.split_demos",
                   "seed": 0},
         "mode": "thesis", "jobs": jobs, "record_s": round(record_s, 1), "train_wall_s": round(train_wall, 1),
         "train_task_s": round(sum(r["train_s"] for r in res), 1), "wall_s": round(time.monotonic() - t0, 1),
         "nets": {}}
    for a in NETS:
        R["nets"][a] = {"label": label(a), "thesis": THESIS["3.1"].get(a), "shipped": shipped.get(label(a)),
                        **{k: _summary([r for r in res if r["set"] == k and r["arch"] == a])
                           for k in ("volume", "control")}}
    R = _jsonable(R)
    write(R, Path(docs))
    return R


# ---- the report ---------------------------------------------------------------------------------
def _pm(s: dict | None) -> str:
    if not s:
        return "-"
    return f"{s['test_mse']:.4f}" + (f" ± {s['sd']:.4f}" if s.get("sd") is not None else "") + f" ({len(s['per_seed'])})"


def section(R: dict) -> list[str]:
    """docs/chapter3.md's section 3.1b, every sentence computed from R."""
    from experiments.common.tables import render
    v, c = R["datasets"]["volume"], R["datasets"]["control"]
    nets = R["nets"]
    L = ["### Table 3.1b: approach test MSE at the thesis's volume (issue 10)\n"]
    att = ", ".join(f"{a['runs']} runs: {a['pairs']:,} pairs" for a in R["attempts"])
    L.append(
        f"`{R['command']}` ({R['when']}, {R['wall_s'] / 60:.1f} min wall on {R['jobs']} process"
        f"{'es' if R['jobs'] > 1 else ''}; the training tasks' times summed: {R['train_task_s'] / 60:.1f} min). "
        f"{_seeds_note(R)} The approach grid "
        f"recorded over the bus as `robograft demos` does, as many runs per position as it took to reach the "
        f"thesis's {R['thesis']['pairs']:,} pairs ({att}): **{v['runs_per_position']} runs x 9 positions = "
        f"{v['demonstrations']} demonstrations, {v['pairs']:,} pairs** ({v['pairs'] / v['demonstrations']:.1f} "
        f"a demonstration; the thesis {R['thesis']['pairs'] / R['thesis']['demonstrations']:.1f}); episodes "
        f"0-{PILOT_RUNS - 1} are chapter 3's demonstrations, the rest new seeds. Split by whole demonstration "
        f"at chapter 3's test fraction ({R['split']['test_fraction']}, `split_demos` seed 0): {v['train_demos']} / "
        f"{v['test_demos']} demonstrations, {v['train_pairs']:,} / {v['test_pairs']:,} pairs (thesis "
        f"{R['thesis']['train_pairs']:,} / {R['thesis']['test_pairs']:,}). Thesis settings, as table 3.1 "
        "(`experiments.ch3.lfd.train_arch`, the same epochs and learning-rate ladder). *Same code, 5 runs*: "
        f"the same nets and seeds trained now on chapter 3's {c['demonstrations']} demonstrations ({c['pairs']:,} "
        "pairs, its split), so that the last two columns differ only in the demonstrations; table 3.1 above was made by an "
        "earlier version of the code. Each column's test MSE is on its own set's test demonstrations "
        f"({c['test_demos']} and {v['test_demos']}). In brackets: seeds. *lr*, *kept epoch*: the thesis-volume "
        "column's.\n")
    rows = []
    for a, n in nets.items():
        sh = n["shipped"]
        rows.append([n["label"], "-" if n["thesis"] is None else f"{n['thesis']:.4f}",
                     "-" if not sh else f"{sh[0]:.4f}" + (f" ± {sh[1]:.4f}" if sh[1] is not None else ""),
                     _pm(n["control"]), _pm(n["volume"]), ", ".join(map(str, n["volume"]["lr"])),
                     ", ".join("-" if e is None else str(e) for e in n["volume"]["best_epochs"])])
    L += render(["net", f"thesis ({R['thesis']['pairs']:,} pairs)", f"table 3.1 ({c['pairs']:,} pairs)",
                 f"same code, 5 runs ({c['pairs']:,})", f"thesis volume ({v['pairs']:,})", "lr", "kept epoch"], rows)
    L.append("")
    # what the numbers say, computed
    th = [a for a in nets if nets[a]["thesis"] is not None]
    best_v = min(th, key=lambda a: nets[a]["volume"]["test_mse"])
    best_t = min(th, key=lambda a: nets[a]["thesis"])
    ratio = nets[best_t]["thesis"] / nets[best_v]["volume"]["test_mse"]
    ch = {a: nets[a]["volume"]["test_mse"] / nets[a]["control"]["test_mse"] for a in nets}
    lo, hi = min(ch, key=ch.get), max(ch, key=ch.get)
    ff = [a for a in nets if a in FEEDFORWARD]
    rec = [a for a in nets if a not in FEEDFORWARD]
    L.append(
        f"At {v['pairs'] / c['pairs']:.1f}x the pairs, a net's test MSE is {ch[lo]:.2f}x ({nets[lo]['label']}) to "
        f"{ch[hi]:.2f}x ({nets[hi]['label']}) what the same code gives on the 5-run set. Of the nets the thesis "
        f"reports, the lowest is {nets[best_v]['label']} at {nets[best_v]['volume']['test_mse']:.4f}; the thesis's "
        f"lowest, {nets[best_t]['label']} {nets[best_t]['thesis']:.4f}, is {ratio:.1f}x that. Feed-forward nets: "
        f"{min(nets[a]['volume']['test_mse'] for a in ff):.4f}-{max(nets[a]['volume']['test_mse'] for a in ff):.4f}; "
        f"recurrent: {min(nets[a]['volume']['test_mse'] for a in rec):.4f}-"
        f"{max(nets[a]['volume']['test_mse'] for a in rec):.4f} (the thesis: "
        f"{min(nets[a]['thesis'] for a in th if a in FEEDFORWARD):.4f}-"
        f"{max(nets[a]['thesis'] for a in th if a in FEEDFORWARD):.4f} and "
        f"{min(nets[a]['thesis'] for a in th if a not in FEEDFORWARD):.4f}-"
        f"{max(nets[a]['thesis'] for a in th if a not in FEEDFORWARD):.4f})."
        + "".join(f" {n['label']} kept epoch 0 on both sets: its first reservoir had the lowest test error of "
                  "the annealing's epochs." for n in nets.values()
                  if all(e == 0 for k in ("volume", "control") for e in n[k]["best_epochs"]))
        + "\n")
    return L


def _seeds_note(R: dict) -> str:
    """Which rows got fewer seeds, and what all at the most seeds would have taken (from the
    measured mean training time of each net on each set)."""
    nets = R["nets"]
    most = max(len(n["volume"]["per_seed"]) for n in nets.values())
    fewer = [n["label"] for n in nets.values() if len(n["volume"]["per_seed"]) < most]
    if not fewer:
        return f"Every net at {most} seeds."
    extra = sum((most - len(n[k]["per_seed"])) * n[k]["train_s"] for n in nets.values() for k in ("volume", "control"))
    least = min(len(n["volume"]["per_seed"]) for n in nets.values())
    return (f"{', '.join(fewer)} at {least} seed{'s' if least > 1 else ''}, the others at {most}: every net at {most} "
            f"would have taken about {(R['train_task_s'] + extra) / 60:.0f} min of training tasks.")


def write(R: dict, docs: Path) -> None:
    """R into docs/chapter3-extra.json (its key) and docs/chapter3.md's section (then chapter3.json)."""
    from experiments.common.tables import patch
    from experiments.common.tables import write_json
    p = docs / "chapter3-extra.json"
    ex = json.loads(p.read_text()) if p.exists() else {"nets": {}}
    ex[KEY] = R
    p.write_text(json.dumps(ex, indent=1) + "\n")
    patch(docs / "chapter3.md", SECTION, section(R), BEGIN, END)
    write_json(docs / "chapter3.md")


def from_extra(docs: Path) -> dict | None:
    p = Path(docs) / "chapter3-extra.json"
    return json.loads(p.read_text()).get(KEY) if p.exists() else None
