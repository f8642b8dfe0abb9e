"""A hostile mix thrown at a running stack (issue 12, item 2): garbage bytes, typed values out of
their bounds, valid-looking samples of ticks and episodes that are not the run's from thousands of
made-up senders, thousands of made-up keys, forged episode and run events — all the while a
lockstep run goes on. Afterwards every service is alive and still serving, the episodes are the
in-process run's, tick for tick, the recording reads back whole with the mcap library and holds
every command of the run, and the services' memory did not grow with the flood.

(A valid sample of the run's own current tick from a stranger is what `--secure` keeps out:
tests/test_access.py.)"""
from __future__ import annotations

import random
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from mcap.reader import make_reader

from bus_schema import header, status_key
from robograft.launcher import Stack
from robograft.pipeline import Pipeline
from services.recorder import MAX_CHANNELS
from services.runtime import Service, query_status, zenoh_config
from sim import scenario as scenario_mod
from tests.conftest import write_scenarios

pytestmark = pytest.mark.bus
TOPICS = ("camera", "pose", "obs", "decision", "cmd", "events")


def _rss_kb(pid: int) -> int:
    """A process's private resident memory (RssAnon, kB): what a leak grows. Not VmRSS, which
    also counts the zenoh shared-memory pools a process has mapped (16 MB each, RssShmem): a
    service maps a sender's pool the first time a large sample comes to it through one, a jump
    of 16 MB bounded by the pools, whatever the flood."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1])
    raise AssertionError(f"/proc/{pid}/status has no RssAnon line")


def _hostile(rng: random.Random, n: int) -> tuple[str, bytes]:
    """The n-th sample of the mix: (key, payload). The first KEY_BURST are all on keys nobody
    uses, so that more keys than a service counts one by one (Service.KEYS) reach the
    recorder before the run begins, however slowly the flood goes on a loaded machine."""
    topic = TOPICS[n % len(TOPICS)]
    k = f"rg/pioneer/{topic}"
    kind = 4 if n < KEY_BURST else n % 7
    src = f"stranger-{n % 3000}/x{n}"  # thousands of senders
    h = header(n, 1.0, 10 ** 6 + n, 900, src)  # a tick and episode that are not the run's
    if kind == 0:
        return k, bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64)))
    if kind == 1:  # typed, out of bounds: stamps, ticks, values
        return k, msgpack.packb({**h, "stamp": 2e10, "tick": 2 ** 60, "forward": 1e9, "turn": -1e9, "v": 99.0})
    if kind == 2:  # valid-looking, another tick and episode
        body = {"decision": {"forward": 1.0, "turn": 1.0}, "cmd": {"kind": "pioneer", "v": -0.75, "w": 2.0}}.get(topic, {})
        return k, msgpack.packb({**h, **body})
    if kind == 3:  # forged events
        ev = ("episode_end", "run_end")[n % 2]
        return "rg/pioneer/events", msgpack.packb({**h, "source": "simulator/evil", "event": ev, "text": "forged",
                                                   "data": {"episode": 0, "outcome": "crash"}})
    if kind == 4:  # keys nobody uses, thousands of them
        return f"rg/pioneer/junk{n}", msgpack.packb(h)
    if kind == 5:  # a huge map
        return k, msgpack.packb({**h, **{f"f{i}": i for i in range(2000)}})
    return k, msgpack.packb([1, 2, 3])


EPISODES = 3
KEY_BURST = 1500
CHANNEL_KB = 3.0
"""a recorder's memory per channel: 1.3-1.45 kB measured (a recorder fed 12,000 made-up keys
grew by that per key up to MAX_CHANNELS, then not at all), doubled"""


def test_a_hostile_mix_changes_nothing_in_a_running_stack(endpoint, tmp_path):
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    st = Stack("pioneer", endpoint=endpoint, rerun="off", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": EPISODES, "mode": "lockstep", "behaviour": "approach",
                       "policy": "defined"})
    stop, sent = threading.Event(), {"n": 0, "bytes": 0, "keys": 0}
    session = {}

    def flood(rng):
        s = session["s"]
        while not stop.is_set():
            k, b = _hostile(rng, sent["n"])
            s.put(k, b)
            sent["bytes"] += len(b)
            sent["keys"] += k.startswith("rg/pioneer/junk")
            sent["n"] += 1
            if sent["n"] % 200 == 0:
                stop.wait(0.01)  # a flood, not a busy loop that starves the stack on 2 cores

    def attach():
        session["s"] = zenoh.open(zenoh_config("client", connect=[endpoint]))
        # The burst of made-up keys first, taken by the recorder before the run begins: its
        # channels are then opened before the memory window, not inside it.
        rng = random.Random(7)
        while sent["n"] < KEY_BURST:
            k, b = _hostile(rng, sent["n"])
            session["s"].put(k, b, congestion_control=zenoh.CongestionControl.BLOCK)  # none dropped on the way
            sent["bytes"] += len(b)
            sent["keys"] += 1
            sent["n"] += 1
        rec = next(p.instance for p in st.procs.values() if p.name == "recorder")
        t_end, channels = time.monotonic() + 30, 0
        while channels < KEY_BURST and time.monotonic() < t_end:
            got = query_status(session["s"], status_key("pioneer", "recorder", rec), timeout=5.0)
            channels = got[0]["config"]["recording"]["channels"] if got else 0
        assert channels >= KEY_BURST, f"the recorder opened {channels} of the burst's {KEY_BURST} channels in 30 s"
        threading.Thread(target=flood, args=(rng,), daemon=True).start()

    try:
        st.start(before_simulator=attach)
        # Memory at the end of each episode, the flood going on throughout: what grew in the first
        # (imports, first frames, caches filling) must not go on growing in the later ones (two
        # of them: one short episode at peer sessions' pace can end before 500 samples come).
        snaps = []
        results = st.run_episodes(on_episode=lambda d: snaps.append(
            ({p.name: _rss_kb(p.popen.pid) for p in st.procs.values() if p.popen.poll() is None}, sent["n"],
             sent["bytes"], sent["keys"])),
            timeout=180)
        stop.set()
        status = {}
        for _ in range(5):  # a service busy draining the flood answers its @status late, not never
            status.update({s["service"]: s for s in st.status()})
            if len(status) >= 5:
                break
        alive = {p.name: p.popen.poll() is None for p in st.procs.values()}
    finally:
        stop.set()
        if "s" in session:
            session["s"].close()
        paths = st.stop()
    assert sent["n"] > 2000, f"only {sent['n']} hostile samples were sent: the test did not test"
    s = scenario_mod.load(str(scen))[0]
    local = [Pipeline("pioneer", "defined", "approach").run(s, i) for i in range(EPISODES)]
    assert [(r["outcome"], r["ticks"]) for r in results] == [(p.outcome, p.ticks) for p in local]
    assert all(alive.values()), alive
    assert set(status) >= {"detector", "controller", "action_mapper", "simulator", "recorder"}, sorted(status)
    for svc in ("detector", "controller", "action_mapper", "simulator", "recorder"):
        assert not status[svc].get("fatal"), status[svc]
        done = status[svc].get("config", {}).get("recording", {}).get("records", 0) if svc == "recorder" \
            else status[svc]["processed"]
        assert done > 0, status[svc]
    # What a flood of senders and keys could grow, bounded where it is kept: the last seq per
    # (key, sender), the per-key counters, the recorder's channels.
    for svc in ("detector", "controller", "action_mapper", "simulator", "recorder"):
        st_ = status[svc]
        assert len(st_["seen_seq"]) <= Service.SENDERS, (svc, len(st_["seen_seq"]))
        for counter in ("received", "handled", "rejected", "published", "suppressed"):
            assert len(st_[counter]) <= Service.KEYS + 1, (svc, counter, len(st_[counter]))
    assert sent["keys"] > Service.KEYS + 100, f"{sent['keys']} made-up keys were sent: the key bound did not check"
    rec = status["recorder"]["config"]["recording"]
    assert 0 < rec["channels"] <= MAX_CHANNELS, rec["channels"]
    (rss0, n0, b0, k0), (rss1, n1, b1, k1) = snaps[0], snaps[-1]
    assert len(snaps) == EPISODES
    assert n1 - n0 > 500, "the flood stopped after the first episode: the memory check did not check"
    # A leak that kept an eighth of each sample would grow by an eighth of the flood: the bound is
    # below that (RssAnon, kB; the flood's bytes over the same episodes). The recorder's one
    # allowance is what it keeps per key by design, a channel (bounded above by MAX_CHANNELS):
    # CHANNEL_KB for each made-up key sent in the window (at most one channel each).
    flood_kb = (b1 - b0) / 1024
    grown = {k: rss1[k] - rss0[k] for k in rss1 if k in rss0}
    allowed = {k: flood_kb / 8 + (CHANNEL_KB * (k1 - k0) if k == "recorder" else 0) for k in grown}
    assert all(grown[k] < allowed[k] for k in grown), \
        f"private memory (RssAnon) grew after the first episode by {grown} kB, more than {allowed} kB " \
        f"(the flood was {flood_kb:.0f} kB, {k1 - k0} new keys)"
    cmds: dict[int, set] = {}
    with open(paths["mcap"], "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():  # the whole file reads back
            if ch.topic == "rg/pioneer/cmd":  # a recording holds what was sent, garbage too
                try:
                    d = msgpack.unpackb(m.data)
                except (ValueError, msgpack.exceptions.ExtraData):
                    continue
                if isinstance(d, dict) and d.get("source", "").startswith("action_mapper/"):
                    cmds.setdefault(d["episode"], set()).add(d["tick"])
    for i, p in enumerate(local):  # ticks count on over the run: each episode's, without a gap
        t = cmds.get(i, set())
        assert len(t) >= p.ticks and t == set(range(min(t), max(t) + 1)), f"episode {i}: a command is missing"
