"""Recorder: every `rg/**` sample into one MCAP file, one channel per key.

Message encoding `msgpack` (the bytes as they were on the wire), log time = receive time,
publish time = the sample's sim stamp, sequence = the header's seq. Messages are written
unchunked and flushed to the OS as they come, and the file is finalised (summary, footer)
on shutdown: a recorder killed outright leaves a file that `read_messages` still reads up
to its last complete message.
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import msgpack
from mcap.writer import CompressionType, Writer

from bus_schema import DecodeError, data_pattern, decode

log = logging.getLogger("robograft")


class McapRecorder:
    """Pure core: (key, payload) -> MCAP; no bus."""

    def __init__(self, path: str | Path, metadata: dict | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        # Unchunked: a chunk lives in memory until it is full, and a kill would lose it.
        self._w = Writer(self._f, compression=CompressionType.NONE, use_chunking=False)
        self._w.start(profile="robograft", library="robograft")
        if metadata:
            self._w.add_metadata("robograft", {k: str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self.count = 0
        self.closed = False

    def write(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        ch = self._channels.get(key)
        if ch is None:
            ch = self._w.register_channel(topic=key, message_encoding="msgpack", schema_id=0)
            self._channels[key] = ch
        seq, stamp = 0, 0.0
        try:
            head = msgpack.unpackb(payload, raw=False)
            seq, stamp = int(head.get("seq", 0)), float(head.get("stamp", 0.0))
        except Exception:  # noqa: BLE001 - a malformed sample is still recorded, as it was sent
            pass
        now = log_time_ns if log_time_ns is not None else time.time_ns()
        self._w.add_message(ch, log_time=now, data=payload, publish_time=int(stamp * 1e9), sequence=seq & 0xFFFFFFFF)
        self._f.flush()
        self.count += 1

    def close(self) -> None:
        if not self.closed:
            self._w.finish()
            self._f.close()
            self.closed = True


def read_messages(path: str | Path):
    """(key, decoded dict, log_time_ns) for every message of a robograft MCAP file.

    A file whose recorder was killed before it could finalise it has no summary: it is
    then streamed record by record, and every message written before the cut is returned.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except (McapError, ValueError, EOFError):
            summary = None
        if summary is not None:
            for _schema, channel, message in reader.iter_messages():
                yield channel.topic, msgpack.unpackb(message.data, raw=False), message.log_time
            return
        f.seek(0)
        channels = {}
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    yield channels[rec.channel_id], msgpack.unpackb(rec.data, raw=False), rec.log_time
        except (McapError, EOFError):
            log.warning("%s was cut short (no summary): read up to the last complete record", path)


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-recorder", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--out", default=None, help="MCAP file (default recordings/<robot>-<time>.mcap)")
    p.add_argument("--keys", default=None, help="key expression to record (default rg/<robot>/**)")
    args = p.parse_args(argv)
    out = args.out or f"recordings/{args.robot}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    pattern = args.keys or data_pattern(args.robot)
    rec = McapRecorder(out, metadata={"robot": args.robot, "keys": pattern})
    svc = runtime.Service("recorder", args, {"out": out, "keys": pattern})

    def on_sample(s):
        k = str(s.key_expr)
        payload = s.payload.to_bytes()
        with svc.lock:
            svc.received[k] += 1
            if not rec.closed:
                rec.write(k, payload)
            try:
                svc.note_seen(k, decode(k, payload))
            except DecodeError as e:
                # Recorded all the same (a recording shows what was sent), but counted.
                svc._reject(k, s, str(e))
            svc.handled[k] += 1

    # Raw subscription: the recorder keeps what was sent, valid or not, for later inspection.
    svc._subs.append(svc.session.declare_subscriber(pattern, on_sample))
    svc.on_stop.append(rec.close)
    return svc.run()


if __name__ == "__main__":
    raise SystemExit(main())
