"""Runs: the stacks running now (a run file each) and the recordings of runs past.

`robograft up` (and `eval` over the bus) writes one small JSON run file while its stack
runs — robot, stack, the router's endpoint, its pid, when it started, its run directory and
its services — into the runtime directory (``$ROBOGRAFT_RUNTIME_DIR``, else
``$XDG_RUNTIME_DIR/robograft``, else ``robograft-<uid>`` in the temporary directory), and
removes it at exit. `ps` and `swap` read them to find the running stacks without flags; a
file whose pid is gone (a launcher killed by SIGKILL) is stale, and is removed when seen.

`robograft runs` lists recordings/ with sizes; `--clean` removes finished runs.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

RUNTIME_ENV = "ROBOGRAFT_RUNTIME_DIR"


def runtime_dir() -> Path:
    if os.environ.get(RUNTIME_ENV):
        return Path(os.environ[RUNTIME_ENV])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "robograft"
    return Path(tempfile.gettempdir()) / f"robograft-{os.getuid()}"


@dataclass
class LiveRun:
    run_id: str
    robot: str
    stack: str
    endpoint: str  # where its router listens: the embedded one, or the one elsewhere it connects to
    pid: int
    started: float  # unix time
    run_dir: str
    services: list[str] = field(default_factory=list)
    command: str = "up"
    auth: str | None = None  # the launcher's credentials against a `router --secure` (up --access)
    tls: str | None = None  # the certificates directory of its TLS links (up --tls)

    @property
    def connect(self) -> str:
        """The endpoint a client on this machine connects to."""
        from robograft.endpoints import connect_endpoint
        return connect_endpoint(self.endpoint)

    def describe(self) -> str:
        age = time.time() - self.started
        return (f"{self.robot} (stack {self.stack}, {self.command}, at {self.connect}, pid {self.pid}, "
                f"up {age:.0f} s)")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A pid reused by some other program is not our launcher.
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return True
    return b"robograft" in cmdline or b"python" in cmdline or b"pytest" in cmdline


def register(stack, command: str = "up") -> Path:
    """Write the run file of a started (or starting) `robograft.launcher.Stack`."""
    from robograft import access
    d = runtime_dir()
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    only = getattr(stack, "only", None)  # the part of a stack spanning hosts that this launcher runs
    run = LiveRun(run_id=stack.run_id, robot=stack.robot, stack=str(stack.stack),
                  endpoint=getattr(stack, "connect", None) or stack.endpoint,
                  pid=os.getpid(), started=time.time(), run_dir=str(Path(stack.run_dir).resolve()),
                  services=[s["name"] for s in stack.spec["services"] if only is None or s["name"] in only],
                  command=command, tls=str(Path(stack.tls).resolve()) if getattr(stack, "tls", None) else None,
                  # a part's against a `router --secure`; an embedded secure router's are written when it
                  # starts, and found in the run directory
                  auth=access.role_file(getattr(stack, "access_dir", None), access.LAUNCHER))
    path = d / f"{stack.run_id}.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(asdict(run), indent=1))
    os.replace(tmp, path)  # a reader never sees half a file
    return path


def register_or_warn(stack, command: str = "up") -> Path | None:
    """`register`, or a warning if the runtime directory cannot be written (the run goes on;
    `ps` and `swap` then need --connect)."""
    try:
        return register(stack, command)
    except OSError as e:
        print(f"[launcher] warning: no run file in {runtime_dir()} ({e.strerror or e}): `robograft ps` and "
              f"`swap` will need --connect {stack.endpoint}", file=sys.stderr)
        return None


def unregister(path: Path | None) -> None:
    if path is not None:
        try:
            Path(path).unlink()
        except FileNotFoundError:
            pass


def live_runs() -> list[LiveRun]:
    """The running stacks of this user, oldest first; stale run files are removed."""
    d = runtime_dir()
    out = []
    for p in sorted(d.glob("*.json")) if d.is_dir() else []:
        try:
            run = LiveRun(**json.loads(p.read_text()))
        except (OSError, ValueError, TypeError):
            continue  # half-written by a launcher starting right now, or not ours
        if not _pid_alive(run.pid):
            unregister(p)
            continue
        out.append(run)
    return sorted(out, key=lambda r: r.started)


CUT_SHORT = False
"""set when a stack's stop was given up (the third Ctrl-C): the launcher leaves at once"""


@contextlib.contextmanager
def stopping():
    """While a stack stops, another Ctrl-C (or SIGTERM) says so instead of leaving its
    services running and its recording unfinished; a third one gives up waiting."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    asked = []

    def say(signum, frame):
        asked.append(signum)
        if len(asked) >= 3:
            global CUT_SHORT
            CUT_SHORT = True
            raise KeyboardInterrupt
        print("\nstill stopping the stack (finishing its recording); Ctrl-C twice more leaves it unfinished",
              file=sys.stderr)
    old = {sig: signal.signal(sig, say) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


# ---- recordings ----------------------------------------------------------------------------
def _size(p: Path) -> int:
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file() and not f.is_symlink())


def human(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


@dataclass
class Entry:
    path: Path
    kind: str  # "run" (one stack's recording and logs), "drive" (a drive's .rrd) or "data" (a procedure's)
    size: int
    mtime: float
    files: dict  # suffix -> bytes, of a run's recordings
    running: bool = False


def entries(root: Path = Path("recordings")) -> list[Entry]:
    """What recordings/ holds: runs (a stack's run directory: logs/ and its recordings),
    drive recordings, and procedures' data (explorations, demonstrations, quick runs)."""
    live = {Path(r.run_dir) for r in live_runs()}
    out = []
    for p in sorted(root.iterdir()) if root.is_dir() else []:
        if p.name.startswith("."):
            continue
        st = p.stat()
        if p.is_file():
            if p.suffix in (".rrd", ".mcap"):
                out.append(Entry(p, "drive" if p.name.startswith("drive-") else "run", st.st_size, st.st_mtime,
                                 {p.suffix: st.st_size}))
            continue
        is_run = (p / "logs").is_dir()
        files = {}
        if is_run:
            for f in p.iterdir():
                if f.is_file() and f.suffix in (".mcap", ".rrd"):
                    files[f.suffix] = files.get(f.suffix, 0) + f.stat().st_size
        out.append(Entry(p, "run" if is_run else "data", _size(p), st.st_mtime, files, p.resolve() in live))
    return out


def size_note(run_dir: Path, root: Path = Path("recordings")) -> str:
    """One line after a run: what it recorded and, for a run under `root` (what `robograft runs`
    lists), what `root` holds in all and what `runs --clean` would free: recordings grow by
    1-3 MB an episode, unseen otherwise. A --run-dir elsewhere is not walked (it may be anywhere)."""
    run_dir = Path(run_dir)
    try:
        here = _size(run_dir) if run_dir.exists() else 0
        if run_dir.parent.resolve() != Path(root).resolve():
            return f"recorded: {human(here)} in {run_dir}"
        es = entries(Path(root))
    except OSError as e:  # an unreadable corner of a directory: the note is not worth failing a run over
        return f"recorded: in {run_dir} (its size unknown: {e.strerror or e})"
    finished = [e for e in es if e.kind in ("run", "drive") and not e.running]
    return (f"recorded: {human(here)} in {run_dir}; {root}/ holds {human(sum(e.size for e in es))}"
            + (f" (`robograft runs --clean` removes its {len(finished)} finished run(s), "
               f"{human(sum(e.size for e in finished))})" if finished else ""))


def cmd_runs(args) -> int:
    root = Path(args.recordings)
    es = entries(root)
    if not es:
        print(f"no recordings under {root}/")
        return 0
    w = max(len("recording"), *(len(str(e.path)) for e in es))  # a long run name keeps the columns
    print(f"{'recording':<{w}} {'kind':<6} {'size':>9} {'mcap':>9} {'rrd':>9}  {'when':<16}")
    for e in es:
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(e.mtime))
        mark = "  (running)" if e.running else ""
        print(f"{str(e.path):<{w}} {e.kind:<6} {human(e.size):>9} {human(e.files['.mcap']) if '.mcap' in e.files else '-':>9} "
              f"{human(e.files['.rrd']) if '.rrd' in e.files else '-':>9}  {when:<16}{mark}")
    total = sum(e.size for e in es)
    print(f"{len(es)} entries, {human(total)}")
    if not args.clean:
        return 0
    doomed = [e for e in es if e.kind in ("run", "drive") and not e.running]
    kept = [e for e in es if e.kind == "data"]
    if not doomed:
        print("nothing to clean: no finished runs")
        return 0
    size = sum(e.size for e in doomed)
    print(f"\n--clean removes {len(doomed)} finished run(s), {human(size)}"
          + (f"; it keeps the procedures' data ({', '.join(e.path.name + '/' for e in kept)}: "
             "remove it by hand; `robograft migrate` reuses explorations)" if kept else "")
          + (" and the running stacks' runs" if any(e.running for e in es) else ""))
    if not args.yes:
        if not sys.stdin.isatty():
            print("robograft runs: not removing anything without a yes: add --yes", file=sys.stderr)
            return 2
        if input("remove them? [y/N] ").strip().lower() not in ("y", "yes"):
            print("nothing removed")
            return 0
    for e in doomed:
        if e.path.is_dir():
            shutil.rmtree(e.path)
        else:
            e.path.unlink()
    print(f"removed {len(doomed)} run(s), {human(size)}")
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("runs", help="list the recordings of past runs with their sizes; --clean removes them")
    p.add_argument("--recordings", default="recordings", help="the recordings directory")
    p.add_argument("--clean", action="store_true",
                   help="remove the finished runs (not the running ones, not the procedures' data), after asking")
    p.add_argument("--yes", "-y", action="store_true", help="with --clean: do not ask")
    p.set_defaults(fn=cmd_runs)
