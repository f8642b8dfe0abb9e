"""Secure by default beyond the host (issue 27, item 3): compose's router, a TLS key others can
read, `ps` / `swap` / `replay --connect` with `--access` / `--tls`, and SIGTERM's exit code."""
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from robograft.compose import ACCESS_DIR, render
from robograft.launcher import load_stack
from tests.test_cli import cli  # noqa: F401 - the CLI fixture (main in-process, its own runtime dir)


def test_compose_writes_a_secure_router_whose_credentials_every_service_mounts():
    d = yaml.safe_load(render("nao"))
    router = d["services"]["router"]
    cmd = router["command"]
    assert cmd[:2] == ["robograft", "router"] and "--insecure" not in cmd
    assert cmd[cmd.index("--access-dir") + 1] == ACCESS_DIR and "--secure" in cmd and cmd[cmd.index("--stack") + 1] == "nao"
    assert f"./access:{ACCESS_DIR}" in router["volumes"]
    assert router["healthcheck"]["test"] == ["CMD", "test", "-f", f"{ACCESS_DIR}/users.txt"]
    for svc in load_stack("nao")["services"]:
        s = d["services"][svc["name"]]
        assert s["command"][s["command"].index("--access") + 1] == ACCESS_DIR, svc["name"]
        assert f"./access:{ACCESS_DIR}:ro" in s["volumes"]  # read-only: only the router writes credentials
        # the credentials are made at the router's first start: a part waits until they are there
        assert s["depends_on"] == {"router": {"condition": "service_healthy"}}
        assert "--session" not in s["command"]  # auto: client sessions, which the router's ACL sees


def test_compose_insecure_writes_the_open_router_and_no_credentials():
    d = yaml.safe_load(render("pioneer", insecure=True))
    assert d["services"]["router"]["command"][-1] == "--insecure"
    assert "volumes" not in d["services"]["router"] and "healthcheck" not in d["services"]["router"]
    for name, s in d["services"].items():
        assert "--access" not in s["command"] and "--secure" not in s["command"], name
    assert "--insecure" in render("pioneer", insecure=True).splitlines()[0]


def test_the_cli_compose_is_secure_unless_told(cli, tmp_path):
    rc, out, _ = cli("compose", "pioneer")
    assert rc == 0 and "--secure" in out and "--insecure" not in out
    rc, out, _ = cli("compose", "pioneer", "--insecure")
    assert rc == 0 and "--insecure" in out and "--secure" not in out


def _pem_dir(d: Path, key_mode: int) -> Path:
    d.mkdir(parents=True)
    for f, kind in (("ca.pem", "CERTIFICATE"), ("cert.pem", "CERTIFICATE"), ("key.pem", "PRIVATE KEY")):
        (d / f).write_text(f"-----BEGIN {kind}-----\nMIIB\n-----END {kind}-----\n")
    os.chmod(d / "key.pem", key_mode)
    return d


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_a_tls_key_others_can_read_is_refused_naming_the_file_and_its_mode(cli, tmp_path, mode):
    d = _pem_dir(tmp_path / "certs", mode)
    key = d / "key.pem"
    for argv in (["router", "--listen", "tls/127.0.0.1:7", "--tls", d],
                 ["up", "pioneer", "--connect", "tls/127.0.0.1:7", "--tls", d, "--rerun", "off",
                  "--run-dir", tmp_path / "run"],
                 ["ps", "--connect", "tls/127.0.0.1:7", "--tls", d]):
        rc, _, err = cli(*argv)
        assert rc == 2, (argv, err)
        assert str(key) in err and f"mode {mode:04o}" in err and "chmod 600" in err, (argv, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    from services.runtime import tls_config
    os.chmod(key, 0o600)
    assert tls_config(d)["listen_private_key"] == str(key.resolve())  # the owner's alone: taken


def test_access_and_tls_go_with_connect_for_ps_swap_and_replay(cli, tmp_path):
    certs = _pem_dir(tmp_path / "certs", 0o600)
    for argv, words in ((["ps", "--access", tmp_path], "--access"), (["ps", "--tls", certs], "--tls"),
                        (["swap", "controller", "--access", tmp_path], "--access"),
                        (["ps", "--connect", "tcp/127.0.0.1:7", "--tls", certs], "no tls/HOST:PORT"),
                        (["ps", "--connect", "tls/127.0.0.1:7"], "give --tls DIR"),
                        (["ps", "--connect", "tcp/127.0.0.1:7", "--access", tmp_path / "nowhere"], "no such directory")):
        rc, _, err = cli(*argv)
        assert rc == 2 and words in err and "Traceback" not in err, (argv, err)
    rc, _, err = cli("ps", "--access", tmp_path)
    assert "goes with --connect EP" in err


def test_an_access_directory_of_two_robots_needs_the_robot_named(cli, tmp_path):
    from robograft import access
    from robograft.control import credentials_file
    root = access.write(access.Layout(tmp_path / "acc", {"pioneer": ["simulator"], "nao": ["simulator"]},
                                      per_robot=True), "tcp/127.0.0.1:7")
    from robograft.errors import UsageError
    with pytest.raises(UsageError, match="holds credentials for nao, pioneer: say which with --robot"):
        credentials_file(root, None, "launcher")
    with pytest.raises(UsageError, match="no credentials for robot omni"):
        credentials_file(root, "omni", "launcher")
    assert credentials_file(root, "nao", "simulator") == ("nao", str((root / "nao" / "simulator.json").resolve()))
    run = access.write(access.Layout(tmp_path / "run-access", {"pioneer": ["simulator"]}), "tcp/127.0.0.1:7")
    assert credentials_file(run, None, "launcher")[1] == str((run / "launcher.json").resolve())


def test_replay_authenticates_as_the_owner_of_the_keys_it_puts():
    from robograft.replay import ReplayError, replay_role
    assert replay_role(["camera", "events", "joints", "pose"]) == "simulator"
    assert replay_role(["obs"]) == "detector"
    assert replay_role(["events"]) == "simulator"
    with pytest.raises(ReplayError, match="replay the keys of one owner at a time"):
        replay_role(["camera", "obs"])


def _start(argv, log):
    with open(log, "wb") as f:
        return subprocess.Popen([sys.executable, "-m", "robograft.cli", *argv], stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)


def _wait_line(log: Path, text: str, proc, timeout: float = 30) -> None:
    t_end = time.monotonic() + timeout
    while text not in log.read_text(errors="replace"):
        assert proc.poll() is None and time.monotonic() < t_end, log.read_text()
        time.sleep(0.05)  # polling the log for the line


@pytest.mark.bus
def test_ps_reaches_a_secure_router_with_access_and_is_refused_with_wrong_credentials(endpoint, tmp_path):
    acc = tmp_path / "acc"
    router = _start(["router", "--listen", endpoint, "--secure", "--access-dir", str(acc)], tmp_path / "router.log")
    try:
        _wait_line(tmp_path / "router.log", "router listening", router)
        ps = [sys.executable, "-m", "robograft.cli", "ps", "--connect", endpoint]
        r = subprocess.run([*ps, "--access", str(acc)], capture_output=True, text=True, timeout=60)
        # let in: nothing runs there yet, and it says so
        assert r.returncode == 1 and "no live services" in r.stdout, (r.stdout, r.stderr)
        # stolen-looking credentials: the launcher's user name, another password
        stolen = tmp_path / "stolen"
        shutil.copytree(acc, stolen)
        f = stolen / "pioneer" / "launcher.json"
        f.write_text(f.read_text().replace('"password": "', '"password": "x'))
        r = subprocess.run([*ps, "--access", str(stolen)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 1 and "refused this session's credentials" in r.stderr, (r.stdout, r.stderr)
        assert "Traceback" not in r.stderr
        # and without any: refused too (the router lets no anonymous session in)
        r = subprocess.run(ps, capture_output=True, text=True, timeout=60)
        assert r.returncode != 0 and "no live services" not in r.stdout, (r.stdout, r.stderr)
    finally:
        router.send_signal(signal.SIGTERM)
        rc = router.wait(30)
    assert rc == 143, (tmp_path / "router.log").read_text()  # 128 + SIGTERM
    assert "router stopped" in (tmp_path / "router.log").read_text()
