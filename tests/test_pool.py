"""robograft.pool: the one pool the sweeps run on. Local processes (the default) and Ray (`--ray`)
give the same result per task, in task order; Ray is tested on a local `ray.init`."""
from __future__ import annotations

import json
import sys

import pytest

from experiments.common.evaluate import Row, plan, run_row
from robograft import pool

ROW = Row("pioneer")


@pytest.fixture(scope="module")
def tasks():
    return plan("approach", [0, 1])  # 18 episodes: enough for two local processes (4 a process at least)


@pytest.fixture(scope="module")
def in_process(tasks):
    return run_row(ROW, tasks, jobs=1, progress=False)


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")  # the test extra installs it (pyproject.toml)
    # this module's helpers by value: Ray's workers do not have tests/ on their path
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {v: "1" for v in pool.BLAS_ENV}})
    try:
        yield ray
    finally:
        pool.use_local()
        ray.shutdown()


def _units(task):
    pool.tick(task)
    return task * task


def test_two_local_processes_give_the_episodes_of_one(tasks, in_process):
    assert len(in_process) == len(tasks) and {e["outcome"] for e in in_process} & {"success"}
    assert run_row(ROW, tasks, jobs=2, progress=False) == in_process


def test_ray_gives_the_episodes_of_the_local_pool(tasks, in_process, ray_local):
    pool.use_ray(None)
    try:
        assert isinstance(pool.current(2), pool.RayPool)
        assert run_row(ROW, tasks, jobs=2, progress=False) == in_process
    finally:
        pool.use_local()
    assert isinstance(pool.current(2), pool.LocalPool)


def test_ray_reports_the_units_and_keeps_the_task_order(ray_local):
    got, done = [], []
    out = pool.RayPool().map(_units, [3, 1, 4, 1, 5], progress=got.append, done=lambda i, r: done.append(i))
    assert out == [9, 1, 16, 1, 25]
    assert sum(got) == 14 and sorted(done) == [0, 1, 2, 3, 4]


def test_local_processes_report_the_units(tmp_path):
    got = []
    assert pool.LocalPool(2).map(_units, [2, 3, 4], progress=got.append) == [4, 9, 16]
    assert sum(got) == 9


def test_eval_on_ray_gives_the_in_process_episodes(tmp_path, ray_local):
    from robograft.cli import main
    common = ["eval", "--robot", "pioneer", "--scenarios", "approach", "--episodes", "1"]
    main(common + ["--in-process", "--json", str(tmp_path / "local.json")])
    try:
        main(common + ["--ray", "--json", str(tmp_path / "ray.json")])
    finally:
        pool.use_local()
    local, ray = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("local", "ray"))
    assert ray["where"] == "in-process on Ray" and local["where"] == "in-process"
    assert ray["episodes"] == local["episodes"] and len(local["episodes"]) == 9


def test_the_ray_flag_is_on_the_commands_that_run_many_episodes():
    from robograft.cli import RAY_COMMANDS, build_parser, subcommands
    subs = subcommands(build_parser())
    for name in RAY_COMMANDS:
        assert subs[name].parse_known_args(["--ray", "10.0.0.1:6379"])[0].ray == "10.0.0.1:6379", name
        assert subs[name].parse_known_args(["--ray"])[0].ray == "", name
        assert subs[name].parse_known_args([])[0].ray is None, name


def test_bad_jobs_and_a_missing_ray_are_refused(monkeypatch):
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="jobs must be an int >= 1"):
            pool.LocalPool(bad)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(SystemExit, match=r"pip install -e '\.\[ray\]'"):
        pool.use_ray("10.0.0.1:6379")
    assert pool.ray_address() is False
