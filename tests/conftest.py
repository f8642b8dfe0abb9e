import inspect
import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
# Tests import helpers as `tests.conftest`; make that this very module, so the port register
# below is one register whoever imports it.
sys.modules.setdefault("tests.conftest", sys.modules[__name__])


_BUS_USED = set()  # the tests that took a router port
_CURRENT = []  # the test being run


def free_port() -> int:
    from robograft.launcher import free_port as free
    _BUS_USED.update(_CURRENT)
    return free()


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


def write_scenarios(path: Path, names: list[str], source: str = "approach") -> Path:
    from sim import scenario
    chosen = [s.to_dict() for s in scenario.load(source) if s.name in names]
    assert len(chosen) == len(names), f"unknown scenario among {names}"
    path.write_text(json.dumps({"scenarios": chosen}))
    return path


def kill_new_standby(st, prefix: str, timeout: float = 20.0) -> bool:
    """Kill the first live process of `st` whose instance starts with `prefix` (a swap's new
    standby) as soon as it appears; for testing that a swap survives its death."""
    import time
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        for inst, p in list(st.procs.items()):
            if inst.startswith(prefix) and p.popen.poll() is None:
                p.popen.kill()
                return True
        time.sleep(0.005)  # watching for the process to appear
    return False


def start_tapped(st, make_tap):
    """Start stack `st` with an observer (`make_tap(session)`) attached before the simulator
    starts, so that it sees tick 0; returns the observer."""
    taps = []
    st.start(before_simulator=lambda: taps.append(make_tap(st.session)))
    return taps[0]


def pytest_configure(config):
    config.addinivalue_line("markers", "chaos: the short `robograft chaos` run across three namespaces (minutes); "
                                       "`make test` leaves it out while it still finds the open defects of "
                                       "docs/chaos.md (a Nao realtime round that stalls after a fault), `make chaos` runs it")
    config.addinivalue_line("markers", "bus: starts a router, services or stacks as real processes (slower)")
    config.addinivalue_line("markers", "core: pure cores, nets and files, no bus: `pytest -m core` runs them alone in seconds")
    config.addinivalue_line("markers", "reproduce: a procedure run end to end at its quick budget, minutes: the one "
                                       "`robograft reproduce --quick` of the session (the fixture `reproduce_quick`) "
                                       "or `migrate --quick --to omni`; `-m 'not reproduce'` leaves them out")


@pytest.fixture
def option_error(capsys):
    """Run the CLI with a bad option value: it must exit 2 naming the option."""
    from robograft.cli import main

    def check(argv: list[str], flag: str) -> None:
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        assert flag in capsys.readouterr().err
    return check


def shipped_files() -> dict:
    """Every file under docs/ and models/ with its size, mtime and hash."""
    import hashlib
    return {str(p.relative_to(ROOT)): (p.stat().st_size, p.stat().st_mtime_ns,
                                       hashlib.sha256(p.read_bytes()).hexdigest())
            for d in ("docs", "models") for p in sorted((ROOT / d).rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def reproduce_quick(tmp_path_factory):
    """`robograft reproduce --quick` once for the session, its root in a temporary directory and
    run from an empty one (a path a stage did not get from reproduce would land there): the
    per-stage quick tests (tests/test_lfd.py, test_migrate.py) and tests/test_reproduction.py
    assert on its outputs instead of running their stage again. Returns the root, that working
    directory, the process's result and docs/ and models/ as they were before it."""
    import subprocess
    from types import SimpleNamespace
    base = tmp_path_factory.mktemp("reproduce-quick")
    root, cwd = base / "quick", base / "cwd"
    cwd.mkdir()
    before = shipped_files()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "robograft.cli", "reproduce", "--quick", "--scratch", str(root),
                        "--no-progress"], capture_output=True, text=True, timeout=1000, env=env, cwd=cwd)
    return SimpleNamespace(root=root, docs=root / "docs", models=root / "models", cwd=cwd, result=r,
                           shipped_before=before)


def _shared_setup(item) -> str | None:
    """The xdist group of a test whose setup is shared with others: `reproduce` for the users of
    the session's `reproduce_quick`, the module for a test taking one of its module's
    module-scoped fixtures. `make test` runs the suite on two workers with `--dist loadgroup`,
    and a group stays on one worker, so a shared setup still runs once; other tests spread one
    by one."""
    names = getattr(item, "fixturenames", ())
    if "reproduce_quick" in names:
        return "reproduce"
    info = getattr(item, "_fixtureinfo", None)
    for name in names:
        for fd in (info.name2fixturedefs.get(name, ()) if info is not None else ()):
            if fd.scope != "function" and Path(inspect.getfile(fd.func)).resolve().is_relative_to(ROOT / "tests"):
                return item.module.__name__
    return None


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook reads the groups
def pytest_collection_modifyitems(config, items):
    """A test marked `bus` (or taking the `endpoint` fixture) is a bus test; every other test
    is a core test. `_markers_hold` below fails a core test that takes a port after all."""
    for item in items:
        group = _shared_setup(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
        if "reproduce_quick" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.reproduce)
            item.add_marker(pytest.mark.bus)  # its stages record demonstrations and explorations over the bus
            item.add_marker(pytest.mark.timeout(1200))  # the run is in the first such test's setup
        if "endpoint" in getattr(item, "fixturenames", ()) or item.get_closest_marker("bus"):
            item.add_marker(pytest.mark.bus)
        else:
            item.add_marker(pytest.mark.core)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    _CURRENT[:] = [item]


CI_MAY_SKIP: dict[str, str] = {}
"""node id (or its prefix, a file or a test without its parameters) -> why CI may skip it.
Empty: CI (.ci/run) installs what every test needs, so any skip there is something missing."""


def ci_skip_allowed(nodeid: str) -> str | None:
    """Why CI may skip `nodeid`, or None."""
    for k, why in CI_MAY_SKIP.items():
        if nodeid == k or nodeid.startswith(k + "[") or nodeid.startswith(k + "::"):
            return why
    return None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Every router port of the suite comes from `free_port`: a core test that takes one
    (itself or through its fixtures) is mislabelled and fails, so `-m core` stays bus-free.
    Under CI=true, a skip (of a test not in CI_MAY_SKIP) is an error: a package CI failed
    to install must not leave tests out of a green run."""
    outcome = yield
    rep = outcome.get_result()
    if rep.when == "teardown" and item in _BUS_USED and item.get_closest_marker("bus") is None:
        rep.outcome = "failed"
        rep.longrepr = f"{item.nodeid} uses the bus (it took a port): mark it @pytest.mark.bus"
    if (os.environ.get("CI") == "true" and rep.skipped and not hasattr(rep, "wasxfail")
            and ci_skip_allowed(item.nodeid) is None):
        reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
        rep.outcome = "failed"
        rep.longrepr = (f"{item.nodeid} skipped under CI=true ({reason}): CI is meant to run it. Install what it "
                        "needs in .ci/run, or add it to CI_MAY_SKIP in tests/conftest.py with the reason")


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    """A whole module skipped at collection (`pytest.skip(allow_module_level=True)`) is, under
    CI=true, an error as a test's skip is."""
    outcome = yield
    rep = outcome.get_result()
    if os.environ.get("CI") == "true" and rep.skipped and ci_skip_allowed(rep.nodeid) is None:
        reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
        rep.outcome = "failed"
        rep.longrepr = f"{rep.nodeid} skipped under CI=true ({reason}): CI is meant to run it"
