"""`robograft models` and `robograft scenarios`: what ships, read from the files themselves.

A model is `models/<name>.pt` + `models/<name>.json`; the JSON says what the net is
(family, sizes, input and output fields), what it was trained on (recordings,
demonstrations, an exploration) and what it was selected on. A scenario set is
`sim/scenarios/<name>.json`; `sim/scenarios/generate.py` says what each set is for.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as v
    try:
        return v("robograft")
    except PackageNotFoundError:
        return "unknown (not installed: pip install -e .)"


# ---- models --------------------------------------------------------------------------------
def model_kind(meta: dict) -> str:
    if meta.get("kind"):
        return str(meta["kind"])
    outs = list(meta.get("output_fields") or [])
    ins = list(meta.get("input_fields") or [])
    if "mapper" in meta or (ins and all(f.startswith("decision.") for f in ins)):
        return "mapper"
    if outs == ["forward", "turn"]:
        return "controller"
    return "model"


def _short(paths: list) -> str:
    names = []
    for p in paths:
        p = str(p).removeprefix("recordings/")
        p = re.sub(r"/[^/]+\.(mcap|json)$", "", p)
        if p not in names:
            names.append(p)
    if not names:
        return "-"
    return names[0] + (f" (+{len(names) - 1})" if len(names) > 1 else "")


def describe_model(meta: dict) -> dict:
    """What a model's JSON says about it, in a few fields."""
    arch = meta.get("arch") or {}
    size = arch.get("n_hidden") or arch.get("n_res") or arch.get("parts")
    net = f"{meta.get('family', '?')}" + (f"-{size}" if size else "")
    training = meta.get("training") or {}
    mapper = meta.get("mapper") or {}
    if mapper:
        trained = "exploration " + _short(list((mapper.get("exploration") or {}).values()))
        selected = f"{mapper.get('method', '?')} matching; epoch on {mapper.get('epoch_selected_on', '?')}"
        err = (mapper.get("errors") or {}).get("test")
    else:
        trained = _short(meta.get("recordings") or [])
        if meta.get("parts") and isinstance(meta["parts"], dict):
            selected = "; ".join(f"{k}: {v.get('from')} by test MSE" for k, v in meta["parts"].items()
                                 if isinstance(v, dict))
        elif training.get("selected_on"):
            selected = f"epoch {training.get('best_epoch', '?')} on the {training['selected_on']} demos"
        elif meta.get("stage"):
            selected = f"{meta['stage']} stage of `robograft lfd`"
        else:
            selected = meta.get("note") or "-"
        err = meta.get("test_mse", meta.get("approach_test_mse"))
    sel = meta.get("selected_on")
    if isinstance(sel, dict) and sel.get("scenarios"):  # a closed-loop choice (select, migrate, adapt-memory)
        idx = sel.get("indices", sel.get("episode_indices"))
        closed = f"closed loop on {sel['scenarios']}" + (f" episodes {list(idx)}" if idx is not None else "")
        selected = closed + ("" if selected in ("-", "") else f"; {selected}")
    env = meta.get("input_envelope")
    envelope = None
    if isinstance(env, dict) and isinstance(env.get("ranges"), dict):
        on = env.get("measured_on") or {}
        envelope = (", ".join(f"{f} {r}" for f, r in env["ranges"].items())
                    + f" (measured on the {on.get('robot', '?')}, {on.get('episodes', '?')} {on.get('scenarios', '?')} episodes)")
    return {"kind": model_kind(meta), "net": net, "behaviour": meta.get("behaviour") or meta.get("object") or "-",
            "inputs": list(meta.get("input_fields") or []), "outputs": list(meta.get("output_fields") or []),
            "trained_on": trained, "selected_on": selected, "test_error": err, "envelope": envelope}


def models(models_dir: Path = Path("models")) -> dict[str, dict]:
    out = {}
    for j in sorted(models_dir.glob("*.json")):
        if not j.with_suffix(".pt").exists():
            continue
        try:
            meta = json.loads(j.read_text())
        except (OSError, ValueError) as e:
            out[j.stem] = {"kind": "?", "net": "?", "behaviour": "-", "inputs": [], "outputs": [],
                           "trained_on": f"unreadable: {e}", "selected_on": "-", "test_error": None}
            continue
        out[j.stem] = describe_model(meta)
    return out


def cmd_models(args) -> int:
    from robograft.errors import UsageError
    found = models(Path(args.models_dir))
    if args.name:
        name = Path(args.name).name.removesuffix(".json").removesuffix(".pt")
        if name not in found:
            raise UsageError(f"no model {args.name!r} in {args.models_dir}/ ({len(found)} there: `robograft models` lists them)")
        d = found[name]
        print(f"{args.models_dir}/{name}: {d['kind']}, {d['net']}, behaviour {d['behaviour']}")
        print(f"  inputs  ({len(d['inputs'])}): {', '.join(d['inputs'])}")
        print(f"  outputs ({len(d['outputs'])}): {', '.join(d['outputs'])}")
        print(f"  trained on: {d['trained_on']}")
        print(f"  selected on: {d['selected_on']}")
        print(f"  test error: {'-' if d['test_error'] is None else format(d['test_error'], '.4g')}")
        if d.get("envelope"):
            print(f"  inputs held in: {d['envelope']}")
        return 0
    if args.kind:
        found = {k: v for k, v in found.items() if v["kind"] == args.kind}
    if not found:
        print(f"no models in {args.models_dir}/" + (f" of kind {args.kind}" if args.kind else ""))
        return 0
    w = max(len(f"{args.models_dir}/{name}") for name in found)
    print(f"{'model':<{w}} {'kind':<10} {'net':<10} {'behaviour':<9} {'in':>3} {'out':>3} {'test err':>9}  "
          f"trained on / selected on")
    for name, d in found.items():
        err = "-" if d["test_error"] is None else f"{d['test_error']:.4g}"
        print(f"{args.models_dir + '/' + name:<{w}} {d['kind']:<10} {d['net']:<10} {d['behaviour']:<9} {len(d['inputs']):>3} "
              f"{len(d['outputs']):>3} {err:>9}  {d['trained_on']} / {d['selected_on']}")
    print(f"{len(found)} models; `robograft models NAME` shows one's fields. Use one with --controller, "
          "--adapter or --mapper models/NAME")
    return 0


# ---- scenarios -----------------------------------------------------------------------------
def set_descriptions() -> dict[str, str]:
    """Each shipped set's one-line purpose, from sim/scenarios/generate.py's docstring."""
    from sim.scenarios import generate
    out: dict[str, str] = {}
    names: list[str] = []
    text: list[str] = []

    def flush():
        for n in names:
            out[n] = " ".join(text)
    for line in (generate.__doc__ or "").splitlines()[1:]:
        if not line.strip():
            flush()
            names, text = [], []
        elif not line[0].isspace():  # "name  what it is" or "name / name" (the text below)
            flush()
            parts = re.split(r"\s{2,}", line.strip(), maxsplit=1)
            names, text = [n.strip() for n in parts[0].split("/")], parts[1:]
        elif names:
            text.append(line.strip())
    flush()
    return {k: v.split(". ")[0].rstrip(".") for k, v in out.items() if v}


def _clip(text: str, n: int) -> str:
    return text if len(text) <= n else text[:n - 3].rsplit(" ", 1)[0] + "..."


def target_behind(s) -> bool:
    """The target lies more than 90 deg off the start heading: it is out of every camera's view."""
    x, y, h = s.start
    bearing = math.atan2(s.target[1] - y, s.target[0] - x)
    return abs(math.atan2(math.sin(bearing - h), math.cos(bearing - h))) > math.pi / 2


def exercises(s) -> str:
    """The controller behaviour a scenario exercises: approach (no ball), avoid (a ball, the
    target behind: only turning away is asked), combined (a ball between start and target)."""
    if s.obstacle is None:
        return "approach"
    return "avoid" if target_behind(s) else "combined"


SUCCESS = {"approach": "in band", "explore": "never"}
"""what the judge counts as a success, by the scenario's `task`"""


def cmd_scenarios(args) -> int:
    from sim.scenario import SCENARIO_DIR, ScenarioError, load
    desc = set_descriptions()
    print(f"{'set':<20} {'n':>3} {'exercises':<17} {'success':<8} {'ball':>4} {'target':>7} {'timeout':>8}  what it is")
    for p in sorted(SCENARIO_DIR.glob("*.json")):
        try:
            ss = load(p)
        except ScenarioError as e:
            print(f"{p.stem:<20} unreadable: {e}")
            continue
        kinds = [k for k in ("approach", "avoid", "combined") if any(exercises(s) == k for s in ss)]
        success = ",".join(sorted({SUCCESS[s.task] for s in ss}))
        behind = sum(target_behind(s) for s in ss)
        seen = "behind" if behind == len(ss) else ("ahead" if behind == 0 else f"{behind} behind")
        touts = sorted({s.timeout_s for s in ss})
        tout = f"{touts[0]:.0f} s" if len(touts) == 1 else f"{touts[0]:.0f}-{touts[-1]:.0f} s"
        print(f"{p.stem:<20} {len(ss):>3} {'+'.join(kinds):<17} {success:<8} {sum(s.obstacle is not None for s in ss):>4} "
              f"{seen:>7} {tout:>8}  {_clip(desc.get(p.stem, '-'), 90)}")
    print("n: scenarios; exercises: the controller behaviour its scenarios ask for (approach: no ball; avoid: a ball "
          "ahead, the target behind; combined: a ball between start and target); success: what the judge counts "
          "(in band: stopped 35-50 % of the image from the target; never: exploration); ball: how many have the "
          "obstacle; target: ahead of the start (in view) or behind it (out of view at the start: the defined "
          "controller never turns to look for it, so such an episode ends lost or crashed). "
          "Use a set with --scenarios NAME, one scenario with --scenarios NAME-OF-IT (e.g. combined-2); "
          "any file of the same form with --scenarios PATH.json")
    return 0


def add_parsers(subparsers) -> None:
    m = subparsers.add_parser("models", help="list the trained models: kind, fields, what each was trained and "
                                             "selected on")
    m.add_argument("name", nargs="?", default=None, help="one model's details (its fields)")
    m.add_argument("--kind", choices=("controller", "adapter", "mapper"), default=None,
                   help="only models of this kind; default: all")
    m.add_argument("--models-dir", default="models", help="where the models are")
    m.set_defaults(fn=cmd_models)
    s = subparsers.add_parser("scenarios", help="list the shipped scenario sets with their counts and tasks")
    s.set_defaults(fn=cmd_scenarios)
