"""The recording's standard channels: what Foxglove and Rerun decode without robograft.

Beside each raw msgpack channel `rg/<robot>/<topic>` (what replay, the datasets and the
equality tests read, unchanged) the recorder writes `view/<robot>/<topic>` in a schema the
viewers know, protobuf-encoded (Rerun's MCAP importer decodes protobuf and ROS 2, not JSON:
a JSON channel would reach Rerun as a raw blob):

| raw key            | standard channel              | schema                                     |
|--------------------|-------------------------------|--------------------------------------------|
| camera             | view/<r>/camera               | foxglove.CompressedImage (JPEG)            |
| camera (its pose)  | view/<r>/camera_tf            | foxglove.FrameTransform world -> <r>/camera (optical: x right, y down, z forward) |
| pose               | view/<r>/tf                   | foxglove.FrameTransform world -> <r>/base_link |
| pose               | view/<r>/pose                 | robograft.Pose (x, y, heading, v, w, z)    |
| obs, obs_as/<kind> | view/<r>/obs, .../obs_as/<kind> | robograft.PioneerObservation / NaoObservation |
| decision           | view/<r>/decision             | robograft.Decision (forward, turn)         |
| cmd, head_cmd      | view/<r>/cmd, view/<r>/head_cmd | robograft.PioneerCommand / NaoCommand / HeadCommand |
| joints             | view/<r>/joints               | robograft.Joints (yaw, pitch)              |
| events             | view/<r>/events               | foxglove.Log (name = the event, message = its text) |

The foxglove schemas and their encoding come from `foxglove-sdk` (`foxglove.messages`). The
robograft messages have no standard counterpart; their protobuf schemas are derived here from
the wire contract's sample types (bus_schema.samples), field for field, so they cannot drift
from it: floats as `double`, counters as `int64`, `visible` as `bool`, an object as a nested
message. Header fields kept: stamp (sim seconds), tick, episode. Every message
is logged at the raw sample's receive time, published at its sim stamp, so the viewers'
`publish_time` timeline is the simulation's.

Camera frames. The raw channel holds each frame as a JPEG (about 17 KB on the Nao, nine
tenths of a recording); the view's CompressedImage carries the very same JPEG bytes. Written
side by side, the second copy doubles the file while the recorder runs; once the file is
complete, `chunk_for_viewers` rewrites it into zstd-compressed chunks (Rerun's importer reads
chunks only), where each copy is a few bytes of back-reference to the first: a finished Nao
episode ends smaller than the unchunked raw-only file of before (README, "Recording", has the
bytes). `--standard-channels no-camera` leaves the frames out of the standard channels, `none`
writes none at all (and the file stays unchunked, as before).
"""
from __future__ import annotations

import math

import msgspec

from bus_schema import data_topic, parse_key_or_none
from bus_schema import samples as S

CHOICES = ("all", "no-camera", "none")
DEFAULT = "all"
MAX_CHUNKING_BYTES = 256 << 20  # ~4 s of rewriting here (0.3 s for 17.7 MB): the launcher gives a stopping recorder 10 s
WORLD_FRAME = "world"
PACKAGE = "robograft"
HEADER_KEPT = ("stamp", "tick", "episode")  # seq is the MCAP message's sequence; source is no signal to plot


def view_topic(robot: str, topic: str) -> str:
    """The standard channel of a raw key's topic ('camera', 'obs_as/pioneer', 'tf')."""
    return f"view/{robot}/{topic}"


# ---- protobuf schemas derived from the sample types --------------------------------------

def _proto_type(t):
    """(FieldDescriptorProto type, nested struct class or None) of a msgspec type, or None to
    leave the field out (the `schema` literal: one value, nothing to plot)."""
    from google.protobuf.descriptor_pb2 import FieldDescriptorProto as F
    mi = msgspec.inspect
    if isinstance(t, mi.FloatType):
        return F.TYPE_DOUBLE, None
    if isinstance(t, mi.IntType):
        return F.TYPE_INT64, None
    if isinstance(t, mi.BoolType) or (isinstance(t, mi.UnionType)
                                      and {type(u) for u in t.types} == {mi.BoolType, mi.IntType}):
        return F.TYPE_BOOL, None  # `visible`: a bool or 0/1 on the wire
    if isinstance(t, mi.StrType):
        return F.TYPE_STRING, None
    if isinstance(t, mi.StructType):
        return F.TYPE_MESSAGE, t.cls
    return None


def _fields(cls) -> list:
    """(name, msgspec type) of a sample type, payload first, then the header fields kept."""
    info = msgspec.inspect.type_info(cls)
    payload = [(f.name, f.type) for f in info.fields if f.name not in S.HEADER]
    header = {f.name: f.type for f in info.fields if f.name in S.HEADER}
    return payload + [(n, header[n]) for n in HEADER_KEPT if n in header]


class ProtoSchema:
    """One sample type as a protobuf message: its FileDescriptorSet (the MCAP schema's data)
    and an encoder from the sample's dict."""

    def __init__(self, cls):
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
        self.name = f"{PACKAGE}.{cls.__name__}"
        fd = descriptor_pb2.FileDescriptorProto(name=f"{PACKAGE}/{cls.__name__}.proto", package=PACKAGE,
                                                syntax="proto3")
        done: set = set()

        def add(c) -> None:
            if c.__name__ in done:
                return
            done.add(c.__name__)
            m = fd.message_type.add(name=c.__name__)
            for i, (fname, ftype) in enumerate(_fields(c), 1):
                pt = _proto_type(ftype)
                if pt is None:
                    continue
                kind, nested = pt
                f = m.field.add(name=fname, number=i, type=kind,
                                label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
                if nested is not None:
                    add(nested)
                    f.type_name = f".{PACKAGE}.{nested.__name__}"
        add(cls)
        fds = descriptor_pb2.FileDescriptorSet(file=[fd])
        self.data = fds.SerializeToString()
        pool = descriptor_pool.DescriptorPool()
        pool.Add(fd)
        self._cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(self.name))
        self._names = {c.__name__: {n for n, t in _fields(c) if _proto_type(t) is not None}
                       for c in _structs(cls)}

    def encode(self, d: dict) -> bytes:
        return self._cls(**self._kwargs(d, self._cls.DESCRIPTOR)).SerializeToString()

    def decode(self, data: bytes) -> dict:
        from google.protobuf.json_format import MessageToDict
        m = self._cls()
        m.ParseFromString(data)
        return MessageToDict(m, preserving_proto_field_name=True, always_print_fields_with_no_presence=True)

    def _kwargs(self, d: dict, desc) -> dict:
        out = {}
        for f in desc.fields:
            v = d.get(f.name)
            if v is None:
                continue
            if f.message_type is not None:
                out[f.name] = self._kwargs(v, f.message_type)
            elif f.type == f.TYPE_BOOL:
                out[f.name] = bool(v)
            elif f.type == f.TYPE_INT64:
                out[f.name] = int(v)
            elif f.type == f.TYPE_DOUBLE:
                out[f.name] = float(v)
            else:
                out[f.name] = v
        return out


def _structs(cls) -> list:
    out = [cls]
    for _n, t in _fields(cls):
        if isinstance(t, msgspec.inspect.StructType):
            out += _structs(t.cls)
    return out


_SCHEMAS: dict = {}


def proto_schema(cls) -> ProtoSchema:
    s = _SCHEMAS.get(cls)
    if s is None:
        s = _SCHEMAS[cls] = ProtoSchema(cls)
    return s


def sample_type(topic: str, d: dict):
    """The sample type of a valid sample on `topic` (an observation or command by its kind)."""
    t = S.SAMPLE_TYPES[topic.split("/", 1)[0]]
    if t is S.Observation:
        return S.OBSERVATIONS[d["kind"]]
    if t is S.Command:
        return {"pioneer": S.PioneerCommand, "nao": S.NaoCommand}[d["kind"]]
    return t


# ---- the writer ----------------------------------------------------------------------------

def _timestamp(stamp: float):
    from foxglove.messages import Timestamp
    ns = max(0, round(float(stamp) * 1e9))
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _log_level(event: str, data: dict):
    from foxglove.messages import LogLevel

    from services.rerun_view import event_level
    return {"ERROR": LogLevel.Error, "WARN": LogLevel.Warning, "DEBUG": LogLevel.Debug}.get(
        event_level(event, data), LogLevel.Info)


def _jpeg(d: dict) -> bytes:
    """A bgr8 frame's JPEG, for a caller that has none (the recorder passes its own)."""
    import cv2
    import numpy as np
    img = np.frombuffer(d["data"], np.uint8).reshape(d["height"], d["width"], 3)
    ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:
        raise ValueError(f"JPEG encoding of a {d['width']}x{d['height']} frame failed")
    return jpg.tobytes()


class StandardChannels:
    """Writes the standard channel(s) of each valid sample through `write_view(topic, schema,
    data, log_time_ns, publish_ns, seq)` (the recorder's McapRecorder.write_view).

    `camera`: one of CHOICES. `write(key, d, log_time_ns, jpeg=None)` takes the decoded sample
    and, for a frame, the JPEG bytes the raw channel holds (the view carries the same bytes).
    """

    def __init__(self, write_view, camera: str = DEFAULT):
        if camera not in CHOICES:
            raise ValueError(f"standard channels {camera!r}: choose one of {', '.join(CHOICES)}")
        self._put = write_view
        self.camera = camera
        # Live counters (the recorder puts this dict in its @status).
        self.stats = {"camera": camera, "written": 0, "errors": 0, "last_error": None}

    @property
    def enabled(self) -> bool:
        return self.camera != "none"

    def write(self, key: str, d: dict, log_time_ns: int, jpeg: bytes | None = None) -> int:
        """Standard messages written for this sample (0 for a topic without one). An encoding
        error is counted and kept in stats["last_error"], never raised: the raw record is what counts."""
        if not self.enabled:
            return 0
        p = parse_key_or_none(key)
        if not p or "topic" not in p:
            return 0
        try:
            n = self._write(p["robot"], data_topic(key), d, log_time_ns, jpeg)
        except Exception as e:  # noqa: BLE001 - a viewer's copy must never stop the recording
            self.stats["errors"] += 1
            self.stats["last_error"] = f"{key}: {type(e).__name__}: {e}"
            return 0
        self.stats["written"] += n
        return n

    def _write(self, robot: str, topic: str, d: dict, log_ns: int, jpeg: bytes | None) -> int:
        import foxglove.messages as fm
        pub = max(0, round(float(d["stamp"]) * 1e9))
        seq = int(d["seq"]) & 0xFFFFFFFF

        def put(t: str, schema: tuple, data: bytes) -> None:
            self._put(view_topic(robot, t), schema, data, log_ns, pub, seq)
        if topic == "camera":
            # Where the camera is, each frame: a Nao's moves with its head and its gait, so a 3D
            # panel can only put the image (frame_id <r>/camera) where it was taken from this.
            put("camera_tf", _foxglove_schema(fm.FrameTransform), camera_transform(robot, d).encode())
            if self.camera == "no-camera":
                return 1
            msg = fm.CompressedImage(timestamp=_timestamp(d["stamp"]), frame_id=f"{robot}/camera",
                                     data=jpeg if jpeg is not None else _jpeg(d), format="jpeg")
            put("camera", _foxglove_schema(fm.CompressedImage), msg.encode())
            return 2
        if topic == "events":
            msg = fm.Log(timestamp=_timestamp(d["stamp"]), level=_log_level(d["event"], d["data"]),
                         message=d["text"] or d["event"], name=d["event"], file=d["source"])
            put("events", _foxglove_schema(fm.Log), msg.encode())
            return 1
        sch = proto_schema(sample_type(topic, d))
        put(topic, (sch.name, "protobuf", sch.data), sch.encode(d))
        if topic != "pose":
            return 1
        h = float(d["heading"])
        tf = fm.FrameTransform(timestamp=_timestamp(d["stamp"]), parent_frame_id=WORLD_FRAME,
                               child_frame_id=f"{robot}/base_link",
                               translation=fm.Vector3(x=float(d["x"]), y=float(d["y"]), z=float(d.get("z", 0.0))),
                               rotation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(h / 2), w=math.cos(h / 2)))
        put("tf", _foxglove_schema(fm.FrameTransform), tf.encode())
        return 2


def camera_transform(robot: str, d: dict):
    """The camera's pose (the frame's `camera_pose`: world x, y, z, yaw, pitch, roll, as
    sim.camera.rotation reads them) as a foxglove.FrameTransform world -> <robot>/camera, the
    child frame an optical one as Foxglove's camera models take it: x right, y down, z forward."""
    import foxglove.messages as fm
    (x, y, z), (qx, qy, qz, qw) = camera_frame(d["camera_pose"])
    return fm.FrameTransform(timestamp=_timestamp(d["stamp"]), parent_frame_id=WORLD_FRAME,
                             child_frame_id=f"{robot}/camera", translation=fm.Vector3(x=x, y=y, z=z),
                             rotation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))


def camera_frame(camera_pose) -> tuple:
    """((x, y, z), (qx, qy, qz, qw)) of a camera pose (world x, y, z, yaw, pitch, roll): its
    position and the rotation whose columns are the camera's right, down, forward in the world."""
    from sim.camera import rotation
    x, y, z, yaw, pitch, roll = (float(v) for v in camera_pose)
    return (x, y, z), _quaternion(rotation(yaw, pitch, roll).T)


def _quaternion(R) -> tuple:
    """(x, y, z, w) of a rotation matrix, by the largest of the four (Shepperd's method)."""
    import math
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        return (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4
    i = max(range(3), key=lambda k: R[k, k])
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
    q = [0.0, 0.0, 0.0]
    q[i] = s / 4
    q[j] = (R[j, i] + R[i, j]) / s
    q[k] = (R[k, i] + R[i, k]) / s
    return q[0], q[1], q[2], (R[k, j] - R[j, k]) / s


_FOXGLOVE: dict = {}


def _foxglove_schema(cls) -> tuple:
    s = _FOXGLOVE.get(cls)
    if s is None:
        sch = cls.get_schema()
        s = _FOXGLOVE[cls] = (sch.name, sch.encoding, bytes(sch.data))
    return s


# ---- the live view -------------------------------------------------------------------------

class LiveView:
    """The standard channels served live over the Foxglove WebSocket protocol (foxglove-sdk's
    server, on `host`:`port`; port 0 takes a free one, `self.port` says which): Foxglove's
    "Open connection" -> Foxglove WebSocket -> ws://HOST:PORT shows the run as it goes.

    `tee(write_view)` gives a write_view that also sends each message live."""

    def __init__(self, port: int, host: str = "127.0.0.1"):
        import foxglove
        self._fx = foxglove
        self._ctx = foxglove.Context()  # its own: nothing else of the process reaches the server
        self.server = foxglove.start_server(name="robograft", host=host, port=port, context=self._ctx)
        self.port = self.server.port
        self._channels: dict = {}
        self.stats = {"host": host, "port": self.port, "sent": 0}

    def log(self, topic: str, schema: tuple, data: bytes, log_time_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            name, encoding, sdata = schema
            ch = self._channels[topic] = self._fx.Channel(
                topic, schema=self._fx.Schema(name=name, encoding=encoding, data=sdata), message_encoding=encoding,
                context=self._ctx)
        ch.log(data, log_time=log_time_ns)
        self.stats["sent"] += 1

    def tee(self, write_view):
        def both(topic, schema, data, log_time_ns, publish_ns, seq):
            ok = write_view(topic, schema, data, log_time_ns, publish_ns, seq)
            self.log(topic, schema, data, log_time_ns)
            return ok
        return both

    def close(self) -> None:
        self.server.stop()


# ---- the file the viewers open -------------------------------------------------------------

def chunk_for_viewers(path, chunk_size: int = 1 << 20) -> dict:
    """Rewrite a finished recording into zstd-compressed chunks with their indexes, in place:
    the same records (header, schemas, channels, metadata, attachments, every message with its
    times and sequence, in file order), now in the form Rerun's MCAP importer reads (it reads
    chunks only: the recorder's unchunked file shows it no message at all) and Foxglove seeks in.

    The recorder writes unchunked while it runs (a chunk waits in memory until it is full, and
    a kill would lose it) and calls this once its file is complete. The new file is written
    beside the old one, fsynced, and renamed over it: a failure or a kill on the way leaves the
    unchunked file as it was. A file cut short (its recorder killed) is read up to its last whole
    record and ends properly. Returns {"bytes_before", "bytes", "messages", "was_cut", "seconds"}.
    """
    import os
    import time
    from pathlib import Path

    from mcap.exceptions import McapError
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    tmp = path.with_name(path.name + ".chunking")
    t0 = time.monotonic()
    before = path.stat().st_size
    schemas, channels, n, cut = {0: 0}, {}, 0, False
    try:
        with open(path, "rb") as f, open(tmp, "wb") as out:
            w = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            started = False
            records = StreamReader(f, skip_magic=False, emit_chunks=False).records
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except (McapError, EOFError):  # a killed recorder's file: up to its last whole record
                    if not started:
                        raise
                    cut = True
                    break
                if isinstance(rec, Header):
                    w.start(profile=rec.profile, library=rec.library)
                    started = True
                elif not started:
                    raise ValueError(f"{path}: no MCAP header")
                # The old summary repeats every schema and channel: each is registered once.
                elif isinstance(rec, Schema) and rec.id not in schemas:
                    schemas[rec.id] = w.register_schema(name=rec.name, encoding=rec.encoding, data=rec.data)
                elif isinstance(rec, Channel) and rec.id not in channels:
                    channels[rec.id] = w.register_channel(topic=rec.topic, message_encoding=rec.message_encoding,
                                                          schema_id=schemas[rec.schema_id], metadata=rec.metadata)
                elif isinstance(rec, Message):
                    w.add_message(channels[rec.channel_id], log_time=rec.log_time, data=rec.data,
                                  publish_time=rec.publish_time, sequence=rec.sequence)
                    n += 1
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, rec.metadata)
                elif isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            w.finish()
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return {"bytes_before": before, "bytes": path.stat().st_size, "messages": n, "was_cut": cut,
            "seconds": round(time.monotonic() - t0, 3)}


def finish(path, stats: dict) -> None:
    """The recorder's last step for a complete file with standard channels: chunk it for the
    viewers (unless it is too big to rewrite in the time a recorder has to stop), the outcome
    in stats["chunked"]. A failure leaves the unchunked file, which every reader but Rerun's
    still opens: it is logged, never raised."""
    import logging
    from pathlib import Path
    log = logging.getLogger("robograft")
    size = Path(path).stat().st_size
    if size > MAX_CHUNKING_BYTES:
        stats["chunked"] = {"skipped": f"{size} bytes, over {MAX_CHUNKING_BYTES}"}
        log.warning("%s left unchunked (%d bytes): `python -m services.standard_channels %s` chunks it "
                    "for Rerun", path, size, path)
        return
    try:
        stats["chunked"] = chunk_for_viewers(path)
    except Exception as e:  # noqa: BLE001 - the unchunked file is complete and stays
        stats["chunked"] = {"error": f"{type(e).__name__}: {e}"}
        log.warning("chunking %s for the viewers failed (%s: %s); the unchunked file is kept", path,
                    type(e).__name__, e)


def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="python -m services.standard_channels",
                                description="Chunk a finished robograft recording for Rerun's MCAP importer "
                                            "(the recorder does it itself unless the file was too big or the "
                                            "recorder was killed)")
    p.add_argument("mcap", nargs="+")
    for f in p.parse_args(argv).mcap:
        print(f, chunk_for_viewers(f))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
