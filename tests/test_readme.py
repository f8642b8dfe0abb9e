"""The README's commands say what they do: every `robograft` command of README.md is parsed by
the CLI's own parser (a flag renamed or gone fails here), and a command followed by lines
`# > ...` is run and its first output lines compared with them (`...` ends a line cut short;
runs of spaces count as one). A stack run gets a router port and a run directory of the
test's own."""
from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PREFIX = ".venv/bin/robograft"
SHELL_OPS = {"&&", "||", "&", ";", "|"}


def commands() -> list[tuple[list[str], list[str]]]:
    """(argv after `robograft`, the `# > ` lines below it) of every robograft command in the README's sh blocks."""
    out = []
    for block in re.findall(r"```sh\n(.*?)```", (ROOT / "README.md").read_text(), re.S):
        lines = block.replace("\\\n", " ").splitlines()
        for i, line in enumerate(lines):
            if not line.startswith(PREFIX):
                continue
            shown = []
            for nxt in lines[i + 1:]:
                if not nxt.startswith("# > "):
                    break
                shown.append(nxt[4:])
            segments = [[]]
            for tok in shlex.split(line, comments=True):
                if tok in SHELL_OPS:
                    segments.append([])
                else:
                    segments[-1].append(tok)
            segments = [seg for seg in segments if seg]
            for j, seg in enumerate(segments):
                if seg[0] == PREFIX:
                    out.append((seg[1:], shown if j == len(segments) - 1 else []))
    return out


def same(got: str, want: str) -> bool:
    got, want = " ".join(got.split()), " ".join(want.split())
    return got.startswith(want[:-3].rstrip()) if want.endswith("...") else got == want


def test_the_readme_has_commands_and_shows_what_some_print():
    cmds = commands()
    assert len(cmds) > 40 and sum(bool(shown) for _, shown in cmds) >= 5
    assert same("a  b   c d", "a b c d") and same("abc def", "abc ...") and not same("abc", "abd")


@pytest.mark.parametrize("argv", [c for c, _ in commands()], ids=lambda a: " ".join(a)[:60])
def test_every_readme_command_parses(argv, capsys):
    from robograft.cli import build_parser, parse_args
    try:
        args = parse_args(build_parser(), argv)
    except SystemExit as e:  # --version exits 0 once it has printed; anything else is a refusal
        assert e.code == 0, f"`robograft {' '.join(argv)}` is refused: {capsys.readouterr().err}"
        return
    assert callable(args.fn)


def _shown():
    for argv, shown in commands():
        if shown:
            bus = argv[0] in ("up", "eval") and "--in-process" not in argv
            yield pytest.param(argv, shown, id=" ".join(argv)[:60], marks=[pytest.mark.bus] if bus else [])


@pytest.mark.parametrize("argv,shown", list(_shown()))
def test_a_readme_command_prints_what_the_readme_says(argv, shown, capsys, monkeypatch, tmp_path, request):
    from robograft.cli import main
    monkeypatch.chdir(ROOT)
    if argv[0] in ("up", "eval") and "--in-process" not in argv:
        endpoint = request.getfixturevalue("endpoint")
        argv = [*argv, "--listen", endpoint, "--run-dir", str(tmp_path / "run"), "--rerun", "off"]
    try:
        rc = main(argv)
    except SystemExit as e:  # --version
        rc = e.code
    assert rc == 0
    got = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert len(got) >= len(shown) and all(same(g, w) for g, w in zip(got, shown)), \
        f"`robograft {' '.join(argv)}` printed\n" + "\n".join(got[:len(shown)]) + "\nwhere the README says\n" + "\n".join(shown)
