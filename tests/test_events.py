"""Events are believed only from their owner: the launcher takes episode events (episode_start,
episode_end, run_end, cmd_timeout) only from the run's active simulator instance and only with
the data a simulator sends; anything else is counted and ignored, and nothing raises. On a
running stack, forged events change neither the results nor the end of the run."""
from __future__ import annotations

import threading
import time

import msgpack
import pytest
import zenoh

from bus_schema import header
from robograft.launcher import EVENT_QUEUE, Stack, event_data_problem
from robograft.pipeline import Pipeline
from services.runtime import zenoh_config
from sim import scenario as scenario_mod
from tests.conftest import write_scenarios

SIM = "simulator/simulator"
KEY = "rg/pioneer/events"


def event(name: str, source: str = SIM, seq: int = 0, **data) -> bytes:
    d = header(seq, 1.0, 10, 0, source)
    d.update({"event": name, "text": f"{name} from {source}", "data": data})
    return msgpack.packb(d, use_bin_type=True)


def episode_end(episode: int, outcome: str = "success", **over) -> dict:
    d = {"scenario": "approach-5", "index": episode, "seed": 7 + episode, "episode": episode, "outcome": outcome,
         "time_s": 4.2, "ticks": 42}
    d.update(over)
    return d


class _Sample:
    """What zenoh hands a subscriber: enough of it for the launcher's handler."""

    class _Payload:
        def __init__(self, b):
            self.b = b

        def to_bytes(self):
            return self.b

    def __init__(self, b: bytes, key: str = KEY):
        self.key_expr, self.payload = key, self._Payload(b)


@pytest.fixture
def stack():
    st = Stack("pioneer", quiet=True)
    st.active = {"simulator": "simulator", "recorder": "recorder"}  # as start() leaves it
    return st


def test_episode_events_count_only_from_the_runs_simulator(stack):
    feed = [
        event("episode_start", episode=0, scenario="approach-5", index=0, seed=7),
        event("episode_end", "simulator/evil", **episode_end(0, "crash")),   # another simulator
        event("episode_end", "simulator/simulator-2"),                       # the real name, wrong instance, no data
        event("run_end", "detector/detector", episodes=0),                   # a service that is no simulator
        event("run_end", "nobody", episodes=0),
        b"\xc1 not msgpack",
        msgpack.packb([1, 2, 3]),
        event("episode_end", **episode_end(0)),                              # the real one
        event("episode_end", **episode_end(0, "crash")),                     # replayed: episode 0 is over
        event("episode_end"),                                                # the real source, empty data
        event("episode_end", **episode_end(1, "win")),
        event("episode_end", **episode_end(1, ticks=-1)),
        event("episode_end", **episode_end(1, time_s=float("nan"))),
        event("episode_end", **episode_end(1, index=True)),
        event("episode_end", **{k: v for k, v in episode_end(1).items() if k != "scenario"}),
        event("episode_end", **episode_end(1, crash_with=3)),
        event("run_end", episodes="all"),
        event("episode_end", **episode_end(1, "timeout")),                   # the real one
        event("run_end", "simulator/evil", episodes=5),
        event("run_end", episodes=2),                                        # the real end
    ]
    for b in feed:
        stack._on_event(_Sample(b))  # nothing raises
    results = stack.run_episodes(timeout=5)
    assert [(r["episode"], r["outcome"]) for r in results] == [(0, "success"), (1, "timeout")]
    rej = dict(stack.rejected_events)
    # A NaN inside the data is refused by the launcher's check or already by the schema's.
    assert rej.pop("undecodable") + rej.pop("bad data") == 2 + 8
    assert rej == {"not from the simulator": 5, "replayed": 1}
    assert any("'simulator/simulator-2'" in e for e in stack.event_errors)


@pytest.mark.parametrize("feed, expect, says", [
    ([episode_end(0), episode_end(2)], None, "run_end counts 3 episode.s., 2 episode_end"),  # episode 1 lost
    ([episode_end(0), episode_end(1), episode_end(2)], 4, "4 were asked for"),
    ([], None, "run_end counts 3 episode.s., 0 episode_end"),
], ids=["one-lost", "fewer-than-asked", "none-came"])
def test_a_run_missing_episodes_is_an_error_not_a_shorter_list(stack, feed, expect, says):
    """A comparison of the bus run with another (zip over both) would end at the shorter: the
    launcher refuses a run whose episode_end events are fewer than run_end counts or than asked."""
    from robograft.launcher import StackError
    for d in feed:
        stack._on_event(_Sample(event("episode_end", **d)))
    stack._on_event(_Sample(event("run_end", episodes=3)))
    with pytest.raises(StackError, match=says):
        stack.run_episodes(timeout=5, expect=expect)


def test_a_whole_run_is_returned_whole(stack):
    for i in range(3):
        stack._on_event(_Sample(event("episode_end", **episode_end(i))))
    stack._on_event(_Sample(event("run_end", episodes=3)))
    assert [r["episode"] for r in stack.run_episodes(timeout=5, expect=3)] == [0, 1, 2]


def test_event_data_is_checked_field_by_field():
    assert event_data_problem("episode_end", episode_end(0)) is None
    assert event_data_problem("episode_end", {}) == "data has no 'scenario'"
    assert event_data_problem("episode_end", []) == "data is list, not a map"
    assert event_data_problem("episode_end", episode_end(0, "win")) == \
        "data 'outcome' = 'win', expected one of success, crash, lost, timeout"
    assert event_data_problem("episode_end", episode_end(0, ticks=1.5)) == "data 'ticks' = '1.5', expected int >= 0"
    assert event_data_problem("run_end", {"episodes": 3}) is None
    assert event_data_problem("fault", {}) is None  # not a simulator event: no shape asked


def test_events_from_strangers_and_floods_stay_bounded(stack):
    for i in range(3 * EVENT_QUEUE):
        stack._on_event(_Sample(event("fault", f"forger/{i}", seq=i)))
    assert stack.events.qsize() == 0  # not one of them believed
    assert stack.rejected_events["stranger"] == 3 * EVENT_QUEUE
    stack._on_event(_Sample(event("fault", "recorder/recorder")))  # not in procs: a stranger all the same
    assert stack.events.qsize() == 0
    # Even the real simulator cannot grow the queue past its bound while nobody reads it.
    for i in range(EVENT_QUEUE + 10):
        stack._on_event(_Sample(event("cmd_timeout", seq=i, tick=i)))
    assert stack.events.qsize() == EVENT_QUEUE
    assert stack.rejected_events["queue full"] == 10
    assert len(stack.event_errors) == 20


@pytest.mark.bus
def test_forged_events_on_a_running_stack_change_nothing(endpoint, tmp_path):
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    st = Stack("pioneer", endpoint=endpoint, rerun="off", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 2, "mode": "lockstep", "behaviour": "approach",
                       "policy": "defined"})
    forgers = []  # a client of the stack's router, opened once the router is up
    sent = {"n": 0}
    lock = threading.Lock()

    def forge(episode: int) -> None:
        with lock:
            if not forgers:
                forgers.append(zenoh.open(zenoh_config("client", connect=[endpoint])))
            forger = forgers[0]
            for b in (event("episode_end", "simulator/evil", seq=sent["n"], **episode_end(episode, "crash")),
                      event("run_end", "simulator/evil", seq=sent["n"] + 1, episodes=0),
                      event("episode_end", "simulator/simulator-2", seq=sent["n"] + 2),  # empty data
                      event("run_end", "controller/controller-1", seq=sent["n"] + 3, episodes=0)):
                forger.put(KEY, b, congestion_control=zenoh.CongestionControl.BLOCK)
            sent["n"] += 4

    try:
        st.start(before_simulator=lambda: forge(0))
        results = st.run_episodes(on_episode=lambda d: forge(d["episode"] + 1), timeout=120)
        t_end = time.monotonic() + 10
        while sum(st.rejected_events.values()) < sent["n"] and time.monotonic() < t_end:
            time.sleep(0.02)  # the last forgeries may still be on their way
    finally:
        for f in forgers:
            f.close()
        st.stop()
    s = scenario_mod.load(scen)[0]
    local = [Pipeline("pioneer", "defined", "approach").run(s, i) for i in range(2)]
    assert [(r["episode"], r["outcome"], r["ticks"]) for r in results] == \
        [(i, p.outcome, p.ticks) for i, p in enumerate(local)]
    assert sent["n"] == 12
    assert st.rejected_events["not from the simulator"] == sent["n"]


def test_an_episode_end_lost_on_the_way_is_taken_from_the_simulators_status(stack, monkeypatch):
    """Issue 27: an episode_end published while the router was out of reach (restarting, a link
    cut) never comes; the simulator's @status keeps every episode's data, and the launcher takes
    the missing one from there at run_end. Data that is no episode_end is not taken."""
    import robograft.launcher as launcher
    asked = []

    def status(session, pattern, timeout=2.0):
        asked.append(pattern)
        return [{"config": {"results": [episode_end(0), episode_end(1, "timeout"), {"episode": 2, "outcome": "win"}]}}]
    monkeypatch.setattr(launcher, "query_status", status)
    stack.session = object()
    for d in (episode_end(0), episode_end(2)):
        stack._on_event(_Sample(event("episode_end", **d)))
    stack._on_event(_Sample(event("run_end", episodes=3)))
    seen = []
    results = stack.run_episodes(timeout=5, on_episode=seen.append)
    assert [(r["episode"], r["outcome"]) for r in results] == [(0, "success"), (1, "timeout"), (2, "success")]
    assert [r["episode"] for r in seen] == [0, 2, 1]  # the found one said when it was found
    assert asked == ["rg/pioneer/@status/simulator/simulator"]
