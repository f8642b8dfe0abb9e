"""Recorder: every `rg/**` sample into one MCAP file, one channel per key.

Message encoding `msgpack` (the bytes as they were on the wire, valid or not), log time =
receive time (the recorder's own clock), publish time = the sample's sim stamp when it is a
usable one (else 0, counted), sequence = the header's seq. Messages are written unchunked and
the file is finalised (summary, footer) on shutdown.

Durability. The file only ever grows by whole records: each record is built in memory,
checked, and then written with its own `write` calls; if one fails (disk full, ENOSPC; file
too large, EFBIG) the file is cut back to the end of the last whole record and closed with a
data-end record and a footer if there is room, so it stays readable, and the recorder stops
writing, reports the fault (`fatal` in @status, a `fault` event on rg/<robot>/events) and
exits non-zero when stopped. A recorder killed outright leaves a file that `read_messages`
still reads up to its last complete message. fsync policy: the file is fsynced every
`--fsync` seconds (default 1 s; 0 = after every record) and when it is closed, so a power
loss can lose at most the last `--fsync` seconds of records (the file is readable up to the
last record that reached the disk); a crash of the process alone loses nothing written.

Camera frames. A valid `camera` sample is recorded with its image JPEG-encoded (`encoding`
"jpeg", `data` the JPEG bytes, `jpeg_quality`; every other field as sent): a raw 320x240
frame is 230 KB, its JPEG 13-17 KB at the default quality 80 (4:4:4), the same picture for
a person, and for the detector the same blobs: centres within a pixel, areas within a tenth
(tests/test_inspect.py; README, "Recording").
`read_messages` decodes it back to a `bgr8` frame, so readers of a recording see the
sample type of the bus. `--record no-camera` leaves the frames out, `--record none` writes
no file at all (the recorder still runs, so a stack's `--require` and shutdown order hold).

Standard channels. Beside each raw channel the recorder writes `view/<robot>/<topic>` in
schemas Foxglove and Rerun decode (services/standard_channels.py: protobuf, the foxglove
schemas where there is one), and once the file is complete rewrites it into compressed chunks,
which Rerun's importer needs (`--standard-channels` says which; `--foxglove PORT` also serves
them live). `read_messages` reads the raw channels only.
"""
from __future__ import annotations

import argparse
import errno
import logging
import math
import os
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from bus_schema import LAUNCHER_SOURCE, DecodeError, data_pattern, decode, parse_key_or_none
from services import standard_channels
from services.rerun_view import event_level

log = logging.getLogger("robograft")

U64 = (1 << 64) - 1
MAX_STAMP_S = 1e9  # a publish time beyond ~31 years of sim time is not a sim stamp (u64 ns end at 1.8e10 s)
MAX_RECORD_BYTES = 64 << 20  # a camera frame is ~230 KB
MAX_CHANNELS = 4096  # distinct keys; a stack uses about ten per robot
JPEG_QUALITY = 80  # of recorded camera frames (README, "Recording": the sizes it gives)


def compress_frame(d: dict, quality: int = JPEG_QUALITY) -> bytes:
    """A valid bgr8 camera sample (a decoded dict) as the msgpack bytes of the same sample
    with its image JPEG-encoded: what the recording keeps of a frame."""
    import cv2
    import numpy as np
    img = np.frombuffer(d["data"], np.uint8).reshape(d["height"], d["width"], 3)
    # 4:4:4, no chroma subsampling: the colour blobs keep their edges (the Nao's ball loses a
    # fifth of its pixels to the detector at 4:2:0, under a tenth at 4:4:4; 40 % more bytes).
    ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality),
                                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444])
    if not ok:
        raise ValueError(f"JPEG encoding of a {d['width']}x{d['height']} frame failed")
    return msgpack.packb({**d, "encoding": "jpeg", "jpeg_quality": int(quality), "data": jpg.tobytes()},
                         use_bin_type=True)


def decompress_frame(d: dict) -> dict | None:
    """A recorded camera sample back as the bus carried it (`bgr8`, raw rows; JPEG is lossy:
    each pixel within a few levels of the original). None if it cannot be decoded."""
    if d.get("encoding") != "jpeg":
        return d
    import cv2
    import numpy as np
    data = d.get("data")
    if not isinstance(data, (bytes, bytearray)):
        return None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.shape[:2] != (d.get("height"), d.get("width")):
        return None
    out = {k: v for k, v in d.items() if k != "jpeg_quality"}
    out.update(encoding="bgr8", data=img.tobytes())
    return out


class _Pending:
    """What the mcap Writer writes into: bytes wait here until the recorder writes them out
    as whole records. `tell` is the file offset they will land at (for the summary)."""

    def __init__(self):
        self.buf = bytearray()
        self.committed = 0

    def write(self, b) -> int:
        self.buf += b
        return len(b)

    def tell(self) -> int:
        return self.committed + len(self.buf)

    def flush(self) -> None:
        pass


def _stamp_ns(stamp) -> int | None:
    """The publish time of a sim stamp in seconds, None if it cannot be one."""
    if type(stamp) not in (int, float) or not math.isfinite(stamp) or not 0 <= stamp <= MAX_STAMP_S:
        return None
    return round(stamp * 1e9)


class McapRecorder:
    """Pure core: (key, payload) -> MCAP; no bus.

    `write` records a sample whole or not at all and says which; after a write error the
    recorder is `fault`ed: it writes nothing more, and the file ends at its last whole record.
    """

    def __init__(self, path: str | Path, metadata: dict | None = None, fsync_s: float = 1.0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._out = _Pending()
        # Unchunked: a chunk lives in memory until it is full, and a kill would lose it.
        self._w = Writer(self._out, compression=CompressionType.NONE, use_chunking=False)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.count = 0
        self.closed = False
        self.fault: str | None = None
        self.refused = Counter()  # reason -> samples not recorded
        self.last_refusal: str | None = None
        # Live counters for @status (the service puts this dict in its config).
        self.stats = {"path": str(self.path), "records": 0, "bytes": 0, "channels": 0, "stamp_unusable": 0,
                      "refused": self.refused, "fault": None, "complete": False, "fsync_s": fsync_s}
        self.fsync_s = fsync_s
        self._last_sync = time.monotonic()
        self._sync_error: OSError | None = None
        self._stop_sync = threading.Event()
        self._w.start(profile="robograft", library="robograft")
        if metadata:
            self._w.add_metadata("robograft", {k: str(v) for k, v in metadata.items()})
        if self._commit() and fsync_s > 0:
            # fsync off the write path, on a duplicate descriptor: samples keep coming while
            # the disk catches up, and closing the file never races the timer.
            threading.Thread(target=self._sync_loop, args=(os.dup(self._fd),), daemon=True,
                             name="recorder-fsync").start()

    # ---- writing -----------------------------------------------------------------------
    def write(self, key: str, payload: bytes, log_time_ns: int | None = None, head: dict | None = None) -> bool:
        """Record one sample; False if it was not (refused, or the recorder is faulted).

        `head`: the sample already decoded, if it was valid; else the header is read from
        the bytes as well as they allow.
        """
        if self.closed or self.fault:
            return False
        if self._sync_error is not None:
            self._fail(self._sync_error, "fsync", cut=False)
            return False
        if len(payload) > MAX_RECORD_BYTES:
            return self._refuse(f"larger than {MAX_RECORD_BYTES} bytes")
        ch = self._channels.get(key)
        if ch is None and len(self._channels) >= MAX_CHANNELS:
            return self._refuse(f"a key beyond the first {MAX_CHANNELS}")
        if head is None:
            try:
                head = msgpack.unpackb(payload, raw=False)
            except Exception:  # noqa: BLE001 - undecodable: recorded all the same, as it was sent
                head = None
        if not isinstance(head, dict):
            head = {}
        seq = head.get("seq", 0)
        seq = seq & 0xFFFFFFFF if type(seq) is int else 0
        publish = _stamp_ns(head.get("stamp", 0.0))
        if publish is None:
            self.stats["stamp_unusable"] += 1
            publish = 0
        now = log_time_ns if log_time_ns is not None else time.time_ns()
        if type(now) is not int or not 0 <= now <= U64:
            now = time.time_ns()
        if not self._add(key, None, payload, now, publish, seq):
            return False
        self.count += 1
        self.stats["records"] = self.count
        return True

    def write_view(self, topic: str, schema: tuple, data: bytes, log_time_ns: int, publish_ns: int, seq: int) -> bool:
        """One message of a standard channel (services/standard_channels.py): `schema` is
        (name, encoding, data), the message encoded as the schema says. Whole or not at all,
        like `write`; counted in stats["view_records"], not in `count` (the raw samples)."""
        if self.closed or self.fault:
            return False
        if self._sync_error is not None:
            self._fail(self._sync_error, "fsync", cut=False)
            return False
        if topic not in self._channels and len(self._channels) >= MAX_CHANNELS:
            return self._refuse(f"a key beyond the first {MAX_CHANNELS}")
        if not self._add(topic, schema, data, log_time_ns, publish_ns, seq):
            return False
        self.stats["view_records"] = self.stats.get("view_records", 0) + 1
        return True

    def _add(self, topic: str, schema: tuple | None, data, log_time: int, publish: int, seq: int) -> bool:
        """Append one message (its channel, and schema, the first time): `schema` None is a
        raw msgpack channel."""
        ch = self._channels.get(topic)
        try:
            if ch is None:
                if schema is None:
                    ch = self._w.register_channel(topic=topic, message_encoding="msgpack", schema_id=0)
                else:
                    name, encoding, sdata = schema
                    sid = self._schemas.get(name)
                    if sid is None:
                        sid = self._schemas[name] = self._w.register_schema(name=name, encoding=encoding, data=sdata)
                    ch = self._w.register_channel(topic=topic, message_encoding=encoding, schema_id=sid)
                self._channels[topic] = ch
                self.stats["channels"] = len(self._channels)
            self._w.add_message(ch, log_time=log_time, data=bytes(data), publish_time=publish, sequence=seq)
        except Exception as e:  # noqa: BLE001 - every field is checked above: this is a bug of ours
            # The writer may hold half a record now: none of it reaches the file, and the
            # writer is not used again.
            self._out.buf.clear()
            self._fail(e, "encoding a record")
            return False
        if not self._commit():
            return False
        if self.fsync_s == 0:
            self._sync_now()
        return True

    def _refuse(self, reason: str) -> bool:
        self.refused[reason] += 1
        self.last_refusal = reason
        return False

    def _commit(self) -> bool:
        """Write what the Writer produced since the last commit: whole records, or nothing."""
        data, self._out.buf = self._out.buf, bytearray()
        try:
            self._write_all(data)
        except OSError as e:
            self._fail(e, "writing")
            return False
        self._out.committed += len(data)
        self.stats["bytes"] = self._out.committed
        return True

    def _write_all(self, data) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            if n <= 0:
                raise OSError(errno.EIO, "write returned nothing")
            view = view[n:]

    def _fail(self, e: BaseException, doing: str, cut: bool = True) -> None:
        """Stop recording: cut the file back to its last whole record and end it there."""
        if self.fault:
            return
        what = f"{type(e).__name__}: {e}" if not isinstance(e, OSError) else (
            f"{errno.errorcode.get(e.errno, e.errno)} ({e.strerror})")
        self.fault = f"{doing} failed after {self.count} records: {what}; the file ends at its last whole record"
        self.stats["fault"] = self.fault
        good = self._out.committed
        if not cut:  # an fsync that failed: what was written stays as it is
            return
        try:
            os.ftruncate(self._fd, good)
            os.lseek(self._fd, good, os.SEEK_SET)
        except OSError:
            pass
        if good == 0:
            return
        # A data-end record and a footer without summary (~50 bytes): a complete file that any
        # MCAP reader opens. No room for them: the file stays cut at the last whole record,
        # which `read_messages` reads as well.
        rb = RecordBuilder()
        DataEnd(data_section_crc=0).write(rb)
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
        try:
            self._write_all(rb.end() + MCAP0_MAGIC)
        except OSError:
            try:
                os.ftruncate(self._fd, good)
            except OSError:
                pass

    # ---- durability --------------------------------------------------------------------
    def _sync_now(self) -> None:
        try:
            os.fsync(self._fd)
        except OSError as e:
            self._fail(e, "fsync", cut=False)

    def _sync_loop(self, fd: int) -> None:
        try:
            while not self._stop_sync.wait(self.fsync_s):
                try:
                    os.fsync(fd)
                except OSError as e:
                    self._sync_error = e  # the writer sees it on its next record
                    return
        finally:
            os.close(fd)

    def close(self) -> None:
        """Finish the file (summary, footer) and fsync it; a fault on the way is kept in `fault`."""
        if self.closed:
            return
        self._stop_sync.set()
        try:
            if not self.fault:
                try:
                    self._w.finish()
                except Exception as e:  # noqa: BLE001 - a bug of ours must not leave the file open
                    self._out.buf.clear()
                    self._fail(e, "finishing")
                if self._commit():
                    self._sync_now()
                self.stats["complete"] = self.fault is None
        finally:
            os.close(self._fd)
            self.closed = True


def read_messages(path: str | Path, topics=None, frames: bool = True):
    """(key, decoded dict, log_time_ns) for every message of a robograft MCAP file's raw
    channels (the msgpack ones; the standard channels beside them are for the viewers) that is a
    msgpack map (a recording keeps what was sent, garbage too: that is skipped, and counted
    in a warning). `topics` (keys) keeps those channels only, and the others (the camera
    frames are most of a file) are never unpacked. Camera frames recorded as JPEG come back
    decoded, as `bgr8` samples (`frames=False`: as recorded, the JPEG bytes in `data`).

    A file whose recorder was killed before it could finalise it has no summary: it is
    then streamed record by record, and every message written before the cut is returned.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    skipped = 0

    def unpack(data: bytes):
        nonlocal skipped
        try:
            d = msgpack.unpackb(data, raw=False)
        except Exception:  # noqa: BLE001 - msgpack raises several unrelated types for garbage
            d = None
        if isinstance(d, dict) and d.get("encoding") == "jpeg" and frames:
            d = decompress_frame(d)
        if not isinstance(d, dict):
            skipped += 1
            return None
        return d

    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except (McapError, ValueError, EOFError):
            summary = None
        if summary is not None:
            for _schema, channel, message in reader.iter_messages(topics=None if topics is None else list(topics)):
                if channel.message_encoding != "msgpack":  # a standard channel, for the viewers
                    continue
                d = unpack(message.data)
                if d is not None:
                    yield channel.topic, d, message.log_time
        else:
            f.seek(0)
            channels = {}
            try:
                for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                    if isinstance(rec, Channel) and rec.message_encoding == "msgpack" and (
                            topics is None or rec.topic in topics):
                        channels[rec.id] = rec.topic
                    elif isinstance(rec, Message) and rec.channel_id in channels:
                        d = unpack(rec.data)
                        if d is not None:
                            yield channels[rec.channel_id], d, rec.log_time
            except (McapError, EOFError):
                log.warning("%s was cut short (no summary): read up to the last complete record", path)
    if skipped:
        log.warning("%s: %d message(s) that are not msgpack maps skipped", path, skipped)


def segment_path(out: str) -> str:
    """Where this recorder writes: `out`, or, when a recorder of the run wrote it already (one
    killed and restarted by its launcher), the next free segment beside it, `NAME.1.mcap`,
    `NAME.2.mcap`, ...: the killed one's file stays as it was, readable up to the kill."""
    p = Path(out)
    if not p.exists():
        return out
    n = 1
    while (seg := p.with_name(f"{p.stem}.{n}{p.suffix}")).exists():
        n += 1
    return str(seg)


def segments(path) -> list[Path]:
    """A recording's segments in order: the file itself, then NAME.1.mcap, NAME.2.mcap, ..."""
    p = Path(path)
    out = [p] if p.exists() else []
    n = 1
    while (seg := p.with_name(f"{p.stem}.{n}{p.suffix}")).exists():
        out.append(seg)
        n += 1
    return out


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-recorder", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--out", default=None, help="MCAP file (default recordings/<robot>-<time>.mcap)")
    p.add_argument("--keys", default=None, help="key expression to record (default rg/<robot>/**)")
    p.add_argument("--fsync", type=float, default=1.0, metavar="S",
                   help="fsync the file every S seconds (0: after every record); a power loss loses at most S s")
    p.add_argument("--jpeg-quality", type=int, default=JPEG_QUALITY, choices=range(1, 101), metavar="Q",
                   help=f"JPEG quality of recorded camera frames, 1-100 (default {JPEG_QUALITY})")
    p.add_argument("--standard-channels", default=standard_channels.DEFAULT, choices=standard_channels.CHOICES,
                   help="the channels Foxglove and Rerun decode, beside the raw ones (services/standard_channels.py): "
                        "all (default), all but the camera frames, or none (the file then stays unchunked)")
    p.add_argument("--foxglove", type=int, default=None, metavar="PORT",
                   help="also serve the standard channels live over the Foxglove WebSocket protocol on "
                        "127.0.0.1:PORT (default: not served)")
    args = p.parse_args(argv)
    if args.foxglove is not None and (args.standard_channels == "none" or args.record == "none"):
        p.error("--foxglove serves the standard channels of the recording: not with --standard-channels none "
                "or --record none")
    out = segment_path(args.out or f"recordings/{args.robot}-{time.strftime('%Y%m%d-%H%M%S')}.mcap")
    pattern = args.keys or data_pattern(args.robot)
    keep = args.record
    svc = runtime.Service("recorder", args, {"out": out, "keys": pattern, "record": keep})
    if keep == "none":
        # Nothing is kept: no file. The service still counts what it hears, answers @status
        # and holds its liveliness, so the stack starts, drains and stops as it always does.
        svc.config["recording"] = {"path": None, "records": 0, "record": "none", "complete": True}

        def count(s):
            k = str(s.key_expr)
            with svc.lock:
                svc.received[svc._counted(svc.received, k)] += 1  # made-up keys: one entry past KEYS
                svc.handled[svc._counted(svc.handled, k)] += 1
        svc._subs.append(svc.session.declare_subscriber(pattern, count))
        return svc.run()
    if keep == "all":
        # OpenCV's import and first encode take a second on a busy machine: paid here, before
        # the recorder is up, not on the first frame of the run (the recording would lag it).
        compress_frame({"width": 8, "height": 8, "data": bytes(192)}, args.jpeg_quality)
    rec = McapRecorder(out, metadata={"robot": args.robot, "keys": pattern, "record": keep,
                                      "camera": f"jpeg q{args.jpeg_quality}" if keep == "all" else "not recorded"},
                       fsync_s=args.fsync)
    svc.config["recording"] = rec.stats
    rec.stats["record"] = keep
    live = standard_channels.LiveView(args.foxglove) if args.foxglove is not None else None
    view = standard_channels.StandardChannels(rec.write_view if live is None else live.tee(rec.write_view),
                                              args.standard_channels)
    rec.stats["standard_channels"] = view.stats
    if live is not None:
        rec.stats["foxglove"] = live.stats
        log.info("Foxglove live view on ws://127.0.0.1:%d", live.port)
    rec.stats["frames_left_out"] = 0
    events = svc.publisher("events")
    last = {"stamp": 0.0, "tick": -1, "episode": -1}  # of the last valid sample: where a fault goes on the timeline
    noted = Counter()

    def note(reason: str, k: str, s) -> None:
        # The first few of each kind in full, then one in a thousand: a flood must not fill the log.
        noted[reason] += 1
        if noted[reason] <= 5 or noted[reason] % 1000 == 0:
            svc._reject(k, s, f"{reason} (not recorded; {noted[reason]} so far)")
        else:
            svc.rejected[svc._counted(svc.rejected, k)] += 1

    def report_fault() -> None:
        svc.fatal = f"recording {rec.path} stopped: {rec.fault}"
        svc.note_error(svc.fatal)
        log.error(svc.fatal)
        svc.rerun.text(f"{svc.robot}/events", svc.fatal, "ERROR")
        try:
            events.put({"event": "fault", "text": svc.fatal,
                        "data": {"service": "recorder", "path": str(rec.path), "records": rec.count, "error": rec.fault}},
                       last["stamp"], last["tick"], last["episode"])
        except Exception:  # noqa: BLE001 - the status still says it
            log.exception("could not publish the recorder's fault event")

    def on_sample(s):
        k = str(s.key_expr)
        with svc.lock:
            svc.received[svc._counted(svc.received, k)] += 1  # made-up keys: one entry past KEYS
            try:
                payload = s.payload.to_bytes()
                d = None
                try:
                    d = decode(k, payload)
                except DecodeError as e:
                    # Recorded all the same (a recording shows what was sent), but counted.
                    svc._reject(k, s, str(e))
                topic = (parse_key_or_none(k) or {}).get("topic")
                frame = topic == "camera"
                if frame and keep == "no-camera":
                    rec.stats["frames_left_out"] += 1
                else:
                    if frame and d is not None:  # an invalid one is kept as it was sent
                        payload = compress_frame(d, args.jpeg_quality)
                    faulted = rec.fault
                    now = time.time_ns()
                    if rec.write(k, payload, now, head=d):
                        if d is not None and view.enabled:
                            jpeg = msgpack.unpackb(payload)["data"] if frame else None
                            view.write(k, d, now, jpeg)
                            if rec.fault:  # the standard record hit the disk's fault: the file ends as for a raw one
                                report_fault()
                    elif not faulted and not rec.closed:
                        if rec.fault:
                            report_fault()
                        else:
                            note(rec.last_refusal, k, s)
                if d is not None and topic == "events" and d["source"] == LAUNCHER_SOURCE:
                    # The launcher's events (restarts, health, failed services, swaps) have no
                    # tick of their own and no Rerun stream: on the timeline where the run was.
                    svc.rerun.time(max(last["tick"], 0), last["stamp"], max(last["episode"], 0))
                    svc.rerun.text(f"{svc.robot}/events", f"[launcher] {d['text']}", event_level(d["event"], d["data"]))
                elif d is not None:
                    last.update(stamp=d["stamp"], tick=d["tick"], episode=d["episode"])
                    # What @status (and `ps -v`) reads of every service: the recorder handles
                    # samples raw, not through the runtime's handlers, so it counts them here.
                    svc.processed += 1
                    svc.episode = d["episode"]
                    svc.last_tick = max(svc.last_tick, d["tick"])
                if d is not None:
                    svc.note_seen(k, d)
            except Exception as e:  # noqa: BLE001 - the recorder never dies of one sample
                log.exception("recording a sample on %s failed", k)
                svc._reject(k, s, f"recorder error {type(e).__name__}: {e}")
            finally:
                svc.handled[svc._counted(svc.handled, k)] += 1

    def close():
        had = rec.fault
        if live is not None:
            live.close()
        rec.close()
        if rec.fault and not had:
            report_fault()
        elif not rec.fault and view.enabled:
            standard_channels.finish(rec.path, rec.stats)

    # Raw subscription: the recorder keeps what was sent, valid or not, for later inspection.
    svc._subs.append(svc.session.declare_subscriber(pattern, on_sample))
    svc.on_stop.append(close)
    if rec.fault:
        report_fault()
    rc = svc.run()
    return rc or (3 if rec.fault else 0)


if __name__ == "__main__":
    from services.runtime import service_main
    service_main(main)  # exits without the interpreter's finalization: services/runtime.exit_process
