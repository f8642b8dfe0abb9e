"""docker-compose.yml from a stack file: one container per service plus a router.

`robograft compose pioneer` prints it (`--out docker-compose.yml` writes it). Every
container runs the image's `robograft` with a command built here, by the same functions a
multi-host run uses (`router_command`, `up_command`; tests/test_multihost.py runs them in
network namespaces): the router container `robograft router`, every other one `robograft up
ROBOT --connect tcp/router:7447 --only SERVICE`, so each service is supervised by a launcher
of its own and the simulator's container runs the episodes and prints the table.

Secure by default: the router container runs `robograft router --secure --access-dir
/app/access --stack STACK`, which makes the credentials and ACL at its first start in the
`./access` volume (kept over restarts), and is healthy once `users.txt` is there; every other
container waits for that, mounts the same directory read-only and runs its part with `--access
/app/access` (client sessions: peers would link past the ACL). `--insecure` writes the open
router of before (a private network the user trusts).

Containers are configured by environment only: the run's values are compose variables
(`${RG_SCENARIOS:-approach}`, ...) filled from the environment, or a `.env` file, of whoever
runs `docker-compose up`; robograft itself reads no environment variable. The file is
generated, so it cannot drift from the stack: tests/test_compose.py regenerates it and
compares, and checks it with `docker-compose config`.
"""
from __future__ import annotations

import sys
from pathlib import Path

from bus_schema import robot_kind

ROUTER_PORT = 7447
ROUTER_HOST = "router"  # the router container's name on the compose network
IMAGE = "robograft"

# `robograft up` flags a part takes, their compose variables and their defaults (the CLI's).
RUN_FLAGS = {"scenarios": ("RG_SCENARIOS", "approach"), "episodes": ("RG_EPISODES", "1"),
             "mode": ("RG_MODE", "lockstep"), "behaviour": ("RG_BEHAVIOUR", "combined"),
             "controller": ("RG_CONTROLLER", "defined"), "rerun": ("RG_RERUN", "off")}
# The Nao's learned parts: given explicitly, so a container never picks models/*-best by chance.
NAO_FLAGS = {"adapter": ("RG_ADAPTER", "geometric"), "mapper": ("RG_MAPPER", "modelled")}
RUN_DIR = ("RG_RUN_DIR", "recordings/compose")
ACCESS_DIR = "/app/access"  # in the containers: the router writes it, the parts read it
ACCESS_VOLUME = "./access"


def router_command(listen: str, access_dir: str | None = None, stacks=()) -> list[str]:
    """The command of a standalone router listening on `listen`: with `access_dir`, secure
    (user/password and ACL for the robots of `stacks`, credentials written there at its first
    start); without, open (`--insecure`) where that is beyond loopback."""
    from robograft.access import is_loopback
    cmd = ["robograft", "router", "--listen", listen]
    if access_dir is not None:
        if not stacks:
            raise ValueError("router_command: a secure router needs the stacks whose robots it serves")
        cmd += ["--secure", "--access-dir", access_dir]
        for st in stacks:
            cmd += ["--stack", st]
        return cmd
    return cmd + ([] if is_loopback(listen) else ["--insecure"])


def up_command(stack: str, connect: str, only, run: dict, run_dir: str, listen: str | None = None,
               session: str | None = None, access: str | None = None) -> list[str]:
    """The command of the part `only` of `stack` against the router at `connect` (with the
    credentials in the copy `access` of a secure router's access directory, when given).

    `run` holds a value for every flag of RUN_FLAGS (and NAO_FLAGS on a Nao stack)."""
    cmd = ["robograft", "up", stack, "--connect", connect, "--only", ",".join(only)]
    flags = {**RUN_FLAGS, **(NAO_FLAGS if _is_nao(stack) else {})}
    missing = [f for f in flags if f not in run]
    if missing:
        raise ValueError(f"up_command: no value for {', '.join(missing)}")
    for f in flags:
        cmd += [f"--{f}", str(run[f])]
    cmd += ["--run-dir", run_dir]
    if access:
        if session == "peer":
            raise ValueError("up_command: a part with --access runs client sessions (peers link past the ACL)")
        cmd += ["--access", access]
    if session:
        cmd += ["--session", session]
    if listen:
        from robograft.access import is_loopback
        cmd += ["--listen", listen] + ([] if is_loopback(listen) else ["--insecure"])
    return cmd


def _is_nao(stack: str) -> bool:
    return robot_kind(Path(stack).stem) == "nao"


def _var(name: str, default: str) -> str:
    return "${" + name + ":-" + default + "}"


def _restart(svc: dict) -> str:
    """Docker's restart policy for a service, from the stack file's when it has one."""
    r = svc.get("restart")
    r = r.get("policy") if isinstance(r, dict) else r
    return {"on-failure": "on-failure", "always": "always"}.get(str(r), "no")


def compose(stack: str, insecure: bool = False) -> dict:
    from robograft.launcher import load_stack
    spec = load_stack(stack)
    flags = {**RUN_FLAGS, **(NAO_FLAGS if _is_nao(stack) else {})}
    run = {f: _var(*v) for f, v in flags.items()}
    connect = f"tcp/{ROUTER_HOST}:{ROUTER_PORT}"
    base = {"build": ".", "image": IMAGE, "working_dir": "/app", "init": True}
    access = None if insecure else ACCESS_DIR
    router = {**base, "command": _Flow(router_command(f"tcp/0.0.0.0:{ROUTER_PORT}", access, [Path(stack).stem])),
              # other hosts' parts connect here
              "ports": [f"{_var('RG_ROUTER_PORT', str(ROUTER_PORT))}:{ROUTER_PORT}"]}
    depends: list | dict = [ROUTER_HOST]
    if access is not None:
        router["volumes"] = [f"{ACCESS_VOLUME}:{ACCESS_DIR}"]
        # The parts read credentials the router makes at its first start: they wait for them.
        router["healthcheck"] = {"test": _Flow(["CMD", "test", "-f", f"{ACCESS_DIR}/users.txt"]),
                                 "interval": "1s", "timeout": "5s", "retries": 60}
        depends = {ROUTER_HOST: {"condition": "service_healthy"}}
    services = {ROUTER_HOST: router}
    for svc in spec["services"]:
        name = svc["name"]
        volumes = ["./recordings:/app/recordings"] + ([f"{ACCESS_VOLUME}:{ACCESS_DIR}:ro"] if access else [])
        services[name] = {**base, "command": _Flow(up_command(stack, connect, [name], run, _var(*RUN_DIR),
                                                              access=access)),
                          "depends_on": depends, "volumes": volumes, "restart": _restart(svc)}
    return {"version": "3.8", "services": services}


class _Flow(list):
    """A command: one line, as it would be typed."""


def _dumper():
    import yaml  # here, not at import: `robograft --help` loads this module

    class _Dumper(yaml.SafeDumper):
        def ignore_aliases(self, data):  # every container spelt out, no &id001 anchors
            return True

    _Dumper.add_representer(_Flow, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))
    return yaml, _Dumper


def render(stack: str, insecure: bool = False) -> str:
    name = Path(stack).stem
    flag = " --insecure" if insecure else ""
    head = (f"# Generated by `robograft compose {name}{flag}` from stacks/{name}.yaml: do not edit, regenerate\n"
            f"# (`robograft compose {name}{flag} --out docker-compose.yml`). One container per service plus a\n"
            + ("# zenoh router, open (--insecure: a private network you trust); set RG_* variables\n" if insecure else
               f"# secure zenoh router (user/password + ACL; credentials made at its first start in {ACCESS_VOLUME}/,\n"
               "# mounted read-only into each service); set RG_* variables\n")
            + "# (environment or .env) to configure the run, e.g.\n"
            "#   RG_SCENARIOS=combined RG_EPISODES=2 docker-compose up --exit-code-from simulator\n")
    yaml, dumper = _dumper()
    return head + yaml.dump(compose(stack, insecure), Dumper=dumper, sort_keys=False, default_flow_style=False,
                            width=1000)


def cmd_compose(args) -> int:
    text = render(args.stack, args.insecure)
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("compose", help="docker-compose.yml for a stack: one container per service plus a router")
    p.add_argument("stack", help="stack name (stacks/<name>.yaml) or file")
    p.add_argument("--out", default=None, help="write here instead of printing")
    p.add_argument("--insecure", action="store_true",
                   help="an open router (no user/password, no ACL): only on a private network you trust; by default "
                        "the router is secure and its credentials are mounted into each service")
    p.set_defaults(fn=cmd_compose)
