"""Every file a user writes refuses an unknown key, naming the file, the key and the known
keys (closest first): one property test per format, all through `userfile`.

Formats: scenario files (top level and each scenario, the presenter's windows), stack files
(top level, each service, its restart map; `robograft compose` reads the same), model .json
metadata (top level and a composite's parts), a role's credentials file (access), a `drive`
script's steps. Body files (sim/bodies) go through the same `refuse_unknown`: tests/test_bodies.py.
"""
from __future__ import annotations

import json
import shutil

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from userfile import UnknownKeyError, closest_first

KEYS = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=14)
PROPERTY = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def refused(e, key: str, where: str, known) -> None:
    """The refusal names where, the key, and every known key, the closest first."""
    assert isinstance(e, UnknownKeyError) and isinstance(e, ValueError)
    assert e.key == key and where in e.where and sorted(e.known) == sorted(known)
    assert f"unknown key {key!r}" in str(e) and str(e).endswith("known keys: " + ", ".join(e.known))


# ---- scenario files ---------------------------------------------------------------------------
GOOD = {"name": "s1", "start": [0.0, 0.0, 0.0], "target": [1.6, 0.0, 3.1416], "obstacle": None,
        "seed": 1, "timeout_s": 5.0}


@PROPERTY
@given(key=KEYS, top=st.booleans())
def test_a_scenario_file_refuses_an_unknown_key(tmp_path, key, top):
    from sim.scenario import FILE_KEYS, SCENARIO_KEYS, ScenarioError, load
    known = FILE_KEYS if top else SCENARIO_KEYS
    if key in known:
        return
    d = {"scenarios": [GOOD], key: 1} if top else {"scenarios": [GOOD, {**GOOD, "name": "s2", key: [0.8, 0.0]}]}
    p = tmp_path / "mine.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ScenarioError) as e:  # what the CLI's checks catch
        load(p)
    refused(e.value, key, "mine.json" if top else "mine.json: scenarios[1]", known)


def test_the_issues_typo_is_named():
    from sim.scenario import ScenarioError, parse
    with pytest.raises(ScenarioError, match=r"x.json: scenarios\[0\]: unknown key 'obstacles' \(did you mean 'obstacle'\?\)"):
        parse({"scenarios": [{**GOOD, "obstacles": [0.8, 0.0]}]}, "x.json")
    assert parse({"scenarios": [GOOD]})[0].name == "s1"


@PROPERTY
@given(key=KEYS)
def test_a_presenter_window_refuses_an_unknown_key(key):
    from services.presenter import WINDOW_KEYS, check_script
    if key in WINDOW_KEYS:
        return
    with pytest.raises(UnknownKeyError) as e:
        check_script([{"from": 0.0, "to": 1.0}, {"from": 1.0, "to": 2.0, key: 0.1}], "demo.json: s1")
    refused(e.value, key, "demo.json: s1: presenter window", WINDOW_KEYS)


# ---- stack files ------------------------------------------------------------------------------
def _stack(tmp_path, **change) -> str:
    from robograft.launcher import STACK_DIR
    d = yaml.safe_load((STACK_DIR / "pioneer.yaml").read_text())
    for where, (k, v) in change.items():
        (d if where == "top" else next(s for s in d["services"] if s["name"] == where) if where != "restart"
         else next(s for s in d["services"] if s["name"] == "controller").setdefault("restart", {}))[k] = v
    p = tmp_path / "mine.yaml"
    p.write_text(yaml.safe_dump(d))
    return str(p)


@PROPERTY
@given(key=KEYS, where=st.sampled_from(["top", "controller", "restart"]))
def test_a_stack_file_refuses_an_unknown_key(tmp_path, key, where):
    from robograft.launcher import SERVICE_KEYS, STACK_KEYS, StackError, load_stack
    known = {"top": STACK_KEYS, "controller": SERVICE_KEYS,
             "restart": ("policy", "backoff_s", "limit", "window_s")}[where]
    if key in known:
        return
    with pytest.raises(StackError) as e:
        load_stack(_stack(tmp_path, **{where: (key, "never")}))
    if where == "restart":  # read by the supervisor's RestartPolicy; load_stack says it as a StackError
        assert f"mine.yaml: service controller: restart: unknown key {key!r}" in str(e.value)
        assert str(e.value).endswith("known keys: " + ", ".join(closest_first(key, known)))
    else:
        refused(e.value, key, {"top": "mine.yaml", "controller": "mine.yaml: services[2] (controller)"}[where], known)


def test_a_stack_default_that_fills_no_placeholder_is_refused(tmp_path):
    from robograft.launcher import STACK_DIR, StackError, load_stack
    d = yaml.safe_load((STACK_DIR / "nao.yaml").read_text())
    assert load_stack("nao")["defaults"] == {"mapper": "modelled"}
    d["defaults"] = {"maper": "modelled"}
    p = tmp_path / "mine.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(StackError, match=r"mine.yaml: defaults: unknown key 'maper' \(did you mean 'mapper'\?\)"):
        load_stack(str(p))


def test_the_issues_stack_typo_is_named_and_compose_refuses_it_too(tmp_path):
    from robograft.compose import render
    from robograft.launcher import StackError, load_stack
    p = _stack(tmp_path, controller=("restrat", "never"))
    with pytest.raises(StackError, match=r"unknown key 'restrat' \(did you mean 'restart'\?\)"):
        load_stack(p)
    with pytest.raises(StackError, match="restrat"):
        render(p)
    assert load_stack("pioneer")["robot"] == "pioneer"


# ---- model metadata ---------------------------------------------------------------------------
@PROPERTY
@given(key=KEYS, part=st.booleans())
def test_a_model_file_refuses_an_unknown_key(tmp_path, key, part):
    from learning.policy import MODEL_KEYS, PART_KEYS, load_policy
    known = PART_KEYS if part else MODEL_KEYS
    if key in known:
        return
    src = "models/controller-best" if part else "models/mapper-via-wide"
    stem = tmp_path / "mine"
    shutil.copy(f"{src}.pt", f"{stem}.pt")
    meta = json.loads(open(f"{src}.json").read())
    if part:
        assert meta["family"] in ("sum", "concat")
        meta["parts"][0][key] = 1
    else:
        meta[key] = 1
    (tmp_path / "mine.json").write_text(json.dumps(meta))
    with pytest.raises(UnknownKeyError) as e:
        load_policy(stem)
    refused(e.value, key, "mine.json: parts[0]" if part else "mine.json", known)


def test_a_model_is_not_saved_with_an_undeclared_key(tmp_path):
    from learning.policy import load_policy, save_policy
    pol = load_policy("models/mapper-via-wide")
    with pytest.raises(UnknownKeyError, match="unknown key 'behavior' \\(did you mean 'behaviour'\\?\\)"):
        save_policy(pol, tmp_path / "m", {"behavior": "approach"})
    save_policy(pol, tmp_path / "m", {"behaviour": "approach"})
    assert load_policy(tmp_path / "m").meta["behaviour"] == "approach"


# ---- access: a role's credentials file ---------------------------------------------------------
@PROPERTY
@given(key=KEYS)
def test_a_credentials_file_refuses_an_unknown_key(tmp_path, key):
    from services.runtime import session_credentials
    if key in ("user", "password"):
        return
    p = tmp_path / "controller.json"
    p.write_text(json.dumps({"user": "u", "password": "p", key: "x"}))
    with pytest.raises(UnknownKeyError) as e:
        session_credentials(p)
    refused(e.value, key, "controller.json", ("user", "password"))


# ---- drive scripts ------------------------------------------------------------------------------
@PROPERTY
@given(key=KEYS)
def test_a_drive_script_refuses_an_unknown_key(tmp_path, key):
    from robograft.drive import DriveError, load_script
    if key in ("cmd", "seconds"):
        return
    p = tmp_path / "script.json"
    p.write_text(json.dumps([{"cmd": [0.1, 0.0], "seconds": 1}, {"cmd": [0.1, 0.0], "seconds": 1, key: 0}]))
    with pytest.raises(DriveError) as e:
        load_script("pioneer", str(p))
    assert f"step 1: unknown key {key!r}" in str(e.value) and "known keys: " in str(e.value)


# ---- a future format -------------------------------------------------------------------------
# Modules of the product that parse JSON or YAML without userfile: none reads a file a user
# writes. A new loader elsewhere fails the test below until it goes through userfile (or is
# added here with why).
READS_ONLY_OURS = {
    "robograft/runs.py": "the run file `up` writes for ps and swap",
    "robograft/catalog.py": "lists models' metadata; learning.policy refuses its unknown keys when a model loads",
    "robograft/cli.py": "a migrate results file and the models' selected_on, both written by procedures",
    "robograft/bodystack.py": "tells a body file from a stack file (sim.bodies loads it through userfile); "
                              "models/<body>/defaults.json goes through userfile.refuse_unknown",
    "robograft/lerobot_io.py": "a LeRobot dataset's meta/info.json is lerobot's format, not ours (its features are "
                               "checked against the body by name); spec.json and the bridge's answer are written by "
                               "this module and robograft/lerobot_env/bridge.py",
    "robograft/lerobot_env/bridge.py": "spec.json, written for it by robograft/lerobot_io.py",
    "robograft/chaos.py": "the lines of its own monitor (monitor.jsonl), written by the same module",
}


def test_every_loader_of_the_product_goes_through_userfile():
    import ast
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent
    loads = {("json", "loads"), ("json", "load"), ("yaml", "safe_load"), ("yaml", "load"), ("msgspec.json", "decode")}
    wrong = []
    for floor in ("sim", "bus_schema", "learning", "services", "robograft"):
        for path in sorted((root / floor).rglob("*.py")):
            tree = ast.parse(path.read_text())
            calls = {(ast.unparse(n.func.value), n.func.attr) for n in ast.walk(tree)
                     if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
            uses = any(isinstance(n, ast.ImportFrom) and n.module == "userfile" for n in ast.walk(tree))
            rel = str(path.relative_to(root))
            if calls & loads and not uses and rel not in READS_ONLY_OURS and "scenarios/generate" not in rel:
                wrong.append(rel)
    assert not wrong, f"these parse JSON/YAML without userfile (a user's file must refuse unknown keys): {wrong}"


# ---- body files ---------------------------------------------------------------------------------
@PROPERTY
@given(key=KEYS, where=st.sampled_from(["top", "locomotion", "camera"]))
def test_a_body_file_refuses_an_unknown_key(key, where):
    from sim.bodies import BODY_DIR, BodyError, parse_body
    bodies = {n: yaml.safe_load((BODY_DIR / f"{n}.yaml").read_text()) for n in ("pioneer", "nao", "omni")}
    d = bodies["nao"]
    part = d if where == "top" else d[where]
    # keys any body may have there (a known key absent from this file is no unknown one)
    known_anywhere = {k for b in bodies.values() for k in (b if where == "top" else b.get(where) or {})}
    if key in known_anywhere | {"name", "description", "head", "detector"}:
        return
    part[key] = 1
    with pytest.raises(BodyError) as e:
        parse_body(d, "mine.yaml")
    assert isinstance(e.value, UnknownKeyError) and e.value.key == key
    assert e.value.where == "mine.yaml" if where == "top" else e.value.where.startswith(f"mine.yaml: {where}")
    assert f"unknown key {key!r}" in str(e.value) and str(e.value).endswith("known keys: " + ", ".join(e.value.known))
