"""`robograft ch4-choices`: chapter 4 with the chapter's own choices (issue 10 item 3): the
adapters of table 4.1 over training seeds (mean ± sd), and tables 4.2 / 4.3 with the learned
controllers the thesis used (models/approach-best, the mFFNN-10h of 4.4; models/avoid-best).

  robograft ch4-choices [--seeds 0,1,2] [--calibration recordings/calibration] [--jobs 2]

`robograft adapt` trains every adapter of table 4.1 once (seed 0); a single seed cannot say
whether FFNN-10h's lower error than FFNN-5h's is the size or the draw. Here the same nets
(experiments/ch4/adapt.py `train_all`: the thesis's online SGD, lr 0.1, momentum 0.8, decay x0.99,
1000 epochs, the epoch with the lowest test error kept, 4.3.1; and the modern net, Adam with
early stopping on held-out training positions) are trained with each seed, into
recordings/adapt-seeds/s<seed>/ (models/ is not touched), and each row of table 4.1 is
given as the mean and the sample standard deviation over the seeds, with every seed's value.
The thesis-mode rows keep the thesis's selection (the test set picks the epoch), so they are
optimistic; the spread over seeds is still what the table could not show.

Tables 4.2 / 4.3 (4.4): the controller output error against the defined controller on the
Pioneer's observation at the same position (experiments/ch4/adapt.py `controller_errors`: mean
squared difference over forward and turn, clipped to [-1, 1]; 13 positions as the thesis and
the 9 test positions), with the learned controller the thesis used, for each seed's correct
adapter (its best net of each object by test MSE, behind PioneerHold, as `models/adapter-best`)
and wrong adapter (the other object's), mean ± sd over the seeds; and, once, the shipped
adapters: models/adapter-best, models/adapter-memory (learned visibility) when it exists, the
geometric adapter and none.

Writes docs/chapter4-choices.json and the section "Chapter 4 with the chapter's own choices"
of docs/chapter4.md.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from experiments.ch4 import adapt as adapt_mod
from experiments.common import QUICK_DIR
from experiments.ch4 import calibrate as cal_mod


CONTROLLERS = {"approach": "models/approach-best", "avoid": "models/avoid-best"}
"""the learned controllers of tables 4.2 / 4.3: the thesis's choices of chapter 3 (mFFNN-10h for
the approach behaviour, 4.4; FFNN-20h for avoid), as `robograft select` shipped them"""
SWAP = {"target": "obstacle", "obstacle": "target"}
THESIS_ROWS = ("learned on Pioneer", "correct, defined", "correct, learned", "wrong, defined", "wrong, learned")
"""the rows of tables 4.2 / 4.3 in the thesis's order"""


def controller_rows(cals: dict, adapters: dict, learned: dict) -> dict:
    """{behaviour: {split: {row: {error, std, n}}}}: tables 4.2 / 4.3 for the given adapters."""
    from services.controller import ControllerConfig, DefinedController
    out = {}
    for obj, beh in adapt_mod.BEHAVIOUR_OF.items():
        c = cals[obj]
        ref = DefinedController(ControllerConfig(behaviour=beh))
        defined = DefinedController(ControllerConfig(behaviour=beh))
        out[beh] = {}
        for split, which in (("train13", "train"), ("test9", "test")):
            numbers = [n for n, p in c.items() if p.split == which]
            rows = {"learned on Pioneer": (learned[beh], None)}
            for a, ad in adapters.items():
                rows[f"{a}, defined"] = (defined, ad)
                rows[f"{a}, learned"] = (learned[beh], ad)
            out[beh][split] = {}
            for k, (ctrl, ad) in rows.items():
                v = adapt_mod.controller_errors(c, numbers, ctrl, ref, ad)
                out[beh][split][k] = {"error": float(v.mean()), "std": float(v.std()), "n": int(len(v))}
    return out


def run(seeds: tuple, calibration: Path, out: Path, jobs: int = 2, progress: bool = True, quick: bool = False,
        models_dir: Path = Path("models")) -> dict:
    from learning.policy import load_policy
    from services.adapter import LearnedAdapter
    from services.learned import LearnedController
    learned = {b: LearnedController(models_dir / Path(stem).name, obs_kind="pioneer") for b, stem in CONTROLLERS.items()}
    files = {o: calibration / f"calibration-{o}.mcap" for o in cal_mod.OBJECTS}
    missing = [str(f) for f in files.values() if not f.exists()]
    if missing:
        raise SystemExit(f"no calibration at {missing}: run `robograft calibrate` first")
    cals = {o: cal_mod.load_calibration(f) for o, f in files.items()}
    base = adapt_mod.QUICK if quick else adapt_mod.AdaptConfig()
    work = Path(QUICK_DIR if quick else "recordings") / "adapt-seeds"
    R = {"seeds": list(seeds), "calibration": {o: str(f) for o, f in files.items()}, "per_seed": {}, "timing": {}}
    t0 = time.monotonic()
    for s in seeds:
        cfg = replace(base, seed=s, workers=jobs, both_size=0)
        d = work / f"s{s}"
        d.mkdir(parents=True, exist_ok=True)
        t = time.monotonic()
        res = adapt_mod.train_all(cals, cfg, d, {o: str(f) for o, f in files.items()}, progress, scratch_dir=d)
        rows = {}
        for obj in cal_mod.OBJECTS:
            row = {f"FFNN-{h}h": res[f"adapter-{obj}-{h}"]["test_mse"] for h in cfg.sizes}
            row[f"modern FFNN-{cfg.modern_size}h"] = res[f"modern-{obj}-{cfg.modern_size}"]["test_mse"]
            # The best size of this seed by test MSE (as `robograft adapt` picks adapter-best).
            best = min(cfg.sizes, key=lambda h: res[f"adapter-{obj}-{h}"]["test_mse"])
            row["best size"] = best
            rows[obj] = row
        # The "wrong" row of table 4.1: the other object's best net of this seed.
        from learning.policy import load_policy
        test_n = {o: [n for n, p in c.items() if p.split == "test"] for o, c in cals.items()}
        for obj, other in (("target", "obstacle"), ("obstacle", "target")):
            a = load_policy(d / f"adapter-{other}-{rows[other]['best size']}")
            b = load_policy(d / f"adapter-{obj}-{rows[obj]['best size']}")
            wrong = LearnedAdapter([a, b], rename={other: obj, obj: other}, hold=False)
            rows[obj]["wrong (the other object's best)"] = adapt_mod.adapter_mse(cals[obj], obj, wrong, test_n[obj])
        nets = [load_policy(d / f"adapter-{o}-{rows[o]['best size']}") for o in cal_mod.OBJECTS]
        tables = controller_rows(cals, {"correct": LearnedAdapter(nets), "wrong": LearnedAdapter(nets, rename=SWAP)},
                                 learned)
        R["per_seed"][str(s)] = {"table41": rows, "tables": tables,
                                 "best_epochs": {k: v["best_epoch"] for k, v in res.items()},
                                 "seconds": round(time.monotonic() - t, 1)}
    R["timing"]["seeds_s"] = round(time.monotonic() - t0, 1)
    shipped_tables(R, cals, learned, models_dir)
    R["timing"]["total_s"] = round(time.monotonic() - t0, 1)
    R["table41"] = summarise(R["per_seed"])
    R["tables_over_seeds"] = summarise_tables(R["per_seed"])
    th = adapt_mod.thesis_values()
    R["thesis"] = {k: th[k] for k in ("table41", "table42", "table43")}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(R, indent=1) + "\n")
    return R


def shipped_tables(R: dict, cals: dict, learned: dict, models_dir: Path) -> None:
    """Tables 4.2 / 4.3 for the shipped adapters (models/adapter-best, models/adapter-memory)."""
    from services.adapter import Adapter, GeometricAdapter, IdentityAdapter, LearnedAdapter
    t = time.monotonic()
    shipped = {"correct": Adapter(str(models_dir / "adapter-best")).core,
               "wrong": LearnedAdapter([models_dir / "adapter-best"], rename=SWAP),
               "geometric": GeometricAdapter(), "identity": IdentityAdapter()}
    if (models_dir / "adapter-memory.pt").exists():
        shipped["memory (learned visibility)"] = Adapter(str(models_dir / "adapter-memory")).core
    R["shipped"] = {"adapters": {k: ("models/adapter-best" if k in ("correct", "wrong") else
                                     "models/adapter-memory" if k.startswith("memory") else k) for k in shipped},
                    "adapter_sha": {k: _sha(models_dir / k) for k in ("adapter-best", "adapter-memory")},
                    "controllers": {b: str(models_dir / Path(stem).name) for b, stem in CONTROLLERS.items()},
                    "tables": controller_rows(cals, shipped, learned)}
    R["timing"]["shipped_tables_s"] = round(time.monotonic() - t, 1)


def _sha(stem: Path) -> str | None:
    import hashlib
    p = Path(stem).with_suffix(".pt")
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16] if p.exists() else None


def summarise(per_seed: dict) -> dict:
    """Per object and row: mean, sample sd (n - 1) and the values, over the seeds."""
    out = {}
    seeds = list(per_seed)
    for obj in cal_mod.OBJECTS:
        out[obj] = {}
        for row in per_seed[seeds[0]]["table41"][obj]:
            vals = [per_seed[s]["table41"][obj][row] for s in seeds]
            if row == "best size":
                out[obj][row] = {"values": vals}
                continue
            v = np.asarray(vals, float)
            out[obj][row] = {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else None,
                             "values": vals}
    return out


def summarise_tables(per_seed: dict) -> dict:
    """Tables 4.2 / 4.3 rows over the seeds: mean and sample sd of the mean error."""
    seeds = list(per_seed)
    first = per_seed[seeds[0]]["tables"]
    out = {}
    for beh, splits in first.items():
        out[beh] = {}
        for split, rows in splits.items():
            out[beh][split] = {}
            for row in rows:
                v = np.array([per_seed[s]["tables"][beh][split][row]["error"] for s in seeds])
                out[beh][split][row] = {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else None,
                                        "values": v.tolist()}
    return out


def cmd_ch4_choices(args) -> int:
    seeds = tuple(int(s) for s in args.seeds.split(","))
    calib = Path(args.calibration or cal_mod.calibration_dir(args.quick))
    out = Path(QUICK_DIR) / "docs" / "chapter4-choices.json" if args.quick else Path(args.out)
    if args.shipped_only:
        from services.learned import LearnedController
        R = json.loads(out.read_text())
        cals = {o: cal_mod.load_calibration(f) for o, f in R["calibration"].items()}
        learned = {b: LearnedController(Path("models") / Path(stem).name, obs_kind="pioneer")
                   for b, stem in CONTROLLERS.items()}
        shipped_tables(R, cals, learned, Path("models"))
        out.write_text(json.dumps(R, indent=1) + "\n")
        args.report_only = True
    if args.report_only:
        write_docs(json.loads(out.read_text()), out.parent / "chapter4.md")
        print(f"{out.parent / 'chapter4.md'}: section rewritten")
        return 0
    R = run(seeds, calib, out, args.jobs, quick=args.quick)
    if not args.quick:
        write_docs(R, out.parent / "chapter4.md")
    for obj, rows in R["table41"].items():
        for row, v in rows.items():
            if "mean" in v:
                print(f"{obj:<9} {row:<34} {v['mean']:.4f} ± {v['sd'] if v['sd'] is None else round(v['sd'], 4)}")
    print(f"total {R['timing']['total_s']:.0f} s -> {out}")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("ch4-choices", help="issue 10: table 4.1 over training seeds (mean ± sd), tables 4.2/4.3 "
                       "with the thesis's learned controllers",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    p.add_argument("--quick", action="store_true", help="adapt --quick's budgets on the quick calibration")
    p.add_argument("--calibration", default=None, help="calibration dir (default recordings/calibration)")
    p.add_argument("--out", default="docs/chapter4-choices.json", help="the results file")
    p.add_argument("--jobs", type=int, default=2, help="training processes")
    p.add_argument("--report-only", action="store_true", help="measure nothing: rewrite the section of "
                   "docs/chapter4.md from the results file")
    p.add_argument("--shipped-only", action="store_true", help="measure tables 4.2/4.3 of the shipped adapters "
                   "again (after models/adapter-best or adapter-memory changed) into the results file, then rewrite "
                   "the section")
    p.set_defaults(fn=cmd_ch4_choices)


# ---- the report ----------------------------------------------------------------------------------
SECTION = ("<!-- ch4-choices: written by `robograft ch4-choices` from docs/chapter4-choices.json -->",
           "<!-- /ch4-choices -->")


def _ms(v: dict, nd: int = 4) -> str:
    return f"{v['mean']:.{nd}f}" + ("" if v.get("sd") is None else f" ± {v['sd']:.{nd}f}")


def section(R: dict) -> str:
    seeds = R["seeds"]
    th41 = R["thesis"]["table41"]
    L = [SECTION[0], "", "## Chapter 4 with the chapter's own choices (issue 10 item 3)", "",
         f"`robograft ch4-choices` (experiments/beyond/ch4_choices.py). Wall time: {json.dumps(R['timing'])}.", "",
         f"### Over seeds: table 4.1 for {len(seeds)} training seeds ({', '.join(map(str, seeds))})", "",
         "The adapters of table 4.1 above (4.3.1: online SGD, lr 0.1, momentum 0.8, decay x0.99, 1000 epochs, the "
         "lowest-test-error epoch kept, as the thesis; the modern net with early stopping on held-out training "
         "positions), trained once per seed on the same calibration; test MSE (x, y, size, visible; 9 test "
         "positions), mean ± sample sd over the seeds, and each seed's value.", "",
         "| adapter | target (red notebook) | seeds | thesis | obstacle (green ball) | seeds | thesis |",
         "|---|---|---|---|---|---|---|"]
    t41 = R["table41"]
    for row in t41["target"]:
        if row == "best size":
            continue
        th = {"FFNN-5h": 0, "FFNN-7h": 1, "FFNN-10h": 2}.get(row)
        tv = lambda o: "-" if th is None else f"{th41[o][th]:.4f}"  # noqa: E731
        vals = lambda o: ", ".join(f"{x:.4f}" for x in t41[o][row]["values"])  # noqa: E731
        L.append(f"| {row} | {_ms(t41['target'][row])} | {vals('target')} | {tv('target')} | "
                 f"{_ms(t41['obstacle'][row])} | {vals('obstacle')} | {tv('obstacle')} |")
    L += ["", f"Best size by test MSE, per seed: target {t41['target']['best size']['values']}, obstacle "
              f"{t41['obstacle']['best size']['values']} (hidden units).", ""]
    names = {"approach": ("4.2", "approach", "red notebook"), "avoid": ("4.3", "avoid", "green ball")}
    for beh, (num, _, what) in names.items():
        th = R["thesis"]["table42" if beh == "approach" else "table43"]
        sh = R["shipped"]["tables"][beh]
        ov = R["tables_over_seeds"][beh]
        L += [f"### The thesis's controller: table {num}, {beh} controller output error ({what}), learned "
              f"controller `{R['shipped']['controllers'][beh]}`", "",
              "Mean over observations of the squared difference (averaged over forward and turn, both clipped to "
              "[-1, 1]) from the defined controller on the Pioneer's observation at the same position, STD across "
              "observations (experiments/ch4/adapt.py). *Shipped*: models/adapter-best (correct; the other object's "
              "net for wrong), models/adapter-memory, geometric, none. *Seeds*: each seed's correct and wrong "
              "adapter, mean ± sd of the error over the seeds.", "",
              "| | 13 positions (as the thesis) | STD | thesis | thesis STD | 13 positions, over seeds | 9 test positions | "
              "9 test, over seeds |", "|---|---|---|---|---|---|---|---|"]
        for row, r13 in sh["train13"].items():
            i = THESIS_ROWS.index(row) if row in THESIS_ROWS else None
            tv = "-" if i is None else f"{th['error'][i]:.4f}"
            ts = "-" if i is None else f"{th['std'][i]:.4f}"
            seeded = row in ov["train13"] and row != "learned on Pioneer"  # no adapter: the same every seed
            o13 = _ms(ov["train13"][row]) if seeded else "-"
            o9 = _ms(ov["test9"][row]) if seeded else "-"
            label = row if row == "learned on Pioneer" else f"Nao, {row.replace(', ', ' adapter, ', 1)} controller"
            L.append(f"| {label} | {r13['error']:.4f} | {r13['std']:.4f} | {tv} | {ts} | {o13} | "
                     f"{sh['test9'][row]['error']:.4f} | {o9} |")
        L.append("")
    L.append(SECTION[1])
    return "\n".join(L) + "\n"


def write_docs(R: dict, md: Path) -> None:
    from experiments.beyond.adapt_memory_report import patch_doc
    if md.exists():
        patch_doc(md, section(R), SECTION)
