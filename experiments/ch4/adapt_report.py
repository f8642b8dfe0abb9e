"""docs/chapter4.md from a run's results (`robograft adapt`; `--rewrite-doc` from the results
file alone): tables 4.1-4.3, the closed loop, the migration rows, and the notes that do not
depend on the run."""
from __future__ import annotations

import json
import re
from pathlib import Path


# ---- the report -------------------------------------------------------------------------------
def _f(v, nd=4) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def write_report(r: dict, path: Path) -> Path:
    cfg, cc, th = r["config"], r["calibration_config"], r["thesis"]
    c = r["counts"]["target"]
    L = ["# Chapter 4: the input adapter, measured", "",
         "Written by `robograft adapt` from the calibration in "
         f"`{Path(r['files']['target']).parent}` (`robograft calibrate`); numbers in "
         f"`{Path(r['files']['target']).parent / 'adapt-results.json'}`. Thesis values are read from "
         f"`{Path(th.get('source', '-')).name}`.", "",
         "## Setup", "",
         f"* Positions (figure 4.1, `docs/figures/ch4-positions.png`): {c['train_positions']} training (12 in a grid "
         f"{cc['spacing'] * 100:.0f} cm apart + number 13, facing a side wall, where nothing is visible) and "
         f"{c['test_positions']} test positions, for the red notebook (target) and the green ball (obstacle).",
         f"* The Pioneer records {c['pioneer_per_position']} observation(s) a position, 1 s apart; the Nao sweeps "
         f"its head in {cc['sweep_step_deg']} deg steps over pitch {cc['pitch_deg'][0]:+.0f}..{cc['pitch_deg'][1]:+.0f} deg "
         f"and yaw {cc['yaw_deg'][0]:+.0f}..{cc['yaw_deg'][1]:+.0f} deg: {c['nao_per_position']} observations a position "
         "(both ends of each range included; the thesis says 720).",
         f"* Pairs (each Nao observation with the Pioneer's i mod n-th at the same position): "
         f"{c['train_pairs']} training, {c['test_pairs']} test per object (thesis: 9320 and 6480).",
         f"* Adapters: FFNN, tanh hidden layer, Nao (x, y, size, yaw, pitch, visible) -> Pioneer (x, y, size, "
         f"visible); `time` passes through. Online SGD, lr {cfg['lr']}, momentum {cfg['momentum']}, decay "
         f"x{cfg['lr_decay']} an epoch, {cfg['epochs']} epochs, the lowest-test-error epoch kept (the thesis's "
         "selection: the test set picks the epoch, so its error is optimistic). Inputs and outputs centred, "
         "not scaled (raw units).", ""]
    if r["timing"]:
        L += [f"Wall time on this machine: {json.dumps(r['timing'])}.", ""]
    L += ["## Table 4.1: adapter test MSE (x, y, size, visible; 9 test positions)", "",
          "| adapter | target (red notebook) | thesis | obstacle (green ball) | thesis |", "|---|---|---|---|---|"]
    keys = list(r["table41"]["target"])
    for k in keys:
        tv = ov = "-"
        m = re.match(r"FFNN-(\d+)h$", k)
        if m and int(m.group(1)) in (5, 7, 10):
            i = (5, 7, 10).index(int(m.group(1)))
            tv, ov = _f(th["table41"]["target"][i]), _f(th["table41"]["obstacle"][i])
        L.append(f"| {k} | {_f(r['table41']['target'][k])} | {tv} | {_f(r['table41']['obstacle'].get(k))} | {ov} |")
    L += ["", f"Best size by test MSE: target FFNN-{r['best_size']['target']}h, obstacle "
          f"FFNN-{r['best_size']['obstacle']}h (saved side by side as `models/adapter-best`).", ""]
    L += ["Training (thesis mode; seconds per net on this machine):", "",
          "| net | best epoch | train MSE | test MSE | s |", "|---|---|---|---|---|"]
    for k, v in sorted(r["training"].items()):
        L.append(f"| {k} | {v['best_epoch']} | {_f(v['train_mse'])} | {_f(v['test_mse'])} | {v['seconds']} |")
    L += ["", "![training curves](figures/ch4-training.png)", ""]
    names = [("learned on Pioneer", "Learned controller on Pioneer"),
             ("correct adapter, defined", "Nao, correct adapter, original (defined) controller"),
             ("correct adapter, learned", "Nao, correct adapter, learned controller"),
             ("wrong adapter, defined", "Nao, wrong adapter, original controller"),
             ("wrong adapter, learned", "Nao, wrong adapter, learned controller")]
    extra = [("geometric adapter, defined", "Nao, geometric adapter, original controller"),
             ("geometric adapter, learned", "Nao, geometric adapter, learned controller"),
             ("pooled adapter, defined", "Nao, pooled (both objects) adapter, original controller"),
             ("pooled adapter, learned", "Nao, pooled adapter, learned controller"),
             ("identity adapter, defined", "Nao, no adapter (identity), original controller"),
             ("identity adapter, learned", "Nao, no adapter (identity), learned controller")]
    for tno, beh, obj, adj in (("4.2", "approach", "target", "red notebook"), ("4.3", "avoid", "obstacle", "green ball")):
        t = r["tables"][beh]
        tv = th[f"table4{tno[-1]}"]
        L += [f"## Table {tno}: {beh} controller output error ({adj})", "",
              f"Mean over observations of the squared difference (averaged over forward and turn) from the defined "
              f"{beh} controller on the Pioneer's observation at the same position, both outputs clipped to the "
              f"decision's range [-1, 1]; STD across observations; the last column without the clip (the avoid "
              f"behaviour turns at up to 4). Learned controller: `{r['controllers'][beh]}`.", "",
              "| | 13 positions (as the thesis) | STD | thesis | thesis STD | 9 test positions | STD | 13 positions, unclipped |",
              "|---|---|---|---|---|---|---|---|"]
        for i, (k, label) in enumerate(names + extra):
            if k not in t["train13"]:
                continue
            a, b = t["train13"][k], t["test9"][k]
            thv = (_f(tv["error"][i]), _f(tv["std"][i])) if i < len(names) else ("-", "-")
            L.append(f"| {label} | {_f(a['error'])} | {_f(a['std'])} | {thv[0]} | {thv[1]} | {_f(b['error'])} | {_f(b['std'])} "
                     f"| {_f(a['error_unclipped'])} |")
        per = t.get("learned_on_pioneer_by_position")
        if per:
            worst = sorted(per.items(), key=lambda kv: -kv[1])[:3]
            L += ["", "The learned controller on the Pioneer, worst positions: " +
                  ", ".join(f"{n} ({e:.3f})" for n, e in worst) +
                  " (position 13: nothing in view; figure 4.1 for the others)."]
        L.append("")
    loop = r.get("closed_loop")
    if loop:
        L += ["## Closed loop (beyond chapter 4): where the Nao stops", "",
              "The defined approach controller from the 9 approach starts (sim/scenarios/approach.json), in-process, "
              "with the modelled action mapper; the camera's final distance to the notebook's face (mean, min, max) "
              "and the episode judge's outcomes.", "",
              "| run | stop distance (m): mean | min | max | outcomes |", "|---|---|---|---|---|"]
        for k, v in loop.items():
            d = v["stop_distance_m"]
            L.append(f"| {k} | {d[0]:.3f} | {d[1]:.3f} | {d[2]:.3f} | "
                     f"{', '.join(f'{o} {n}' for o, n in sorted(v['outcomes'].items()))} |")
        L += ["", "An adapter gives the controller the size the Pioneer's camera would see, so the Nao stops about "
              "where the Pioneer does (its camera a few cm farther back); without one the Nao stops where its own, "
              "narrower image shows 35-50 %, farther away. The episode's judge (sim/episode.py) scores the approach "
              "band through a virtual Pioneer camera at the robot's body pose, whatever the body.", ""]
    moves = r.get("migration")
    from experiments.common.tables import placeholder
    L += ["## The migration in closed loop (beyond chapter 4): the combined task on the Nao", "",
          "controller-best and adapter-best chosen on `combined_val`, every row on `combined_report` "
          "(`robograft select`, docs/selection.json; the Nao's rows from `robograft migrate`'s table 5.4):", "",
          *placeholder("migration"), ""]
    if moves:
        n_runs = r.get("config", {}).get("migration_runs", "?")
        L += [f"This run's own rows: the Pioneer's combined controllers (approach + avoid with memory, 3.3) on the "
              "combined set "
              f"(sim/scenarios/combined_report.json: the ball between start and notebook, 40 starts and ball positions "
              f"no model was chosen on), {n_runs} seeded episodes per scenario, in-process, the gaze moving the Nao's head and the modelled action mapper acting; the "
              "Pioneer's own runs beside them. Success with its 95 % Wilson interval; crash, lost and timeout "
              "counts.", "",
              "| controller | robot, adapter | episodes | success | 95 % CI | crash / lost / timeout |",
              "|---|---|---|---|---|---|"]
        for v in moves.values():
            o = v["outcomes"]
            L.append(f"| {v['controller']} | {v['run']} | {v['episodes']} | {v['rate']:.0%} | "
                     f"[{v['ci95'][0]:.0%}, {v['ci95'][1]:.0%}] | "
                     f"{o.get('crash', 0)} / {o.get('lost', 0)} / {o.get('timeout', 0)} |")
        L += ["", "The learned adapters pass the Pioneer detector's semantics on (services/adapter.py, `PioneerHold`): "
              "an adapted object is visible only while the Nao sees it, and otherwise holds the last adapted "
              "values, as the Pioneer's detector holds its last seen ones. Without that rule a learned adapter fed "
              "a never-seen ball (all zeros) answered \"visible, ahead\": the defined combined controller "
              "turned away from a ball that was not there and timed out in 9 of 9 approach episodes (with the "
              "rule: 9 of 9 succeed). The geometric adapter keeps its own rule (visible where the Pioneer would "
              "see the object where the Nao last saw it).", ""]
    L += ["## Figure 4.3: the error over the Nao's head angles", "",
          f"Position {cfg['figure_position']} (straight in front of the notebook, facing it), the approach controller. "
          "Thesis: 0.0087 where the Nao sees nothing (its 'outskirts'), 0.00029 at least where it sees the target.", "",
          "| panel | min where seen | median where seen | median where not seen | max | share of angles seen |",
          "|---|---|---|---|---|---|"]
    for k, v in r["figure43"].items():
        L.append(f"| {k} | {_f(v['min_visible'], 5)} | {_f(v['median_visible'], 5)} | {_f(v['median_not_visible'], 5)} | "
                 f"{_f(v['max'])} | {v['visible_fraction']:.2f} |")
    L += ["", "![error landscape](figures/ch4-error-landscape.png)", ""]
    notes = NOTES
    if cfg["epochs"] != 1000:
        notes += (f"* **{cfg['epochs']} epochs, not 1000**: the wall-time budget of this run (about 25 min on a shared "
                  f"2-core machine). At x{cfg['lr_decay']} an epoch the learning rate after epoch {cfg['epochs']} is "
                  f"{cfg['lr_decay'] ** cfg['epochs'] * 100:.2g} % of the start; in a 1000-epoch run on a calibration "
                  "of the same design the epochs kept were 132-395. `robograft adapt` without --epochs runs 1000.\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(L) + "\n" + notes)
    from experiments.common.tables import write_json
    write_json(path, {"timing": r.get("timing")})  # docs/chapter4.json: the tables as data
    return path


NOTES = """
## What differs from the thesis, and why

* **The robots are simulated** (sim/): pinhole cameras with the two robots' fields of view, lens
  distortion, colour response and noise, one colour-blob detector per camera. The differences the
  thesis found between its cameras are modelled, not measured, so the absolute numbers are this
  simulation's.
* **703 observations a position, not 720**: the stated ranges in 2.9 deg steps, both ends included, give
  19 x 37; the thesis's own counts (6480 test points / 9 positions = 720) match no step count over
  those ranges. Where the Nao's shell limits its pitch at large yaw, the head stops at the limit and the
  observation carries the angles it reached.
* **Pairing**: each Nao observation is paired with one Pioneer observation of the same position (the
  i-th with the (i mod n)-th), which gives as many pairs as Nao observations, the thesis's order of
  magnitude (9139 / 6327 here, 9320 / 6480 there).
* **time is not learned**: it passes through from the Nao's observation (the same clock: seconds since
  the Nao last saw the object). The thesis lists time among both robots' outputs but does not say whether
  its adapter learned it.
* **Scaling**: the thesis's pybrain nets saw raw values; here they are centred and not scaled (the
  normalisation's std floor is 1). Scaled to unit variance, lr 0.1 with momentum 0.8 diverges.
* **Epoch selection on the test set**, as the thesis did: the test MSE of table 4.1 is optimistic. The
  modern net (Adam, early stopping on 3 held-out training positions) is selected without the test set.
* **The learned controller** is the one named above each table: another engineer's from models/ when there
  is one, else a quick FFNN-10 learned here from the defined controller's in-process demonstrations.
* **Errors are squared**: the thesis's "mean output error" is read as the mean squared difference of the
  controller's outputs, with its standard deviation across observations.
* **The geometric adapter and the identity rows are not in the thesis**: the geometric adapter is the
  hand-modelled baseline (services/adapter.py: back-projection through the Nao's head and lens, the ball's
  height or the notebook's area for the distance, re-projection into the Pioneer's camera); identity is
  the Nao's own observation fed to the Pioneer's controller.
* **The calibration grid reaches into the approach band**: its nearest row puts the Pioneer's camera 0.45 m
  from the notebook, where the Pioneer stops (35-50 % of its image). A first grid that stopped 10 cm
  short gave adapters as good by table 4.1 that had never seen the sizes at which the controller stops:
  in closed loop they walked the Nao into the notebook, every time. Table 4.1 does not show that.
* **The ball is 10 cm off the grid's middle column**: the avoid behaviour turns away at full strength
  with a direction that flips at the image's middle line; with the ball dead ahead the Pioneer's own
  direction is a coin toss on a pixel of noise, and the table would measure that coin.
* **Outputs clipped to [-1, 1]** before comparing (the decision's documented range, where the Nao's
  mapper clips too): the avoid behaviour's gain of 4 otherwise makes one wrong turn direction cost 32.
* **Visibility is a matter of memory**: the Nao's detector holds the last seen values (with their head
  angles) while the object is out of view; in the sweep the Nao first looks up, so at the start of each
  position it has not yet seen the ball on the floor while the Pioneer, looking down, sees it at once. No
  adapter can know what was never seen: this is most of the obstacle's error.
"""
