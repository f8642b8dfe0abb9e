"""One concept, one flag name, in every command (issue 22: `eval --controller` beside
`up --policy`). The test walks every command's options, the procedures' included (their
entry points), and fails when

* a command offers a retired name (`robograft.cli.RENAMED`: refused with the name to use);
* one option of a command has two long names (`--out-dir` / `--docs`);
* two commands reach the same setting (argparse's `dest`) by different names, unless the
  setting is named for different things (DIFFERENT_CONCEPTS, each with why);
* two names of one known synonym group are both in use across the commands.

The checker is run on a parser with a clash planted too, so it is seen to fail. (`drive
--scenario` names the one scenario a drive is in, `--scenarios` the set a run runs: two
things, and both take one scenario's name, e.g. combined-2.)
"""
from __future__ import annotations

import argparse
from collections import defaultdict

import pytest

from robograft.cli import RENAMED, build_parser, main, parse_args, subcommands

# Names people reach for when they mean the same thing: at most one of each group may be used.
SYNONYMS = [
    {"--controller", "--policy", "--ctl"},
    {"--models-dir", "--models", "--model-dir", "--dir"},
    {"--jobs", "--workers", "--processes", "--procs", "-j"},
    {"--recordings", "--work", "--work-dir", "--recordings-dir", "--cache"},
    {"--out-dir", "--docs", "--docs-dir", "--output-dir"},
    {"--scenarios", "--scenario-set", "--set"},
    {"--episodes", "--episodes-per-scenario", "--n-episodes"},
    {"--no-progress", "--quiet-progress", "--progress-off"},
    {"--listen", "--endpoint", "--bind"},
]
# Settings whose one dest holds different things in different commands.
DIFFERENT_CONCEPTS = {
    "start": "drive --start is a start pose; replay --from a sim time to start at; reproduce --from the stage to resume at",
}


def options(parser: argparse.ArgumentParser) -> list[tuple[str, tuple[str, ...], str]]:
    """(command, the option's names, its dest) of every option of every command."""
    return [(cmd, tuple(a.option_strings), a.dest) for cmd, p in sorted(subcommands(parser).items())
            for a in p._actions if a.option_strings and a.dest != "help"]


def clashes(parser: argparse.ArgumentParser) -> list[str]:
    found = []
    opts = options(parser)
    used = defaultdict(set)  # flag -> commands
    for cmd, names, _ in opts:
        for n in names:
            used[n].add(cmd)
    for old in RENAMED:
        if old in used:
            found.append(f"{old} is retired for {RENAMED[old]}, yet {sorted(used[old])} offer it")
    for cmd, names, dest in opts:
        longs = [n for n in names if n.startswith("--")]
        if len(longs) > 1:
            found.append(f"{cmd}: one option has two names {longs}")
    by_dest = defaultdict(lambda: defaultdict(set))
    for cmd, names, dest in opts:
        for n in names:
            if n.startswith("--"):
                by_dest[dest][n].add(cmd)
    for dest, names in sorted(by_dest.items()):
        if len(names) > 1 and dest not in DIFFERENT_CONCEPTS:
            found.append(f"setting {dest!r} has the names " + ", ".join(f"{n} ({', '.join(sorted(c))})"
                                                                        for n, c in sorted(names.items())))
    for group in SYNONYMS:
        if len(inuse := sorted(n for n in group if n in used)) > 1:
            found.append("one concept, names " + ", ".join(f"{n} ({', '.join(sorted(used[n]))})" for n in inuse))
    return found


def test_every_command_names_a_concept_as_the_others_do():
    p = build_parser()
    assert {"up", "eval", "swap", "migrate", "adapt", "reproduce", "lfd"} <= set(subcommands(p))  # procedures too
    assert clashes(p) == []


@pytest.mark.parametrize("plant", [
    ("up", ["--policy"], {}),                          # a retired name back
    ("lfd", ["--out-dir2", "--docs-out"], {}),         # two names for one option
    ("models", ["--model-path"], {"dest": "models_dir"}),  # one setting, another name than the others'
    ("select", ["--workers-n"], {"dest": "jobs"}),
    ("runs", ["--work-dir"], {}),                      # a synonym of --recordings
])
def test_the_check_sees_a_clash(plant):
    cmd, names, kw = plant
    p = build_parser()
    subcommands(p)[cmd].add_argument(*names, **kw)
    assert clashes(p), f"planting {names} on {cmd} went unseen"


def test_a_flag_of_another_command_is_refused_by_this_commands_parser(capsys):
    for argv, said in ((["up", "pioneer", "--policy", "models/controller-best"],
                        "--policy is called --controller"),
                       (["up", "pioneer", "--in-process"], "--in-process is an option of eval, not of up"),
                       (["eval", "--controler", "defined"], "did you mean --controller?"),
                       (["runs", "--dir", "x"], "--dir is called --recordings"),
                       (["models", "--dir", "x"], "--dir is called --models-dir")):
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2
        assert f"usage: robograft {argv[0]} " in err and f"robograft {argv[0]}: error: unrecognized arguments" in err, err
        assert said in err, err


def test_every_command_a_message_or_doc_recommends_exists_with_its_flags():
    """Each `robograft CMD --flag` quoted in the code's messages and in docs/ names a command
    and flags that exist (placeholders such as {robot} or NAME aside)."""
    import re
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent
    subs = subcommands(build_parser())
    files = [f for d in ("robograft", "experiments", "services", "sim", "learning") for f in (root / d).rglob("*.py")]
    files += sorted((root / "docs").rglob("*.md"))
    wrong, seen = [], 0
    for f in files:
        for quoted in re.findall(r"`robograft ([^`]*)`", f.read_text()):
            for i, part in enumerate(re.split(r"&&|\|", quoted)):
                if i and not part.strip().startswith("robograft "):
                    continue  # `robograft ps | head`: another program
                toks = part.strip().removeprefix("robograft ").split()
                if not toks or "{" in toks[0] or toks[0].isupper() or toks[0].startswith("-"):
                    continue
                seen += 1
                if toks[0] not in subs:
                    wrong.append(f"{f.relative_to(root)}: `robograft {quoted}`: no command {toks[0]!r}")
                    continue
                mine = {o for a in subs[toks[0]]._actions for o in a.option_strings}
                for t in toks[1:]:
                    flag = t.split("{")[0].split("=")[0].strip("'\",;)")
                    if flag.startswith("--") and flag not in mine:
                        wrong.append(f"{f.relative_to(root)}: `robograft {quoted}`: {toks[0]} has no {flag}")
    assert seen > 40 and not wrong, "\n".join(wrong)


@pytest.mark.parametrize("mode", ["quick", "full"])
def test_reproduces_stages_call_their_commands_with_flags_that_exist(mode, capsys):
    """A renamed flag must not stop `robograft reproduce` at its second stage, 20 minutes in."""
    from pathlib import Path

    from experiments.reproduce import stages
    from robograft.cli import parse_args
    argvs = [argv for _, argv in stages(mode, Path("d"), Path("m"), Path("r")) if argv]
    assert len(argvs) >= 4
    for argv in argvs:
        try:
            parse_args(build_parser(), argv)
        except SystemExit:
            pytest.fail(f"reproduce runs `robograft {' '.join(argv)}`, which is refused: {capsys.readouterr().err}")


def test_a_configs_flags_take_their_help_and_default_from_the_dataclass():
    """config_flags: a field's default and docstring are written once, in its dataclass."""
    import dataclasses

    from robograft.options import config_flags, config_from_args

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        jobs: int = 2
        """worker processes"""
        report: bool = True
        """report the rows here"""
        bare: int = 3

    p = argparse.ArgumentParser()
    config_flags(p, Cfg, {"jobs": "--jobs", "report": "--no-report"}, quick=Cfg(jobs=1))
    helps = {a.option_strings[0]: a.help for a in p._actions if a.option_strings}
    assert helps["--jobs"] == "worker processes (default 2; --quick 1)"
    assert helps["--no-report"] == "turns off: report the rows here"
    assert config_from_args(Cfg(), p.parse_args([]), {"jobs": "", "report": ""}) == Cfg()  # unset: the config's own
    assert config_from_args(Cfg(), p.parse_args(["--jobs", "4", "--no-report"]), {"jobs": "", "report": ""}) \
        == Cfg(jobs=4, report=False)
    with pytest.raises(SystemExit):
        p.parse_args(["--jobs", "0"])  # a count: positive_int, as every --jobs
    with pytest.raises(ValueError, match="Cfg.bare has no docstring"):
        config_flags(argparse.ArgumentParser(), Cfg, {"bare": "--bare"})
    with pytest.raises(ValueError, match="no field 'nope'"):
        config_flags(argparse.ArgumentParser(), Cfg, {"nope": "--nope"})


def test_select_and_adapt_read_their_options_into_their_configs():
    from experiments.ch4 import adapt
    from experiments import select
    from robograft.options import config_from_args
    p = build_parser()
    a = config_from_args(adapt.QUICK, parse_args(p, ["adapt", "--quick", "--jobs", "3"]), adapt.FLAGS)
    assert (a.workers, a.epochs) == (3, adapt.QUICK.epochs)
    s = config_from_args(select.SelectConfig(), parse_args(p, ["select", "--no-identity", "--cached-only"]), select.FLAGS)
    assert (s.nao_identity, s.cached_only, s.nao_report, s.jobs) == (False, True, True, 2)
