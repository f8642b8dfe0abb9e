"""What the CLI checks before it starts anything, and the words for what goes wrong.

Every check raises :class:`UsageError` (exit 2: an argument is wrong) or :class:`NotRunning`
(exit 1: nothing answers where the command looked) with a message that says what was wrong
and what to do. `robograft.cli.main` prints them as one line, never as a traceback, and
turns the errors of the libraries below us (zenoh's, a missing file) into the same words
with :func:`explain`.
"""
from __future__ import annotations

import difflib
import re
import socket
from pathlib import Path

# The endpoint checks and the two error words live in the leaf robograft.endpoints (the launcher,
# the access control and the run files need them without this module's pre-run checks).
from robograft.endpoints import (ENDPOINT_FORM, NotRunning, UsageError, check_connect,  # noqa: F401 - the CLI's words
                                 check_listen, parse_endpoint)
from robograft.runspec import RunSpec


# ---- the viewer ----------------------------------------------------------------------------
def check_viewer(url: str, flag: str = "--rerun connect") -> None:
    """A Rerun viewer listens at `url` (rerun+http://HOST:PORT/proxy): else the services
    would stream into nothing."""
    from urllib.parse import urlparse
    u = urlparse(url.removeprefix("rerun+"))
    try:
        with socket.create_connection((u.hostname or "127.0.0.1", u.port or 9876), timeout=2.0):
            return
    except OSError:
        raise UsageError(f"{flag}: no Rerun viewer listens at {u.hostname}:{u.port}; start one first "
                         "(`.venv/bin/rerun` in another terminal), or record with --rerun save") from None


# ---- names -------------------------------------------------------------------------------
def check_model(value: str | None, flag: str, what: str, builtins: tuple[str, ...], models_dir: str = "models") -> None:
    """`value` is one of `builtins` or names a .pt/.json model pair; else says which exist."""
    if value is None or value in builtins:
        return
    if "," in value:  # an adapter of two nets, one per object
        for part in value.split(","):
            check_model(part, flag, what, (), models_dir)
        return
    p = Path(value)
    if p.suffix in (".pt", ".json"):
        p = p.with_suffix("")
    if p.with_suffix(".json").exists() and p.with_suffix(".pt").exists():
        return
    hints = []
    local = Path(models_dir) / p.name
    if local.with_suffix(".json").exists() and local.with_suffix(".pt").exists():
        hints.append(f"did you mean {flag} {local}?")
    else:
        names = sorted(q.stem for q in Path(models_dir).glob("*.json") if q.with_suffix(".pt").exists())
        close = difflib.get_close_matches(p.name, names, n=3, cutoff=0.5)
        if close:
            hints.append("close: " + ", ".join(f"{models_dir}/{c}" for c in close))
    choices = " or ".join(repr(b) for b in builtins)
    hints.append(f"{flag} takes {choices} or {models_dir}/NAME; `robograft models` lists them")
    raise UsageError(f"{flag} {value!r}: no {what} model there (expected {p}.pt and {p}.json); " + "; ".join(hints))


def check_stack(name: str, flag: str = "robot") -> dict:
    """The stack file for `name` (stacks/<name>.yaml or a path), or the known names."""
    from robograft.launcher import StackError, load_stack
    try:
        return load_stack(name)
    except StackError as e:
        raise UsageError(f"{flag} {name!r}: {e}") from None


def check_scenarios(name: str, flag: str = "--scenarios") -> int:
    """How many scenarios `name` holds; a shipped set's name or a valid file, else why not."""
    from sim.scenario import ScenarioError, load
    try:
        return len(load(name))
    except ScenarioError as e:
        raise UsageError(f"{flag}: {e}; `robograft scenarios` lists the shipped sets") from None


def check_writable(path: str | Path, flag: str) -> None:
    """`path` can be made and written: the nearest directory of it that exists is writable
    (a run must not end, after an hour, unable to write what it measured)."""
    import os
    p = Path(path).resolve()
    here = p if p.is_dir() else p.parent
    while not here.exists():
        here = here.parent
    if not here.is_dir() or not os.access(here, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: cannot write under {here}; pick a place you can write")


def check_run_dir_free(run_dir, services: list[str], flag: str = "--run-dir") -> None:
    """No running stack writes the recordings or logs of any of `services` into `run_dir` (two
    recorders in one directory overwrite each other). Parts of one stack on several hosts
    (`up --only`) may share one: their services differ."""
    from robograft.runs import live_runs
    mine = Path(run_dir).resolve()
    for r in live_runs():
        both = sorted(set(r.services) & set(services))
        if Path(r.run_dir) == mine and both:
            raise UsageError(f"{flag} {run_dir}: the running stack {r.describe()} writes there ({', '.join(both)}); "
                             "pick another")


def check_run_args(spec: RunSpec) -> None:
    """Everything `up` and `eval` are given (robograft.runspec.RunSpec), checked before a process starts."""
    from robograft.hosts import check_only
    spec_file = check_stack(spec.stack, "robot" if spec.cmd == "eval" else "stack")
    # the services this launcher starts (`up --only`: a part of a stack; the rest, and their
    # models, are on other hosts)
    part = set(check_only(spec_file, None if spec.in_process else spec.only))
    check_scenarios(spec.scenarios)
    if "controller" in part:
        check_model(spec.controller, "--controller", "controller",
                    ("defined",))
    if "adapter" in part:
        check_model(spec.adapter, "--adapter", "input adapter", ("geometric", "geometric-hold", "identity"))
    if "action_mapper" in part:
        check_model(spec.mapper, "--mapper", "action mapper", ("modelled",))
    if spec.json:
        check_writable(spec.json, "--json")
    if not spec.in_process:
        if spec.run_dir:
            check_writable(spec.run_dir, "--run-dir")
            check_run_dir_free(spec.run_dir, sorted(part))
        if spec.connect:
            # A router elsewhere, which this part waits for (it may start after it, as containers
            # do); --listen is where this part's peers listen.
            parse_endpoint(spec.connect, "--connect")
            if spec.listen:
                parse_endpoint(spec.listen, "--listen", any_port=True)
        else:
            from bus_schema import DEFAULT_ENDPOINT
            check_listen(spec.listen or DEFAULT_ENDPOINT)
        if spec.rerun == "connect":
            from robograft.launcher import Stack
            check_viewer(Stack.rerun_url)


# ---- errors of the libraries below us ----------------------------------------------------
def zenoh_words(text: str) -> str:
    """A zenoh error without the Rust source locations and wrappers it carries."""
    text = re.sub(r"\s*at /\S+?\.rs:\d+\.?", "", text)
    m = re.search(r'msg: "([^"]*)"', text)
    if m:
        text = m.group(1)
    return re.sub(r"Single\(([^()]*)\)", r"\1", text).strip().rstrip(".!").strip()


def explain(e: BaseException) -> tuple[str, int] | None:
    """(message, exit code) for an error a user can cause and fix; None for a real bug."""
    text = str(e)
    name = type(e).__name__
    if name == "ZError" or type(e).__module__.startswith("zenoh"):
        text = zenoh_words(text)
        if "Address already in use" in text or "EADDRINUSE" in text:
            return f"the router cannot listen: {text}. Pick a free port with --listen {ENDPOINT_FORM}", 2
        if "Unable to connect" in text or "connect" in text.lower():
            return (f"cannot reach the router ({text}): no stack runs there; `robograft ps` lists the "
                    "running ones"), 1
        if "json5" in text.lower() or "endpoint" in text.lower() or "locator" in text.lower():
            return f"zenoh refused the configuration ({text}): endpoints have the form {ENDPOINT_FORM}", 2
        return f"zenoh: {text}", 1
    if isinstance(e, OSError) and e.filename is not None:  # a path that is not there, not ours, a full disk
        return f"{e.filename}: {(e.strerror or text).lower()}", 2 if isinstance(e, FileNotFoundError) else 1
    if isinstance(e, FileNotFoundError):  # ours, with its words (services.learned.resolve_model)
        return text, 2
    if isinstance(e, (UsageError, NotRunning)):
        return text, e.exit_code
    return None
