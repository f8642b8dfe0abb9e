"""Simulator service: the raw-data and action layers — renders the camera, applies commands.

Modes (DESIGN.md, "Time and modes"):
  lockstep  publish tick k (camera, pose) and wait for the command of tick k; a missing
            command is asked for again (the frame re-sent) and, after the retries, reported
            as a `cmd_timeout` event and the robot stopped — never silent; while a service
            of `--require` is down (no liveliness token: dead, or killed as hung, and being
            restarted by the launcher) the tick is held, the frame re-sent once it is back,
            so a restart costs no tick (`hold` / `resume` events);
  realtime  step at a fixed rate with the latest command; a command older than its
            deadline stops the robot, and so does a service of `--require` being down.
Runs `--episodes` seeded episodes of every scenario of `--scenarios`, publishing
episode_start / episode_end (with the outcome, and the episode's cmd_timeouts and holds) /
run_end on rg/<robot>/events.

A Nao also publishes its head angles on rg/<robot>/joints just before each camera frame
(same tick, episode and stamp: the angles the frame was taken at) and takes head targets
on rg/<robot>/head_cmd. With a gaze service in the stack, lockstep stays deterministic
only if the head target of tick k is applied at tick k: `--await head_cmd` makes the
simulator wait for both the command and the head command of tick k and apply both before
stepping. Without it a head command is applied at the first step after it arrives.

Each frame carries its views' rectangles (bus_schema Image.views: where the detector looks).
With `--world` the simulator also publishes, just before each frame, the tick's world state on
rg/<robot>/world (camera pose, target and obstacle, the frame's noise draw, head angles): all a
detector with `--source world` needs to render the body's views itself.
"""
from __future__ import annotations

import argparse
import threading
import time

from services import rerun_view
from services.rerun_view import event_level
from sim import scenario as scenario_mod
from sim.episode import Episode
from sim.robots import make_robot


class SimulatorCore:
    """Pure core: scenarios x episodes, one tick at a time. No bus."""

    def __init__(self, kind: str, scenarios: list, episodes: int = 1):
        from sim.bodies import load_body
        body = load_body(kind)
        bot, cam = make_robot(body)
        self.kind = kind
        self.cmd_format = body.cmd_format  # the command sample a body of this declaration takes
        self.episode = Episode(bot, cam)
        self.plan = [(s, i) for s in scenarios for i in range(episodes)]
        self.k = -1  # index into plan = the header's episode number
        self.run_tick = 0  # global tick across the run (Rerun timeline)
        self.run_t0 = 0.0  # sim time at the start of the current episode

    @property
    def dt(self) -> float:
        return self.episode.cfg.dt

    def next_episode(self) -> bool:
        if self.k >= 0:
            self.run_t0 = round(self.run_t0 + self.episode.t + self.dt, 9)
            self.run_tick += 1
        self.k += 1
        if self.k >= len(self.plan):
            return False
        s, i = self.plan[self.k]
        self.episode.reset(s, i)
        return True

    @property
    def stamp(self) -> float:
        return round(self.run_t0 + self.episode.t, 9)

    def frame(self):
        """The whole frame (for the bus: recording, viewers) and its views, which the detector
        searches (the same ones an in-process run renders alone), the camera and body poses."""
        ep = self.episode
        views = ep.views(full=True)
        return views.frame, views.rois(), views.noise, ep.robot.camera_pose(), ep.robot.pose()

    def world_frame(self):
        """This tick in --world mode: its world sample now (the frame's noise drawn, in the
        generator's order), and a function that renders the whole frame and its views' rectangles
        later (from a snapshot: it may run while the episode goes on), the camera and body poses."""
        from sim.world import DETECTED
        ep = self.episode
        cam, cam_pose = ep.camera, ep.robot.camera_pose()
        noise = cam.draw_noise()
        bg, objs = ep.world.background, ep.world.objects

        def render():
            v = cam.views(cam_pose, bg, objs, DETECTED, noise if noise is not None else False, full=True)
            return v.frame, v.rois()
        return self.world_state(noise, cam_pose, self.joints()), render, cam_pose, ep.robot.pose()

    def world_state(self, noise, cam_pose, joints) -> dict:
        """The `world` sample of this tick: what the frame is rendered from (bus_schema.WorldState)."""
        w = self.episode.world
        d = {"camera_pose": [float(a) for a in cam_pose], "target": [float(a) for a in w.target_pose]}
        if w.obstacle_pos is not None:
            d["obstacle"] = [float(a) for a in w.obstacle_pos]
        if noise is not None:
            d["noise"] = {"bank": int(noise[0]), "jitter": float(noise[1])}
        if joints is not None:
            d["joints"] = {"yaw": float(joints["yaw"]), "pitch": float(joints["pitch"])}
        return d

    def step(self, cmd: dict) -> dict:
        applied = self.episode.step(cmd)
        self.run_tick += 1
        return applied

    def joints(self) -> dict | None:
        """Head angles of a robot with a head, None for one without."""
        robot = self.episode.robot
        return robot.joints() if hasattr(robot, "joints") else None

    def apply_head(self, head_cmd: dict) -> dict:
        return self.episode.robot.set_head(head_cmd["yaw"], head_cmd["pitch"])


STOPPED = {"v": 0.0, "w": 0.0, "forward": 0.0, "strafe": 0.0, "turn": 0.0}
RESULTS_KEPT = 10000  # episode_end data the simulator's @status keeps for the launcher
"""The command of a robot told to stand still (either kind reads its own fields)."""


class FrameThread:
    """--world: renders and publishes the whole frames (for the recording and the viewers) on a
    thread of their own, in tick order. The tick only offers a frame: when `depth` frames wait
    already, the new one is dropped and counted (`frames_dropped`), never waited for."""

    def __init__(self, pub, counters: dict, svc=None, depth: int = 8):
        import queue
        self.pub, self.counters, self.svc, self.q = pub, counters, svc, queue.Queue(depth)
        self.thread = threading.Thread(target=self._run, name="frames", daemon=True)
        self.thread.start()

    def offer(self, job) -> None:
        import queue
        try:
            self.q.put_nowait(job)
        except queue.Full:
            self.counters["frames_dropped"] += 1

    def _run(self) -> None:
        while True:
            job = self.q.get()
            if job is None:
                return
            render, cam_pose, t, k, ep = job
            img, rois = render()
            h, w = img.shape[:2]
            self.pub.put({"width": w, "height": h, "encoding": "bgr8", "data": img.data,
                          "camera_pose": [float(a) for a in cam_pose],
                          "views": {o: dict(zip("xywh", r)) for o, r in rois.items() if r is not None}}, t, k, ep)
            rr = self.svc.rerun if self.svc is not None else None
            if rr is not None and rr.on and rr.camera:  # what the detector logs in the frame layout
                from services.detector import RERUN_JPEG_QUALITY
                rr.time(k, t, ep)  # Rerun's time is the calling thread's
                rr.log(f"{self.svc.robot}/camera",
                       rr.rr.Image(img, color_model="BGR").compress(jpeg_quality=RERUN_JPEG_QUALITY))

    def close(self, timeout: float = 5.0) -> None:
        """The frames offered so far published (within `timeout`), then the thread ends."""
        try:
            self.q.put(None, timeout=timeout)
        except Exception:  # noqa: BLE001 - a full queue that does not drain: the thread is a daemon
            return
        self.thread.join(timeout)


class SimulatorService:
    """The simulator on the bus: the core's ticks published, commands taken, the two modes'
    loops (`run_lockstep`, `run_realtime`), holds while a required service is down, and the
    run's events. `main` declares it; `body` is what the shell runs."""

    def __init__(self, svc, core: SimulatorCore, args, awaited: set):
        from services.health import Presence
        self.svc, self.core, self.args, self.awaited = svc, core, args, awaited
        self.has_head = core.joints() is not None
        self.pub_cam, self.pub_pose, self.pub_ev = svc.publisher("camera"), svc.publisher("pose"), svc.publisher("events")
        self.pub_joints = svc.publisher("joints") if self.has_head else None
        self.pub_world = svc.publisher("world") if args.world else None
        self.cond = threading.Condition()
        self.latest = {"cmd": None, "wall": 0.0, "head_cmd": None}
        self.counters = {"cmd_timeouts": 0, "stale_stops": 0, "holds": 0, "held_ticks": 0, "frames_dropped": 0}
        self.per_episode = {"cmd_timeouts": 0, "holds": 0}  # reset at each episode_start, sent in its episode_end
        self.rendered = {"tick": None}
        self.frames = FrameThread(self.pub_cam, self.counters, svc) if args.world else None
        if self.frames is not None:
            svc.on_stop.append(self.frames.close)
        svc.config["await"] = sorted(awaited)
        svc.config["counters"] = self.counters
        # Every episode_end's data, also in @status: an event published while the router was
        # unreachable (restarting, a link cut) is lost on the way, and the launcher finds the
        # episode here at run_end instead (issue 27). The last RESULTS_KEPT of a long run.
        self.results = svc.config["results"] = []  # a list: @status is msgpack
        self.presence = Presence(svc.session, svc.robot, args.require.split(","), on_change=self.wake)
        svc.on_stop.append(self.stop_robot)
        svc.subscribe("cmd", self.on_cmd)
        if self.has_head:
            svc.subscribe("head_cmd", self.on_head_cmd)

    # ---- inputs ------------------------------------------------------------------------
    def on_cmd(self, d):
        with self.cond:
            if d["kind"] != self.core.cmd_format:
                raise ValueError(f"command for robot kind {d['kind']!r}, this simulator drives a {self.core.kind} "
                                 f"(it takes {self.core.cmd_format!r} commands)")
            self.latest["cmd"], self.latest["wall"] = d, time.monotonic()
            self.cond.notify_all()

    def on_head_cmd(self, d):
        with self.cond:
            self.latest["head_cmd"] = d
            self.cond.notify_all()

    def wake(self):
        with self.cond:
            self.cond.notify_all()

    def apply_head(self, tick: int | None = None, episode: int | None = None):
        """Apply the latest head command (of this tick, when one is given) before stepping."""
        with self.cond:
            h = self.latest["head_cmd"]
        if h is None or h["episode"] != self.core.k or (tick is not None and (h["tick"], h["episode"]) != (tick, episode)):
            return
        self.core.apply_head(h)

    def stop_robot(self):
        self.core.episode.robot.stop()

    # ---- outputs -----------------------------------------------------------------------
    def event(self, name: str, text: str, **data):
        core, rr = self.core, self.svc.rerun
        self.pub_ev.put({"event": name, "text": text, "data": data}, core.stamp, core.run_tick, max(core.k, 0))
        rr.time(core.run_tick, core.stamp, max(core.k, 0))
        rr.text(f"{self.svc.robot}/events", text, event_level(name, data))

    def publish_frame(self):
        # One render per tick: a lockstep retry re-sends the same frame. Rendering draws the
        # camera noise from the episode's generator, so a second render would change every
        # later frame, and a run over the bus would part from the same run in-process
        # whenever a command is late (a busy machine, a viewer warming up).
        core, rendered = self.core, self.rendered
        key = (core.k, core.run_tick)
        if rendered["tick"] != key:
            rendered["tick"], rendered["queued"] = key, False
            rendered["frame"] = core.world_frame() if self.frames is not None else core.frame()
        if self.frames is not None:
            return self.publish_world(rendered)
        img, rois, noise, cam_pose, pose = rendered["frame"]
        h, w = img.shape[:2]
        t, k, ep = core.stamp, core.run_tick, core.k
        joints = core.joints()
        if self.has_head:
            self.pub_joints.put({"yaw": float(joints["yaw"]), "pitch": float(joints["pitch"])}, t, k, ep)
        if self.pub_world is not None:
            self.pub_world.put(core.world_state(noise, cam_pose, joints), t, k, ep)
        # The pixels go to the encoder as a view of the rendered array: no copy before the
        # one into the sample (a render is a new array, and a retry re-sends this same one).
        data = img.data if img.flags.c_contiguous else img.tobytes()
        self.pub_cam.put({"width": w, "height": h, "encoding": "bgr8", "data": data,
                          "camera_pose": [float(a) for a in cam_pose],
                          "views": {o: dict(zip("xywh", r)) for o, r in rois.items() if r is not None}}, t, k, ep)
        self.publish_pose(pose, cam_pose, joints, t, k, ep)

    def publish_pose(self, pose, cam_pose, joints, t, k, ep):
        """The tick's ground-truth pose on the bus, and with it the Rerun map and plots."""
        core = self.core
        self.pub_pose.put({k_: float(v) for k_, v in pose.items()}, t, k, ep)
        rr = self.svc.rerun
        if rr.on:
            rr.time(k, t, ep)
            rerun_view.log_pose(rr.rr, rr.log, self.svc.robot, ep, pose, cam_pose, core.episode.camera.cfg.hfov_deg,
                                core.episode.path)
            rr.scalars(f"{self.svc.robot}/pose", pose)
            if self.has_head:
                rr.scalars(f"{self.svc.robot}/joints", joints)

    def publish_world(self, rendered):
        """--world: the tick's world sample (the detector renders from it; a retry sends it again)
        and the pose; the whole frame goes to the frame thread once, never waited for."""
        core = self.core
        world, render, cam_pose, pose = rendered["frame"]
        t, k, ep = core.stamp, core.run_tick, core.k
        joints = core.joints()
        if self.has_head:
            self.pub_joints.put({"yaw": float(joints["yaw"]), "pitch": float(joints["pitch"])}, t, k, ep)
        self.pub_world.put(world, t, k, ep)
        if not rendered["queued"]:
            rendered["queued"] = True
            self.frames.offer((render, cam_pose, t, k, ep))
        self.publish_pose(pose, cam_pose, joints, t, k, ep)

    def log_scene(self):
        rr, core = self.svc.rerun, self.core
        if not rr.on:
            return
        rr.time(core.run_tick, core.stamp, core.k)
        rerun_view.log_scene(rr.rr, rr.log, core.episode.world)
        rerun_view.start_path(rr.rr, rr.log)

    # ---- waiting -----------------------------------------------------------------------
    def wait_for_cmd(self, tick: int, episode: int, early: bool = False):
        """The command of `tick`, or None after the timeout (`early`: or as soon as a required
        service is down)."""
        deadline = time.monotonic() + self.args.cmd_timeout
        with self.cond:
            while True:
                c, h = self.latest["cmd"], self.latest["head_cmd"]
                head_ok = "head_cmd" not in self.awaited or (h is not None and h["tick"] == tick
                                                            and h["episode"] == episode)
                if c is not None and c["tick"] == tick and c["episode"] == episode and head_ok:
                    return c
                if early and self.presence.missing():
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def wait_required(self, timeout: float) -> bool:
        """Until every required service holds a liveliness token; False after `timeout` or on stop."""
        t_end = time.monotonic() + timeout
        with self.cond:
            while self.presence.missing():
                left = t_end - time.monotonic()
                if left <= 0 or self.svc.stop_event.is_set():
                    return False
                self.cond.wait(min(left, 0.2))  # woken by the liveliness subscriber; the stop is checked too
        return True

    def hold(self, tick: int, until: float) -> None:
        """Hold `tick` while a required service is down (the launcher restarts it), until
        `until` at most: no frame is sent meanwhile, and none of the tick's tries is used up."""
        down, t0 = self.presence.missing(), time.monotonic()
        self.counters["holds"] += 1
        self.per_episode["holds"] += 1
        self.event("hold", f"tick {tick} held: {', '.join(down)} down", tick=tick, services=down)
        back = self.wait_required(until - t0)
        held = time.monotonic() - t0
        if back:
            self.event("resume", f"tick {tick} resumed: {', '.join(down)} back after {held:.2f} s", tick=tick,
                       services=down, held_s=held)
        elif not self.svc.stop_event.is_set():
            self.event("fault", f"tick {tick}: {', '.join(self.presence.missing())} still down after {held:.0f} s: "
                                "going on without", tick=tick, services=self.presence.missing())

    # ---- episodes and the two modes ----------------------------------------------------
    def start_episode(self):
        """The episode core.next_episode() has set up: its scene logged, its counters reset, its
        episode_start sent."""
        core = self.core
        s, i = core.plan[core.k]
        self.log_scene()
        self.per_episode.update(cmd_timeouts=0, holds=0)
        self.event("episode_start", f"episode {core.k}: {s.name} #{i} (seed {core.episode.seed})",
                   scenario=s.name, index=i, seed=core.episode.seed, episode=core.k)
        return core.episode

    def end_episode(self):
        core = self.core
        ep = core.episode
        s, i = core.plan[core.k]
        self.publish_frame()  # the final pose, so the path on the timeline ends where the robot did
        if self.svc.rerun.on:
            rerun_view.end_path(self.svc.rerun.rr, self.svc.rerun.log, core.k, ep.path)
        extra = {"crash_with": getattr(ep, "crash_with", None)} if ep.outcome == "crash" else {}
        data = dict(scenario=s.name, index=i, seed=ep.seed, episode=core.k, outcome=ep.outcome, time_s=ep.t,
                    ticks=ep.tick, **self.per_episode, **extra)
        self.results.append(data)
        del self.results[:-RESULTS_KEPT]
        self.event("episode_end", f"episode {core.k}: {s.name} #{i} -> {ep.outcome} after {ep.t:.1f} s", **data)

    def lockstep_command(self):
        """Tick core.run_tick's frame sent (again, up to --retries times; held while a required
        service is down) until its command comes: the command, or None (stop or timeout)."""
        core, args, stop = self.core, self.args, self.svc.stop_event
        cmd, tries, hold_until = None, 0, None
        while tries <= args.retries and not stop.is_set():
            holding = hold_until is None or time.monotonic() < hold_until
            if holding and self.presence.missing():
                if hold_until is None:
                    hold_until = time.monotonic() + args.hold_s
                    self.counters["held_ticks"] += 1
                self.hold(core.run_tick, hold_until)
                continue  # then the frame again, to the service that is back
            self.publish_frame()
            cmd = self.wait_for_cmd(core.run_tick, core.k, early=holding)
            if cmd is not None:
                break
            if not (holding and self.presence.missing()):
                tries += 1  # a hold uses up none of the tick's tries
        return cmd

    def run_lockstep(self):
        core, stop = self.core, self.svc.stop_event
        while not stop.is_set() and core.next_episode():
            ep = self.start_episode()
            while ep.outcome is None and not stop.is_set():
                cmd = self.lockstep_command()
                if stop.is_set() and cmd is None:
                    break
                if cmd is None:
                    self.counters["cmd_timeouts"] += 1
                    self.per_episode["cmd_timeouts"] += 1
                    what = "command" if not self.awaited else "command and head command"
                    self.event("cmd_timeout", f"no {what} for tick {core.run_tick} after {1 + self.args.retries} "
                                              "tries: robot stopped", tick=core.run_tick)
                    cmd = dict(STOPPED)
                elif self.has_head and self.awaited:
                    self.apply_head(core.run_tick, core.k)
                elif self.has_head:
                    self.apply_head()
                core.step(cmd)
            if ep.outcome is not None:
                self.end_episode()

    def run_realtime(self):
        core, args, stop = self.core, self.args, self.svc.stop_event
        period = 1.0 / (args.rate or (1.0 / core.dt))
        while not stop.is_set() and core.next_episode():
            ep = self.start_episode()
            t_next = time.monotonic()
            while ep.outcome is None and not stop.is_set():
                self.publish_frame()
                t_next += period
                stop.wait(max(0.0, t_next - time.monotonic()))
                with self.cond:
                    c, age = self.latest["cmd"], time.monotonic() - self.latest["wall"]
                down = self.presence.missing()
                if down:  # a service is being restarted: the robot stands still meanwhile
                    self.counters["held_ticks"] += 1
                if c is None or age > args.deadline or c["episode"] != core.k or down:
                    if c is not None and age > args.deadline:
                        self.counters["stale_stops"] += 1
                    c = dict(STOPPED)
                if self.has_head:
                    self.apply_head()
                core.step(c)
            if ep.outcome is not None:
                self.end_episode()

    def body(self) -> int:
        args, core, stop = self.args, self.core, self.svc.stop_event
        if not self.wait_required(args.start_timeout):
            if stop.is_set():
                return 0
            self.event("fault", f"required services not alive after {args.start_timeout} s: {args.require}")
            return 2
        (self.run_lockstep if args.sim_mode == "lockstep" else self.run_realtime)()
        done = max(0, min(core.k, len(core.plan)))
        # The run's counters go with its end (scalars: an event is a map of them): what a
        # restart or a cut link cost (held ticks) is in the recording, not only in @status.
        counters = {k: self.counters[k] for k in ("held_ticks", "holds", "stale_stops", "cmd_timeouts")}
        if done < len(core.plan):  # told to stop (Ctrl-C at the launcher): say so, not "finished"
            self.event("run_end", f"run stopped: {done} of {len(core.plan)} episode(s)", episodes=done,
                       **counters)
        else:
            self.event("run_end", f"run finished: {done} episode(s)", episodes=done, **counters)
        # Stay up until told to stop, so late status queries still find the counters.
        stop.wait()
        return 0


def main(argv=None) -> int:
    from services import runtime

    p = argparse.ArgumentParser(prog="robograft-simulator", description=__doc__.split("\n")[0])
    runtime.add_common_args(p)
    p.add_argument("--kind", default=None, help="robot kind (default: the robot name without digits)")
    p.add_argument("--scenarios", default="approach", help="shipped set name or JSON file")
    p.add_argument("--episodes", type=int, default=1, help="seeded episodes per scenario")
    p.add_argument("--sim-mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: wait for the command of every tick; realtime: fixed rate, latest command")
    p.add_argument("--rate", type=float, default=None, help="realtime ticks per second (default 1/dt = 10)")
    p.add_argument("--cmd-timeout", type=float, default=1.0, help="lockstep: wall seconds to wait for a command")
    p.add_argument("--retries", type=int, default=3, help="lockstep: frame re-sends before a cmd_timeout")
    p.add_argument("--deadline", type=float, default=0.5, help="realtime: a command older than this (wall s) stops the robot")
    p.add_argument("--require", default="", help="comma-separated services to wait for (liveliness) before starting")
    p.add_argument("--start-timeout", type=float, default=30.0,
                   help="wall seconds to wait for the --require services before giving up")
    p.add_argument("--hold-s", type=float, default=120.0,
                   help="lockstep: wall seconds a tick is held at most while a required service is down")
    p.add_argument("--world", action="store_true",
                   help="also publish each tick's world state (rg/<robot>/world), for a detector with --source world")
    p.add_argument("--await", dest="await_", default="", metavar="TOPICS",
                   help="lockstep: comma-separated inputs to wait for each tick besides cmd (head_cmd)")
    args = p.parse_args(argv)
    kind = runtime.robot_kind(args)
    scenarios = scenario_mod.load(args.scenarios)
    core = SimulatorCore(kind, scenarios, args.episodes)
    awaited = {a for a in args.await_.split(",") if a}
    if awaited - {"head_cmd"}:
        p.error(f"--await {args.await_!r}: only head_cmd can be awaited besides cmd")
    if awaited and core.joints() is None:
        p.error(f"--await head_cmd: a {kind} has no head")
    svc = runtime.Service("simulator", args, {"kind": kind, "mode": args.sim_mode, "scenarios": args.scenarios,
                                              "episodes": args.episodes})
    return svc.run(SimulatorService(svc, core, args, awaited).body)


if __name__ == "__main__":
    from services.runtime import service_main
    service_main(main)  # exits without the interpreter's finalization: services/runtime.exit_process
