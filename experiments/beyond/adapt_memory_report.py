"""The section of docs/chapter4.md that `robograft adapt-memory` writes (from
docs/chapter4-memory.json), and the patcher that puts it between its markers."""
from __future__ import annotations

import json
from pathlib import Path


# ---- the report ----------------------------------------------------------------------------------
SECTION = ("<!-- adapt-memory: written by `robograft adapt-memory` from docs/chapter4-memory.json -->",
           "<!-- /adapt-memory -->")


def _pct(s: dict) -> str:
    lo, hi = s["ci95"]
    return f"{100 * s['rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"


def _oc(s: dict) -> str:
    o = s["outcomes"]
    w = ", ".join(f"{k} {v}" for k, v in s.get("crash_with", {}).items())
    return f"{o['crash']} / {o['lost']} / {o['timeout']}" + (f" ({w})" if w else "")


def section(R: dict, thesis41: dict | None = None) -> str:
    c = R["config"]
    L = [SECTION[0], "", "## A learned alternative to PioneerHold (issue 10 item 3)", "",
         "`robograft adapt-memory` (experiments/beyond/adapt_memory.py): one Elman RNN per object (thesis 2.3.2) reads the "
         "Nao's observation stream (x, y, size, yaw, pitch, visible, time) and says what the Pioneer's detector "
         "reports at the same place: x, y, size and visible (and, variant *moving-time*, its `time`). No "
         "`PioneerHold`: the model's json says `visibility: learned` and the adapter service uses its outputs as "
         "they come (thresholded, clipped); `time` passes through from the Nao, except that an object the net calls "
         "visible has time 0, as a detector reports it. Variants, by what they learn from:", "",
         "* *calibration*: the calibration's sweeps only (4.3.2; each position one sequence, in the order the head "
         "moved; rows before the Nao's first sight of the object relabelled \"not visible, zeros\");",
         "* *moving*: the sweeps and a *moving calibration*: closed-loop Nao episodes on chapter 3's training "
         f"scenario sets ({', '.join(f'{n} x{k}' for n, k in c['moving_sets'])} episodes a scenario; driven by "
         f"`{c['moving_driver']}`), recording at every tick the Nao's observation and what the Pioneer's detector "
         "reports through a Pioneer camera at the Nao's body pose (the episode judge's camera), memory and all;",
         "* *moving-time*: the same data; the net also says the Pioneer's `time` (seconds since it last saw the "
         "object), which the controllers' memory reads (3.3);",
         f"* DAgger ({c.get('dagger_rounds', 0)} round(s), variants {list(c.get('dagger_variants', []))}): the trained net "
         "drives the Nao itself over the same scenarios, those episodes (labelled by the Pioneer's detector as "
         "before) join its data and it is trained again (`-r1`); the first-round net is then only the driver. "
         "Without that round a net never sees where its own mistakes lead: driven by adapter-best the Nao rarely "
         "walks head-on into the notebook, so the first-round net had not learned what the Pioneer sees there.", "",
         f"Adam (lr {c['adam_lr']}), truncated BPTT over {c['bptt_len']} steps, at most {c['epochs']} epochs, the "
         f"epoch chosen on held-out training sequences ({c['val_demos']} calibration positions, and 20 % of the moving "
         "episodes), never on the test positions. The candidates were then run in closed loop on "
         f"`{c['val_scenarios']}` (indices {c['val_indices']}), and the best is `models/adapter-memory` "
         "(`selected_on` in its json); its rates below are on "
         f"`{c['report_scenarios']}` (indices {c['report_indices']}), episodes no choice used. Wall time: "
         f"{json.dumps(R['timing'])}.", "", "### Training", "",
         "| candidate | object | best epoch / run | train MSE | val MSE | test MSE (relabelled) | s |", "|---|---|---|---|---|---|---|"]
    for name, t in R["training"].items():
        for obj, o in t["objects"].items():
            L.append(f"| {name} | {obj} | {o['best_epoch']} / {o['epochs_run']} | {o['train_mse']:.4f} | "
                     f"{o['val_mse']:.4f} | {o['test_mse']:.4f} | {t['seconds']:.0f} |")
    L += ["", "MSE in raw units; the *moving-time* rows include `time` (s², which dominates them).", "",
          "### Open loop: table 4.1's error on the 9 test positions", "",
          "Each test position run as one sequence from a reset adapter, as the adapter service would see it (so the "
          "PioneerHold row includes its rule, unlike table 4.1 above, which scores the nets alone). MSE over x, y, "
          "size, visible against the Pioneer's report as recorded (table 4.1's target), and against the relabelled "
          "one; the share of observations whose adapted `visible` is the Pioneer's.", "",
          "| adapter | target MSE | obstacle MSE | target, relabelled | obstacle, relabelled | visible agrees: target | obstacle |",
          "|---|---|---|---|---|---|---|"]
    for label, o in R["open_loop"].items():
        t, b = o["target"], o["obstacle"]
        L.append(f"| {label} | {t['mse']:.4f} | {b['mse']:.4f} | {t['mse_relabelled']:.4f} | {b['mse_relabelled']:.4f} "
                 f"| {t['visible_agrees']:.2f} | {b['visible_agrees']:.2f} |")
    if thesis41:
        L += ["", f"Thesis table 4.1 (FFNN-5/7/10h, nets alone): target {thesis41['target']}, obstacle "
                  f"{thesis41['obstacle']}."]
    L += ["", f"### Closed loop, choosing: `{c['val_scenarios']}`", "",
          "The Nao, the combined task (3.3), the defined controller, the modelled action mapper, in-process; success "
          "with its 95 % Wilson interval; crash / lost / timeout (crashes by what was hit).", "",
          "| adapter | episodes | success | rate [95 % CI] | crash / lost / timeout |", "|---|---|---|---|---|"]
    for label, s in R["validation"].items():
        mark = " (chosen)" if label == R["chosen"]["from"] else ""
        L.append(f"| {label}{mark} | {s['episodes']} | {s['successes']} | {_pct(s)} | {_oc(s)} |")
    L += ["", f"### Closed loop, reporting: `{c['report_scenarios']}`", "",
          "| adapter | episodes | success | rate [95 % CI] | crash / lost / timeout | mean time of successes (s) |",
          "|---|---|---|---|---|---|"]
    for label, s in R["report"].items():
        mt = "-" if s["mean_time_s"] is None else f"{s['mean_time_s']:.1f}"
        L.append(f"| {label} | {s['episodes']} | {s['successes']} | {_pct(s)} | {_oc(s)} | {mt} |")
    if "first_run" in R:
        f0 = R["first_run"]
        L += ["", f"The first full run, before the DAgger round ({f0['chosen']}, chosen on the same validation "
                  "episodes), on the same episodes:", "",
              "| run | adapter | episodes | success | rate [95 % CI] | crash / lost / timeout |", "|---|---|---|---|---|---|"]
        for which in ("validation", "report"):
            for label, s in f0[which].items():
                L.append(f"| {which} | {label} | {s['episodes']} | {s['successes']} | {_pct(s)} | {_oc(s)} |")
        L.append(f"\nPaired on the report episodes (first run): {f0['paired']['only_first']} successes of its own, "
                 f"{f0['paired']['only_second']} of adapter-best's; McNemar p = {f0['paired']['mcnemar_p']:.3g}. "
                 "The DAgger round was added after these report rows had been seen (the failure was diagnosed on a "
                 "validation episode and the moving calibration, but the report rate was known): the report rate "
                 "below has informed one design change, if no choice between models.")
    if "report_controller_best" in R:
        L += ["", "With the learned combined controller (`models/controller-best`, chosen on combined_val by "
                  "`robograft select`) instead of the defined one, the same report episodes:", "",
              "| adapter | episodes | success | rate [95 % CI] | crash / lost / timeout |", "|---|---|---|---|---|"]
        for label, s in R["report_controller_best"].items():
            L.append(f"| {label} | {s['episodes']} | {s['successes']} | {_pct(s)} | {_oc(s)} |")
        if "validation_controller_best" in R:
            L.append("")
            L.append("On the validation episodes (measured after the choice, not used for it): " + "; ".join(
                f"{label} {s['successes']}/{s['episodes']} ({_pct(s)})" for label, s in R["validation_controller_best"].items())
                + ".")
        q = R["report_controller_best_paired"]
        L.append(f"\nPaired: {q['only_first']} successes with adapter-memory only, {q['only_second']} with adapter-best "
                 f"only; McNemar p = {q['mcnemar_p']:.3g}.")
    p = R["paired"]
    L += ["", f"Episode by episode (the same {p['episodes']} seeds): adapter-memory succeeded where adapter-best did "
              f"not in {p['only_first']}, the reverse in {p['only_second']}; exact McNemar p = {p['mcnemar_p']:.3g}.",
          "", "### Does the adapted size saturate near the notebook?", "",
          "The defined approach controller from the 9 approach starts, each adapter driving its own run; at every tick "
          "the Nao sees the notebook, the adapted size beside the geometric adapter's on the same observation and the "
          "Pioneer camera's own view at the Nao's pose (noise-free fraction of the image). Means over the nearest "
          "10 % of those ticks (by camera distance to the notebook's face).", "",
          "| adapter driving | outcomes | ticks | largest adapted size | nearest 10 %: distance up to (m) | adapted | geometric | Pioneer's camera |",
          "|---|---|---|---|---|---|---|---|"]
    for label, t in R["size_trace"].items():
        n = t["nearest_decile"]
        f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        L.append(f"| {label} | {t['outcomes']} | {t['ticks']} | {f(t['max_size'])} | {f(n['distance_max'])} | "
                 f"{f(n['adapted_mean'])} | {f(n['geometric_mean'])} | {f(n['pioneer_eyes_mean'])} |")
    blocks = [("shared", "driven by the baseline, on report starts"),
              ("shared_close", "driven into the notebook by the first-round moving net (before DAgger), on episodes "
                               "of chapter 3's `combined` starts that no training used (indices 10-14; the DAgger "
                               "round drove indices 0-9)")]
    for key, what in blocks:
        if key not in R:
            continue
        sh = R[key]
        L += ["", f"### The adapters on the same observations: {what}", "",
              f"The Nao driven by `{sh['driver']}` ({sh['scenarios']}, indices {sh['indices']}: {sh['episodes']} "
              "episodes; a diagnosis, nothing is chosen on it); every adapter a twin stepping through the same Nao "
              "observations, beside what the Pioneer's detector reports through a Pioneer camera at the Nao's body "
              "pose. *visible agrees*: the share of ticks whose adapted `visible` is the Pioneer's. Then the mean "
              "adapted target size where the Pioneer's camera sees the notebook large, by the Pioneer's size.", ""]
        bins = list(next(iter(sh["adapters"].values()))["target_size_near"])
        L += ["| adapter | ticks | visible agrees: target | obstacle | "
              + " | ".join(f"Pioneer size {b}: adapted (Pioneer; ticks)" for b in bins) + " |",
              "|---|---|---|---|" + "---|" * len(bins)]
        for k, a in sh["adapters"].items():
            cells = []
            for b in bins:
                d = a["target_size_near"][b]
                cells.append("-" if d["adapted_mean"] is None else
                             f"{d['adapted_mean']:.3f} ({d['pioneer_mean']:.3f}; {d['ticks']})")
            L.append(f"| {k} | {a['ticks']} | {a['visible_agrees']['target']:.3f} | {a['visible_agrees']['obstacle']:.3f} | "
                     + " | ".join(cells) + " |")
    L += ["", "![adapted size near the notebook](figures/ch4-memory-size.png)", "", SECTION[1]]
    return "\n".join(L) + "\n"


def patch_doc(md: Path, text: str, marks: tuple = SECTION) -> None:
    """Put `text` (which starts and ends with `marks`) in place of the marked section, or at the end."""
    doc = md.read_text()
    if marks[0] in doc and marks[1] in doc:
        a, b = doc.index(marks[0]), doc.index(marks[1]) + len(marks[1])
        doc = doc[:a] + text.rstrip("\n") + doc[b:]
    else:
        doc = doc.rstrip("\n") + "\n\n" + text
    md.write_text(doc)
    from experiments.common.tables import write_json
    write_json(md)  # docs/chapter4.json: the report's tables as data, kept equal to it
