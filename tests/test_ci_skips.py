"""Under CI=true a skip is an error (tests/conftest.py), so that a package .ci/run failed to
install cannot leave tests out of a green run; outside CI a skip stays a skip, said with -rs."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.core

PROBE = '''
import pytest
pytest.importorskip("no_such_module_here_at_all") if MODULE_SKIP else None

def test_skips():
    pytest.skip("needs a thing")

@pytest.fixture
def fx():
    pytest.skip("a fixture cannot")

def test_fixture_skips(fx):
    pass

@pytest.mark.xfail(reason="known", strict=True)
def test_known():
    assert False

def test_runs():
    pass
'''


def _run(tmp_path, ci: bool, module_skip: bool = False) -> subprocess.CompletedProcess:
    (tmp_path / "test_probe.py").write_text(f"MODULE_SKIP = {module_skip}\n" + PROBE)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci:
        env["CI"] = "true"
    env["PYTHONPATH"] = str(ROOT)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "tests.conftest", "-p", "no:cacheprovider",
                           "--rootdir", str(tmp_path), str(tmp_path / "test_probe.py")],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)


def test_outside_ci_a_skip_is_a_skip_and_says_why(tmp_path):
    r = _run(tmp_path, ci=False)
    assert r.returncode == 0, r.stdout
    assert "2 skipped" in r.stdout and "SKIPPED" in r.stdout and "needs a thing" in r.stdout


def test_under_ci_a_skip_is_an_error(tmp_path):
    r = _run(tmp_path, ci=True)
    assert r.returncode == 1, r.stdout
    assert "1 failed, 1 passed, 1 xfailed, 1 error" in r.stdout, r.stdout
    assert "test_skips skipped under CI=true (Skipped: needs a thing)" in r.stdout
    assert "test_fixture_skips skipped under CI=true (Skipped: a fixture cannot)" in r.stdout


def test_under_ci_a_module_skipped_at_collection_is_an_error(tmp_path):
    r = _run(tmp_path, ci=True, module_skip=True)
    assert r.returncode != 0 and "skipped under CI=true" in r.stdout, r.stdout


def test_ci_installs_what_the_skipping_tests_need():
    run = (ROOT / ".ci" / "run").read_text()
    for pkg in ("docker-compose", "xvfb", "mesa-vulkan-drivers", "openssl", "iproute2"):
        assert f"want+=({pkg})" in run, pkg
    assert "|| echo" not in run and "set -euo pipefail" in run  # a failed install fails the run
    assert "CI=true make test" in run
    assert "pytest -q -rs" in (ROOT / "Makefile").read_text()
