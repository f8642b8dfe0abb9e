"""The wire contract: keys, sample types and their bounds, the one codec.

Samples are plain msgpack maps: what bus_schema encodes any msgpack reader reads, and what
a plain msgpack client writes bus_schema decodes. Every bound of bus_schema/samples.py's
table is held here at its edge (accepted) and just past it (rejected, the field named).
"""
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_schema import (DEFAULT_ENDPOINT, SAMPLE_TYPES, SCHEMA_VERSION, DecodeError, KeyError_, active_pattern,
                        alive_key, alive_pattern, ctl_key, data_pattern, decode, encode, header, key, parse_key,
                        parse_key_or_none, sample_type_for_key, status_key, status_pattern, validate)
from bus_schema.samples import (MAX_FRAME_BYTES, MAX_SAMPLE_BYTES, OBS_FIELDS, obs_field_names, obs_vector)

# Deterministic: the same examples every run, no example database written to the tree.
PROPERTY = settings(derandomize=True, database=None, deadline=None, max_examples=200,
                    suppress_health_check=[HealthCheck.too_slow])

# ---- keys -----------------------------------------------------------------------------------


def test_keys_round_trip():
    assert key("pioneer", "obs") == "rg/pioneer/obs"
    assert key("nao", "obs_as", "pioneer") == "rg/nao/obs_as/pioneer"
    assert parse_key("rg/nao/obs_as/pioneer") == {"robot": "nao", "topic": "obs_as", "kind": "pioneer"}
    assert parse_key("rg/nao/@status/adapter/a2") == {"robot": "nao", "plane": "status", "service": "adapter", "instance": "a2"}
    assert parse_key(alive_key("nao2", "gaze", "g-1")) == {"robot": "nao2", "plane": "alive", "service": "gaze",
                                                          "instance": "g-1"}
    assert parse_key(status_key("nao", "adapter", "a2")) == parse_key("rg/nao/@status/adapter/a2")
    for bad in ("rg/pioneer/wheels", "zz/pioneer/obs", "rg/pio neer/obs", "rg/nao/@ctl/reboot", "rg/nao/@alive/x"):
        with pytest.raises(KeyError_):
            parse_key(bad)
        assert parse_key_or_none(bad) is None
    with pytest.raises(KeyError_, match="needs the robot kind"):
        key("nao", "obs_as")


def test_kinds_topics_and_acl_patterns():
    from bus_schema import data_topic, plane_pattern, rebase, robot_kind, topic_pattern
    assert [robot_kind(r) for r in ("nao", "nao2", "pioneer", "pioneer10", "bench-3")] == [
        "nao", "nao", "pioneer", "pioneer", "bench-"]
    assert topic_pattern("nao", "obs_as") == "rg/nao/obs_as/**" and topic_pattern("nao", "cmd") == "rg/nao/cmd"
    assert plane_pattern("nao2", "ctl") == "rg/nao2/@ctl/**"
    assert data_topic("rg/nao/obs_as/pioneer") == "obs_as/pioneer" and data_topic("rg/nao/camera") == "camera"
    assert rebase("rg/nao/obs_as/pioneer", "nao2") == "rg/nao2/obs_as/pioneer"
    for bad in (lambda: robot_kind("no/slash"), lambda: topic_pattern("nao", "wheels"),
                lambda: plane_pattern("nao", "admin"), lambda: data_topic("rg/nao/@ctl/swap"),
                lambda: rebase("rg/nao/camera", "x y"), lambda: rebase(alive_key("nao", "gaze", "g"), "nao2")):
        with pytest.raises(KeyError_):
            bad()


def test_control_plane_keys_and_patterns():
    assert ctl_key("nao", "swap") == "rg/nao/@ctl/swap"
    assert parse_key(ctl_key("nao", "swap")) == {"robot": "nao", "plane": "ctl", "verb": "swap"}
    with pytest.raises(KeyError_, match="unknown control verb"):
        ctl_key("nao", "exec")
    assert parse_key("rg/nao/@active/adapter") == {"robot": "nao", "plane": "active", "service": "adapter"}
    assert alive_pattern() == "rg/*/@alive/*/*"
    assert alive_pattern("nao") == "rg/nao/@alive/*/*"
    assert alive_pattern("nao", "adapter") == "rg/nao/@alive/adapter/*"
    assert status_pattern("pioneer") == "rg/pioneer/@status/*/*"
    assert status_pattern("pioneer", "detector", "d1") == status_key("pioneer", "detector", "d1")
    assert active_pattern("nao") == "rg/nao/@active/*"
    assert data_pattern("nao") == "rg/nao/**" and data_pattern() == "rg/*/**"
    with pytest.raises(KeyError_):
        alive_pattern("no/slashes")
    assert DEFAULT_ENDPOINT == "tcp/127.0.0.1:7447"


# ---- one valid sample of every type ------------------------------------------------------------
O_PIO = {"x": 0.1, "y": -0.2, "size": 0.3, "time": 0.0, "visible": 1}
O_NAO = {"x": 0.1, "y": -0.2, "size": 0.3, "yaw": 0.5, "pitch": -0.3, "time": 60.0, "visible": 0}


def valid_samples() -> dict:
    """key -> a valid sample, each as the service that publishes it builds it (field order included)."""
    h = header(3, 1.5, 15, 0, "s/i")
    return {
        key("pioneer", "camera"): {**h, "width": 4, "height": 2, "encoding": "bgr8", "data": bytes(range(24)),
                                   "camera_pose": [0.1, 0.2, 0.7, 0.3, 0.38, 0.0]},
        key("nao", "joints"): {**h, "yaw": 0.2, "pitch": 0.1},
        key("nao", "world"): {**h, "camera_pose": [0.1, 0.2, 0.5, 0.3, 0.02, 0.01], "target": [1.6, 0.0, 3.1],
                              "obstacle": [0.2, -0.4], "noise": {"bank": 3, "jitter": -2.0},
                              "joints": {"yaw": 0.2, "pitch": 0.1}},
        key("pioneer", "pose"): {**h, "x": 1.0, "y": 2.0, "heading": 0.1, "v": 0.0, "w": 0.0},
        key("pioneer", "obs"): {**h, "kind": "pioneer", "target": dict(O_PIO), "obstacle": dict(O_PIO)},
        key("nao", "obs"): {**h, "kind": "nao", "target": dict(O_NAO), "obstacle": dict(O_NAO)},
        key("nao", "obs_as", "pioneer"): {**h, "kind": "pioneer", "target": dict(O_PIO), "obstacle": dict(O_PIO)},
        key("pioneer", "decision"): {**h, "forward": 0.5, "turn": -1.0},
        key("pioneer", "cmd"): {**h, "kind": "pioneer", "v": 0.2, "w": 0.1},
        key("nao", "cmd"): {**h, "kind": "nao", "forward": 1.0, "strafe": 0.0, "turn": -0.5},
        key("nao", "head_cmd"): {**h, "yaw": 0.2, "pitch": 0.1},
        key("pioneer", "events"): {**h, "event": "episode_end", "text": "approach #0 -> success",
                                   "data": {"scenario": "approach", "index": 0, "seed": 2**31 - 1, "time_s": 4.2,
                                            "crash_with": None, "pose": [0.1, 0.2, 3.0], "ok": True,
                                            "counts": {"a": 1}}},
    }


VALID = valid_samples()


def test_every_topic_has_a_sample_here():
    assert {parse_key(k)["topic"] for k in VALID} == set(SAMPLE_TYPES)


@pytest.mark.parametrize("k", list(VALID))
def test_every_sample_type_round_trips_as_a_plain_msgpack_map(k):
    d = VALID[k]
    b = encode(k, d, check=True)
    # The bytes the codec put on the wire before msgspec (msgpack.packb): the same map, same order.
    assert b == msgpack.packb(d, use_bin_type=True)
    assert msgpack.unpackb(b, raw=False) == d  # any msgpack reader reads it
    assert decode(k, b) == d
    assert list(decode(k, b)) == list(d)
    assert validate(k, d) is d


def test_a_plain_msgpack_client_is_understood():
    """What a client with msgpack alone sends: ints where floats are declared, bools for visible."""
    k = key("pioneer", "obs")
    o = {"x": 0, "y": 1, "size": 0, "time": 3, "visible": True}
    d = {"seq": 0, "stamp": 0, "tick": 0, "episode": 0, "source": "plain/p", "schema": 1, "kind": "pioneer",
         "target": o, "obstacle": dict(o, visible=False)}
    assert decode(k, msgpack.packb(d)) == d
    assert obs_vector(decode(k, msgpack.packb(d)), obs_field_names("pioneer")) == [0.0, 1.0, 0.0, 3.0, 1.0,
                                                                                  0.0, 1.0, 0.0, 3.0, 0.0]


def test_obs_vector_and_field_names():
    d = VALID[key("pioneer", "obs")]
    assert obs_vector(d, obs_field_names("pioneer")) == [0.1, -0.2, 0.3, 0.0, 1.0] * 2
    assert obs_field_names("nao")[:7] == [f"target.{f}" for f in OBS_FIELDS["nao"]]


def test_encode_takes_what_msgpack_took():
    k = key("pioneer", "decision")
    d = dict(VALID[k], forward=np.float64(0.25))  # a float subclass, as msgpack packed it
    assert encode(k, d) == msgpack.packb(d, use_bin_type=True)
    with pytest.raises(TypeError):
        encode(k, dict(d, turn=np.int64(1)))
    with pytest.raises(DecodeError, match="not encodable"):
        validate(k, dict(d, turn=np.int64(1)))


def test_sample_type_for_key():
    assert sample_type_for_key("rg/nao/obs_as/pioneer").__name__ == "PioneerObservation"
    for k in ("rg/nao/@status/adapter/a", "rg/nao/obs_as/hexapod", "nope"):
        with pytest.raises(DecodeError, match="no sample type"):
            decode(k, msgpack.packb(VALID[key("pioneer", "decision")]))


# ---- unknown fields: ignored, passed through --------------------------------------------------


def test_unknown_fields_are_ignored_and_passed_through():
    k = key("pioneer", "obs")
    d = dict(VALID[k], t_ns=2**63 + 5, i=7, target=dict(O_PIO, note="x"))
    got = decode(k, msgpack.packb(d, use_bin_type=True))
    assert got == d
    # ...but they count against the sample's size limit.
    big = dict(VALID[k], blob=b"\0" * MAX_SAMPLE_BYTES)
    with pytest.raises(DecodeError, match="limit") as e:
        decode(k, msgpack.packb(big, use_bin_type=True))
    assert e.value.field is None


def test_a_frame_reaches_its_handler_without_a_copy_of_its_pixels():
    """A frame's dict holds a read-only view of the received bytes, reads like the bytes the
    untyped decode gave (same fields, same order, unknown ones passed through), and is what a
    handler re-publishes: encoding it gives the same sample."""
    k = key("pioneer", "camera")
    pix = np.arange(4 * 3 * 3, dtype=np.uint8)
    d = {"probe": {"i": 3}, **VALID[k], "width": 4, "height": 3, "data": pix.tobytes(), "t_ns": 2**63 + 5}
    b = msgpack.packb(d, use_bin_type=True)
    got = decode(k, b)
    assert isinstance(got["data"], memoryview) and got["data"].readonly and got["data"].obj is b
    assert got == d == msgpack.unpackb(b, raw=False) and list(got) == list(d)
    assert (np.frombuffer(got["data"], np.uint8) == pix).all()
    assert decode(k, encode(k, got)) == d and msgpack.unpackb(encode(k, got), raw=False) == d
    # A declared key sent twice (a hand-made map): every value is validated, the last one is
    # handed on, as the untyped decode did.
    body = msgpack.packb(VALID[k], use_bin_type=True)
    assert body[0] == 0x80 | len(VALID[k])  # a fixmap: its entry count is in the first byte

    def twice(pose):
        return bytes([body[0] + 1]) + body[1:] + msgpack.packb("camera_pose") + msgpack.packb(pose)
    assert decode(k, twice([1.0] * 6))["camera_pose"] == [1.0] * 6
    with pytest.raises(DecodeError, match="camera_pose"):
        decode(k, twice([1e7] * 6))


# ---- bad input: malformed, wrong type, missing -------------------------------------------------
def _mutated(k, mutate):
    d = valid_samples()[k]
    mutate(d)
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize("k, mutate, field, reason", [
    (key("pioneer", "obs"), lambda d: d.pop("seq"), "seq", "missing"),
    (key("pioneer", "obs"), lambda d: d.update(schema=99), "schema", "version 99"),
    (key("pioneer", "obs"), lambda d: d.update(schema="1"), "schema", "speaks schema 1"),
    (key("pioneer", "obs"), lambda d: d["target"].update(x=1.7), "target.x", "<= 1.0"),
    (key("pioneer", "obs"), lambda d: d["obstacle"].update(size="big"), "obstacle.size", "Expected `float`"),
    (key("pioneer", "obs"), lambda d: d["target"].update(x=math.nan), "target.x", "finite"),
    (key("pioneer", "obs"), lambda d: d.update(kind="hexapod"), "kind", "unknown robot kind"),
    (key("pioneer", "obs"), lambda d: d.pop("kind"), "kind", "missing"),
    (key("pioneer", "obs"), lambda d: d.pop("obstacle"), "obstacle", "missing"),
    (key("pioneer", "obs"), lambda d: d["target"].pop("time"), "target.time", "missing"),
    (key("pioneer", "obs"), lambda d: d.update(target=[1, 2]), "target", "Expected `object`"),
    (key("nao", "obs"), lambda d: d["obstacle"].pop("yaw"), "obstacle.yaw", "missing"),
    (key("nao", "obs_as", "pioneer"), lambda d: d.update(kind="nao", target=dict(O_NAO), obstacle=dict(O_NAO)),
     "kind", "adapted to 'pioneer'"),
    (key("pioneer", "cmd"), lambda d: d.pop("w"), "w", "missing"),
    (key("nao", "cmd"), lambda d: d.update(kind="pioneer"), "v", "missing"),
    (key("pioneer", "camera"), lambda d: d.update(data=d["data"][:-1]), "data", "23 bytes for 4x2"),
    (key("pioneer", "camera"), lambda d: d.update(encoding="rgb8"), "encoding", "only 'bgr8'"),
    (key("pioneer", "camera"), lambda d: d.update(data="x" * 24), "data", "Expected `bytes`"),
    (key("pioneer", "camera"), lambda d: d.update(camera_pose=[0.0] * 5), "camera_pose", "length >= 6"),
    (key("pioneer", "camera"), lambda d: d["camera_pose"].__setitem__(2, math.inf), "camera_pose[2]", "finite"),
    (key("pioneer", "events"), lambda d: d["data"].update(deep={"a": {"b": 1}}), "data[...][...]", "Expected"),
    (key("pioneer", "events"), lambda d: d["data"].update(x=math.nan), "data[...]", "Expected"),
    (key("pioneer", "events"), lambda d: d.update(data={1: "int key"}), "data", "a map key"),
    (key("pioneer", "decision"), lambda d: d.update(turn=True), "turn", "Expected `float`, got `bool`"),
    (key("pioneer", "decision"), lambda d: d.update(tick=1.0), "tick", "Expected `int`, got `float`"),
])
def test_bad_samples_name_key_field_reason(k, mutate, field, reason):
    with pytest.raises(DecodeError) as e:
        decode(k, _mutated(k, mutate))
    assert e.value.key == k and e.value.field == field and reason in e.value.reason, e.value
    assert k in str(e.value) and field in str(e.value)


def test_garbage_and_wrong_type():
    k = key("pioneer", "cmd")
    for b, reason in ((b"\xc1\xc1\xc1", "not msgpack"), (b"", "not msgpack"),
                      (msgpack.packb(VALID[k])[:-1], "not msgpack"), (msgpack.packb(VALID[k]) + b"\x00", "not msgpack"),
                      (msgpack.packb([1, 2, 3]), "expected a msgpack map, got `array`"),
                      (msgpack.packb(None), "expected a msgpack map")):
        with pytest.raises(DecodeError) as e:
            decode(k, b)
        assert e.value.field is None and reason in e.value.reason, e.value
    with pytest.raises(DecodeError, match="expected a msgpack map"):
        validate(k, [VALID[k]])


# ---- bounds -----------------------------------------------------------------------------------
# (key, field path, lowest accepted, highest accepted): the table in bus_schema/samples.py.
PI = math.pi
BOUNDS = [
    (key("pioneer", "decision"), "seq", 0, 2**53 - 1),
    (key("pioneer", "decision"), "stamp", 0.0, 1e7),
    (key("pioneer", "decision"), "tick", -1, 10**9),
    (key("pioneer", "decision"), "episode", -1, 10**6),
    (key("pioneer", "camera"), "width", 1, 4096),
    (key("pioneer", "camera"), "height", 1, 4096),
    *[(key("pioneer", "camera"), f"camera_pose[{i}]", -1e6, 1e6) for i in range(6)],
    (key("nao", "joints"), "yaw", -PI, PI),
    (key("nao", "joints"), "pitch", -PI, PI),
    (key("nao", "head_cmd"), "yaw", -PI, PI),
    (key("nao", "head_cmd"), "pitch", -PI, PI),
    (key("pioneer", "pose"), "x", -1e4, 1e4),
    (key("pioneer", "pose"), "y", -1e4, 1e4),
    (key("pioneer", "pose"), "z", -1e4, 1e4),
    (key("pioneer", "pose"), "heading", -PI, PI),
    (key("pioneer", "pose"), "v", -1e3, 1e3),
    (key("pioneer", "pose"), "w", -1e3, 1e3),
    *[(key("pioneer", "obs"), f"{o}.{f}", lo, hi) for o in ("target", "obstacle")
      for f, lo, hi in (("x", -1.0, 1.0), ("y", -1.0, 1.0), ("size", 0.0, 1.0), ("time", 0.0, 1e7), ("visible", 0, 1))],
    *[(key("nao", "obs"), f"{o}.{f}", lo, hi) for o in ("target", "obstacle")
      for f, lo, hi in (("x", -1.0, 1.0), ("size", 0.0, 1.0), ("yaw", -PI, PI), ("pitch", -PI, PI), ("visible", 0, 1))],
    (key("pioneer", "decision"), "forward", -10.0, 10.0),
    (key("pioneer", "decision"), "turn", -10.0, 10.0),
    (key("pioneer", "cmd"), "v", -2.0, 2.0),
    (key("pioneer", "cmd"), "w", -5.0, 5.0),
    (key("nao", "cmd"), "forward", -1.0, 1.0),
    (key("nao", "cmd"), "strafe", -1.0, 1.0),
    (key("nao", "cmd"), "turn", -1.0, 1.0),
    (key("pioneer", "events"), "data.n", -2**53, 2**53),
    (key("pioneer", "events"), "data.f", -1.7976931348623157e308, 1.7976931348623157e308),
]


def with_value(k: str, path: str, v) -> dict:
    """A valid sample of `k` with the field at `path` ("a.b", "a[2]") set to `v`; a camera's
    data follows its width and height, so that only the bound under test can fail."""
    d = valid_samples()[k]
    head, _, index = path.partition("[")
    parts = head.split(".")
    box = d
    for p in parts[:-1]:
        box = box[p]
    if index:
        box[parts[-1]][int(index[:-1])] = v
    else:
        box[parts[-1]] = v
    if parse_key(k)["topic"] == "camera" and path in ("width", "height") and isinstance(v, int) and 0 < v <= 4096:
        d["data"] = bytes(d["width"] * d["height"] * 3)
    return d


def outside(lo, hi):
    """The values just past each end: the next integer, or the next float (inf past the largest)."""
    if isinstance(lo, int):
        return [lo - 1, hi + 1]
    return [math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)]


def ids(rows):
    return [f"{parse_key(r[0])['topic']}:{r[1]}" for r in rows]


@pytest.mark.parametrize("k, path, lo, hi", BOUNDS, ids=ids(BOUNDS))
def test_every_bound_accepts_its_edges_and_rejects_past_them_naming_the_field(k, path, lo, hi):
    for v in (lo, hi):
        d = with_value(k, path, v)
        assert decode(k, encode(k, d)) == d
    field = path if not path.startswith("data.") else "data[...]"
    bad = outside(lo, hi) + ([math.nan, math.inf, -math.inf] if isinstance(lo, float) else [])
    for v in bad:
        with pytest.raises(DecodeError) as e:
            decode(k, encode(k, with_value(k, path, v)))
        assert e.value.key == k and e.value.field == field, (v, e.value)


# (key, field path, the value at the limit, one past it, the field msgspec names)
SIZES = [
    (key("pioneer", "decision"), "source", "s" * 128, "s" * 129, "source"),
    (key("pioneer", "decision"), "source", "s", "", "source"),
    (key("pioneer", "events"), "event", "e" * 64, "e" * 65, "event"),
    (key("pioneer", "events"), "event", "e", "", "event"),
    (key("pioneer", "events"), "text", "t" * 4096, "t" * 4097, "text"),
    (key("pioneer", "events"), "data", {f"k{i}": i for i in range(64)}, {f"k{i}": i for i in range(65)}, "data"),
    (key("pioneer", "events"), "data", {"k" * 64: 1}, {"k" * 65: 1}, "data"),
    (key("pioneer", "events"), "data.s", "s" * 1024, "s" * 1025, "data[...]"),
    (key("pioneer", "events"), "data.l", [0] * 64, [0] * 65, "data[...]"),
    (key("pioneer", "events"), "data.m", {str(i): 0 for i in range(64)}, {str(i): 0 for i in range(65)}, "data[...]"),
    (key("pioneer", "camera"), "camera_pose", [0.0] * 6, [0.0] * 7, "camera_pose"),
]


@pytest.mark.parametrize("k, path, ok, bad, field", SIZES, ids=ids(SIZES))
def test_every_size_limit_accepts_its_edge_and_rejects_past_it(k, path, ok, bad, field):
    d = with_value(k, path, ok)
    assert decode(k, encode(k, d)) == d
    with pytest.raises(DecodeError) as e:
        decode(k, encode(k, with_value(k, path, bad)))
    assert e.value.field == field, e.value


def test_frame_size_limit():
    """16 MiB of pixels at most: 4096 x 1365 bgr8 fits, 4096 x 1366 does not (its sizes match)."""
    k = key("pioneer", "camera")
    assert 4096 * 1365 * 3 <= MAX_FRAME_BYTES < 4096 * 1366 * 3
    for h, ok in ((1365, True), (1366, False)):
        d = dict(VALID[k], width=4096, height=h, data=bytes(4096 * h * 3))
        b = encode(k, d)
        if ok:
            assert len(decode(k, b)["data"]) == 4096 * h * 3
        else:
            with pytest.raises(DecodeError) as e:
                decode(k, b)
            assert e.value.field == "data" and "length" in e.value.reason
    with pytest.raises(DecodeError, match="limit"):  # a frame's sample may be big; nothing else may
        decode(key("pioneer", "obs"), encode(k, dict(VALID[k], width=160, height=160, data=bytes(160 * 160 * 3))))


@pytest.mark.parametrize("path, v", [("stamp", 2e10), ("stamp", -1.0), ("stamp", math.nan), ("stamp", -math.inf),
                                     ("tick", 2**62), ("tick", -2), ("episode", 2**40), ("episode", -5),
                                     ("seq", 2**53), ("seq", -1), ("seq", 2**64 - 1)])
def test_absurd_but_typed_headers_are_rejected(path, v):
    for k in VALID:
        with pytest.raises(DecodeError) as e:
            decode(k, encode(k, with_value(k, path, v)))
        assert e.value.field == path


# ---- properties -------------------------------------------------------------------------------
def floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


HEADERS = st.fixed_dictionaries({
    "seq": st.integers(0, 2**53 - 1), "stamp": floats(0.0, 1e7), "tick": st.integers(-1, 10**9),
    "episode": st.integers(-1, 10**6), "source": st.text(min_size=1, max_size=128), "schema": st.just(SCHEMA_VERSION)})
UNIT, ANGLE = floats(-1.0, 1.0), floats(-PI, PI)
VISIBLE = st.sampled_from([0, 1, False, True])
PIO_OBJ = st.fixed_dictionaries({"x": UNIT, "y": UNIT, "size": floats(0, 1), "time": floats(0, 1e7), "visible": VISIBLE})
NAO_OBJ = st.fixed_dictionaries({"x": UNIT, "y": UNIT, "size": floats(0, 1), "yaw": ANGLE, "pitch": ANGLE,
                                 "time": floats(0, 1e7), "visible": VISIBLE})
SCALAR = st.none() | st.booleans() | st.integers(-2**53, 2**53) | floats(-1e308, 1e308) | st.text(max_size=50)
NAME = st.text(max_size=64)


@st.composite
def frames(draw):
    w, h = draw(st.integers(1, 8)), draw(st.integers(1, 8))
    return {"width": w, "height": h, "encoding": "bgr8", "data": draw(st.binary(min_size=w * h * 3, max_size=w * h * 3)),
            "camera_pose": draw(st.lists(floats(-1e6, 1e6), min_size=6, max_size=6))}


BODIES = {
    "camera": frames(),
    "joints": st.fixed_dictionaries({"yaw": ANGLE, "pitch": ANGLE}),
    "head_cmd": st.fixed_dictionaries({"yaw": ANGLE, "pitch": ANGLE}),
    "pose": st.fixed_dictionaries({"x": floats(-1e4, 1e4), "y": floats(-1e4, 1e4), "heading": ANGLE,
                                   "v": floats(-1e3, 1e3), "w": floats(-1e3, 1e3)},
                                  optional={"z": floats(-1e4, 1e4)}),
    "obs": st.one_of(st.fixed_dictionaries({"kind": st.just("pioneer"), "target": PIO_OBJ, "obstacle": PIO_OBJ}),
                     st.fixed_dictionaries({"kind": st.just("nao"), "target": NAO_OBJ, "obstacle": NAO_OBJ})),
    "obs_as": st.fixed_dictionaries({"kind": st.just("pioneer"), "target": PIO_OBJ, "obstacle": PIO_OBJ}),
    "decision": st.fixed_dictionaries({"forward": floats(-10, 10), "turn": floats(-10, 10)}),
    "cmd": st.one_of(st.fixed_dictionaries({"kind": st.just("pioneer"), "v": floats(-2, 2), "w": floats(-5, 5)}),
                     st.fixed_dictionaries({"kind": st.just("nao"), "forward": UNIT, "strafe": UNIT, "turn": UNIT})),
    "events": st.fixed_dictionaries({
        "event": st.text(min_size=1, max_size=64), "text": st.text(max_size=300),
        "data": st.dictionaries(NAME, SCALAR | st.lists(SCALAR, max_size=8) | st.dictionaries(NAME, SCALAR, max_size=8),
                                max_size=8)}),
}
TOPIC_KEYS = {t: key("nao", t, "pioneer" if t == "obs_as" else None) for t in BODIES}


@st.composite
def samples(draw):
    topic = draw(st.sampled_from(sorted(BODIES)))
    return TOPIC_KEYS[topic], {**draw(HEADERS), **draw(BODIES[topic])}


@PROPERTY
@given(samples())
def test_property_valid_samples_round_trip(ks):
    k, d = ks
    b = encode(k, d, check=True)
    assert b == msgpack.packb(d, use_bin_type=True)
    assert decode(k, b) == d


@PROPERTY
@given(st.sampled_from(sorted(TOPIC_KEYS.values())), st.binary(max_size=300))
def test_property_arbitrary_bytes_raise_only_decode_error(k, b):
    try:
        d = decode(k, b)
    except DecodeError as e:
        assert e.key == k
    else:
        assert isinstance(d, dict)


MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=20) | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8) | st.integers(-2**63, 2**64 - 1), inner,
                                                                max_size=4),
    max_leaves=12)


@PROPERTY
@given(samples(), st.data())
def test_property_any_field_set_to_anything_raises_only_decode_error(ks, data):
    """Valid samples with one field (or sub-field) replaced, removed, or the bytes cut short."""
    k, d = ks
    name = data.draw(st.sampled_from(sorted(d)))
    if isinstance(d[name], dict) and d[name] and data.draw(st.booleans()):
        d[name] = dict(d[name])
        d[name][data.draw(st.sampled_from(sorted(d[name])))] = data.draw(MSGPACK_VALUES)
    elif data.draw(st.booleans()):
        d[name] = data.draw(MSGPACK_VALUES)
    else:
        del d[name]
    b = msgpack.packb(d, use_bin_type=True)
    if data.draw(st.booleans()):
        b = b[:data.draw(st.integers(0, len(b)))]
    try:
        decode(k, b)
    except DecodeError as e:
        assert e.key == k


@st.composite
def bound_values(draw):
    """A row of BOUNDS, a value inside its range and one outside it."""
    k, path, lo, hi = draw(st.sampled_from(BOUNDS))
    if isinstance(lo, int):
        inside = draw(st.integers(lo, hi))
        out = draw(st.integers(max_value=lo - 1) | st.integers(min_value=hi + 1).filter(lambda v: v < 2**64))
    else:
        inside = draw(floats(lo, hi))
        out = draw(st.floats(max_value=lo, exclude_max=True) | st.floats(min_value=hi, exclude_min=True)
                   | st.just(math.nan))
    return k, path, inside, out


@PROPERTY
@given(bound_values())
def test_property_inside_a_bound_accepted_outside_rejected(row):
    k, path, inside, out = row
    d = with_value(k, path, inside)
    assert decode(k, encode(k, d)) == d
    try:
        b = encode(k, with_value(k, path, out))
    except OverflowError:  # below -2**63: msgpack itself cannot carry it
        return
    with pytest.raises(DecodeError) as e:
        decode(k, b)
    assert e.value.field == (path if not path.startswith("data.") else "data[...]")


# ---- the simulator's events ----------------------------------------------------------------
def test_simulator_events_are_structs_and_their_outcomes_the_simulators():
    import msgspec

    from bus_schema.events import OUTCOMES, SIMULATOR_EVENTS, EpisodeEnd, event_data_problem
    from sim.episode import OUTCOMES as SIM_OUTCOMES
    assert OUTCOMES == SIM_OUTCOMES  # sim sits below bus_schema's reach: the two lists are held equal here
    assert all(issubclass(c, msgspec.Struct) for c in SIMULATOR_EVENTS.values())
    end = {"scenario": "approach-5", "index": 0, "seed": 7, "episode": 0, "outcome": "crash", "time_s": 2,
           "ticks": 20, "cmd_timeouts": 1, "holds": 0, "crash_with": "ball", "extra": [1, 2]}
    # what the simulator sends passes the envelope's schema and the data's, unknown fields and all
    assert decode(key("pioneer", "events"), encode(key("pioneer", "events"),
                  {**header(0, 0.0, -1, 0, "simulator/simulator"), "event": "episode_end", "text": "",
                   "data": end}))["data"] == end
    assert event_data_problem("episode_end", end) is None
    assert msgspec.convert(end, EpisodeEnd).crash_with == "ball"
    # the first field at fault in the Struct's order is named, missing or wrong
    assert event_data_problem("episode_end", {**end, "ticks": -1, "scenario": ""}) == \
        "data 'scenario' = '', expected string"
    assert event_data_problem("episode_end", {k: v for k, v in end.items() if k != "seed"} | {"time_s": "x"}) == \
        "data has no 'seed'"
    assert event_data_problem("episode_end", {**end, "time_s": math.inf}) == "data 'time_s' = 'inf', expected seconds >= 0"
    assert event_data_problem("episode_end", {**end, "holds": True}) == "data 'holds' = 'True', expected int >= 0"
    assert event_data_problem("episode_end", {**end, "crash_with": 3}) == "data 'crash_with' is not a string"
    assert event_data_problem("cmd_timeout", {"tick": 1.0}) == "data 'tick' = '1.0', expected int >= 0"
    assert event_data_problem("episode_start", {**end, "seed": -5}) is None  # a seed is any int
