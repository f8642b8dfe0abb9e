"""Every service, fed undecodable bytes and wrong-schema samples on each of its input
keys, keeps running, counts them in @status, and still serves the next valid sample."""
import contextlib
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from bus_schema import header
from services.runtime import query_status, zenoh_config


def _obs():
    o = {"x": 0.2, "y": 0.0, "size": 0.1, "time": 0.0, "visible": 1}
    return {"kind": "pioneer", "target": dict(o), "obstacle": dict(o, visible=0, time=60.0)}


def valid(topic: str) -> dict:
    h = header(0, 0.1, 1, 0, "test/t")
    if topic == "camera":
        img = np.full((24, 32, 3), 90, np.uint8)
        img[8:16, 10:20] = (40, 30, 205)
        return {**h, "width": 32, "height": 24, "encoding": "bgr8", "data": img.tobytes(), "camera_pose": [0.0] * 6}
    if topic == "obs":
        return {**h, **_obs()}
    if topic == "decision":
        return {**h, "forward": 1.0, "turn": 0.1}
    if topic == "cmd":
        return {**h, "kind": "pioneer", "v": 0.1, "w": 0.0}
    raise KeyError(topic)


def bad_samples(topic: str) -> list[bytes]:
    wrong_version = dict(valid(topic), schema=99)
    missing = valid(topic)
    missing.pop("stamp")
    other_type = valid("decision" if topic != "decision" else "obs")  # a valid sample of another key
    return [b"\xc1garbage", msgpack.packb([1, 2, 3]), msgpack.packb(wrong_version, use_bin_type=True),
            msgpack.packb(missing, use_bin_type=True), msgpack.packb(other_type, use_bin_type=True)]


@contextlib.contextmanager
def alone(service: str, robot: str, endpoint: str, extra=(), stdout=subprocess.PIPE):
    """One service as its own process against a router of the test's; yields (router, proc)
    once its liveliness token is up, and stops it with SIGTERM (then SIGKILL) at the end."""
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    proc = subprocess.Popen([sys.executable, "-m", f"services.{service}", "--robot", robot, "--instance", "x",
                             "--connect", endpoint, *extra], stdout=stdout, stderr=subprocess.STDOUT, text=True)
    got = threading.Event()
    try:
        alive = router.liveliness().declare_subscriber(  # noqa: F841 - held while the service runs
            f"rg/{robot}/@alive/{service}/x", lambda s: got.set(), history=True)
        assert got.wait(30), f"{service} did not come up"
        yield router, proc
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
        router.close()


SERVICES = [
    ("detector", ["camera"], "obs", ["--kind", "pioneer"]),
    ("controller", ["obs"], "decision", []),
    ("action_mapper", ["decision"], "cmd", ["--kind", "pioneer"]),
    ("simulator", ["cmd"], None, ["--kind", "pioneer", "--require", "nobody", "--start-timeout", "600"]),
    ("recorder", ["camera", "obs", "decision", "cmd"], None, ["--out", "{tmp}/r.mcap"]),
]


@pytest.mark.parametrize("service, inputs, output, extra", SERVICES, ids=[s[0] for s in SERVICES])
def test_service_survives_bad_input(service, inputs, output, extra, endpoint, tmp_path):
    robot = "t1"
    with alone(service, robot, endpoint, [a.format(tmp=tmp_path) for a in extra]) as (router, proc):
        outs = threading.Event()
        if output:
            sub = router.declare_subscriber(f"rg/{robot}/{output}", lambda s: outs.set())  # noqa: F841
        n_bad = 0
        for topic in inputs:
            pub = router.declare_publisher(f"rg/{robot}/{topic}")
            for b in bad_samples(topic):
                pub.put(b)
                n_bad += 1
        # Then one valid sample per input: the service must still do its job.
        for topic in inputs:
            router.put(f"rg/{robot}/{topic}", msgpack.packb(valid(topic), use_bin_type=True))
        deadline = time.monotonic() + 20
        st = None
        while time.monotonic() < deadline:
            sts = query_status(router, f"rg/{robot}/@status/{service}/x", timeout=2)
            st = sts[0] if sts else None
            if st and sum(st["rejected"].values()) >= n_bad and sum(st["received"].values()) >= n_bad + len(inputs):
                break
            time.sleep(0.05)  # polling @status; each query waits on the service
        assert st is not None, "no @status reply"
        assert proc.poll() is None, proc.stdout.read()
        for topic in inputs:
            k = f"rg/{robot}/{topic}"
            assert st["rejected"].get(k) == len(bad_samples(topic)), (k, st)
            assert st["received"].get(k) == len(bad_samples(topic)) + 1, (k, st)
        assert any("dropped sample on" in e for e in st["errors"])
        if output:
            assert outs.wait(10), f"{service} published nothing after the bad input"
    assert proc.returncode == 0, f"did not shut down cleanly on SIGTERM:\n{proc.stdout.read()[-3000:]}"


def test_a_killed_recorder_leaves_a_readable_file(endpoint, tmp_path):
    from services.recorder import read_messages
    robot, out = "t2", tmp_path / "k.mcap"
    with alone("recorder", robot, endpoint, ["--out", str(out)], stdout=subprocess.DEVNULL) as (router, proc):
        for i in range(50):
            d = dict(valid("decision"), seq=i)
            router.put(f"rg/{robot}/decision", msgpack.packb(d))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            st = query_status(router, f"rg/{robot}/@status/recorder/x", timeout=2)
            if st and st[0]["received"].get(f"rg/{robot}/decision") == 50:
                break
            time.sleep(0.05)  # polling @status
        proc.kill()  # no chance to finalise
        proc.wait(10)
    seqs = [d["seq"] for k, d, _ in read_messages(out) if k == f"rg/{robot}/decision"]
    assert seqs == list(range(50))


def test_nao_detector_pairs_an_episodes_last_frame_with_its_joints_whatever_arrives_first(endpoint):
    """The next episode's joints (a few bytes) can overtake this episode's last frame
    (a whole image): the frame must still meet its own joints and be observed."""
    robot = "t3"
    seen, cond = [], threading.Condition()

    def on_obs(s):
        d = msgpack.unpackb(s.payload.to_bytes())
        with cond:
            seen.append((d["episode"], d["tick"]))
            cond.notify_all()

    with alone("detector", robot, endpoint, ["--kind", "nao"]) as (router, proc):
        sub = router.declare_subscriber(f"rg/{robot}/obs", on_obs)  # noqa: F841
        cam = valid("camera")

        def joints(ep, tick):
            return msgpack.packb({**header(tick, 0.1 * tick, tick, ep, "sim/s"), "yaw": 0.0, "pitch": 0.0})

        def frame(ep, tick):
            return msgpack.packb({**cam, **header(tick, 0.1 * tick, tick, ep, "sim/s")}, use_bin_type=True)
        # Episode 0 ends at tick 40, episode 1 starts at tick 41; ticks count through the run.
        for b, k in ((joints(0, 39), "joints"), (frame(0, 39), "camera"),
                     (joints(0, 40), "joints"), (joints(1, 41), "joints"),   # episode 1's joints first...
                     (frame(0, 40), "camera"), (frame(1, 41), "camera")):    # ...then the last frame
            router.put(f"rg/{robot}/{k}", b)
        with cond:
            assert cond.wait_for(lambda: len(seen) >= 3, 20), seen
        assert seen == [(0, 39), (0, 40), (1, 41)]
