"""Live hot swap over the bus: no tick lost or doubled in lockstep, at most one tick of
gap in realtime, refused swaps and a standby that dies leave the old instance active."""
import threading
import time

import msgpack
import pytest

from robograft.launcher import Stack, StackError
from robograft.pipeline import Pipeline
from sim import scenario as scenario_mod
from tests.conftest import free_port, kill_new_standby, start_tapped, write_scenarios

pytestmark = pytest.mark.bus  # every test here starts real services


class Tap:
    """Records (tick, source, arrival) of every decision, and the poses, from outside."""

    def __init__(self, session, robot="pioneer"):
        self.decisions, self.poses, self.lock = [], {}, threading.Lock()
        self._s1 = session.declare_subscriber(f"rg/{robot}/decision", self._dec)
        self._s2 = session.declare_subscriber(f"rg/{robot}/pose", self._pose)
        self.ticks = threading.Condition()

    def _dec(self, s):
        d = msgpack.unpackb(s.payload.to_bytes())
        with self.lock:
            self.decisions.append((d["tick"], d["source"], time.monotonic()))
        with self.ticks:
            self.ticks.notify_all()

    def _pose(self, s):
        d = msgpack.unpackb(s.payload.to_bytes())
        with self.lock:
            self.poses.setdefault(d["episode"], {})[d["tick"]] = (d["x"], d["y"])

    def wait_ticks(self, n, timeout=30):
        with self.ticks:
            assert self.ticks.wait_for(lambda: len(self.decisions) >= n, timeout), "stack made no progress"


def stack(tmp, mode, episodes, scen_names=("approach-1",)):
    scen = write_scenarios(tmp / "s.json", list(scen_names))
    st = Stack("pioneer", endpoint=f"tcp/127.0.0.1:{free_port()}", rerun="off", run_dir=tmp / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": episodes, "mode": mode, "behaviour": "approach",
                       "policy": "defined"})
    return st, scen


def test_lockstep_swap_mid_episode_loses_and_doubles_no_tick(tmp_path):
    st, scen = stack(tmp_path, "lockstep", 30)
    try:
        tap = start_tapped(st, Tap)
        tap.wait_ticks(20)
        res = st.swap("controller", ["--policy", "defined"], timeout=30)
        results = st.run_episodes(timeout=300)
    finally:
        st.stop()
    sources = {src for _, src, _ in tap.decisions}
    assert sources == {"controller/controller", f"controller/{res['new']}"}, sources
    ticks = sorted(t for t, _, _ in tap.decisions)
    assert ticks == sorted(set(ticks)), "a tick was decided twice"
    last_tick_by_old = max(t for t, src, _ in tap.decisions if src == "controller/controller")
    first_by_new = min(t for t, src, _ in tap.decisions if src != "controller/controller")
    assert first_by_new == last_tick_by_old + 1 == res["from_tick"]
    # The swap landed inside an episode, not in a pause between runs.
    assert 0 < first_by_new < ticks[-1]
    # Continuity: every tick the simulator published got exactly one decision...
    pose_ticks = sorted(t for ep in tap.poses.values() for t in ep)
    assert ticks == pose_ticks
    # ...and the run is the same as without a swap, tick for tick.
    s = scenario_mod.load(scen)[0]
    pipe = Pipeline("pioneer", "defined", "approach")
    for r in results:
        local = pipe.run(s, r["index"])
        assert (local.outcome, local.ticks) == (r["outcome"], r["ticks"])
        ep = tap.poses[r["episode"]]
        assert [ep[t] for t in sorted(ep)] == [tuple(p) for p in local.path]


def test_realtime_swap_gap_is_at_most_one_tick(tmp_path):
    st, _ = stack(tmp_path, "realtime", 1, ("approach-1",))
    try:
        tap = start_tapped(st, Tap)
        tap.wait_ticks(3)
        res = st.swap("controller", ["--policy", "defined"], timeout=30)
        n = len(tap.decisions)
        tap.wait_ticks(n + 5)
    finally:
        st.stop()
    ticks = sorted({t for t, _, _ in tap.decisions})
    around = [t for t in ticks if res["from_tick"] - 5 <= t <= res["from_tick"] + 5]
    gaps = [b - a for a, b in zip(around, around[1:])]
    assert gaps and max(gaps) <= 2, (res, around)  # at most one tick missing


def test_refused_swap_and_dead_standby_leave_the_old_instance_active(tmp_path):
    st, _ = stack(tmp_path, "lockstep", 200)
    try:
        tap = start_tapped(st, Tap)
        tap.wait_ticks(5)
        with pytest.raises(StackError, match="swap refused: new controller exited") as e:
            st.swap("controller", ["--policy", str(tmp_path / "no-such-model")], timeout=30)
        assert "no-such-model" in str(e.value)
        # A standby killed before it is ready: the old instance stays.
        killer = threading.Thread(target=lambda: kill_new_standby(st, "controller-"), daemon=True)
        killer.start()
        with pytest.raises(StackError, match="swap refused"):
            st.swap("controller", ["--policy", "defined"], timeout=30)
        killer.join(10)
        n = len(tap.decisions)
        tap.wait_ticks(n + 10)  # the old one still decides
        assert st.active["controller"] == "controller"
        assert {src for _, src, _ in tap.decisions} == {"controller/controller"}
    finally:
        st.stop()


