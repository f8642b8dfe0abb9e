"""`robograft reproduce`: every procedure that docs/reproduction.md is made from, in order, with
a progress display and the total time; then docs/reproduction.md itself.

  1. lfd        chapter 3: demonstrations, tables 3.1-3.4, figure 3.8   (docs/chapter3.md/.json)
  2. adapt      chapter 4: adapters, tables 4.1-4.3, figure 4.3          (docs/chapter4.md/.json)
  3. select     controller-best and adapter-best chosen on combined_val, their rows on
                combined_report                                            (docs/selection.json)
  4. migrate    chapter 5: exploration, mappers, tables 5.1-5.4, figures 5.2-5.4 (docs/chapter5.json);
                its table 5.4 measures the Nao's rows of chapter 4's migration table too
  5. patch-docs table 3.4 and chapter 4's migration rows from selection.json (+ chapter5.json)
  6. figures    figures 3.3, 3.4, 4.2 and the ESN's annealing search     (docs/figures.json)
  7. report     docs/reproduction.md from the files above (`--report-only` does only this)

`--quick` runs every stage at its quick budget with everything under one root (recordings/quick/,
or --scratch): docs/, models/ and each stage's caches (lfd/, calibration/, select/, migrate/);
the shipped docs/ and models/ are not touched, and migrate carries the controller-best and
adapter-best this run made. The quick budgets: `lfd --quick`, `adapt --quick` (its modern net
capped at 60 epochs and its migration table on 3 starts since 2026-12), `select --smoke`,
`migrate --quick`, figures on a 41 x 41 grid with QUICK_ANNEAL annealing epochs. About 2-3
minutes on 2 shared cores (docs/benchmarks.md, section 7). The test suite runs it once
(tests/conftest.py, `reproduce_quick`: tests/test_lfd.py, test_migrate.py and
test_reproduction.py assert on its outputs; `pytest -m 'not reproduce'` leaves it out).
`--smoke` runs the in-process stages (select, figures, report) on a minimal budget into a
scratch directory, from the shipped models (seconds).

docs/reproduction.md is generated only from the results files, so it cannot drift from them;
tests/test_reproduction.py regenerates it and compares.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path

from experiments.common.tables import cell, render, table
from robograft.cli import VIA_WIDE_RESULTS

THESIS = {
    "3.1": "FFNN-10h 0.0033 (smallest; FFNNs 0.0033-0.0037, RNN-5/10h 0.023/0.045, mESN-100h 0.042)",
    "3.2": "defined 18.1 s; quickest mFFNN-10h 17.5 s; nets 17.5-23.3 s",
    "3.3": "FFNN-10h 0.0114 (smallest; 5h 0.0128, 20h 0.064)",
    "3.4": "defined 81 %, learned 87 % (30 runs each)",
    "4.1": "red FFNN-5h 0.0074; green FFNN-10h 0.0077",
    "4.2": "learned controller on the Pioneer 0.0017 ± 0.0038; Nao, correct converter, original controller "
           "0.0449 ± 0.1439",
    "4.3": "learned controller on the Pioneer 0.0722 ± 0.1142; Nao, correct converter, original controller "
           "0.0478 ± 0.0916",
    "5.1": "FFNN-20h 0.000394 (smallest of 5-200h, 0.000394-0.000452)",
    "5.2": "FFNN-7h 0.1404 (2-7h 0.1404-0.1417)",
    "5.3": "FFNN-5h 0.2600 (2-7h 0.2600-0.2615)",
    "5.4": "Pioneer defined 81 %, learned 87 % (30 runs); Nao learned 78 % (23 runs)",
    "fig 3.3": "approach movement and turning force over x and size (defined)",
    "fig 3.4": "avoid turning force over x and size; turn reverses at the middle line",
    "fig 3.8": "training / testing MSE per epoch; ESN (3.8e) hard to optimise",
    "fig 4.2": "both robots' views of both objects: different colours, lens distortion",
    "fig 4.3": "error where nothing is seen 0.0087; minimum where seen 0.00029",
    "fig 5.2": "model-predicted target size does not grow moving forward",
    "fig 5.3": "Euclidean nearest-pair distance: mean 8.849e-4, sd 0.026",
    "fig 5.4": "product matching: pairs above the mean kept (4,473 pairs)",
}

VIA_WIDE = VIA_WIDE_RESULTS.relative_to("docs").as_posix()
"""the migration through adapter-wide (docs/migrations.md), below docs/: table 5.4's row beyond the thesis's set-up"""
SOURCES = ("chapter3.json", "chapter4.json", "chapter5.json", "selection.json", "figures.json")
"""the results files the page is made from (and docs/chapter3-extra.json when there is one)"""


def _num(s: str) -> float:
    m = re.search(r"-?\d+(\.\d+)?(e-?\d+)?", s)
    if not m:
        raise ValueError(f"no number in {s!r}")
    return float(m.group(0))


def _rate(s: dict) -> str:
    return f"{100 * s['rate']:.0f} % [{100 * s['ci95'][0]:.0f}, {100 * s['ci95'][1]:.0f}] (n = {s['episodes']})"


def _best(t: dict, col: str, rows=None, tie: str | None = None) -> tuple[str, str]:
    """The row with the lowest number in `col` (ties, as rounded: the lowest in `tie`)."""
    j = t["columns"].index(col)
    rs = [r for r in t["rows"] if (rows is None or r[0] in rows) and r[j] not in ("", "-")]
    k = t["columns"].index(tie) if tie else j
    r = min(rs, key=lambda r: (_num(r[j]), _num(r[k])))
    return r[0], r[j]


def _mesn_vs_esn(ex: dict) -> str:
    pairs = [(ex[f"esn-{n}"], ex[f"mesn-{n}"]) for n in (50, 100, 200) if f"esn-{n}" in ex and f"mesn-{n}" in ex]
    if not pairs:
        return ""
    return ("; with a reservoir per output (seed 0): " + ", ".join(
        f"{m['label']} {m['test_mse']:.4f} against {e['label']} {e['test_mse']:.4f}" for e, m in pairs))


def _thesis_volume(docs: Path, ratio: float) -> tuple[str, str]:
    """Table 3.1 at the thesis's volume (docs/chapter3-extra.json, `robograft lfd --thesis-volume`):
    the 'ours' clause and the 'why' clause (`ratio`: the thesis's lowest MSE over chapter 3's), or
    two empty strings."""
    from experiments.beyond.volume import from_extra
    R = from_extra(docs)
    if not R:
        return "", ""
    d, c, nets = R["datasets"]["volume"], R["datasets"]["control"], R["nets"]
    th = [a for a in nets if nets[a]["thesis"] is not None]
    best = min(th, key=lambda a: nets[a]["volume"]["test_mse"])
    b = nets[best]["volume"]
    rec = [nets[a]["volume"]["test_mse"] for a in nets if a.startswith(("rnn", "esn", "mesn"))]
    ff = sorted({len(n["volume"]["per_seed"]) for a, n in nets.items() if not a.startswith(("rnn", "esn", "mesn"))})
    rs = sorted({len(n["volume"]["per_seed"]) for a, n in nets.items() if a.startswith(("rnn", "esn", "mesn"))})
    ours = (f"; at the thesis's volume ({d['runs_per_position']} runs a position, {d['pairs']:,} pairs; "
            f"chapter3-extra.json, {'/'.join(map(str, ff))} seeds, recurrent {'/'.join(map(str, rs))}): "
            f"{nets[best]['label']} {b['test_mse']:.4f}"
            + (f" ± {b['sd']:.4f}" if b["sd"] is not None else "") + f", recurrent {min(rec):.4f}-{max(rec):.4f}")
    thesis_best = min(nets[a]["thesis"] for a in th)
    r_vol = thesis_best / b["test_mse"]
    same = nets[best]["control"]["test_mse"]
    k = d["pairs"] / c["pairs"]
    why = (f"; {'not for want of pairs: ' if r_vol > ratio else ''}with {k:.1f}x the pairs (the thesis's "
           f"volume) {r_vol:.1f}x smaller ({nets[best]['label']} {same:.4f} on the 5 runs, {b['test_mse']:.4f} "
           "at the thesis's volume, the same code)")
    return ours, why


def rows_from(docs: Path) -> list[list[str]]:
    """The reproduction table's rows: item, thesis, ours (with its interval), where / why they differ, source."""
    docs = Path(docs)
    load = lambda name: json.loads((docs / name).read_text())  # noqa: E731
    c3, c4, c5 = load("chapter3.json")["tables"], load("chapter4.json")["tables"], load("chapter5.json")
    sel, figs = load("selection.json"), load("figures.json")
    out = []
    # ---- chapter 3
    t = table(c3, "Table 3.1")
    thesis_rows = [r[0] for r in t["rows"] if r[t["columns"].index("thesis")] != "-"]
    net, v = _best(t, "test MSE (mean ± sd over seeds)", thesis_rows, tie="min")
    ratio = _num(THESIS["3.1"].split()[1]) / _num(v)
    rnn = [r for r in t["rows"] if r[0].startswith(("RNN", "ESN", "mESN"))]
    ex = json.loads((docs / "chapter3-extra.json").read_text())["nets"] if (docs / "chapter3-extra.json").exists() else {}
    extra = ("; beyond the run (chapter3-extra.json, seed 0): " + ", ".join(
        f"{v['label']} {v['test_mse']:.4f} ({v['reached_band']}/{v['runs']} reach the band)" for v in ex.values())
        if ex else "")
    vol, vol_why = _thesis_volume(docs, ratio)
    out.append(["Table 3.1", THESIS["3.1"], f"{net} {v} (sd over seeds); recurrent "
                f"{min(_num(r[1]) for r in rnn):.4f}-{max(_num(r[1]) for r in rnn):.4f}" + vol + extra,
                f"errors {ratio:.1f}x smaller (probably the steady simulated blob: less sensor noise){vol_why}; in chapter 3's "
                "run the ESN's annealing kept its first reservoir and the mESN's parts started from the ESN's, so "
                "mESN = ESN" + _mesn_vs_esn(ex) + "; the thesis's mRNNs never reached the target, " + (
                    "ours reach the band from " + ", ".join(f"{v['label']} {v['reached_band']} of {v['runs']}"
                                                            for k, v in ex.items() if k.startswith("mrnn"))
                    + " positions" if any(k.startswith("mrnn") for k in ex) else "ours were not run"),
                "chapter3.json" + (", chapter3-extra.json" if ex else "")])
    t = table(c3, "Table 3.2")
    d_avg = cell(t, "defined", "average").split()[0]
    j = t["columns"].index("average")
    avgs = {r[0]: _num(r[j]) for r in t["rows"] if r[j] not in ("", "-")}
    never = [r[0] for r in t["rows"] if r[j] in ("", "-")]  # no successful run: no time
    quick = min((k for k in avgs if k != "defined"), key=avgs.get)
    ours = (f"defined {d_avg} s; quickest {quick} {avgs[quick]:.1f} s; nets "
            f"{min(avgs.values()):.1f}-{max(avgs.values()):.1f} s (ok: {cell(t, 'defined', 'ok')} defined)"
            + (f"; no successful run: {', '.join(never)}" if never else ""))
    why = ("about 4x faster for every controller: no robot start-up, episodes end 1 s after the stop; the table "
           "cannot tell the nets apart")
    src = "chapter3.json"
    if any(k.startswith("Table 3.2b") for k in c3):
        # the watch after the judgement (issue 10): the defined row's steps between the grid's rows, ours
        # against the thesis's (in brackets), and how the nets' runs ended
        pos = [c for c in t["columns"] if c.startswith("a-")]
        ours_th = [(_num(c.split()[0]), _num(c.split("(")[1])) for c in (cell(t, "defined", p) for p in pos)]
        step = [(sum(x[k] for x in ours_th[:3]) - sum(x[k] for x in ours_th[6:])) / 6 for k in (0, 1)]
        w = table(c3, "Table 3.2b")
        s2 = next(v for k, v in c3.items() if k.startswith("Table 3.2b") and "successes" in v["columns"])
        jr = s2["columns"].index("at rest in band / at rest out of it / moving at the end / crashed")
        rest = {r[0]: (int(r[jr].split(" / ")[0]), _num(r[1].split("/")[0])) for r in s2["rows"]}
        nets = {k: v for k, v in rest.items() if k != "defined"}
        full = [_num(r[w["columns"].index("average")].split()[0]) for r in w["rows"]
                if r[0] != "defined" and r[w["columns"].index("average")].split()[0] != "-"]
        ours += (f"; watched on until the robot no longer moves (table 3.2b, seed 0): defined "
                 f"{cell(w, 'defined', 'average').split()[0]} s, nets {min(full):.1f}-{max(full):.1f} s over the runs "
                 f"at rest in the band; at rest in the band at the end: "
                 f"{sum(1 for a, n in nets.values() if a == n)} of {len(nets)} nets in every run, "
                 f"{sum(1 for a, n in nets.values() if a == 0)} in none")
        every, none = sum(1 for a, n in nets.values() if a == n), sum(1 for a, n in nets.values() if a == 0)
        why = (f"ours about {_num(THESIS['3.2'].split()[1]) / _num(d_avg):.0f}x faster: the thesis's robot took "
               f"{step[1]:.1f} s per 35-cm row of the grid, ours {step[0]:.1f} s ({step[1] / step[0]:.1f}x slower "
               "over the same ground, at the same nominal 0.3 m/s), and ours has no start-up; "
               + ("how the watch after the judgement ends tells the nets apart (some at rest in every run, some in "
                  "none: nets that creep on after the judge's 'stopped', 2 cm/s)" if every and none else
                  "the watch after the judgement does not separate the nets either"))
    out.append(["Table 3.2", THESIS["3.2"], ours, why, src])
    t = table(c3, "Table 3.3")
    net, v = _best(t, "test MSE (mean ± sd)", tie="min")
    out.append(["Table 3.3", THESIS["3.3"], f"{net} {v} (sd over seeds)",
                "the defined avoid turn here spans ±4 and flips at the centre: MSEs not on the thesis's scale "
                "(compare the relative error column of chapter 3)", "chapter3.json"])
    rep = sel["report"]
    d, b = rep.get("pioneer | defined"), rep.get("pioneer | controller-best")
    ours = "; ".join(f"{k} {_rate(s)}" for k, s in (("defined", d), ("learned (controller-best)", b)) if s)
    ch = sel["chosen"].get("controller-best", {})
    out.append(["Table 3.4", THESIS["3.4"], ours or "not measured",
                f"controller-best ({ch.get('from', '?')}) chosen on {sel['config']['val_scenarios']} only; rates on "
                f"{sel['config']['report_scenarios']}; defined lower than the thesis's: its failures are crashes into "
                "the ball (the remembered avoid turn of a sliver at the image edge is next to nothing); "
                + ("learned and defined intervals overlap, as the thesis's 30 runs did" if d and b and
                   d["ci95"][1] >= b["ci95"][0] and b["ci95"][1] >= d["ci95"][0] else
                   "learned and defined intervals do not overlap"), "selection.json"])
    # ---- chapter 4
    t = table(c4, "Table 4.1")
    sizes = ("FFNN-5h", "FFNN-7h", "FFNN-10h")
    bt = _best(t, "target (red notebook)", sizes)
    bo = _best(t, "obstacle (green ball)", sizes)
    ad = sel["chosen"].get("adapter-best", {})
    choices = load("chapter4-choices.json") if (docs / "chapter4-choices.json").exists() else None
    if choices:  # `robograft ch4-choices`: the same nets over training seeds
        over = {obj: min(((k, v) for k, v in choices["table41"][obj].items() if k in sizes), key=lambda kv: kv[1]["mean"])
                for obj in ("target", "obstacle")}
        seeds_txt = "; ".join(f"{'red' if obj == 'target' else 'green'} {k} {v['mean']:.4f} ± {v['sd']:.4f}"
                              for obj, (k, v) in over.items())
        ours41 = (f"red {bt[0]} {bt[1]}; green {bo[0]} {bo[1]} (shipped, seed 0); over seeds "
                  f"{', '.join(str(x) for x in choices['seeds'])}: {seeds_txt} (mean ± sd)")
    else:
        ours41 = f"red {bt[0]} {bt[1]}; green {bo[0]} {bo[1]} (one seed: no interval)"
    out.append(["Table 4.1", THESIS["4.1"], ours41,
                f"the epoch is chosen on the test positions, as the thesis did (optimistic); adapter-best re-chosen "
                f"in closed loop on validation starts: {ad.get('from', '?')}"
                + (" (the same nets)" if ad.get("same_weights_as_before") else ""), "chapter4.json, selection.json" + (", chapter4-choices.json" if choices else "")])
    for key, name in (("4.2", "Table 4.2"), ("4.3", "Table 4.3")):
        t = table(c4, name)
        lp = "Learned controller on Pioneer"
        na = "Nao, correct adapter, original (defined) controller"
        col = "13 positions (as the thesis)"
        why = ("the learned controller (approach-mffnn-5, seed 0 without time) is asked about positions its "
               "demonstrations never showed (x beyond ±0.05, position 13 unseen); issue 10 item 3 open"
               if key == "4.2" else
               "the avoid turn spans ±4 (clipped to [-1, 1] here); the Nao's sweep first looks up, so the ball on "
               "the floor is unseen at the start of each position")
        ours = (f"learned on Pioneer {cell(t, lp, col)} ± {cell(t, lp, 'STD')}; Nao, correct adapter, defined "
                f"{cell(t, na, col)} ± {cell(t, na, 'STD')} (± sd over observations)")
        src = "chapter4.json"
        if choices:  # the chapter's own learned controllers (approach-best mFFNN-10h, avoid-best)
            beh = "approach" if key == "4.2" else "avoid"
            ct = choices["shipped"]["tables"][beh]["train13"]
            lc = choices["shipped"]["controllers"][beh].rsplit("/", 1)[-1]
            ours += (f"; with {lc}, the chapter's learned controller: on Pioneer {ct['learned on Pioneer']['error']:.4f}"
                     f", Nao correct adapter, learned {ct['correct, learned']['error']:.4f}")
            if key == "4.2":
                why = ("the first learned controller (approach-mffnn-5, seed 0 without time) was asked about positions "
                       "its demonstrations never showed (x beyond ±0.05, position 13 unseen); approach-best does better "
                       "on the Pioneer but stays far from the thesis's 0.0017 for the same reason: the approach "
                       "demonstrations start facing the target, and 13 positions ask it to extrapolate")
            src += ", chapter4-choices.json"
        out.append([name, THESIS[key], ours, why, src])
    # ---- chapter 5
    m = c5["mappers"]
    fm = m["forward_model"]["sizes"]
    k = min(fm, key=lambda s: fm[s]["test_raw"])
    out.append(["Table 5.1", THESIS["5.1"], f"FFNN-{k}h {fm[k]['test_raw']:.6f} ({min(v['test_raw'] for v in fm.values()):.6f}"
                f"-{max(v['test_raw'] for v in fm.values()):.6f})",
                "same order as the thesis; the model predicts badly in closed loop all the same (figure 5.2)",
                "chapter5.json"])
    for key, meth in (("5.2", "euclid"), ("5.3", "product")):
        sz = m[meth]["sizes"]
        k = min(sz, key=lambda s: sz[s]["test_raw"])
        out.append([f"Table {key}", THESIS[key], f"FFNN-{k}h {sz[k]['test_raw']:.4f} "
                    f"({min(v['test_raw'] for v in sz.values()):.4f}-{max(v['test_raw'] for v in sz.values()):.4f})",
                    f"{sz[k]['test_raw'] / _num(THESIS[key].split()[1]):.1f}x the "
                    "thesis's error (why was not analysed); as there, the sizes hardly differ, and in closed loop this "
                    "mapper moved the Nao to no success (table 5.4)", "chapter5.json"])
    t5 = c5["table_5_4"]
    nb = t5.get("nao_learned_best")
    nm = t5.get("nao_learned_modelled_mapper")
    ours = (f"Pioneer defined {_rate(t5['pioneer_defined'])}; learned {_rate(t5['pioneer_learned'])}; Nao learned, "
            f"learned mapper {_rate(nb)}; Nao learned, modelled mapper {_rate(nm)}")
    why = (("a learned mapper" if c5["best"].get("ships", True) else "no learned mapper") +
           " carried the controllers at least as well as the modelled one on validation; "
           f"{nb['episodes'] if nb else '-'} episodes a row on {c5['config']['report_scenarios']}")
    src = "chapter5.json"
    wide = docs / VIA_WIDE
    if wide.exists():  # the migration beyond the thesis's set-up (docs/migrations.md), when it was run
        w5 = json.loads(wide.read_text())
        wt, wb = w5["table_5_4"], w5["best"]
        lb, db = wt.get("nao_learned_best"), wt.get("nao_defined_best")
        ours += (f"; through `{Path(w5['adapter']['adapter']).name}` and the learned mapper validation chose there "
                 f"(`{Path(wb['model']).name}`): Nao learned {_rate(lb)}, Nao defined {_rate(db)}")
        why += (f"; through `{Path(w5['adapter']['adapter']).name}` the learned mapper "
                + ("was chosen over" if wb.get("ships") else "lost to") + " the modelled one on validation "
                f"({100 * w5['per_method'][wb['method']]['mean_rate']:.0f} % against {100 * wb['modelled_val']:.0f} %)")
        src += f", {VIA_WIDE}"
    out.append(["Table 5.4", THESIS["5.4"], ours, why, src])
    # ---- figures
    f3, f4 = figs["3.3"], figs["3.4"]
    out.append(["Figure 3.3", THESIS["fig 3.3"], f"[figure](figures/{f3['png']}): defined vs {f3['model']}, mean "
                f"|difference| where demonstrated: forward {f3['mean_abs_diff_demonstrated']['forward']:.3f}, turn "
                f"{f3['mean_abs_diff_demonstrated']['turn']:.3f}",
                f"the approach demonstrations start facing the target: x only {f3['demonstrated']['x'][0]:+.2f}.."
                f"{f3['demonstrated']['x'][1]:+.2f}; outside it the net extrapolates (max |diff| turn "
                f"{f3['max_abs_diff']['turn']:.2f})", "figures.json"])
    out.append(["Figure 3.4", THESIS["fig 3.4"], f"[figure](figures/{f4['png']}): defined vs {f4['model']}, mean "
                f"|difference| of the turn {f4['mean_abs_diff']['turn']:.2f} (defined spans "
                f"{f4['turn_range_defined'][0]:+.1f}..{f4['turn_range_defined'][1]:+.1f})",
                "the ball covers at most ~1 % of the image here (size axis 0-0.012); the net smooths the sign flip "
                "at the centre, as the thesis's did", "figures.json"])
    ap = sorted(p for p in (docs / "figures").glob("ch3-approach-*.png"))
    an = figs.get("anneal")
    ours = f"{len(ap)} curves (docs/figures/ch3-approach-*.png)"
    why = "ESN-100h kept epoch 0 in every seed: the annealing never improved the test error"
    if an:
        ours += (f"; the ESN-{an['hidden']}h search [shown](figures/{an['png']}): {an['accepted']} of {an['epochs']} "
                 f"moves accepted ({an['accepted_worse']} of them worse), train MSE {an['train_start']:.4f} -> "
                 f"{an['train_end']:.4f}, test {an['test_start']:.4f} -> {an['test_end']:.4f}, kept epoch "
                 f"{an['kept_epoch']}")
        n = an["hidden"]
        why = (f"ESN-{n}h: a first move adds noise of sd 0.9 to every one of the {n}x{n} reservoir weights, whose "
               f"spectral radius is 0.9 (the noise alone has about {0.9 * n ** 0.5:.0f}): each early move is a new, "
               "saturated reservoir")
        if an["train_end"] > an["train_start"]:
            why += (f"; {an['accepted_worse']} accepted at random (p = 0.1 x 0.99^t) raised the training error, and "
                    "the later, smaller moves did not bring it back")
        why += ("; " + ("no accepted move had a lower test error than the starting reservoir, so epoch 0 is kept"
                        if an["kept_epoch"] == 0 else f"epoch {an['kept_epoch']} is kept"))
    out.append(["Figure 3.8", THESIS["fig 3.8"], ours, why, "chapter3.json, figures.json"])
    f42 = figs["4.2"]
    out.append(["Figure 4.2", THESIS["fig 4.2"], f"[figure](figures/{f42['png']}): " + "; ".join(f42["views"]),
                "rendered by the simulator's cameras (sim/camera.py): the colour response and distortion are "
                "modelled, not the thesis's webcams", "figures.json"])
    t = table(c4, "Figure 4.3")
    p = t["rows"][0]
    out.append(["Figure 4.3", THESIS["fig 4.3"], f"not seen (median) {cell(t, p[0], 'median where not seen')}; min "
                f"where seen {cell(t, p[0], 'min where seen')}",
                "same shape (the unseen region one to two orders of magnitude worse than the seen one)",
                "chapter4.json"])
    ch = str(m["forward_model"]["chosen"])
    f52 = m["figure_5_2"][ch]
    out.append(["Figure 5.2", THESIS["fig 5.2"], f"FFNN-{ch}h, from size {f52['forward'][0]:.2f}: "
                f"{f52['forward'][-1]:.3f} after {len(f52['forward']) - 1} steps forward, {f52['backward'][-1]:.3f} "
                "backward", "the same failure: the predicted size shrinks both ways", "chapter5.json"])
    e, pr = m["euclid"], m["product"]
    out.append(["Figure 5.3", THESIS["fig 5.3"], f"mean {e['match']['mean']:.4f}, sd {e['match']['sd']:.4f}; "
                f"{e['kept']} of {e['of']} kept", f"a mean {e['match']['mean'] / 8.849e-4:.0f}x the thesis's (the reason "
                "was not analysed)", "chapter5.json"])
    out.append(["Figure 5.4", THESIS["fig 5.4"], f"mean {pr['match']['mean']:.4f}, sd {pr['match']['sd']:.4f}; "
                f"{pr['kept']} of {pr['of']} kept", "fewer pairs kept than the thesis's 4,473 of a like total (its "
                "5,770 Nao pairs): the products are skewed (sd > mean)", "chapter5.json"])
    return out


def build(docs: Path) -> str:
    docs = Path(docs)
    L = ["# Reproduction: every thesis table and figure beside ours", "",
         "Generated by `robograft reproduce --report-only` from the results files beside it "
         f"({', '.join(f'`{s}`' for s in SOURCES)}): every number below is read from them, and "
         "tests/test_reproduction.py regenerates this page and compares. Success rates carry 95 % Wilson intervals "
         "and come from seeds no choice was made on (`combined_report`; the choices were made on "
         "`combined_val`, see the models' `selected_on`). MSEs carry the standard deviation over seeds where there "
         "were seeds.", ""]
    L += render(["thesis", "thesis's headline", "ours", "where and why they differ", "from"], rows_from(docs))
    return "\n".join(L) + "\n"


def write(docs: Path) -> Path:
    """docs/reproduction.md, and section 7 of docs/benchmarks.md (the reproduction's budget)."""
    p = Path(docs) / "reproduction.md"
    p.write_text(build(docs))
    bench = Path(docs) / "benchmarks.md"
    if bench.exists():
        head, _, tail = budget_section(bench.read_text())
        bench.write_text(head.rstrip("\n") + "\n\n" + "\n".join(budget_lines(docs)) + "\n"
                         + ("\n" + tail if tail else ""))
    return p


BUDGET_HEADING = "## 7. `robograft reproduce`"


def budget_section(text: str) -> tuple[str, str, str]:
    """docs/benchmarks.md as (before section 7, section 7, after it): the section runs from its
    heading to the next section, a heading or another generator's block (`<!-- ... -->`)."""
    head, sep, rest = text.partition(BUDGET_HEADING)
    if not sep:
        return text, "", ""
    ends = [i for i in (rest.find("\n## "), rest.find("\n<!-- ")) if i >= 0]
    cut = min(ends) + 1 if ends else len(rest)
    return head, BUDGET_HEADING + rest[:cut], rest[cut:]
TARGET_S = 3600  # the whole reproduction at the thesis's budgets, on 2 cores
QUICK_ROOT = "recordings/quick"
QUICK_ANNEAL = 20
"""the ESN's annealing epochs of figure 3.8e in a --quick run (1000 at the full budget; 50 before
2026-12: each epoch is a least-squares readout fit, 0.1 s here, most of the quick figures stage)"""
SMOKE_ROOT = "recordings/reproduce-smoke"


# ---- the whole run ------------------------------------------------------------------------------
def stages(mode: str, docs: Path, models: Path, rec: Path) -> list[tuple[str, list | None]]:
    """(name, CLI argv or None for an in-process stage)."""
    if mode == "smoke":
        return [("select", None), ("figures", None), ("report", None)]
    q = ["--quick"] if mode == "quick" else []
    # Every path is given, so that a run reads and writes only docs, models and rec (a --quick
    # run: its own root); at the full budget they are each stage's defaults. migrate carries
    # the controller and adapter the stages before made (select's choice at the full budget)
    # and the defined controller beside it, as its full run does by default.
    return [("lfd", ["lfd", *q, "--reuse-demos", "--out-dir", str(docs), "--models-dir", str(models),
                     "--recordings", str(rec / "lfd")]),
            ("adapt", ["adapt", *q, "--out-dir", str(docs), "--models-dir", str(models),
                       "--calibration", str(rec / "calibration")]),
            ("select", ["select", *(["--smoke"] if mode == "quick" else []), "--models-dir", str(models),
                        "--out", str(docs / "selection.json"), "--recordings", str(rec / "select"), "--no-progress",
                        "--no-identity", "--no-nao-report"]),
            ("migrate", ["migrate", *q, "--controller", str(models / "controller-best"), "--also", "defined",
                         "--adapter", str(models / "adapter-best"), "--out-dir", str(docs), "--models-dir", str(models),
                         "--recordings", str(rec / "migrate"), "--no-progress"]),
            ("patch-docs", ["select", "--patch-docs", "--out", str(docs / "selection.json")]),
            ("figures", None), ("report", None)]


def _cpu_s() -> float:
    """CPU seconds of this process and of its children that have ended (a stage's worker pools
    and stacks end with it): steadier than wall time on a shared machine."""
    import resource
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


TIMING = "reproduce-timing.json"


def _seconds(v) -> bool:
    """A stage time as a timing file must hold it: a finite, non-negative number (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0


def write_timing(docs: Path, data: dict) -> bool:
    """docs/reproduce-timing.json; on a full disk or an unwritable place it says so and returns
    False (the stages' own results are already written: a timing file is not worth a run)."""
    p = Path(docs) / TIMING
    try:
        p.write_text(json.dumps(data, indent=1) + "\n")
        return True
    except OSError as e:
        print(f"reproduce: could not write {p}: {e}", file=sys.stderr)
        return False


def carried_stages(docs: Path, mode: str, start: str) -> dict:
    """For `--from START`: the stages before START as the last run into `docs` timed them
    (docs/reproduce-timing.json, written after every stage), so the total covers every stage.
    Refuses, naming what is missing, when that run did not time them all at this budget."""
    names = [n for n, _ in stages(mode, docs, docs, docs)]
    if start not in names:
        raise SystemExit(f"reproduce --from: unknown stage {start!r}; stages: {', '.join(names)}")
    before = names[:names.index(start)]
    p = Path(docs) / TIMING
    try:
        prev = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"reproduce --from {start}: no timing of the stages before it in {p} ({e})") from None
    got = prev.get("stages") if isinstance(prev, dict) and prev.get("mode") == mode else None
    missing = [n for n in before if not _seconds((got or {}).get(n))]
    if missing:
        raise SystemExit(f"reproduce --from {start}: {p} has no {mode} timing of stage(s) {', '.join(missing)}")
    return {"stages": {n: got[n] for n in before}, "cpu_s": {n: (prev.get("cpu_s") or {}).get(n) for n in before},
            "created": prev.get("created"), "load_average_1_5_15_min": prev.get("load_average_1_5_15_min")}


def run(mode: str, docs: Path, models: Path, rec: Path, progress: bool = True, start: str | None = None) -> dict:
    """Every stage in order (from `start`, with the earlier stages' times carried from the last
    run's timing file); docs/reproduce-timing.json is written after every stage, so a run that
    fails or is stopped leaves what it timed (`partial`)."""
    from tqdm import tqdm

    from robograft.cli import main as cli_main
    plan = stages(mode, docs, models, rec)
    carried = carried_stages(docs, mode, start) if start else None
    if start:
        plan = plan[[n for n, _ in plan].index(start):]
    load0 = [round(x, 2) for x in os.getloadavg()]  # the machine may be shared: say how busy it was
    t0 = time.monotonic()
    times, cpu = dict(carried["stages"]) if carried else {}, dict(carried["cpu_s"]) if carried else {}

    def result(partial: bool) -> dict:
        out = {"stages": times, "total_s": round(sum(times.values()), 1), "cpu_s": cpu, "cores": os.cpu_count(),
               "load_average_1_5_15_min": {"start": load0, "end": [round(x, 2) for x in os.getloadavg()]},
               "created": time.strftime("%Y-%m-%d %H:%M:%S"), "partial": partial,
               "out": {"docs": str(docs), "models": str(models), "recordings": str(rec)}}
        if carried:
            out["carried"] = {"stages": list(carried["stages"]), "from_run": carried["created"],
                              "load_average_1_5_15_min": carried["load_average_1_5_15_min"]}
        return out
    bar = tqdm(total=len(plan), desc="reproduce", unit="stage", file=sys.stderr, disable=not progress,
               dynamic_ncols=True)
    for name, argv in plan:
        bar.set_postfix_str(name)
        t, c = time.monotonic(), _cpu_s()
        if argv is not None:
            rc = cli_main(argv)
            if rc:
                raise SystemExit(f"reproduce: stage {name} failed (robograft {' '.join(argv)}: exit {rc})")
        elif name == "select":
            from experiments import select as sel
            sel.run(sel.SMOKE, models, docs / "selection.json", rec / "select", progress=False, ship_models=False)
        elif name == "figures":
            from experiments.common.figures import make_all
            names = {"approach": "approach-best", "avoid": "avoid-best"} if mode == "quick" else {}
            make_all(docs, models, n=5 if mode == "smoke" else 41, anneal=0 if mode == "smoke" else
                     (QUICK_ANNEAL if mode == "quick" else 1000), **names)
        elif name == "report":
            write(docs)
        times[name] = round(time.monotonic() - t, 1)
        cpu[name] = round(_cpu_s() - c, 1)
        print(f"reproduce: {name} done in {times[name]:.1f} s ({time.monotonic() - t0:.0f} s so far)", file=sys.stderr)
        write_timing(docs, {"mode": mode, **result(partial=True)})
        bar.update()
    bar.close()
    return result(partial=False)


def cmd_reproduce(args) -> int:
    docs, models = Path(args.out_dir), Path(args.models_dir)
    if args.report_only:
        missing = [s for s in SOURCES if not (docs / s).exists()]
        if missing:
            print(f"reproduce: no {', '.join(missing)} in {docs}/ (run `robograft reproduce` first)", file=sys.stderr)
            return 2
        print(f"wrote {write(docs)}")
        return 0
    mode = "smoke" if args.smoke else ("quick" if args.quick else "full")
    if mode == "smoke":
        # the in-process stages on the shipped models, into a scratch copy of the results files
        scratch = Path(args.scratch or SMOKE_ROOT)
        (scratch / "docs" / "figures").mkdir(parents=True, exist_ok=True)
        for s in SOURCES[:3]:
            shutil.copyfile(docs / s, scratch / "docs" / s)
        docs = scratch / "docs"
    rec = Path(args.recordings)
    if mode == "quick":  # everything under one root: docs/, models/ and the stages' caches
        rec = Path(args.scratch or QUICK_ROOT)
        docs, models = rec / "docs", rec / "models"
        docs.mkdir(parents=True, exist_ok=True)
        models.mkdir(parents=True, exist_ok=True)
    r = run(mode, docs, models, rec, progress=not args.no_progress, start=args.start)
    if not write_timing(docs, {"mode": mode, **r}):
        return 1
    print(f"reproduction: {docs / 'reproduction.md'}; total {r['total_s']:.0f} s "
          f"({', '.join(f'{k} {v:.0f} s' for k, v in r['stages'].items())})")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("reproduce", help="run everything docs/reproduction.md is made from, then write it",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="every stage at its quick budget, under recordings/quick/")
    g.add_argument("--smoke", action="store_true", help="the in-process stages on a minimal budget (seconds; the test)")
    g.add_argument("--report-only", action="store_true", help="only regenerate docs/reproduction.md")
    p.add_argument("--out-dir", default="docs", help="where the results files and the page go (default docs)")
    p.add_argument("--models-dir", default="models", help="where the stages' models go (default models)")
    p.add_argument("--recordings", default="recordings", help="where stage caches go (default recordings)")
    p.add_argument("--scratch", default=None,
                   help=f"--smoke's output directory (default {SMOKE_ROOT}); --quick's root, where its docs/, models/ "
                        f"and the stages' caches go (default {QUICK_ROOT})")
    p.add_argument("--no-progress", action="store_true", help="no progress display (logs and CI)")
    p.add_argument("--from", dest="start", default=None, metavar="STAGE",
                   help="resume at STAGE (lfd, adapt, select, migrate, patch-docs, figures, report), keeping the "
                        "earlier stages' outputs and their times from the last run's reproduce-timing.json "
                        "(default: every stage)")
    p.set_defaults(fn=cmd_reproduce)


def budget_lines(docs: Path = Path("docs")) -> list[str]:
    """docs/benchmarks.md's section on `robograft reproduce` at the thesis's budgets: the measured
    total when a full run wrote docs/reproduce-timing.json, else the sum of the stages' own
    recorded wall times (each measured in its own run), said to be that; then `--quick`'s
    measured runs (quick_lines)."""
    docs = Path(docs)
    L = [BUDGET_HEADING + f": chapters 3-5 at the thesis's budgets (target {TARGET_S // 60} min on 2 cores)", ""]
    tp = docs / TIMING
    r = json.loads(tp.read_text()) if tp.exists() else {}
    if r.get("mode") == "full" and not r.get("partial"):
        met = "met" if r["total_s"] <= TARGET_S else "missed"
        L.append(f"Measured: **{r['total_s'] / 60:.1f} min**, target {met} ("
                 + ", ".join(f"{k} {v / 60:.1f} min" for k, v in r["stages"].items()) + f"; {r['cores']} cores, "
                 f"1-min load average {r['load_average_1_5_15_min']['start'][0]:.1f} -> "
                 f"{r['load_average_1_5_15_min']['end'][0]:.1f}, created {r['created']}).")
        if r.get("out"):
            o = r["out"]
            L.append("")
            L.append(f"It wrote its results to `{o['docs']}`, its models to `{o['models']}` and its caches to "
                     f"`{o['recordings']}`" + (" (a scratch root: the shipped docs/ and models/ were not rewritten)."
                                              if o["docs"] != "docs" else "."))
        if r.get("carried"):
            c = r["carried"]
            L.append("")
            L.append(f"Stage(s) {', '.join(c['stages'])} were timed by the run of {c['from_run']} and carried into "
                     f"this one (`reproduce --from {next(k for k in r['stages'] if k not in c['stages'])}`); the total "
                     "is the sum of every stage's wall time.")
        return L + [""] + quick_lines(docs)
    return _estimate_lines(docs, L) + quick_lines(docs)


QUICK_TIMING = "reproduce-quick-timing.json"
"""docs/ file of measured `reproduce --quick` runs: {"runs": [their reproduce-timing.json],
"before": the last run before a change, with what it was}; copied in by hand (a quick run
writes nothing into docs/)"""


def quick_lines(docs: Path) -> list[str]:
    """The subsection on `robograft reproduce --quick`, from docs/reproduce-quick-timing.json."""
    p = Path(docs) / QUICK_TIMING
    if not p.exists():
        return []
    q = json.loads(p.read_text())
    runs, before = q["runs"], q.get("before")
    L = ["### `robograft reproduce --quick`: every stage at its quick budget (target 5 min on 2 cores)", ""]
    totals = [r["total_s"] for r in runs]
    load = "; ".join(f"{r['load_average_1_5_15_min']['start'][0]:.1f} -> {r['load_average_1_5_15_min']['end'][0]:.1f}"
                     for r in runs)
    L.append(f"{len(runs)} runs ({', '.join(r['created'] for r in runs)}; commit {q['commit']}) on "
             f"{runs[0]['cores']} cores shared with other sessions (1-min load average at start -> end of each run: "
             f"{load}; {runs[0]['cores']:.1f} would be the cores full): **{min(totals):.0f}-{max(totals):.0f} s**, "
             f"target {'met' if max(totals) <= 300 else 'missed'}. Wall times are noisy here; CPU seconds "
             "(the process and its ended children: worker pools, stacks) vary less. The test suite runs it once "
             "(tests/conftest.py, `reproduce_quick`).")
    L.append("")
    cols = ["stage"] + [f"run {i + 1}: wall / CPU" for i in range(len(runs))]
    if before:
        cols.append(f"before ({before['commit']}): wall")
    rows = []
    for st in runs[0]["stages"]:
        row = [st] + [f"{r['stages'][st]:.1f} s / " + (f"{r['cpu_s'][st]:.1f} s" if "cpu_s" in r else "-")
                      for r in runs]
        if before:
            row.append(f"{before['stages'][st]:.1f} s" if st in before["stages"] else "-")
        rows.append(row)
    rows.append(["**total**"] + [f"**{r['total_s']:.0f} s** / " + (f"{sum(r['cpu_s'].values()):.0f} s" if "cpu_s" in r
                                                                     else "-") for r in runs]
                + ([f"{before['total_s']:.0f} s ({before['what']})"] if before else []))
    L += render(cols, rows)
    if q.get("note"):
        L += ["", q["note"]]
    return L + [""]


def _estimate_lines(docs: Path, L: list[str]) -> list[str]:
    """L and the sum of the stages' own recorded wall times, each from the run that wrote its results."""
    rows, total = [], 0.0

    def add(stage, s, how):
        nonlocal total
        if s is None:
            rows.append([stage, "not recorded", how])
            return
        total += s
        rows.append([stage, f"{s / 60:.1f} min", how])
    load = lambda n: json.loads((docs / n).read_text()) if (docs / n).exists() else {}  # noqa: E731
    t3 = load("chapter3.json").get("timing", {})
    add("lfd (chapter 3)", (t3.get("total_s") or 0) + (t3.get("demos_reused_s") or 0) or None,
        "docs/chapter3.md's run (demonstrations recorded earlier: their 52 s added); since then the budget also "
        "has mRNN 5/10/20 and ESN/mESN 50/200 (not timed) and 60 validation episodes a candidate")
    t4 = load("chapter4.json").get("timing", {})
    add("adapt (chapter 4)", (t4.get("training_run_total_s") or 0) + (t4.get("total_s") or 0) or None,
        "the training run plus the evaluation run of docs/chapter4.md (calibration not timed)")
    sel = load("selection.json")
    st = sel.get("timing", {}).get("total_s")
    add("select", st, "docs/selection.json's run (with the Nao's report rows, which `reproduce` leaves to migrate)"
        if st else "not timed: the recorded run was stopped and its results rebuilt from the rows it had measured")
    c5 = load("chapter5.json")
    ex = c5.get("exploration", {})
    reused = any(v.get("reused") for v in ex.values())
    rec_s = sum(v.get("wall_s") or 0 for v in ex.values())
    add("migrate (chapter 5)", None if c5.get("wall_s") is None else c5["wall_s"] + (rec_s if reused else 0),
        f"docs/chapter5.md's run (explorations reused: the {rec_s / 60:.1f} min their recording took added)" if reused
        else "docs/chapter5.md's run, explorations included")
    L.append("**Not measured end to end** (the machine was shared by six sessions while this was written, load "
             "average 15-22 on 2 cores). The stages' own wall times, each from the run that wrote its results:")
    L.append("")
    L += render(["stage", "wall", "from"], rows)
    L += ["", f"Sum of the recorded stages: {total / 60:.0f} min against the {TARGET_S // 60} min target: **missed** by this "
          "estimate (select's run measured the Nao's report rows too, which `reproduce` leaves to migrate's table "
          "5.4; calibration and the nets added to lfd's budget since are not in it). The closed-loop evaluations "
          "(200 episodes a row, the Nao's several times the Pioneer's per episode) are most of it, under a load "
          "that slowed every stage." if total > TARGET_S else
          f"Sum of the recorded stages: {total / 60:.0f} min (target {TARGET_S // 60}).", ""]
    return L
