"""`up`, `eval` and `demo` run a typed RunSpec: every option of `up` and `eval` lands on one of
its fields, an option it has no field for is refused (not dropped), and what a command does not
offer keeps the default written once in robograft/runspec.py."""
from __future__ import annotations

import argparse
import dataclasses

import pytest

from robograft.cli import build_parser, parse_args, subcommands
from robograft.runspec import RunSpec


@pytest.mark.parametrize("cmd", ["up", "eval"])
def test_every_option_of_up_and_eval_is_a_field(cmd):
    fields = {f.name for f in dataclasses.fields(RunSpec)}
    dests = {a.dest for a in subcommands(build_parser(procedures=False))[cmd]._actions
             if a.dest not in ("help", "stack_name", "robot")}
    assert dests <= fields, sorted(dests - fields)


def test_options_become_fields_and_the_rest_keep_their_defaults():
    p = build_parser(procedures=False)
    up = RunSpec.from_args(parse_args(p, ["up", "nao", "--episodes", "3", "--mapper", "models/m", "--only",
                                          "simulator,detector", "--rerun", "off"]), "nao")
    assert (up.stack, up.cmd, up.episodes, up.mapper, up.only, up.rerun) == ("nao", "up", 3, "models/m",
                                                                            "simulator,detector", "off")
    ev = RunSpec.from_args(parse_args(p, ["eval", "--robot", "omni", "--in-process"]), "omni")
    assert (ev.stack, ev.cmd, ev.in_process) == ("omni", "eval", True)
    assert ev.only is None and ev.foxglove is None and ev.extra_args == {}  # eval offers neither: RunSpec's defaults
    assert ev.but(adapter="geometric").adapter == "geometric" and ev.adapter is None  # frozen: a changed copy


def test_an_option_with_no_field_is_refused_by_name():
    ns = argparse.Namespace(cmd="up", stack_name="pioneer", episodes=1, fn=None, colour="red")
    with pytest.raises(TypeError, match="colour"):
        RunSpec.from_args(ns, "pioneer")
