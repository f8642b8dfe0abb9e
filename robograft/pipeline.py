"""The in-process pipeline: the same cores as the services, composed without a bus.

Tick k: the simulator renders frame k at t_k; detector -> (adapter) -> controller ->
action mapper turn it into the command of tick k; the simulator applies it for one tick.
A lockstep run over the bus does exactly this, so both give identical trajectories.

On the Nao, frame k is taken with the head at the joint angles of tick k, which the
detector adds to the observation; the gaze core turns observation k into the head target
of tick k; the simulator applies the head target and then the command, as a lockstep
simulator with `--await head_cmd` does. The adapter (services/adapter.py, thesis chapter
4) turns the Nao's observation into the Pioneer's format before the controller, as
stacks/nao.yaml does on the bus: detector -> gaze, and detector -> adapter -> controller ->
mapper. `adapter` is its spec ('geometric', the default on the Nao, 'identity', or
models/NAME); None leaves it out (the controller then reads the Nao's own observation).
`mapper` is the action mapper: 'modelled' (the default: the Pioneer's fixed conversion, the
Nao's hand-written baseline) or, on the Nao, a learned models/mapper-NAME, as the
action_mapper service's `--model`.
`settle` (a sim.episode.SettleConfig) runs every success on until the robot no longer moves,
as the thesis timed table 3.2; the result's time_s and ticks stay the success judgement's and
`settle` says when the robot came to rest and how (None without it).
`command_source` replaces adapter, controller and mapper with any callable (observation,
episode) -> API command.
`via` (a body, thesis 4.5) chains the migration through that body: the robot's observation is
mapped into the via body's (services.adapter.ViaAdapter), then `adapter` (the via body's own)
takes it into the Pioneer's; the decision goes through `mapper` (the via body's own) and then
from the via body's command to the robot's (services.action_mapper.ViaMapper).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from services.action_mapper import ChainedMapper, ViaMapper, make_mapper
from services.adapter import Adapter, ChainedAdapter, ViaAdapter
from services.controller import make_controller
from services.detector import Detector
from services.gaze import Gaze, GazeConfig, head_optics
from sim.episode import Episode, SettleConfig
from sim.bodies import SOURCE as SOURCE_BODY
from sim.bodies import load_body
from sim.robots import make_robot
from sim.scenario import Scenario


@dataclass
class EpisodeResult:
    scenario: str
    index: int
    seed: int
    outcome: str
    time_s: float
    ticks: int
    crash_with: str | None = None
    path: list = field(default_factory=list)
    steps: list = field(default_factory=list)  # (tick, obs, decision, cmd) when recorded
    heads: list = field(default_factory=list)  # (tick, joints, head_cmd) when recorded, robots with a head
    settle: dict | None = None  # how a success came to rest (Pipeline(settle=...)); None without

    def to_dict(self) -> dict:
        d = {"scenario": self.scenario, "index": self.index, "seed": self.seed, "outcome": self.outcome,
             "time_s": self.time_s, "ticks": self.ticks, "crash_with": self.crash_with}
        if self.settle is not None:
            d["settle"] = dict(self.settle)
        return d


RENDERS = ("exact", "geometric")
"""how a tick's detections are made: `exact` (the default) renders the parts of the frame that can
show each object and searches their pixels, bit-identical to the services over the bus;
`geometric` computes them from the scene's geometry (sim.geometric.geometric_blobs), several times
faster, equal within the tolerance tests/test_geometric.py states"""


class Pipeline:
    def __init__(self, robot: str = "pioneer", controller: str = "defined", behaviour: str = "combined",
                 gaze: GazeConfig | None = None,
                 command_source: Callable[[dict, Episode], dict] | None = None,
                 adapter: str | None = "default", mapper: str = "modelled", settle: SettleConfig | None = None,
                 via=None, render: str = "exact"):
        # `robot`: a declared body's name, a body file, or a Body (e.g. one given another's footprint)
        if render not in RENDERS:
            raise ValueError(f"render {render!r}: expected one of {', '.join(RENDERS)}")
        self.render = render
        body = load_body(robot)
        robot = body.name
        self.robot_kind, self.body = robot, body
        bot, cam = make_robot(body)
        self.episode = Episode(bot, cam, settle=settle)
        self.detector = Detector(body)
        self.controller = make_controller(controller, behaviour)
        via_body = load_body(via) if via is not None else None
        if via_body is not None and via_body.name in (robot, SOURCE_BODY):
            what = "the robot itself" if via_body.name == robot else "the controllers' own body"
            raise ValueError(f"a chained migration goes through a third body: the {via_body.name} is {what}")
        self.via = via_body
        self.mapper = make_mapper(via_body or body, mapper)
        if via_body is not None:
            self.mapper = ChainedMapper(self.mapper, ViaMapper(via_body, body))
        self.has_head = hasattr(bot, "joints")
        if gaze is not None and not self.has_head:
            raise ValueError(f"a gaze needs a head; a {robot} has none")
        self.gaze = Gaze(gaze or GazeConfig(**head_optics(body))) if self.has_head else None
        self.command_source = command_source
        # The controllers are the Pioneer's: every other body sees through an adapter, by
        # default the geometric one derived from the two declarations.
        if adapter == "default":
            adapter = None if robot == SOURCE_BODY else "geometric"
        if adapter is not None and robot == SOURCE_BODY:
            raise ValueError(f"an adapter maps another body's observation into the {SOURCE_BODY}'s; "
                             f"the {robot} needs none")
        if via_body is not None:
            if adapter is None:
                raise ValueError(f"a chain through the {via_body.name} needs its adapter into the {SOURCE_BODY}'s "
                                 "observation ('geometric' or models/NAME)")
            self.adapter = ChainedAdapter(ViaAdapter(body, via_body), Adapter(adapter, body=via_body))
        else:
            self.adapter = Adapter(adapter, body=body) if adapter is not None else None

    def run(self, scenario: Scenario, index: int = 0, record: bool = False, on_tick=None) -> EpisodeResult:
        ep = self.episode
        ep.reset(scenario, index)
        for core in (self.detector, self.adapter, self.controller, self.mapper, self.gaze):
            if core is not None:
                core.reset()
        steps, heads = [], []
        while ep.outcome is None:
            # Only the parts of the frame that can show an object are rendered, unless a
            # caller wants the whole picture: the same pixels there, the same observation.
            views = (ep.views if self.render == "exact" else ep.blobs)(full=on_tick is not None)
            img = views.frame
            joints = ep.robot.joints() if self.has_head else None
            obs = self.detector.step(views, ep.t, joints)
            head = self.gaze.step(obs, joints, ep.t) if self.has_head else None
            if self.command_source is not None:
                dec, cmd = None, self.command_source(obs, ep)
            else:
                dec = self.controller.step(self.adapter.step(obs) if self.adapter is not None else obs)
                cmd = self.mapper.step(dec)
            if record:
                steps.append((ep.tick, obs, dec, cmd))
                if head is not None:
                    heads.append((ep.tick, joints, head))
            if on_tick is not None:
                on_tick(ep, img, obs, dec, cmd)
            if head is not None:
                ep.robot.set_head(head["yaw"], head["pitch"])
            ep.step(cmd)
        t, tick = (ep.success_t, ep.success_tick) if ep.success_t is not None else (ep.t, ep.tick)
        return EpisodeResult(scenario.name, index, ep.seed, ep.outcome, t, tick,
                             getattr(ep, "crash_with", None) if ep.outcome == "crash" else None,
                             list(ep.path), steps, heads, ep.settle)
