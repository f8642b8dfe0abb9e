"""The dora-rs side of `make bench`: one sender node and one receiver node, in a dataflow
that `bench` writes and runs with `dora run` inside `.bench-venv/`.

Same convention as the zenoh workers of the bench: the sender unpacks the payload template
once, then per message sets `t_ns = time.monotonic_ns()` and `i`, packs it with msgpack and
sends the bytes; the receiver unpacks every message and records `monotonic_ns() - t_ns`
(one-way, same machine, same clock), after the unpack. Imports only dora, pyarrow and
msgpack: this file runs in the bench's own venv, not robograft's.

  sender   TEMPLATE N WARMUP PERIOD_S   waits for the receiver's `ready`, then sends
  receiver OUT_JSON N WARMUP           sends `ready`, records, writes OUT_JSON
"""
from __future__ import annotations

import json
import sys
import time

import msgpack
from dora import Node


def sender(template: str, n: int, warmup: int, period: float) -> None:
    node = Node()
    with open(template, "rb") as f:
        d = msgpack.unpackb(f.read(), raw=False)
    # Wait for the receiver's "ready": samples sent before it listens would be queued or dropped.
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end:
        event = node.next(timeout=1.0)
        if event is not None and event["type"] == "INPUT" and event["id"] == "ready":
            break
    time.sleep(0.2)
    t_next = time.monotonic()
    for i in range(warmup + n):
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        d["i"] = i
        d["t_ns"] = time.monotonic_ns()
        node.send_output("sample", msgpack.packb(d, use_bin_type=True))
    # Let the last messages drain before the node's exit closes its outputs.
    time.sleep(0.2)


def receiver(out: str, n: int, warmup: int) -> None:
    node = Node()
    node.send_output("ready", b"1")
    lat, seen = [], 0
    for event in node:
        if event["type"] == "INPUT":
            v = event["value"]
            d = msgpack.unpackb(v.to_numpy(zero_copy_only=True), raw=False)
            t = time.monotonic_ns()
            seen += 1
            if d["i"] >= warmup:
                lat.append(t - d["t_ns"])
            if d["i"] >= warmup + n - 1:
                break
        elif event["type"] in ("STOP", "INPUT_CLOSED", "ALL_INPUTS_CLOSED"):
            break
    with open(out, "w") as f:
        json.dump({"lat_ns": lat, "received": seen, "expected": warmup + n}, f)


if __name__ == "__main__":
    role = sys.argv[1]
    if role == "sender":
        sender(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]))
    else:
        receiver(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
