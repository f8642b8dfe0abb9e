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

Chapter 5's mappers were already chosen this way (experiments/ch5/migrate.py: combined_val
chooses, combined_report reports; exploration split by episode), so they are not touched.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from experiments.common.evaluate import Row, episode_seeds, plan, run_row, summary
from experiments.common.shipping import file_hash, same_weights, ship
from experiments.common.tables import patch
from learning.selection import highest_rate

CONTROLLERS = ("models/combined-learned", "models/combined-dagger")
"""the combined controllers `robograft lfd` keeps by name: plain seed 0 and DAgger (3 iterations)
seed 0; beside them the one lfd made controller-best from (`lfd_choice`; in the shipped run
combined-dagger2-s1, the one the old selection on the reported episodes chose too)"""
ADAPTER_PAIRS = ((10, 5), (5, 5), (10, 10))
"""(target hidden units, obstacle hidden units): the first is what table 4.1's test MSE chose"""


@dataclass(frozen=True)
class SelectConfig:
    controllers: tuple = ()
    """the candidates; () = CONTROLLERS and the controller lfd chose (`with_candidates`)"""
    adapter_pairs: tuple = ADAPTER_PAIRS
    val_scenarios: str = "combined_val"
    val_indices: tuple = (0, 1, 2)
    adapter_val_indices: tuple = (0,)
    """the Nao's episodes are about 10x the Pioneer's: 20 validation episodes an adapter pair"""
    report_scenarios: str = "combined_report"
    report_indices: tuple = (0, 1, 2, 3, 4)
    scenario_limit: int | None = None
    """the first N scenarios of each set only (smoke runs); None: all"""
    timeout_s: float | None = None
    """cap on each scenario's timeout (smoke runs only)"""
    nao_identity: bool = True
    """also report the Nao without an adapter (rows that time out: slow, and always 0 %)"""
    nao_geometric: bool = True
    """also report the Nao with the geometric adapter (the modelled baseline)"""
    nao_report: bool = True
    """report the Nao's rows here (off: `robograft migrate`'s table 5.4 measures the same rows,
    same models, same report episodes, and `--patch-docs` takes them from docs/chapter5.json)"""
    jobs: int = 2
    """processes that run the episodes"""
    cached_only: bool = False
    """measure nothing: rebuild the results from the rows kept on disk (a row not there is left out)"""


SMOKE = SelectConfig(controllers=CONTROLLERS[:1], adapter_pairs=ADAPTER_PAIRS[:1], val_indices=(0,),
                     adapter_val_indices=(0,), report_indices=(0,), scenario_limit=1, timeout_s=3.0,
                     nao_identity=False, nao_geometric=False, jobs=1)


def lfd_choice(models_dir: Path) -> str | None:
    """models/NAME of the combined controller that models_dir/controller-best was copied from
    (its `selected_on.chosen`, written by `robograft lfd` or by an earlier select), when that
    model is in models_dir by its own name; None otherwise."""
    try:
        name = json.loads((Path(models_dir) / "controller-best.json").read_text())["selected_on"]["chosen"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(name, str) or "/" in name or not (Path(models_dir) / name).with_suffix(".pt").exists():
        return None
    return f"models/{name}"


def with_candidates(cfg: SelectConfig, models_dir: Path) -> SelectConfig:
    """cfg with its candidate controllers resolved: CONTROLLERS and lfd's choice when none are given."""
    if cfg.controllers:
        return cfg
    extra = lfd_choice(models_dir)
    return replace(cfg, controllers=CONTROLLERS + ((extra,) if extra and extra not in CONTROLLERS else ()))


def _plan(cfg: SelectConfig, which: str) -> list:
    name, idx = {"val": (cfg.val_scenarios, cfg.val_indices),
                 "val_adapter": (cfg.val_scenarios, cfg.adapter_val_indices),
                 "report": (cfg.report_scenarios, cfg.report_indices)}[which]
    tasks = plan(name, idx, cfg.scenario_limit)
    if cfg.timeout_s is not None:
        tasks = [({**s, "timeout_s": min(s["timeout_s"], cfg.timeout_s)}, i) for s, i in tasks]
    return tasks


class Rows:
    """Rows measured once and kept on disk (recordings/select/rows/KEY.json), keyed by what
    the row is (robot, controller and adapter files by content, scenario plan)."""

    def __init__(self, cache: Path, cfg: SelectConfig, progress: bool):
        self.cache, self.cfg, self.progress = cache, cfg, progress
        cache.mkdir(parents=True, exist_ok=True)

    def get(self, row: Row, which: str, desc: str) -> dict:
        tasks = _plan(self.cfg, which)
        ident = json.dumps({"row": asdict(row), "ctl": file_hash(row.controller), "ad": file_hash(str(row.adapter)),
                            "tasks": [(s["name"], s["seed"], s["timeout_s"], i) for s, i in tasks]}, sort_keys=True)
        key = hashlib.sha256(ident.encode()).hexdigest()[:20]
        f = self.cache / f"{key}.json"
        if f.exists():
            return json.loads(f.read_text())
        if self.cfg.cached_only:
            return None
        eps = run_row(row, tasks, jobs=self.cfg.jobs, progress=self.progress, desc=desc)
        out = {"row": asdict(row), "scenarios": self.cfg.report_scenarios if which == "report" else self.cfg.val_scenarios,
               "summary": summary(eps), "episodes": eps}
        f.write_text(json.dumps(out))
        return out


def _selected_on(cfg: SelectConfig, metric: str, value: float, candidates: dict, chosen: str,
                 indices: tuple | None = None) -> dict:
    indices = cfg.val_indices if indices is None else indices
    return {"scenarios": cfg.val_scenarios, "indices": list(indices),
            "scenario_limit": cfg.scenario_limit,
            "episode_seeds": episode_seeds(cfg.val_scenarios, indices, cfg.scenario_limit),
            "metric": metric, "value": value, "candidates": candidates, "chosen": chosen,
            "never_used_for": f"any reported rate ({cfg.report_scenarios})"}


def make_adapter(models_dir: Path, pair: tuple, out_stem: Path) -> str:
    """The adapter of (target size, obstacle size): learning.combine of the two trained nets."""
    from learning.combine import combine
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
    cfg = with_candidates(cfg, models_dir)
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
        if r is None:
            raise SystemExit(f"select --cached-only: no validation row of {c} on disk")
        val_c[Path(c).name] = r["summary"]
        R["validation"][f"pioneer | {Path(c).name}"] = r["summary"]
        dump()
    best_c = highest_rate({c: val_c[Path(c).name]["rate"] for c in cfg.controllers})  # ties: the first listed
    R["chosen"]["controller-best"] = {"from": Path(best_c).name, "val_rate": val_c[Path(best_c).name]["rate"]}
    sel = _selected_on(cfg, "success rate, Pioneer, combined behaviour", val_c[Path(best_c).name]["rate"],
                       {k: v["rate"] for k, v in val_c.items()}, Path(best_c).name)
    ctl_best = Path(models_dir) / "controller-best"
    R["chosen"]["controller-best"]["same_weights_as_before"] = same_weights(mdl(best_c), ctl_best)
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
        r = rows.get(Row("nao", "defined", stems[name]), "val_adapter", f"val nao {name}")
        if r is None:
            raise SystemExit(f"select --cached-only: no validation row of {name} on disk")
        val_a[name] = r["summary"]
        R["validation"][f"nao defined | {name}"] = r["summary"]
        dump()
    best_a = highest_rate({n: val_a[n]["rate"] for n in val_a})
    sel_a = _selected_on(cfg, "success rate, Nao, defined combined controller, modelled mapper",
                         val_a[best_a]["rate"], {k: v["rate"] for k, v in val_a.items()}, best_a,
                         cfg.adapter_val_indices)
    ad_best = Path(models_dir) / "adapter-best"
    same_a = same_weights(stems[best_a], ad_best)
    if ship_models:
        ship(stems[best_a], ad_best, sel_a)
    R["chosen"]["adapter-best"] = {"from": best_a, "val_rate": val_a[best_a]["rate"], "selected_on": sel_a,
                                   "same_weights_as_before": same_a}
    dump()
    # 3. the reported rows
    stage("report: table 3.4 and the chapter 4 migration")
    ctl_best_s = str(ctl_best) if ship_models else mdl(best_c)
    ad_best_s = str(ad_best) if ship_models else stems[best_a]
    report_rows = [("pioneer | defined", Row("pioneer", "defined")),
                   ("pioneer | controller-best", Row("pioneer", ctl_best_s))]
    report_rows += [(f"pioneer | {Path(c).name}", Row("pioneer", mdl(c))) for c in cfg.controllers
                    if Path(c).name != Path(best_c).name]
    # the rows that use both choices first: a stopped run has the ones that matter most
    adapters = ([("adapter-best", ad_best_s)] + ([("geometric", "geometric")] if cfg.nao_geometric else []) + (
        [("identity", "identity")] if cfg.nao_identity else [])) if cfg.nao_report else []
    for ad_label, ad in adapters:
        for c_label, c in (("controller-best", ctl_best_s), ("defined", "defined")):
            report_rows.append((f"nao {c_label} | {ad_label}", Row("nao", c, ad)))
    R["report_plan"] = {"scenarios": cfg.report_scenarios, "indices": list(cfg.report_indices),
                        "episode_seeds": episode_seeds(cfg.report_scenarios, cfg.report_indices, cfg.scenario_limit)}
    for label, row in report_rows:
        r = rows.get(row, "report", f"report {label}")
        if r is None:
            R.setdefault("not_measured", []).append(label)
            continue
        R["report"][label] = {**r["summary"], "controller": Path(row.controller).name,
                              "adapter": None if row.adapter is None else Path(str(row.adapter)).name}
        dump()
    if cfg.cached_only:  # the rows are the earlier run's: so is its measured time, when it had one
        prev = R.get("previous_timing") or {}
        R["timing"] = {"total_s": prev.get("total_s"), "rebuilt_from_rows_on_disk_s": round(time.monotonic() - t0, 1)}
    else:
        R["timing"] = {"total_s": round(time.monotonic() - t0, 1)}
    dump()
    return R


def cmd_select(args) -> int:
    from robograft.options import config_from_args
    if args.patch_docs:
        docs = Path(args.out).parent
        patch_docs(json.loads(Path(args.out).read_text()), docs)
        print(f"patched {docs}/chapter3.md, chapter4.md (and their .json) from {args.out}")
        return 0
    cfg = SMOKE if args.smoke else SelectConfig()
    t_cmd = time.monotonic()
    cfg = config_from_args(cfg, args, FLAGS)
    models = Path(args.models_dir)
    cfg = with_candidates(cfg, models)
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
    print(f"results: {args.out} ({time.monotonic() - t_cmd:.0f} s)")
    return 0


FLAGS = {"jobs": "--jobs", "nao_identity": "--no-identity", "cached_only": "--cached-only",
         "nao_report": "--no-nao-report"}
"""SelectConfig's fields that are options of `robograft select`"""


def add_parser(sub) -> None:
    from robograft.options import config_flags
    p = sub.add_parser("select", help="issue 10: choose controller-best and adapter-best on validation seeds, "
                                      "report their rows on fresh seeds",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models-dir", default="models",
                   help="where the candidates are and the chosen -best models go (default models)")
    p.add_argument("--out", default="docs/selection.json", help="results file (default docs/selection.json)")
    p.add_argument("--recordings", default="recordings/select", help="row cache (default recordings/select)")
    p.add_argument("--smoke", action="store_true", help="one episode a row, nothing shipped (seconds; a test)")
    config_flags(p, SelectConfig, FLAGS)
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs and CI)")
    p.add_argument("--patch-docs", action="store_true",
                   help="only rewrite the rows of docs/chapter3.md and chapter4.md from docs/selection.json")
    p.set_defaults(fn=cmd_select)


# ---- the chapters' rows, from docs/selection.json ------------------------------------------------
OLD_3_4 = {"defined": "0.60 [0.53, 0.66]", "controller-best": "0.66 [0.59, 0.72], chosen on them",
           "combined-learned": "0.60 [0.54, 0.67]", "combined-dagger": "0.64 [0.57, 0.70]"}
"""the rates docs/chapter3.md gave before: 207 episodes of combined.json, the same episodes that
chose controller-best (then as now combined-dagger2-s1)"""
OLD_MIGRATION = {"nao controller-best | adapter-best": "56 % [45, 65] (90)", "nao defined | adapter-best": "46 % [36, 56] (90)",
                 "nao controller-best | geometric": "51 % [41, 61] (90)", "nao defined | geometric": "57 % [46, 66] (90)",
                 "pioneer | defined": "56 % [45, 65] (90)", "pioneer | controller-best": "62 % [52, 72] (90)"}
"""chapter 4's migration table before: 10 episodes of each of combined.json's 9 starts"""


def _r(s: dict, pct: bool = False) -> str:
    if pct:
        return f"{100 * s['rate']:.0f} % [{100 * s['ci95'][0]:.0f}, {100 * s['ci95'][1]:.0f}]"
    return f"{s['rate']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]"


def _oc(s: dict) -> str:
    o = s["outcomes"]
    return f"{o['crash']} / {o['lost']} / {o['timeout']}"


def table_3_4(R: dict, ch5: dict | None = None) -> list[str]:
    from experiments.common.tables import render
    rep, val = R["report"], R["validation"]
    best = R["chosen"]["controller-best"]["from"]
    rows = []
    for label, name in (("defined", "defined"), ("learned: controller-best", best)):
        key = "pioneer | defined" if name == "defined" else "pioneer | controller-best"
        s = rep.get(key)
        v = val.get(f"pioneer | {name}")
        rows.append([label if name == "defined" else f"{label} (= {name})", "-" if v is None else _r(v),
                     "(not measured)" if s is None else s["episodes"], "" if s is None else _r(s),
                     "" if s is None else _oc(s), OLD_3_4.get(name if name == "defined" else "controller-best"),
                     "0.81 (30 runs)" if name == "defined" else "0.87 (30 runs)"])
    for c in R["config"]["controllers"]:
        name = Path(c).name
        if name == best:
            continue
        s, v = rep.get(f"pioneer | {name}"), val.get(f"pioneer | {name}")
        rows.append([f"learned: {name}", "-" if v is None else _r(v), "(not measured)" if s is None else s["episodes"],
                     "" if s is None else _r(s), "" if s is None else _oc(s), OLD_3_4.get(name, "-"), "0.87 (30 runs)"])
    return render(["controller", f"validation ({R['config']['val_scenarios']}, 60 ep.: chooses)",
                   f"report episodes ({R['config']['report_scenarios']})", "report rate [95 % CI]",
                   "crash / lost / timeout", "before (combined.json, 207 ep.)", "thesis"], rows)


def table_migration(R: dict, ch5: dict | None = None) -> list[str]:
    """Chapter 4's closed-loop migration rows on the report set. A row this run did not measure is
    taken from docs/chapter5.json's table 5.4 when both choices kept the weights shipped before
    (`same_weights_as_before`: chapter 5 measured those, on the same episodes), and says so."""
    from experiments.common.tables import render
    rep = R["report"]
    ch5_rows = {"pioneer | defined": "pioneer_defined", "pioneer | controller-best": "pioneer_learned",
                "nao controller-best | adapter-best": "nao_learned_modelled_mapper",
                "nao defined | adapter-best": "nao_defined_modelled_mapper",
                "nao controller-best | geometric": "nao_learned_baseline", "nao defined | geometric": "nao_defined_baseline"}
    rows = []
    for key, (ctl, robot) in {"pioneer | defined": ("defined", "Pioneer (its own camera)"),
                              "pioneer | controller-best": ("learned (controller-best)", "Pioneer (its own camera)"),
                              "nao defined | geometric": ("defined", "Nao, geometric"),
                              "nao defined | adapter-best": ("defined", "Nao, learned (adapter-best)"),
                              "nao controller-best | geometric": ("learned (controller-best)", "Nao, geometric"),
                              "nao controller-best | adapter-best": ("learned (controller-best)",
                                                                     "Nao, learned (adapter-best)")}.items():
        s, src = rep.get(key), "this run"
        same = all(R["chosen"].get(m, {}).get("same_weights_as_before") for m in ("controller-best", "adapter-best"))
        if s is None and same and ch5 and ch5_rows[key] in ch5.get("table_5_4", {}):
            c = ch5["table_5_4"][ch5_rows[key]]
            k = c["kinds"]
            s = {"episodes": c["episodes"], "successes": c["successes"], "rate": c["rate"], "ci95": c["ci95"],
                 "outcomes": {"crash": sum(v for n, v in k.items() if n.startswith("crash")), "lost": k["lost"],
                              "timeout": k["timeout"]}}
            src = "chapter5.json (same models, same episodes)"
        if s is None:
            rows.append([ctl, robot, "(not measured)", "", "", "", OLD_MIGRATION[key], ""])
            continue
        rows.append([ctl, robot, s["episodes"], s["successes"], _r(s, True), _oc(s), OLD_MIGRATION[key], src])
    lines = render(["controller", "robot, adapter", "episodes", "success", "rate [95 % CI]", "crash / lost / timeout",
                    "before (combined.json)", "measured by"], rows)
    same, differ = [], []
    for key, c5k in ch5_rows.items():
        s, c = rep.get(key), (ch5 or {}).get("table_5_4", {}).get(c5k)
        if s and c:
            k = c["kinds"]
            c_out = (c["successes"], sum(v for n, v in k.items() if n.startswith("crash")), k["lost"], k["timeout"])
            s_out = (s["successes"], s["outcomes"]["crash"], s["outcomes"]["lost"], s["outcomes"]["timeout"])
            (same if (c["episodes"], c_out) == (s["episodes"], s_out) else differ).append(f"{key} ({s['successes']})")
    if same or differ:
        lines += ["", "Rows measured both here and by chapter 5 (table 5.4, same episodes): "
                  + (f"identical outcome counts: {', '.join(same)}" if same else "")
                  + (f"; **different**: {', '.join(differ)}" if differ else "") + "."]
    return lines


def patch_docs(R: dict, docs: Path) -> None:
    ch5p = Path(docs) / "chapter5.json"
    ch5 = json.loads(ch5p.read_text()) if ch5p.exists() else None
    from experiments.common.tables import write_json
    patch(Path(docs) / "chapter3.md", "table-3.4", table_3_4(R, ch5))
    patch(Path(docs) / "chapter4.md", "migration", table_migration(R, ch5))
    for n in (3, 4):
        write_json(Path(docs) / f"chapter{n}.md", {"note": "tables read from the report; the run's own results "
                                                            "file (recordings/) was not kept"})
