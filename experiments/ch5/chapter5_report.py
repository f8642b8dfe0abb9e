"""docs/chapter5.md and its figures, rendered from the results of `robograft migrate`
(docs/chapter5.json): every number on the page is read from the results, and every sentence
that compares numbers is computed from them. The target is the results' `target` (the Nao when
absent): a migration onto another body (`migrate --to omni`) names that body where the thesis's
page names the Nao.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

THESIS_5_1 = {"5": 0.000439, "10": 0.000452, "20": 0.000394, "50": 0.000415, "100": 0.000406, "200": 0.000423}
THESIS_5_2 = {"2": 0.1417, "5": 0.1412, "7": 0.1404}
THESIS_5_3 = {"2": 0.2615, "5": 0.2600, "7": 0.2602}
THESIS_5_4 = {"pioneer_defined": ("81 %", 30), "pioneer_learned": ("87 %", 30), "nao_learned_best": ("78 %", 23)}
METHOD_NAMES = {"model": "model-based (5.3.1)", "euclid": "Euclidean matching (5.3.2 a)",
                "product": "product matching (5.3.2 b)", "effect": "effect matching (ours)",
                "linear": "linear effect matching (ours)", "reach": "reach matching (ours)"}


def _robot_rows(w, cm: dict, key: str, fmt: str, lead=lambda c: "", target: str = "nao") -> None:
    """One table row per robot: its change model's `key` values, each formatted by `fmt`."""
    for robot in ("pioneer", target):
        c = cm.get(robot, {})
        w(f"| {robot} | {lead(c)}" + " | ".join(format(v, fmt) for v in c.get(key, [])) + " |")


def _size_label(m: dict, meth: str, size) -> str:
    """How a chosen candidate of a method is named: its hidden units, 'linear', or what reach matching matched."""
    comps = m[meth]["sizes"][str(size)].get("components")
    if comps:
        return ", ".join(comps)
    return f"{size}h" if size else "linear"


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def _forward_ratio(BP, BN, tg: str, Tn: str) -> str:
    """How much the target's forward changes the adapted size against the Pioneer's forward."""
    ratio = abs(BP[2][0] / BN[2][0]) if BN[2][0] else float("inf")
    if tg == "nao":
        return (f"The Nao's forward changes the adapted size {ratio:.0f} times less than the Pioneer's forward does "
                "(its walk is three times slower)")
    if ratio >= 1:
        return f"The {Tn}'s forward changes the adapted size {ratio:.1f} times less than the Pioneer's forward does"
    return f"The {Tn}'s forward changes the adapted size {1 / ratio:.1f} times more than the Pioneer's forward does"


def _modelled_row(body) -> str:
    """The table row of a body's modelled mapper (services/action_mapper.py), computed from it."""
    from services.action_mapper import make_mapper
    try:
        mm = make_mapper(body)
    except ValueError:  # a body file's name that is not a declared body: its file is not known here
        return "| modelled | - | - | - | - | - |"
    cells = []
    for f, t in ((0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (0.3, -1.0), (0.3, 1.0)):
        c = mm.step({"forward": f, "turn": t})
        cells.append("(" + ", ".join(f"{c[k]:+.2f}" for k in ("forward", "strafe", "turn")) + ")")
    return "| modelled (the Pioneer's conversion at this body's top speeds) | " + " | ".join(cells) + " |"


def _target(r: dict) -> tuple[str, str]:
    """The results' target body: its name and how the page names it (the Nao, Omni)."""
    tg = r.get("target", "nao")
    return tg, tg.capitalize()


def figures(r: dict, fig_dir: Path) -> dict:
    out = {}
    Tn = _target(r)[1]
    f52 = r["mappers"]["figure_5_2"]
    fig = Figure(figsize=(9, 3.4))
    for i, way in enumerate(("forward", "backward")):
        ax = fig.add_subplot(1, 2, i + 1)
        for s, v in f52.items():
            ax.plot(np.arange(len(v[way])) * 0.1, v[way], label=f"FFNN-{s}h")
        ax.set_title(f"moving {way} (command {'+' if way == 'forward' else '-'}1, 0, 0)")
        ax.set_xlabel("s ahead (the model fed its own predictions)")
        ax.set_ylabel("predicted target size")
    fig.axes[0].legend(fontsize=7)
    out["5.2"] = _save(fig, fig_dir / "ch5-fig5.2-forward-model.png")
    for key, metric, name in (("5.3", "euclid", "minimum Euclidean distance"), ("5.4", "product", "maximum product")):
        m = r["mappers"][metric]
        fig = Figure(figsize=(6, 3.4))
        ax = fig.add_subplot(1, 1, 1)
        s = np.array(m["score_sorted"])
        ax.plot(np.arange(len(s)), s, lw=1)
        ax.axhline(m["match"]["mean"], color="k", ls="--", lw=0.8, label=f"mean {m['match']['mean']:.3g} (the cut)")
        if metric == "euclid":
            ax.set_yscale("log")
        else:
            ax.set_yscale("symlog", linthresh=1e-5)
        ax.set_xlabel(f"{Tn} transitions, sorted")
        ax.set_ylabel(name)
        ax.set_title(f"{name} to a Pioneer transition")
        ax.legend(fontsize=8)
        out[key] = _save(fig, fig_dir / f"ch5-fig{key}-{metric}.png")
    fig = Figure(figsize=(11, 3.4))
    panels = [("forward model (5.3.1)", r["mappers"]["forward_model"]["history"])] + \
        [(METHOD_NAMES[m], r["mappers"][m]["history"]) for m in ("model", "euclid", "product", "effect")
         if r["mappers"][m].get("history")]
    for i, (title, h) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        for k, v in h.items():
            if k.endswith("/val"):
                ax.plot(v, lw=0.8, label=k.split("/")[0] + "h")
        ax.set_yscale("log")
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("epoch", fontsize=8)
        if i == 0:
            ax.set_ylabel("validation MSE (standardised)", fontsize=8)
        ax.legend(fontsize=6)
    out["curves"] = _save(fig, fig_dir / "ch5-training.png")
    t = r["table_5_4"]
    fig = Figure(figsize=(8, 0.35 * len(t) + 1))
    ax = fig.add_subplot(1, 1, 1)
    names = list(t)
    rates = [100 * t[n]["rate"] for n in names]
    err = np.array([[100 * (t[n]["rate"] - t[n]["ci95"][0]) for n in names],
                    [100 * (t[n]["ci95"][1] - t[n]["rate"]) for n in names]])
    ax.barh(np.arange(len(names)), rates, xerr=err, color="tab:blue", alpha=0.7)
    ax.set_yticks(np.arange(len(names)), [t[n]["label"] for n in names], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("success % (95 % Wilson interval)")
    out["t5.4"] = _save(fig, fig_dir / "ch5-table5.4.png")
    return out


def _pct(row) -> str:
    lo, hi = row["ci95"]
    return f"{100 * row['rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"


def _f(x, nd=4) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{x:.{nd}g}" if abs(x) < 1e-3 else f"{x:.{nd}f}"


def _gap(a: dict, b: dict, target: bool = True) -> str:
    d = 100 * (b["rate"] - a["rate"])
    overlap = not (a["ci95"][1] < b["ci95"][0] or b["ci95"][1] < a["ci95"][0])
    # The target is the Pioneer's skill carried: at most 5 points below it (above it is carried too).
    where = ("" if not target else "the target met: at least as well as the Pioneer; " if d >= 0 else
             f"{'within' if d >= -5 else 'outside'} the 5-point target; ")
    return f"{d:+.0f} points ({where}the intervals {'overlap' if overlap else 'do not overlap'})"


def write_report(r: dict, docs_dir: Path) -> Path:
    docs_dir = Path(docs_dir)
    figs = figures(r, docs_dir / "figures")
    rel = {k: str(Path(v).relative_to(docs_dir)) for k, v in figs.items()}
    m, t, cfg = r["mappers"], r["table_5_4"], r["config"]
    tg, Tn = _target(r)
    best_path = "models/mapper-best" if tg == "nao" else f"models/{tg}/mapper-best"
    L = []
    w = L.append
    w("# Chapter 5: the action mapper learned from exploration\n" if tg == "nao" else
      f"# Migration onto {tg}: chapter 5's action mappers learned from exploration\n")
    w(f"Generated by `robograft migrate{' --quick' if r['quick'] else ''}` on {r['created']} from "
      "`chapter5.json` beside this file (every number below is read from it). Thesis sections 5.3-5.5.\n")
    w("## What was used for what\n")
    w("| data | used for | never used for |\n|---|---|---|")
    ex = r["exploration"]
    w(f"| exploration, Pioneer: {r['used']['pioneer']} transitions ({ex['pioneer']['total']} recorded, "
      f"{len(ex['pioneer']['rounds'])} round(s)) | training (45 % of the episodes), choosing the epoch and the size "
      "within a method (15 %) | the test errors of tables 5.1-5.3 (40 %) |")
    w(f"| exploration, {Tn} (through adapter `{r['adapter']['adapter']}`): {r['used'][tg]} transitions "
      f"({ex[tg]['total']} recorded) | the same | the same |")
    w(f"| `{cfg['val_scenarios']}`, episodes {cfg['val_indices']} | which method's mapper becomes "
      f"`{best_path}` (closed-loop success, mean over the controllers) | any reported rate |")
    for stem, e in (r.get("envelopes") or {}).items():
        on = e["measured_on"]
        w(f"| `{on['scenarios']}`, episodes {on['indices']}, on the Pioneer ({on['ticks']} ticks) | the input envelope of "
          f"`{e['source']}`, migrated as `{stem}`: " + ", ".join(f"`{f}` in [{a:g}, {b:g}]" for f, (a, b) in e["ranges"].items())
          + " | any reported rate |")
    wd = r["adapter"].get("widened")
    if wd:
        so = wd["selected_on"]
        w(f"| `{so['scenarios']}`, episodes {so['indices']} | which adapter the {Tn} explores and runs through (`--wide`): "
          + ", ".join(f"`{k}` {100 * v:.0f} %" for k, v in so["candidates"].items())
          + f" mean success with the controllers and the modelled mapper; chosen `{wd['chosen']}` | any reported rate |")
    w(f"| `{cfg['report_scenarios']}`, episodes {cfg['report_indices']} | every rate of table 5.4 | any choice |\n")
    w("The thesis collected 6,203 Pioneer and 5,770 Nao pairs; ours are the positions' shares of the same totals"
      + ("" if tg == "nao" else f" (the {tg} collects the Nao's)") + ", "
      "a transition being two consecutive observations that both see the target. Splits are by episode, never by "
      "sample (the thesis split its samples 60/40 in pseudo-random order).\n")
    fm = m["forward_model"]
    w(f"## Table 5.1: forward models of the {Tn} (model-based, 5.3.1)\n")
    w("FFNN (target x, y, size, visible + forward, strafe, turn) -> the observation 0.1 s later; online SGD, "
      f"lr {cfg['mapper']['model_lr']}, {cfg['mapper']['model_epochs']} epochs (compiled per-sample updates, "
      "learning/fastsgd.py), the epoch of lowest validation error kept.\n")
    thesis_col = "thesis" if tg == "nao" else "thesis (the Nao's)"
    w(f"| hidden | test MSE (ours) | {thesis_col} | validation MSE | epoch kept |\n|---|---|---|---|---|")
    for s, v in fm["sizes"].items():
        w(f"| {s} | {_f(v['test_raw'])} | {THESIS_5_1.get(s, '-')} | {_f(v['val_raw'])} | {v['epoch']} |")
    w(f"\nThe converter (figure 5.1) is trained through FFNN-{fm['chosen']}h (lowest validation error). "
      f"![figure 5.2]({rel['5.2']})\n")
    f52 = m["figure_5_2"][str(fm["chosen"])]
    grows = f52["forward"][-1] > f52["forward"][0]
    shrinks = f52["backward"][-1] < f52["backward"][0]
    w(f"Figure 5.2 (ours): started at x = 0, y = -0.2, size 0.1, the chosen model predicts a target size of "
      f"{f52['forward'][-1]:.3f} after 4 s forward ({'growing' if grows else 'not growing'}, as it should) and "
      f"{f52['backward'][-1]:.3f} after 4 s backward ({'shrinking' if shrinks else 'not shrinking'}).\n")
    w("## Tables 5.2 and 5.3: model-free mappers (5.3.2)\n")
    for metric, thesis, title in (("euclid", THESIS_5_2, "5.2: Euclidean metric"), ("product", THESIS_5_3, "5.3: product metric")):
        e = m[metric]
        w(f"### Table {title}\n")
        w(f"{e['kept']} of {e['of']} {Tn} transitions kept (mean {_f(e['match']['mean'])}, sd {_f(e['match']['sd'])}; "
          f"thesis: {'mean 8.849e-4, sd 0.026' if metric == 'euclid' else '4,473 kept'}). "
          f"FFNN decision -> API command, full-batch gradient descent, {cfg['mapper']['mapper_epochs']} epochs. "
          f"![figure {'5.3' if metric == 'euclid' else '5.4'}]({rel['5.3' if metric == 'euclid' else '5.4']})\n")
        w(f"| hidden | test MSE (ours, raw) | {thesis_col} | validation | epoch kept |\n|---|---|---|---|---|")
        for h, v in e["sizes"].items():
            w(f"| {h} | {_f(v.get('test_raw'))} | {thesis.get(h, '-')} | {_f(v.get('val_raw'))} | {v['epoch']} |")
        w("")
    w("## Beyond the thesis: effect matching\n")
    ef = m["effect"]
    cm = ef.get("change_models", {})
    w("A model of the observation *change* over 1 s of a held action for each robot (FFNN, 20 hidden), then a "
      f"converter trained so that the {Tn}'s predicted change under its command equals the Pioneer's predicted change "
      "under the decision, over the Pioneer's visited states, each component (x, y, size) weighted by its spread. "
      "Explained variance of the change on the test episodes (x, y, size): Pioneer "
      f"{', '.join(f'{v:.2f}' for v in cm.get('pioneer', {}).get('r2_test', []))}; {Tn} "
      f"{', '.join(f'{v:.2f}' for v in cm.get(tg, {}).get('r2_test', []))}.\n")
    w("| hidden | test loss (weighted change error) | validation | epoch kept |\n|---|---|---|---|")
    for h, v in ef["sizes"].items():
        w(f"| {h} | {_f(v.get('test'))} | {_f(v.get('val'))} | {v['epoch']} |")
    lin = m.get("linear")
    if lin:
        cmL = lin.get("change_models", {})
        w("\n### Linear effect matching (ours)\n")
        w("Each robot's change over 1 s of a held action, least squares on (action, observation, 1): the action "
          "columns are what an action adds whatever the state. The mapper is the least-effort solution of "
          f"B_{tg} A = B_pioneer, each component in units of its spread on the Pioneer and weighted by the share of "
          f"its change the {Tn}'s actions explain (R^2 below: where the {Tn}'s view moves for other reasons, as y does "
          "while its head follows the target, an effect cannot be matched by acting).\n")
        w("| | windows | R^2 x | R^2 y | R^2 size |\n|---|---|---|---|---|")
        _robot_rows(w, cmL, "r2_train", ".2f", lambda c: f"{c.get('windows', '-')} | ", target=tg)
        A = lin["sizes"]["0"]
        w(f"\nTest error (weighted change error, test episodes): {_f(A.get('test'))}.\n")
        BP, BN = cmL.get("pioneer", {}).get("B"), cmL.get(tg, {}).get("B")
        if BP and BN:
            w(f"What one unit of each action adds over 1 s (linear effect models, x / y / size): the Pioneer's "
              f"forward {' / '.join(f'{row[0]:+.4f}' for row in BP)}, turn {' / '.join(f'{row[1]:+.4f}' for row in BP)}; "
              f"the {Tn}'s forward {' / '.join(f'{row[0]:+.4f}' for row in BN)}, strafe "
              f"{' / '.join(f'{row[1]:+.4f}' for row in BN)}, turn {' / '.join(f'{row[2]:+.4f}' for row in BN)}. "
              + _forward_ratio(BP, BN, tg, Tn) + ", and its turn "
              f"moves x {abs(BN[0][2] / BP[0][1]):.2f} times as much as the Pioneer's turn"
              + (": a mapper learned from these changes can find turning, but hardly forward.\n"
                 if BN[2][0] == 0 or abs(BP[2][0] / BN[2][0]) > 10 else ".\n"))
    rc = m.get("reach")
    if rc:
        cmR = rc.get("change_models", {})
        w("\n### Reach matching (ours)\n")
        w("The same linear effect models, each robot's in units of its own reach: the largest change one unit of "
          f"any one of its actions makes on that component over 1 s. A decision then asks the {Tn} for the same share "
          "of what it can do, instead of the Pioneer's change" + (", which its slower walk cannot make" if tg == "nao" else "")
          + ". Which components "
          "are matched is the candidate; both are compared in closed loop on the validation starts (below), since "
          "their errors (all three components, reach units, test episodes) measure the same thing but say little "
          "about stopping in the band.\n")
        w("| | reach x | reach y | reach size |\n|---|---|---|---|")
        _robot_rows(w, cmR, "reach", ".4f", target=tg)
        w(f"\n| components matched | A: the {Tn}'s forward; strafe; turn, each (per unit of decision forward, per unit of turn) "
          "| test error | validation error |\n"
          "|---|---|---|---|")
        for h, v in rc["sizes"].items():
            A = v.get("A") or []
            w(f"| {', '.join(v.get('components', []))} | " + "; ".join("(" + ", ".join(f"{a:+.2f}" for a in row) + ")"
                                                              for row in A) +
              f" | {_f(v.get('test'))} | {_f(v.get('val'))} |")
    w(f"\nTraining curves: ![training]({rel['curves']})\n")
    w("## What each chosen mapper does\n")
    w("API command (forward, strafe, turn) for a few decisions; the modelled mapper is forward -> forward, "
      "turn -> turn.\n")
    w("| mapper | d=(0,0) | (0.5,0) | (1,0) | (0.3,-1) | (0.3,1) |\n|---|---|---|---|---|---|")
    if tg == "nao":
        w("| modelled (forward -> forward, turn -> turn) | (+0.00, +0.00, +0.00) | (+0.50, +0.00, +0.00) | "
          "(+1.00, +0.00, +0.00) | (+0.30, +0.00, -1.00) | (+0.30, +0.00, +1.00) |")
    else:
        w(_modelled_row(tg))
    for meth in r["per_method"]:
        size = r["per_method"][meth]["size"]
        b = m[meth]["sizes"][str(size)]["behaviour"]
        cells = {tuple(x[:2]): x[2:] for x in b["forward"] + b["turn"]}
        pick = [(0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (0.3, -1.0), (0.3, 1.0)]
        w(f"| {METHOD_NAMES[meth]}, {_size_label(m, meth, size)} | " + " | ".join(
            "(" + ", ".join(f"{v:+.2f}" for v in cells[p]) + ")" if p in cells else "-" for p in pick) + " |")
    w("\n## Choosing mapper-best (validation starts, never reported)\n")
    ctrls = cfg["controllers"]
    w(("Every size of every method" if cfg.get("validate_all_sizes") else
       "Each method's size chosen by its validation error (reach matching: each of its component sets)") +
      ", with each controller, beside the modelled "
      "mapper; the best learned mapper is the method's with the highest mean success.\n")
    w("| mapper | " + " | ".join(f"`{c}`" for c in ctrls) + " | mean |\n|---|" + "---|" * (len(ctrls) + 1))
    for name, v in r["validation"].items():
        mark = " **(chosen)**" if any(r["candidates"][m] == v["model"] for m in r["candidates"]) else ""
        w(f"| `{name}`{mark} | " + " | ".join(_pct(v[c]) for c in ctrls) + f" | {100 * v['mean_rate']:.0f} % |")
    b = r["best"]
    if b.get("ships", True):
        w(f"\n`{best_path}` = {b['method']} (`{Path(b['model']).name}`): it carried the controllers at least "
          "as well as the modelled mapper on these episodes.\n")
    else:
        w(f"\nThe best learned mapper, {b['method']} (`{Path(b['model']).name}`, {100 * r['per_method'][b['method']]['mean_rate']:.0f} %), "
          f"carried the controllers worse than the modelled mapper ({100 * b['modelled_val']:.0f} %) on these episodes, so "
          f"**no learned mapper ships**: `{best_path}` is not written and `robograft up {tg}` / `eval` keep the "
          "modelled mapper by default. Table 5.4 still measures every learned mapper.\n")
    calls = b.get("calls") or {}

    def _call(what: str, c: dict) -> str:
        a, z = c["between"]
        return (f"{what}: {a} {c[a]['successes']}/{c[a]['episodes']} [{100 * c[a]['ci95'][0]:.0f}, "
                f"{100 * c[a]['ci95'][1]:.0f}] against {z} {c[z]['successes']}/{c[z]['episodes']} "
                f"[{100 * c[z]['ci95'][0]:.0f}, {100 * c[z]['ci95'][1]:.0f}] (summed over the controllers): the 95 % "
                "intervals " + ("separate." if c["separated"] else "overlap, so the call is within the noise of these "
                                                                    "episodes."))
    if calls.get("method") or calls.get("ships"):
        w("How close the calls were:\n")
        if calls.get("method"):
            w("- " + _call("the method", calls["method"]))
        if calls.get("ships"):
            w("- " + _call("learned against modelled", calls["ships"]))
        w("")
    w("## Table 5.4: the migration in closed loop\n")
    w(f"`{cfg['report_scenarios']}`, {next(iter(t.values()))['episodes']} seeded episodes a row, 95 % Wilson intervals; "
      "ball side counted over the successful episodes.\n")
    w("| row | success | thesis | crash: ball | crash: notebook | lost | timeout | passed ball right / left |")
    w("|---|---|---|---|---|---|---|---|")
    for name, row in t.items():
        th = THESIS_5_4.get(name)
        k = row["kinds"]
        w(f"| {row['label']} | {_pct(row)} | {f'{th[0]} ({th[1]} runs)' if th else '-'} | {k['crash: ball']} | "
          f"{k['crash: notebook']} | {k['lost']} | {k['timeout']} | {row['passed_right']} / {row['passed_left']} |")
    missing = [n for n in r.get("rows_planned", []) if n not in t]
    if missing:
        w(f"\n**Not measured yet** (the run was stopped; `robograft migrate` again resumes): {', '.join(missing)}.\n")
    w(f"\n![table 5.4]({rel['t5.4']})\n")
    w(f"### The target: the same controller within 5 points on the {Tn} as on the Pioneer\n")
    pairs = [("pioneer_learned", f"{tg}_learned_best"), ("pioneer_defined", f"{tg}_defined_best")]
    for a, b in pairs:
        if a in t and b in t:
            w(f"- {t[b]['label']}: {_pct(t[b])} against {_pct(t[a])} on the Pioneer: {_gap(t[a], t[b])}.")
    if not r["best"].get("ships", True):
        for a, b in (("pioneer_learned", f"{tg}_learned_modelled_mapper"),
                     ("pioneer_defined", f"{tg}_defined_modelled_mapper")):
            if a in t and b in t:
                w(f"- as it ships (no learned mapper shipped: the modelled one), {t[b]['label']}: {_pct(t[b])} "
                  f"against {_pct(t[a])} on the Pioneer: {_gap(t[a], t[b])}.")
    for a, b in ((f"{tg}_learned_modelled_mapper", f"{tg}_learned_best"),
                 (f"{tg}_defined_modelled_mapper", f"{tg}_defined_best")):
        if a in t and b in t:
            w(f"- {t[b]['label']} against the modelled mapper, same adapter and controller: {_gap(t[a], t[b], False)}.")
    w("")
    w("## Time\n")
    w(f"`robograft migrate` took {r['wall_s'] / 60:.1f} min: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in r["stages"].items())
      + f" (exploration {'reused' if any(ex[x].get('reused') for x in ex) else 'recorded in this run'}; "
      + "recording it took " + ", ".join(f"{x} {ex[x].get('wall_s', 0):.0f} s" for x in ex) + ").\n")
    path = docs_dir / "chapter5.md"
    path.write_text("\n".join(L) + "\n")
    return path
