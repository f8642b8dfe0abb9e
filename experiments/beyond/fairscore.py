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

from experiments.common.evaluate import Row, plan, row_summary, run_row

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


def retention(matched: list[dict], target: list[dict]) -> dict:
    """Of the (scenario, index) pairs where `matched` succeeded, the share where `target` did too.
    The two runs must be the same episodes: a missing or extra one is an error, not a smaller share."""
    key = lambda e: (e["scenario"], e["index"])  # noqa: E731
    a, b = {key(e): e for e in matched}, {key(e): e for e in target}
    if set(a) != set(b) or len(a) != len(matched) or len(b) != len(target):
        raise ValueError(f"retention compares the same episodes: {len(matched)} against {len(target)}, "
                         f"{len(set(a) ^ set(b))} not in both")
    wins = [k for k, e in a.items() if e["outcome"] == "success"]
    kept = sum(b[k]["outcome"] == "success" for k in wins)
    return {"source_successes": len(wins), "kept": kept, "retention": kept / len(wins) if wins else None}


def measure(target: str, scenarios: str, indices, jobs: int, limit: int | None = None) -> dict:
    tasks = plan(scenarios, indices, limit)
    res = {"target": target, "scenarios": scenarios, "indices": list(indices), "scenario_limit": limit,
           "episodes_a_row": len(tasks), "controllers": {}}
    for controller in CONTROLLERS:
        if controller != "defined" and not Path(f"{controller}.json").exists():
            continue
        rows, eps = {}, {}
        for name, row in rows_for(target, controller):
            eps[name] = run_row(row, tasks, jobs=jobs, desc=f"{controller.rsplit('/', 1)[-1]}: {name}")
            rows[name] = {"row": row.label(), "spec": asdict(row), **row_summary(eps[name])}
        matched = eps["source, target's footprint"]
        for name in rows:
            if name.startswith("target"):
                rows[name]["retention"] = retention(matched, eps[name])
        res["controllers"][controller] = rows
    return res


def _copied_from(stem) -> str | None:
    """The model a saved choice (models/<body>/.../adapter-best) is a copy of, from its selected_on."""
    if not stem:
        return None
    try:
        sel = json.loads(Path(stem).with_suffix(".json").read_text()).get("selected_on") or {}
    except (OSError, ValueError):
        return None
    c = sel.get("copied_from")
    return Path(c).name if isinstance(c, str) else None


def pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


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
        lines += [f"\n## Controller `{controller}`\n",
                  "| row | success | 95 % interval | crash: ball | crash: notebook | crash: other | lost | timeout | retention |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name, r in rows.items():
            k = r["kinds"]
            ret = r.get("retention")
            ret_s = "-" if ret is None else f"{pct(ret['retention'])} ({ret['kept']} of {ret['source_successes']})"
            label = Row(**r["spec"]).label() if "spec" in r else r["row"]
            copies = [_copied_from(r["spec"].get(part)) for part in ("adapter", "mapper")] if "spec" in r else []
            if any(copies):
                label += " (" + ", ".join(f"{part} = {c}" for part, c in zip(("adapter", "mapper"), copies) if c) + ")"
            lines.append(f"| {label} | {pct(r['rate'])} ({r['successes']}/{r['episodes']}) | "
                         f"{pct(r['ci95'][0])} - {pct(r['ci95'][1])} | {k['crash: ball']} | {k['crash: notebook']} | "
                         f"{k['crash: other']} | {k['lost']} | {k['timeout']} | {ret_s} |")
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
        res = measure(args.to, args.scenarios, range(args.episodes_per_start), args.jobs, args.limit)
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
    p.add_argument("--out-dir", default="docs", help="where fairscore-<target>[-<set>].md and .json go")
    p.set_defaults(fn=cmd_fairscore)
