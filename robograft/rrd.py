"""Rerun recordings: the rerun binary the rerun-sdk wheel ships, and the per-service .rrd files
of a run merged into one (the launcher does at a run's end)."""
from __future__ import annotations

import subprocess
from pathlib import Path

from robograft.stackfile import StackError


def rerun_binary() -> str:
    import rerun_cli
    return str(Path(rerun_cli.__file__).parent / "rerun")


def merge_rrd(src_dir: Path, out: Path) -> str | None:
    """The per-service .rrd files (and the blueprint) of `src_dir` merged into one recording
    in `out`; the sources are removed once it is written (kept if that fails)."""
    src_dir = Path(src_dir)
    files = sorted(str(p) for p in src_dir.glob("*.rrd"))
    if not files:
        return None
    files += sorted(str(p) for p in src_dir.glob("*.rbl"))
    # `optimize` merges and compacts the many small chunks the services flushed (half the bytes).
    r = subprocess.run([rerun_binary(), "rrd", "optimize", *files, "-o", str(out)], capture_output=True, text=True)
    if r.returncode != 0:
        raise StackError(f"rerun rrd optimize failed (the sources are kept in {src_dir}): {r.stderr.strip()[-500:]}")
    for f in files:
        Path(f).unlink()
    try:
        src_dir.rmdir()
    except OSError:  # something else in it: left alone
        pass
    return str(out)
