"""`robograft adapt-wide`: a wider learned target adapter, chosen in closed loop on validation.

Beyond the thesis (4.3.1 trains FFNNs of 5, 7 and 10 hidden units). Near the notebook, where
the controllers decide to stop, `models/adapter-best`'s target net gives a size of 0.32 on
average where the Pioneer sees 0.425 (calibration position 11, the nearest row's centre). The
Nao then walks into the notebook or stops short. Putting the geometric adapter's size in its
place raised controller-best's validation successes from 20 to 39 of 60 (docs/migrations.md).
A wider net fits the sizes at the end of the range better.

Candidates: the target net as the "modern" net of `robograft adapt` (learning/train.py: Adam,
standardised data, early stopping), at `--hidden` units and `--seeds`, on the same
calibration (`recordings/calibration/calibration-target.mcap`, its 13 training positions; the
9 test positions give the test MSE). The early stopping holds out two training positions of
the far rows (never the nearest row, 10-12, nor 13), drawn by the seed. Each candidate runs
beside `adapter-best`'s obstacle net, as one adapter, with the same visibility rule
(services/adapter.py).

The choice: every candidate, and `models/adapter-best` as the incumbent, drives the Nao on
`combined_val` episodes 0-2 (60 episodes) with each controller (`--controllers`) and the
modelled mapper. The highest mean success over the controllers is copied to `--out`
(default models/adapter-wide), and its `.json` gains `selected_on`. No report episode is used.
Results go to `--json` (default docs/migrations/adapter-wide.json).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

CONTROLLERS = ("models/controller-best-env", "defined")
INCUMBENT = "models/adapter-best"
VAL_SCENARIOS, VAL_INDICES = "combined_val", (0, 1, 2)
NEAR_ROW, EMPTY = (10, 11, 12), 13


def held_out(positions, seed: int, n: int = 2) -> list[int]:
    """The training positions early stopping holds out: `n` of the far rows, drawn by `seed`."""
    pool = sorted(p for p in positions if p not in NEAR_ROW and p != EMPTY)
    if len(pool) <= n:
        raise ValueError(f"need more than {n} far training positions to hold {n} out; have {pool}")
    return sorted(int(p) for p in np.random.default_rng(seed).choice(pool, n, replace=False))


def obstacle_net(incumbent: str) -> Path:
    """The obstacle net the incumbent adapter carries (its `.json` parts), beside it by name."""
    meta = json.loads(Path(incumbent).with_suffix(".json").read_text())
    name = ((meta.get("parts") or {}).get("obstacle") or {}).get("from", "adapter-obstacle-5")
    return Path(incumbent).parent / Path(str(name)).name


def train_candidate(cal, hidden: int, seed: int, out_stem: Path, calibration: str, incumbent: str = INCUMBENT) -> dict:
    from experiments.ch4.adapt import demos
    from learning.combine import combine
    from learning.policy import load_policy, save_policy
    from learning.train import TrainConfig, train_policy
    from services.adapter import adapter_input_fields, adapter_output_fields
    tr, te = demos(cal, "target", "train"), demos(cal, "target", "test")
    hold = held_out([int(d["demo"].rsplit("-", 1)[1]) for d in tr], seed)
    cfg = TrainConfig(family="ffnn", mode="modern", hidden=hidden, epochs=500, seed=seed, progress=False,
                      val_ids=tuple(f"target-{p}" for p in hold))
    t0 = time.monotonic()
    res = train_policy(tr, te, input_fields=adapter_input_fields("target"), output_fields=adapter_output_fields("target"),
                       config=cfg, recordings=[calibration])
    pol = res.policy
    pol.meta["name"] = f"adapter-target-wide-{hidden}-s{seed}"
    obs_stem = obstacle_net(incumbent)
    obstacle = load_policy(obs_stem)
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    base = json.loads(Path(incumbent).with_suffix(".json").read_text())
    save_policy(combine({"target": (pol, "target"), "obstacle": (obstacle, "obstacle")}, out_stem.name), out_stem,
                meta_extra={"recordings": base.get("recordings", []), "time_passes_through": True,
                            "note": f"target: modern FFNN {hidden}h seed {seed} (robograft adapt-wide); "
                                    f"obstacle: {obs_stem.name} ({Path(incumbent).name}'s)"})
    return {"stem": str(out_stem), "hidden": hidden, "seed": seed, "held_out": hold, "best_epoch": res.best_epoch,
            "train_mse": pol.meta["train_mse"], "val_mse": pol.meta.get("val_mse"), "test_mse": pol.meta["test_mse"],
            "seconds": round(time.monotonic() - t0, 1)}


def validate(adapter: str, controllers, jobs: int, limit: int | None, progress: bool) -> dict:
    from experiments.common.evaluate import Row, plan, row_summary, run_row
    tasks = plan(VAL_SCENARIOS, VAL_INDICES, limit)
    out = {}
    for c in controllers:
        eps = run_row(Row("nao", c, adapter, "modelled"), tasks, jobs, progress, f"val {Path(adapter).name} {Path(c).name}")
        out[c] = row_summary(eps)
    out["mean_rate"] = float(np.mean([out[c]["rate"] for c in controllers]))
    return out


def run(hidden, seeds, controllers, calibration: str, work: Path, out: Path, json_path: Path, jobs: int = 2,
        limit: int | None = None, progress: bool = True, incumbent: str = INCUMBENT) -> dict:
    from experiments.ch4.calibrate import load_calibration
    from experiments.common.shipping import ship
    t0 = time.monotonic()
    cal = load_calibration(calibration)
    cands = [train_candidate(cal, h, s, work / f"adapter-wide-{h}-s{s}", calibration, incumbent)
             for h in hidden for s in seeds]
    for c in cands:
        print(f"adapt-wide: {Path(c['stem']).name}: test MSE {c['test_mse']:.5f} (epoch {c['best_epoch']}, "
              f"{c['seconds']:.0f} s)", file=sys.stderr)
    val = {incumbent: validate(incumbent, controllers, jobs, limit, progress)}
    for c in cands:
        val[c["stem"]] = validate(c["stem"], controllers, jobs, limit, progress)
        print(f"adapt-wide: {Path(c['stem']).name}: validation " + ", ".join(
            f"{Path(k).name} {v['successes']}/{v['episodes']}" for k, v in val[c["stem"]].items() if k != "mean_rate"),
            file=sys.stderr)
    best = max((c["stem"] for c in cands), key=lambda s: val[s]["mean_rate"])
    selected_on = {"scenarios": VAL_SCENARIOS, "indices": list(VAL_INDICES), "scenario_limit": limit,
                   "metric": "mean success over " + ", ".join(controllers) + " (Nao, modelled mapper)",
                   "value": val[best]["mean_rate"], "candidates": {Path(k).name: v["mean_rate"] for k, v in val.items()},
                   "incumbent": {"model": incumbent, "value": val[incumbent]["mean_rate"]},
                   "never_used_for": "any reported rate (combined_report)"}
    out.parent.mkdir(parents=True, exist_ok=True)
    ship(best, out, selected_on)
    res = {"calibration": calibration, "controllers": list(controllers), "candidates": cands, "validation": val,
           "chosen": Path(best).name, "shipped_as": str(out), "selected_on": selected_on,
           "wall_s": round(time.monotonic() - t0, 1), "created": time.strftime("%Y-%m-%d %H:%M:%S")}
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(res, indent=1) + "\n")
    return res


def cmd_adapt_wide(args) -> int:
    if not Path(args.calibration).exists():
        print(f"robograft adapt-wide: no calibration {args.calibration} (make it with "
              "`robograft calibrate --objects target`)", file=sys.stderr)
        return 2
    from services.learned import model_exists
    for c in args.controllers.split(","):
        if c != "defined" and not model_exists(c):
            print(f"robograft adapt-wide: no controller {c!r} (models/NAME with .pt and .json, or 'defined')",
                  file=sys.stderr)
            return 2
    r = run(args.hidden, args.seeds, tuple(args.controllers.split(",")), args.calibration, Path(args.recordings),
            Path(args.out), Path(args.json), args.jobs, args.limit, progress=not args.no_progress)
    print(f"chosen: {r['chosen']} (validation mean {100 * r['selected_on']['value']:.1f} %; incumbent "
          f"{INCUMBENT} {100 * r['selected_on']['incumbent']['value']:.1f} %) -> {r['shipped_as']}; "
          f"results {args.json}; {r['wall_s'] / 60:.1f} min")
    return 0


def add_parser(sub) -> None:
    from robograft.options import int_list, positive_int
    p = sub.add_parser("adapt-wide", help="a wider learned target adapter (beyond chapter 4), chosen on combined_val")
    p.add_argument("--hidden", type=int_list(1, 1024), default="32,64", help="comma-separated hidden sizes of the candidates")
    p.add_argument("--seeds", type=int_list(), default="0,1", help="comma-separated training seeds")
    p.add_argument("--controllers", default=",".join(CONTROLLERS),
                   help="comma-separated controllers whose mean validation success chooses")
    p.add_argument("--calibration", default="recordings/calibration/calibration-target.mcap",
                   help="the target's calibration (robograft calibrate)")
    p.add_argument("--recordings", default="recordings/adapt-wide", help="where the candidates go")
    p.add_argument("--out", default="models/adapter-wide", help="where the chosen adapter goes")
    p.add_argument("--json", default="docs/migrations/adapter-wide.json", help="the results file")
    p.add_argument("--limit", type=positive_int, default=None, help="the first N validation scenarios only (smoke)")
    p.add_argument("--jobs", type=positive_int, default=2, help="episode processes")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(fn=cmd_adapt_wide)
