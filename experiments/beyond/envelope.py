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


def write(controller: str, out: str | Path, envelope: dict) -> Path:
    """A copy of the model `controller` at `out` (.pt and .json) with `envelope` in its .json."""
    from services.learned import LearnedController, resolve_model
    src, out = resolve_model(controller), Path(out)
    if out.suffix in (".pt", ".json"):
        out = out.with_suffix("")
    if out.resolve() == src.resolve():
        raise ValueError(f"--out {out} is the controller itself: write the enveloped copy under another name")
    meta = json.loads(src.with_suffix(".json").read_text())
    meta["input_envelope"] = {**envelope, "source_model": str(controller),
                              "made": time.strftime("%Y-%m-%d %H:%M:%S")}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_js = out.with_suffix(".json.tmp")
    shutil.copyfile(src.with_suffix(".pt"), out.with_suffix(".pt"))
    tmp_js.write_text(json.dumps(meta, indent=1) + "\n")
    tmp_js.replace(out.with_suffix(".json"))
    LearnedController(out)  # it loads, and its envelope is valid
    return out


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
    p.add_argument("--jobs", type=positive_int, default=2, help="--report: episode processes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_envelope)
