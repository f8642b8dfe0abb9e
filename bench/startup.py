"""The CLI's start-up: wall time of `robograft --help`, `--version` and `ps`, each a fresh
process, as a user at a shell waits for it (issue 25: `robograft --help` under 0.3 s).

  from bench.startup import bench_startup; bench_startup()
  python -m bench.startup

Runs the installed `robograft` script next to this interpreter (else `python -m robograft`),
each command `runs` times, interleaved so that a burst of load elsewhere falls on all of
them alike; the median is the figure. `ps` runs against an empty runtime directory: no stack
is found, so it is the start-up and the look for run files, no bus. Also which of torch,
OpenCV, the simulator and gymnasium each command imported (none is the point), read from
`python -X importtime`, and the CPU seconds the processes used.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMANDS = (("--help",), ("--version",), ("ps",))
HEAVY = ("torch", "cv2", "sim", "gymnasium")
TARGET_S = 0.3  # `robograft --help`


def _command() -> list[str]:
    script = Path(sys.executable).with_name("robograft")
    return [str(script)] if script.exists() else [sys.executable, "-m", "robograft"]


def _heavy_imports(args: tuple[str, ...], env: dict) -> list[str]:
    """Which of HEAVY `robograft ARGS` imported: the top-level modules `-X importtime` lists."""
    py = [sys.executable, "-X", "importtime", "-m", "robograft", *args]
    r = subprocess.run(py, env=env, capture_output=True, text=True, timeout=120)
    names = {ln.rpartition("|")[2].strip().split(".")[0] for ln in r.stderr.splitlines() if ln.startswith("import time:")}
    return sorted(names & set(HEAVY))


def bench_startup(runs: int = 15) -> dict:
    base = _command()
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "ROBOGRAFT_RUNTIME_DIR": tmp}
        walls: dict[str, list[float]] = {" ".join(c): [] for c in COMMANDS}
        cpu: dict[str, list[float]] = {" ".join(c): [] for c in COMMANDS}
        codes: dict[str, set] = {" ".join(c): set() for c in COMMANDS}
        for _ in range(runs):
            for c in COMMANDS:
                name = " ".join(c)
                before = os.times()
                t = time.perf_counter()
                r = subprocess.run(base + list(c), env=env, capture_output=True, timeout=120)
                walls[name].append(time.perf_counter() - t)
                after = os.times()
                cpu[name].append((after.children_user - before.children_user)
                                 + (after.children_system - before.children_system))
                codes[name].add(r.returncode)
        out = {"command": " ".join([Path(base[0]).name, *base[1:]]), "runs": runs, "target_s": TARGET_S}
        for c in COMMANDS:
            name = " ".join(c)
            w = walls[name]
            out[name] = {"median_s": round(statistics.median(w), 3), "min_s": round(min(w), 3),
                         "max_s": round(max(w), 3), "cpu_median_s": round(statistics.median(cpu[name]), 3),
                         "exit_codes": sorted(codes[name]), "heavy_imports": _heavy_imports(c, env)}
        out["help_within_target"] = out["--help"]["median_s"] <= TARGET_S
    return out


if __name__ == "__main__":
    print(json.dumps(bench_startup(), indent=1))
