"""One Pioneer stack over three hosts: Linux network namespaces that the test makes itself.

    router     192.0.2.1   robograft router
    sim host   192.0.2.2   robograft up pioneer --only recorder,simulator
    ctl host   192.0.2.3   robograft up pioneer --only detector,controller,action_mapper

The hosts are joined by veth pairs on a bridge in a fourth (switch) namespace; addresses come
from the documentation range 192.0.2.0/24 and exist inside those namespaces only. Each
namespace has its own loopback, so the parts reach each other through the router's address
or not at all. The commands are the ones docker-compose.yml runs (robograft.compose builds
both). Peer sessions listen on their host's address (`--listen tcp/192.0.2.N:0`), so
camera frames go from the sim host to the detector directly.
"""
import os
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from robograft.compose import RUN_FLAGS, router_command, up_command
from robograft.pipeline import Pipeline
from sim import scenario as scenario_mod
from tests.conftest import write_scenarios

pytestmark = pytest.mark.bus

NET = "192.0.2"
HOSTS = {"router": 1, "sim": 2, "ctl": 3}


def _ip(*args, check=True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


# why this machine cannot make the hosts, or None: the one check robograft chaos makes too
from robograft.netns import problem as namespaces_problem  # noqa: E402


class Hosts:
    """Three namespaces on one bridge; `run(host, cmd)` starts a process in one of them."""

    def __init__(self):
        tag = f"rg{os.getpid() % 100000}"
        self.ns = {h: f"{tag}{h}" for h in HOSTS}
        self.switch = f"{tag}sw"
        self.procs: list[subprocess.Popen] = []
        self.made: list[str] = []
        try:
            self._make(tag)
        except BaseException:
            self.close()
            raise

    def _make(self, tag: str) -> None:
        for ns in [self.switch, *self.ns.values()]:
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for h, n in HOSTS.items():
            ns, inner, outer = self.ns[h], f"{tag}h{n}", f"{tag}s{n}"
            # made inside the namespaces: nothing of the test's ever sits in the machine's own
            _ip("link", "add", inner, "netns", ns, "type", "veth", "peer", "name", outer, "netns", self.switch)
            _ip("-n", self.switch, "link", "set", outer, "master", "br0")
            _ip("-n", self.switch, "link", "set", outer, "up")
            _ip("-n", ns, "addr", "add", f"{NET}.{n}/24", "dev", inner)
            _ip("-n", ns, "link", "set", inner, "up")

    def run(self, host: str, cmd: list[str], log: Path) -> subprocess.Popen:
        # `robograft` of the compose file is this interpreter's robograft.
        argv = [sys.executable, "-m", "robograft.cli", *cmd[1:]] if cmd[0] == "robograft" else cmd
        with open(log, "wb") as f:
            p = subprocess.Popen(["ip", "netns", "exec", self.ns[host], *argv], stdout=f, stderr=subprocess.STDOUT,
                                 start_new_session=True)
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, 9)  # the part's launcher and the services it started
                p.wait(5)
        for ns in reversed(self.made):  # the veth pairs go with their namespaces
            _ip("netns", "del", ns, check=False)


def wait_for_line(path: Path, text: str, proc: subprocess.Popen, timeout: float) -> None:
    import time
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if text in path.read_text(errors="replace"):
            return
        assert proc.poll() is None, f"{proc.args} exited {proc.returncode}:\n{path.read_text()}"
        time.sleep(0.05)  # polling a log file for the line
    raise AssertionError(f"no {text!r} in {path} after {timeout} s:\n{path.read_text()}")


def test_one_stack_over_three_hosts_runs_a_lockstep_episode_to_success(tmp_path):
    why = namespaces_problem()
    if why is not None:
        pytest.skip(why)
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    router = f"tcp/{NET}.{HOSTS['router']}:7447"
    run = {**{f: d for f, (_, d) in RUN_FLAGS.items()}, "scenarios": str(scen), "behaviour": "approach"}
    run_dir = str(tmp_path / "run")
    hosts = Hosts()
    try:
        # All at once, as docker-compose starts its containers: a part waits for the router.
        r = hosts.run("router", router_command(router), tmp_path / "router.log")
        parts = {h: hosts.run(h, up_command("pioneer", router, only, run, run_dir, session="peer",
                                            listen=f"tcp/{NET}.{HOSTS[h]}:0"), tmp_path / f"{h}.log")
                 for h, only in (("ctl", ["detector", "controller", "action_mapper"]), ("sim", ["recorder", "simulator"]))}
        wait_for_line(tmp_path / "router.log", "router listening", r, 30)
        rc = {h: p.wait(120) for h, p in parts.items()}
        logs = {h: (tmp_path / f"{h}.log").read_text() for h in parts}
        assert rc == {"sim": 0, "ctl": 0}, logs
    finally:
        hosts.close()
    assert not [ns for ns in hosts.made if ns in _ip("netns", "list").stdout]
    # The sim host printed the table; the other served until the run ended.
    assert "approach-5     #0  success" in logs["sim"], logs["sim"]
    assert "served until the run ended (run_end)" in logs["ctl"], logs["ctl"]
    # The recording, read back with the mcap library: every key of the stack, and the poses
    # of the in-process run of the same episode (lockstep is deterministic across hosts).
    poses, topics, outcome = {}, set(), None
    with open(Path(run_dir) / "pioneer.mcap", "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            if ch.message_encoding != "msgpack":  # a standard channel, for the viewers
                continue
            topics.add(ch.topic)
            d = msgpack.unpackb(m.data)
            if ch.topic == "rg/pioneer/pose":
                poses[d["tick"]] = (d["x"], d["y"])
            elif ch.topic == "rg/pioneer/events" and d["event"] == "episode_end":
                outcome = d["data"]["outcome"]
    assert {f"rg/pioneer/{k}" for k in ("camera", "pose", "obs", "decision", "cmd", "events")} <= topics
    assert outcome == "success"
    local = Pipeline("pioneer", "defined", "approach").run(scenario_mod.load(scen)[0], 0)
    assert [poses[t] for t in sorted(poses)] == [tuple(p) for p in local.path]


def test_a_part_names_services_of_its_stack_only():
    from robograft.hosts import PartError, check_only
    from robograft.launcher import load_stack
    spec = load_stack("pioneer")
    assert check_only(spec, "simulator,recorder") == ["recorder", "simulator"]  # the stack file's order
    with pytest.raises(PartError, match="has no service gaze"):
        check_only(spec, "detector,gaze")


def test_a_model_that_is_not_on_this_host_is_refused_by_name(tmp_path, monkeypatch):
    from robograft.hosts import PartError, check_model_here
    from robograft.launcher import Stack
    st = Stack("pioneer", only=["controller"], run_dir=tmp_path, params={"behaviour": "approach", "mode": "lockstep",
                                                                         "policy": "models/controller-elsewhere"})
    svc = next(s for s in st.spec["services"] if s["name"] == "controller")
    with pytest.raises(PartError, match="model 'models/controller-elsewhere' is not on this host .* run controller "
                                        r"\(--only\) on the host that has it"):
        st.spawn(svc)
    assert st.procs == {}  # refused before a process started
    check_model_here(svc, ["--policy", "defined"])  # built in: nothing to look for
    # A swap's new instance that died of it: the refusal says where the model is missing.
    from types import SimpleNamespace
    from robograft.hosts import missing_model_note
    dead = SimpleNamespace(name="controller", popen=SimpleNamespace(args=st.command(svc, "controller-1", True)))
    assert "'models/controller-elsewhere' is not on this host" in missing_model_note(st.spec, dead)
    monkeypatch.chdir(tmp_path)  # a host without models/
    with pytest.raises(PartError, match="models/controller-best"):
        check_model_here(svc, ["--policy", "models/controller-best"])


def test_a_part_whose_simulator_never_comes_says_so_and_gives_up_at_its_run_timeout(tmp_path):
    """On one host (loopback): a real standalone router and a part without the simulator. It
    reminds that no simulator was seen, and `--run-timeout` ends it with an error saying so."""
    import time

    from tests.conftest import free_port
    ep = f"tcp/127.0.0.1:{free_port()}"
    bin_dir = Path(sys.executable).parent
    env = dict(os.environ, RG_REMIND_S="1")
    router = subprocess.Popen([str(bin_dir / "robograft"), "router", "--listen", ep],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        r = subprocess.run([str(bin_dir / "robograft"), "up", "pioneer", "--connect", ep, "--only", "detector",
                            "--run-timeout", "4", "--run-dir", str(tmp_path / "run")],
                           capture_output=True, text=True, timeout=90, env=env)
        took = time.monotonic() - t0
    finally:
        router.terminate()
        router.wait(15)
    assert r.returncode == 2, r.stderr[-2000:]
    assert f"no simulator of rg/pioneer at {ep} after" in r.stderr, r.stderr[-2000:]
    assert f"run did not finish within 4 s (no simulator of rg/pioneer was ever seen at {ep})" in r.stderr
    assert "Traceback" not in r.stderr
    assert took < 60


@pytest.mark.parametrize("raw", ["abc", "0", "-5", "inf", "nan"])
def test_a_reminder_interval_that_is_not_seconds_is_refused_naming_the_variable(raw, monkeypatch):
    from robograft.hosts import REMIND_ENV, PartError, remind_interval
    monkeypatch.setenv(REMIND_ENV, raw)
    with pytest.raises(PartError, match=rf"{REMIND_ENV}='{raw}': seconds between reminders"):
        remind_interval()
    monkeypatch.setenv(REMIND_ENV, "1.5")
    assert remind_interval() == 1.5
