"""The everyday CLI: errors instead of tracebacks, the run files, models/scenarios/runs, help.

Every error case here is checked before a process starts (argument and validation level),
in this process, through `main` (the console script's entry point and its error handling);
one real run of the console script is found by `ps` without flags and stopped by Ctrl-C.
"""
import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from robograft import runs
from robograft.cli import build_parser, main
from robograft.options import subparsers_of

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def cli(capsys, monkeypatch, tmp_path):
    """main(argv) -> (rc, out, err), with no stack of this machine visible (a run directory
    of its own) and the test process's signal handlers put back afterwards."""
    monkeypatch.setenv(runs.RUNTIME_ENV, str(tmp_path / "runtime"))
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def run(*argv):
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as e:  # argparse's own errors
            rc = e.code
        finally:
            for s, h in saved.items():
                signal.signal(s, h)
        got = capsys.readouterr()
        return rc, got.out, got.err
    return run


def _one_line(err: str) -> str:
    assert "Traceback" not in err
    return err


# ---- nothing running, endpoints ---------------------------------------------------------------
def test_ps_and_swap_with_no_stack_running_say_so(cli):
    for argv in (["ps"], ["ps", "-v"], ["swap", "adapter"], ["swap", "controller", "--robot", "nao"]):
        rc, _, err = cli(*argv)
        assert rc == 1, argv
        assert "no stack is running" in _one_line(err) and "robograft up pioneer" in err


def test_a_bad_endpoint_names_the_form(cli):
    for argv in (["up", "pioneer", "--listen", "17555"], ["eval", "--listen", "localhost"],
                 ["ps", "--connect", "tcp/127.0.0.1"], ["swap", "adapter", "--connect", "tcp/h:99999"]):
        rc, _, err = cli(*argv)
        assert rc == 2 and "the form is tcp/HOST:PORT" in _one_line(err), (argv, err)
    rc, _, err = cli("up", "pioneer", "--listen", "17555")  # was a JSON5 error from deep inside zenoh
    assert err == "robograft: error: --listen '17555' is not an endpoint: the form is tcp/HOST:PORT, e.g. " \
                  "tcp/127.0.0.1:17555\n"


@pytest.mark.bus
def test_up_on_a_port_in_use_says_so_and_starts_nothing(cli, tmp_path):
    from tests.conftest import free_port
    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        rc, _, err = cli("up", "pioneer", "--listen", f"tcp/127.0.0.1:{port}", "--run-dir", tmp_path / "run")
    assert rc == 2 and f"port {port} is in use" in _one_line(err) and "pick another port" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.bus
def test_nothing_listening_at_connect(cli):
    from tests.conftest import free_port
    port = free_port()  # free: nobody listens there
    for argv in (["ps", "--connect", f"tcp/127.0.0.1:{port}"], ["swap", "adapter", "--connect", f"tcp/127.0.0.1:{port}"]):
        rc, _, err = cli(*argv)
        assert rc == 1 and f"nothing listens at tcp/127.0.0.1:{port}" in _one_line(err)


@pytest.mark.bus
def test_rerun_connect_without_a_viewer_says_start_one():
    from robograft.errors import UsageError, check_viewer
    from tests.conftest import free_port
    port = free_port()  # nobody listens there
    with pytest.raises(UsageError, match=f"no Rerun viewer listens at 127.0.0.1:{port}; start one first"):
        check_viewer(f"rerun+http://127.0.0.1:{port}/proxy")


def test_places_a_run_cannot_write_are_refused_before_it_starts(cli, tmp_path, monkeypatch):
    afile = tmp_path / "afile"
    afile.write_text("")  # a file where a directory should be: not writable as one, even for root
    rc, _, err = cli("eval", "--in-process", "--json", afile / "e.json")
    assert rc == 2 and f"--json {afile / 'e.json'}: cannot write under {afile}" in _one_line(err)
    rc, _, err = cli("up", "pioneer", "--run-dir", afile / "run")
    assert rc == 2 and f"--run-dir {afile / 'run'}: cannot write under" in err
    # a run directory a running stack writes
    monkeypatch.setenv(runs.RUNTIME_ENV, str(tmp_path / "rt"))
    runs.register(_fake_stack(tmp_path))
    rc, _, err = cli("up", "pioneer", "--run-dir", tmp_path / "pioneer-x")
    assert rc == 2 and "the running stack pioneer (stack pioneer" in err and "writes there" in err
    # the parts of one stack on several hosts (`up --only`) share one: their services differ
    from robograft.errors import check_run_dir_free
    check_run_dir_free(tmp_path / "pioneer-x", ["recorder", "detector"])


def test_zenoh_errors_are_put_in_words():
    import zenoh

    from robograft.errors import explain
    # as zenoh 1.x words them, Rust source locations and all
    msg, rc = explain(zenoh.ZError("Unable to connect to any of [Single(tcp/127.0.0.1:7447)]!  at "
                                   "/root/.cargo/git/checkouts/zenoh-9c5/cc8/zenoh/src/net/runtime/orchestrator.rs:447."))
    assert rc == 1 and msg == ("cannot reach the router (Unable to connect to any of [tcp/127.0.0.1:7447]): no stack "
                               "runs there; `robograft ps` lists the running ones")
    msg, rc = explain(zenoh.ZError("Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: "
                                   "Address already in use (os error 98) at /root/.cargo/x/io/tcp.rs:61.] at "
                                   "/root/.cargo/x/unicast.rs:338."))
    assert rc == 2 and "Address already in use (os error 98)]" in msg and "--listen tcp/HOST:PORT" in msg
    assert ".rs" not in msg
    msg, rc = explain(zenoh.ZError('Json5Err(Message { msg: "Endpoints must be of the form <protocol>/<address>: 17555 '
                                   'at /root/.cargo/x/endpoint.rs:615.", location: None }) at /root/x/config.rs:86.'))
    assert rc == 2 and msg.startswith("zenoh refused the configuration (Endpoints must be of the form")
    assert explain(KeyError("a bug")) is None


# ---- unknown names, counts, ranges --------------------------------------------------------------
def test_a_model_that_is_not_there_is_named_with_the_fix(cli):
    rc, _, err = cli("eval", "--controller", "controller-best", "--in-process")
    assert rc == 2 and "did you mean --controller models/controller-best?" in _one_line(err)
    rc, _, err = cli("up", "pioneer", "--controller", "models/controller-bst")
    assert rc == 2 and "no controller model" in err and "models/controller-best" in err
    rc, _, err = cli("eval", "--robot", "nao", "--adapter", "models/nope", "--in-process")
    assert rc == 2 and "--adapter 'models/nope'" in err and "`robograft models` lists them" in err
    # a part of a stack (`up --only`) checks only its own services' models: the controller's is elsewhere
    rc, _, err = cli("up", "pioneer", "--only", "recorder,simulator", "--controller", "models/nope", "--listen", "17555")
    assert rc == 2 and "--listen '17555'" in err and "models/nope" not in err
    rc, _, err = cli("swap", "action_mapper", "--model", "models/mapper-nope")
    assert rc == 2 and "--model 'models/mapper-nope': no action_mapper model there" in err


def test_unknown_robot_stack_and_scenarios(cli):
    rc, _, err = cli("eval", "--robot", "nao3", "--in-process")
    assert rc == 2 and "no stack 'nao3'" in _one_line(err) and "nao, pioneer" in err
    rc, _, err = cli("up", "hexapod")
    assert rc == 2 and "no stack 'hexapod'" in err
    rc, _, err = cli("eval", "--scenarios", "aproach", "--in-process")
    assert rc == 2 and "no scenario file 'aproach'" in _one_line(err) and "approach" in err


@pytest.mark.parametrize("n", ["0", "-1", "two"])
def test_episode_counts_below_one_are_refused(cli, n):
    for cmd in (["up", "pioneer"], ["eval", "--in-process"]):
        rc, _, err = cli(*cmd, "--episodes", n)
        assert rc == 2 and "--episodes" in err and "whole number >= 1" in err


@pytest.mark.parametrize("s", ["0", "-1", "inf", "soon"])
def test_a_run_timeout_that_is_not_seconds_is_refused(cli, s):
    for cmd in (["up", "pioneer"], ["eval"]):
        rc, _, err = cli(*cmd, "--run-timeout", s)
        assert rc == 2 and "--run-timeout" in err and "expected a number of seconds > 0" in err


def test_a_start_outside_the_arena_is_refused(cli, tmp_path):
    from sim.scenario import ScenarioError, parse
    good = {"name": "s", "start": [0.0, 0.0, 0.0], "target": [1.6, 0.0, 3.14], "obstacle": None, "seed": 1,
            "timeout_s": 10}
    assert len(parse({"scenarios": [good]})) == 1
    for field, value in (("start", [4.0, 0.0, 0.0]), ("start", [0.0, 1.9, 0.0]), ("target", [9.0, 0.0, 0.0]),
                         ("obstacle", [0.0, -2.5])):
        with pytest.raises(ScenarioError, match=f"{field}.*outside the arena"):
            parse({"scenarios": [{**good, field: value}]})
    f = tmp_path / "out.json"
    f.write_text(json.dumps({"scenarios": [{**good, "start": [3.0, 0.0, 0.0]}]}))
    rc, _, err = cli("eval", "--scenarios", f, "--in-process")
    assert rc == 2 and "'s'.start: (3, 0) is outside the arena" in _one_line(err)
    rc, _, err = cli("drive", "--cmd", "1,0,0", "--start", "0,-5,0")
    assert rc == 2 and "--start: (0, -5) is outside the arena" in err


def test_drive_commands_out_of_range_are_refused(cli):
    rc, _, err = cli("drive", "--cmd", "5,0,0")
    assert rc == 2 and "forward = 5 (in [-1, 1])" in _one_line(err)
    rc, _, err = cli("drive", "--robot", "pioneer", "--cmd", "0.3,3")
    assert rc == 2 and "w = 3 (in [-2, 2])" in err
    from robograft.drive import DriveError, parse_cmd
    assert parse_cmd("nao", "1,-1,0.5", "--cmd")["turn"] == 0.5
    with pytest.raises(DriveError, match="strafe = -1.5"):
        parse_cmd("nao", [0, -1.5, 0], "step 0")


# ---- run files ------------------------------------------------------------------------------------
def _fake_stack(tmp_path, robot="pioneer", run_id="pioneer-x", endpoint="tcp/0.0.0.0:7999"):
    return argparse.Namespace(run_id=run_id, robot=robot, stack=robot, endpoint=endpoint, run_dir=tmp_path / run_id,
                              spec={"services": [{"name": "simulator"}, {"name": "controller"}]})


def test_run_files_are_found_and_stale_ones_removed(tmp_path, monkeypatch):
    monkeypatch.setenv(runs.RUNTIME_ENV, str(tmp_path / "rt"))
    path = runs.register(_fake_stack(tmp_path))
    (live,) = runs.live_runs()
    assert (live.robot, live.pid, live.connect, live.services) == ("pioneer", os.getpid(), "tcp/127.0.0.1:7999",
                                                                   ["simulator", "controller"])
    # A launcher killed by SIGKILL leaves its file: its pid is gone, so it is stale.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = runs.register(_fake_stack(tmp_path, "nao", "nao-y"))
    d = json.loads(stale.read_text())
    stale.write_text(json.dumps({**d, "pid": dead.pid}))
    assert [r.robot for r in runs.live_runs()] == ["pioneer"] and not stale.exists()
    runs.unregister(path)
    assert runs.live_runs() == []


def test_swap_finds_the_robot_or_lists_the_ones_up(cli, tmp_path, monkeypatch):
    from robograft.control import find_targets
    from robograft.errors import NotRunning
    monkeypatch.setenv(runs.RUNTIME_ENV, str(tmp_path / "rt"))
    runs.register(_fake_stack(tmp_path))
    (t,) = find_targets(None, None, service="controller")
    assert (t.robot, t.connect) == ("pioneer", "tcp/127.0.0.1:7999")
    with pytest.raises(NotRunning, match=r"no running stack has the service adapter; up: pioneer \(simulator, controller\)"):
        find_targets(None, None, service="adapter")
    with pytest.raises(NotRunning, match=r"no stack for robot 'nao' is running; up: pioneer \(stack pioneer"):
        find_targets(None, "nao", service="adapter")
    runs.register(_fake_stack(tmp_path, "nao", "nao-y", "tcp/127.0.0.1:7998"))
    rc, _, err = cli("swap", "simulator")
    assert rc == 2 and "2 running stacks have a simulator" in err and "--robot NAME" in err


# ---- catalogues ---------------------------------------------------------------------------------
def test_version_models_and_scenarios(cli):
    rc, out, _ = cli("--version")
    assert rc == 0 and out.startswith("robograft ")
    rc, out, _ = cli("models")
    assert rc == 0
    row = next(line for line in out.splitlines() if line.startswith("models/controller-best "))
    assert "controller" in row and "combined" in row and "lfd/demos/approach" in row and "stage" in row
    assert "closed loop on combined_val episodes [0, 1, 2]" in row  # the choice, never the report episodes
    assert any(line.startswith("models/mapper-effect-7 ") and "effect matching" in line for line in out.splitlines())
    rc, out, _ = cli("models", "adapter-best")
    assert rc == 0 and "outputs (8): target.x" in out and "adapter-target-10 by test MSE" in out
    rc, out, _ = cli("models", "--kind", "mapper")
    assert rc == 0 and "controller-best" not in out and "mapper-model-5" in out
    rc, out, _ = cli("scenarios")
    rows = {line.split()[0]: line for line in out.splitlines()[1:] if line and not line.startswith("n:")}
    assert rows["approach"].split()[1:3] == ["9", "approach"] and "figure 3.1" in rows["approach"]
    assert rows["avoid"].split()[1:7] == ["12", "avoid", "in", "band", "12", "behind"]  # what it exercises, then the judge
    assert rows["combined"].split()[1:3] == ["9", "combined"] and rows["combined"].split()[6] == "ahead"


def test_runs_lists_sizes_and_cleans_only_finished_runs(cli, tmp_path, monkeypatch):
    monkeypatch.setenv(runs.RUNTIME_ENV, str(tmp_path / "rt"))
    rec = tmp_path / "recordings"
    for name, size in (("pioneer-a", 3000), ("nao-b", 5000)):
        (rec / name / "logs").mkdir(parents=True)
        (rec / name / f"{name.split('-')[0]}.mcap").write_bytes(b"x" * size)
    (rec / "explore" / "pioneer").mkdir(parents=True)  # a procedure's data: never cleaned
    (rec / "explore" / "pioneer" / "explore.json").write_text("{}")
    (rec / "drive-nao-1.rrd").write_bytes(b"r" * 10)
    st = _fake_stack(rec, "nao", "nao-b")  # nao-b is running
    runs.register(st)
    rc, out, _ = cli("runs", "--recordings", rec)
    assert rc == 0 and "3.0 kB" in out and "5.0 kB" in out and "(running)" in out
    monkeypatch.setattr(sys.stdin, "isatty", lambda: False)
    rc, out, err = cli("runs", "--recordings", rec, "--clean")
    assert rc == 2 and "--yes" in err and (rec / "pioneer-a").exists()
    rc, out, _ = cli("runs", "--recordings", rec, "--clean", "--yes")
    assert rc == 0 and "removed 2 run(s)" in out
    assert sorted(p.name for p in rec.iterdir()) == ["explore", "nao-b"]


# ---- help ------------------------------------------------------------------------------------------
def test_every_option_of_every_command_has_help_with_its_default():
    parser = build_parser()
    missing, no_default = [], []
    for path, p in subparsers_of(parser):
        for a in p._actions:
            if isinstance(a, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)):
                continue
            name = " ".join(path) + " " + (a.option_strings[0] if a.option_strings else a.dest)
            if not a.help or a.help == argparse.SUPPRESS:
                missing.append(name)
            elif a.option_strings and a.default not in (None, False) and "default" not in a.help.lower():
                no_default.append(name)
    assert not missing, f"options without help: {missing}"
    assert not no_default, f"options whose help does not say the default: {no_default}"
    commands = {path[0] for path, _ in subparsers_of(parser) if path}
    assert {"up", "eval", "ps", "swap", "models", "scenarios", "runs", "drive", "demo"} <= commands
    # and the help renders (a '%' in a help text would break it)
    for path, p in subparsers_of(parser):
        assert p.format_help()
    assert "(default: lockstep)" in dict(subparsers_of(parser))[("up",)].format_help()


def test_ps_verbose_shows_timeouts_and_errors():
    from robograft.control import _details
    lines = _details({"session": "client", "episode": 3, "last_tick": 40, "processed": 41, "ready": True,
                      "config": {"counters": {"cmd_timeouts": 2, "stale_stops": 0}},
                      "rejected": {"rg/pioneer/cmd": 1}, "errors": ["dropped sample on rg/pioneer/cmd from x: bad"],
                      "active_from": -1, "active_until": None})
    text = "\n".join(lines)
    assert "cmd_timeouts 2" in text and "rejected: rg/pioneer/cmd 1" in text and "error: dropped sample" in text
    assert "active from" not in text  # only a swapped instance says from when


# ---- one real run: found without flags, then Ctrl-C -------------------------------------------------
@pytest.mark.bus
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGHUP, signal.SIGTERM], ids=["ctrl-c", "terminal-closed",
                                                                                  "sigterm"])
def test_a_running_stack_is_found_and_ctrl_c_stops_it_with_a_partial_table(cli, tmp_path, monkeypatch, sig):
    import queue
    import threading

    from services.recorder import read_messages
    from tests.conftest import free_port, write_scenarios
    # Starts whose episodes end soon (a crash into the ball, 3-4 s of sim time): the first
    # episode_end comes early, and 30 of them outlast what the test does before its Ctrl-C.
    scen = write_scenarios(tmp_path / "s.json", ["combined-8", "combined-9", "combined-6"], "combined")
    rt = tmp_path / "rt"
    monkeypatch.setenv(runs.RUNTIME_ENV, str(rt))
    ep = f"tcp/127.0.0.1:{free_port()}"
    run_dir = tmp_path / "run"
    err = open(tmp_path / "stderr.txt", "w")
    proc = subprocess.Popen([str(Path(sys.executable).parent / "robograft"), "up", "pioneer", "--scenarios", str(scen),
                             "--episodes", "10", "--rerun", "off", "--listen", ep, "--run-dir", str(run_dir)],
                            stdout=subprocess.PIPE, stderr=err, text=True, cwd=ROOT,
                            env=dict(os.environ, **{runs.RUNTIME_ENV: str(rt)}))
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    out = []
    try:
        t_end = time.monotonic() + 90
        while not any(" #0 " in x for x in out):  # the first episode_end
            assert proc.poll() is None and time.monotonic() < t_end, open(tmp_path / "stderr.txt").read()[-2000:]
            try:
                out.append(lines.get(timeout=1.0))
            except queue.Empty:
                pass
        # found without flags, through the run file `up` wrote
        (live,) = runs.live_runs()
        assert (live.robot, live.connect, live.pid) == ("pioneer", ep, proc.pid)
        rc, ps_out, _ = cli("ps", "-v")
        assert rc == 0 and f"at {ep}" in ps_out and "simulator" in ps_out and "cmd_timeouts" in ps_out
        rc, _, err_text = cli("ps", "--robot", "nao")
        assert rc == 1 and "no stack for robot 'nao' is running; up: pioneer" in err_text
        proc.send_signal(sig)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        err.close()
    while not lines.empty():
        out.append(lines.get())
    text = "".join(out) + (rest or "")
    assert proc.returncode == 128 + sig, text  # as the shell reports it: 130 Ctrl-C, 129 SIGHUP, 143 SIGTERM
    assert "Traceback" not in (tmp_path / "stderr.txt").read_text()
    col = next(x.split() for x in ps_out.splitlines() if x.startswith("robot ")).index("pid")
    pids = [int(x.split()[col]) for x in ps_out.splitlines() if x.startswith("pioneer ") and x.split()[col].isdigit()]
    assert len(pids) == 5 and not [p for p in pids if runs._pid_alive(p)]  # the services stopped with it
    n = sum(1 for x in text.splitlines() if x.startswith("combined-") and " #" in x)
    assert 1 <= n < 30
    assert f"run interrupted: {n} of 30 episode(s)" in text
    assert (text + (tmp_path / "stderr.txt").read_text()).count("run interrupted") == 1  # said once, in the table
    assert "ready False" not in ps_out and "processed 0," not in ps_out  # every service at work, the recorder too
    assert re.search(rf"^all +{n} ", text, re.M)  # the partial table
    assert not list(rt.glob("*.json"))  # the run file is gone with the run
    events = [d for k, d, _ in read_messages(run_dir / "pioneer.mcap") if k == "rg/pioneer/events"]
    assert events[-1]["event"] == "run_interrupted" and events[-1]["text"] == f"run interrupted: {n} of 30 episode(s)"
    assert sum(e["event"] == "episode_end" for e in events) == n
    (end,) = [e for e in events if e["event"] == "run_end"]  # the simulator's, before it: not "finished"
    assert end["text"].startswith("run stopped: ") and end["text"].endswith(" of 30 episode(s)")


def test_the_demo_reads_its_measured_rates_from_the_results_file_or_says_nothing(tmp_path):
    from robograft.cli import _measured_line
    res = tmp_path / "chapter5.json"
    res.write_text(json.dumps({"table_5_4": {"nao_learned_best": {"rate": 0.87, "episodes": 200},
                                             "pioneer_learned": {"rate": 0.58, "episodes": 200}}}))
    line = _measured_line(res, "nao_learned_best", "pioneer_learned")
    assert "87.0 % of 200 report episodes" in line and "the Pioneer 58.0 %" in line and str(tmp_path) in line
    # a missing file, a broken one, a missing row or a row without a rate: no claim, and no crash
    assert _measured_line(tmp_path / "absent.json", "nao_learned_best", "pioneer_learned") == ""
    res.write_text("{not json")
    assert _measured_line(res, "nao_learned_best", "pioneer_learned") == ""
    res.write_text(json.dumps({"table_5_4": {"pioneer_learned": {"rate": 0.58, "episodes": 200}}}))
    assert _measured_line(res, "nao_learned_best", "pioneer_learned") == ""
    res.write_text(json.dumps({"table_5_4": {"nao_learned_best": {"rate": None, "episodes": 200},
                                             "pioneer_learned": {"rate": 0.58, "episodes": 200}}}))
    assert _measured_line(res, "nao_learned_best", "pioneer_learned") == ""
