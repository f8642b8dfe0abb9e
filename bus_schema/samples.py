"""Sample types and the one codec.

Every sample is a msgpack map: the header fields (seq, stamp, tick, episode, source,
schema) plus the fields of its type, declared once below as msgspec Structs whose
ranges and sizes are `msgspec.Meta` constraints, checked in C while decoding. `decode`
validates against the type the key implies and raises `DecodeError` naming the key, the
field path (``target.x``, ``camera_pose[2]``) and the reason.

`episode` is in the header (beyond the minimal seq/stamp/tick/source/schema) so that
every service can reset its per-episode memory from the sample itself, without relying
on the order in which samples on two different keys arrive.

Bounds (DESIGN.md, "Bad input": a value outside them is rejected like malformed bytes):

| field | accepted |
|---|---|
| seq | int, 0 <= seq < 2**53 |
| stamp | float (int accepted), 0 <= stamp <= 1e7 s (about 116 days of sim time) |
| tick | int, -1 <= tick <= 10**9 (-1: not of a tick, e.g. the launcher's events) |
| episode | int, -1 <= episode <= 10**6 (-1: of no episode) |
| source | str, 1..128 characters |
| schema | == SCHEMA_VERSION |
| every float | finite: NaN and +-inf are outside every range below |
| camera | width, height int in [1, 4096]; encoding "bgr8"; data bytes, len == width*height*3 <= 16 MiB; camera_pose 6 floats in [-1e6, 1e6]; optional views: target and/or obstacle, each x, y int in [0, 4095], w, h int in [1, 4096], inside the frame |
| joints, head_cmd | yaw, pitch in [-pi, pi] rad |
| world | camera_pose as camera's; target 3 floats, optional obstacle 2 floats, in [-1e4, 1e4]; optional noise: bank int in [0, 255], jitter in [-255, 255]; optional joints: yaw, pitch in [-pi, pi] |
| pose | x, y (and optional z) in [-1e4, 1e4] m; heading in [-pi, pi]; v, w in [-1e3, 1e3] |
| obs, obs_as/<kind> | kind "pioneer" or "nao" (obs_as: the key's kind); target and obstacle, each x, y in [-1, 1], size in [0, 1], time in [0, 1e7] s, visible 0/1 (or bool); the Nao's also yaw, pitch in [-pi, pi] |
| decision | forward, turn in [-10, 10] |
| cmd | kind "pioneer": v in [-2, 2] m/s, w in [-5, 5] rad/s; kind "nao": forward, strafe, turn in [-1, 1] |
| events | event str 1..64; text str <= 4096; data a map of <= 64 entries, keys str <= 64, values null, bool, int in [-2**53, 2**53], finite float, str <= 1024, or a list (<= 64) or map (<= 64) of those scalars: two levels deep at most |
| whole sample | <= 64 KiB of msgpack; a camera frame <= 16 MiB + 64 KiB |
| heartbeat (rg/<r>/@health/...) | source str 1..128; seq, pid, processed int >= 0; uptime_s in [0, 1e7]; last_tick in [-1, 10**9]; <= 1 KiB |

Event kinds (`event`) and who sends them: `episode_start`, `episode_end` (with `outcome`,
`cmd_timeouts` and `holds` of the episode), `run_end`, `cmd_timeout`, `hold` and `resume`
(the lockstep tick held while a service is restarted) from the simulator; `swap`, and the
supervisor's `restart` (a service back after it died or hung), `health` (a missed heartbeat
deadline) and `failed` (a service that cannot come back: the run ends) from the launcher;
`fault` from any service. The kinds that steer a run's results are believed only from the
run's simulator, with data of bus_schema/events.py's Structs.

Unknown fields are ignored, not rejected: validation skips them, and the dict a handler
gets carries them as they were sent (the bench's latency probe rides on them through a
relay service; a newer sender's extra field does not break an older receiver). No service
reads a field it does not declare, and the whole-sample limit bounds what they can weigh.

Handlers get plain dicts (`d["target"]["x"]`): after the typed decode has validated the
bytes, the same bytes are decoded again untyped, which is faster than converting the
Structs to builtins and keeps unknown fields (see bench/run.py codec_costs). A camera
frame is the exception: its dict is built from the validated Struct, in the order the
fields came, with unknown fields decoded on their own. Its `data` is then a read-only
`memoryview` of the received bytes, not a copy: the untyped decode would copy every pixel
once more (230 KB a frame; measured in docs/benchmarks.md, section 2). A memoryview reads
like bytes (`len`, `==`, `np.frombuffer`, msgpack packs it as bin); `bytes(d["data"])`
where a copy must outlive the payload.
"""
import math
import re
from typing import Annotated, Literal, Union

import msgspec
from msgspec import UNSET, Meta, Struct, UnsetType

from bus_schema.keys import KeyError_, parse_key

SCHEMA_VERSION = 1
OBJECTS = ("target", "obstacle")
KINDS = ("pioneer", "nao")

MAX_SEQ = 2**53 - 1
MAX_STAMP_S = 1e7
MAX_TICK = 10**9
MAX_EPISODE = 10**6
MAX_SOURCE_CHARS = 128
MAX_IMAGE_SIDE = 4096
MAX_FRAME_BYTES = 16 * 2**20
MAX_TEXT_CHARS = 4096
MAX_DATA_ITEMS = 64
MAX_DATA_STR_CHARS = 1024
MAX_DATA_INT = 2**53
MAX_SAMPLE_BYTES = 64 * 2**10
MAX_CAMERA_SAMPLE_BYTES = MAX_FRAME_BYTES + MAX_SAMPLE_BYTES


class DecodeError(ValueError):
    """A sample that did not decode or validate; `key`, `field` and `reason` say why."""

    def __init__(self, key: str, fld: str | None, reason: str):
        self.key, self.field, self.reason = key, fld, reason
        where = f" field {fld!r}" if fld else ""
        super().__init__(f"bad sample on {key!r}:{where} {reason}")


def _range(lo: float, hi: float):
    """A float in [lo, hi]; NaN fails both comparisons and +-inf one, so neither gets in."""
    return Annotated[float, Meta(ge=lo, le=hi)]


def _int(lo: int, hi: int):
    return Annotated[int, Meta(ge=lo, le=hi)]


def _str(lo: int, hi: int):
    return Annotated[str, Meta(min_length=lo, max_length=hi)]


Unit = _range(-1.0, 1.0)
Angle = _range(-math.pi, math.pi)
Seconds = _range(0.0, MAX_STAMP_S)
Metres = _range(-1e4, 1e4)
Finite = _range(-1.7976931348623157e308, 1.7976931348623157e308)


class Header(Struct, kw_only=True):
    """Carried by every sample."""
    seq: _int(0, MAX_SEQ)
    stamp: Seconds
    tick: _int(-1, MAX_TICK)
    episode: _int(-1, MAX_EPISODE)
    source: _str(1, MAX_SOURCE_CHARS)
    schema: Literal[SCHEMA_VERSION]  # type: ignore[valid-type]


class _FieldError(ValueError):
    """A check across fields, raised in __post_init__; msgspec keeps it as the cause."""

    def __init__(self, fld: str, reason: str):
        super().__init__(reason)
        self.field = fld


class View(Struct, kw_only=True):
    """A rectangle of a camera frame, in pixels: x, y of its top-left corner, w x h."""
    x: _int(0, MAX_IMAGE_SIDE - 1)
    y: _int(0, MAX_IMAGE_SIDE - 1)
    w: _int(1, MAX_IMAGE_SIDE)
    h: _int(1, MAX_IMAGE_SIDE)


class Image(Header):
    """rg/<r>/camera: one bgr8 frame, rows top to bottom, and the camera pose (x, y, z, yaw, pitch, roll)."""
    width: _int(1, MAX_IMAGE_SIDE)
    height: _int(1, MAX_IMAGE_SIDE)
    encoding: Literal["bgr8"]
    # A view into the received buffer: validating a frame copies none of its pixels, and
    # the handler's dict holds the same view (decode, `_frame_dict`).
    data: Annotated[memoryview, Meta(max_length=MAX_FRAME_BYTES)]
    camera_pose: Annotated[list[_range(-1e6, 1e6)], Meta(min_length=6, max_length=6)]
    # Per object, the part of the frame that can show it, as the simulator rendered its views
    # (sim.camera.Camera.views): the detector looks there, as in-process. An object not listed
    # is nowhere in the frame; a frame without `views` is searched whole.
    views: Annotated[dict[Literal[OBJECTS], View], Meta(max_length=len(OBJECTS))] | UnsetType = UNSET

    def __post_init__(self):
        if len(self.data) != self.width * self.height * 3:
            raise _FieldError("data", f"{len(self.data)} bytes for {self.width}x{self.height} bgr8 "
                                      f"(expected {self.width * self.height * 3})")
        for name, v in (self.views.items() if self.views is not UNSET else ()):
            if v.x + v.w > self.width or v.y + v.h > self.height:
                raise _FieldError(f"views.{name}", f"{v.w}x{v.h} at ({v.x}, {v.y}) is not inside the "
                                                   f"{self.width}x{self.height} frame")


class Noise(Struct, kw_only=True):
    """A frame's sensor noise: which frame of the camera's noise bank, and the brightness jitter."""
    bank: _int(0, 255)
    jitter: _range(-255.0, 255.0)


class Head(Struct, kw_only=True):
    yaw: Angle
    pitch: Angle


class WorldState(Header):
    """rg/<r>/world (with the simulator's `--world`): what a body's view is rendered from, a
    small sample in place of a frame: the camera pose (x, y, z, yaw, pitch, roll), the scene's
    target (x, y, heading) and obstacle (x, y; absent: none), the frame's noise draw (absent: a
    noise-free sensor) and, for a body with a head, the head angles the frame is taken at."""
    camera_pose: Annotated[list[_range(-1e6, 1e6)], Meta(min_length=6, max_length=6)]
    target: Annotated[list[_range(-1e4, 1e4)], Meta(min_length=3, max_length=3)]
    obstacle: Union[Annotated[list[_range(-1e4, 1e4)], Meta(min_length=2, max_length=2)], UnsetType] = UNSET
    noise: Union[Noise, UnsetType] = UNSET
    joints: Union[Head, UnsetType] = UNSET


class Joints(Header):
    """rg/<r>/joints: the Nao's head angles the next frame is taken at."""
    yaw: Angle
    pitch: Angle


class HeadCommand(Header):
    """rg/<r>/head_cmd: head angle targets (Nao)."""
    yaw: Angle
    pitch: Angle


class Pose(Header):
    """rg/<r>/pose: ground truth, for evaluation and Rerun only."""
    x: Metres
    y: Metres
    heading: Angle
    v: _range(-1e3, 1e3)
    w: _range(-1e3, 1e3)
    z: Union[Metres, UnsetType] = UNSET


Visible = Union[bool, _int(0, 1)]


class PioneerObject(Struct):
    """One object as the Pioneer observes it (thesis 2.2.1)."""
    x: Unit
    y: Unit
    size: _range(0.0, 1.0)
    time: Seconds
    visible: Visible


class NaoObject(PioneerObject):
    """One object as the Nao observes it: the Pioneer's fields and the head angles."""
    yaw: Angle
    pitch: Angle


class PioneerObservation(Header, tag_field="kind", tag="pioneer"):
    target: PioneerObject
    obstacle: PioneerObject


class NaoObservation(Header, tag_field="kind", tag="nao"):
    target: NaoObject
    obstacle: NaoObject


Observation = Union[PioneerObservation, NaoObservation]
OBSERVATIONS = {"pioneer": PioneerObservation, "nao": NaoObservation}


class Decision(Header):
    """rg/<r>/decision: the controller's output in thesis units."""
    forward: _range(-10.0, 10.0)
    turn: _range(-10.0, 10.0)


class PioneerCommand(Header, tag_field="kind", tag="pioneer"):
    v: _range(-2.0, 2.0)
    w: _range(-5.0, 5.0)


class NaoCommand(Header, tag_field="kind", tag="nao"):
    forward: Unit
    strafe: Unit
    turn: Unit


Command = Union[PioneerCommand, NaoCommand]

_Scalar = Union[None, bool, _int(-MAX_DATA_INT, MAX_DATA_INT), Finite, _str(0, MAX_DATA_STR_CHARS)]
_Name = _str(0, 64)
_DataValue = Union[_Scalar, Annotated[list[_Scalar], Meta(max_length=MAX_DATA_ITEMS)],
                   Annotated[dict[_Name, _Scalar], Meta(max_length=MAX_DATA_ITEMS)]]


class Event(Header):
    """rg/<r>/events: episode start/end, outcome, swaps, faults."""
    event: _str(1, 64)
    text: _str(0, MAX_TEXT_CHARS)
    data: Annotated[dict[_Name, _DataValue], Meta(max_length=MAX_DATA_ITEMS)]


class Heartbeat(Struct, kw_only=True, forbid_unknown_fields=True):
    """rg/<r>/@health/<service>/<instance>: a beat from the service's own loop (the shell
    beats only while it can take the service lock, so a handler stuck in a loop stops it).
    Not a data sample: the '@' plane is never recorded."""
    source: _str(1, MAX_SOURCE_CHARS)
    seq: _int(0, MAX_SEQ)
    pid: _int(0, 2**31)
    uptime_s: Seconds
    processed: _int(0, MAX_SEQ)
    last_tick: _int(-1, MAX_TICK)


MAX_HEARTBEAT_BYTES = 1024
_HEARTBEAT = msgspec.msgpack.Decoder(Heartbeat)


def decode_heartbeat(payload) -> Heartbeat:
    """A heartbeat from its bytes; raises DecodeError naming the field and the reason."""
    if len(payload) > MAX_HEARTBEAT_BYTES:
        raise DecodeError("@health", None, f"{len(payload)} bytes: over the {MAX_HEARTBEAT_BYTES}-byte limit of a heartbeat")
    try:
        return _HEARTBEAT.decode(payload)
    except msgspec.ValidationError as e:
        raise _error("@health", e) from None
    except msgspec.DecodeError as e:
        raise DecodeError("@health", None, f"not msgpack ({e})") from None


# Field order of an observation vector per robot kind (thesis 2.2.1, 4.3): models name
# their inputs "<object>.<field>" in this order.
OBS_FIELDS = {
    "pioneer": ("x", "y", "size", "time", "visible"),
    "nao": ("x", "y", "size", "yaw", "pitch", "time", "visible"),
}
assert set(OBS_FIELDS["pioneer"]) == set(PioneerObject.__struct_fields__)
assert set(OBS_FIELDS["nao"]) == set(NaoObject.__struct_fields__)

SAMPLE_TYPES = {
    "camera": Image,
    "joints": Joints,
    "pose": Pose,
    "obs": Observation,
    "obs_as": Observation,
    "decision": Decision,
    "cmd": Command,
    "head_cmd": HeadCommand,
    "events": Event,
    "world": WorldState,
}
HEADER = Header.__struct_fields__


def sample_type_for_key(key: str):
    """The type a sample on `key` must have (for obs_as/<kind>, that kind's observation)."""
    try:
        p = parse_key(key)
        topic = p["topic"]
    except (KeyError_, KeyError) as e:
        raise DecodeError(key, None, f"no sample type for this key ({e})") from None
    if topic == "obs_as":
        if p["kind"] not in OBSERVATIONS:
            raise DecodeError(key, None, f"no sample type for observations adapted to {p['kind']!r}; "
                                         f"known kinds: {', '.join(OBSERVATIONS)}")
        return OBSERVATIONS[p["kind"]]
    return SAMPLE_TYPES[topic]


class _KeyCodec:
    """What decoding one key needs, built once per key."""
    __slots__ = ("decoder", "expect", "max_bytes", "frame")

    def __init__(self, key: str):
        t = sample_type_for_key(key)
        # obs_as/<kind> decodes as any observation and then checks the kind: a tagged Struct
        # decoded on its own would take a sample without its tag.
        self.expect = t if t in OBSERVATIONS.values() else None
        self.decoder = msgspec.msgpack.Decoder(Observation if self.expect else t)
        self.frame = t is Image
        self.max_bytes = MAX_CAMERA_SAMPLE_BYTES if self.frame else MAX_SAMPLE_BYTES


_CODECS: dict = {}
_PLAIN = msgspec.msgpack.Decoder()
_FIELDS_RAW = msgspec.msgpack.Decoder(dict[str, msgspec.Raw])  # a map's values as views, nothing decoded
# `views` is small and comes as plain maps, as every other sample's fields (validated all the same).
_IMAGE_FIELDS = frozenset(Image.__struct_fields__) - {"views"}


def _frame_dict(s: "Image", payload) -> dict:
    """The dict of a validated frame without a second copy of its pixels: the declared fields
    from the Struct (`data` the view into `payload`), unknown ones decoded on their own, in
    the order they were sent (a later duplicate of a declared key is the value validated)."""
    return {k: getattr(s, k) if k in _IMAGE_FIELDS else _PLAIN.decode(r) for k, r in _FIELDS_RAW.decode(payload).items()}


def _codec(key: str) -> _KeyCodec:
    c = _CODECS.get(key)
    if c is None:
        c = _KeyCodec(key)  # raises DecodeError for a key without a sample type
        if len(_CODECS) < 4096:  # keys are few; a stranger's stream of new ones is not cached
            _CODECS[key] = c
    return c


_REASONS = {"kind": lambda v: f"unknown robot kind {v}; known: {', '.join(KINDS)}",
            "schema": lambda v: f"version {v} but this build speaks {SCHEMA_VERSION}",
            "encoding": lambda v: f"unsupported encoding {v} (only 'bgr8')"}


_STEP = re.compile(r"\.([^.\[]+)|\[(\d+)\]")


def _got(payload, fld: str) -> str:
    """" (got <value>)" for the value at `fld` in the sample, or "" where it cannot be found."""
    try:
        v = _PLAIN.decode(payload)
        for name, index in _STEP.findall("." + fld):
            v = v[name] if name else v[int(index)]
    except Exception:  # noqa: BLE001 - only a hint for the log line
        return ""
    r = repr(v)
    return f" (got {r if len(r) <= 40 else r[:37] + '...'})"


def _error(key: str, e: msgspec.ValidationError, payload=None) -> DecodeError:
    """msgspec's "<reason> - at `$.a.b[2]`" as DecodeError(key, "a.b[2]", reason)."""
    msg = str(e)
    reason, sep, at = msg.rpartition(" - at `")
    if not sep:
        reason, at = msg, "$`"
    path = at[:-1]
    if path.startswith("key` in `"):  # a map key of the wrong type, e.g. an int key
        path, reason = path[len("key` in `"):], f"{reason} (a map key)"
    fld = path[1:].lstrip(".")
    cause = e.__cause__
    if isinstance(cause, _FieldError):
        fld, reason = ".".join(p for p in (fld, cause.field) if p), str(cause)
    elif reason.startswith("Object missing required field `"):
        fld, reason = ".".join(p for p in (fld, reason.split("`")[1]) if p), "missing"
    elif reason.startswith(("Invalid value ", "Invalid enum value ")) and fld in _REASONS:
        reason = _REASONS[fld](reason.rpartition(" value ")[2])
    elif reason.startswith("Expected `object`") and not fld:
        reason = f"expected a msgpack map, {reason.split(', ', 1)[-1]}"
    elif reason.startswith(("Expected `float` >=", "Expected `float` <=")):
        reason += " and finite" + _got(payload, fld)
    elif reason.startswith("Expected `") and " got " not in reason and "[...]" not in fld:
        reason += _got(payload, fld)
    elif fld == "schema":
        reason += f" (this build speaks schema {SCHEMA_VERSION})"
    return DecodeError(key, fld or None, reason)


def decode(key: str, payload) -> dict:
    """Decode and validate; raises DecodeError naming key, field and reason.

    Returns the sample as a plain dict, with any unknown fields as they were sent.
    """
    c = _codec(key)
    if len(payload) > c.max_bytes:
        raise DecodeError(key, None, f"{len(payload)} bytes: over the {c.max_bytes}-byte limit of a sample on this key")
    try:
        s = c.decoder.decode(payload)
        d = _frame_dict(s, payload) if c.frame else _PLAIN.decode(payload)
    except msgspec.ValidationError as e:
        raise _error(key, e, payload) from None
    except msgspec.DecodeError as e:
        raise DecodeError(key, None, f"not msgpack ({e})") from None
    if c.expect is not None and type(s) is not c.expect:
        raise DecodeError(key, "kind", f"robot kind {d.get('kind')!r} on a key adapted to "
                                       f"{c.expect.__struct_config__.tag!r}")
    return d


def _enc_hook(obj):
    # What msgpack-python packs too: subclasses of float and int (numpy.float64, IntEnum).
    if isinstance(obj, float):
        return float(obj)
    if isinstance(obj, int):
        return int(obj)
    raise TypeError(f"cannot encode a {type(obj).__name__} in a sample")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)


def encode(key: str, d, check: bool = False) -> bytes:
    """msgpack bytes of a sample (a dict, or one of the Structs above); `check=True` then
    decodes those bytes as a receiver would, raising DecodeError (tests, untrusted callers)."""
    b = _ENCODER.encode(d)
    if check:
        decode(key, b)
    return b


def validate(key: str, d) -> dict:
    """Check that `d` is a valid sample for `key`, as a receiver of its bytes would; returns it unchanged."""
    try:
        b = _ENCODER.encode(d)
    except TypeError as e:
        raise DecodeError(key, None, f"not encodable: {e}") from None
    decode(key, b)
    return d


def header(seq: int, stamp: float, tick: int, episode: int, source: str) -> dict:
    return {"seq": seq, "stamp": float(stamp), "tick": int(tick), "episode": int(episode),
            "source": source, "schema": SCHEMA_VERSION}


def obs_vector(obs: dict, fields: list[str]) -> list[float]:
    """Flatten an observation sample into the order of `fields` ("target.x", ...)."""
    out = []
    for f in fields:
        obj, _, name = f.partition(".")
        out.append(float(obs[obj][name]))
    return out


def obs_field_names(kind: str, objects=OBJECTS) -> list[str]:
    return [f"{o}.{f}" for o in objects for f in OBS_FIELDS[kind]]
