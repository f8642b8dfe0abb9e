"""Access control (robograft/access.py): open listeners beyond loopback refused, and a `--secure`
stack whose router lets no stranger in and no service do another's job."""
from __future__ import annotations

import json
import os
import stat
import threading
import time

import msgpack
import pytest
import zenoh

from bus_schema import alive_pattern, ctl_key, header, status_key
from robograft import access
from robograft.launcher import Stack, StackError
from robograft.pipeline import Pipeline
from sim import scenario as scenario_mod
from tests.conftest import write_scenarios


# ---- refusals (no bus) ---------------------------------------------------------------------------
@pytest.mark.parametrize("ep", ["tcp/0.0.0.0:7447", "tcp/192.0.2.4:7447", "tcp/[::]:7447"])
def test_listening_beyond_loopback_is_refused_without_secure_or_insecure(ep):
    with pytest.raises(access.AccessError, match=r"--secure .*--insecure"):
        access.check_listen(ep, secure=False, insecure=False)
    access.check_listen(ep, secure=True, insecure=False)
    access.check_listen(ep, secure=False, insecure=True)
    with pytest.raises(StackError, match="beyond loopback"):
        Stack("pioneer", endpoint=ep)


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447"])
def test_loopback_stays_open(ep):
    access.check_listen(ep, secure=False, insecure=False)


def test_router_beyond_loopback_is_refused_with_words(capsys):
    from robograft.cli import main
    assert main(["router", "--listen", "tcp/0.0.0.0:7"]) == 2
    err = capsys.readouterr().err
    assert "beyond loopback" in err and "--insecure" in err and "Traceback" not in err


def test_secure_needs_client_sessions_on_the_embedded_router():
    with pytest.raises(StackError, match="peer sessions"):
        Stack("pioneer", secure=True, session_mode="peer")
    with pytest.raises(StackError, match="embedded router"):
        Stack("pioneer", secure=True, connect="tcp/127.0.0.1:7447")


def test_acl_gives_each_right_to_its_owner_only():
    a = access.acl("nao", ["simulator", "detector", "gaze", "adapter", "controller", "action_mapper", "recorder"])
    who = {p["rules"][0]: next(s["usernames"] for s in a["subjects"] if s["id"] == p["subjects"][0])
           for p in a["policies"]}
    assert "simulator" not in who["put-camera"] and {"detector", "observer", "launcher"} <= set(who["put-camera"])
    assert "action_mapper" not in who["put-cmd"] and "controller" in who["put-cmd"]
    assert "detector" not in who["put-obs"] and "adapter" in who["put-obs"]
    assert "adapter" not in who["put-obs_as"] and "controller" not in who["put-decision"]
    assert "launcher" not in who["control"] and "recorder" in who["control"]
    assert who["read-only"] == ["observer"]
    keys = {r["id"]: r["key_exprs"] for r in a["rules"]}
    assert keys["put-cmd"] == ["rg/nao/cmd"] and keys["put-obs_as"] == ["rg/nao/obs_as/**"]
    assert "rg/nao/@ctl/**" in keys["control"]


# ---- a secure stack (bus) ------------------------------------------------------------------------
def _declared(session, timeout: float = 10.0) -> None:
    """Return once the router has taken every declaration `session` made so far: a liveliness
    query's answer comes back on the same link, after them (the services' tokens answer it)."""
    replies = list(session.liveliness().get(alive_pattern("pioneer"), timeout=timeout))
    assert replies, "no liveliness token answered: the router did not take this session's declarations"


def _poses(mcap: str) -> list[tuple]:
    from mcap.reader import make_reader
    poses = {}
    with open(mcap, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["rg/pioneer/pose"]):
            d = msgpack.unpackb(m.data)
            poses[d["tick"]] = (d["x"], d["y"])
    return [poses[t] for t in sorted(poses)]


def _client(endpoint, creds=None, timeout_ms=2000):
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/timeout_ms", str(timeout_ms))
    if creds is not None:
        c.insert_json5("transport/auth/usrpwd", json.dumps(creds))
    return zenoh.open(c)


@pytest.mark.bus
def test_secure_stack_keeps_strangers_out_and_each_service_to_its_job(endpoint, tmp_path):
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    d = json.loads(scen.read_text())
    d["scenarios"][0]["timeout_s"] = 6.0  # 60 ticks are enough to forge into
    scen.write_text(json.dumps(d))
    st = Stack("pioneer", endpoint=endpoint, rerun="off", run_dir=tmp_path / "run", quiet=True, secure=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "approach",
                       "policy": "defined"})
    sessions, seen, forged, stop = {}, {"cmd": [], "observer_put": []}, {"n": 0}, threading.Event()

    def attach():
        acc = st.access_dir
        creds = lambda role: json.loads((acc / f"{role}.json").read_text())  # noqa: E731
        # A stranger (no credentials) and a wrong password: no session at all.
        for bad in (None, {"user": "controller", "password": "guess"}):
            with pytest.raises(zenoh.ZError):
                _client(endpoint, bad, timeout_ms=1000)
        sessions["forger"] = _client(endpoint, creds("detector"))  # a real service's name, the wrong role
        sessions["observer"] = zenoh.open(zenoh.Config.from_file(str(acc / "observer.json5")))
        sessions["witness"] = _client(endpoint, creds("recorder"))

        def on_cmd(s):
            seen["cmd"].append(msgpack.unpackb(s.payload.to_bytes())["source"])
        sessions["observer"].declare_subscriber("rg/pioneer/cmd", on_cmd)
        sessions["witness"].declare_subscriber("rg/pioneer/observed",
                                               lambda s: seen["observer_put"].append(s.payload.to_bytes()))

        def on_frame(s):  # a command for every tick, reversing at full speed, signed as itself
            if stop.is_set():
                return
            tick = msgpack.unpackb(s.payload.to_bytes())["tick"]
            h = header(forged["n"], 0.0, tick, 0, "forger/forger")
            sessions["forger"].put("rg/pioneer/cmd", msgpack.packb({**h, "kind": "pioneer", "v": -0.75, "w": 2.0}))
            forged["n"] += 1
        sessions["forger"].declare_subscriber("rg/pioneer/camera", on_frame)
        for s in sessions.values():  # each subscription at the router before tick 0
            _declared(s)

    try:
        st.start(before_simulator=attach)
        # The observer reads and cannot write; the forger cannot swap nor stop a service.
        sessions["observer"].put("rg/pioneer/observed", b"x")
        swaps = list(sessions["forger"].get(f"{ctl_key('pioneer', 'swap')}?service=controller&model=defined",
                                            timeout=2.0))
        stops = list(sessions["forger"].get(f"{status_key('pioneer', 'controller', 'controller')}?cmd=stop",
                                            timeout=2.0))
        results = st.run_episodes(timeout=120)
        stop.set()
        alive = {p.name: p.popen.poll() is None for p in st.procs.values()}
    finally:
        stop.set()
        for s in sessions.values():
            s.close()
        paths = st.stop()
    assert forged["n"] > 10, "the forger never saw a frame: the test did not test"
    local = Pipeline("pioneer", "defined", "approach").run(scenario_mod.load(str(scen))[0], 0)
    assert [(r["outcome"], r["ticks"]) for r in results] == [(local.outcome, local.ticks)]
    # The router let none of the forger's commands in: the observer, who reads every cmd, saw
    # the action mapper's only, and the robot went the in-process run's way, pose for pose.
    assert seen["cmd"] and set(seen["cmd"]) == {"action_mapper/action_mapper"}, set(seen["cmd"])
    assert _poses(paths["mcap"]) == [tuple(p) for p in local.path]
    assert len(seen["cmd"]) >= local.ticks - 1
    assert seen["observer_put"] == []
    assert swaps == [] and stops == [] and all(alive.values()), (swaps, stops, alive)
    acc = tmp_path / "run" / "access"
    for f in acc.iterdir():
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o600, f
    assert paths["mcap"]


# ---- @ctl/swap takes a model, nothing else ----------------------------------------------------------
def test_a_swap_request_names_a_service_and_a_model_and_nothing_else():
    from robograft.launcher import load_stack, swap_request
    spec = load_stack("nao")
    pack = lambda d: msgpack.packb(d)  # noqa: E731
    assert swap_request(spec, pack({"service": "adapter", "model": "geometric", "args": []})) == \
        ("adapter", ["--model", "geometric"], 30.0)
    assert swap_request(spec, pack({"service": "controller", "timeout": 5})) == ("controller", [], 5.0)
    for bad, words in (({"service": "recorder", "args": ["--out", "/etc/passwd"]}, "never free-form"),
                       ({"service": "adapter", "model": "--out=/tmp/x"}, "not a model name"),
                       ({"service": "adapter", "model": "x" * 600}, "not a model name"),
                       ({"service": "adapter", "model": 7}, "not a model name"),
                       ({"service": "shell", "model": "geometric"}, "not a service of this stack"),
                       ({"service": "adapter", "cmd": "rm"}, "service, model and timeout only"),
                       ({"service": "adapter", "timeout": 1e9}, "timeout"),
                       ({"service": "adapter", "timeout": True}, "timeout"),
                       ([1, 2], "service, model and timeout only")):
        with pytest.raises(StackError, match=words):
            swap_request(spec, pack(bad))
    with pytest.raises(StackError, match="not msgpack"):
        swap_request(spec, b"\xc1")


# ---- a secure standalone router (robograft router --secure) and its parts -----------------------------
def _robograft(args, log, env=None):
    import subprocess
    import sys
    with open(log, "wb") as f:
        return subprocess.Popen([sys.executable, "-m", "robograft.cli", *args], stdout=f, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True)


def _stop(procs):
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(15)
        except Exception:  # noqa: BLE001 - a part that will not stop: its group goes
            os.killpg(p.pid, 9)
            p.wait(5)


@pytest.mark.bus
def test_a_secure_standalone_router_holds_each_host_to_its_roles(endpoint, tmp_path):
    """Router, two parts (each with its own copy of the access directory, as two hosts would
    have), a stranger, a wrong password and a forger with a real service's credentials."""
    import shutil
    import subprocess
    import sys

    from mcap.reader import make_reader

    from tests.test_multihost import wait_for_line
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    acc = tmp_path / "router-access"
    env = dict(os.environ, ROBOGRAFT_RUNTIME_DIR=str(tmp_path / "rt"))
    router = _robograft(["router", "--listen", endpoint, "--secure", "--access-dir", str(acc)], tmp_path / "router.log",
                        env)
    procs, sessions, forged, stop = [router], {}, {"n": 0}, threading.Event()
    seen = []
    try:
        wait_for_line(tmp_path / "router.log", "router listening", router, 30)
        for f in [acc, *acc.rglob("*")]:
            assert stat.S_IMODE(os.stat(f).st_mode) == (0o700 if f.is_dir() else 0o600), f
        creds = lambda role: json.loads((acc / "pioneer" / f"{role}.json").read_text())  # noqa: E731
        assert creds("simulator")["user"] == "pioneer.simulator"
        for bad in (None, {"user": "pioneer.action_mapper", "password": "guess"}):
            with pytest.raises(zenoh.ZError):
                _client(endpoint, bad, timeout_ms=1000)
        sessions["forger"] = _client(endpoint, creds("detector"))
        sessions["observer"] = zenoh.open(zenoh.Config.from_file(str(acc / "observer.json5")))
        sessions["observer"].declare_subscriber(
            "rg/pioneer/cmd", lambda s: seen.append(msgpack.unpackb(s.payload.to_bytes())["source"]))

        def on_frame(s):  # a command for every tick, reversing at full speed
            if not stop.is_set():
                tick = msgpack.unpackb(s.payload.to_bytes())["tick"]
                h = header(forged["n"], 0.0, tick, 0, "forger/forger")
                sessions["forger"].put("rg/pioneer/cmd", msgpack.packb({**h, "kind": "pioneer", "v": -0.75, "w": 2.0}))
                forged["n"] += 1
        sessions["forger"].declare_subscriber("rg/pioneer/camera", on_frame)
        run = {"scenarios": str(scen), "episodes": "1", "mode": "lockstep", "behaviour": "approach",
               "rerun": "off", "run-dir": str(tmp_path / "run")}
        flags = [a for k, v in run.items() for a in (f"--{k}", v)]
        hosts = {}
        for host, only in (("ctl", "detector,controller,action_mapper"), ("sim", "recorder,simulator")):
            shutil.copytree(acc, tmp_path / host)  # what each host has: its own copy
            hosts[host] = _robograft(["up", "pioneer", "--connect", endpoint, "--access", str(tmp_path / host),
                                      "--only", only, *flags], tmp_path / f"{host}.log", env)
            procs.append(hosts[host])
        rc = {h: p.wait(120) for h, p in hosts.items()}
        stop.set()
        # A host whose copy is stale (the router's directory made again since): told so at once.
        shutil.copytree(acc, tmp_path / "stale")
        (tmp_path / "stale" / "pioneer" / "launcher.json").write_text(
            json.dumps({"user": "pioneer.launcher", "password": "an-older-one"}))
        t0 = time.monotonic()
        stale = subprocess.run([sys.executable, "-m", "robograft.cli", "up", "pioneer", "--connect", endpoint,
                                "--access", str(tmp_path / "stale"), "--only", "detector", *flags],
                               capture_output=True, text=True, env=env, timeout=60)
        stale_s = time.monotonic() - t0
        swaps = list(sessions["forger"].get(f"{ctl_key('pioneer', 'swap')}?service=controller&model=defined",
                                            timeout=1.0))
    finally:
        stop.set()
        for s in sessions.values():
            s.close()
        _stop(procs)
    logs = {h: (tmp_path / f"{h}.log").read_text() for h in ("sim", "ctl")}
    assert rc == {"ctl": 0, "sim": 0}, logs
    assert "approach-5     #0  success" in logs["sim"], logs["sim"]
    assert forged["n"] > 10, "the forger never saw a frame: the test did not test"
    assert swaps == []
    assert stale.returncode == 2 and "answers but refuses this part's credentials (--access" in stale.stderr, stale.stderr
    assert "Traceback" not in stale.stderr and stale_s < 30, stale_s  # not the 60 s wait for a router to come up
    assert seen and set(seen) == {"action_mapper/action_mapper"}  # the observer reads, the real cmds only
    cmds, poses = [], {}
    with open(tmp_path / "run" / "pioneer.mcap", "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            if ch.message_encoding != "msgpack":  # a standard channel, for the viewers
                continue
            d = msgpack.unpackb(m.data)
            if ch.topic == "rg/pioneer/cmd":
                cmds.append(d["source"])
            elif ch.topic == "rg/pioneer/pose":
                poses[d["tick"]] = (d["x"], d["y"])
    local = Pipeline("pioneer", "defined", "approach").run(scenario_mod.load(str(scen))[0], 0)
    assert set(cmds) == {"action_mapper/action_mapper"} and len(cmds) >= local.ticks - 1, cmds[:5]
    assert [poses[t] for t in sorted(poses)] == [tuple(p) for p in local.path]  # no forged command taken


def test_a_router_of_several_robots_gives_each_robots_rights_to_its_own_services_only(tmp_path):
    from robograft.router import served_stacks
    stacks = served_stacks(["pioneer", "nao", "explore-pioneer"])
    assert set(stacks) == {"pioneer", "nao"} and "explorer" in stacks["pioneer"]  # one robot's two stacks: the union
    lay = access.Layout(tmp_path / "acc", stacks, per_robot=True)
    a = access.acl_of(lay)
    who = {p["rules"][0]: next(s["usernames"] for s in a["subjects"] if s["id"] == p["subjects"][0])
           for p in a["policies"]}
    assert "pioneer.simulator" not in who["pioneer:put-camera"] and "nao.simulator" in who["pioneer:put-camera"]
    assert "nao.simulator" not in who["nao:put-camera"] and "pioneer.simulator" in who["nao:put-camera"]
    assert {"pioneer.action_mapper", "pioneer.explorer"}.isdisjoint(who["pioneer:put-cmd"])
    assert "nao.action_mapper" in who["pioneer:put-cmd"] and "observer" in who["pioneer:put-cmd"]
    assert "pioneer.launcher" not in who["pioneer:control"] and "nao.launcher" in who["pioneer:control"]
    assert who["read-only"] == ["observer"]
    keys = {r["id"]: r["key_exprs"] for r in a["rules"]}
    assert keys["nao:put-cmd"] == ["rg/nao/cmd"] and keys["pioneer:control"][0] == "rg/pioneer/@ctl/**"
    # Written twice (a router restarted on its directory): the same passwords, the copies stay good.
    first = access.write(lay, "tcp/0.0.0.0:7447")
    before = (first / "users.txt").read_text()
    access.write(lay, "tcp/0.0.0.0:7447")
    assert (first / "users.txt").read_text() == before
    assert json.loads((first / "nao" / "gaze.json").read_text())["user"] == "nao.gaze"
    obs = json.loads((first / "observer.json5").read_text())
    assert obs["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert obs["transport"]["auth"]["usrpwd"]["user"] == "observer"
