"""`robograft defaults --to BODY`: the configuration `up BODY` and `eval --robot BODY` run when no
adapter or mapper is named, chosen on validation starts, saved per body with what chose it.

Candidates are (adapter, mapper) pairs that exist: the expert-modelled parts (the geometric adapter
derived from the two declarations and the modelled mapper) first, the geometric adapter with
PioneerHold ('geometric-hold') and the modelled mapper, then each learned adapter with the
modelled mapper, then each learned mapper with the adapter it was learned through (its
`selected_on.adapter`; one learned through the geometric adapter also with 'geometric-hold'). Each candidate carries every controller of `--controller` on the same
validation episodes (`combined_val`, indices 0-4: 100 a controller, so at least 100 a candidate);
the pair with the most successes over all of them wins, ties to the earlier listed (the simpler).
How close the call was is written beside it: the winner's and the runner-up's Wilson intervals
and whether they separate.

The best configuration depends on the controller it carries (a learned controller and the defined
one fail in different places), so each controller gets the pair chosen on its own episodes, and
any other controller the pair chosen over all of them. The choices are saved as
`models/<body>/[<controller>/]adapter-best` and `mapper-best` (copies of the chosen models, their
`selected_on` saying what chose them), and `models/<body>/defaults.json`, which names what runs
(a modelled part by its name: there is no file to copy). docs/defaults-<body>.md is
rendered from the results. No reported rate uses these episodes.
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from experiments.common.evaluate import Row, plan, row_summary, run_row

VAL_SCENARIOS, VAL_INDICES = "combined_val", (0, 1, 2, 3, 4)
CONTROLLERS = ("defined", "models/controller-best-env")
MODELLED = ("geometric", "modelled")
BUILT_IN_ADAPTERS = ("geometric", "geometric-hold")
"""adapters that are no file: the geometric one, and the same with PioneerHold (services/adapter.py)"""
BUILT_IN = (*BUILT_IN_ADAPTERS, "modelled")


def _exists(stem) -> bool:
    from services.learned import model_exists
    return model_exists(stem)


def candidates(models: Path = Path("models"), head: bool = True) -> list[tuple[str, str]]:
    """(adapter, mapper) pairs for the Nao-format body: modelled parts, learned adapters with the
    modelled mapper, and every learned mapper with the adapter validation chose it through. A
    body without a head has only the built-in adapters (a learned one reads head angles) with
    the modelled mapper."""
    out = [MODELLED, ("geometric-hold", "modelled")]
    if not head:
        return out
    for js in sorted(models.glob("adapter-*.json")):
        stem = str(js.with_suffix(""))
        if _exists(stem) and js.stem in ("adapter-best", "adapter-wide", "adapter-memory"):
            out.append((stem, "modelled"))
    for js in sorted(models.glob("mapper-*.json")):
        sel = json.loads(js.read_text()).get("selected_on") or {}
        ad = sel.get("adapter")
        if isinstance(ad, str) and (ad in BUILT_IN_ADAPTERS or _exists(ad)) and _exists(js.with_suffix("")):
            out.append((ad, str(js.with_suffix(""))))
            if ad == "geometric":  # the same geometry, an object out of view held as the Pioneer holds it
                out.append(("geometric-hold", str(js.with_suffix(""))))
    seen, uniq = set(), []
    for c in out:
        if c not in seen:
            seen.add(c)
            uniq.append(c)
    return uniq


def wilson(k: int, n: int) -> tuple[float, float]:
    from robograft.evaluation import wilson as w
    return w(k, n)


def choose(counts: dict) -> dict:
    """`counts`: candidate -> (successes, episodes), in the order listed. The candidate with the
    highest success rate (ties: the first listed), and how close the call was: the runner-up
    and whether the two 95 % Wilson intervals separate."""
    if not counts:
        raise ValueError("no candidates to choose from")
    for c, (k, n) in counts.items():
        if not (isinstance(k, int) and isinstance(n, int) and 0 <= k <= n and n > 0):
            raise ValueError(f"candidate {c!r}: {k} successes of {n} episodes is not a count")
    order = list(counts)
    ranked = sorted(order, key=lambda c: (-counts[c][0] / counts[c][1], order.index(c)))
    best = ranked[0]
    out = {"chosen": best, "rate": counts[best][0] / counts[best][1], "ci95": wilson(*counts[best])}
    if len(ranked) > 1:
        second = ranked[1]
        lo_best, _ = out["ci95"]
        _, hi_second = wilson(*counts[second])
        out.update(runner_up=second, runner_up_rate=counts[second][0] / counts[second][1],
                   runner_up_ci95=wilson(*counts[second]), separated=lo_best > hi_second)
    return out


def measure(body: str, cands: list, controllers, jobs: int, limit: int | None = None,
            earlier: dict | None = None) -> dict:
    """Every candidate carries every controller through the validation episodes; with
    `earlier` (this body's results on the same episodes and controllers) a candidate it has
    is carried from it (marked so) and only the others are measured."""
    tasks = plan(VAL_SCENARIOS, VAL_INDICES, limit)
    res = {"body": body, "scenarios": VAL_SCENARIOS, "indices": list(VAL_INDICES), "scenario_limit": limit,
           "episodes_a_controller": len(tasks), "controllers": list(controllers), "candidates": []}
    kept = {}
    if earlier is not None:
        same = {k: earlier.get(k) for k in ("scenarios", "indices", "scenario_limit", "episodes_a_controller", "controllers")}
        if same != {k: res[k] for k in same}:
            raise ValueError(f"defaults --add: the earlier results are of other episodes or controllers ({same})")
        kept = {(c["adapter"], c["mapper"]): c for c in earlier["candidates"]}
    for adapter, mapper in cands:
        if (adapter, mapper) in kept:
            res["candidates"].append({**kept[(adapter, mapper)], "carried": True})
            continue
        per = {}
        for c in controllers:
            eps = run_row(Row(body, c, adapter, mapper), tasks, jobs=jobs,
                          desc=f"val {Path(adapter).name}+{Path(mapper).name} {Path(c).name}")
            s = row_summary(eps)
            per[c] = {"successes": s["successes"], "episodes": s["episodes"], "rate": s["rate"], "ci95": s["ci95"]}
        k, n = sum(p["successes"] for p in per.values()), sum(p["episodes"] for p in per.values())
        res["candidates"].append({"adapter": adapter, "mapper": mapper, "successes": k, "episodes": n,
                                  "rate": k / n, "ci95": list(wilson(k, n)), "per_controller": per})
    return decide(res)


def _as_json(ch: dict) -> dict:
    return {**ch, "chosen": list(ch["chosen"]), "runner_up": list(ch.get("runner_up") or [])}


def decide(res: dict) -> dict:
    """res with its choices: the pair for each controller on that controller's episodes (the
    configuration that runs with it), and the pair over all of them (for any other controller)."""
    counts = {(c["adapter"], c["mapper"]): (c["successes"], c["episodes"]) for c in res["candidates"]}
    res["choice"] = _as_json(choose(counts))
    res["by_controller"] = {}
    for ctl in res["controllers"]:
        per = {(c["adapter"], c["mapper"]): (c["per_controller"][ctl]["successes"], c["per_controller"][ctl]["episodes"])
               for c in res["candidates"]}
        res["by_controller"][ctl] = _as_json(choose(per))
    return res


def _slug(controller: str) -> str:
    return Path(controller).name


def save(res: dict, models: Path) -> dict:
    """models/<body>/adapter-best and mapper-best (copies, with selected_on) for the pair chosen
    over every controller; models/<body>/<controller>/ the same for each controller's own choice;
    and models/<body>/defaults.json naming them. Returns what runs for any other controller."""
    out = models / Path(res["body"]).stem
    written = _save_pair(res, res["choice"], out, "summed over the controllers", res["controllers"])
    by = {}
    for ctl, ch in (res.get("by_controller") or {}).items():
        by[ctl] = _save_pair(res, ch, out / _slug(ctl), f"with the controller {ctl}", [ctl])
    (out / "defaults.json").write_text(json.dumps({"adapter": written["adapter"], "mapper": written["mapper"],
                                                  "by_controller": by, "selected_on": written["selected_on"]},
                                                 indent=1) + "\n")
    return {k: written[k] for k in ("adapter", "mapper")}


def _save_pair(res: dict, choice: dict, out: Path, how: str, controllers: list) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    adapter, mapper = choice["chosen"]
    cand = {}
    for c in res["candidates"]:
        k = sum(c["per_controller"][x]["successes"] for x in controllers) if c.get("per_controller") else c["successes"]
        n = sum(c["per_controller"][x]["episodes"] for x in controllers) if c.get("per_controller") else c["episodes"]
        cand[f"{Path(c['adapter']).name} + {Path(c['mapper']).name}"] = {
            "successes": k, "episodes": n, "ci95": [round(x, 4) for x in wilson(k, n)]}
    selected_on = {"what": f"closed-loop success on validation starts and seeds, {how}, of every (adapter, mapper) "
                           "candidate (experiments/beyond/bodydefaults.py)",
                   "scenarios": res["scenarios"], "indices": res["indices"], "controllers": list(controllers),
                   "candidates": cand, "chosen": f"{Path(adapter).name} + {Path(mapper).name}",
                   "runner_up": " + ".join(Path(x).name for x in choice.get("runner_up") or []) or None,
                   "separated_from_runner_up": choice.get("separated"),
                   "never_used_for": "any reported rate (combined_report, combined_fresh)"}
    written = {"selected_on": selected_on}
    for part, stem in (("adapter", adapter), ("mapper", mapper)):
        dst = out / f"{part}-best"
        for suf in (".pt", ".json"):
            dst.with_suffix(suf).unlink(missing_ok=True)
        if stem in BUILT_IN:
            written[part] = stem
            continue
        shutil.copyfile(Path(stem).with_suffix(".pt"), dst.with_suffix(".pt"))
        meta = json.loads(Path(stem).with_suffix(".json").read_text())
        # what chose it before (its own procedure's validation) stays, inside what chose it now
        meta["selected_on"] = {**selected_on, "copied_from": stem, "chosen_before_by": meta.get("selected_on")}
        dst.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
        written[part] = str(dst)
    return written


def write_doc(res: dict, path: Path) -> None:
    ch = res["choice"]
    pct = lambda x: f"{100 * x:.1f} %"  # noqa: E731
    lines = [f"# What `robograft up {res['body']}` runs by default\n",
             f"Generated by `robograft defaults --to {res['body']}` from `{path.with_suffix('.json').name}`. Every "
             f"candidate (adapter, mapper) carried each controller ({', '.join(res['controllers'])}) through the same "
             f"validation episodes: `{res['scenarios']}`, indices {res['indices']} "
             f"({res['episodes_a_controller']} a controller). No reported rate uses them.\n",
             "| adapter | mapper | success (all controllers) | 95 % interval | " +
             " | ".join(Path(c).name for c in res["controllers"]) + " |",
             "|---|---|---|---|" + "---|" * len(res["controllers"])]
    for c in res["candidates"]:
        mark = "**" if [c["adapter"], c["mapper"]] == ch["chosen"] else ""
        per = " | ".join(f"{p['successes']}/{p['episodes']}" for p in c["per_controller"].values())
        carried = " (from the earlier run)" if c.get("carried") else ""
        lines.append(f"| {mark}{Path(c['adapter']).name}{mark} | {mark}{Path(c['mapper']).name}{mark}{carried} | "
                     f"{pct(c['rate'])} ({c['successes']}/{c['episodes']}) | {pct(c['ci95'][0])} - {pct(c['ci95'][1])} | "
                     f"{per} |")
    def said(who: str, c: dict) -> str:
        line = f"- {who}: **{Path(c['chosen'][0]).name} + {Path(c['chosen'][1]).name}** ({pct(c['rate'])})"
        if c.get("runner_up"):
            line += (f"; runner-up {Path(c['runner_up'][0]).name} + {Path(c['runner_up'][1]).name} "
                     f"({pct(c['runner_up_rate'])}): the intervals "
                     + ("separate." if c["separated"] else "overlap, so the call is within the noise of these episodes."))
        return line
    lines.append("\nWhat runs (`up` and `eval` with neither `--adapter` nor `--mapper`):\n")
    for ctl, c in (res.get("by_controller") or {}).items():
        lines.append(said(f"with `--controller {ctl}`", c))
    lines.append(said("with any other controller (the sum over these)", ch))
    path.write_text("\n".join(lines) + "\n")


def cmd_defaults(args) -> int:
    from sim.bodies import load_body
    body = load_body(args.to)
    out = Path(args.out_dir)
    stem = out / f"defaults-{body.name}"
    if args.render:  # the choices again from the recorded counts: no episodes
        res = decide(json.loads(stem.with_suffix(".json").read_text()))
        stem.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
        written = save(res, Path(args.models_dir))
    else:
        cands = candidates(Path(args.models_dir), head=bool(body.head))
        earlier = json.loads(stem.with_suffix(".json").read_text()) if args.add else None
        print(f"defaults: {len(cands)} candidates x {len(args.controller or CONTROLLERS)} controllers"
              + (f", {sum((tuple(c) in {(e['adapter'], e['mapper']) for e in earlier['candidates']}) for c in cands)} "
                 "carried from the earlier results" if earlier else ""), file=sys.stderr)
        res = measure(args.to, cands, tuple(args.controller or CONTROLLERS), args.jobs, args.limit, earlier)
        out.mkdir(parents=True, exist_ok=True)
        stem.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
        written = save(res, Path(args.models_dir))
        print(f"defaults: {body.name} runs adapter {written['adapter']}, mapper {written['mapper']}", file=sys.stderr)
    write_doc(res, stem.with_suffix(".md"))
    print(stem.with_suffix(".md").read_text())
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("defaults", help="choose on validation what `up BODY` runs by default, and save it per body")
    p.add_argument("--to", default="nao", help="the body: a declared body's name or a body file")
    p.add_argument("--controller", action="append", default=None,
                   help=f"a controller each candidate carries (repeatable; default: {', '.join(CONTROLLERS)})")
    p.add_argument("--models-dir", default="models", help="where the candidates are and models/<body>/ goes")
    p.add_argument("--limit", type=int, default=None, help="only the first N validation starts (a quick look)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes")
    p.add_argument("--render", action="store_true",
                   help="choose and save again from the counts in its .json, and rewrite the page (no episodes)")
    p.add_argument("--add", action="store_true",
                   help="measure only the candidates the earlier results (defaults-<body>.json) do not have, on the "
                        "same episodes, and carry the rest from them")
    p.add_argument("--out-dir", default="docs", help="where defaults-<body>.md and .json go")
    p.set_defaults(fn=cmd_defaults)
