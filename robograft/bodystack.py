"""A stack derived from a body's declaration: what `robograft up BODY` starts when no stacks/BODY.yaml
is written by hand.

The services of a derived stack are the thesis pipeline around the Pioneer's controller: the
simulator and the detector of the body, the gaze where it has a head, the input adapter into the
Pioneer's observation (the geometric one derived from the two declarations by default, any
learned one with `--adapter`), the controller, and the body's modelled action mapper. Every
service that models the body is told which declaration it is (`--kind`), so a body file anywhere
on disk runs as a shipped one does. stacks/*.yaml stay for hand-made stacks (the thesis's two).
"""
from __future__ import annotations

import json
from pathlib import Path

RECORDER = {"name": "recorder", "module": "services.recorder", "args": ["--out", "{run_dir}/{robot}.mcap"],
            "restart": "never", "deadline_s": 10}


def is_body_file(path: Path) -> bool:
    """A YAML file that declares a body (it has `locomotion`), not a stack (`services`)."""
    import yaml
    try:
        d = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return False
    return isinstance(d, dict) and "locomotion" in d and "services" not in d


def stack_for_body(ref: str) -> dict:
    """The stack of the body `ref` (a declared body's name or a body file); raises sim.bodies.BodyError."""
    from sim.bodies import body_path, load_body
    body = load_body(ref)
    kind = str(body_path(ref).resolve()) if Path(ref).suffix in (".yaml", ".yml") else body.name
    k = ["--kind", kind]
    services = [dict(RECORDER), {"name": "detector", "module": "services.detector", "args": list(k)}]
    required = ["recorder", "detector"]
    if body.head:
        services.append({"name": "gaze", "module": "services.gaze", "args": list(k)})
        required.append("gaze")
    services += [
        {"name": "adapter", "module": "services.adapter", "args": ["--model", "{adapter}", *k], "model_arg": "--model"},
        {"name": "controller", "module": "services.controller",
         "args": ["--behaviour", "{behaviour}", "--policy", "{policy}", "--input", "obs_as/pioneer", "--sim-mode", "{mode}"],
         "model_arg": "--policy"},
        {"name": "action_mapper", "module": "services.action_mapper", "args": list(k)},
    ]
    required += ["adapter", "controller", "action_mapper"]
    sim_args = ["--scenarios", "{scenarios}", "--episodes", "{episodes}", "--sim-mode", "{mode}", *k]
    if body.head:
        sim_args += ["--await", "head_cmd"]
    services.append({"name": "simulator", "module": "services.simulator", "restart": "never",
                     "args": sim_args + ["--require", ",".join(required)]})
    return {"robot": body.name, "body": kind, "derived_from": body.source, "defaults": {"adapter": "geometric"},
            "services": services}


def body_defaults(robot: str, controller: str | None = None, models: Path = Path("models")) -> dict | None:
    """What `robograft defaults --to ROBOT` chose on validation (models/<robot>/defaults.json) for
    `controller` (its own choice where it was validated, else the one over every controller),
    when its models are there: {"adapter", "mapper", "selected_on"}; else None."""
    from services.learned import model_exists
    from userfile import UserFileError, refuse_unknown
    path = Path(models) / robot / "defaults.json"
    try:
        d = json.loads(path.read_text())
        refuse_unknown(d, ("adapter", "mapper", "by_controller", "selected_on"), str(path))
        by = d.get("by_controller") or {}
        if not isinstance(by, dict):
            return None
        entry = by.get(str(controller)) or d
        if entry is not d:
            refuse_unknown(entry, ("adapter", "mapper", "selected_on"), f"{path}: by_controller[{controller!r}]")
    except (OSError, ValueError, UserFileError, AttributeError):
        return None
    ok = {"adapter": ("geometric", "geometric-hold"), "mapper": ("modelled",)}
    if all(isinstance(entry.get(k), str) and (entry[k] in ok[k] or model_exists(entry[k])) for k in ok):
        return {"adapter": entry["adapter"], "mapper": entry["mapper"], "selected_on": entry.get("selected_on"),
                "for": str(controller) if entry is not d else "any controller"}
    return None
