"""`robograft select`: every "best" model of chapters 3 and 4 chosen on validation starts and
seeds, and every rate that uses one measured on report starts and seeds no choice used
(issue 10, item 1).

Which data does what:
  * `combined_val` (20 starts and ball positions, episodes 0-2 of each: 60 a candidate):
    which combined controller becomes models/controller-best (the Pioneer's success rate),
    and which pair of adapter sizes becomes models/adapter-best (the Nao's success rate with
    the defined combined controller and the modelled mapper);
  * `combined_report` (40 other starts and ball positions, episodes 0-4: 200 a row): table 3.4
    and chapter 4's closed-loop migration table; nothing is chosen on it.

Candidates are models already trained (`robograft lfd`, `robograft adapt`): nothing is
retrained here. The chosen model's `.json` gains `selected_on` (scenario file, episode seeds,
metric, value, the other candidates' values). Results go to docs/selection.json after every
row (a stopped run resumes from the rows kept in recordings/select/rows).

Chapter 5's mappers were already chosen this way (experiments/migrate.py: combined_val
chooses, combined_report reports; exploration split by episode), so they are not touched.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from experiments.evaluate import Row, plan, run_row

CONTROLLERS = ("models/combined-learned", "models/combined-dagger", "models/combined-dagger2-s1")
"""the combined controllers `robograft lfd` kept: plain seed 0, DAgger (3 iterations) seed 0,
and DAgger 2 iterations seed 1 (the one the old selection on the reported episodes chose)"""
ADAPTER_PAIRS = ((10, 5), (5, 5), (7, 7), (10, 10), (10, 7))
"""(target hidden units, obstacle hidden units): the first is what table 4.1's test MSE chose"""


@dataclass(frozen=True)
class SelectConfig:
    controllers: tuple = CONTROLLERS
    adapter_pairs: tuple = ADAPTER_PAIRS
    val_scenarios: str = "combined_val"
    val_indices: tuple = (0, 1, 2)
    report_scenarios: str = "combined_report"
    report_indices: tuple = (0, 1, 2, 3, 4)
    scenario_limit: int | None = None
    """the first N scenarios of each set only (smoke runs); None: all"""
    timeout_s: float | None = None
    """cap on each scenario's timeout (smoke runs only)"""
    nao_identity: bool = True
    """also report the Nao without an adapter (rows that time out: slow, and always 0 %)"""
    jobs: int = 2


SMOKE = SelectConfig(controllers=CONTROLLERS[:2], adapter_pairs=ADAPTER_PAIRS[:2], val_indices=(0,),
                     report_indices=(0,), scenario_limit=1, timeout_s=6.0, nao_identity=False, jobs=1)


def episode_seeds(scenarios: str, indices, limit: int | None = None) -> list[int]:
    """The episode seeds (sim.episode.episode_seed) of a plan: what a model was chosen on."""
    from sim import scenario as scenario_mod
    from sim.episode import episode_seed
    return [episode_seed(s, i) for s in scenario_mod.load(scenarios)[:limit] for i in indices]


def _plan(cfg: SelectConfig, which: str) -> list:
    name, idx = ((cfg.val_scenarios, cfg.val_indices) if which == "val"
                 else (cfg.report_scenarios, cfg.report_indices))
    tasks = plan(name, idx, cfg.scenario_limit)
    if cfg.timeout_s is not None:
        tasks = [({**s, "timeout_s": min(s["timeout_s"], cfg.timeout_s)}, i) for s, i in tasks]
    return tasks


def _summary(eps: list[dict]) -> dict:
    from robograft.evaluation import summarise
    s = summarise(eps)["all"]
    return {"episodes": s["episodes"], "successes": s["successes"], "rate": s["rate"], "ci95": s["ci95"],
            "outcomes": s["outcomes"], "mean_time_s": s["mean_time_s"]}


def _file_hash(stem: str) -> str:
    p = Path(stem).with_suffix(".pt")
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16] if p.exists() else stem


class Rows:
    """Rows measured once and kept on disk (recordings/select/rows/KEY.json), keyed by what
    the row is (robot, controller and adapter files by content, scenario plan)."""

    def __init__(self, cache: Path, cfg: SelectConfig, progress: bool):
        self.cache, self.cfg, self.progress = cache, cfg, progress
        cache.mkdir(parents=True, exist_ok=True)

    def get(self, row: Row, which: str, desc: str) -> dict:
        tasks = _plan(self.cfg, which)
        ident = json.dumps({"row": asdict(row), "ctl": _file_hash(row.controller), "ad": _file_hash(str(row.adapter)),
                            "tasks": [(s["name"], s["seed"], s["timeout_s"], i) for s, i in tasks]}, sort_keys=True)
        key = hashlib.sha256(ident.encode()).hexdigest()[:20]
        f = self.cache / f"{key}.json"
        if f.exists():
            return json.loads(f.read_text())
        eps = run_row(row, tasks, jobs=self.cfg.jobs, progress=self.progress, desc=desc)
        out = {"row": asdict(row), "scenarios": self.cfg.val_scenarios if which == "val" else self.cfg.report_scenarios,
               "summary": _summary(eps), "episodes": eps}
        f.write_text(json.dumps(out))
        return out


def _selected_on(cfg: SelectConfig, metric: str, value: float, candidates: dict, chosen: str) -> dict:
    return {"scenarios": cfg.val_scenarios, "indices": list(cfg.val_indices),
            "scenario_limit": cfg.scenario_limit,
            "episode_seeds": episode_seeds(cfg.val_scenarios, cfg.val_indices, cfg.scenario_limit),
            "metric": metric, "value": value, "candidates": candidates, "chosen": chosen,
            "never_used_for": f"any reported rate ({cfg.report_scenarios})"}


def ship(src: str, dst: Path, selected_on: dict) -> None:
    """Copy a model to `dst` with `selected_on` in its .json (the weights untouched)."""
    src_p = Path(src)
    if src_p.resolve() != dst.resolve():
        shutil.copyfile(src_p.with_suffix(".pt"), dst.with_suffix(".pt"))
    meta = json.loads(src_p.with_suffix(".json").read_text())
    meta["selected_on"] = selected_on
    meta["selected_from"] = src_p.name
    dst.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")


def make_adapter(models_dir: Path, pair: tuple, out_stem: Path) -> str:
    """The adapter of (target size, obstacle size): adapt.combine of the two trained nets."""
    from experiments.adapt import combine
    from learning.policy import load_policy, save_policy
    t, o = pair
    nets = {"target": (load_policy(models_dir / f"adapter-target-{t}"), "target"),
            "obstacle": (load_policy(models_dir / f"adapter-obstacle-{o}"), "obstacle")}
    base = json.loads((models_dir / "adapter-best.json").read_text())
    save_policy(combine(nets, out_stem.name), out_stem,
                meta_extra={"recordings": base.get("recordings", []), "time_passes_through": True,
                            "note": f"adapter-target-{t} and adapter-obstacle-{o} side by side"})
    return str(out_stem)


def run(cfg: SelectConfig, models_dir: Path = Path("models"), out: Path = Path("docs/selection.json"),
        cache: Path = Path("recordings/select"), progress: bool = True, ship_models: bool = True,
        on_stage=None) -> dict:
    t0 = time.monotonic()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rows = Rows(cache / "rows", cfg, progress)
    R: dict = {"config": asdict(cfg), "validation": {}, "report": {}, "chosen": {}, "timing": {}}
    if out.exists() and not cfg.scenario_limit:
        R["previous_timing"] = json.loads(out.read_text()).get("timing")

    def dump():
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(R, indent=1) + "\n")

    def stage(name):
        if on_stage:
            on_stage(name)
    mdl = lambda name: str(Path(models_dir) / Path(name).name)  # noqa: E731 - models/NAME in models_dir
    # 1. the combined controller, on the Pioneer
    stage("select: controllers on validation")
    val_c = {}
    for c in cfg.controllers:
        r = rows.get(Row("pioneer", mdl(c)), "val", f"val pioneer {Path(c).name}")
        val_c[Path(c).name] = r["summary"]
        R["validation"][f"pioneer | {Path(c).name}"] = r["summary"]
        dump()
    best_c = max(cfg.controllers, key=lambda c: val_c[Path(c).name]["rate"])  # ties: the first listed
    R["chosen"]["controller-best"] = {"from": Path(best_c).name, "val_rate": val_c[Path(best_c).name]["rate"]}
    sel = _selected_on(cfg, "success rate, Pioneer, combined behaviour", val_c[Path(best_c).name]["rate"],
                       {k: v["rate"] for k, v in val_c.items()}, Path(best_c).name)
    ctl_best = Path(models_dir) / "controller-best"
    if ship_models:
        ship(mdl(best_c), ctl_best, sel)
    R["chosen"]["controller-best"]["selected_on"] = sel
    dump()
    # 2. the adapter pair, on the Nao with the defined controller
    stage("select: adapters on validation")
    val_a, stems = {}, {}
    work = cache / "adapters"
    work.mkdir(parents=True, exist_ok=True)
    for pair in cfg.adapter_pairs:
        name = f"adapter-t{pair[0]}-o{pair[1]}"
        stems[name] = make_adapter(Path(models_dir), pair, work / name)
        r = rows.get(Row("nao", "defined", stems[name]), "val", f"val nao {name}")
        val_a[name] = r["summary"]
        R["validation"][f"nao defined | {name}"] = r["summary"]
        dump()
    best_a = max(val_a, key=lambda n: val_a[n]["rate"])
    sel_a = _selected_on(cfg, "success rate, Nao, defined combined controller, modelled mapper",
                         val_a[best_a]["rate"], {k: v["rate"] for k, v in val_a.items()}, best_a)
    ad_best = Path(models_dir) / "adapter-best"
    if ship_models:
        ship(stems[best_a], ad_best, sel_a)
    R["chosen"]["adapter-best"] = {"from": best_a, "val_rate": val_a[best_a]["rate"], "selected_on": sel_a}
    dump()
    # 3. the reported rows
    stage("report: table 3.4 and the chapter 4 migration")
    ctl_best_s = str(ctl_best) if ship_models else mdl(best_c)
    ad_best_s = str(ad_best) if ship_models else stems[best_a]
    report_rows = [("pioneer | defined", Row("pioneer", "defined")),
                   ("pioneer | controller-best", Row("pioneer", ctl_best_s))]
    report_rows += [(f"pioneer | {Path(c).name}", Row("pioneer", mdl(c))) for c in cfg.controllers
                    if Path(c).name != Path(best_c).name]
    adapters = [("geometric", "geometric"), ("adapter-best", ad_best_s)] + (
        [("identity", "identity")] if cfg.nao_identity else [])
    for ad_label, ad in adapters:
        for c_label, c in (("defined", "defined"), ("controller-best", ctl_best_s)):
            report_rows.append((f"nao {c_label} | {ad_label}", Row("nao", c, ad)))
    for label, row in report_rows:
        r = rows.get(row, "report", f"report {label}")
        R["report"][label] = {**r["summary"], "controller": Path(row.controller).name,
                              "adapter": None if row.adapter is None else Path(str(row.adapter)).name}
        dump()
    R["report_plan"] = {"scenarios": cfg.report_scenarios, "indices": list(cfg.report_indices),
                        "episode_seeds": episode_seeds(cfg.report_scenarios, cfg.report_indices, cfg.scenario_limit)}
    R["timing"] = {"total_s": round(time.monotonic() - t0, 1)}
    dump()
    return R


def cmd_select(args) -> int:
    cfg = SMOKE if args.smoke else SelectConfig()
    if args.jobs:
        cfg = replace(cfg, jobs=args.jobs)
    if args.no_identity:
        cfg = replace(cfg, nao_identity=False)
    models = Path(args.models_dir)
    missing = [c for c in cfg.controllers if not (models / Path(c).name).with_suffix(".pt").exists()]
    if missing:
        print(f"select: no model {', '.join(missing)} in {models}/ (run `robograft lfd` first)", file=sys.stderr)
        return 2
    R = run(cfg, models, Path(args.out), Path(args.recordings), progress=not args.no_progress,
            ship_models=not args.smoke)
    c, a = R["chosen"]["controller-best"], R["chosen"]["adapter-best"]
    print(f"controller-best: {c['from']} (validation {c['val_rate']:.2f}); adapter-best: {a['from']} "
          f"(validation {a['val_rate']:.2f})")
    for label, s in R["report"].items():
        print(f"  {label:<40} {s['successes']:>4}/{s['episodes']:<4} {s['rate']:.2f} "
              f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]")
    print(f"results: {args.out} ({R['timing']['total_s']:.0f} s)")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("select", help="issue 10: choose controller-best and adapter-best on validation seeds, "
                                      "report their rows on fresh seeds",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models-dir", default="models")
    p.add_argument("--out", default="docs/selection.json", help="results file (default docs/selection.json)")
    p.add_argument("--recordings", default="recordings/select", help="row cache (default recordings/select)")
    p.add_argument("--smoke", action="store_true", help="one episode a row, nothing shipped (seconds; a test)")
    p.add_argument("--jobs", type=int, default=None, help="processes (default 2)")
    p.add_argument("--no-identity", action="store_true", help="leave out the Nao-without-adapter rows")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(fn=cmd_select)
