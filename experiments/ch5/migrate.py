"""`robograft migrate`: the whole migration of an existing Pioneer controller onto the Nao.

    input adapter (chapter 4)  ->  exploration of both robots (5.3.3)  ->  mappers (5.3.1, 5.3.2
    and one beyond the thesis)  ->  a "best" mapper chosen in closed loop on validation starts
    ->  table 5.4 on report starts and seeds no choice used  ->  docs/chapter5.md, models/mapper-*

Which data does what (the report says it again):
  * exploration episodes, split by episode 45/15/40: training / choosing the epoch and the
    size within a method / the test errors of tables 5.1-5.3;
  * `combined_val` (20 starts and ball positions, 3 seeded episodes each): which method's
    mapper becomes models/mapper-best (closed-loop success of the migrated controller);
  * `combined_report` (40 other starts and ball positions, 5 seeded episodes each, 200 a row):
    every success rate of table 5.4; nothing is chosen on it.

The adapter is models/adapter-best when it exists (made by `robograft calibrate` and
`robograft adapt`); else migrate makes one first (calibrate + adapt, quick with --quick).

`--to BODY` migrates onto any declared body whose commands are normalised forward/strafe/turn
(a name in sim/bodies, or a body file): the same procedure, each part read from its declaration
(experiments/ch5/explore.py explores its API, learning/mappers.py names the mappers' outputs by
its command fields). A body without a head sees through the geometric adapter (learned
adapters read a head's angles); table 5.4's rows are named after it. The Nao's models and
report stay where they always were; another body's go under <models-dir>/<body>/ (its
mapper-best: models/<body>/mapper-best) and, for a full run, docs/migrations/<body>/.
"""
from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from experiments.ch5 import explore as explore_mod
from learning import mappers as mapper_mod
from experiments.common.evaluate import Row, plan, row_summary, run_row
from learning.selection import choose_mapper, mapper_ships

THESIS_5_4 = {"pioneer_defined": (0.81, 30), "pioneer_learned": (0.87, 30), "nao_learned": (0.78, 23)}
THESIS_5_1 = {5: 0.000439, 10: 0.000452, 20: 0.000394, 50: 0.000415, 100: 0.000406, 200: 0.000423}
THESIS_5_2 = {2: 0.1417, 5: 0.1412, 7: 0.1404}
THESIS_5_3 = {2: 0.2615, 5: 0.2600, 7: 0.2602}


@dataclass(frozen=True)
class MigrateConfig:
    controllers: tuple = ("models/controller-best", "defined")
    """the controllers migrated: the first is the thesis's (its learned one); the mapper is
    chosen on their mean validation success"""
    adapter: str = "models/adapter-best"
    val_scenarios: str = "combined_val"
    val_indices: tuple = (0, 1, 2, 3, 4)
    """each candidate mapper carries each controller through 5 seeded episodes of every
    validation start (100 on the 20 of combined_val): fewer let 17 against 16 successes decide"""
    report_scenarios: str = "combined_report"
    report_indices: tuple = (0, 1, 2, 3, 4)
    validate_all_sizes: bool = False
    """closed-loop validation of every size of every method (True), or of the size each
    method's validation error chose (False: what the thesis's tables 5.2 and 5.3 pick by)"""
    scenario_limit: int | None = None
    """the first N scenarios of each set only (--quick); None: all"""
    report_every_method: bool = True
    """table 5.4 measures every learned method's chosen mapper (True), or only the best one
    beside the modelled mapper and the Pioneer (`--main-rows`: a third of the time)"""
    jobs: int = 2
    envelope: bool = False
    """each learned controller first gets its input envelope on the Pioneer (`robograft envelope`,
    measured on val_scenarios episodes 0-2) and is migrated as that copy, <models-dir>/NAME-env"""
    wide: bool = False
    """after the adapter (made or given), `robograft adapt-wide`'s wider target nets are trained
    on its calibration and validated with the migrated controllers beside it; the Nao explores
    and runs through whichever validates best (docs/migrations.md)"""
    wide_hidden: tuple = (32, 64)
    wide_seeds: tuple = (0, 1)
    explore: explore_mod.ExploreConfig = field(default_factory=explore_mod.ExploreConfig)
    mapper: mapper_mod.MapperConfig = field(default_factory=mapper_mod.MapperConfig)


def quick_config(controllers) -> MigrateConfig:
    return MigrateConfig(controllers=tuple(controllers), val_scenarios="combined_val", val_indices=(0,),
                         report_scenarios="combined_report", report_indices=(0,), scenario_limit=1,
                         explore=explore_mod.QUICK, mapper=mapper_mod.QUICK, wide_hidden=(32,), wide_seeds=(0,))


DEFAULT_CALIBRATION = Path("recordings/calibration/calibration-target.mcap")
"""the target's calibration `robograft calibrate` writes: --wide trains on it when migrate did not calibrate"""


def widen_adapter(cfg: MigrateConfig, ad: dict, work: Path, progress: bool = True) -> dict:
    """`--wide`: adapt-wide's candidates beside ad's adapter (the incumbent), all validated with
    cfg's controllers on the validation starts; ad with the adapter that validated best (ties:
    the incumbent) and what chose it."""
    from experiments.beyond import adapt_wide
    if not _exists(ad["adapter"]):
        raise ValueError(f"migrate --wide widens a learned adapter (models/NAME); {ad['adapter']!r} is not one")
    cal = work / "calibration" / "calibration-target.mcap" if ad["made"] else DEFAULT_CALIBRATION
    if not cal.exists():
        raise FileNotFoundError(f"migrate --wide: no target calibration {cal} (make it with "
                                "`robograft calibrate --objects target`, or let migrate make the adapter)")
    results = work / "adapt-wide" / "adapter-wide.json"
    r = adapt_wide.run(cfg.wide_hidden, cfg.wide_seeds, cfg.controllers, str(cal), results.parent,
                       work / "adapter-models" / "adapter-wide", results, cfg.jobs,
                       cfg.scenario_limit, progress=progress, incumbent=ad["adapter"])
    inc = r["selected_on"]["incumbent"]["value"]
    wins = r["selected_on"]["value"] > inc
    chosen = r["shipped_as"] if wins else ad["adapter"]
    print(f"migrate: --wide: {Path(chosen).name} ({100 * max(inc, r['selected_on']['value']):.0f} % on validation; "
          f"incumbent {Path(ad['adapter']).name} {100 * inc:.0f} %)", file=sys.stderr)
    return {**ad, "adapter": chosen, "widened": {"incumbent": ad["adapter"], "chosen": Path(chosen).name,
                                                 "selected_on": r["selected_on"], "results": str(results)}}


def _exists(stem: str) -> bool:
    from services.learned import model_exists
    return model_exists(stem)


THESIS_TARGET = "nao"
"""the thesis's target: its models and report keep their paths (models/mapper-*, docs/chapter5.md)"""


def target_body(ref: str):
    """The body `ref` (a declared body's name or a body file) if it can be migrated onto: one
    whose commands are normalised (a learned mapper drives them); else a ValueError saying why."""
    from sim.bodies import SOURCE
    body = explore_mod.body_of(ref)
    if body.name == SOURCE:
        raise ValueError(f"migrate --to {ref}: the {SOURCE} is the controllers' own body; migrate onto another one")
    if body.cmd_format != "nao":
        raise ValueError(f"migrate --to {ref}: the {body.name}'s commands are {', '.join(body.command_fields)}; "
                         "migration learns mappers onto normalised forward/strafe/turn commands (the nao, omni)")
    return body


def target_models(models_dir: Path, body) -> Path:
    """Where a migration's models for `body` go: the Nao's where they always were, another's under <body>/."""
    return Path(models_dir) if body.name == THESIS_TARGET else Path(models_dir) / body.name


def target_adapter(adapter: str | None, body) -> str:
    """The adapter a migration onto `body` sees through: as given, else models/adapter-best on a
    body with a head and the geometric one without; a learned one on a body without a head is refused."""
    if adapter is None:
        return MigrateConfig.adapter if body.head else "geometric"
    if not body.head and adapter not in ("geometric", "identity"):
        raise ValueError(f"migrate --to {body.name} --adapter {adapter}: a learned adapter maps a body with a head "
                         f"(the Nao's observation format); the {body.name} has none: use 'geometric' (the default) "
                         "or 'identity'")
    return adapter


def ensure_adapter(cfg: MigrateConfig, quick: bool, work: Path, progress: bool = True) -> dict:
    if cfg.adapter in ("geometric", "identity") or _exists(cfg.adapter):
        meta = {}
        if _exists(cfg.adapter):
            meta = {k: v for k, v in json.loads(Path(cfg.adapter).with_suffix(".json").read_text()).items()
                    if k in ("selected_on", "recordings", "parts_summary", "name")}
        return {"adapter": cfg.adapter, "made": False, "meta": meta}
    from experiments.ch4 import adapt as adapt_mod
    from experiments.ch4 import calibrate as cal_mod
    print(f"migrate: no adapter {cfg.adapter}: calibrating and training one first (robograft calibrate, adapt)",
          file=sys.stderr)
    models = work / "adapter-models"
    # Only the adapter: chapter 4's own tables and closed-loop runs are `robograft adapt`'s (and
    # took most of this stage: 800 episodes of its migration table).
    acfg = replace(adapt_mod.QUICK if quick else adapt_mod.AdaptConfig(), chapter_report=False)
    adapt_mod.run(acfg, cal_mod.QUICK if quick else cal_mod.CalibrationConfig(),
                  work / "calibration", models, work / "adapter-docs", progress=progress)
    return {"adapter": str(models / "adapter-best"), "made": True}


def explore_both(cfg: MigrateConfig, adapter: str, rec_dir: Path, fresh: bool, progress: bool,
                 target: str = THESIS_TARGET) -> dict:
    """The source's and the target's explorations, keyed by body name (reused when one on disk
    was made with the same configuration, and for the target the same adapter and body)."""
    from sim.bodies import SOURCE
    out = {}
    for ref in (SOURCE, target):
        robot = explore_mod.body_of(ref).name
        man = rec_dir / robot / "explore.json"
        old = json.loads(man.read_text()) if man.exists() and not fresh else None
        if old and old.get("config") == json.loads(json.dumps(asdict(cfg.explore))) and \
                (robot == SOURCE or (old.get("adapter") == adapter and old.get("robot") == ref)):
            print(f"migrate: reusing the {robot}'s exploration {man} ({old['total']} transitions)", file=sys.stderr)
            old["path"], old["reused"] = str(man), True
            out[robot] = old
            continue
        if man.parent.exists():
            shutil.rmtree(man.parent)
        out[robot] = explore_mod.explore(ref, rec_dir, cfg.explore, adapter=adapter, progress=progress)
    return out


def validate(cfg: MigrateConfig, adapter: str, candidates: dict, progress: bool, target: str = THESIS_TARGET) -> dict:
    """Closed-loop success of each candidate mapper on the validation starts, per controller."""
    tasks = plan(cfg.val_scenarios, cfg.val_indices, cfg.scenario_limit)
    out = {}
    for method, stem in candidates.items():
        out[method] = {"model": stem}
        for c in cfg.controllers:
            eps = run_row(Row(target, c, adapter, stem), tasks, cfg.jobs, progress, f"val {method} {Path(c).name}")
            out[method][c] = row_summary(eps)
        out[method]["mean_rate"] = sum(out[method][c]["rate"] for c in cfg.controllers) / len(cfg.controllers)
    return out


def _cached_row(cache: Path, row: Row, tasks: list, cfg: MigrateConfig, progress: bool, name: str) -> list:
    """The episodes of one row, kept on disk by (row, model file hashes, tasks): an interrupted
    migrate resumes where it stopped, and a changed model is measured again."""
    import hashlib
    h = hashlib.sha256(json.dumps([asdict(row), tasks], sort_keys=True, default=str).encode())
    for stem in (row.controller, row.adapter, row.mapper):
        if stem and _exists(str(stem)):
            h.update(Path(stem).with_suffix(".pt").read_bytes())
    path = cache / f"{name}-{h.hexdigest()[:16]}.json"
    if path.exists():
        return json.loads(path.read_text())
    eps = run_row(row, tasks, cfg.jobs, progress, name)
    path.write_text(json.dumps(eps))
    return eps


def mapper_calls(val: dict, per_method: dict, best_method: str) -> dict:
    """How close the mapper's two calls were, from the validation counts: the best method
    against the runner-up method, and the best learned mapper against the modelled one (what
    decides whether it ships). Each candidate's successes and episodes summed over the
    controllers, with their 95 % Wilson intervals, and whether the two intervals separate."""
    from robograft.evaluation import wilson

    def count(v: dict) -> dict:
        rows = [x for x in v.values() if isinstance(x, dict) and "successes" in x and "episodes" in x]
        k, n = sum(x["successes"] for x in rows), sum(x["episodes"] for x in rows)
        return {"successes": k, "episodes": n, "ci95": [round(c, 4) for c in wilson(k, n)]}

    def call(a: str, va: dict, b: str, vb: dict) -> dict:
        ca, cb = count(va), count(vb)
        hi, lo = (ca, cb) if ca["successes"] / max(ca["episodes"], 1) >= cb["successes"] / max(cb["episodes"], 1) else (cb, ca)
        return {"between": [a, b], a: ca, b: cb, "separated": hi["ci95"][0] > lo["ci95"][1]}
    others = sorted((m for m in per_method if m != best_method), key=lambda m: -per_method[m]["mean_rate"])
    out = {"counts": {name: count(v) for name, v in val.items()}}
    if others:
        out["method"] = call(best_method, per_method[best_method], others[0], per_method[others[0]])
    if "modelled" in val:
        out["ships"] = call(best_method, per_method[best_method], "modelled", val["modelled"])
    return out


def ship_best(val: dict, per_method: dict, best_method: str, candidates: dict, best: str, cfg: MigrateConfig,
              adapter: str) -> bool:
    """Copy the best learned mapper to `best` (models/mapper-best, the default of `up` and
    `eval`) with what chose it, if it beats the modelled mapper on the validation episodes
    (ties go to the learned one); otherwise remove an older `best`, so the default stays the
    modelled mapper. Returns whether a learned mapper ships."""
    ships = mapper_ships(per_method[best_method]["mean_rate"], val["modelled"]["mean_rate"])
    for suf in (".pt", ".json"):
        Path(best).with_suffix(suf).unlink(missing_ok=True)
    if not ships:
        return False
    for suf in (".pt", ".json"):
        shutil.copyfile(Path(candidates[best_method]).with_suffix(suf), Path(best).with_suffix(suf))
    js = Path(best).with_suffix(".json")
    meta = json.loads(js.read_text())
    meta["selected_on"] = {"what": "closed-loop success on validation starts and seeds, mean over the controllers",
                           "scenarios": cfg.val_scenarios, "episode_indices": list(cfg.val_indices),
                           "controllers": list(cfg.controllers), "adapter": adapter,
                           "rates": {m: round(v["mean_rate"], 4) for m, v in val.items()},
                           "calls": mapper_calls(val, per_method, best_method),
                           "size_within_method": "the size with the highest validation success",
                           "chosen": best_method, "copied_from": candidates[best_method],
                           "epoch_within_size": "lowest error on the exploration's validation episodes",
                           "never_used_for": f"reported rates ({cfg.report_scenarios})"}
    js.write_text(json.dumps(meta, indent=1) + "\n")
    return True


def report_rows(cfg: MigrateConfig, adapter: str, best: str, candidates: dict,
                target: str = THESIS_TARGET) -> list[tuple[str, Row]]:
    """Table 5.4's rows: the source's, then the target's (`target` a body's name or file; each
    row named after the body, e.g. nao_defined_best)."""
    from sim.bodies import SOURCE
    primary = cfg.controllers[0]
    t = explore_mod.body_of(target).name
    rows = [(f"{SOURCE}_defined", Row(SOURCE, "defined"))]
    if _exists(primary) or primary != "defined":
        rows.append((f"{SOURCE}_learned", Row(SOURCE, primary)))
    for c in cfg.controllers:
        tag = "learned" if c == primary and c != "defined" else "defined"
        rows.append((f"{t}_{tag}_best", Row(target, c, adapter, best)))
        rows.append((f"{t}_{tag}_modelled_mapper", Row(target, c, adapter, "modelled")))
        rows.append((f"{t}_{tag}_baseline", Row(target, c, "geometric", "modelled")))
    if cfg.report_every_method:
        for method, stem in candidates.items():
            if stem != best:
                rows.append((f"{t}_{'learned' if primary != 'defined' else 'defined'}_{method}",
                             Row(target, primary, adapter, stem)))
    seen, out = set(), []
    for name, row in rows:  # with --adapter geometric the baseline is the modelled-mapper row: once
        if row not in seen:
            seen.add(row)
            out.append((name, row))
    return out


CLOSED_LOOP_ONLY = ("reach",)
"""methods whose candidates are always compared in closed loop (their errors match different things)"""

ENVELOPE_INDICES = (0, 1, 2)
"""the Pioneer's validation episodes an envelope is measured on (as `robograft envelope`)"""


def envelope_controllers(cfg: MigrateConfig, models_dir: Path, progress: bool = True) -> tuple[MigrateConfig, dict]:
    """cfg with each learned controller replaced by its enveloped copy in models_dir, and what
    each envelope is; the defined controller is kept as it is."""
    from experiments.beyond import envelope as envelope_mod
    out, made = [], {}
    for c in cfg.controllers:
        if c == "defined":
            out.append(c)
            continue
        env = envelope_mod.measure(c, cfg.val_scenarios, ENVELOPE_INDICES, cfg.scenario_limit, progress=progress)
        stem = envelope_mod.write(c, models_dir / f"{Path(c).name}-env", env)
        out.append(str(stem))
        made[str(stem)] = {"source": c, "ranges": env["ranges"], "measured_on": env["measured_on"]}
    return replace(cfg, controllers=tuple(out)), made


def run(cfg: MigrateConfig, docs_dir: Path, models_dir: Path, rec_dir: Path, quick: bool = False,
        fresh: bool = False, progress: bool = True, target: str = THESIS_TARGET) -> dict:
    """Chapter 5's procedure from the source onto `target` (a body's name or file, target_body);
    its models under target_models(models_dir), its report in docs_dir."""
    from sim.bodies import SOURCE
    t0 = time.monotonic()
    stages = {}
    body = target_body(target)
    name = body.name
    if not body.head and cfg.adapter == MigrateConfig.adapter:
        cfg = replace(cfg, adapter="geometric")  # the default adapter where a learned one cannot map
    target_adapter(cfg.adapter, body)
    docs_dir, rec_dir = Path(docs_dir), Path(rec_dir)
    models_dir = target_models(models_dir, body)
    models_dir.mkdir(parents=True, exist_ok=True)
    for c in cfg.controllers:
        if c != "defined" and not _exists(c):
            raise FileNotFoundError(f"no controller {c!r}: expected {c}.pt and {c}.json "
                                    "(make one with `robograft lfd`, or migrate `--controller defined`)")
    ad = ensure_adapter(cfg, quick, rec_dir, progress)
    adapter = ad["adapter"]
    stages["adapter_s"] = round(time.monotonic() - t0, 1)
    envelopes = {}
    if cfg.envelope:
        cfg, envelopes = envelope_controllers(cfg, models_dir, progress)
        stages["envelope_s"] = round(time.monotonic() - t0 - sum(stages.values()), 1)
    if cfg.wide:  # validated with the controllers as they migrate (their enveloped copies)
        ad = widen_adapter(cfg, ad, rec_dir, progress)
        adapter = ad["adapter"]
        stages["wide_s"] = round(time.monotonic() - t0 - sum(stages.values()), 1)
    ex = explore_both(cfg, adapter, rec_dir / "explore", fresh, progress, target)
    stages["explore_s"] = round(time.monotonic() - t0 - sum(stages.values()), 1)
    P, N = explore_mod.load(ex[SOURCE]), explore_mod.load(ex[name])
    sources = {r: ex[r]["path"] for r in ex}
    trained = mapper_mod.train_all(P, N, cfg.mapper, models_dir, sources, progress,
                                   outputs=body.command_fields, target=name)
    stages["train_s"] = round(time.monotonic() - t0 - sum(stages.values()), 1)
    # Every size of every method in closed loop on the validation starts: within a method the
    # size that carries the controller best (ties: the lower validation error), then the best
    # method. An error on held-out transitions says little about stopping in the band.
    # Reach matching's candidates differ in what they match, not in size: always in closed loop.
    every = {f"{m}-{h}": v["model"] for m in mapper_mod.METHODS for h, v in trained[m]["sizes"].items()
             if cfg.validate_all_sizes or m in CLOSED_LOOP_ONLY or int(h) == int(trained[m]["chosen"])}
    val = validate(cfg, adapter, every, progress, target)
    validated = {m: {h: v.get("val") for h, v in trained[m]["sizes"].items() if f"{m}-{h}" in val}
                 for m in mapper_mod.METHODS}
    chosen, best_method = choose_mapper(validated, {k: v["mean_rate"] for k, v in val.items()})
    candidates, per_method = {}, {}
    for m, h in chosen.items():
        candidates[m], per_method[m] = trained[m]["sizes"][h]["model"], {"size": int(h), **val[f"{m}-{h}"]}
    # The modelled mapper on the same validation episodes: a learned mapper becomes the
    # default (models/mapper-best) only if it carries the controllers at least as well.
    val.update(validate(cfg, adapter, {"modelled": "modelled"}, progress, target))
    best = str(models_dir / "mapper-best")
    ships = ship_best(val, per_method, best_method, candidates, best, cfg, adapter)
    stages["validate_s"] = round(time.monotonic() - t0 - sum(stages.values()), 1)
    tasks = plan(cfg.report_scenarios, cfg.report_indices, cfg.scenario_limit)
    table = {}
    cache = rec_dir / "rows"
    cache.mkdir(parents=True, exist_ok=True)
    docs_dir.mkdir(parents=True, exist_ok=True)
    rpath = docs_dir / "chapter5.json"
    rows = report_rows(cfg, adapter, candidates[best_method], candidates, target)
    results = {"config": json.loads(json.dumps(asdict(cfg), default=str)), "quick": quick, "target": name, "adapter": ad,
               "envelopes": envelopes,
               "exploration": {r: {k: ex[r].get(k) for k in ("total", "transitions", "rounds", "wall_s", "per_position",
                                                             "path", "reused")} for r in ex},
               "used": {SOURCE: len(P), name: len(N)},
               "mappers": trained, "candidates": candidates, "validation": val, "per_method": per_method,
               "best": {"method": best_method, "model": candidates[best_method],
                        "ships": ships, "modelled_val": val["modelled"]["mean_rate"],
                        "calls": mapper_calls(val, per_method, best_method)},
               "table_5_4": table, "rows_planned": [name for name, _ in rows], "stages": stages}
    from experiments.ch5.chapter5_report import write_report
    for name, row in rows:
        eps = _cached_row(cache, row, tasks, cfg, progress, name)
        table[name] = {"row": asdict(row), "label": row.label(), **row_summary(eps)}
        print(f"migrate: {name:<28} {table[name]['successes']:>4}/{table[name]['episodes']} "
              f"({100 * table[name]['rate']:.0f} %)", file=sys.stderr)
        # The results and the report after every row: an interrupted run leaves both, with the
        # rows measured so far (and a rerun resumes from the rows kept on disk).
        stages["report_s"] = round(time.monotonic() - t0 - sum(v for k, v in stages.items() if k != "report_s"), 1)
        results.update(wall_s=round(time.monotonic() - t0, 1), created=time.strftime("%Y-%m-%d %H:%M:%S"))
        rpath.write_text(json.dumps(results, indent=1, default=float) + "\n")
        results["report"] = str(write_report(results, docs_dir))
    results["results_path"] = str(rpath)
    return results


def shipped_line(ships: bool, models: Path, validation: dict, target: str = THESIS_TARGET) -> str:
    """What the run wrote as the default mapper, where (`up` and `eval` read models/ only), and
    whether validation told the mappers apart at all. `models`: the --models-dir (the target's
    own folder of it for a body other than the Nao)."""
    sub = Path() if target == THESIS_TARGET else Path(target)
    best = Path(models) / sub / "mapper-best"
    if not ships:
        return f"the modelled mapper did better on validation, so no learned mapper ships ({best} removed if it was there)"
    said = f"it is copied to {best}"
    if Path(models).resolve() == Path("models").resolve() and target != THESIS_TARGET:
        said += (f" (`up {target}` and `eval --robot {target}` run it by default, and say so; `--mapper modelled` "
                 "runs the modelled one)")
    elif Path(models).resolve() != Path("models").resolve():
        said += f" (not models/, which `up` and `eval` read: use it with --mapper {best})"
    if all(v["mean_rate"] == 0 for v in validation.values()):
        said += "; every mapper, the modelled one included, succeeded 0 % on validation, so that choice is a tie"
    return said


def from_refusal(ref: str) -> str:
    """Why `--from ref` (a body other than the source) cannot be migrated from: what it lacks."""
    from bus_schema.samples import OBS_FIELDS
    from sim.bodies import SOURCE, BodyError, load_body
    try:
        body = load_body(ref)
    except BodyError as e:
        return f"--from {ref}: {e}"
    return (f"--from {ref}: the {body.name} has no controller of its own to migrate. Every controller here "
            f"(defined, models/controller-*) reads the {SOURCE}'s observation ({', '.join(OBS_FIELDS[SOURCE])} "
            f"per object) and decides the {SOURCE}'s forward/turn; the {body.name} observes in the "
            f"{body.obs_format} format and drives {', '.join(body.command_fields)}. What the {body.name} has is the "
            f"{SOURCE}'s controllers through its adapter and mapper: to carry those onto another body, chain "
            f"through it with `migrate --to BODY --via {ref}`")


def cmd_chain(args, to: str) -> int:
    """`migrate --to B --via C` (experiments/ch5/chain.py): the chained rows beside the direct ones."""
    from experiments.ch5 import chain
    try:
        b, c = chain.chain_bodies(to, args.via)
    except ValueError as e:
        print(f"robograft migrate: {e}", file=sys.stderr)
        return 2
    # The chain's parts are the via body's own (and its validated ones): nothing is trained here.
    given = [f for f, v in (("--adapter", args.adapter), ("--envelope", args.envelope), ("--wide", args.wide),
                            ("--main-rows", args.main_rows), ("--fresh", args.fresh),
                            ("--models-dir", args.models_dir), ("--recordings", args.recordings)) if v]
    if given:
        print(f"robograft migrate: {', '.join(given)} do(es) not apply with --via: a chained migration runs the "
              f"{c.name}'s own adapters and mappers (its modelled ones and those `robograft defaults --to {c.name}` "
              "chose) and trains nothing", file=sys.stderr)
        return 2
    controllers = [args.controller] + [x for x in (args.also if args.also is not None else ["defined"])
                                       if x != args.controller]
    for x in controllers:
        if x != "defined" and not _exists(x):
            print(f"robograft migrate: no controller {x!r}: expected {x}.pt and {x}.json", file=sys.stderr)
            return 2
    per_start = args.episodes_per_start or (1 if args.quick else 5)
    if args.quick:
        out, limit = args.out_dir or "recordings/quick/docs/migrations", 4
    else:
        out, limit = args.out_dir or "docs/migrations", None
    indices = tuple(range(per_start))
    r = chain.run(to, args.via, Path(out), indices=indices, jobs=args.jobs, limit=limit, controllers=controllers,
                  progress=not args.no_progress)
    print(Path(r["page"]).read_text())
    print(f"report: {r['page']}\ntook {r['wall_s'] / 60:.1f} min")
    return 0


def cmd_migrate(args) -> int:
    from experiments.common import QUICK_DIR
    from sim.bodies import SOURCE
    source = getattr(args, "source", None) or SOURCE
    if source != SOURCE:
        print(f"robograft migrate: {from_refusal(source)}", file=sys.stderr)
        return 2
    to = getattr(args, "to", None) or THESIS_TARGET
    if getattr(args, "via", None):
        return cmd_chain(args, to)
    if getattr(args, "episodes_per_start", None):
        print("robograft migrate: --episodes-per-start sets the report episodes of a chained migration: it goes "
              "with --via", file=sys.stderr)
        return 2
    try:
        body = target_body(to)
        adapter = target_adapter(args.adapter, body)
    except ValueError as e:
        print(f"robograft migrate: {e}", file=sys.stderr)
        return 2
    # The Nao's report is the thesis's chapter 5 (docs/); another body's is a migration of its own.
    own = "" if body.name == THESIS_TARGET else f"/{body.name}"
    controllers = [args.controller] + [c for c in (args.also if args.also is not None else
                                                   ([] if args.quick else ["defined"])) if c != args.controller]
    if args.quick:
        cfg = quick_config(controllers)
        docs, models, rec = (args.out_dir or f"{QUICK_DIR}/docs{own}", args.models_dir or f"{QUICK_DIR}/models",
                             args.recordings or f"{QUICK_DIR}/migrate")
    else:
        cfg = MigrateConfig(controllers=tuple(controllers))
        docs = args.out_dir or ("docs" if body.name == THESIS_TARGET else f"docs/migrations/{body.name}")
        models, rec = args.models_dir or "models", args.recordings or "recordings/migrate"
    cfg = replace(cfg, adapter=adapter, jobs=args.jobs, report_every_method=not args.main_rows,
                  envelope=args.envelope, wide=args.wide)
    r = run(cfg, Path(docs), Path(models), Path(rec), quick=args.quick, fresh=args.fresh, progress=not args.no_progress,
            target=to)
    t = r["table_5_4"]
    b = r["best"]
    print(f"\nbest learned mapper: {b['method']} ({b['model']}); "
          + shipped_line(b["ships"], Path(models), r["validation"], body.name)
          + "\nvalidation: " + ", ".join(f"{m} {100 * v['mean_rate']:.0f} %" for m, v in r["validation"].items()))
    for name, row in t.items():
        lo, hi = row["ci95"]
        print(f"  {row['label']:<70} {100 * row['rate']:5.1f} % [{100 * lo:.0f}, {100 * hi:.0f}]  n={row['episodes']}")
    print(f"report: {r['report']}\nresults: {r['results_path']}\ntook {r['wall_s'] / 60:.1f} min "
          f"({', '.join(f'{k[:-2]} {v:.0f} s' for k, v in r['stages'].items())})")
    return 0


def add_parser(sub) -> None:
    from robograft.options import positive_int
    p = sub.add_parser("migrate", help="the whole migration onto the Nao (or --to another body): adapters, exploration, "
                                       "mappers, table 5.4")
    p.add_argument("--to", default=None, metavar="BODY",
                   help="the body migrated onto: a declared body's name (sim/bodies) or a body file whose commands are "
                        "normalised forward/strafe/turn (default nao; omni's models go under <models-dir>/omni/, its "
                        "report under docs/migrations/omni/)")
    p.add_argument("--from", dest="source", default=None, metavar="BODY",
                   help="the body the controllers were written for: pioneer (another body has no controller of its "
                        "own: chain through it with --via)")
    p.add_argument("--via", default=None, metavar="BODY",
                   help="chain the migration through this body (thesis 4.5: Pioneer -> BODY -> --to): the target's "
                        "observation mapped into BODY's, BODY's own adapter and mapper, BODY's command mapped onto "
                        "the target's; its rows beside the direct migration's, on report starts "
                        "(docs/migrations/<to>-via-<BODY>.md; quick: recordings/quick/docs/migrations/)")
    p.add_argument("--controller", default="models/controller-best",
                   help="the Pioneer controller to migrate: 'defined' or models/NAME")
    p.add_argument("--also", action="append", help="another controller measured beside it (repeatable)",
                   default=None)
    p.add_argument("--adapter", default=None,
                   help="the target's input adapter (default: on a body with a head models/adapter-best, made first by "
                        "calibrate + adapt if it does not exist; on one without, geometric)")
    p.add_argument("--quick", action="store_true", help="minutes: small exploration and budgets, under recordings/quick/")
    p.add_argument("--fresh", action="store_true", help="explore again even if a matching exploration exists")
    p.add_argument("--main-rows", action="store_true",
                   help="table 5.4 with the Pioneer, the best learned mapper and the modelled one only (not every "
                        "learned method's)")
    p.add_argument("--envelope", action="store_true",
                   help="migrate each learned controller as its enveloped copy (`robograft envelope`: inputs held in "
                        "what the Pioneer fed it on validation episodes), written as <models-dir>/NAME-env")
    p.add_argument("--wide", action="store_true",
                   help="also train `robograft adapt-wide`'s wider target nets on the adapter's calibration and let "
                        "validation choose between them and the adapter (docs/migrations.md)")
    p.add_argument("--episodes-per-start", type=positive_int, default=None,
                   help="with --via: seeded report episodes of each start (default 5, quick 1; quick: 4 starts)")
    p.add_argument("--jobs", type=positive_int, default=2, help="processes for the closed-loop episodes")
    p.add_argument("--out-dir", default=None, help="where chapter5.md goes (default docs/, quick: recordings/quick/docs; "
                                                  "another body than the Nao: docs/migrations/BODY, quick: .../docs/BODY)")
    p.add_argument("--models-dir", default=None, help="where mapper-* go (default models/, quick: recordings/quick/models; "
                                                     "another body's under its BODY/ folder of it)")
    p.add_argument("--recordings", default=None,
                   help="where the explorations (and a calibration, if one is made) go (default recordings/migrate, "
                        "quick: recordings/quick/migrate)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(fn=cmd_migrate)
