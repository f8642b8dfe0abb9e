"""Live hot swap over the bus, one set of tests for every swappable service: the controller
on the Pioneer, the input adapter and the action mapper on the Nao. In lockstep a swap
mid-episode loses and doubles no tick and the run stays the in-process one, tick for tick;
in realtime the gap is at most one tick; a refused swap (a model that does not fit) and a
standby that dies before it is ready leave the old instance active."""
from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

import msgpack
import pytest

from robograft.launcher import Stack, StackError, load_stack
from robograft.pipeline import Pipeline
from sim import scenario as scenario_mod
from tests.conftest import free_port, kill_new_standby, start_tapped

pytestmark = pytest.mark.bus  # every test here starts real services


@dataclass(frozen=True)
class Case:
    stack: str
    service: str
    output: str
    """the key the service publishes: what the tap follows"""
    scenario: str
    behaviour: str
    """the controller's; in lockstep (the Nao through the identity adapter) every episode then
    runs to its timeout, long enough for a swap asked for at its start to land inside it"""
    default: str
    """what the stack runs unless told otherwise"""
    lockstep: str
    """swapped in for itself mid-episode: the run must stay the in-process one"""
    realtime: str
    """swapped to in realtime, through the launcher's rg/<robot>/@ctl/swap (`robograft swap`)"""
    wrong: str
    """refused: a swap to it leaves the old instance active"""
    wrong_says: str
    """what the refusal must name"""

    def __str__(self) -> str:
        return f"{self.stack}-{self.service}"


CASES = [
    Case("pioneer", "controller", "decision", "approach-1", "avoid", "defined", "defined", "defined",
         "{tmp}/no-such-model", "no-such-model"),
    Case("nao", "adapter", "obs_as/pioneer", "approach-5", "approach", "geometric", "identity", "{adapter}",
         "{wrong_adapter}", "target.colour"),
    Case("nao", "action_mapper", "cmd", "approach-5", "approach", "modelled", "{mapper}", "{mapper}",
         "{wrong_mapper}", "decision.speed"),
]
# How a stack is told which model a service runs: the controller and the mapper through the
# stack file's {policy} / {mapper}, the adapter through its extra arguments (as the CLI does).
ROLE = {"controller": "policy", "adapter": "adapter", "action_mapper": "mapper"}


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A trained action mapper, a full adapter model (random weights: a swap does not depend on
    them) and a model of each that does not fit."""
    from learning.policy import save_policy
    from services.action_mapper import NAO_API
    from services.adapter import adapter_input_fields, adapter_output_fields
    from tests.test_mapper_service import ffnn, train_mapper
    d = tmp_path_factory.mktemp("models")
    objs = ("target", "obstacle")
    save_policy(ffnn([f for o in objs for f in adapter_input_fields(o)],
                     [f for o in objs for f in adapter_output_fields(o)], hidden=8), d / "adapter-random")
    save_policy(ffnn(["target.x", "target.colour"], adapter_output_fields("target")), d / "wrong-adapter")
    save_policy(ffnn(["decision.forward", "decision.speed"], NAO_API), d / "wrong-mapper")
    return {"tmp": str(d), "mapper": str(train_mapper(d / "mapper-test")), "adapter": str(d / "adapter-random"),
            "wrong_adapter": str(d / "wrong-adapter"), "wrong_mapper": str(d / "wrong-mapper")}


def model_arg(case: Case) -> str:
    return next(s for s in load_stack(case.stack)["services"] if s["name"] == case.service)["model_arg"]


class Tap:
    """(episode, tick, source, arrival) of every output of the swapped service and of every
    decision, and the poses, from outside."""

    def __init__(self, session, robot: str, output: str):
        self.outputs, self.poses = [], {}
        self.cond = threading.Condition()
        self._subs = [session.declare_subscriber(f"rg/{robot}/{output}", lambda s: self._add(self.outputs, s)),
                      session.declare_subscriber(f"rg/{robot}/pose", self._pose)]
        if output == "decision":
            self.decisions = self.outputs
        else:
            self.decisions = []
            self._subs.append(session.declare_subscriber(f"rg/{robot}/decision",
                                                         lambda s: self._add(self.decisions, s)))

    def _add(self, where, s):
        d = msgpack.unpackb(s.payload.to_bytes())
        with self.cond:
            where.append((d["episode"], d["tick"], d["source"], time.monotonic()))
            self.cond.notify_all()

    def _pose(self, s):
        d = msgpack.unpackb(s.payload.to_bytes())
        with self.cond:
            self.poses.setdefault(d["episode"], {})[d["tick"]] = (d["x"], d["y"])
            self.cond.notify_all()

    def wait(self, n, timeout=60):
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.outputs) >= n, timeout), "the stack made no progress"

    def settle(self, frames: int, timeout=20):
        """Until all `frames` published frames are here, each with its output and its decision
        (the last frame's are still in flight when run_end arrives)."""
        def done():
            return sum(len(ep) for ep in self.poses.values()) >= frames and \
                len(self.outputs) >= frames and len(self.decisions) >= frames
        with self.cond:
            ok = self.cond.wait_for(done, timeout)
            seen = {(e, t) for e, t, *_ in self.outputs}
            missing = sorted((e, t) for e, ep in self.poses.items() for t in ep if (e, t) not in seen)
            assert ok, (f"{frames} frames published; here: {sum(len(ep) for ep in self.poses.values())} poses, "
                        f"{len(self.outputs)} outputs, {len(self.decisions)} decisions; no output: {missing[:5]}")


def tapped(st: Stack, case: Case) -> Tap:
    return start_tapped(st, lambda session: Tap(session, st.robot, case.output))


def _stack(tmp, case: Case, mode: str, episodes: int, timeout_s: float, policy="defined", adapter="geometric",
           mapper="modelled"):
    s = next(x for x in scenario_mod.load("approach") if x.name == case.scenario).to_dict()
    s["timeout_s"] = timeout_s
    scen = tmp / "s.json"
    scen.write_text(json.dumps({"scenarios": [s]}))
    st = Stack(case.stack, endpoint=f"tcp/127.0.0.1:{free_port()}", rerun="off", run_dir=tmp / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": episodes, "mode": mode, "behaviour": case.behaviour,
                       "policy": policy, "mapper": mapper},
               extra_args={"adapter": ["--model", adapter]} if case.stack == "nao" else {})
    return st, scen


def _swap_over_the_bus(st: Stack, service: str, model: str, timeout: float = 30.0) -> dict:
    """A swap asked for as `robograft swap SERVICE --model M` asks for it."""
    import zenoh

    from services.runtime import zenoh_config
    req = {"service": service, "model": model, "args": [], "timeout": timeout}
    with zenoh.open(zenoh_config("client", connect=[st.endpoint])) as s:
        replies = list(s.get(f"rg/{st.robot}/@ctl/swap", payload=msgpack.packb(req), timeout=timeout + 10))
    res = msgpack.unpackb(replies[0].ok.payload.to_bytes(), raw=False)
    assert res["ok"], res
    return res


@pytest.mark.parametrize("case", CASES, ids=str)
def test_lockstep_swap_mid_episode_loses_and_doubles_no_tick(case, models, tmp_path):
    model = case.lockstep.format(**models)
    # The Nao through the identity adapter stops short and every episode runs to its 30 s
    # timeout (300 ticks, ~1.5 s of lockstep on a quiet machine), as the Pioneer does with the
    # avoid behaviour alone on an approach scenario: a swap asked for at the start of the first
    # lands inside one of the two even when a new process takes seconds to come up (a fresh
    # clone compiles every import; a loaded machine slows the process start and the ticks alike).
    cores = {"adapter": "identity"} if case.stack == "nao" else {}
    cores[ROLE[case.service]] = model
    st, scen = _stack(tmp_path, case, "lockstep", 2, 30.0, **cores)
    try:
        tap = tapped(st, case)
        tap.wait(3)
        res = st.swap(case.service, [model_arg(case), model], timeout=30)
        results = st.run_episodes(timeout=120)
        # The run is over: the stack drains, the instance swapped in late included.
        drained = st.drain(timeout=20)
        tap.settle(frames=sum(r["ticks"] + 1 for r in results))  # ticks 0..ticks of each episode
    finally:
        st.stop()
    assert drained, st.drain_report
    old, new = f"{case.service}/{case.service}", f"{case.service}/{res['new']}"
    assert {src for *_, src, _ in tap.outputs} == {old, new}
    ticks = [t for _, t, _, _ in tap.outputs]
    assert len(ticks) == len(set(ticks)), f"a tick was served twice by the {case.service}"
    last_old = max(t for _, t, src, _ in tap.outputs if src == old)
    first_new = min(t for _, t, src, _ in tap.outputs if src == new)
    assert first_new == last_old + 1 == res["from_tick"]
    # The swap landed inside an episode, not in a pause between two.
    assert 0 < first_new < max(ticks)
    ep_new = next(e for e, t, _, _ in tap.outputs if t == first_new)
    ep_ticks = [t for e, t, _, _ in tap.outputs if e == ep_new]
    assert min(ep_ticks) < first_new < max(ep_ticks)
    # Every frame the simulator published got exactly one output and one decision...
    pose_ticks = sorted(t for ep in tap.poses.values() for t in ep)
    assert sorted(ticks) == pose_ticks
    assert sorted(t for _, t, _, _ in tap.decisions) == pose_ticks
    # ...and the run is the in-process one, tick for tick: the swap changed nothing.
    s = scenario_mod.load(scen)[0]
    pipe = Pipeline(case.stack, cores.get("policy", "defined"), case.behaviour,
                    adapter=cores.get("adapter", "default"), mapper=cores.get("mapper", "modelled"))
    for r in results:
        local = pipe.run(s, r["index"])
        assert (r["outcome"], r["ticks"]) == (local.outcome, local.ticks)
        ep = tap.poses[r["episode"]]
        assert [ep[t] for t in sorted(ep)] == [tuple(p) for p in local.path]


@pytest.mark.parametrize("case", CASES, ids=str)
def test_realtime_swap_gap_is_at_most_one_tick(case, models, tmp_path):
    model = case.realtime.format(**models)
    st, _ = _stack(tmp_path, case, "realtime", 3, 40.0)
    try:
        tap = tapped(st, case)
        tap.wait(3)
        res = _swap_over_the_bus(st, case.service, model)
        n = len(tap.outputs)
        tap.wait(n + 5)
        status = {s["instance"]: s for s in st.status() if s.get("service") == case.service}
    finally:
        st.stop()
    # @status names a learned model; a defined controller has none.
    assert status[res["new"]]["model"] == (None if model == "defined" else model) and status[res["new"]]["active"]
    ticks = sorted({t for _, t, _, _ in tap.outputs})
    around = [t for t in ticks if res["from_tick"] - 5 <= t <= res["from_tick"] + 5]
    gaps = [b - a for a, b in zip(around, around[1:])]
    assert gaps and max(gaps) <= 2, (res, around)  # at most one tick missing
    assert any(src == f"{case.service}/{res['new']}" for *_, src, _ in tap.outputs)


@pytest.mark.parametrize("case", CASES, ids=str)
def test_refused_swap_and_dead_standby_leave_the_old_instance_active(case, models, tmp_path):
    st, _ = _stack(tmp_path, case, "lockstep", 30, 60.0)
    arg = model_arg(case)
    try:
        tap = tapped(st, case)
        tap.wait(5)
        with pytest.raises(StackError, match=f"swap refused: new {case.service} exited") as e:
            st.swap(case.service, [arg, case.wrong.format(**models)], timeout=30)
        assert case.wrong_says in str(e.value)
        # A standby killed before it is ready: the old instance stays.
        killer = threading.Thread(target=kill_new_standby, args=(st, f"{case.service}-"), daemon=True)
        killer.start()
        with pytest.raises(StackError, match="swap refused"):
            st.swap(case.service, [arg, case.default], timeout=30)
        killer.join(10)
        n = len(tap.outputs)
        tap.wait(n + 10)  # the old instance still serves
        assert st.active[case.service] == case.service
        assert {src for *_, src, _ in tap.outputs} == {f"{case.service}/{case.service}"}
    finally:
        st.stop()
