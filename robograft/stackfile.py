"""The error of a stack that cannot be what its file, its arguments or its run ask of it.

A leaf below the launcher and the parts of a stack across hosts (robograft/hosts.py), which
both raise it; `robograft.launcher.StackError` is this class.
"""
from __future__ import annotations


class StackError(RuntimeError):
    pass
