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
