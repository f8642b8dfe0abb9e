"""Chapter 3's training kit: the thesis's budget and numbers, the net families' names, the
learning-rate ladder a net of table 3.1 is trained down, and the pool the trainings and
evaluations run in.

`robograft lfd` (experiments/ch3/lfd.py) is built on it, and so is the study of table 3.1 at the
thesis's volume (experiments/beyond/volume.py), which trains the same nets the same way.
"""
from __future__ import annotations

import dataclasses
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from tqdm import tqdm

from robograft.pool import BLAS_ENV  # noqa: F401 - lfd and volume set them before their pools

A4 = ["target.x", "target.y", "target.size", "target.visible"]
A5 = ["target.x", "target.y", "target.size", "target.time", "target.visible"]
O4 = ["obstacle.x", "obstacle.y", "obstacle.size", "obstacle.visible"]
O5 = ["obstacle.x", "obstacle.y", "obstacle.size", "obstacle.time", "obstacle.visible"]
OUT = ["forward", "turn"]
APPROACH_EVAL_INDEX = 100  # evaluation episodes are not the demonstrations' (indices 0..runs-1)
DAGGER_INDEX = 500  # DAgger rollouts: neither the evaluation episodes nor each other
THESIS = {
    "3.1": {"ffnn-5": 0.0033, "ffnn-10": 0.0033, "ffnn-20": 0.0037, "mffnn-5": 0.0036, "mffnn-10": 0.0035,
            "mffnn-20": 0.0036, "rnn-5": 0.0233, "rnn-10": 0.045, "mesn-100": 0.042},
    # positions 9..1 then the average, as in the thesis's table 3.2
    "3.2": {"defined": [22.8, 23.2, 22.9, 19.5, 18.0, 19.6, 13.2, 11.5, 12.0, 18.1],
            "ffnn-5": [28.8, 28.1, 26.1, 22.4, 25.5, 25.3, 15.3, 20.2, 13.2, 22.8],
            "ffnn-10": [21.3, 20.1, 19.1, 19.2, 22.0, 23.2, 13.3, 10.3, 14.4, 18.1],
            "ffnn-20": [23.9, 24.6, 25.2, 19.2, 22.1, 23.2, 13.3, 10.3, 14.4, 19.6],
            "mffnn-5": [25.1, 23.1, 26.1, 21.7, 18.9, 24.8, 21.4, 12.9, 16.6, 21.2],
            "mffnn-10": [22.5, 20.5, 22.7, 15.4, 18.2, 21.1, 13.8, 10.8, 12.8, 17.5],
            "mffnn-20": [23.5, 23.1, 22.8, 20.4, 19.5, 21.3, 11.6, 11.9, 14.1, 18.7],
            "rnn-5": [29.6, 20.4, 26.4, 22.6, 13.7, 19.2, 14.9, 11.5, 10.9, 18.8],
            "rnn-10": [24.4, 24.2, 24.4, 28.7, 23.9, 24.6, 14.6, 23.8, 21.0, 23.3],
            "mesn-100": [25.0, 26.1, 26.8, 21.2, 21.1, 20.0, 16.9, 14.2, 12.6, 20.4]},
    "3.3": {"ffnn-5": 0.0128, "ffnn-10": 0.0114, "ffnn-20": 0.064},
    "3.4": {"defined": 0.81, "learned": 0.87, "runs": 30},
}


# ---- budget -----------------------------------------------------------------------------------
@dataclasses.dataclass
class Budget:
    quick: bool = False
    runs: int = 5
    """approach demonstrations per position (thesis: 5)"""
    n_test: int = 5
    """approach test demonstrations (thesis: 5 of 45)"""
    seeds: int = 3
    archs: tuple = ("ffnn-5", "ffnn-10", "ffnn-20", "mffnn-5", "mffnn-10", "mffnn-20",
                    "rnn-5", "rnn-10", "rnn-20", "mrnn-5", "mrnn-10", "mrnn-20",
                    "esn-50", "esn-100", "esn-200", "mesn-50", "mesn-100", "mesn-200")
    """the thesis's 3.4.1 (mRNN 5/10/20 and ESN/mESN 50/200 were run there and failed)"""
    modern: tuple = ("ffnn-10", "mffnn-10")
    """architectures also trained in the modern mode (Adam, early stopping on validation demos)"""
    avoid_sizes: tuple = (5, 10, 20)
    epochs: dict = dataclasses.field(default_factory=lambda: {"ffnn": 100, "mffnn": 100, "rnn": 100, "esn": 1000,
                                                              "avoid": 500})
    eval_runs: int = 4
    """table 3.2 runs per position and seed (thesis: 4)"""
    combined_episodes: int = 200
    """table 3.4 seeded episodes per controller: episodes 0-4 of the 40 starts of combined_report
    (no choice is made on them)"""
    val_episodes: int = 60
    """episodes 0-2 of the 20 starts of combined_val: controller-best is chosen on these"""
    dagger_iters: int = 3
    dagger_rollouts: int = 2
    """DAgger rollouts per combined start and iteration"""
    dagger_epochs: dict = dataclasses.field(default_factory=lambda: {"approach": 100, "avoid": 200})
    eval_timeout: float | None = None
    """cap on scenario timeouts in evaluation (quick mode only)"""
    bus_check: int = 9
    """episodes of controller-best re-run over the bus against the in-process result"""

    @classmethod
    def make(cls, quick: bool, seeds: int | None) -> "Budget":
        if not quick:
            return cls(seeds=seeds or 3)
        return cls(quick=True, runs=1, n_test=2, seeds=seeds or 1,
                   archs=("ffnn-5", "mffnn-5", "rnn-5", "mesn-20"), modern=("ffnn-5",), avoid_sizes=(5,),
                   epochs={"ffnn": 5, "mffnn": 5, "rnn": 5, "esn": 5, "avoid": 5}, eval_runs=1,
                   combined_episodes=10, val_episodes=4, dagger_iters=1, dagger_rollouts=1,
                   dagger_epochs={"approach": 5, "avoid": 5}, eval_timeout=8.0, bus_check=2)


def parse_arch(arch: str) -> tuple[str, int, bool]:
    """'mffnn-10' -> ('mffnn', 10, False); 'mesn-100' -> ('esn', 100, True): one ESN per output
    (the thesis's mESN), saved as a 'concat' composite."""
    fam, _, size = arch.partition("-")
    per_output = fam in ("mesn", "mrnn")
    return (fam[1:] if per_output else fam), int(size), per_output


def label(arch: str) -> str:
    fam, size, per_output = parse_arch(arch)
    name = {"ffnn": "FFNN", "mffnn": "mFFNN", "rnn": "RNN", "esn": "ESN"}[fam]
    return f"{'m' if per_output else ''}{name}-{size}h"


# ---- worker plumbing --------------------------------------------------------------------------
def _tick(n: int = 1) -> None:
    from robograft import pool
    pool.tick(n)


def run_tasks(fn: Callable, tasks: list, jobs: int, desc: str, total_units: int) -> list:
    """fn(task) for every task, on the sweep's pool (robograft.pool: `jobs` spawned processes, 1:
    in this process, or Ray's workers after `--ray`); a bar over the work units the tasks report
    (episodes, trainings)."""
    from robograft import pool
    bar = tqdm(total=total_units, desc=desc, unit="u", file=sys.stderr, leave=False, dynamic_ncols=True)
    try:
        return pool.current(jobs).map(fn, tasks, progress=bar.update)
    finally:
        bar.close()


# ---- training ---------------------------------------------------------------------------------
def train_arch(arch: str, train: list, test: list, inputs: list[str], seed: int, epochs: int,
               mode: str = "thesis", recordings: Sequence[str] = ()) -> dict:
    """One architecture of table 3.1 (or 3.3); returns policy, history, errors, the lr used."""
    from learning.train import TrainConfig
    fam, size, per_output = parse_arch(arch)
    t0 = time.monotonic()
    last, tried = None, []
    # The thesis's learning rate first. Online SGD with momentum 0.8 at lr 0.05 is on the edge of
    # stability on standardised inputs (pybrain fed raw ones): a run that diverges, or whose
    # training error at some epoch exceeds the untrained net's, is unstable and is retrained
    # with the next smaller rate; the tables give the rate used. (The ESN's annealing accepts
    # worse reservoirs by design and is not judged so.)
    for lr in LR_LADDER:
        cfg = TrainConfig(family=fam, hidden=size, epochs=epochs, seed=seed, mode=mode, progress=False, lr=lr)
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                r = _train_arch(cfg, per_output, train, test, inputs, recordings)
        except FloatingPointError as e:
            last = e
            tried.append(lr)
            if mode != "thesis":
                break
            continue
        h = r["history"]["train"]
        unstable = mode == "thesis" and fam != "esn" and max(h[1:], default=0.0) > h[0]
        if unstable and lr != LR_LADDER[-1]:
            tried.append(lr)
            continue
        return {"arch": arch, "seed": seed, "mode": mode, "lr": lr if mode == "thesis" else None,
                "unstable_lrs": tried, "unstable": unstable, **r, "train_s": time.monotonic() - t0}
    raise last


LR_LADDER = (0.05, 0.02, 0.01, 0.005)


def per_output_seed(seed: int, j: int) -> int:
    """The seed of output j's net in a one-net-per-output model (mESN, mRNN): every output's apart
    from the model's seed and from each other, so no part starts from the one-net model's weights
    (the ESN of the same seed): the turn is a linear function of x that any reservoir's readout
    fits, so with the forward part on the ESN's own reservoir the mESN equalled the ESN."""
    return seed + 1000 * (j + 1)


def _train_arch(cfg, per_output: bool, train: list, test: list, inputs: list[str], recordings) -> dict:
    from learning.policy import make_composite
    from learning.train import train_policy
    seed = cfg.seed
    if not per_output:
        r = train_policy(train, test, input_fields=inputs, output_fields=OUT, config=cfg, recordings=list(recordings))
        policy, history, best = r.policy, r.history, r.best_epoch
        test_mse, train_mse = policy.meta["test_mse"], policy.meta["train_mse"]
    else:
        parts, hists = [], []
        for j, out in enumerate(OUT):
            one = lambda ds: [{**d, "Y": d["Y"][:, [j]]} for d in ds]  # noqa: E731
            # One net per output, each its own (thesis 2.3: one reservoir per output), each drawn
            # from its own seed: with the model's seed every mESN part would start from the ESN's
            # reservoir and the mESN would equal the ESN.
            cfg_j = dataclasses.replace(cfg, seed=per_output_seed(cfg.seed, j))
            r = train_policy(one(train), one(test), input_fields=inputs, output_fields=[out], config=cfg_j,
                             recordings=list(recordings))
            parts.append(r.policy)
            hists.append(r.history)
        # Equal sample counts per output: the two-output MSE is the mean of the parts' MSEs.
        test_mse = float(np.mean([p.meta["test_mse"] for p in parts]))
        train_mse = float(np.mean([p.meta["train_mse"] for p in parts]))
        n = min(len(h["epoch"]) for h in hists)
        history = {"epoch": hists[0]["epoch"][:n], "val": [],
                   "train": [float(np.mean([h["train"][i] for h in hists])) for i in range(n)],
                   "test": [float(np.mean([h["test"][i] for h in hists])) for i in range(n)] if test else []}
        best = None
        policy = make_composite("concat", parts, inputs, OUT,
                                {"test_mse": test_mse, "train_mse": train_mse, "seed": seed,
                                 "recordings": list(recordings), "best_epochs": [p.meta["training"]["best_epoch"]
                                                                                 for p in parts]})
    return {"policy": policy, "history": history, "best_epoch": best, "test_mse": test_mse, "train_mse": train_mse}


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    return o


def watch_config(quick: bool = False):
    """Table 3.2's watch after the success judgement: sim.episode.SettleConfig's defaults (--quick:
    3 s, only to show the procedure runs)."""
    from sim.episode import SettleConfig
    return SettleConfig(watch_s=3.0) if quick else SettleConfig()


# ---- the procedure ----------------------------------------------------------------------------
def _mean_sd(xs: Sequence[float]) -> tuple[float, float]:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if not xs:
        return float("nan"), float("nan")
    return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else 0.0)


# Table 3.1 at the thesis's volume: a study of its own (experiments/beyond/volume.py) writes it into
# chapter3.md between these markers, and lfd's report keeps what is there.
VOLUME_KEY = "table_3_1_thesis_volume"
VOLUME_BEGIN = ("<!-- lfd: {name} (written by `robograft lfd --thesis-volume` from docs/chapter3-extra.json's "
                + VOLUME_KEY + ") -->")
VOLUME_END = "<!-- /lfd: {name} -->"
VOLUME_SECTION = "table-3.1-volume"
