"""The recorder never leaves an unreadable MCAP: hostile stamps and headers are recorded whole
(publish time 0, counted), and a write error (the file-size limit of the process, EFBIG, as a
full disk gives ENOSPC) stops the recording at its last whole record, is reported in @status
and on rg/<robot>/events, and makes `robograft up` fail naming the file.

Run as a module, this file is a recorder under a file-size limit:
    python -m tests.test_recorder_faults --fsize BYTES <recorder arguments>
"""
from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

if __name__ == "__main__":
    import resource
    argv = sys.argv[1:]
    i = argv.index("--fsize")
    limit = int(argv[i + 1])
    del argv[i:i + 2]
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
    from services.recorder import main
    raise SystemExit(main(argv))

import msgpack  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import zenoh  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap.records import Channel, Footer, Message  # noqa: E402
from mcap.stream_reader import StreamReader  # noqa: E402

from bus_schema import header  # noqa: E402
from services.recorder import MAX_CHANNELS, McapRecorder, read_messages  # noqa: E402
from services.runtime import query_status, zenoh_config  # noqa: E402
from tests.conftest import write_scenarios  # noqa: E402

MAGIC = b"\x89MCAP0\r\n"
BLOCK = zenoh.CongestionControl.BLOCK  # a loaded machine must not drop the test's own samples


def decision(n: int, source: str = "good/x", **over) -> dict:
    """Sample n of a sender, any header field overridden (hostile values too)."""
    d = header(n, 0.1 * n, n, 0, source)
    d.update({"forward": 0.5, "turn": 0.0})
    d.update(over)
    return d


def camera(seq: int) -> dict:
    # Noise: the recorder keeps frames as JPEG, and noise is what JPEG cannot shrink (~10 KB each).
    img = np.random.default_rng(seq).integers(0, 256, (80, 80, 3), dtype=np.uint8)
    return {**header(seq, 0.1 * seq, seq, 0, "sim/x"), "width": 80, "height": 80, "encoding": "bgr8",
            "data": img.tobytes(), "camera_pose": [0.0] * 6}


@contextlib.contextmanager
def recorder(endpoint: str, robot: str, out: Path, fsize: int | None = None, extra=()):
    """A recorder process against a router of the test's; yields (router, proc) once it is up."""
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    cmd = [sys.executable, "-m", "tests.test_recorder_faults", "--fsize", str(fsize)] if fsize else \
        [sys.executable, "-m", "services.recorder"]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd + ["--robot", robot, "--instance", "x", "--connect", endpoint, "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env)
    up = threading.Event()
    try:
        tok = router.liveliness().declare_subscriber(  # noqa: F841 - held while the recorder runs
            f"rg/{robot}/@alive/recorder/x", lambda s: up.set(), history=True)
        assert up.wait(30), "the recorder did not come up"
        yield router, proc
    finally:
        if proc.poll() is None:
            proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
        router.close()


def status_when(router, robot: str, done, timeout: float = 20.0) -> dict:
    t_end = time.monotonic() + timeout
    st = None
    while time.monotonic() < t_end:
        sts = query_status(router, f"rg/{robot}/@status/recorder/x", timeout=2)
        st = sts[0] if sts else None
        if st is not None and done(st):
            return st
        time.sleep(0.05)  # polling @status; each query waits on the recorder
    raise AssertionError(f"recorder status never got there: {st}")


def whole_records(path: Path) -> list:
    """Every record of the file, read by the mcap library's stream reader: it raises on a
    record cut short, so a list means every record is whole."""
    with open(path, "rb") as f:
        return list(StreamReader(f, skip_magic=False, emit_chunks=False).records)


# ---- the core ------------------------------------------------------------------------------

def test_the_core_records_hostile_headers_whole_and_refuses_what_it_cannot_hold(tmp_path):
    out = tmp_path / "core.mcap"
    rec = McapRecorder(out, fsync_s=60)
    stamps = [2e10, -5, float("nan"), float("inf"), 2**63, "soon", None, True]
    for i, stamp in enumerate(stamps):
        assert rec.write("rg/t/decision", msgpack.packb(decision(i, stamp=stamp)))
    assert rec.write("rg/t/decision", msgpack.packb(decision(99, seq=-1)))
    assert rec.write("rg/t/decision", msgpack.packb(decision(98, seq=2**64 - 1)))
    assert rec.write("rg/t/junk", b"\xc1 not msgpack")
    assert rec.write("rg/t/decision", msgpack.packb(decision(0, source="good/x")), log_time_ns=-3)
    assert not rec.write("rg/t/big", bytes(65 << 20))
    for i in range(MAX_CHANNELS - 2):
        assert rec.write(f"rg/t/k{i}", b"\x80")
    assert not rec.write("rg/t/one-too-many", b"\x80")
    rec.close()
    assert rec.stats["stamp_unusable"] == len(stamps) and rec.stats["complete"]
    assert dict(rec.refused) == {"larger than 67108864 bytes": 1, "a key beyond the first 4096": 1}
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        msgs = [m for _, _, m in reader.iter_messages()]
    assert len(msgs) == len(stamps) + 4 + MAX_CHANNELS - 2
    assert [m.publish_time for m in msgs[:len(stamps)]] == [0] * len(stamps)
    assert isinstance(whole_records(out)[-1], Footer)


# ---- a running recorder ----------------------------------------------------------------------

@pytest.mark.bus
def test_absurd_stamps_on_the_bus_leave_a_readable_file_with_the_good_samples(endpoint, tmp_path):
    robot, out = "t4", tmp_path / "stamps.mcap"
    hostile = [decision(0, source="evil/x", stamp=s) for s in
               (2e10, -5, float("nan"), float("inf"), -float("inf"), 1e308, 2**63, 2**64 - 1, -2**63, "soon", None)]
    hostile += [decision(0, source="evil/x", seq=s) for s in (-1, 2**64 - 1, "x")]
    hostile += [decision(0, source="evil/x", tick=2**63), [1, 2, 3]]
    raw = [msgpack.packb(h, use_bin_type=True) for h in hostile] + [b"\xc1garbage"]
    with recorder(endpoint, robot, out) as (router, proc):
        pub = router.declare_publisher(f"rg/{robot}/decision", congestion_control=BLOCK)
        n = 0
        for i in range(10):
            pub.put(msgpack.packb(decision(i), use_bin_type=True))
            n += 1
            if i < len(raw):
                pub.put(raw[i])
                n += 1
        for b in raw[10:]:
            pub.put(b)
            n += 1
        st = status_when(router, robot, lambda st: st["handled"].get(f"rg/{robot}/decision", 0) >= n)
        assert st["fatal"] is None and st["config"]["recording"]["fault"] is None
        assert st["config"]["recording"]["stamp_unusable"] == 11
        assert st["config"]["recording"]["records"] == n
        # what `ps -v` shows: a recorder at work is ready, with the samples it took (issue 22)
        # (the hostile samples do not decode: recorded, but not counted as handled ones)
        assert (st["processed"], st["last_tick"], st["episode"], st["ready"]) == (10, 9, 0, True)
        proc.terminate()
        assert proc.wait(15) == 0, proc.stdout.read()
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        assert sum(1 for _, ch, _ in reader.iter_messages() if ch.message_encoding == "msgpack") == n
    good = [(d["seq"], d["stamp"]) for k, d, _ in read_messages(out) if d.get("source") == "good/x"]
    assert good == [(i, 0.1 * i) for i in range(10)]
    assert isinstance(whole_records(out)[-1], Footer)


@pytest.mark.bus
def test_a_full_disk_stops_the_recording_at_its_last_whole_record_and_says_so(endpoint, tmp_path):
    robot, out = "t5", tmp_path / "full.mcap"
    faults = []
    got_fault = threading.Event()

    def on_event(s):
        d = msgpack.unpackb(s.payload.to_bytes())
        if d.get("event") == "fault":
            faults.append(d)
            got_fault.set()

    with recorder(endpoint, robot, out, fsize=150_000) as (router, proc):
        sub = router.declare_subscriber(f"rg/{robot}/events", on_event)  # noqa: F841
        pub = router.declare_publisher(f"rg/{robot}/camera", congestion_control=BLOCK)
        for i in range(30):  # ~10 KB each as recorded: the limit is reached after a few
            pub.put(msgpack.packb(camera(i), use_bin_type=True))
        st = status_when(router, robot, lambda st: st["handled"].get(f"rg/{robot}/camera", 0) >= 30)
        assert got_fault.wait(10), "no fault event"
        rec = st["config"]["recording"]
        assert rec["fault"].startswith("writing failed after") and "EFBIG" in rec["fault"], rec
        assert rec["path"] == str(out) and not rec["complete"]
        assert st["fatal"] == f"recording {out} stopped: {rec['fault']}"
        kept = rec["records"]
        assert 2 <= kept < 30
        assert faults[0]["data"]["path"] == str(out) and faults[0]["data"]["records"] == kept
        assert faults[0]["source"] == "recorder/x"
        # Still serving (status, counters), writing nothing more.
        pub.put(msgpack.packb(camera(30), use_bin_type=True))
        st = status_when(router, robot, lambda st: st["handled"].get(f"rg/{robot}/camera", 0) >= 31)
        assert st["config"]["recording"]["records"] == kept
        proc.terminate()
        assert proc.wait(15) == 3, "a faulted recording must exit non-zero"
    assert out.stat().st_size <= 150_000
    records = whole_records(out)
    assert isinstance(records[-1], Footer) and out.read_bytes().endswith(MAGIC)
    raw = {r.id for r in records if isinstance(r, Channel) and r.message_encoding == "msgpack"}
    assert [msgpack.unpackb(r.data)["seq"] for r in records if isinstance(r, Message) and r.channel_id in raw] == \
        list(range(kept))
    with open(out, "rb") as f:  # the mcap library's own reader
        assert [msgpack.unpackb(m.data)["seq"] for _, ch, m in make_reader(f).iter_messages()
                if ch.message_encoding == "msgpack"] == list(range(kept))
    assert [d["seq"] for _, d, _ in read_messages(out)] == list(range(kept))


@pytest.mark.bus
def test_robograft_up_fails_naming_the_recording_that_ran_out_of_room(endpoint, tmp_path):
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    stack = (ROOT / "stacks" / "pioneer.yaml").read_text().replace(
        'module: services.recorder\n    args: ["--out", "{run_dir}/{robot}.mcap"]',
        'module: tests.test_recorder_faults\n    args: ["--out", "{run_dir}/{robot}.mcap", "--fsize", "200000"]')  # ~15 of its ticks (JPEG frames)
    assert "tests.test_recorder_faults" in stack
    (tmp_path / "small-disk.yaml").write_text(stack)
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "robograft.cli", "up", str(tmp_path / "small-disk.yaml"),
                        "--scenarios", str(scen), "--episodes", "1", "--behaviour", "approach", "--rerun", "off",
                        "--listen", endpoint, "--run-dir", str(run)],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=240)
    mcap = run / "pioneer.mcap"
    assert r.returncode != 0, r.stderr[-3000:]
    assert f"recording {mcap} is incomplete" in r.stderr and "EFBIG" in r.stderr, r.stderr[-3000:]
    assert f"[fault] recording {mcap} stopped" in r.stderr  # said during the run, too
    assert re.search(r"^all +1 ", r.stdout, re.M), r.stdout  # the episode's table is shown all the same
    records = whole_records(mcap)
    assert isinstance(records[-1], Footer)
    assert sum(isinstance(x, Message) for x in records) >= 2
    assert all(isinstance(d, dict) for _, d, _ in read_messages(mcap))


# ---- per-sender state ------------------------------------------------------------------------

def test_a_recent_map_keeps_the_senders_heard_last():
    from services.runtime import RecentMap
    m = RecentMap(3)
    for k in ("live", "a", "b"):
        m.put(k, 0)
    m.put("live", 1)  # heard again: now the most recent
    m.put("c", 0)
    assert list(m) == ["b", "live", "c"] and m["live"] == 1 and m.dropped == 1
    assert dict(m) == {"b": 0, "live": 1, "c": 0}


@pytest.mark.bus
def test_thousands_of_made_up_senders_do_not_grow_the_recorders_state(endpoint, tmp_path):
    from services.runtime import Service
    robot, key = "t6", "rg/t6/decision"
    with recorder(endpoint, robot, tmp_path / "senders.mcap") as (router, proc):
        pub = router.declare_publisher(key, congestion_control=BLOCK)
        live = 0
        for i in range(3 * Service.SENDERS):
            pub.put(msgpack.packb(decision(0, source=f"forged/{i}"), use_bin_type=True))
            if i % 50 == 0:  # the live sender, heard every so often among them
                pub.put(msgpack.packb(decision(live, source="live/x"), use_bin_type=True))
                live += 1
        n = 3 * Service.SENDERS + live
        st = status_when(router, robot, lambda st: st["handled"].get(key, 0) >= n)
    assert len(st["seen_seq"]) == Service.SENDERS
    assert st["seen_seq"][f"{key}|live/x"] == live - 1  # what the stop's drain waits for is still there
