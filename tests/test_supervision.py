"""Supervision (robograft/supervisor.py, services/health.py) on real stacks of real processes:
restarts by policy with no lockstep tick lost, a hung handler found by its missed heartbeats,
a service past its restart limit ending the run naming it, and no orphans when the launcher
is SIGKILLed (its recording still finished)."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest
import yaml

from bus_schema import DecodeError, decode_heartbeat, status_key, status_pattern
from robograft.evaluation import disturbance_note, summarise
from robograft.launcher import STACK_DIR, Stack, StackError
from robograft.pipeline import Pipeline
from robograft.supervisor import RestartPolicy, ps_rows
from services.recorder import read_messages
from services.runtime import query_status, zenoh_config
from sim import scenario as scenario_mod

ROOT = Path(__file__).resolve().parent.parent


def _scenarios(path: Path, names: list[str]) -> Path:
    by = {s.name: s for s in scenario_mod.load("combined")}
    path.write_text(json.dumps({"scenarios": [by[n].to_dict() for n in names]}))
    return path


def _stack_file(path: Path, **per_service) -> Path:
    """stacks/pioneer.yaml with entries of some services replaced or extended."""
    d = yaml.safe_load((STACK_DIR / "pioneer.yaml").read_text())
    for s in d["services"]:
        s.update(per_service.get(s["name"], {}))
    path.write_text(yaml.safe_dump(d))
    return path


def _wait(fn, timeout: float, what: str, poll: float = 0.01):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = fn()
        if v:
            return v
        time.sleep(poll)  # polling a live stack's status
    raise AssertionError(f"not within {timeout} s: {what}")


def _gone(pid: int) -> bool:
    """Ended: no such process, or a zombie nobody reaps (the machine's init may not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


# ---- cores: the stack file's fields, the heartbeat contract, the eval note ----------------------
def test_restart_policies_are_read_with_errors_naming_service_and_field(tmp_path):
    assert RestartPolicy.of({"name": "c"}) == RestartPolicy()
    assert RestartPolicy.of({"name": "c", "restart": "always"}).policy == "always"
    p = RestartPolicy.of({"name": "c", "restart": {"policy": "never", "backoff_s": 1, "limit": 0}, "deadline_s": 2})
    assert (p.policy, p.backoff_s, p.limit, p.deadline_s) == ("never", 1.0, 0, 2.0)
    assert [RestartPolicy(backoff_s=0.2).backoff(n) for n in (0, 1, 2, 10)] == [0.2, 0.4, 0.8, 10.0]
    for entry, msg in (({"restart": "sometimes"}, "restart policy 'sometimes' is not one of never, on-failure, always"),
                       ({"restart": {"limits": 2}}, "restart: unknown key 'limits' (did you mean 'limit'?); known keys: limit, "),
                       ({"restart": {"limit": -1}}, "restart limit must be an integer >= 0"),
                       ({"restart": {"backoff_s": "soon"}}, "backoff_s must be a number of seconds"),
                       ({"deadline_s": 0}, "deadline_s must be a number of seconds > 0"),
                       ({"restart": 3}, "'restart' must be one of")):
        with pytest.raises(ValueError, match="s.yaml: service ctl: " + re.escape(msg)):
            RestartPolicy.of({"name": "ctl", **entry}, "s.yaml")
    with pytest.raises(StackError, match="service controller: restart policy 'maybe'"):
        Stack(str(_stack_file(tmp_path / "bad.yaml", controller={"restart": "maybe"})))


def test_heartbeats_are_bounded_and_eval_counts_disturbed_episodes():
    ok = {"source": "controller/controller", "seq": 3, "pid": 42, "uptime_s": 1.5, "processed": 7, "last_tick": -1}
    assert decode_heartbeat(msgspec.msgpack.encode(ok)).pid == 42
    for bad, field in (({**ok, "seq": -1}, "seq"), ({**ok, "uptime_s": float("nan")}, "uptime_s"),
                       ({**ok, "extra": 1}, "extra"), ({k: v for k, v in ok.items() if k != "pid"}, "pid")):
        with pytest.raises(DecodeError) as e:
            decode_heartbeat(msgspec.msgpack.encode(bad))
        assert field in str(e.value)
    with pytest.raises(DecodeError, match="1024-byte limit"):
        decode_heartbeat(msgspec.msgpack.encode({**ok, "source": "x" * 2000}))
    eps = [{"scenario": "a", "outcome": "success", "time_s": 1.0, "cmd_timeouts": 0, "holds": 0},
           {"scenario": "a", "outcome": "crash", "time_s": 1.0, "cmd_timeouts": 2, "holds": 1},
           {"scenario": "b", "outcome": "success", "time_s": 1.0}]  # in-process: neither field
    s = summarise(eps)
    assert (s["all"]["with_cmd_timeouts"], s["all"]["with_restarts"], s["b"]["with_cmd_timeouts"]) == (1, 1, 0)
    assert disturbance_note(s) == ("1 of 3 episode(s) had a cmd_timeout (the robot stood for a missing command): a; "
                                   "1 of 3 episode(s) held a tick while a service restarted: a")


# ---- a real lockstep stack -------------------------------------------------------------------
@pytest.mark.bus
def test_stopped_killed_and_hung_services_come_back_with_no_tick_lost_until_one_is_past_its_limit(tmp_path, endpoint):
    """One lockstep run of four episodes. Episode 0: the controller is told `cmd=stop` (policy
    always: restarted); 1: it is SIGKILLed; 2: the action mapper's handler gets stuck in a loop
    (its heartbeat stops, its liveliness token stays: killed as hung, restarted). The simulator
    holds the tick each time, so no tick is lost and the three episodes end exactly as the same
    seeds do in-process (the defined controller keeps no memory of its own: its memory is the
    detector's, in the observation, so not even the episodes it was restarted in may differ).
    Episode 3: the controller is SIGKILLed past its limit of 2 restarts: the run ends within
    seconds with an error naming it, not a stall. Every supervision event is in the MCAP."""
    names = ["combined-7", "combined-8", "combined-9", "combined-5"]
    scen = _scenarios(tmp_path / "s.json", names)
    # The same seeds in-process (the unkilled run: tests/test_stack.py holds the two equal),
    # computed while the stack runs.
    local = []

    def reference():
        pipe = Pipeline("pioneer", "defined", "combined")
        local.extend(pipe.run(s, 0) for s in scenario_mod.load(str(scen)))
    ref = threading.Thread(target=reference)
    stack = _stack_file(tmp_path / "stack.yaml",
                        controller={"restart": {"policy": "always", "limit": 2, "backoff_s": 0.1}},
                        action_mapper={"module": "tests.hanging_mapper", "deadline_s": 1.0,
                                       "args": ["--hang-in-episode", "2", "--hang-after", "15",
                                                "--hang-flag", str(tmp_path / "hung-once")]})
    st = Stack(str(stack), endpoint=endpoint, rerun="save", record="no-camera", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "combined",
                       "policy": "defined"})
    ctl = status_key("pioneer", "controller", "controller")
    seen = {}

    def controller(episode: int | None = None, ticks_in: int = 0, other_than: int | None = None):
        """The controller's status once it has handled `ticks_in` ticks of `episode` (as far as
        this poll saw it come in), and its pid is not `other_than`."""
        s = query_status(st.session, ctl, timeout=1.0)
        if not s or s[0]["pid"] == other_than:
            return None
        s = s[0]
        if episode is None:
            return s
        if s["episode"] == episode:
            first = seen.setdefault(("first", episode), s["last_tick"])
            return s if s["last_tick"] - first >= ticks_in else None
        return None

    def drive():
        try:
            pid0 = _wait(controller, 30, "controller status")["pid"]
            _wait(lambda: controller(0, 8), 30, "controller in episode 0")
            st._control("controller", "controller", "stop")
            pid1 = _wait(lambda: controller(1, 8, other_than=pid0), 30, "restarted controller in episode 1")["pid"]
            os.kill(pid1, signal.SIGKILL)
            pid3 = _wait(lambda: controller(3, 5, other_than=pid1), 30, "controller in episode 3")["pid"]
            seen["ps"] = ps_rows(st.session, "pioneer")
            seen["kill"] = time.monotonic()
            os.kill(pid3, signal.SIGKILL)
        except BaseException as e:  # noqa: BLE001 - the test thread reports it
            seen["error"] = e

    results, failed = [], None
    try:
        ref.start()
        st.start()
        threading.Thread(target=drive, daemon=True).start()
        try:
            st.run_episodes(on_episode=results.append, timeout=90)
        except StackError as e:
            failed, seen["failed"] = str(e), time.monotonic()
            seen["ps_failed"] = ps_rows(st.session, "pioneer")
    finally:
        paths = st.stop()
    ref.join()
    assert "error" not in seen, repr(seen.get("error"))
    assert failed is not None and failed.startswith("service controller killed by SIGKILL; it was restarted 2 time(s)"), failed
    assert "its limit (2): not restarted again" in failed
    assert seen["failed"] - seen["kill"] < 5.0, "the run stalled before it ended"
    assert [(r["outcome"], r["ticks"]) for r in results[:3]] == [(r.outcome, r.ticks) for r in local[:3]]
    assert [r["cmd_timeouts"] for r in results] == [0, 0, 0], "a tick was lost"
    assert all(r["holds"] >= 1 for r in results), results
    rows = {r["service"]: r for r in seen["ps"]}
    assert (rows["controller"]["restarts"], rows["action_mapper"]["restarts"], rows["detector"]["restarts"]) == (2, 1, 0)
    assert rows["controller"]["state"] == "active" and rows["controller"]["uptime_s"] < rows["detector"]["uptime_s"]
    assert rows["simulator"]["counters"]["holds"] >= 3
    assert {r["service"]: r["state"] for r in seen["ps_failed"]}["controller"] == "failed"
    events = [d for _, d, _ in read_messages(paths["mcap"], topics=["rg/pioneer/events"])
              if d["source"] == "launcher/launcher"]
    restarts = [(e["data"]["service"], e["data"]["reason"]) for e in events if e["event"] == "restart"]
    assert ("controller", "exited with code 0") in restarts and ("controller", "killed by SIGKILL") in restarts
    assert any(s == "action_mapper" and r.startswith("hung (no heartbeat for") for s, r in restarts), restarts
    assert any(e["event"] == "health" and e["data"]["service"] == "action_mapper" and e["data"]["hung"] for e in events)
    assert [e["data"]["service"] for e in events if e["event"] == "failed"] == ["controller"]
    # ... and on the Rerun timeline, at the tick the run was at, as warnings and the failure as an error
    from rerun.chunk import RrdReader
    store = RrdReader(str(paths["rrd"])).stream().collect()
    launcher_lines = []  # every logged line (a table indexed by tick keeps only one line a tick)
    for batch in (ch.to_record_batch() for ch in store.stream().filter(content="/pioneer/events")):
        cols = batch.to_pydict()
        for tick, t, lv in zip(cols["tick"], cols["TextLog:text"], cols["TextLog:level"]):
            if t and t[0].startswith("[launcher] "):
                launcher_lines.append((tick, t[0], lv[0]))
    assert sum(" restarted (" in t and lv == "WARN" for _, t, lv in launcher_lines) >= 3, launcher_lines
    assert any("controller" in t and lv == "ERROR" for _, t, lv in launcher_lines), launcher_lines
    assert all(tick > 0 for tick, _, _ in launcher_lines), "a launcher event not at the tick the run was at"
    print("restarts, seconds down:", [(e["data"]["reason"], round(e["data"]["down_s"], 2))
                                      for e in events if e["event"] == "restart"])


@pytest.mark.bus
def test_a_sigkilled_launcher_leaves_no_service_and_a_finished_recording(tmp_path, endpoint):
    """`robograft up` SIGKILLed mid-run: every service it started ends within 5 s (Linux's
    parent-death signal and the parent watch, services/health.py), and the recorder, told by
    SIGTERM, finishes its MCAP file: it has its summary and reads back with the mcap library."""
    import zenoh
    from mcap.reader import make_reader
    scen = _scenarios(tmp_path / "s.json", ["combined-1"])
    run_dir = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    launcher = subprocess.Popen([sys.executable, "-m", "robograft.cli", "up", "pioneer", "--scenarios", str(scen),
                                 "--episodes", "50", "--rerun", "off", "--listen", endpoint, "--run-dir", str(run_dir)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)

    def connected():
        try:
            return zenoh.open(zenoh_config("client", connect=[endpoint]))
        except zenoh.ZError:  # the launcher's router is not up yet
            return None
    try:
        with _wait(connected, 60, "the launcher's router", poll=0.1) as s:
            def running():
                sts = query_status(s, status_pattern("pioneer"), timeout=1.0)
                sim = [x for x in sts if x.get("service") == "simulator"]
                return len(sts) == 5 and sim and sim[0]["last_tick"] >= 5 and sts
            sts = _wait(running, 60, "the stack running", poll=0.05)
            pids = {x["service"]: x["pid"] for x in sts}
            launcher.kill()
            launcher.wait(5)
            t_end = time.monotonic() + 5.0
            while time.monotonic() < t_end and not all(_gone(p) for p in pids.values()):
                time.sleep(0.05)  # waiting for the orphans to end
    finally:
        if launcher.poll() is None:
            launcher.kill()
        launcher.wait()
    left = {svc: pid for svc, pid in pids.items() if not _gone(pid)}
    for pid in left.values():
        os.kill(pid, signal.SIGKILL)
    assert not left, f"still running 5 s after the launcher was killed: {left}"
    with open(run_dir / "pioneer.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "the recording was not finished"
        topics = {ch.topic for _, ch, _ in reader.iter_messages()}
    assert {"rg/pioneer/camera", "rg/pioneer/cmd", "rg/pioneer/events"} <= topics
    for svc in pids:  # each stopped cleanly (SIGTERM from the parent-death signal, or its parent watch)
        assert f"{svc} {svc} stopped" in (run_dir / "logs" / f"{svc}.log").read_text(), svc


@pytest.mark.bus
def test_in_realtime_the_robot_stands_while_a_killed_controller_restarts(tmp_path, endpoint):
    """Realtime (10 Hz wall clock): the controller SIGKILLed mid-episode is restarted, the
    simulator steps the robot with a zero command while the controller is down (held ticks),
    and the episode runs on to its end."""
    scen = _scenarios(tmp_path / "s.json", ["combined-7"])
    st = Stack("pioneer", endpoint=endpoint, rerun="off", record="no-camera", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "realtime", "behaviour": "combined",
                       "policy": "defined"})
    seen = {}

    def kill_controller():
        try:
            def running():
                sts = query_status(st.session, status_pattern("pioneer"), timeout=1.0)
                by = {x["service"]: x for x in sts}
                return "controller" in by and by.get("simulator", {}).get("last_tick", -1) >= 10 and by
            by = _wait(running, 30, "the realtime run at tick 10", poll=0.05)
            seen["pid"] = by["controller"]["pid"]
            os.kill(seen["pid"], signal.SIGKILL)
            sim = status_key("pioneer", "simulator", "simulator")
            seen["sim"] = _wait(lambda: [s for s in query_status(st.session, sim, timeout=1.0)
                                         if s["config"]["counters"]["held_ticks"] > 0], 30, "held ticks")[0]
        except BaseException as e:  # noqa: BLE001 - the test thread reports it
            seen["error"] = e
    try:
        st.start()
        threading.Thread(target=kill_controller, daemon=True).start()
        results = st.run_episodes(timeout=90)
    finally:
        paths = st.stop()
    assert "error" not in seen, repr(seen.get("error"))
    assert len(results) == 1 and results[0]["outcome"] in ("success", "crash", "timeout", "lost"), results
    events = [d for _, d, _ in read_messages(paths["mcap"], topics=["rg/pioneer/events"]) if d["source"] == "launcher/launcher"]
    assert [(e["data"]["service"], e["data"]["reason"]) for e in events if e["event"] == "restart"] == \
        [("controller", "killed by SIGKILL")]
    # while it was down the simulator stood the robot still rather than replay its last command
    assert seen["sim"]["config"]["counters"]["held_ticks"] >= 1
    cmds = [d for _, d, _ in read_messages(paths["mcap"], topics=["rg/pioneer/cmd"])]
    assert cmds[-1]["tick"] > seen["sim"]["last_tick"] - 5, "no command after the restart"


@pytest.mark.bus
def test_a_clean_exit_under_on_failure_ends_the_run_naming_the_service(tmp_path, endpoint):
    """`on-failure` (the default) restarts what dies, not what exits 0: a controller told
    `cmd=stop` ends the run within seconds, with an error naming it, not a stall."""
    scen = _scenarios(tmp_path / "s.json", ["combined-7", "combined-8"])
    st = Stack("pioneer", endpoint=endpoint, rerun="off", record="none", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "combined",
                       "policy": "defined"})
    ctl = status_key("pioneer", "controller", "controller")
    seen = {}

    def stop_controller():
        try:
            _wait(lambda: [s for s in query_status(st.session, ctl, timeout=1.0) if s["last_tick"] >= 5], 30, "tick 5")
            seen["t"] = time.monotonic()
            st._control("controller", "controller", "stop")
        except BaseException as e:  # noqa: BLE001 - the test thread reports it
            seen["error"] = e
    failed = None
    try:
        st.start()
        threading.Thread(target=stop_controller, daemon=True).start()
        st.run_episodes(timeout=60)
    except StackError as e:
        failed, t_failed = str(e), time.monotonic()
    finally:
        st.stop()
    assert "error" not in seen, repr(seen.get("error"))
    assert failed is not None and failed.startswith("service controller exited with code 0"), failed
    assert "on-failure" in failed, failed
    assert t_failed - seen["t"] < 5.0, "the run stalled before it ended"
