"""`robograft envelope`: a learned controller that holds its inputs where its own robot took them.

A learned copy of a controller answers for any input, but it copies the demonstrator only
where the demonstrations went. On the Pioneer the target is almost never out of view for
more than a few ticks (its camera is wide); on the Nao, through an adapter, it can be out of
the adapted view for ten seconds and more, and the net then reads a `target.time` no
demonstration had: measured on the Nao's validation episodes, controller-best answered
turn 4.3 where the defined controller, on the same observation, says 0 (docs/migrations.md).

This command runs the controller on its own robot (the Pioneer) over validation episodes,
takes per input field the range of values it was fed there (quantiles `--quantile` and
1 - q; 1.0: min and max), and writes a copy of the model whose `.json` carries them as
`input_envelope`; services/learned.py holds each such input inside its range before the
net. `--fields time` (the default) bounds only the memory inputs (`*.time`), `all` every
input. The weights are the same file (the same sha256); the copy's `.json` says what the
envelope was measured on. Nothing is retrained, and no reported episode is used: the
envelope is measured on `combined_val`, the set the controller was chosen on.

What the envelope does with an input past its range is one rule for every body (issue 20,
item 7), chosen on validation episodes of the target bodies by `robograft envelope --choose`:
RULES below, each the same weights with no envelope, the memory inputs or every input held in
the range, and an object whose memory runs past the range either held (`beyond: hold`: a ball out of
view 27 s on the Nao reads as seen 4.3 s ago, with its last size) or let go (`beyond: forget`,
services/learned.py). Every rule carries the controller on each target body through the same
`combined_val` episodes (indices 0-4: 100 a body), the rule with the most successes over the
bodies wins (ties: the simpler, listed first), and the enveloped copy's `selected_on` records
every candidate's counts and intervals and how close the call was (docs/envelope-rule.md).
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from learning.selection import envelope_ranges

FIELD_SETS = ("time", "all")


def measure(controller: str, scenarios: str = "combined_val", indices=(0, 1, 2), limit: int | None = None,
            fields: str = "time", quantile: float = 1.0, robot: str = "pioneer", progress: bool = True) -> dict:
    """Run `controller` on `robot` over the episodes and return the envelope of its inputs."""
    from tqdm import tqdm

    from robograft.pipeline import Pipeline
    from sim import scenario
    if fields not in FIELD_SETS:
        raise ValueError(f"--fields must be one of {', '.join(FIELD_SETS)}, not {fields!r}")
    if not (0.5 < quantile <= 1.0):
        raise ValueError(f"--quantile must be in (0.5, 1], not {quantile!r}")
    pipe = Pipeline(robot, controller, "combined", adapter=None if robot == "pioneer" else "default")
    names = [f for f in pipe.controller.fields if fields == "all" or f.endswith(".time")]
    where = [(f.partition(".")[0], f.partition(".")[2]) for f in names]
    seen: list[list[float]] = []
    inner = pipe.controller.step

    def step(obs):
        seen.append([float(obs[obj][name]) for obj, name in where])
        return inner(obs)
    pipe.controller.step = step
    tasks = [(s, i) for s in scenario.load(scenarios)[:limit] for i in indices]
    outcomes: dict[str, int] = {}
    for s, i in tqdm(tasks, desc=f"envelope {Path(controller).name} on {robot}", unit="ep", file=sys.stderr,
                     leave=False, disable=not progress):
        r = pipe.run(s, i)
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
    if not seen:
        raise ValueError("no ticks were run: no envelope to measure")
    X = np.array(seen)
    lo, hi = envelope_ranges(X, quantile)
    return {"ranges": {f: [round(float(a), 6), round(float(b), 6)] for f, a, b in zip(names, lo, hi)},
            "fields": fields, "quantile": quantile,
            "measured_on": {"robot": robot, "controller": controller, "scenarios": scenarios,
                            "indices": list(indices), "scenario_limit": limit, "episodes": len(tasks),
                            "ticks": len(X), "outcomes": outcomes}}


def write(controller: str, out: str | Path, envelope: dict | None, selected_on: dict | None = None) -> Path:
    """A copy of the model `controller` at `out` (.pt and .json) with `envelope` in its .json
    (None: none, the weights alone), and `selected_on` in place of the source's when given (the
    source's is kept inside it)."""
    from services.learned import LearnedController, resolve_model
    src, out = resolve_model(controller), Path(out)
    if out.suffix in (".pt", ".json"):
        out = out.with_suffix("")
    if out.resolve() == src.resolve():
        raise ValueError(f"--out {out} is the controller itself: write the enveloped copy under another name")
    meta = json.loads(src.with_suffix(".json").read_text())
    meta.pop("input_envelope", None)
    if envelope is not None:
        meta["input_envelope"] = {**envelope, "source_model": str(controller),
                                  "made": time.strftime("%Y-%m-%d %H:%M:%S")}
    if selected_on is not None:
        meta["selected_on"] = {**selected_on, "controller_selected_on": meta.get("selected_on")}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_js = out.with_suffix(".json.tmp")
    shutil.copyfile(src.with_suffix(".pt"), out.with_suffix(".pt"))
    tmp_js.write_text(json.dumps(meta, indent=1) + "\n")
    tmp_js.replace(out.with_suffix(".json"))
    LearnedController(out)  # it loads, and its envelope is valid
    return out


# ---- the rule: one for every body, chosen on the target bodies' validation episodes ----------
RULES = (
    # name, which inputs have a range, what an object whose memory runs past it becomes;
    # simplest first: a tie goes to the earlier
    ("none", None, None),
    ("hold-time", "time", "hold"),
    ("forget-time", "time", "forget"),
    ("hold-all", "all", "hold"),
    # not ("forget-all", "all", "forget"): letting go lost 32 points to holding on the Nao's
    # validation episodes (forget-time 53/100, hold-time 85/100), so it was not measured further
)
RULE_SCENARIOS, RULE_INDICES = "combined_val", (0, 1, 2, 3, 4)
RULE_BODIES = ("nao", "omni")


def rule_parts(body: str, controller: str = "models/controller-best-env") -> dict:
    """How the learned controller runs on `body` on validation: the pair `robograft defaults`
    chose for it there (what `up BODY` runs), else the modelled parts."""
    from robograft.bodystack import body_defaults
    chosen = body_defaults(Path(body).stem, controller)
    if chosen is None:
        return {"adapter": "geometric", "mapper": "modelled"}
    return {"adapter": chosen["adapter"], "mapper": chosen["mapper"]}


def rule_envelope(ranges: dict, fields: str | None, beyond: str | None) -> dict | None:
    """The envelope of a rule from `ranges` (every input's, measured on the source): None for
    no envelope, else the memory inputs' or every input's range with `beyond`."""
    if fields is None:
        return None
    if fields not in FIELD_SETS:
        raise ValueError(f"a rule's fields must be one of {', '.join(FIELD_SETS)}, not {fields!r}")
    kept = {f: r for f, r in ranges.items() if fields == "all" or f.endswith(".time")}
    return {"ranges": kept, "fields": fields, "beyond": beyond}


def measure_rules(controller: str, work: Path, bodies=RULE_BODIES, limit: int | None = None, jobs: int = 1,
                  progress: bool = True, done: dict | None = None, on_row=None) -> dict:
    """Every rule of RULES on every body's validation row: the envelope measured once on the
    source (every input), each rule's copy of `controller` written under `work`, and per rule
    and body the successes of RULE_INDICES of each `combined_val` start. `done`: rows already
    measured ({rule: {body: row}}), kept; `on_row(res)` after each row (to save progress)."""
    from experiments.common.evaluate import Row, plan, row_summary, run_row
    env = measure(controller, fields="all", limit=limit, progress=progress)
    tasks = plan(RULE_SCENARIOS, RULE_INDICES, limit)
    res = {"controller": controller, "scenarios": RULE_SCENARIOS, "indices": list(RULE_INDICES),
           "scenario_limit": limit, "episodes_a_body": len(tasks), "ranges_measured_on": env["measured_on"],
           "quantile": env["quantile"],
           "ranges": env["ranges"], "bodies": {b: rule_parts(b) for b in bodies}, "rules": {}}
    for name, fields, beyond in RULES:
        e = rule_envelope(env["ranges"], fields, beyond)
        model = controller if e is None else str(write(controller, work / f"rule-{name}",
                                                       {**e, "quantile": env["quantile"], "measured_on": env["measured_on"]}))
        per = dict((done or {}).get(name, {}))
        for b in bodies:
            if b in per:
                continue
            eps = run_row(Row(b, model, **res["bodies"][b]), tasks, jobs=jobs, progress=progress,
                          desc=f"rule {name} on {b}")
            s = row_summary(eps)
            per[b] = {k: s[k] for k in ("successes", "episodes", "rate", "ci95", "kinds")} | (
                {"envelope": s["envelope"]} if "envelope" in s else {})
            res["rules"][name] = {"fields": fields, "beyond": beyond, "per_body": per}
            if on_row is not None:
                on_row(res)
        res["rules"][name] = {"fields": fields, "beyond": beyond, "per_body": per}
    return decide_rule(res)


def decide_rule(res: dict) -> dict:
    """res with its choice: the rule with the most successes summed over the bodies (every body
    the same episodes), ties to the earlier listed, with the runner-up and whether the 95 %
    intervals separate; and per body the rule that would have won there alone."""
    from experiments.beyond.bodydefaults import choose
    from robograft.evaluation import wilson
    order = [r[0] for r in RULES if r[0] in res["rules"]]
    counts = {}
    for name in order:
        per = res["rules"][name]["per_body"]
        k, n = sum(p["successes"] for p in per.values()), sum(p["episodes"] for p in per.values())
        res["rules"][name].update(successes=k, episodes=n, rate=k / n, ci95=list(wilson(k, n)))
        counts[name] = (k, n)
    res["choice"] = choose(counts)
    res["by_body"] = {b: choose({name: (res["rules"][name]["per_body"][b]["successes"],
                                        res["rules"][name]["per_body"][b]["episodes"]) for name in order})
                      for b in res["bodies"]}
    return res


def rule_selected_on(res: dict) -> dict:
    """What the shipped copy's selected_on says of the rule's choice."""
    ch = res["choice"]
    r4 = lambda v: [round(x, 4) for x in v]  # noqa: E731
    return {"what": "the envelope's rule (experiments/beyond/envelope.py RULES): closed-loop success of the learned "
                    "controller on the target bodies' validation starts and seeds, summed over the bodies",
            "scenarios": res["scenarios"], "indices": res["indices"], "bodies": res["bodies"],
            "candidates": {name: {"successes": r["successes"], "episodes": r["episodes"], "ci95": r4(r["ci95"]),
                                  "per_body": {b: {"successes": p["successes"], "episodes": p["episodes"],
                                                   "ci95": r4(p["ci95"])} for b, p in r["per_body"].items()}}
                           for name, r in res["rules"].items()},
            "chosen": ch["chosen"], "runner_up": ch.get("runner_up"),
            "separated_from_runner_up": ch.get("separated"),
            "never_used_for": "any reported rate (combined_report, combined_fresh)"}


def ship_rule(res: dict, out: str | Path) -> Path:
    """The copy of the controller with the chosen rule's envelope (ranges as measured on the
    source), its selected_on saying what chose it."""
    name = res["choice"]["chosen"]
    r = res["rules"][name]
    e = rule_envelope(res["ranges"], r["fields"], r["beyond"])
    if e is not None:
        e.update(quantile=res.get("quantile", 1.0), measured_on=res["ranges_measured_on"])
    return write(res["controller"], out, e, rule_selected_on(res))


def render_rule(res: dict) -> str:
    """docs/envelope-rule.md from its .json: every number and verdict read from it."""
    pct = lambda x: f"{100 * x:.1f} %"  # noqa: E731
    bodies = list(res["bodies"])
    lines = ["# The envelope's rule: one for every body, chosen on validation", "",
             "<!-- generated by `robograft envelope --choose` from envelope-rule.json: edit the code, not this file -->",
             "",
             f"`{res['controller']}` (the same weights in every row) under each rule, on `{res['scenarios']}` "
             f"episodes {res['indices']} of each start ({res['episodes_a_body']} a body), each body through what "
             "`up BODY` runs with the learned controller: "
             + "; ".join(f"{b}: adapter {Path(p['adapter']).name}, mapper {Path(p['mapper']).name}"
                         for b, p in res["bodies"].items())
             + f". The ranges are what the source fed the controller on {res['ranges_measured_on']['episodes']} "
             f"`{res['ranges_measured_on']['scenarios']}` episodes ({res['ranges_measured_on']['ticks']} ticks). "
             "No reported rate uses these episodes."
             + (f" Measured by {res['measured_by']}." if res.get("measured_by") else "")
             + (f" The rows of the {', '.join(res['carried']['bodies'])} are carried from earlier results (the same "
                f"rows and episodes), measured by {res['carried']['measured_by']}." if res.get("carried") else ""), "",
             "| rule | inputs with a range | past the range | " + " | ".join(bodies) + " | all bodies | 95 % interval |",
             "|---|---|---|" + "---|" * len(bodies) + "---|---|"]
    for name, r in res["rules"].items():
        mark = "**" if name == res["choice"]["chosen"] else ""
        per = " | ".join(f"{r['per_body'][b]['successes']}/{r['per_body'][b]['episodes']}" for b in bodies)
        lines.append(f"| {mark}{name}{mark} | {r['fields'] or '-'} | {r['beyond'] or '-'} | {per} | "
                     f"{pct(r['rate'])} ({r['successes']}/{r['episodes']}) | {pct(r['ci95'][0])} - {pct(r['ci95'][1])} |")
    lines.append("")
    lines.append("Failures of each rule on each body (crash: ball / notebook / other, lost, timeout):\n")
    lines.append("| rule | " + " | ".join(bodies) + " |")
    lines.append("|---|" + "---|" * len(bodies))
    taken = []
    for name, r in res["rules"].items():
        cells = []
        for b in bodies:
            p = r["per_body"][b]
            k = p.get("kinds")
            cells.append("-" if not k else
                         f"{k['crash: ball']} / {k['crash: notebook']} / {k['crash: other']}, {k['lost']}, {k['timeout']}")
            if p.get("from"):
                taken.append(f"{name} on the {b}: the count is {p['from']}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if taken:
        lines += [""] + [f"- {t}" for t in taken]
    held = [(name, b, r["per_body"][b]["envelope"]) for name, r in res["rules"].items() for b in bodies
            if r["per_body"][b].get("envelope")]
    if held:
        cols = list(dict.fromkeys(f for _, _, env in held for f in env if f != "ticks"))
        lines += ["", "What each rule's envelope did on each body: the share of ticks an input was past its range "
                      "(- : no range on it).\n",
                  "| rule | body | ticks | " + " | ".join(cols) + " |", "|---|---|---|" + "---|" * len(cols)]
        for name, b, env in held:
            lines.append(f"| {name} | {b} | {env['ticks']} | " + " | ".join(
                pct(env[f]["share"]) if f in env else "-" for f in cols) + " |")

    def said(who: str, c: dict) -> str:
        line = f"- {who}: **{c['chosen']}** ({pct(c['rate'])})"
        if c.get("runner_up"):
            line += (f"; runner-up {c['runner_up']} ({pct(c['runner_up_rate'])}): the intervals "
                     + ("separate." if c["separated"] else "overlap, so the call is within the noise of these episodes."))
        return line
    lines += ["", "The call:", "", said("over the bodies (what ships, models/controller-best-env)", res["choice"])]
    for b, c in res["by_body"].items():
        lines.append(said(f"on the {b} alone (not used: one rule for every body)", c))
    return "\n".join(lines) + "\n"


def cmd_choose(args) -> int:
    out_dir = Path(args.choose)
    js = out_dir / "envelope-rule.json"
    if args.render:
        res = decide_rule(json.loads(js.read_text()))
    else:
        work = Path(args.rule_models)
        done = {}
        if args.resume and js.exists():
            # a body's rows are kept only where it ran through what it runs now, on the same episodes
            before = json.loads(js.read_text())
            same = all(before.get(k) == v for k, v in (("scenarios", RULE_SCENARIOS), ("indices", list(RULE_INDICES)),
                                                        ("scenario_limit", args.limit), ("controller", args.controller)))
            keep = {b for b in args.bodies if same and (before.get("bodies") or {}).get(b) == rule_parts(b)}
            done = {n: {b: row for b, row in r["per_body"].items() if b in keep}
                    for n, r in before.get("rules", {}).items()}
        out_dir.mkdir(parents=True, exist_ok=True)
        save = lambda r: js.write_text(json.dumps(r, indent=1) + "\n")  # noqa: E731
        res = measure_rules(args.controller, work, tuple(args.bodies), args.limit, args.jobs,
                            progress=not args.no_progress, done=done, on_row=save)
        carried = sorted({b for rows in done.values() for b in rows})
        if carried:
            res["carried"] = {"bodies": carried, "measured_by": before.get("measured_by") or "an earlier run"}
    js.write_text(json.dumps(res, indent=1) + "\n")
    (out_dir / "envelope-rule.md").write_text(render_rule(res))
    shipped = ship_rule(res, args.out)
    print((out_dir / "envelope-rule.md").read_text())
    print(f"wrote {out_dir / 'envelope-rule.md'} and .json; {shipped}: rule {res['choice']['chosen']}")
    return 0


# ---- the report: the enveloped controller on the report episodes, beside controller-best -----
REPORT_SCENARIOS, REPORT_INDICES = "combined_report", (0, 1, 2, 3, 4)
REPORT_ROWS = (
    # label, robot, adapter, mapper, (results file, row) of controller-best on the same episodes,
    # (the same file, row) of the defined controller
    ("Pioneer", "pioneer", None, "modelled",
     ("docs/chapter5.json", "pioneer_learned"), ("docs/chapter5.json", "pioneer_defined")),
    ("Nao, geometric adapter, learned mapper (mapper-via-geometric)", "nao", "geometric", "models/mapper-via-geometric",
     ("docs/migrations/via-geometric/chapter5.json", "nao_learned_best"),
     ("docs/migrations/via-geometric/chapter5.json", "nao_defined_best")),
    ("Nao, geometric adapter, modelled mapper", "nao", "geometric", "modelled",
     ("docs/migrations/via-geometric/chapter5.json", "nao_learned_modelled_mapper"),
     ("docs/migrations/via-geometric/chapter5.json", "nao_defined_modelled_mapper")),
    ("Nao, adapter-memory, learned mapper (mapper-via-memory)", "nao", "models/adapter-memory", "models/mapper-via-memory",
     ("docs/migrations/via-memory/chapter5.json", "nao_learned_best"),
     ("docs/migrations/via-memory/chapter5.json", "nao_defined_best")),
    ("Nao, adapter-best, modelled mapper (the default stack)", "nao", "models/adapter-best", "modelled",
     ("docs/chapter5.json", "nao_learned_modelled_mapper"), ("docs/chapter5.json", "nao_defined_modelled_mapper")),
)
WITHIN = 0.05
"""issue 8's bar: the Nao within 5 points of the Pioneer on the same controller"""


def _earlier(ref: tuple, plan_ident: list) -> dict | None:
    f, key = ref
    try:
        d = json.loads(Path(f).read_text())
        r = d["table_5_4"][key]
        cfg = d.get("config", {})
    except (OSError, ValueError, KeyError):
        return None
    same = (cfg.get("report_scenarios") == REPORT_SCENARIOS and list(cfg.get("report_indices", [])) == list(REPORT_INDICES)
            and cfg.get("scenario_limit") is None and plan_ident == [REPORT_SCENARIOS, list(REPORT_INDICES), None])
    return {"file": f, "row": key, "controller": r["row"]["controller"], "mapper": r["row"]["mapper"],
            "successes": r["successes"], "episodes": r["episodes"], "rate": r["rate"], "ci95": r["ci95"],
            "kinds": r.get("kinds"), "same_episodes": same}


def report(model: str, out_dir: Path, limit: int | None = None, jobs: int = 2, progress: bool = True) -> Path:
    """The enveloped controller on REPORT_ROWS over combined_report; writes envelope.json and
    envelope.md (rendered from it) in out_dir."""
    from experiments.common.evaluate import Row, plan, row_summary, run_row
    tasks = plan(REPORT_SCENARIOS, REPORT_INDICES, limit)
    ident = [REPORT_SCENARIOS, list(REPORT_INDICES), limit]
    meta = json.loads(Path(model).with_suffix(".json").read_text())
    rows, t0 = [], time.monotonic()
    for label, robot, adapter, mapper, before, defined in REPORT_ROWS:
        row = Row(robot, model, adapter, mapper)
        eps = run_row(row, tasks, jobs, progress, f"{label[:40]}")
        rows.append({"label": label, "row": {"robot": robot, "controller": model, "adapter": adapter, "mapper": mapper},
                     **row_summary(eps), "controller_best": _earlier(before, ident), "defined": _earlier(defined, ident)})
    res = {"model": model, "envelope": meta.get("input_envelope"), "report_scenarios": REPORT_SCENARIOS,
           "report_indices": list(REPORT_INDICES), "scenario_limit": limit, "episodes_a_row": len(tasks),
           "rows": rows, "wall_s": round(time.monotonic() - t0, 1), "created": time.strftime("%Y-%m-%d %H:%M:%S")}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "envelope.json").write_text(json.dumps(res, indent=1) + "\n")
    md = out_dir / "envelope.md"
    md.write_text(render_report(res))
    return md


def _pct(r: dict | None) -> str:
    if r is None:
        return "-"
    return f"{100 * r['rate']:.1f} % [{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}]"


def render_report(res: dict) -> str:
    """envelope.md from envelope.json: every number and every verdict read from it."""
    from experiments.common.tables import render
    env = res.get("envelope") or {}
    on = env.get("measured_on") or {}
    pioneer = res["rows"][0]
    lines = [f"# {Path(res['model']).name}: the learned controller with its inputs held in its envelope", "",
             "<!-- generated by `robograft envelope --report` from envelope.json: edit the code, not this file -->", "",
             f"`{res['model']}` is `{env.get('source_model', '?')}` (the same weights) with "
             + ", ".join(f"`{f}` held in [{a:g}, {b:g}]" for f, (a, b) in (env.get("ranges") or {}).items())
             + f": the range its own robot ({on.get('robot', '?')}) fed it on {on.get('episodes', '?')} "
             f"`{on.get('scenarios', '?')}` episodes ({on.get('ticks', '?')} ticks). Every rate below is from "
             f"`{res['report_scenarios']}` episodes {res['report_indices']}"
             + (f" (first {res['scenario_limit']} scenarios only)" if res["scenario_limit"] else "")
             + f", {res['episodes_a_row']} a row, 95 % Wilson intervals; the controller-best and defined columns "
             "are the same episodes' rows of the results file named.", ""]
    cols = ["robot, adapter, mapper", "enveloped", "controller-best", "defined", "vs the Pioneer (enveloped)",
            "failures (enveloped)", "passed the ball right / left"]
    body = []
    for r in res["rows"]:
        gap = r["rate"] - pioneer["rate"]
        verdict = "-" if r is pioneer else (f"{100 * gap:+.1f} points: " + ("within 5" if abs(gap) <= WITHIN
                                                                                 else ("above" if gap > 0 else "below")))
        fails = ", ".join(f"{k} {v}" for k, v in sorted(r["kinds"].items()) if k != "success" and v) or "none"
        cb = r["controller_best"]
        body.append([r["label"], _pct(r), _pct(cb) + ("" if cb is None or cb["same_episodes"] else " (other episodes)"),
                     _pct(r["defined"]), verdict, fails, f"{r['passed_right']} / {r['passed_left']}"])
    lines += render(cols, body)
    lines += ["", "Sources of the other columns: " + "; ".join(
        sorted({f"`{r[c]['file']}`" for r in res["rows"] for c in ("controller_best", "defined") if r[c]})) + ".", ""]
    return "\n".join(lines)


def cmd_envelope(args) -> int:
    from services.learned import model_exists
    if args.choose:
        if not model_exists(args.controller):
            print(f"robograft envelope --choose: --controller must be a learned model (models/NAME with .pt and "
                  f".json), not {args.controller!r}", file=sys.stderr)
            return 2
        return cmd_choose(args)
    if args.report:
        if not model_exists(args.out):
            print(f"robograft envelope --report: no enveloped model {args.out!r} to report on (make it first: "
                  f"robograft envelope --out {args.out})", file=sys.stderr)
            return 2
        md = report(args.out, Path(args.report), args.report_limit, args.jobs, progress=not args.no_progress)
        print(md.read_text())
        print(f"wrote {md} and {md.with_suffix('.json')}")
        return 0
    if args.controller == "defined" or not model_exists(args.controller):
        print(f"robograft envelope: --controller must be a learned model (models/NAME with .pt and .json), "
              f"not {args.controller!r}", file=sys.stderr)
        return 2
    out = Path(args.out).with_suffix("") if Path(args.out).suffix in (".pt", ".json") else Path(args.out)
    if out.resolve() == Path(args.controller).with_suffix("").resolve():
        print(f"robograft envelope: --out {out} is the controller itself: write the enveloped copy under "
              "another name", file=sys.stderr)
        return 2
    if model_exists(str(out)) and not args.overwrite:
        # the shipped models/controller-best-env carries the rule `--choose` picked on validation;
        # a plain run (one field set, no choice) must not replace it unasked
        print(f"robograft envelope: {out} exists (its selected_on says how it was chosen); --out another name, "
              "or --overwrite to replace it", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    env = measure(args.controller, args.scenarios, args.indices, args.limit, args.fields, args.quantile,
                  progress=not args.no_progress)
    out = write(args.controller, args.out, env)
    m = env["measured_on"]
    print(f"{out}: {args.controller} with its inputs held in what the Pioneer fed it on {m['episodes']} "
          f"{m['scenarios']} episodes ({m['ticks']} ticks, {time.monotonic() - t0:.0f} s):")
    for f, (a, b) in env["ranges"].items():
        print(f"  {f:<18} [{a:g}, {b:g}]")
    return 0


def _quantile(s: str) -> float:
    try:
        q = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {s!r}") from None
    if not (math.isfinite(q) and 0.5 < q <= 1.0):
        raise argparse.ArgumentTypeError(f"a quantile in (0.5, 1] is needed, not {s!r}")
    return q


def add_parser(sub) -> None:
    from robograft.options import int_list, positive_int
    p = sub.add_parser("envelope", help="a learned controller whose inputs are held in the range its own robot fed it "
                                        "(measured on validation episodes)")
    p.add_argument("--controller", default="models/controller-best", help="the learned controller (models/NAME)")
    p.add_argument("--out", default="models/controller-best-env", help="the enveloped copy's stem")
    p.add_argument("--fields", choices=FIELD_SETS, default="time",
                   help="'time': bound the memory inputs (*.time) only; 'all': every input")
    p.add_argument("--quantile", type=_quantile, default=1.0, help="range from quantile 1-q to q (1.0: min to max)")
    p.add_argument("--scenarios", default="combined_val", help="the validation set the range is measured on")
    p.add_argument("--indices", type=int_list(), default="0,1,2", help="episode numbers of each scenario")
    p.add_argument("--limit", type=positive_int, default=None, help="the first N scenarios only (default: all)")
    p.add_argument("--report", default=None, metavar="DIR",
                   help="instead: run the enveloped model --out on the report episodes (combined_report) and write "
                        "DIR/envelope.json and .md (default: none)")
    p.add_argument("--report-limit", type=positive_int, default=None,
                   help="--report: the first N report scenarios only (default: all 40)")
    p.add_argument("--choose", default=None, metavar="DIR",
                   help="instead: carry --controller under every rule (RULES) through the target bodies' validation "
                        "episodes, ship the best as --out, and write DIR/envelope-rule.json and .md")
    p.add_argument("--bodies", type=lambda s: [b for b in s.split(",") if b], default=list(RULE_BODIES),
                   help="--choose: the target bodies, comma-separated (default: %(default)s)")
    p.add_argument("--rule-models", default="recordings/envelope-rules", help="--choose: where each rule's copy goes")
    p.add_argument("--resume", action="store_true", help="--choose: keep the rows DIR/envelope-rule.json has")
    p.add_argument("--render", action="store_true", help="--choose: choose and ship again from DIR's .json, no episodes")
    p.add_argument("--jobs", type=positive_int, default=2, help="--report, --choose: episode processes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out model")
    p.set_defaults(fn=cmd_envelope)
