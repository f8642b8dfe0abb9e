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
    seen: list[list[float]] = []
    inner = pipe.controller.step

    def step(obs):
        seen.append([float(obs[f.partition(".")[0]][f.partition(".")[2]]) for f in names])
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
    lo, hi = np.quantile(X, 1.0 - quantile, axis=0), np.quantile(X, quantile, axis=0)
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


def cmd_envelope(args) -> int:
    from services.learned import model_exists
    if args.controller == "defined" or not model_exists(args.controller):
        print(f"robograft envelope: --controller must be a learned model (models/NAME with .pt and .json), "
              f"not {args.controller!r}", file=sys.stderr)
        return 2
    out = Path(args.out).with_suffix("") if Path(args.out).suffix in (".pt", ".json") else Path(args.out)
    if out.resolve() == Path(args.controller).with_suffix("").resolve():
        print(f"robograft envelope: --out {out} is the controller itself: write the enveloped copy under "
              "another name", file=sys.stderr)
        return 2
    indices = tuple(int(i) for i in args.indices.split(","))
    t0 = time.monotonic()
    env = measure(args.controller, args.scenarios, indices, args.limit, args.fields, args.quantile,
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


def _indices(s: str) -> str:
    try:
        vals = [int(i) for i in s.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"comma-separated episode numbers are needed, not {s!r}") from None
    if any(v < 0 for v in vals):
        raise argparse.ArgumentTypeError(f"episode numbers are >= 0, not {s!r}")
    return s


def add_parser(sub) -> None:
    from robograft.options import positive_int
    p = sub.add_parser("envelope", help="a learned controller whose inputs are held in the range its own robot fed it "
                                        "(measured on validation episodes)")
    p.add_argument("--controller", default="models/controller-best", help="the learned controller (models/NAME)")
    p.add_argument("--out", default="models/controller-best-env", help="the enveloped copy's stem")
    p.add_argument("--fields", choices=FIELD_SETS, default="time",
                   help="'time': bound the memory inputs (*.time) only; 'all': every input")
    p.add_argument("--quantile", type=_quantile, default=1.0, help="range from quantile 1-q to q (1.0: min to max)")
    p.add_argument("--scenarios", default="combined_val", help="the validation set the range is measured on")
    p.add_argument("--indices", type=_indices, default="0,1,2", help="episode numbers of each scenario")
    p.add_argument("--limit", type=positive_int, default=None, help="the first N scenarios only (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_envelope)
