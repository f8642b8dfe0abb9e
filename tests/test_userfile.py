"""userfile: the one mechanism by which every file a user writes refuses an unknown key.

The per-format tests (scenario, stack, model metadata, access, compose, body files) live
beside those formats; here, the mechanism itself: the message names the place, the key and
the known keys, closest first, at any depth of a Struct document.
"""
from __future__ import annotations

import difflib
import json

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from userfile import UnknownKeyError, UserFileError, closest_first, convert, read, refuse_unknown


class Part(msgspec.Struct, forbid_unknown_fields=True):
    name: str
    size: float = 1.0
    place: tuple[float, float] | None = None


class Doc(msgspec.Struct, forbid_unknown_fields=True):
    parts: list[Part]
    by_name: dict[str, Part] = {}
    title: str = ""


KEYS = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12)


@settings(max_examples=60, deadline=None)
@given(key=KEYS)
def test_refuse_unknown_names_the_key_and_the_known_closest_first(key):
    known = ["obstacle", "start", "target", "seed", "timeout_s"]
    if key in known:
        refuse_unknown({key: 1}, known, "f.json")  # a known key passes
        return
    with pytest.raises(UnknownKeyError) as e:
        refuse_unknown({key: 1, "seed": 2}, known, "f.json: scenarios[3]")
    err = e.value
    assert err.key == key and str(err).startswith(f"f.json: scenarios[3]: unknown key {key!r}")
    assert sorted(err.known) == sorted(known) and str(err).endswith("known keys: " + ", ".join(err.known))
    ratio = [difflib.SequenceMatcher(None, key, k).ratio() for k in err.known]
    assert ratio == sorted(ratio, reverse=True)
    assert isinstance(err, ValueError)


def test_a_near_miss_is_named():
    with pytest.raises(UnknownKeyError, match=r"unknown key 'obstacles' \(did you mean 'obstacle'\?\); known keys: obstacle, "):
        refuse_unknown({"obstacles": [0.8, 0.0]}, ["name", "obstacle", "start"], "x.json")
    with pytest.raises(UnknownKeyError) as e:  # nothing close: no guess, still every known key
        refuse_unknown({"zzzz": 1}, ["name", "obstacle"], "x.json")
    assert "did you mean" not in str(e.value) and "known keys: " in str(e.value)


@settings(max_examples=60, deadline=None)
@given(key=KEYS, depth=st.sampled_from(["top", "list", "map"]))
def test_convert_refuses_an_unknown_key_at_any_depth(key, depth):
    part = {"name": "a", "size": 2}
    doc = {"parts": [part]}
    if depth == "top":
        doc[key] = 1
        known, where = {"parts", "by_name", "title"}, "doc.json"
    elif depth == "list":
        doc["parts"] = [dict(part), {**part, key: 1}]
        known, where = {"name", "size", "place"}, "doc.json: parts[1]"
    else:
        doc["by_name"] = {"x": {**part, key: 1}}
        known, where = {"name", "size", "place"}, "doc.json: by_name[...]"
    if key in known:
        return
    with pytest.raises(UnknownKeyError) as e:
        convert(doc, Doc, "doc.json")
    assert e.value.key == key and e.value.where == where and set(e.value.known) == known
    assert e.value.known == closest_first(key, known)


def test_convert_passes_a_good_document_and_says_where_a_value_is_wrong():
    d = convert({"parts": [{"name": "a", "place": [1, 2]}]}, Doc, "doc.json")
    assert d.parts[0].place == (1.0, 2.0) and d.parts[0].size == 1.0
    with pytest.raises(UserFileError, match=r"^doc.json: parts\[0\].place: Expected `array` of length 2, got 3$"):
        convert({"parts": [{"name": "a", "place": [1, 2, 3]}]}, Doc, "doc.json")
    with pytest.raises(UserFileError, match=r"^doc.json: parts\[0\].name: Expected `str`, got `int`$"):
        convert({"parts": [{"name": 1}]}, Doc, "doc.json")


def test_read_names_the_file(tmp_path):
    p = tmp_path / "doc.yaml"
    p.write_text("parts:\n  - name: a\n    sise: 2\n")
    with pytest.raises(UnknownKeyError, match=r"doc.yaml: parts\[0\]: unknown key 'sise' \(did you mean 'size'\?\)"):
        read(p, Doc)
    q = tmp_path / "doc.json"
    q.write_text(json.dumps({"parts": []}) + "}")
    with pytest.raises(UserFileError, match="doc.json: not valid JSON"):
        read(q, Doc)
    q.write_text(json.dumps({"parts": [{"name": "b"}]}))
    assert read(q, Doc).parts[0].name == "b"
