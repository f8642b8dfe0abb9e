"""docker-compose.yml is generated from the stack file, and docker-compose reads it as meant."""
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from robograft.compose import ACCESS_DIR, RUN_FLAGS, render, router_command, up_command
from robograft.launcher import load_stack

ROOT = Path(__file__).resolve().parent.parent


def test_the_committed_compose_file_is_the_one_the_stack_file_gives():
    assert (ROOT / "docker-compose.yml").read_text() == render("pioneer"), \
        "docker-compose.yml has drifted from stacks/pioneer.yaml: run `robograft compose pioneer --out docker-compose.yml`"


def test_one_container_per_service_plus_a_router_each_running_robograft():
    d = yaml.safe_load(render("nao"))
    names = [s["name"] for s in load_stack("nao")["services"]]
    assert list(d["services"]) == ["router", *names]
    for n in names:
        cmd = d["services"][n]["command"]
        assert cmd[:4] == ["robograft", "up", "nao", "--connect"] and cmd[cmd.index("--only") + 1] == n
        assert list(d["services"][n]["depends_on"]) == ["router"]
    # the Nao's learned parts are named, never left to whatever models/*-best a host has
    assert "--adapter" in d["services"]["adapter"]["command"] and "--mapper" in d["services"]["action_mapper"]["command"]


def test_a_part_needs_every_run_value():
    with pytest.raises(ValueError, match="no value for"):
        up_command("pioneer", "tcp/router:7447", ["detector"], {"scenarios": "approach"}, "recordings/x")


def test_docker_compose_reads_the_file_and_takes_its_configuration_from_the_environment(tmp_path):
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("no docker-compose here (Debian: apt-get install docker-compose); the file is still compared "
                    "with its stack above")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RG_", "COMPOSE_"))}
    env.update(RG_SCENARIOS="combined", RG_EPISODES="3")
    (tmp_path / "empty.env").write_text("")  # no .env of the developer's: the environment alone
    r = subprocess.run([exe, "-f", str(ROOT / "docker-compose.yml"), "--env-file", str(tmp_path / "empty.env"), "config"],
                       capture_output=True, text=True,
                       env=env, cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    services = yaml.safe_load(r.stdout)["services"]
    assert services["router"]["command"] == router_command("tcp/0.0.0.0:7447", ACCESS_DIR, ["pioneer"])
    run = {**{f: d for f, (_, d) in RUN_FLAGS.items()}, "scenarios": "combined", "episodes": "3"}
    for svc in load_stack("pioneer")["services"]:
        # the very command tests/test_multihost.py runs a part with, one service a container
        assert services[svc["name"]]["command"] == up_command("pioneer", "tcp/router:7447", [svc["name"]], run,
                                                              "recordings/compose", access=ACCESS_DIR), svc["name"]
