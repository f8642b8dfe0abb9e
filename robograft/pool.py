"""One pool for the many independent tasks of a sweep (episodes, trainings): local processes by
default, a Ray cluster when asked (`--ray [ADDRESS]`, the optional extra `pip install -e '.[ray]'`).

    from robograft import pool
    out = pool.current(jobs=2).map(fn, tasks, init=setup, initargs=(row,), progress=bar.update)

`fn` and `init` are module-level functions (pickled by reference); `init(*initargs)` runs once in
each worker before its first task, as a process pool's initializer, so that a worker builds its
pipeline once. `map` returns the results in task order, whatever the backend and the order the
tasks end in: a task's result depends on the task alone (an episode is seeded from its scenario
and index, sim/episode.py), so a sweep gives the same results per task on one process, on two, or
on a cluster (tests/test_pool.py).

Every worker runs one thread of OpenCV, torch and the BLAS libraries: one task a core, where a
thread pool per process would only oversubscribe. A task reports work units (epochs, episodes)
with `tick(n)`: live on the progress bar in-process and on local processes, with the task's
result on Ray.

Ray runs sweeps, not stacks: the bus stays zenoh. The bus-free cores run in Ray's workers as they
run in a local process; every machine of the cluster needs the same checkout installed.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from typing import Any, Callable, Sequence

BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""read by the BLAS libraries when they load, so set before a worker imports numpy"""

_RAY: list = []  # [address or None] once `use_ray` was called: every pool of this process is then Ray's
_PROGRESS: Any = None  # in a worker: a queue (local processes), a callable (in-process), or None (Ray)
_UNITS = 0  # units a task reported with `tick` while _PROGRESS is None (Ray: returned with its result)


def one_thread() -> None:
    """One thread of each numeric library in this process (a worker, or an in-process run)."""
    for v in BLAS_ENV:
        os.environ.setdefault(v, "1")
    import cv2
    cv2.setNumThreads(1)
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


def tick(n: int = 1) -> None:
    """Report `n` units of a task's work (an epoch, an episode) to the sweep's progress bar."""
    global _UNITS
    if _PROGRESS is None:
        _UNITS += n
    elif callable(_PROGRESS):
        _PROGRESS(n)
    else:
        _PROGRESS.put(n)


def use_ray(address: str | None = None) -> None:
    """Run every later pool of this process on Ray: the cluster at `address` (`ray start --head`
    prints it), or None for a Ray of this machine alone. Refused with a clear error if Ray is not
    installed."""
    _import_ray()
    _RAY[:] = [address]


def use_local() -> None:
    _RAY.clear()


def ray_address() -> str | None | bool:
    """The Ray address in use (None: a local Ray), or False when pools are local processes."""
    return _RAY[0] if _RAY else False


def current(jobs: int = 2) -> "LocalPool | RayPool":
    """The pool a sweep runs on: Ray if `use_ray` was called, else `jobs` local processes."""
    return RayPool(_RAY[0]) if _RAY else LocalPool(jobs)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise SystemExit("robograft: error: --ray needs Ray, the optional extra: pip install -e '.[ray]'") from None
    return ray


def _worker_init(q, init, initargs) -> None:
    global _PROGRESS
    _PROGRESS = q
    one_thread()
    if init is not None:
        init(*initargs)


def _call(fn, task):
    """fn(task) and the units it reported, in a worker whose reports go nowhere live (Ray)."""
    global _UNITS
    _UNITS = 0
    out = fn(task)
    return out, _UNITS


class LocalPool:
    """`jobs` spawned processes (1: this process). A pool's start-up costs seconds, so a sweep of
    fewer than `min_per_job` tasks a process runs here."""

    def __init__(self, jobs: int = 2, min_per_job: int = 1):
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ValueError(f"jobs must be an int >= 1, got {jobs!r}")
        self.jobs, self.min_per_job = jobs, min_per_job

    def workers(self, n_tasks: int) -> int:
        return 1 if self.jobs <= 1 or n_tasks < self.min_per_job * self.jobs else min(self.jobs, n_tasks)

    def map(self, fn: Callable, tasks: Sequence, init: Callable | None = None, initargs: tuple = (),
            progress: Callable[[int], Any] | None = None, done: Callable[[int, Any], Any] | None = None) -> list:
        """fn(task) for every task, in task order. `progress(n)`: the units tasks report (`tick`);
        `done(i, result)`: called as each task ends (in the order they end)."""
        global _PROGRESS
        tasks = list(tasks)
        out: list = [None] * len(tasks)
        if self.workers(len(tasks)) == 1:
            saved = _PROGRESS
            _PROGRESS = progress if progress is not None else (lambda n: None)
            try:
                if init is not None:
                    init(*initargs)
                for i, t in enumerate(tasks):
                    out[i] = fn(t)
                    if done is not None:
                        done(i, out[i])
            finally:
                _PROGRESS = saved
            return out
        for v in BLAS_ENV:  # inherited by the spawned workers before they import numpy
            os.environ.setdefault(v, "1")
        ctx = mp.get_context("spawn")
        mgr = ctx.Manager() if progress is not None else None
        q = mgr.Queue() if mgr is not None else None

        def drain():
            while q is not None and not q.empty():
                progress(q.get())
        try:
            # concurrent.futures rather than multiprocessing.Pool: a worker that dies fails the
            # sweep (BrokenProcessPool) instead of leaving it waiting for that worker's results.
            with cf.ProcessPoolExecutor(self.workers(len(tasks)), mp_context=ctx, initializer=_worker_init,
                                        initargs=(q, init, initargs)) as ex:
                futs = {ex.submit(fn, t): i for i, t in enumerate(tasks)}
                pending = set(futs)
                while pending:
                    finished, pending = cf.wait(pending, timeout=0.3, return_when=cf.FIRST_COMPLETED)
                    drain()
                    for f in finished:
                        i = futs[f]
                        out[i] = f.result()
                        if done is not None:
                            done(i, out[i])
                drain()
        finally:
            if mgr is not None:
                mgr.shutdown()
        return out


class RayPool:
    """Tasks spread over a Ray cluster's CPUs: one actor a CPU, kept for the Ray session, each
    running a sweep's `init` once before that sweep's first task, so that a worker builds its
    pipeline once as a local process does, and starts (imports) once for every sweep."""

    def __init__(self, address: str | None = None):
        self.address = address

    def _ray(self):
        ray = _import_ray()
        if not ray.is_initialized():
            # One thread a worker, as local processes; a worker imports numpy after these are set.
            env = {v: "1" for v in BLAS_ENV}
            if self.address is None:
                ray.init(runtime_env={"env_vars": env}, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=self.address, runtime_env={"env_vars": env}, log_to_driver=False)
        return ray

    def workers(self, n_tasks: int) -> int:
        ray = self._ray()
        return max(1, min(n_tasks, int(ray.cluster_resources().get("CPU", 1))))

    def _actors(self, n: int) -> list:
        ray = self._ray()
        job = ray.get_runtime_context().get_job_id()
        if _ACTORS.get("job") != job:  # a new Ray session: the old actors went with the old one
            _ACTORS.clear()
            _ACTORS.update(job=job, actors=[])
        actors = _ACTORS["actors"]
        remote = ray.remote(num_cpus=1)(_RayWorker)
        while len(actors) < n:
            actors.append(remote.remote())
        return actors[:n]

    def map(self, fn: Callable, tasks: Sequence, init: Callable | None = None, initargs: tuple = (),
            progress: Callable[[int], Any] | None = None, done: Callable[[int, Any], Any] | None = None) -> list:
        tasks = list(tasks)
        out: list = [None] * len(tasks)
        if not tasks:
            return out
        ray = self._ray()
        actors = self._actors(self.workers(len(tasks)))
        # which sweep an actor last set up for: its `init` runs again only for another sweep
        key = None if init is None else (getattr(init, "__module__", None), getattr(init, "__qualname__", None),
                                         repr(initargs))
        # Each actor holds at most two tasks: one running, one queued behind it, so that a fast
        # actor is never left idle waiting for the driver.
        todo = list(enumerate(tasks))[::-1]
        running = {}

        def submit(a):
            i, t = todo.pop()
            running[a.run.remote(fn, t, init, initargs, key)] = (i, a)
        for a in actors:
            for _ in range(2):
                if todo:
                    submit(a)
        try:
            while running:
                ready, _ = ray.wait(list(running), num_returns=1)
                i, a = running.pop(ready[0])
                res, units = ray.get(ready[0])
                out[i] = res
                if progress is not None and units:
                    progress(units)
                if done is not None:
                    done(i, res)
                if todo:
                    submit(a)
        finally:
            for ref in running:  # a failed sweep leaves no task of its own queued on the cluster
                try:
                    ray.cancel(ref)
                except Exception:  # noqa: BLE001 - the sweep's own error is the one to see
                    pass
        return out


_ACTORS: dict = {}  # the Ray session's job id and its actors (RayPool._actors)


class _RayWorker:
    def __init__(self):
        _worker_init(None, None, ())
        self.ready_for = None

    def run(self, fn, task, init, initargs, key):
        if init is not None and key != self.ready_for:
            init(*initargs)
            self.ready_for = key
        return _call(fn, task)


def add_ray_arg(parser) -> None:
    """`--ray [ADDRESS]` on a command that runs many episodes or trainings."""
    parser.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                        help="spread the episodes / trainings over a Ray cluster (`ray start --head` prints its "
                             "ADDRESS, e.g. 10.0.0.1:6379; none: a Ray of this machine alone) instead of local "
                             "processes; needs pip install -e '.[ray]'")


def apply_ray_arg(args) -> None:
    """What `--ray` asked for, from a parsed command line (nothing when it was not given)."""
    address = getattr(args, "ray", None)
    if address is not None:
        use_ray(address or None)
