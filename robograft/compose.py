"""docker-compose.yml from a stack file: one container per service plus a router.

`robograft compose pioneer` prints it (`--out docker-compose.yml` writes it). Every
container runs the image's `robograft` with a command built here, by the same functions a
multi-host run uses (`router_command`, `up_command`; tests/test_multihost.py runs them in
network namespaces): the router container `robograft router`, every other one `robograft up
ROBOT --connect tcp/router:7447 --only SERVICE`, so each service is supervised by a launcher
of its own and the simulator's container runs the episodes and prints the table.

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


def router_command(listen: str) -> list[str]:
    """The command of a standalone router listening on `listen`: open (`--insecure`) where that is
    beyond loopback, as on compose's private network or the test's namespaces (a `--secure`
    router's access directory would have to be copied into every container: README, Across
    hosts)."""
    from robograft.access import is_loopback
    return ["robograft", "router", "--listen", listen] + ([] if is_loopback(listen) else ["--insecure"])


def up_command(stack: str, connect: str, only, run: dict, run_dir: str, listen: str | None = None,
               session: str | None = None) -> list[str]:
    """The command of the part `only` of `stack` against the router at `connect`.

    `run` holds a value for every flag of RUN_FLAGS (and NAO_FLAGS on a Nao stack)."""
    cmd = ["robograft", "up", stack, "--connect", connect, "--only", ",".join(only)]
    flags = {**RUN_FLAGS, **(NAO_FLAGS if _is_nao(stack) else {})}
    missing = [f for f in flags if f not in run]
    if missing:
        raise ValueError(f"up_command: no value for {', '.join(missing)}")
    for f in flags:
        cmd += [f"--{f}", str(run[f])]
    cmd += ["--run-dir", run_dir]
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


def compose(stack: str) -> dict:
    from robograft.launcher import load_stack
    spec = load_stack(stack)
    flags = {**RUN_FLAGS, **(NAO_FLAGS if _is_nao(stack) else {})}
    run = {f: _var(*v) for f, v in flags.items()}
    connect = f"tcp/{ROUTER_HOST}:{ROUTER_PORT}"
    base = {"build": ".", "image": IMAGE, "working_dir": "/app", "init": True}
    services = {ROUTER_HOST: {**base, "command": _Flow(router_command(f"tcp/0.0.0.0:{ROUTER_PORT}")),
                              # other hosts' parts connect here
                              "ports": [f"{_var('RG_ROUTER_PORT', str(ROUTER_PORT))}:{ROUTER_PORT}"]}}
    for svc in spec["services"]:
        name = svc["name"]
        services[name] = {**base, "command": _Flow(up_command(stack, connect, [name], run, _var(*RUN_DIR))),
                          "depends_on": [ROUTER_HOST], "volumes": ["./recordings:/app/recordings"],
                          "restart": _restart(svc)}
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


def render(stack: str) -> str:
    name = Path(stack).stem
    head = (f"# Generated by `robograft compose {name}` from stacks/{name}.yaml: do not edit, regenerate\n"
            f"# (`robograft compose {name} --out docker-compose.yml`). One container per service plus a\n"
            "# zenoh router; set RG_* variables (environment or .env) to configure the run, e.g.\n"
            "#   RG_SCENARIOS=combined RG_EPISODES=2 docker-compose up --exit-code-from simulator\n")
    yaml, dumper = _dumper()
    return head + yaml.dump(compose(stack), Dumper=dumper, sort_keys=False, default_flow_style=False, width=1000)


def cmd_compose(args) -> int:
    text = render(args.stack)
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
    p.set_defaults(fn=cmd_compose)
