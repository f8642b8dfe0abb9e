"""What `robograft up`, `eval` and `demo` run, as one typed record.

A command's options become a RunSpec once, at the command line's edge (`RunSpec.from_args`):
`up` and `eval` take different options (`eval` has no --only, `up` no --in-process), and every
field a command does not offer keeps the default written here, once. `demo` builds its runs as
RunSpecs directly. The launcher, the checks and the run itself read the fields, never a
Namespace.
"""
from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class RunSpec:
    stack: str
    """stacks/<name>.yaml, a stack file, or a body (`up omni`, `eval --robot nao`)"""
    cmd: str = "up"
    """the command that runs it (`up` or `eval`): what the run file and the checks name"""
    episodes: int = 1
    """seeded episodes per scenario"""
    scenarios: str = "approach"
    mode: str = "lockstep"
    behaviour: str = "combined"
    controller: str = "defined"
    adapter: str | None = None
    """the input adapter (a body with a head: None lets validation's choice run)"""
    mapper: str | None = None
    listen: str | None = None
    rerun: str = "off"
    record: str = "all"
    run_dir: str | None = None
    session: str = "auto"
    connect: str | None = None
    only: str | None = None
    secure: bool = False
    insecure: bool = False
    access: str | None = None
    tls: str | None = None
    run_timeout: float | None = None
    foxglove: int | None = None
    in_process: bool = False
    json: str | None = None
    ray: str | None = None
    """`eval --ray [ADDRESS]`: the in-process episodes on a Ray cluster ('auto': a local one)"""
    extra_args: dict = field(default_factory=dict)
    """per service, arguments added to its stack file's (the adapter's and mapper's --model)"""

    @classmethod
    def from_args(cls, args: argparse.Namespace, stack: str) -> "RunSpec":
        """The options `args` has (a command's parser sets them all, with their defaults); the
        rest as declared above. An option no field holds is a bug here, not a silent drop."""
        given = {k: v for k, v in vars(args).items() if k not in ("fn", "stack_name", "robot")}
        unknown = sorted(set(given) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise TypeError(f"RunSpec has no field for the option(s) {', '.join(unknown)}")
        return cls(stack=stack, **given)

    def but(self, **changes) -> "RunSpec":
        return dataclasses.replace(self, **changes)
