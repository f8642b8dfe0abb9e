"""A light CLI: `robograft --help`, `--version` and `ps` start without torch, OpenCV, the
simulator or gymnasium (issue 25, item 5); only a command that needs one imports it."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("torch", "cv2", "sim", "gymnasium")

# Runs the command as `python -m robograft` does, then prints which of HEAVY it imported.
PROBE = """
import json, sys
from robograft.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as e:
    code = e.code
print(json.dumps({"heavy": sorted(m for m in %r if m in sys.modules), "code": code}), file=sys.stderr)
""" % (HEAVY,)


def heavy_imports(*argv: str, tmp_path: Path) -> tuple[list[str], object]:
    env = {"PATH": "/usr/bin:/bin", "ROBOGRAFT_RUNTIME_DIR": str(tmp_path), "HOME": str(tmp_path)}
    r = subprocess.run([sys.executable, "-c", PROBE, *argv], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=120)
    report = json.loads(r.stderr.strip().splitlines()[-1])
    return report["heavy"], report["code"]


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["ps"], ["ps", "--help"]])
def test_the_light_commands_import_no_heavy_library(argv, tmp_path):
    heavy, code = heavy_imports(*argv, tmp_path=tmp_path)
    assert heavy == [], f"robograft {' '.join(argv)} imported {heavy}"
    assert code == (1 if argv == ["ps"] else 0)  # ps: no stack runs in this runtime directory


def test_the_probe_sees_a_heavy_import(tmp_path):
    # `robograft scenarios` reads the scenario sets with the simulator's loader: the probe must see it
    heavy, code = heavy_imports("scenarios", tmp_path=tmp_path)
    assert "sim" in heavy and code == 0


def test_python_m_robograft_runs_the_cli():
    r = subprocess.run([sys.executable, "-m", "robograft", "--version"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("robograft ")
