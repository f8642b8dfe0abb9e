"""`robograft migrate --to B --via C`: a chained migration (thesis 4.5), scored beside the direct one.

Thesis 4.5: "should another robot appear, and a Pioneer would not be available to provide the
benchmark sensory input, another approximation would be to map the new robot's sensory input onto
the Nao's sensory input and then use the already existing adapter", the errors that leaves being
corrected, if at all, by the mapping of the controller's output onto the new robot's API.

The chain onto B through C, in-process (robograft.pipeline's `via`):

    B's observation -> ViaAdapter (B -> C's format) -> C's adapter -> the Pioneer's controller
      -> C's mapper -> ViaMapper (C's command -> B's) -> B's API

The two outer links are hand-modelled from the two bodies' declarations
(services.adapter.ViaAdapter, services.action_mapper.ViaMapper): a link learned from B's data
would need a calibration of B against C, and calibration is the Nao's head sweep only. C's links
are C's own: the modelled pair (geometric adapter, modelled mapper) and the pair validation chose
for C with that controller (`robograft defaults --to C`, models/<C>/defaults.json), so no choice
is made on the report starts.

Rows, per controller, on report starts and seeds no choice used (the fair score's own):
  * the source, and the source with B's footprint (the bar: what the body alone changes);
  * direct onto B, modelled parts (geometric adapter, speed-matched mapper);
  * direct onto B, its learned mapper, where `migrate --to B` shipped one (models/<B>/mapper-best);
  * chained through C, C's modelled parts;
  * chained through C, C's validated parts;
each with its Wilson interval, failure kinds and retention against the footprint-matched source.
The page (docs/migrations/<B>-via-<C>.md) is rendered from its .json.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

from experiments.common.evaluate import (OUTCOME_HEADER, ChainRow, Row, copies_said, outcome_row, plan,
                                        retention, row_summary, run_row)

CONTROLLERS = ("defined", "models/controller-best-env")
MATCHED = "source, target's footprint"


def chain_bodies(target: str, via: str):
    """(B, C) for a chain onto `target` through `via`; a ValueError naming what does not fit."""
    from sim.bodies import SOURCE, load_body
    b, c = load_body(target), load_body(via)
    if c.name == b.name:
        raise ValueError(f"--via {via}: the chain goes through a third body, not the target ({b.name}) itself")
    if c.name == SOURCE:
        raise ValueError(f"--via {via}: the {SOURCE} is where the controllers come from; a chain goes through "
                         "another body")
    for role, body in (("--to", b), ("--via", c)):
        if body.cmd_format != "nao":
            raise ValueError(f"{role} {body.name}: a chain's mapper links map normalised forward/strafe/turn "
                             f"commands; the {body.name}'s are {', '.join(body.command_fields)}")
    return b, c


def rows_for(target: str, via: str, controller: str, models: Path = Path("models")) -> list[tuple[str, Row]]:
    from robograft.bodystack import body_defaults
    from sim.bodies import SOURCE, load_body
    b, c = load_body(target), load_body(via)
    out = [("source", Row(SOURCE, controller)),
           (MATCHED, Row(SOURCE, controller, footprint_of=target)),
           ("direct, modelled parts", Row(target, controller, adapter="geometric", mapper="modelled"))]
    best = models / b.name / "mapper-best"
    if best.with_suffix(".json").exists():
        out.append(("direct, learned mapper", Row(target, controller, adapter="geometric", mapper=str(best))))
    out.append(("chained, modelled parts", ChainRow(target, controller, adapter="geometric", mapper="modelled",
                                                    via=via)))
    chosen = body_defaults(c.name, controller, models)
    if chosen is not None and (chosen["adapter"], chosen["mapper"]) != ("geometric", "modelled"):
        out.append(("chained, validated parts", ChainRow(target, controller, adapter=chosen["adapter"],
                                                         mapper=chosen["mapper"], via=via)))
    return out


def missing_rows(target: str, models: Path = Path("models")) -> list[str]:
    """The rows rows_for leaves out for want of a model, with why."""
    from sim.bodies import load_body
    b = load_body(target)
    best = models / b.name / "mapper-best"
    if best.with_suffix(".json").exists():
        return []
    return [f"direct, learned mapper: there is no {best} (`robograft migrate --to {b.name}` ships one only when it "
            "beats the modelled mapper on validation)"]


def measure(target: str, via: str, scenarios: str, indices, jobs: int, limit: int | None = None,
            controllers=CONTROLLERS, progress: bool = True, on_row=None) -> dict:
    """Every row of every controller (that exists) on the same report episodes; `on_row(results)`
    after each row, so that an interrupted run leaves what it measured."""
    chain_bodies(target, via)
    tasks = plan(scenarios, indices, limit)
    t0 = time.monotonic()
    res = {"target": target, "via": via, "scenarios": scenarios, "indices": list(indices), "scenario_limit": limit,
           "episodes_a_row": len(tasks), "controllers": {}}
    for controller in controllers:
        if controller != "defined" and not Path(f"{controller}.json").exists():
            res.setdefault("skipped", []).append(f"{controller}: no such model")
            continue
        rows, eps = {}, {}
        res["controllers"][controller] = rows
        if controller == controllers[0]:
            res.setdefault("skipped", []).extend(missing_rows(target))
        for name, row in rows_for(target, via, controller):
            eps[name] = run_row(row, tasks, jobs=jobs, progress=progress,
                                desc=f"{controller.rsplit('/', 1)[-1]}: {name}")
            rows[name] = {"label": row.label(), "spec": asdict(row), **row_summary(eps[name])}
            if name != "source" and name != MATCHED and MATCHED in eps:
                rows[name]["retention"] = retention(eps[MATCHED], eps[name])
            print(f"chain: {controller.rsplit('/', 1)[-1]}: {name:<26} {rows[name]['successes']:>4}/"
                  f"{rows[name]['episodes']} ({100 * rows[name]['rate']:.1f} %)", file=sys.stderr)
            res["wall_s"] = round(time.monotonic() - t0, 1)
            if on_row is not None:
                on_row(res)
    return res


def compare(rows: dict) -> list[str]:
    """Sentences computed from one controller's rows: each chained row against each direct one."""
    out = []
    direct = [(n, r) for n, r in rows.items() if n.startswith("direct")]
    for n, r in rows.items():
        if not n.startswith("chained"):
            continue
        for dn, d in direct:
            gap = 100 * (r["rate"] - d["rate"])
            apart = r["ci95"][0] > d["ci95"][1] or d["ci95"][0] > r["ci95"][1]
            out.append(f"{n}: {abs(gap):.1f} points {'above' if gap > 0 else 'below' if gap < 0 else 'level with'} "
                       f"{dn} ({'the 95 % intervals separate' if apart else 'the 95 % intervals overlap'}).")
    return out


def _flags(res: dict) -> str:
    """The controllers and the episodes of a run as migrate's flags, for the page's first line."""
    ctl = list(res["controllers"])
    flags = f" --controller {ctl[0]}" + "".join(f" --also {c}" for c in ctl[1:]) if ctl else ""
    n = len(res["indices"])
    return flags + (f" --episodes-per-start {n}" if n != 5 else "") + (" --quick" if res.get("scenario_limit") else "")


def write_doc(res: dict, path: Path) -> None:
    b, c = Path(res["target"]).stem, Path(res["via"]).stem
    lines = [f"# A chained migration: Pioneer -> {c} -> {b}, beside Pioneer -> {b}\n",
             f"Generated by `robograft migrate --to {res['target']} --via {res['via']}{_flags(res)}` from "
             f"`{path.with_suffix('.json').name}` (experiments/ch5/chain.py says what each link is): "
             f"`{res['scenarios']}`, episodes {res['indices']} of "
             + (f"the first {res['scenario_limit']} starts" if res.get("scenario_limit") else "each start")
             + f" ({res['episodes_a_row']} a row), in-process. No choice of any model used these episodes; "
             f"the {c}'s validated parts were chosen on `combined_val` by `robograft defaults --to {c}`.\n",
             f"Chained: the {b}'s observation mapped into the {c}'s (ViaAdapter: each object as the {c}'s camera "
             f"would see it, its head turned to it), the {c}'s adapter and mapper, then the {c}'s command at the "
             f"same speeds on the {b} (ViaMapper). Direct: the {b}'s own geometric adapter and mapper.\n",
             "Retention: of the episodes where the Pioneer with the target's footprint succeeds, the share where "
             "the row succeeds too.\n"]
    for controller, rows in res["controllers"].items():
        lines += [f"\n## Controller `{controller}`\n", *OUTCOME_HEADER]
        for name, r in rows.items():
            lines.append(outcome_row(f"{name}: {r['label']}{copies_said(r['spec'])}", r))
        said = compare(rows)
        if said:
            lines += [""] + [f"- {s}" for s in said]
    if res.get("skipped"):
        lines.append("\nNot measured: " + "; ".join(res["skipped"]) + ".")
    if "wall_s" in res:
        lines.append(f"\nMeasured in {res['wall_s'] / 60:.1f} min.")
    path.write_text("\n".join(lines) + "\n")


def run(target: str, via: str, out_dir: Path, scenarios: str = "combined_report", indices=(0, 1, 2, 3, 4),
        jobs: int = 2, limit: int | None = None, controllers=CONTROLLERS, progress: bool = True) -> dict:
    """Measure and write docs <out_dir>/<B>-via-<C>.md and .json (both after every row)."""
    b, c = chain_bodies(target, via)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = out_dir / f"{b.name}-via-{c.name}"

    def save(res):
        stem.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
        write_doc(res, stem.with_suffix(".md"))
    res = measure(target, via, scenarios, indices, jobs, limit, controllers, progress, on_row=save)
    save(res)
    res["page"] = str(stem.with_suffix(".md"))
    return res
