"""The fair score of a migration: the source body given the target's footprint, beside the target.

A body's size alone moves the Pioneer's success on the combined task by about 35 points (its
0.22 m footprint grazes the ball where the Nao's 0.13 m clears it), so the Pioneer with its own
body is not the bar for a smaller target. Only a simulation can give the source the target's
footprint and nothing else of it (sim.bodies.Body.with_footprint); that row separates what the
body changes from what the migration loses.

Rows, for each controller, on report starts and seeds that no choice used:
  * the source body as it is;
  * the source body with the target's footprint;
  * the target through the expert-modelled parts (the geometric adapter and the modelled mapper,
    both derived from the two declarations);
  * the target through the configuration validation chose for this controller (`robograft
    defaults --to TARGET`, models/<target>/defaults.json: what `up TARGET` runs), where there is one;
and **retention**: of the start/seed pairs where the footprint-matched source succeeds, the
share where the target succeeds too.

    robograft fairscore --to nao [--episodes-per-start 5] [--scenarios combined_report]

writes docs/fairscore-<target>.md and its .json from the results (fairscore-<target>-<set> for
another scenario set).
"""
from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

from experiments.common.evaluate import (OUTCOME_HEADER, Row, copies_said, outcome_row, pct, plan,
                                        retention, row_summary, run_row)

CONTROLLERS = ("defined", "models/controller-best-env")


def rows_for(target: str, controller: str) -> list[tuple[str, Row]]:
    """The rows of one controller. The target's validated row is what `up TARGET` runs with this
    controller: the pair `robograft defaults` chose on validation (models/<target>/defaults.json)."""
    from robograft.bodystack import body_defaults
    from sim.bodies import SOURCE
    modelled_adapter = "geometric"  # derived from the two declarations (services.adapter.GeometricAdapter)
    out = [("source", Row(SOURCE, controller)),
           ("source, target's footprint", Row(SOURCE, controller, footprint_of=target)),
           ("target, modelled parts", Row(target, controller, adapter=modelled_adapter, mapper="modelled"))]
    chosen = body_defaults(Path(target).stem, controller)
    if chosen is not None and (chosen["adapter"], chosen["mapper"]) != (modelled_adapter, "modelled"):
        out.append(("target, validated configuration", Row(target, controller, adapter=chosen["adapter"],
                                                            mapper=chosen["mapper"])))
    return out


def _outcomes(eps: list[dict]) -> list:
    """A row's episodes, kept in its results so that a later run can take retention against them."""
    return [[e["scenario"], e["index"], e["outcome"]] for e in eps]


def _episodes(kept: list) -> list[dict]:
    return [{"scenario": sc, "index": i, "outcome": o} for sc, i, o in kept]


def measure(target: str, scenarios: str, indices, jobs: int, limit: int | None = None,
            earlier: dict | None = None, only: set | None = None) -> dict:
    """Every row of every controller on the episodes; with `only` ({(controller, row name)}),
    only those rows, every other row carried from `earlier` (the same set's results, the same
    episodes) and marked so. Retention of a measured target row is taken against the
    footprint-matched row's episodes, which must then be measured too or carry its outcomes."""
    tasks = plan(scenarios, indices, limit)
    res = {"target": target, "scenarios": scenarios, "indices": list(indices), "scenario_limit": limit,
           "episodes_a_row": len(tasks), "controllers": {}}
    if only is not None:
        if earlier is None:
            raise ValueError("fairscore --rows re-measures some rows of an earlier run: there is none to keep the rest of")
        same = {k: earlier.get(k) for k in ("target", "scenarios", "indices", "scenario_limit", "episodes_a_row")}
        if same != {k: res[k] for k in same}:
            raise ValueError(f"fairscore --rows: the earlier run is of other episodes ({same}), not {res}")
    for controller in CONTROLLERS:
        if controller != "defined" and not Path(f"{controller}.json").exists():
            continue
        rows, eps = {}, {}
        for name, row in rows_for(target, controller):
            before = ((earlier or {}).get("controllers") or {}).get(controller, {}).get(name)
            if only is not None and (controller, name) not in only:
                if before is None or before.get("spec") != asdict(row):
                    raise ValueError(f"fairscore --rows: {controller} {name!r} is not in the earlier run as it is now "
                                     f"({asdict(row)}): measure it too")
                rows[name] = {**before, "carried": True}
                if before.get("outcomes"):
                    eps[name] = _episodes(before["outcomes"])
                continue
            eps[name] = run_row(row, tasks, jobs=jobs, desc=f"{controller.rsplit('/', 1)[-1]}: {name}")
            rows[name] = {"row": row.label(), "spec": asdict(row), **row_summary(eps[name]),
                          "outcomes": _outcomes(eps[name])}
        matched = eps.get("source, target's footprint")
        for name in rows:
            if name.startswith("target") and not rows[name].get("carried"):
                if matched is None:
                    raise ValueError(f"fairscore --rows: retention of {controller} {name!r} needs the footprint-matched "
                                     "row's episodes: measure it too")
                rows[name]["retention"] = retention(matched, eps[name])
        res["controllers"][controller] = rows
    return res


def calls_for(target: str, controller: str) -> dict:
    """How close the choices behind a controller's target rows were, from what made them: the
    (adapter, mapper) pair `robograft defaults` chose (models/<target>/defaults.json) and, for
    a learned controller, the envelope's rule (its model's selected_on): each with the chosen
    and the runner-up candidates' counts and intervals and whether these separate."""
    from robograft.bodystack import body_defaults
    out = {}
    chosen = body_defaults(Path(target).stem, controller)
    sel = (chosen or {}).get("selected_on") or {}
    cands = sel.get("candidates") or {}
    if sel.get("chosen") in cands:
        out["configuration"] = {"what": "adapter + mapper (robograft defaults)", "chosen": sel["chosen"],
                                "runner_up": sel.get("runner_up"), "separated": sel.get("separated_from_runner_up"),
                                "counts": {k: cands[k] for k in (sel["chosen"], sel.get("runner_up")) if k in cands}}
    try:
        meta = json.loads(Path(controller).with_suffix(".json").read_text()) if controller != "defined" else {}
    except (OSError, ValueError):
        meta = {}
    sel = meta.get("selected_on") or {}
    cands = sel.get("candidates") or {}
    if isinstance(meta.get("input_envelope"), dict) and sel.get("chosen") in cands and all(
            isinstance(cands.get(k), dict) and {"successes", "episodes", "ci95"} <= set(cands[k])
            for k in (sel["chosen"], sel.get("runner_up")) if k):
        out["envelope"] = {"what": "the envelope's rule (robograft envelope --choose)", "chosen": sel["chosen"],
                           "runner_up": sel.get("runner_up"), "separated": sel.get("separated_from_runner_up"),
                           "counts": {k: {x: cands[k][x] for x in ("successes", "episodes", "ci95")}
                                      for k in (sel["chosen"], sel.get("runner_up")) if k in cands}}
    return out


def write_doc(res: dict, path: Path) -> None:
    t = res["target"]
    lines = [f"# The fair score: Pioneer -> {t}\n",
             f"Generated by `robograft fairscore --to {t}` from `{path.with_suffix('.json').name}`; "
             f"`{res['scenarios']}`, episodes {res['indices']} of each start ({res['episodes_a_row']} a row), "
             "in-process (the same outcomes as over the bus in lockstep). No choice of any model used these "
             "episodes.\n",
             "Retention: of the episodes where the Pioneer with the target's footprint succeeds, the share where "
             "the target succeeds too.\n"]
    for controller, rows in res["controllers"].items():
        lines += [f"\n## Controller `{controller}`\n", *OUTCOME_HEADER]
        for name, r in rows.items():
            label = Row(**r["spec"]).label() + copies_said(r["spec"]) if "spec" in r else r["row"]
            if r.get("carried"):
                label += " (from the earlier run)"
            lines.append(outcome_row(label, r))
        held = [(Row(**r["spec"]).label() if "spec" in r else r["row"], r["envelope"]) for r in rows.values()
                if r.get("envelope")]
        if held:
            lines.append("\nWhat the controller's input envelope (`robograft envelope`: inputs held within the range "
                         "the Pioneer fed it on validation episodes) did on each body: the share of ticks it held an "
                         "input, and in how many episodes.\n")
            lines.append("| row | " + " | ".join(f for f in held[0][1] if f != "ticks") + " |")
            lines.append("|---|" + "---|" * (len(held[0][1]) - 1))
            for label, env in held:
                lines.append(f"| {label} | " + " | ".join(
                    f"{pct(v['share'])} of {env['ticks']} ticks ({v['episodes']} episodes)"
                    for f, v in env.items() if f != "ticks") + " |")
        for c in (res.get("calls") or {}).get(controller, {}).values():
            cnt = c["counts"]
            said = "; ".join(f"{k} {v['successes']}/{v['episodes']} [{pct(v['ci95'][0])}, {pct(v['ci95'][1])}]"
                             for k, v in cnt.items())
            lines.append(f"\nHow close the call was, {c['what']}, on validation episodes: chosen {said} (the runner-up "
                         "last): the 95 % intervals "
                         + ("separate." if c.get("separated") else "overlap, so the call is within the noise of "
                                                                    "these episodes."))
        src = rows["source, target's footprint"]["rate"]
        for name, r in rows.items():
            if name.startswith("target"):
                gap = 100 * (src - r["rate"])
                lines.append(f"\n{name}: {gap:.1f} points below the footprint-matched source"
                             if gap >= 0 else f"\n{name}: {-gap:.1f} points above the footprint-matched source")
    path.write_text("\n".join(lines) + "\n")


def cmd_fairscore(args) -> int:
    out = Path(args.out_dir)
    stem = out / (f"fairscore-{Path(args.to).stem}"
                  + ("" if args.scenarios == "combined_report" else f"-{Path(args.scenarios).stem}"))
    if args.render:
        res = json.loads(stem.with_suffix(".json").read_text())
    else:
        only = earlier = None
        if args.rows:
            only = set()
            for item in args.rows:
                ctl, sep, name = item.partition(":")
                if not sep or ctl not in CONTROLLERS:
                    raise SystemExit(f"robograft fairscore: --rows takes CONTROLLER:ROW with CONTROLLER one of "
                                     f"{', '.join(CONTROLLERS)}, not {item!r}")
                only.add((ctl, name))
            earlier = json.loads(stem.with_suffix(".json").read_text())
        res = measure(args.to, args.scenarios, range(args.episodes_per_start), args.jobs, args.limit, earlier, only)
        res["calls"] = {c: calls_for(args.to, c) for c in res["controllers"]}
        out.mkdir(parents=True, exist_ok=True)
        stem.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    write_doc(res, stem.with_suffix(".md"))
    print(stem.with_suffix(".md").read_text())
    print(f"wrote {stem}.md and .json", file=sys.stderr)
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("fairscore", help="a migration's fair score: the source given the target's footprint, "
                                         "beside the target, with retention")
    p.add_argument("--to", default="nao", help="the target body: a declared body's name or a body file")
    p.add_argument("--scenarios", default="combined_report", help="report starts (no choice may use them)")
    p.add_argument("--episodes-per-start", type=int, default=5, help="seeded episodes of each start")
    p.add_argument("--limit", type=int, default=None, help="only the first N starts (a quick look)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes")
    p.add_argument("--render", action="store_true", help="only write the page again from its .json (no episodes)")
    p.add_argument("--rows", action="append", default=None, metavar="CONTROLLER:ROW",
                   help="re-measure only this row (repeatable; e.g. 'defined:target, validated configuration'), "
                        "every other row kept from the page's .json, whose episodes they are")
    p.add_argument("--out-dir", default="docs", help="where fairscore-<target>[-<set>].md and .json go")
    p.set_defaults(fn=cmd_fairscore)
