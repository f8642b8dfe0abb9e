"""TLS between hosts (robograft/access.py, services/runtime.tls_config): the README's openssl
commands make a CA and a certificate per host, a `robograft router --tls` on a `tls/`
endpoint carries a Pioneer episode for `up --connect tls/... --tls DIR`, and sessions
without a certificate of that CA, or a router whose certificate names another address,
do not link. Bad certificate directories are refused by name, before anything starts."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from tests.conftest import free_port, write_scenarios

ROOT = Path(__file__).resolve().parent.parent


def readme_cert_commands() -> str:
    """The README's block that makes the CA and the hosts' certificates."""
    blocks = re.findall(r"```sh\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    made = [b for b in blocks if "openssl req -x509" in b]
    assert len(made) == 1, "README 'Across hosts' has one block of openssl commands"
    return made[0]


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """certs/{router,sim,ctl} for 127.0.0.{1,2,3} and certs/stranger of another CA, made by the
    README's commands."""
    if shutil.which("openssl") is None:
        pytest.skip("no openssl command to make the test's CA and certificates (apt-get install openssl)")
    d = tmp_path_factory.mktemp("tls")
    script = readme_cert_commands().replace("192.0.2.", "127.0.0.")
    subprocess.run(["sh", "-e", "-c", script], cwd=d, check=True, capture_output=True)
    other = d / "other"
    other.mkdir()
    subprocess.run(["sh", "-e", "-c", script.replace("robograft CA", "another CA")], cwd=other, check=True,
                   capture_output=True)
    stranger = d / "certs" / "stranger"
    shutil.copytree(other / "certs" / "sim", stranger)
    shutil.copy(d / "certs" / "ca.pem", stranger / "ca.pem")  # trusts our CA, its own cert is not ours
    return d / "certs"


def _session(endpoint: str, tls: dict | None) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/timeout_ms", "1000")
    if tls is not None:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(c)


def test_the_readme_commands_make_a_ca_and_a_certificate_per_host(certs):
    for host, addr in (("router", "127.0.0.1"), ("sim", "127.0.0.2"), ("ctl", "127.0.0.3")):
        for f in ("ca.pem", "cert.pem", "key.pem"):
            assert (certs / host / f).is_file(), (host, f)
        text = subprocess.run(["openssl", "x509", "-in", str(certs / host / "cert.pem"), "-noout", "-text"],
                              capture_output=True, text=True, check=True).stdout
        assert f"IP Address:{addr}" in text and "TLS Web Client Authentication" in text
        subprocess.run(["openssl", "verify", "-CAfile", str(certs / "ca.pem"), str(certs / host / "cert.pem")],
                       check=True, capture_output=True)


@pytest.mark.bus
def test_a_tls_router_carries_an_episode_and_keeps_out_sessions_without_the_ca(certs, tmp_path):
    from services.runtime import tls_config
    from tests.test_access import _robograft, _stop
    from tests.test_multihost import wait_for_line
    ep = f"tls/127.0.0.1:{free_port()}"
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    env = dict(os.environ, ROBOGRAFT_RUNTIME_DIR=str(tmp_path / "rt"))
    router = _robograft(["router", "--listen", ep, "--tls", str(certs / "router")], tmp_path / "router.log", env)
    procs = [router]
    try:
        wait_for_line(tmp_path / "router.log", "router listening", router, 30)
        up = _robograft(["up", "pioneer", "--connect", ep, "--tls", str(certs / "sim"), "--scenarios", str(scen),
                         "--episodes", "1", "--mode", "lockstep", "--behaviour", "approach", "--rerun", "off",
                         "--run-dir", str(tmp_path / "run")], tmp_path / "up.log", env)
        procs.append(up)
        # Meanwhile, sessions that must not link: no TLS at all, our CA but no certificate of
        # it (mutual TLS), a certificate of another CA, and plain TCP on the TLS port.
        ca_only = {"root_ca_certificate": str(certs / "ca.pem")}
        refused = {}
        for name, target, tls in (("no tls", ep, None), ("ca, no certificate", ep, ca_only),
                                  ("another CA's certificate", ep, tls_config(certs / "stranger")),
                                  ("plain tcp", ep.replace("tls/", "tcp/"), None)):
            try:
                _session(target, tls).close()
                refused[name] = False
            except zenoh.ZError:
                refused[name] = True
        with _session(ep, tls_config(certs / "ctl")):  # a certificate of the CA links
            pass
        rc = up.wait(120)
        # A part whose certificate is not of the router's CA is told so at once.
        stranger = subprocess.run([sys.executable, "-m", "robograft.cli", "up", "pioneer", "--connect", ep, "--tls",
                                   str(certs / "stranger"), "--only", "detector", "--rerun", "off", "--run-dir",
                                   str(tmp_path / "run2")], capture_output=True, text=True, env=env, timeout=60)
    finally:
        _stop(procs)
    log = (tmp_path / "up.log").read_text()
    assert rc == 0 and "approach-5     #0  success" in log, log
    assert all(refused.values()), refused
    assert stranger.returncode == 2 and "answers but refuses this part's certificate (--tls" in stranger.stderr, \
        stranger.stderr
    assert (tmp_path / "run" / "pioneer.mcap").stat().st_size > 0


@pytest.mark.bus
def test_a_part_links_only_to_a_router_whose_certificate_names_the_address_it_dials(certs):
    from robograft.router import open_router
    from services.runtime import tls_config
    port = free_port()
    # The sim host's certificate names 127.0.0.2: at 127.0.0.1 whoever presents it is not the router.
    with open_router([f"tls/127.0.0.1:{port}", f"tls/127.0.0.2:{port}"], tls=certs / "sim"):
        with pytest.raises(zenoh.ZError):
            _session(f"tls/127.0.0.1:{port}", tls_config(certs / "ctl"))
        _session(f"tls/127.0.0.2:{port}", tls_config(certs / "ctl")).close()


@pytest.mark.bus
def test_secure_and_tls_together_parts_ps_and_the_observer(certs, tmp_path):
    """The README's recommendation between hosts: a `--secure --tls` router, two parts each with
    its own certificate and copy of the access directory, `robograft ps` on a part's host (the
    run file names the launcher's credentials and the certificates), and the observer's file."""
    import msgpack

    from tests.test_access import _robograft, _stop
    from tests.test_multihost import wait_for_line
    ep = f"tls/127.0.0.1:{free_port()}"
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    acc = tmp_path / "access"
    env = dict(os.environ, ROBOGRAFT_RUNTIME_DIR=str(tmp_path / "rt"))
    router = _robograft(["router", "--listen", ep, "--tls", str(certs / "router"), "--secure", "--access-dir",
                         str(acc)], tmp_path / "router.log", env)
    procs, seen, sessions = [router], [], []
    run = ["--scenarios", str(scen), "--episodes", "1", "--mode", "lockstep", "--behaviour", "approach",
           "--rerun", "off", "--run-dir", str(tmp_path / "run")]
    try:
        wait_for_line(tmp_path / "router.log", "router listening", router, 30)
        observer = zenoh.open(zenoh.Config.from_file(str(acc / "observer.json5")))
        sessions.append(observer)
        observer.declare_subscriber("rg/pioneer/cmd",
                                    lambda s: seen.append(msgpack.unpackb(s.payload.to_bytes())["source"]))
        parts = {}
        for host, only in (("ctl", "detector,controller,action_mapper"), ("sim", "recorder,simulator")):
            shutil.copytree(acc, tmp_path / host)
            parts[host] = _robograft(["up", "pioneer", "--connect", ep, "--tls", str(certs / host), "--access",
                                      str(tmp_path / host), "--only", only, *run], tmp_path / f"{host}.log", env)
            procs.append(parts[host])
            if host == "ctl":  # it serves until the run ends: ps sees it, through TLS, as its launcher
                wait_for_line(tmp_path / "ctl.log", "waiting for the run's end", parts["ctl"], 60)
                ps = subprocess.run([sys.executable, "-m", "robograft.cli", "ps"], capture_output=True, text=True,
                                    env=env, timeout=60)
        rc = {h: p.wait(120) for h, p in parts.items()}
    finally:
        for x in sessions:
            x.close()
        _stop(procs)
    logs = {h: (tmp_path / f"{h}.log").read_text() for h in parts}
    assert rc == {"ctl": 0, "sim": 0}, logs
    assert "approach-5     #0  success" in logs["sim"], logs["sim"]
    assert ps.returncode == 0, ps.stderr
    assert all(f" {svc} " in ps.stdout for svc in ("detector", "controller", "action_mapper")), ps.stdout
    assert seen and set(seen) == {"action_mapper/action_mapper"}


# ---- bad input: named, one line, before anything starts ---------------------------------------------
from tests.test_cli import cli  # noqa: E402,F401 - the CLI fixture (main in-process, its own runtime dir)


def _broken_certs(certs: Path, tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """name -> (a certificates directory, the file its error must name)"""
    out = {}
    for name, f, damage in (("missing key", "key.pem", "rm"), ("cert a directory", "cert.pem", "dir"),
                            ("ca not PEM", "ca.pem", "garbage"), ("a certificate for the key", "key.pem", "cert"),
                            ("a key for the certificate", "cert.pem", "key"), ("an encrypted key", "key.pem", "enc")):
        d = tmp_path / name.replace(" ", "-")
        shutil.copytree(certs / "sim", d)
        (d / f).unlink()
        if damage == "dir":
            (d / f).mkdir()
        elif damage == "garbage":
            (d / f).write_bytes(b"\x00not a certificate")
        elif damage == "enc":
            (d / f).write_text("-----BEGIN ENCRYPTED PRIVATE KEY-----\nMIIB\n-----END ENCRYPTED PRIVATE KEY-----\n")
        elif damage in ("cert", "key"):
            shutil.copy(certs / "sim" / f"{damage}.pem", d / f)
        out[name] = (d, str(d / f))
    return out


def test_a_broken_certificates_directory_is_refused_naming_the_file(cli, certs, tmp_path):
    for name, (d, named) in _broken_certs(certs, tmp_path).items():
        for argv in (["router", "--listen", "tls/127.0.0.1:7", "--tls", d],
                     ["up", "pioneer", "--connect", "tls/127.0.0.1:7", "--tls", d, "--rerun", "off",
                      "--run-dir", tmp_path / "run"]):
            rc, _, err = cli(*argv)
            assert rc == 2 and named in err and len(err.strip().splitlines()) == 1, (name, argv, err)
            assert "Traceback" not in err


@pytest.fixture
def pem_shaped(tmp_path) -> Path:
    """certs/{sim,router} holding files of the right PEM shape (what is checked before a link
    is tried), made without openssl: the flag checks below never open a link."""
    for host in ("sim", "router"):
        d = tmp_path / "pem" / host
        d.mkdir(parents=True)
        for f, kind in (("ca.pem", "CERTIFICATE"), ("cert.pem", "CERTIFICATE"), ("key.pem", "PRIVATE KEY")):
            (d / f).write_text(f"-----BEGIN {kind}-----\nMIIB\n-----END {kind}-----\n")
        os.chmod(d / "key.pem", 0o600)  # as openssl writes a key: the owner's alone
    return tmp_path / "pem"


def test_tls_flags_and_endpoints_go_together(cli, pem_shaped, tmp_path):
    certs = pem_shaped
    for argv, words in ((["up", "pioneer", "--connect", "tcp/127.0.0.1:7", "--tls", certs / "sim"], "no tls/HOST:PORT"),
                        (["up", "pioneer", "--connect", "tls/127.0.0.1:7"], "give --tls DIR"),
                        (["router", "--listen", "tls/127.0.0.1:7"], "give --tls DIR"),
                        (["up", "pioneer", "--connect", "tls/127.0.0.1:7", "--tls", certs / "sim", "--session", "peer"],
                         "run client sessions (what --session auto gives with --tls) over TLS"),
                        (["router", "--listen", "tcp/127.0.0.1:7", "--tls", certs / "router"], "no tls/HOST:PORT")):
        rc, _, err = cli(*argv, *(["--rerun", "off", "--run-dir", tmp_path / "run"] if argv[0] == "up" else []))
        assert rc == 2 and words in err and "Traceback" not in err, (argv, err)


def test_a_broken_access_directory_is_refused_naming_what_is_missing(cli, tmp_path):
    from robograft import access
    good = access.write(access.Layout(tmp_path / "acc", {"pioneer": ["detector", "simulator"]}, per_robot=True),
                        "tcp/127.0.0.1:7")
    shutil.copytree(good, tmp_path / "no-detector")
    (tmp_path / "no-detector" / "pioneer" / "detector.json").unlink()
    shutil.copytree(good, tmp_path / "bad-launcher")
    (tmp_path / "bad-launcher" / "pioneer" / "launcher.json").write_text("{not json")
    nao = tmp_path / "nao-only"
    access.write(access.Layout(nao, {"nao": ["detector"]}, per_robot=True), "tcp/127.0.0.1:7")
    up = ["up", "pioneer", "--connect", "tcp/127.0.0.1:7", "--rerun", "off", "--run-dir", tmp_path / "run"]
    for acc, words in ((tmp_path / "absent", f"--access {tmp_path / 'absent'}: no such directory"),
                       (tmp_path / "no-detector", str(tmp_path / "no-detector" / "pioneer" / "detector.json")),
                       (tmp_path / "bad-launcher", str(tmp_path / "bad-launcher" / "pioneer" / "launcher.json")),
                       (nao, "no credentials for robot pioneer (it has: nao); start the router with --stack pioneer")):
        rc, _, err = cli(*up, "--access", acc, "--only", "detector")
        assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, (acc, err)
    # --access is a standalone router's: not for the embedded one, nor for peers.
    rc, _, err = cli("up", "pioneer", "--access", good, "--rerun", "off", "--run-dir", tmp_path / "run")
    assert rc == 2 and "--connect" in err and "Traceback" not in err, err
    rc, _, err = cli(*up, "--access", good, "--session", "peer", "--only", "detector")
    assert rc == 2 and "peers link past the router" in err, err
    for argv, words in ((["router", "--listen", "tcp/127.0.0.1:7", "--secure"], "--secure and --access-dir DIR go together"),
                        (["router", "--listen", "tcp/127.0.0.1:7", "--stack", "nao"], "without --secure"),
                        (["router", "--listen", "tcp/127.0.0.1:7", "--secure", "--access-dir", tmp_path],
                         "holds other files and no users.txt"),
                        (["router", "--listen", "tcp/127.0.0.1:7", "--secure", "--access-dir", good, "--stack", "robot9"],
                         "--stack 'robot9'")):
        rc, _, err = cli(*argv)
        assert rc == 2 and words in err and "Traceback" not in err, (argv, err)
