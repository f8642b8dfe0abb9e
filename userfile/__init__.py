"""Files a user writes (scenarios, stacks, bodies, model metadata, access inputs): an unknown
key is refused, never ignored.

A typo'd key that is silently dropped runs a different experiment from the one written down
(`"obstacles": [0.8, 0]` ran with no ball and reported success). So every loader of a user's
file goes through this module, which sits below every floor (it imports nothing of ours):

* ``refuse_unknown(d, known, where, error=UnknownKeyError)`` -- raise ``error`` if the map ``d``
  has a key outside ``known``. For loaders that check their values by hand. ``error`` lets a
  loader raise its own type too (``class MyKeyError(UnknownKeyError, MyFormatError)``), so its
  callers' ``except MyFormatError`` still catches it.
* ``convert(obj, Type, where)`` -- an already parsed document (``json.loads``, ``yaml.safe_load``)
  into ``Type``, a ``msgspec.Struct`` declared with ``forbid_unknown_fields=True``; nested Structs,
  lists and optionals of them are checked at every depth. Any decode error becomes a
  :class:`UserFileError` saying where; an unknown key an :class:`UnknownKeyError`.
* ``read(path, Type)`` -- the same from a ``.json``, ``.yaml`` or ``.yml`` file, ``where`` = the path.

The message names the file (``where``, with the place in the document, e.g.
``scenarios[0]``), the unknown key, and the known keys, the closest match first::

    combined.json: scenarios[0]: unknown key 'obstacles' (did you mean 'obstacle'?); known keys: obstacle, ...
"""
from __future__ import annotations

import difflib
import json
import re
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path

import msgspec

__all__ = ["UserFileError", "UnknownKeyError", "refuse_unknown", "convert", "read", "closest_first"]


class UserFileError(ValueError):
    """A file a user wrote does not hold what it should; the message says where and why."""


class UnknownKeyError(UserFileError):
    """A key the file's format does not have. ``where``, ``key`` and ``known`` (closest first)."""

    def __init__(self, where: str, key: str, known: Iterable[str]):
        self.where, self.key = where, key
        self.known = closest_first(key, known)
        close = difflib.get_close_matches(key, self.known, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        super().__init__(f"{where}: unknown key {key!r}{hint}; known keys: {', '.join(self.known) or '(none)'}")


def closest_first(key: str, known: Iterable[str]) -> list[str]:
    """``known`` ordered by likeness to ``key`` (difflib's ratio), ties alphabetically."""
    def likeness(k: str) -> float:
        return difflib.SequenceMatcher(None, key, k).ratio()
    return sorted(set(known), key=lambda k: (-likeness(k), k))


def refuse_unknown(d: Mapping, known: Iterable[str], where: str, error: type = UnknownKeyError) -> None:
    """Raise ``error`` (UnknownKeyError or a subclass) for the first key of ``d`` (in sorted
    order) not in ``known``."""
    known = set(known)
    unknown = sorted((str(k) for k in d if k not in known))
    if unknown:
        raise error(where, unknown[0], known)


_STEP = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]|\[(\"(?:[^\"\\]|\\.)*\")\]|\[([^\]]*)\]")


def _path_steps(path: str) -> list[tuple[str, object]]:
    """msgspec's ``$.a[0].b`` / ``$[...]`` as (kind, value) steps: ('field', 'a'), ('index', 0)."""
    out = []
    for m in _STEP.finditer(path[1:] if path.startswith("$") else path):
        if m.group(1) is not None:
            out.append(("field", m.group(1)))
        elif m.group(2) is not None:
            out.append(("index", int(m.group(2))))
        elif m.group(3) is not None:
            out.append(("key", json.loads(m.group(3))))
        else:
            out.append(("key", m.group(4)))
    return out


def _structs_in(tp) -> list[type]:
    """The Struct types a type annotation may hold at its own level (Optional, Union)."""
    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        return [tp]
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return [s for a in typing.get_args(tp) for s in _structs_in(a)]
    return []


def _descend(tp, kind: str, step):
    """The annotation one step below ``tp`` (a field of a Struct, an item of a list or map)."""
    for s in _structs_in(tp):
        if kind == "field":
            hints = typing.get_type_hints(s)
            for f in msgspec.structs.fields(s):
                if f.encode_name == step:
                    return hints[f.name]
        return None
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        for a in typing.get_args(tp):
            if a is not type(None) and (got := _descend(a, kind, step)) is not None:
                return got
        return None
    args = typing.get_args(tp)
    origin = typing.get_origin(tp) or tp
    if origin is tuple and args and args[-1] is not Ellipsis:  # a fixed-length tuple: its own type per item
        return args[step] if kind == "index" and step < len(args) else None
    if origin in (list, tuple, set, frozenset) and args:
        return args[0]
    if origin in (dict, Mapping) and len(args) == 2:
        return args[1]
    return None


def _where_in(where: str, steps) -> str:
    place = "".join(f".{v}" if k == "field" else f"[{v}]" if k == "index" or v == "..." else f"[{v!r}]"
                    for k, v in steps).lstrip(".")
    return f"{where}: {place}" if place else where


_UNKNOWN = re.compile(r"^Object contains unknown field `(?P<key>[^`]*)`(?: - at `(?P<path>[^`]*)`)?$", re.S)


def convert(obj, type_: type, where: str):
    """``obj`` (a parsed document) as ``type_``; a UserFileError naming ``where`` otherwise."""
    try:
        return msgspec.convert(obj, type_, strict=True)
    except msgspec.ValidationError as e:
        raise _user_error(str(e), type_, where) from None


def _user_error(msg: str, type_: type, where: str) -> UserFileError:
    m = _UNKNOWN.match(msg)
    if m:
        steps = _path_steps(m.group("path") or "$")
        tp = type_
        for kind, step in steps:
            tp = _descend(tp, kind, step) if tp is not None else None
        known = [f.encode_name for s in _structs_in(tp) for f in msgspec.structs.fields(s)] if tp is not None else []
        return UnknownKeyError(_where_in(where, steps), m.group("key"), known)
    at = re.search(r" - at `([^`]*)`$", msg)
    if at:
        return UserFileError(f"{_where_in(where, _path_steps(at.group(1)))}: {msg[:at.start()]}")
    return UserFileError(f"{where}: {msg}")


def read(path: str | Path, type_: type, where: str | None = None):
    """The file at ``path`` (.json, .yaml or .yml) as ``type_``; errors name ``where`` (default the path)."""
    p = Path(path)
    where = where or str(p)
    try:
        text = p.read_text()
    except OSError as e:
        raise UserFileError(f"{where}: cannot be read ({e.strerror or e})") from None
    if p.suffix in (".yaml", ".yml"):
        import yaml
        try:
            obj = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise UserFileError(f"{where}: not valid YAML ({e})") from None
    else:
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as e:
            raise UserFileError(f"{where}: not valid JSON ({e})") from None
    return convert(obj, type_, where)
