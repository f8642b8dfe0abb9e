"""Option types and help shared by the CLI's commands.

`show_defaults` runs once over the whole parser (the product's commands and the ones the
procedures add through entry points), so every option's help says its default without
each module choosing a formatter.
"""
from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1 (`--episodes 0` would start a stack that runs nothing)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {v}")
    return v


def positive_float(text: str) -> float:
    """argparse type: seconds > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0, got {text!r}") from None
    if not 0 < v < 1e6:
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0, got {text}")
    return v


def int_list(lo: int = 0, hi: int | None = None):
    """argparse type factory: comma-separated whole numbers in [lo, hi] (`--seeds 0,1`), as a tuple."""
    def parse(text: str) -> tuple[int, ...]:
        try:
            vals = tuple(int(x) for x in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers, got {text!r}") from None
        if any(v < lo or (hi is not None and v > hi) for v in vals):
            raise argparse.ArgumentTypeError(f"expected whole numbers from {lo}" + (f" to {hi}" if hi is not None else "")
                                             + f", got {text!r}")
        return vals
    return parse


def subparsers_of(parser: argparse.ArgumentParser):
    """(command path, parser) for `parser` and every subcommand below it."""
    stack = [((), parser)]
    while stack:
        path, p = stack.pop()
        yield path, p
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    stack.append((path + (name,), sub))


def _says_default(help_text: str) -> bool:
    return "default" in help_text.lower() or "%(default)" in help_text


def show_defaults(parser: argparse.ArgumentParser) -> None:
    """Append '(default: X)' to every option's help that does not already say its default."""
    for _, p in subparsers_of(parser):
        for a in p._actions:
            if (not a.help or a.help == argparse.SUPPRESS or not a.option_strings or a.default in (None, False)
                    or a.default == argparse.SUPPRESS or isinstance(a, argparse._VersionAction)):
                continue
            if not _says_default(a.help):
                a.help += " (default: %(default)s)"


# ---- a config dataclass's fields as flags: default and help written once, in the dataclass ---
def field_docs(cls) -> dict[str, str]:
    """The docstring under each field of dataclass `cls` (`x: int = 1` then `\"\"\"what x is\"\"\"`)."""
    import ast
    import re
    import sys
    # the class's own lines, not inspect.getsource: that parses the whole module (tens of ms a
    # class, paid by every `robograft --help`)
    lines = open(sys.modules[cls.__module__].__file__, encoding="utf-8").read().splitlines()
    start = next(i for i, ln in enumerate(lines) if re.match(rf"\s*class {cls.__name__}\b", ln))
    indent = len(lines[start]) - len(lines[start].lstrip())
    end = next((i for i in range(start + 1, len(lines))
                if lines[i].strip() and len(lines[i]) - len(lines[i].lstrip()) <= indent), len(lines))
    body = ast.parse("\n".join(ln[indent:] for ln in lines[start:end])).body[0].body
    return {a.target.id: " ".join(b.value.value.split()) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr)
            and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)}


def config_flags(parser: argparse.ArgumentParser, cls, flags: dict[str, str], quick=None) -> None:
    """One option per field of `cls` named in `flags` (field -> flag): its help is the field's
    docstring, its default the dataclass's (and `quick`'s, where that config differs). A bool
    field is a switch that sets the other value (`--no-identity` for `nao_identity: bool = True`).
    Unset, an option leaves the field to the config the command starts from (`config_from_args`)."""
    import dataclasses
    fields = {f.name: f for f in dataclasses.fields(cls)}
    docs = {k: v.replace("%", "%%") for k, v in field_docs(cls).items()}  # argparse formats help with %
    for name, flag in flags.items():
        if name not in fields:
            raise ValueError(f"{cls.__name__} has no field {name!r} for {flag}")
        if name not in docs:
            raise ValueError(f"{cls.__name__}.{name} has no docstring: {flag} would have no help")
        default = fields[name].default
        if isinstance(default, bool):
            # the docstring says what the field does when true: a switch to false says so
            parser.add_argument(flag, dest=name, action="store_const", const=not default, default=None,
                                help=f"turns off: {docs[name]}" if default else docs[name])
            continue
        q = getattr(quick, name, default) if quick is not None else default
        said = f"default {default}" + (f"; --quick {q}" if q != default else "")
        typ = positive_int if isinstance(default, int) and default >= 1 else type(default)
        parser.add_argument(flag, dest=name, type=typ, default=None, metavar="N" if typ is positive_int else None,
                            help=f"{docs[name]} ({said})")


def config_from_args(cfg, args: argparse.Namespace, flags: dict[str, str]):
    """`cfg` with the fields whose options (config_flags's) were given."""
    import dataclasses
    return dataclasses.replace(cfg, **{n: v for n in flags if (v := getattr(args, n, None)) is not None})
