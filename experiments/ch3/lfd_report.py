"""docs/chapter3.md from a run's results (recordings/lfd/lfd-results.json): `robograft lfd`
writes it at the end of a run and `--rewrite-doc` from the file alone; the prose that does not
depend on the run is in data/chapter3-notes.md, every comparison it states is computed here
from the results. Table 3.2 as the thesis timed it (`--retime-3.2`) too."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np

from experiments.ch3.lfd_kit import (APPROACH_EVAL_INDEX, LR_LADDER, THESIS, VOLUME_BEGIN, VOLUME_END, VOLUME_SECTION,
                                     _mean_sd, label, parse_arch, watch_config)
from experiments.common.tables import between, fill, prose_blocks

PROSE = Path(__file__).parent / "templates" / "chapter3.md"
"""chapter3.md's prose that does not depend on the run; write_doc fills in the run's values"""


def prose(name: str, **values) -> str:
    return fill(prose_blocks(PROSE), name, **values)


# ---- the document -----------------------------------------------------------------------------
def _f(x, nd=4):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def _pm(xs, nd=4):
    m, s = _mean_sd(xs)
    if not math.isfinite(m):
        return "-"
    return f"{m:.{nd}f} ± {s:.{nd}f}" if len(xs) > 1 else f"{m:.{nd}f}"


def write_doc(R: dict, out_dir: Path) -> Path:
    from learning.plots import plot_curves
    from robograft.evaluation import wilson
    out_dir = Path(out_dir)
    fig = out_dir / "figures"
    fig.mkdir(parents=True, exist_ok=True)
    b = R["budget"]
    seeds = b["seeds"]
    L: list[str] = []
    w = L.append
    w("# Chapter 3 in simulation: learning the controllers from demonstration\n")
    reused = " --reuse-demos" if R["timing"].get("demos_reused_s") else ""
    w(prose("generated",
            quick_flag=' --quick' if b['quick'] else '',
            seeds=seeds,
            reused=reused,
            when=time.strftime('%Y-%m-%d %H:%M'),
            wall_min=R['timing']['total_s'] / 60,
            cores=os.cpu_count(),
            jobs=R['jobs']))
    if b["quick"]:
        w(prose("quick"))
    # ---- how
    ds = R["datasets"]
    w("## How the numbers were made\n")
    w(prose("how-bus"))
    w(prose("how-approach",
            runs=b['runs'],
            demos=ds['approach']['train_demos'] + ds['approach']['test_demos'],
            pairs=ds['approach']['train_samples'] + ds['approach']['test_samples'],
            approach_train_demos=ds['approach']['train_demos'],
            approach_test_demos=ds['approach']['test_demos'],
            approach_train_samples=ds['approach']['train_samples'],
            approach_test_samples=ds['approach']['test_samples'],
            test_ids='`, `'.join(ds['approach_test_ids'])))
    w(prose("how-avoid",
            avoid_train_demos=ds['avoid']['train_demos'],
            avoid_train_samples=ds['avoid']['train_samples'],
            avoid_test_demos=ds['avoid']['test_demos'],
            avoid_test_samples=ds['avoid']['test_samples']))
    w(prose("how-extended",
            approach_ext_train_samples=ds['approach_ext']['train_samples'],
            approach_ext_test_samples=ds['approach_ext']['test_samples'],
            approach_ext_train_samples_not_visible=ds['approach_ext']['train_samples_not_visible'],
            avoid_ext_train_samples=ds['avoid_ext']['train_samples'],
            avoid_ext_test_samples=ds['avoid_ext']['test_samples'],
            avoid_ext_train_samples_not_visible=ds['avoid_ext']['train_samples_not_visible']))
    w(prose("how-static-world"))
    w(prose("how-training",
            epochs_ffnn=b['epochs']['ffnn'],
            epochs_avoid=b['epochs']['avoid'],
            epochs_esn=b['epochs']['esn'],
            seeds=seeds))
    w(prose("how-evaluation", eval_index=APPROACH_EVAL_INDEX))
    bc = R.get("bus_check")
    if bc:
        w(prose("bus-check", model=bc['model'], episodes=bc['episodes'], identical=bc['identical']))
    w("")
    # ---- table 3.1
    w("## Table 3.1: approach, test MSE per architecture\n")
    va = ds["approach"]["test_target_var"]
    w(prose("table-3.1", va=va, lr_ladder=', '.join(map(str, LR_LADDER[1:]))))
    w("| net | test MSE (mean ± sd over seeds) | min | thesis | rel. | kept epoch | lr | train MSE | train s | "
      "modern: test MSE (Adam, val. stop) |")
    w("|---|---|---|---|---|---|---|---|---|---|")
    ap = R["approach"]
    for arch in b["archs"]:
        rs = [r for r in ap if r["arch"] == arch and r["mode"] == "thesis"]
        mo = [r for r in ap if r["arch"] == arch and r["mode"] == "modern"]
        epochs = [r["best_epoch"] for r in rs if r["best_epoch"] is not None]
        lrs = sorted({r["lr"] for r in rs})
        w(f"| {label(arch)} | {_pm([r['test_mse'] for r in rs])} | {_f(min(r['test_mse'] for r in rs))} | "
          f"{_f(THESIS['3.1'].get(arch))} | {_f(statistics.fmean(r['test_mse'] for r in rs) / va, 3)} | "
          f"{', '.join(map(str, epochs)) or '-'} | {', '.join(map(str, lrs))} | {_pm([r['train_mse'] for r in rs])} | "
          f"{_f(statistics.fmean(r['train_s'] for r in rs), 1)} | {_pm([r['test_mse'] for r in mo]) if mo else ''} |")
    w("")
    w(f"Lowest mean test MSE: **{label(R['arch_a'])}** (used for the extended approach net below, as the thesis "
      "used \"the best performing network structures\").\n")
    curves = []
    for arch in b["archs"]:
        r = next((r for r in ap if r["arch"] == arch and r["mode"] == "thesis" and r["seed"] == 0), None)
        if r is None:
            continue
        p = plot_curves(r["history"], fig / f"ch3-approach-{arch}.png", best_epoch=r["best_epoch"],
                        title=f"approach, {label(arch)} (seed 0)")
        curves.append((label(arch), p.name))
    w("Training curves (figure 3.8: training and testing MSE per epoch, seed 0):\n")
    for i in range(0, len(curves), 3):
        row = curves[i:i + 3]
        w("| " + " | ".join(n for n, _ in row) + " |")
        w("|" + "---|" * len(row))
        w("| " + " | ".join(f"![{n}](figures/{f})" for n, f in row) + " |\n")
    # table 3.1 at the thesis's volume: what `robograft lfd --thesis-volume` wrote is kept
    vb, ve = VOLUME_BEGIN.format(name=VOLUME_SECTION), VOLUME_END.format(name=VOLUME_SECTION)
    w(vb)
    L.extend(between(out_dir / "chapter3.md", vb, ve))
    w(ve + "\n")
    # ---- table 3.2
    w("## Table 3.2: time to completion from the 9 positions\n")
    w(prose("table-3.2", eval_runs=b['eval_runs'], eval_runs_per_net=b['eval_runs'] * seeds))
    names = [f"approach-{k}" for k in range(1, 10)]
    w("| controller | " + " | ".join(f"a-{k} (pos {10 - k})" for k in range(1, 10)) + " | average | ok |")
    w("|---|" + "---|" * 11)

    def row(name, grids, thesis):
        cells, allt, ok, n = [], [], 0, 0
        for j, sc in enumerate(names):
            ts = [t for g in grids for t in g.get(sc, {}).get("times", [])]
            ok += sum(g.get(sc, {}).get("ok", 0) for g in grids)
            n += sum(g.get(sc, {}).get("runs", 0) for g in grids)
            allt += ts
            th = f" ({thesis[j]:.1f})" if thesis else ""
            cells.append((f"{statistics.fmean(ts):.1f}" if ts else "-") + th)
        th = f" ({thesis[9]:.1f})" if thesis else ""
        avg = (f"{statistics.fmean(allt):.1f}" if allt else "-") + th
        w(f"| {name} | " + " | ".join(cells) + f" | {avg} | {ok}/{n} |")
    rows_3_2 = ([("defined", [R["defined"]["grid"]], THESIS["3.2"]["defined"])]
                + [(label(a), [r["grid"] for r in ap if r["arch"] == a and r["mode"] == "thesis"], THESIS["3.2"].get(a))
                   for a in b["archs"]]
                + [(label(a) + " modern", [r["grid"] for r in ap if r["arch"] == a and r["mode"] == "modern"], None)
                   for a in b["modern"]]
                + [(f"{label(R['arch_a'])} + time (extended)", [c["grid"] for c in R["combined"]], None)])
    for name, grids, thesis in rows_3_2:
        row(name, grids, thesis)
    w("")
    if any("settle" in g.get(sc, {}) for _, grids, _ in rows_3_2 for g in grids for sc in POSITIONS):
        w(WATCH_BEGIN.format(name="table-3.2-watch"))
        L.extend(watch_tables(rows_3_2, dataclasses.asdict(watch_config(b["quick"])),
                              f"The same runs ({b['eval_runs']} per position and seed)."))
        w(WATCH_END.format(name="table-3.2-watch") + "\n")
    # ---- table 3.3
    w("## Table 3.3: avoid, test MSE\n")
    w(prose("table-3.3", epochs_avoid=b['epochs']['avoid']))
    vo = ds["avoid"]["test_target_var"]
    w(f"*rel.*: MSE / the test targets' variance ({vo:.4f}).\n")
    w("| net | test MSE (mean ± sd) | min | thesis | rel. | kept epoch | lr | final heading vs defined (°) |")
    w("|---|---|---|---|---|---|---|---|")
    dh = R["defined"]["avoid_headings"]
    for size in b["avoid_sizes"]:
        rs = [r for r in R["avoid"] if r["arch"] == f"ffnn-{size}"]
        dev = [statistics.fmean(abs((h - d + 180) % 360 - 180) for h, d in zip(r["avoid_headings"], dh)) for r in rs]
        w(f"| FFNN-{size}h | {_pm([r['test_mse'] for r in rs])} | {_f(min(r['test_mse'] for r in rs))} | "
          f"{_f(THESIS['3.3'].get(f'ffnn-{size}'))} | {_f(statistics.fmean(r['test_mse'] for r in rs) / vo, 3)} | "
          f"{', '.join(str(r['best_epoch']) for r in rs)} | {', '.join(map(str, sorted({r['lr'] for r in rs})))} | "
          f"{_pm(dev, 1)} |")
        r0 = next(r for r in rs if r["seed"] == 0)
        plot_curves(r0["history"], fig / f"ch3-avoid-ffnn-{size}.png", best_epoch=r0["best_epoch"],
                    title=f"avoid, FFNN-{size}h (seed 0)")
    w("")
    w("| " + " | ".join(f"FFNN-{s}h" for s in b["avoid_sizes"]) + " |")
    w("|" + "---|" * len(b["avoid_sizes"]))
    w("| " + " | ".join(f"![avoid FFNN-{s}h](figures/ch3-avoid-ffnn-{s}.png)" for s in b["avoid_sizes"]) + " |\n")
    # ---- table 3.4
    w("## Table 3.4: combined behaviour, success rate\n")
    from experiments.common.tables import placeholder
    w("Chosen on `combined_val`, reported on `combined_report` (`robograft select`, docs/selection.json):\n")
    w("\n".join(placeholder("table-3.4")) + "\n")
    w("This run's own table 3.4:\n")
    C = R["combined"]
    n_ep = b["combined_episodes"]
    dres = R["defined"]["combined"]
    dk = sum(r["outcome"] == "success" for r in dres)
    dlo, dhi = wilson(dk, len(dres))
    w(prose("table-3.4-run", arch_a=label(R['arch_a']), arch_o=label(R['arch_o']), n_ep=n_ep))
    w("| controller | episodes | success | rate | 95 % CI | crash / lost / timeout | thesis |")
    w("|---|---|---|---|---|---|---|")

    def oc(res):
        c = {o: sum(r["outcome"] == o for r in res) for o in ("crash", "lost", "timeout")}
        return f"{c['crash']} / {c['lost']} / {c['timeout']}"
    w(f"| defined | {len(dres)} | {dk} | {dk / len(dres):.2f} | [{dlo:.2f}, {dhi:.2f}] | {oc(dres)} | "
      f"{THESIS['3.4']['defined']:.2f} (30 runs) |")
    for c in C:
        st = c["stages"][0]
        s = st["summary"]
        w(f"| learned, seed {c['seed']} | {s['episodes']} | {s['successes']} | {s['rate']:.2f} | "
          f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}] | {oc(st['episodes'])} | {THESIS['3.4']['learned']:.2f} (30 runs) |")
    rates = [c["stages"][0]["summary"]["rate"] for c in C]
    k = sum(c["stages"][0]["summary"]["successes"] for c in C)
    n = sum(c["stages"][0]["summary"]["episodes"] for c in C)
    lo, hi = wilson(k, n)
    w(f"| learned, all seeds | {n} | {k} | {k / n:.2f} (mean over seeds {_pm(rates, 2)}) | [{lo:.2f}, {hi:.2f}] | | |")
    w("")
    w("Extended nets, test MSE (per seed): approach "
      + ", ".join(_f(c["stages"][0]["parts"]["approach"]["test_mse"]) for c in C) + "; avoid "
      + ", ".join(_f(c["stages"][0]["parts"]["avoid"]["test_mse"]) for c in C) + ".\n")
    c0 = next(c for c in C if c["seed"] == 0)
    for name in ("approach", "avoid"):
        p = c0["stages"][0]["parts"][name]
        plot_curves(p["history"], fig / f"ch3-ext-{name}.png", best_epoch=p["best_epoch"],
                    title=f"extended {name}, {label(R['arch_a'] if name == 'approach' else R['arch_o'])} + time (seed 0)")
    w("| extended approach | extended avoid |\n|---|---|")
    w("| ![ext approach](figures/ch3-ext-approach.png) | ![ext avoid](figures/ch3-ext-avoid.png) |\n")
    # ---- DAgger
    if b["dagger_iters"]:
        w("## Beyond the thesis: DAgger on the combined behaviour\n")
        w(prose("dagger",
                rollouts=9 * b['dagger_rollouts'],
                rollouts_dir=Path(C[0]['stages'][1]['rollouts']).parent,
                dagger_epochs_approach=b['dagger_epochs']['approach'],
                dagger_epochs_avoid=b['dagger_epochs']['avoid'],
                epochs_avoid=b['epochs']['avoid'],
                n_ep=n_ep))
        w("| iteration | " + " | ".join(f"seed {c['seed']}" for c in C) + " | mean ± sd | pooled rate [95 % CI] | "
          "training pairs (approach / avoid, seed 0) |")
        w("|---|" + "---|" * (len(C) + 3))
        for it in range(b["dagger_iters"] + 1):
            sts = [c["stages"][it] for c in C]
            rs = [st["summary"]["rate"] for st in sts]
            kk = sum(st["summary"]["successes"] for st in sts)
            nn = sum(st["summary"]["episodes"] for st in sts)
            lo, hi = wilson(kk, nn)
            cells = [f"{st['summary']['rate']:.2f} [{st['summary']['ci95'][0]:.2f}, {st['summary']['ci95'][1]:.2f}]"
                     for st in sts]
            st0 = c0["stages"][it]
            w(f"| {it if it else '0 (demonstrations only)'} | " + " | ".join(cells) + f" | {_pm(rs, 2)} | "
              f"{kk / nn:.2f} [{lo:.2f}, {hi:.2f}] | {st0['approach_train_samples']} / {st0['avoid_train_samples']} |")
        w(f"\n| defined (reference) | {dk / len(dres):.2f} [{dlo:.2f}, {dhi:.2f}] |\n|---|---|\n")
        plot_dagger(C, dk / len(dres), fig / "ch3-dagger.png")
        w("![DAgger](figures/ch3-dagger.png)\n")
    best = R["shipped"].get("controller-best-from")
    w("## Models\n")
    w(prose("models"))
    w(prose("models-best", best=best))
    w(prose("models-others"))
    w(prose("models-dropin"))
    w("## Where the simulation differs from the thesis, and why\n")
    w(DISCUSSION_MARKER)
    w("\n## Budget\n")
    tm = R["timing"]
    dem = (f"demonstrations {tm['demos_s']:.0f} s" if not tm.get("demos_reused_s") else
           f"demonstrations reused (`--reuse-demos`; recording them took {tm['demos_reused_s']:.0f} s over the bus)")
    w(f"{dem[0].upper() + dem[1:]}, tables 3.1-3.3 {tm['phase_a_s']:.0f} s, combined + DAgger "
      f"{tm['phase_b_s']:.0f} s, total {tm['total_s'] / 60:.1f} min. Settings: {json.dumps(b)}.\n")
    text = "\n".join(L)
    disc = discussion(R)
    text = text.replace(DISCUSSION_MARKER, disc)
    p = out_dir / "chapter3.md"
    p.write_text(text + "\n")
    from experiments.common.tables import write_json
    write_json(p, {"budget": b, "timing": R["timing"]})  # docs/chapter3.json: the tables as data
    return p


DISCUSSION_MARKER = "<<discussion>>"


# ---- table 3.2 as the thesis timed it (issue 10) ------------------------------------------------
WATCH_BEGIN = "<!-- lfd: {name} (written by `robograft lfd --retime-3.2` from docs/chapter3.json's table_3_2_watch) -->"


WATCH_END = "<!-- /lfd: {name} -->"


POSITIONS = [f"approach-{k}" for k in range(1, 10)]


def _fmean(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.fmean(xs) if xs else None


def _s(x, nd=1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def watch_stats(grids: list[dict]) -> dict:
    """One controller's watched successes (grids of grid_times with `settle`), pooled."""
    per = {sc: [st for g in grids for st in g.get(sc, {}).get("settle", [])] for sc in POSITIONS}
    allst = [st for sc in POSITIONS for st in per[sc]]
    ends = {e: sum(st["end"] == e for st in allst) for e in ("still", "left band", "capped", "crash")}
    return {"runs": sum(g.get(sc, {}).get("runs", 0) for g in grids for sc in POSITIONS), "ok": len(allst),
            "ends": ends,
            "still_by_pos": {sc: _fmean(st["still_s"] for st in per[sc] if st["end"] == "still") for sc in POSITIONS},
            "_still_runs": {sc: [st["still_s"] for st in per[sc] if st["end"] == "still"] for sc in POSITIONS},
            "success_s": _fmean(st["success_s"] for st in allst),
            "band_s": _fmean(st["band_s"] for st in allst),
            "first_rest_s": _fmean(st["first_rest_s"] for st in allst),
            "still_s": _fmean(st["still_s"] for st in allst if st["end"] == "still"),
            "drift_cm": _fmean(100 * st["drift_m"] for st in allst),
            "drift_max_cm": max((100 * st["drift_m"] for st in allst), default=None),
            "overshot": sum(bool(st["overshot"]) for st in allst),
            "row_success_s": [_fmean(st["success_s"] for sc in POSITIONS[3 * k:3 * k + 3] for st in per[sc])
                              for k in range(3)]}


def watch_tables(rows: list[tuple], cfg: dict, runs_note: str) -> list[str]:
    """Table 3.2 timed as the thesis did (until the robot no longer moves), beside the success
    judgement's time; `rows`: (label, grids, thesis's 10 values or None); `cfg`: the SettleConfig."""
    from experiments.common.tables import render
    st = [(name, watch_stats(grids), th) for name, grids, th in rows]
    L = ["### Table 3.2b: time until the robot no longer moves (issue 10)", "",
         f"{runs_note} Every success is watched on for {cfg['watch_s']:g} s after the success judgement (the "
         f"judge: 1 s below 2 cm/s and 0.05 rad/s in the band); the robot *moves* while faster than "
         f"{1000 * cfg['v_still']:g} mm/s or {cfg['w_still']:g} rad/s, its full stop is the last tick it moved, and "
         f"it is *at rest* once it has not moved for {cfg['still_s']:g} s (sim/episode.py, `SettleConfig`). The "
         "thesis timed its runs \"until a full stop ... when the robot no longer moved in any observable fashion "
         "after the stopping criterion was reached\" (its 3.3.2, step 5). Cells: mean time of the full stop over "
         "the runs at rest in the band at the end of the watch; in brackets the thesis.", ""]
    cells = []
    for name, x, th in st:
        c = [name] + [_s(x["still_by_pos"][sc]) + (f" ({th[j]:.1f})" if th else "") for j, sc in enumerate(POSITIONS)]
        c += [_s(x["still_s"]) + (f" ({th[9]:.1f})" if th else ""), f"{x['ends']['still']}/{x['ok']}"]
        cells.append(c)
    L += render(["controller"] + [f"a-{k} (pos {10 - k})" for k in range(1, 10)] + ["average", "at rest in band"],
                cells)
    L += ["", "How the watched runs ended, and the times beside each other (means over the successful runs; *no "
          "longer moves* over those at rest in the band). *Overshot*: on the way in, before the judgement, the "
          "target covered more than the band (+ tolerance) at some tick.", ""]
    L += render(["controller", "successes", "entered the band (s)", "stopped in band: the judge (s)",
                 "first at rest (s)", "no longer moves (s)",
                 "at rest in band / at rest out of it / moving at the end / crashed", "moved after the judgement, mean / max (cm)",
                 "overshot", "thesis"],
                [[name, f"{x['ok']}/{x['runs']}", _s(x["band_s"]), _s(x["success_s"]), _s(x["first_rest_s"]),
                  _s(x["still_s"]), " / ".join(str(x["ends"][e]) for e in ("still", "left band", "capped", "crash")),
                  f"{_s(x['drift_cm'])} / {_s(x['drift_max_cm'])}", x["overshot"], _s(th[9]) if th else ""]
                 for name, x, th in st])
    L += [""] + watch_discussion(st, cfg)
    return L


def watch_discussion(st: list[tuple], cfg: dict) -> list[str]:
    """Why ours is faster, and what the watch tells apart: every number from `st`."""
    d = next(x for name, x, _ in st if name == "defined")
    rs = d["row_success_s"]
    if None in rs or None in (d["band_s"], d["success_s"], d["still_s"]) or rs[0] <= rs[2]:
        return [f"* The defined controller's runs were too few to compare with the thesis's ({d['ok']} successes, "
                f"{d['ends']['still']} at rest in the band)."]
    th = THESIS["3.2"]["defined"]
    th_rows = [statistics.fmean(th[3 * k:3 * k + 3]) for k in range(3)]
    ours_step = (rs[0] - rs[2]) / 2
    th_step = (th_rows[0] - th_rows[2]) / 2
    ratio = th_step / ours_step
    travel_at_thesis_pace = d["band_s"] * ratio
    gap = th[9] - d["success_s"]
    speed_part = d["band_s"] * (ratio - 1)
    rest_ours = d["success_s"] - d["band_s"]
    out = [f"* **Why ours is about {th[9] / d['success_s']:.0f}x faster** (defined controller, these runs): the "
           f"thesis's times grow by {th_step:.1f} s from one row of the grid to the next (rows 35 cm apart, its 3.3.2: "
           f"{0.35 / th_step:.3f} m/s over the grid), ours by {ours_step:.1f} s ({0.35 / ours_step:.2f} m/s, the "
           f"commanded 0.3 m/s): its robot covered the grid {ratio:.1f}x slower than ours, although its 3.3.2 gives "
           f"the same \"approximately 0.3m/s\". Ours takes {d['band_s']:.1f} s on average to enter the band and "
           f"{rest_ours:.1f} s more to the success judgement (braking, then the judge's 1 s at rest). At the thesis's "
           f"pace our runs' way to the band would take {travel_at_thesis_pace:.1f} s: of the {gap:.1f} s between its "
           f"{th[9]:.1f} s and our {d['success_s']:.1f} s, the pace accounts for {speed_part:.1f} s "
           f"({speed_part / gap:.0%}) and {gap - speed_part:.1f} s ({(gap - speed_part) / gap:.0%}) is left for what "
           f"the simulation does not have: the real robot's start-up (its 3.3.2: \"time to get control architecture, "
           f"camera initialization and initial detections and robot movements started up\") and a stop judged by "
           f"eye; {th[9] - travel_at_thesis_pace:.1f} s of the thesis's time is outside the way to the band, against "
           f"our {rest_ours:.1f} s. (This assumes its rows stood as far from the band as ours; the pace does not "
           "depend on it.) Watching for the full stop does not close the gap: the defined controller's full stop "
           f"comes on average {abs(d['still_s'] - d['success_s']):.1f} s "
           f"{'before' if d['still_s'] < d['success_s'] else 'after'} the judgement (which waits 1 s at rest)."]
    nets = [(name, x) for name, x, _ in st if name != "defined"]
    judged = [x["success_s"] for _, x in nets if x["success_s"] is not None]
    rest = [(name, x) for name, x in nets if x["still_s"] is not None]
    if not nets or not rest:
        return out
    # run-to-run spread of the full stop around its controller's position mean, pooled
    dev = [t - x["still_by_pos"][sc] for _, x, _ in st for sc, ts in x["_still_runs"].items() for t in ts]
    sd = statistics.pstdev(dev) if len(dev) > 1 else 0.0
    n_min = min(x["ends"]["still"] for _, x in rest)
    span = max(x["still_s"] for _, x in rest) - min(x["still_s"] for _, x in rest)
    noise = 2 * math.sqrt(2) * sd / math.sqrt(max(1, n_min))
    settled = sorted(nets, key=lambda nx: (nx[1]["ends"]["still"] / max(1, nx[1]["ok"]), nx[0]), reverse=True)
    moved_on = {e: sum(x["ends"][e] for _, x in nets) for e in ("left band", "capped", "crash")}
    out.append(f"* **What the watch tells apart.** By the success judgement the nets' averages span "
               f"{min(judged):.1f}-{max(judged):.1f} s (defined {d['success_s']:.1f} s); by the full stop, over the "
               f"runs at rest in the band, {min(x['still_s'] for _, x in rest):.1f}-"
               f"{max(x['still_s'] for _, x in rest):.1f} s (defined {_s(d['still_s'])} s). One run's full stop "
               f"lies {sd:.2f} s (sd) from its position's mean, so two averages of {n_min} runs differ by up to "
               f"about {noise:.2f} s by chance alone: the nets' full stops are "
               + ("within that: the times alone cannot tell the nets apart. " if span <= noise else
                  f"{span:.2f} s apart, more than that. ")
               + f"How the runs end after the judgement: at rest in the band at the end of the {cfg['watch_s']:g}-s "
               "watch, " + ", ".join(f"{name} {x['ends']['still']}/{x['ok']}" for name, x in settled)
               + f" (defined {d['ends']['still']}/{d['ok']})"
               + ("." if not any(moved_on.values()) else
                  f"; the other runs stopped out of the band ({moved_on['left band']}), were still moving at the end "
                  f"({moved_on['capped']}) or drove into the target ({moved_on['crash']}). The judge's 'stopped' "
                  "(below 2 cm/s) counts a robot that creeps on as stopped: a net whose output is not exactly zero in "
                  "the band, or whose state changes while its input does not (RNN, ESN), creeps on after it. The "
                  "full stops depend on the two speeds that count as moving (a tenth of the judge's here)."))
    return out


def _esn_sentence(R: dict) -> str:
    """What the ESNs' annealing kept, and whether the mESN (one reservoir per output) differs
    from the ESN of the same size, from the results."""
    esn = [r for r in R["approach"] if r["mode"] == "thesis" and parse_arch(r["arch"])[0] == "esn"
           and not parse_arch(r["arch"])[2]]
    if not esn:
        return ""
    kept0 = sum(r["best_epoch"] == 0 for r in esn)
    out = (f"The ESN's annealing kept its starting reservoir (epoch 0: no accepted move lowered the *test* error) "
           f"in {kept0} of {len(esn)} runs" + (", the thesis's \"3.8e is hard to optimize\". " if kept0 else ". "))
    same = []
    for r in esn:
        m = next((x for x in R["approach"] if x["mode"] == "thesis" and x["seed"] == r["seed"]
                  and x["arch"] == "m" + r["arch"]), None)
        if m is not None:
            same.append(abs(m["test_mse"] - r["test_mse"]) < 1e-12)
    if same:
        out += (f"The mESN (one reservoir per output, thesis 2.3) equals the ESN of its size in {sum(same)} of "
                f"{len(same)} runs. ")
    return out


SHARES = {1 / 2: "half", 1 / 3: "a third", 1 / 4: "a quarter", 1 / 5: "a fifth", 2 / 3: "two thirds",
          3 / 4: "three quarters"}


def share(x: float, within: float = 0.15) -> str:
    """`x` (ours / theirs) in words where it lies within 15 % of a simple share ("about a quarter
    of"), else as a number ("0.42x"): the words are computed, never written for a run."""
    f = min(SHARES, key=lambda f: abs(x - f) / f)
    return f"about {SHARES[f]} of" if abs(x - f) / f <= within else f"{x:.2f}x"


def discussion(R: dict) -> str:
    """The differences, stated from this run's numbers (the reasoning is hand-written, every
    number is measured)."""
    from robograft.evaluation import wilson
    b, ds = R["budget"], R["datasets"]
    ap = [r for r in R["approach"] if r["mode"] == "thesis"]

    def mean_of(arch, rs=ap):
        return _mean_sd([r["test_mse"] for r in rs if r["arch"] == arch])[0]
    ff = {a: mean_of(a) for a in b["archs"] if parse_arch(a)[0] in ("ffnn", "mffnn")}
    rec = {a: mean_of(a) for a in b["archs"] if parse_arch(a)[0] in ("rnn", "esn")}
    best_ff = min(ff, key=ff.get)
    dres = R["defined"]["combined"]
    dk, dn = sum(r["outcome"] == "success" for r in dres), len(dres)
    d_rate = dk / dn
    l_st = [c["stages"][0]["summary"] for c in R["combined"]]
    g_st = [c["stages"][-1]["summary"] for c in R["combined"]]
    lk, ln = sum(s["successes"] for s in l_st), sum(s["episodes"] for s in l_st)
    gk, gn = sum(s["successes"] for s in g_st), sum(s["episodes"] for s in g_st)
    dtimes = [t for g in R["defined"]["grid"].values() for t in g["times"]]
    per_run = (ds["approach"]["train_samples"] + ds["approach"]["test_samples"]) / max(
        1, ds["approach"]["train_demos"] + ds["approach"]["test_demos"])
    lrs = sorted({r["arch"] for r in ap + R["avoid"] if r.get("lr") not in (None, 0.05)})
    d_avg = statistics.fmean(dtimes)
    avg, okr = {}, {}
    for a in b["archs"]:
        ts = [t for r in ap if r["arch"] == a for g in r["grid"].values() for t in g["times"]]
        runs = sum(g["runs"] for r in ap if r["arch"] == a for g in r["grid"].values())
        avg[a] = statistics.fmean(ts) - d_avg if ts else float("inf")
        okr[a] = len(ts) / runs if runs else 0.0
    slowest_arch = max(avg, key=avg.get)
    slowest, ok_min = avg[slowest_arch], min(okr.values())
    t32 = THESIS["3.2"]
    d_share = share(d_avg / t32["defined"][9])
    net_ratio = {a: (avg[a] + d_avg) / t32[a][9] for a in avg if a in t32 and math.isfinite(avg[a])}
    alike = all(share(x) == d_share for x in net_ratio.values())
    th_rel = [t32[a][9] - t32["defined"][9] for a in t32 if a != "defined"]
    out = []
    out.append(f"* **Times (table 3.2) are {d_share} the thesis's** (defined controller: "
               f"{statistics.fmean(dtimes):.1f} s on average against {t32['defined'][9]} s), "
               + ("for every controller alike. " if alike else
                  f"the nets' {min(net_ratio.values()):.2f}-{max(net_ratio.values()):.2f}x theirs. " if net_ratio else "")
               + "The "
               "simulated Pioneer responds from the first tick, accelerates at 1 m/s² to 0.3 m/s, and an episode "
               "ends 1 s after the robot stops in the band; the thesis's times include the real robot's start-up "
               "(\"time to get control architecture, camera initialization and initial detections and robot "
               "movements started up\", its 3.3.2) and ran \"until the robot no longer moved in any observable "
               "fashion\". The demonstrations are shorter for the same reason: "
               f"{per_run:.0f} pairs per run against the thesis's 183 (8,254 / 45). What can be compared is the "
               f"ranking: here every net reaches the band in {ok_min:.0%} or more of its runs and finishes within "
               f"{slowest:.1f} s of the defined controller on average (slowest: {label(slowest_arch)}), where the "
               f"thesis's nets ranged from {-min(th_rel):.1f} s faster to {max(th_rel):.1f} s slower than its defined "
               "controller.")
    t31 = THESIS["3.1"]
    th_ff = [v for a, v in t31.items() if parse_arch(a)[0] in ("ffnn", "mffnn")]
    out.append(f"* **Test MSEs (table 3.1) are {share(ff[best_ff] / min(th_ff))} the thesis's** (best {label(best_ff)} "
               f"{ff[best_ff]:.4f} against the thesis's {min(th_ff):.4f}-{max(th_ff):.4f} for the FFNNs). The target "
               "is the same kind of function (forward jumps between 1, 0 and -0.2 at the band edges, thesis figure "
               "3.3; turn = -x); we think the difference is the detector: the simulated one sees the same blob "
               "every frame, with noise only from the sensor model, where a webcam under room light flickers, so "
               "there is less irreducible error here." + _per_output_sentence(ff, t31))
    if lrs:
        n_all = len([r for r in ap + R["avoid"]])
        n_red = len([r for r in ap + R["avoid"] if r.get("lr") not in (None, 0.05)])
        ext = [st["parts"][k] for c in R["combined"] for st in c["stages"] for k in ("approach", "avoid")]
        red_a = sorted({label(r["arch"]) for r in ap if r.get("lr") not in (None, 0.05)})
        red_o = [r for r in R["avoid"] if r.get("lr") not in (None, 0.05)]
        out.append(f"* **Learning rate**: {n_red} of the {n_all} table 3.1/3.3 runs (approach: "
                   f"{', '.join(red_a) or 'none'}, in some or all seeds; avoid: {len(red_o)} of {len(R['avoid'])}"
                   ") were unstable at the thesis's lr 0.05 (momentum 0.8, one update per sample: the training "
                   "error rose above the untrained net's, or diverged) and were retrained at a smaller rate (the "
                   "*lr* columns); so were most extended and DAgger nets. The inputs are standardised here "
                   "(learning/data.py, the time input spans 0-60 s with most samples at 0); pybrain fed raw "
                   "values, whose smaller gradients let the same step size pass. The first full run kept the "
                   "unstable nets (only NaN counted as divergence): its DAgger nets drove into the ball in "
                   "every episode, which is how this was found; none of its numbers is reported here.")
    if rec:
        worst = max(rec, key=rec.get)
        out.append(f"* **Recurrent nets and ESNs**: the thesis's RNN-5/10 had {t31['rnn-5'] / min(th_ff):.0f}-"
                   f"{t31['rnn-10'] / min(th_ff):.0f}x its FFNNs' test error, its "
                   "RNN-20h, mRNNs and most ESNs never reached the target; here the recurrent nets reach "
                   + ", ".join(f"{label(a)} {v:.4f}" for a, v in rec.items())
                   + f", {min(rec.values()) / ff[best_ff]:.1f}-{max(rec.values()) / ff[best_ff]:.1f}x the "
                   "best FFNN's error, and "
                   + ("every one of them reaches the band (table 3.2). " if all(okr[a] > 0 for a in rec) else
                      ", ".join(label(a) for a in rec if okr[a] == 0) + " never reached the band (table 3.2). ")
                   + "We think the "
                   "difference is in the training: pybrain made one update per whole sequence with the gradient "
                   "summed over its steps, which at lr 0.05 / momentum 0.8 diverged within 3 epochs when tried "
                   "here (learning/train.py); here an update is made per 20-step window. What remains of the "
                   "gap is the recurrent state's start-up at the beginning of each demonstration (the thesis's "
                   "own explanation, its 3.5). " + _esn_sentence(R))
    mo = [r for r in R["approach"] if r["mode"] == "modern"]
    if mo:
        m_mse = {a: _mean_sd([r["test_mse"] for r in mo if r["arch"] == a])[0] for a in b["modern"]}
        worse = [m_mse[a] > ff.get(a, mean_of(a)) for a in b["modern"]]
        ends = "worse" if all(worse) else "better" if not any(worse) else "worse for some nets, better for others,"
        n_pairs = ds["approach"]["train_samples"]
        last = all(r.get("best_epoch") is not None and r["history"]["epoch"]
                   and r["best_epoch"] >= max(r["history"]["epoch"]) for r in mo)
        out.append(f"* **The modern option** (Adam, lr 1e-3, mini-batches of 32, early stopping on 20 % of the "
                   f"training demonstrations) ends {ends} within the same {b['epochs']['ffnn']} epochs ("
                   + ", ".join(f"{label(a)} {m_mse[a]:.4f}" for a in b["modern"])
                   + f"): it makes at most {math.ceil(n_pairs / 32)} updates per epoch where online SGD makes "
                   f"{n_pairs:,}" + (f", and it had not stopped improving at epoch {b['epochs']['ffnn']}" if last else "")
                   + ". Its test error is honest, though: the test demonstrations did not choose its epoch.")
    av = R["avoid"]
    out.append(f"* **Avoid MSEs (table 3.3) are not on the thesis's scale.** The defined avoid turn here reaches "
               f"±4 (gain 4, so that the small ball turns the robot at all) and flips sign where the ball crosses "
               "the image centre, a jump of up to 8 units that no smooth net can follow; the relative error "
               "(MSE / target variance) is the comparable figure"
               + ("" if not [r for r in av if r["test_mse"] > 3 * min(x["test_mse"] for x in av)] else
                  "; single runs still vary a lot (" + ", ".join(
                      f"{r['arch'].upper()} seed {r['seed']} {r['test_mse']:.3f}" for r in av
                      if r["test_mse"] > 3 * min(x["test_mse"] for x in av)) + " against the best "
                  f"{min(x['test_mse'] for x in av):.3f}), which is why the table shows several seeds") + ".")
    lo, hi = wilson(lk, ln)
    dlo, dhi = wilson(dk, dn)
    overlap = not (lo > dhi or hi < dlo)
    fails = [r for r in dres if r["outcome"] != "success"]
    into_ball = sum(r["outcome"] == "crash" and r.get("crash_with") == "obstacle" for r in fails)
    out.append(f"* **Combined success (table 3.4): the defined controller succeeds {d_rate:.0%} here, "
               f"{100 * THESIS['3.4']['defined']:.0f} % in the thesis.** "
               + ("Every failure is a crash into the ball. " if fails and into_ball == len(fails) else
                  f"{into_ball} of its {len(fails)} failures are crashes into the ball. ")
               + "The ball leaves the view through the "
               "bottom corner of the image, the detector holds the last blob (a sliver of a few pixels at the "
               "edge), and the remembered avoid turn, proportional to (1 - |x|) and to size², is next to "
               "nothing while the approach turn pulls the robot back towards the target just behind the ball "
               "(README, \"Why the defined combined controller fails\"); the defined controller is kept as "
               "designed, not tuned to the thesis's figure.")
    out.append(f"* **Learned against defined**: learned {lk / ln:.2f} [{lo:.2f}, {hi:.2f}] over {ln} episodes "
               f"({len(l_st)} seeds), defined {d_rate:.2f} [{dlo:.2f}, {dhi:.2f}]. "
               + ("The intervals overlap: this run cannot tell them apart. "
                  if overlap else
                  ("The learned controller is better, beyond the intervals. " if lk / ln > d_rate else
                   "The learned controller is worse, beyond the intervals. "))
               + _thesis_34_sentence(overlap) + " The thesis's explanation of its learned controller's "
               "edge, that the net is smooth where the defined controller has if-then edges, applies here to "
               "the memory's edge: the sliver of ball at the image border.")
    if b["dagger_iters"]:
        g_lo, g_hi = wilson(gk, gn)
        per_it = [statistics.fmean(c["stages"][i]["summary"]["rate"] for c in R["combined"])
                  for i in range(b["dagger_iters"] + 1)]
        spread = max(max(c["stages"][i]["summary"]["rate"] for c in R["combined"])
                     - min(c["stages"][i]["summary"]["rate"] for c in R["combined"]) for i in range(len(per_it)))
        change = ("a rise" if gk / gn > lk / ln else "a fall") + (
            " within the intervals" if not (g_lo > hi or g_hi < lo) else " beyond the intervals")
        out.append(f"* **DAgger**: after {b['dagger_iters']} iterations {gk / gn:.2f} [{g_lo:.2f}, {g_hi:.2f}] "
                   f"over {gn} episodes, from {lk / ln:.2f} [{lo:.2f}, {hi:.2f}]: {change} (mean over seeds per "
                   f"iteration: {', '.join(f'{x:.2f}' for x in per_it)}). DAgger makes the learner imitate the "
                   "defined controller on the states the learner itself reaches (closer to the ball, turned "
                   "further than any demonstration), so the most it can do is bring the learner up to the "
                   f"defined controller's {d_rate:.2f} on this task, not past it: the defined controller's own "
                   "failure (the sliver of ball it remembers) is in every label DAgger adds. One seed's "
                   f"iteration can still drop (the largest spread between seeds at one iteration is "
                   f"{spread:.2f}): every iteration retrains both nets from scratch, and the kept epoch is chosen "
                   "on the test demonstrations, not on the combined task.")
    out.append("* **What does not differ**: the defined controllers, thresholds and memory rules are the "
               "thesis's (its 3.3); training uses its settings (SGD 0.05 / 0.8 with pybrain's online updates, "
               "its epochs, the lowest-test-error epoch kept); the split is by demonstration.")
    return "\n".join(out)


def _per_output_sentence(ff: dict, t31: dict) -> str:
    """mFFNN (one net per output) against FFNN over the sizes both have, here and in the thesis."""
    sizes = [a.split("-")[1] for a in ff if a.startswith("mffnn-") and f"ffnn-{a.split('-')[1]}" in ff]
    if not sizes:
        return ""
    m = statistics.fmean(ff[f"mffnn-{h}"] for h in sizes)
    f = statistics.fmean(ff[f"ffnn-{h}"] for h in sizes)
    th = [h for h in sizes if f"mffnn-{h}" in t31 and f"ffnn-{h}" in t31]
    out = (f" One net per output (mFFNN) is {'better' if m < f else 'worse'} than one net for both ({m:.4f} against "
           f"{f:.4f}, the mean over {', '.join(h + 'h' for h in sizes)})")
    if th:
        tm, tf = statistics.fmean(t31[f"mffnn-{h}"] for h in th), statistics.fmean(t31[f"ffnn-{h}"] for h in th)
        out += f", {'as' if (tm < tf) == (m < f) else 'unlike'} in the thesis ({tm:.4f} against {tf:.4f})"
    return out + "."


def _thesis_34_sentence(overlap: bool) -> str:
    """The thesis's own table 3.4, told apart or not by its Wilson intervals, as this run's are."""
    from robograft.evaluation import wilson
    t = THESIS["3.4"]
    n = t["runs"]
    (llo, lhi), (dlo, dhi) = wilson(round(t["learned"] * n), n), wilson(round(t["defined"] * n), n)
    apart = llo > dhi or lhi < dlo
    half = 100 * ((lhi - llo) + (dhi - dlo)) / 4
    return (f"The thesis's {100 * t['learned']:.0f} % against {100 * t['defined']:.0f} % over {n} runs each "
            + ("could be told apart" if apart else "could not be told apart")
            + (" either" if overlap and not apart else "")
            + f" (its Wilson intervals are about ±{half:.0f} points at n = {n}).")


def plot_dagger(C: list, defined_rate: float, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from robograft.evaluation import wilson
    figure = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    for c in C:
        its = [st["iter"] for st in c["stages"]]
        rates = [st["summary"]["rate"] for st in c["stages"]]
        lo = [max(0.0, st["summary"]["rate"] - wilson(st["summary"]["successes"], st["summary"]["episodes"])[0])
              for st in c["stages"]]
        hi = [max(0.0, wilson(st["summary"]["successes"], st["summary"]["episodes"])[1] - st["summary"]["rate"])
              for st in c["stages"]]
        ax.errorbar(np.array(its) + 0.05 * c["seed"], rates, yerr=[lo, hi], marker="o", capsize=3,
                    label=f"learned, seed {c['seed']}")
    ax.axhline(defined_rate, color="k", linestyle="--", linewidth=1, label="defined")
    ax.set_xlabel("DAgger iteration (0 = demonstrations only)")
    ax.set_ylabel("combined success rate (95 % Wilson)")
    ax.set_ylim(0, 1)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, format="png")
    return path
