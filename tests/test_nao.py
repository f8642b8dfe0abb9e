"""The Nao body: its walk, drift, head, camera jolts, what its detector sees, the gaze,
the drive command, and the Nao stack over the bus against the in-process pipeline.

Distances are checked with the step-cycle model's own arithmetic: after the 0.2 s weight
shift the first step is half a step (the acceleration limit), every later one a full
step, and each step covers exactly its length. So at t = 0.2 s + n x 0.5 s a robot with
noise and drift off has made 0.5 + (n - 1) full steps, to integration error (< 1 mm).
"""
from __future__ import annotations

import dataclasses
import json
import math

import msgpack
import numpy as np
import pytest

from services.detector import Detector
from services.gaze import Gaze, GazeConfig
from sim.camera import rotation
from sim.episode import Episode, JudgeConfig
from sim.nao import NAO_CAMERA, Nao, NaoConfig, euler_of
from sim.scenario import Scenario
from sim.world import WorldConfig

TARGET = (1.6, 0.0, math.pi)
EXACT = NaoConfig(drift=False, step_length_noise=0.0, step_heading_noise=0.0)
T_STEP = EXACT.step_s
FULL_X, FULL_Y, FULL_TH = EXACT.full_step


def episode(cfg: NaoConfig = NaoConfig(), start=(-1.5, 0.0, 0.0), obstacle=None, judge=True, seed=7,
            target=TARGET) -> Episode:
    j = JudgeConfig() if judge else JudgeConfig(stop_s=1e9, lost_s=1e9)
    ep = Episode(Nao(cfg), NAO_CAMERA, WorldConfig(start_jitter=(0.0, 0.0)), j)
    ep.reset(Scenario("t", start, target, obstacle, seed, 600.0))
    return ep


def run(ep: Episode, cmd: dict, seconds: float) -> None:
    for _ in range(round(seconds / ep.cfg.dt)):
        ep.step(cmd)


def ticks_at_step(n: int) -> float:
    """Seconds from a standing start to the end of step n."""
    return EXACT.start_lag_s + n * T_STEP


# ---- walking ---------------------------------------------------------------------------
def test_forward_walk_covers_its_steps():
    ep = episode(EXACT, judge=False)
    run(ep, {"forward": 1.0}, ticks_at_step(19))  # 9.7 s
    p = ep.robot.pose()
    assert p["x"] - (-1.5) == pytest.approx(FULL_X * (0.5 + 18), abs=1e-3)  # 0.925 m
    assert abs(p["y"]) < 1e-9 and abs(p["heading"]) < 1e-9
    # about 0.1 m/s once under way: the ramp costs the 0.2 s shift and half a step
    assert (p["x"] + 1.5) / (9.7 - 0.2 - T_STEP / 2) == pytest.approx(EXACT.max_forward, rel=0.01)


def test_forward_walk_with_step_noise_stays_within_four_percent():
    cfg = dataclasses.replace(NaoConfig(), drift=False)
    for seed in (1, 2, 3):
        ep = episode(cfg, judge=False, seed=seed)
        run(ep, {"forward": 1.0}, ticks_at_step(19))
        assert ep.robot.pose()["x"] + 1.5 == pytest.approx(0.925, rel=0.04)


def test_backwards_is_half_speed_and_strafe_goes_left():
    ep = episode(EXACT, judge=False)
    run(ep, {"forward": -1.0}, ticks_at_step(19))
    # a backward step is half a forward one: within one step's change, so no ramp
    assert ep.robot.pose()["x"] + 1.5 == pytest.approx(-FULL_X / 2 * 19, abs=1e-3)
    ep = episode(EXACT, judge=False)
    run(ep, {"strafe": 1.0}, ticks_at_step(19))
    p = ep.robot.pose()
    assert p["y"] == pytest.approx(FULL_Y * 18.5, abs=1e-3)  # 0.4625 m: +strafe is to the left
    assert abs(p["x"] + 1.5) < 1e-9 and abs(p["heading"]) < 1e-9


def test_turn_rate():
    ep = episode(EXACT, judge=False)
    run(ep, {"turn": 1.0}, ticks_at_step(7))  # 3.7 s
    assert ep.robot.body.angle == pytest.approx(FULL_TH * 6.5, abs=1e-3)  # 1.625 rad at 0.5 rad/s
    ep = episode(EXACT, judge=False)
    run(ep, {"turn": -0.5}, ticks_at_step(7))
    assert ep.robot.body.angle == pytest.approx(-FULL_TH * 0.5 * 7, abs=1e-3)  # half a step: no ramp


def test_walk_engine_starts_late_steps_and_stops_on_a_step():
    ep = episode(EXACT, judge=False)
    ep.step({"forward": 1.0})  # 0.1 s: still shifting its weight
    assert ep.robot.pose()["x"] == -1.5 and not ep.robot.moving()
    xs = []
    for _ in range(20):
        ep.step({"forward": 1.0})
        xs.append(ep.robot.pose()["x"])
    speeds = np.diff(xs) / 0.1
    assert speeds.max() > 1.5 * EXACT.max_forward  # fastest mid-step ...
    assert speeds.min() < 0.5 * EXACT.max_forward  # ... slowest at the double support
    ep.step({})
    assert ep.robot.moving()  # slows down over a step or two, it does not stop dead
    run(ep, {}, 2.0)
    x = ep.robot.pose()["x"]
    assert not ep.robot.moving() and not ep.robot.stepping
    run(ep, {}, 1.0)
    assert ep.robot.pose()["x"] == x


def test_command_is_clipped_normalised_and_deadbanded():
    nao = Nao()
    assert nao.command({"forward": 3.0}) == {"kind": "nao", "forward": 1.0, "strafe": 0.0, "turn": 0.0}
    a = nao.command({"kind": "nao", "forward": 1.0, "strafe": 0.0, "turn": -1.0})
    assert a["forward"] == pytest.approx(1 / math.sqrt(2)) and a["turn"] == pytest.approx(-1 / math.sqrt(2))
    assert nao.command({"forward": 0.01, "strafe": -0.2}) == {"kind": "nao", "forward": 0.0, "strafe": -0.2, "turn": 0.0}
    with pytest.raises(ValueError, match=r"NaoConfig.max_step_change = 0; expected in \(0, 1\]"):
        NaoConfig(max_step_change=0)


def test_drift_to_the_right_when_on_and_not_when_off():
    on = episode(dataclasses.replace(EXACT, drift=True), judge=False)
    off = episode(EXACT, judge=False)
    for ep in (on, off):
        run(ep, {"forward": 1.0}, ticks_at_step(39))  # 19.7 s, ~1.9 m
    walked = FULL_X * 38.5
    assert on.robot.body.angle == pytest.approx(EXACT.drift_turn_per_m * walked, rel=0.01)  # -0.23 rad: right
    assert on.robot.pose()["y"] < -0.1  # it veers right of its line
    assert off.robot.body.angle == 0.0 and off.robot.pose()["y"] == 0.0
    # with the default step noise as well, the drift still dominates for any seed
    for seed in (1, 2, 3):
        noisy_on = episode(NaoConfig(), judge=False, seed=seed)
        noisy_off = episode(dataclasses.replace(NaoConfig(), drift=False), judge=False, seed=seed)
        for ep in (noisy_on, noisy_off):
            run(ep, {"forward": 1.0}, ticks_at_step(39))
        assert noisy_on.robot.body.angle < -0.15
        assert abs(noisy_off.robot.body.angle) < 0.06


def test_gait_noise_is_seeded():
    a, b, c = (episode(NaoConfig(), judge=False, seed=s) for s in (3, 3, 4))
    for ep in (a, b, c):
        run(ep, {"forward": 0.8, "turn": 0.3}, 5.0)
    assert a.path == b.path and np.array_equal(a.render(), b.render())
    assert a.path != c.path


# ---- crashes --------------------------------------------------------------------------
@pytest.mark.parametrize("start, obstacle, what", [
    ((1.7, 1.5, math.pi / 2), None, "wall"),  # 0.5 m from the north wall
    ((0.8, 0.0, 0.0), None, "target"),  # the notebook's stand 0.5 m ahead
    ((0.0, 0.0, 0.0), (0.4, 0.0), "obstacle"),
])
def test_kinematic_body_triggers_the_worlds_contact_handlers(start, obstacle, what):
    ep = episode(start=start, obstacle=obstacle)
    while ep.outcome is None and ep.t < 30:
        ep.step({"forward": 1.0})
    assert ep.outcome == "crash" and ep.crash_with == what


# ---- head -------------------------------------------------------------------------------
def test_head_limits():
    nao = Nao()
    d = math.radians
    assert nao.set_head(3.0, 0.0) == {"yaw": pytest.approx(d(119.5)), "pitch": 0.0}
    assert nao.set_head(0.0, 3.0)["pitch"] == pytest.approx(d(29.5))  # down
    assert nao.set_head(0.0, -3.0)["pitch"] == pytest.approx(d(-38.5))  # up
    assert nao.set_head(-3.0, 3.0)["pitch"] == pytest.approx(d(18.91), abs=1e-3)  # the shell, at full yaw
    free = Nao(NaoConfig(shell_limits=False))
    assert free.set_head(-3.0, 3.0) == {"yaw": pytest.approx(d(-119.5)), "pitch": pytest.approx(d(29.5))}


def test_head_moves_at_its_joint_speed():
    ep = episode()
    nao = ep.robot
    vyaw, vpitch = nao.cfg.head_speed
    assert math.degrees(vyaw) == pytest.approx(94.7, abs=0.1)
    nao.set_head(-2.0, -0.3)
    sub = ep.cfg.dt / ep.cfg.substeps
    prev = dict(nao.joints())
    for _ in range(ep.cfg.substeps * 3):
        nao.substep(sub)
        ep.world.step(sub)
        j = nao.joints()
        assert abs(j["yaw"] - prev["yaw"]) <= vyaw * sub + 1e-12
        assert abs(j["pitch"] - prev["pitch"]) <= vpitch * sub + 1e-12
        prev = dict(j)
    assert nao.joints()["yaw"] == pytest.approx(-vyaw * 0.3)
    run(ep, {}, 2.0)
    assert nao.joints() == {"yaw": pytest.approx(-2.0), "pitch": pytest.approx(-0.3)}


def test_camera_pose_angles_are_the_camera_modules_convention():
    rng = np.random.default_rng(0)
    for _ in range(50):
        y, p, r, a, b = rng.uniform(-1, 1, 5)
        from sim.nao import _rx, _ry, _rz
        R = _rz(3 * y) @ _ry(p) @ _rx(0.3 * r) @ _rz(a) @ _ry(0.5 * b)
        yaw, pitch, roll = euler_of(R)
        assert np.allclose(rotation(yaw, pitch, roll), np.stack([-R[:, 1], -R[:, 2], R[:, 0]]), atol=1e-9)


def test_camera_height_and_head_turn():
    ep = episode()
    x, y, z, yaw, pitch, roll = ep.robot.camera_pose()
    assert z == pytest.approx(0.50, abs=0.01) and yaw == 0.0 and roll == 0.0
    assert pitch == pytest.approx(math.radians(1.2))  # the top camera's own tilt
    ep.robot.set_head(-0.5, -0.3)  # right and up
    run(ep, {}, 1.0)
    _, _, _, yaw, pitch, _ = ep.robot.camera_pose()
    assert yaw == pytest.approx(-0.5) and pitch == pytest.approx(-0.3 + math.radians(1.2))


def test_camera_jolts_while_walking_and_is_still_standing():
    ep = episode(judge=False)
    ep.robot.set_head(0.0, 0.1)
    run(ep, {}, 1.0)
    det = Detector("nao")

    def record(cmd, seconds):
        poses, ys = [], []
        for _ in range(round(seconds / 0.1)):
            ep.step(cmd)
            poses.append(ep.robot.camera_pose())
            ys.append(det.step(ep.render(), ep.t, ep.robot.joints())["target"]["y"])
        return np.array(poses), np.array(ys)

    standing, ys_standing = record({}, 2.0)
    assert np.ptp(standing, axis=0).max() == 0.0  # no jolt at all
    walking, ys_walking = record({"forward": 1.0}, 4.0)
    walking = walking[10:]  # under way
    assert np.ptp(walking[:, 2]) > 0.004  # bob, m
    assert np.ptp(walking[:, 5]) > math.radians(3.0)  # roll over the stance foot
    assert np.ptp(walking[:, 4]) > math.radians(1.0)  # pitch, the heel strike
    # and the detector sees it: the target's image height jitters walking, not standing
    assert np.std(np.diff(ys_walking[10:])) > 5 * np.std(np.diff(ys_standing)) + 0.01


@pytest.mark.parametrize("yaw_deg, pitch_deg", [(0.0, 0.0), (12.0, 0.0), (-10.0, 8.0), (5.0, -12.0)])
def test_target_detected_where_geometry_puts_it(yaw_deg, pitch_deg):
    ep = episode(start=(0.2, 0.0, 0.0))
    ep.robot.set_head(math.radians(yaw_deg), math.radians(pitch_deg))
    run(ep, {}, 1.0)
    joints = ep.robot.joints()
    obs = Detector("nao").step(ep.render(), ep.t, joints)["target"]
    cam = ep.camera
    u, v = cam.pixel(ep.robot.camera_pose(), ep.world.target_face_centre())
    W, H = NAO_CAMERA.width, NAO_CAMERA.height
    assert obs["visible"] == 1
    # a face's blob centroid is its centre up to perspective, the little distortion and
    # the pixel grid: within 3 % of the image
    assert obs["x"] == pytest.approx((u - W / 2) / (W / 2), abs=0.03)
    assert obs["y"] == pytest.approx((v - H / 2) / (H / 2), abs=0.03)
    assert (obs["yaw"], obs["pitch"]) == (joints["yaw"], joints["pitch"])
    assert np.sign(obs["x"]) == np.sign(yaw_deg) or yaw_deg == 0  # head left: the target moves right
    assert obs["size"] == pytest.approx(ep.fraction("target"), rel=0.05)  # through the Nao's own camera


def test_both_robots_detect_the_notebook_and_ball_alike():
    from sim.pioneer import PIONEER_CAMERA, Pioneer
    for bot, cam in ((Pioneer(), PIONEER_CAMERA), (Nao(), NAO_CAMERA)):
        ep = Episode(bot, cam, WorldConfig(start_jitter=(0.0, 0.0)))
        ep.reset(Scenario("t", (-0.6, 0.0, 0.0), TARGET, (0.9, -0.1), 3, 10))
        det = Detector(bot.kind)
        obs = det.step(ep.render(), 0.0, bot.joints() if bot.kind == "nao" else None)
        for obj in ("target", "obstacle"):
            truth = float(np.count_nonzero(ep.render(noise=False, only=obj)[:, :, 0] > 127)) / (cam.width * cam.height)
            assert obs[obj]["visible"] == 1, (bot.kind, obj)
            assert obs[obj]["size"] == pytest.approx(truth, rel=0.15), (bot.kind, obj)
        # the other robot's thresholds do not fit this camera: that is why there are two
        other = Detector("nao" if bot.kind == "pioneer" else "pioneer")
        other_obs = other.step(ep.render(), 0.0, {"yaw": 0.0, "pitch": 0.0})
        assert other_obs["target"]["size"] < 0.5 * obs["target"]["size"]


# ---- gaze ---------------------------------------------------------------------------------
def test_gaze_brings_an_off_centre_target_to_the_middle():
    ep = episode(start=(0.0, 0.0, math.radians(-14)), judge=False)  # body turned right: target left of centre
    det, gaze = Detector("nao"), Gaze()
    xs, ys = [], []
    for _ in range(40):
        joints = ep.robot.joints()
        o = det.step(ep.render(), ep.t, joints)
        xs.append(o["target"]["x"])
        ys.append(o["target"]["y"])
        h = gaze.step(o, joints, ep.t)
        ep.robot.set_head(h["yaw"], h["pitch"])
        ep.step({})
    assert xs[0] < -0.4
    assert abs(xs[-1]) < 0.1 * abs(xs[0])  # 0.9 ** 40 of the way left, and the camera's noise
    assert np.all(np.diff(xs) > -0.02)  # it only ever closes in
    assert ep.robot.joints()["yaw"] == pytest.approx(math.radians(14), abs=math.radians(2))
    assert abs(ys[-1]) < 0.1


def test_gaze_step_is_a_tenth_of_the_angle():
    g = Gaze()
    obs = {"target": {"x": 0.5, "y": -0.4, "size": 0.1, "yaw": 0.0, "pitch": 0.0, "time": 0.0, "visible": 1}}
    h = g.step(obs, {"yaw": 0.2, "pitch": 0.1}, 0.0)
    assert h["yaw"] == pytest.approx(0.2 - 0.1 * math.atan(0.5 * math.tan(math.radians(60.9 / 2))))
    assert h["pitch"] == pytest.approx(0.1 + 0.1 * math.atan(-0.4 * math.tan(math.radians(47.6 / 2))))


def _lost(t):
    return {"target": {"x": 0.3, "y": 0.0, "size": 0.1, "yaw": 0.3, "pitch": 0.0, "time": t, "visible": 0}}


def test_gaze_when_the_target_is_lost():
    seen = {"target": {"x": 0.3, "y": 0.0, "size": 0.1, "yaw": 0.3, "pitch": 0.0, "time": 0.0, "visible": 1}}
    j = {"yaw": 0.3, "pitch": 0.1}
    hold = Gaze(GazeConfig(lost="hold"))
    first = hold.step(seen, j, 0.0)
    assert all(hold.step(_lost(0.1 * k), j, 0.1 * k) == first for k in range(1, 30))
    centre = Gaze(GazeConfig(lost="centre"))
    centre.step(seen, j, 0.0)
    assert centre.step(_lost(0.2), j, 0.2) == centre.last  # within lost_after_s it holds
    h = centre.step(_lost(1.0), j, 1.0)
    assert h == {"yaw": pytest.approx(0.27), "pitch": pytest.approx(0.09)}
    scan = Gaze(GazeConfig(lost="scan", scan_yaw_deg=30.0, scan_speed_deg_s=30.0))
    scan.step(seen, j, 0.0)  # last seen right of centre: the sweep starts to the right
    yaws = [scan.step(_lost(1.0 + 0.1 * k), j, 1.0 + 0.1 * k)["yaw"] for k in range(60)]
    assert yaws[1] < yaws[0]
    edge = math.radians(30)
    assert -edge - 1e-9 <= min(yaws) < -0.8 * edge and 0.8 * edge < max(yaws) <= edge + 1e-9  # both ends, no further
    turns = np.count_nonzero(np.diff(np.sign(np.diff(yaws))))
    assert turns >= 2  # 6 s at 30 deg/s over a 60 deg sweep: back and forth
    with pytest.raises(ValueError, match="lost = 'look'"):
        GazeConfig(lost="look")


# ---- in-process pipeline, the drive command, and the bus ------------------------------------
def test_nao_pipeline_composes_detector_gaze_controller_and_is_deterministic():
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    s = scenario_mod.load("approach")[3]
    # Start turned 20 deg away so the target is off-centre and the gaze must turn the head.
    s = dataclasses.replace(s, start=(s.start[0], s.start[1], s.start[2] + 0.35))
    p = Pipeline("nao", "defined", "approach")
    a = p.run(s, 0, record=True)
    b = p.run(s, 0, record=True)
    assert a.outcome == "success", a
    assert a.path == b.path and a.heads == b.heads
    assert len(a.heads) == a.ticks and any(abs(j["yaw"]) > 0.05 for _, j, _ in a.heads)  # the head turned
    tick, obs, dec, cmd = a.steps[0]
    assert set(obs["target"]) == {"x", "y", "size", "yaw", "pitch", "time", "visible"} and cmd["kind"] == "nao"
    seen = []

    def stand_still(obs, ep):
        seen.append(obs)
        return {"kind": "nao", "forward": 0.0, "strafe": 0.0, "turn": 0.0}
    held = Pipeline("nao", command_source=stand_still).run(dataclasses.replace(s, timeout_s=3.0), 0, record=True)
    assert len(seen) == held.ticks and len(set(held.path)) == 1  # it never moved, the head still looked
    assert held.steps[0][2] is None and len(held.heads) == held.ticks


def test_drive_command_prints_the_pose_and_logs_to_rerun(tmp_path, capsys):
    from robograft.cli import main
    script = tmp_path / "s.json"
    script.write_text(json.dumps([{"cmd": [1, 0, 0], "seconds": 2}, {"cmd": [0, 1, 0], "seconds": 1.5}]))
    rrd = tmp_path / "d.rrd"
    assert main(["drive", "--robot", "nao", "--script", str(script), "--rerun", "save", "--rerun-out", str(rrd)]) == 0
    out = capsys.readouterr().out
    assert "nao after 3.5 s (35 ticks)" in out and "head yaw" in out
    from rerun.chunk import RrdReader
    store = RrdReader(str(rrd)).stream().collect()
    for path in ("/nao/camera", "/nao/joints/yaw", "/nao/gait/roll", "/map/path/now/00", "/nao/cmd/strafe"):
        assert list(store.stream().filter(content=path)), path
    assert main(["drive", "--robot", "pioneer", "--cmd", "0.3,0", "--seconds", "1"]) == 0
    assert "pioneer after 1.0 s" in capsys.readouterr().out
    assert main(["drive", "--robot", "nao", "--cmd", "1,0"]) == 2
    assert "a nao command is [forward, strafe, turn]" in capsys.readouterr().err


def test_nao_stack_over_the_bus_equals_in_process(tmp_path, endpoint):
    from mcap.reader import make_reader

    from robograft.launcher import Stack
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    from tests.conftest import write_scenarios
    scen = write_scenarios(tmp_path / "one.json", ["approach-5"])
    st = Stack("nao", endpoint=endpoint, rerun="off", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "approach",
                       "policy": "defined"})
    try:
        st.start()
        results = st.run_episodes(timeout=120)
    finally:
        paths = st.stop()
    poses, joints, heads = {}, {}, {}
    with open(paths["mcap"], "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["rg/nao/pose", "rg/nao/joints", "rg/nao/head_cmd"]):
            d = msgpack.unpackb(m.data)
            if d["episode"] == 0:
                {"rg/nao/pose": poses, "rg/nao/joints": joints, "rg/nao/head_cmd": heads}[ch.topic][d["tick"]] = d
    local = Pipeline("nao", "defined", "approach").run(scenario_mod.load(scen)[0], 0, record=True)
    assert [r["outcome"] for r in results] == [local.outcome] == ["success"]
    assert results[0]["ticks"] == local.ticks
    assert [(poses[t]["x"], poses[t]["y"]) for t in sorted(poses)] == [tuple(p) for p in local.path]
    # the bus also answers the frame that shows where the episode ended; nothing applies it
    assert [(heads[t]["yaw"], heads[t]["pitch"]) for t in sorted(heads)][:local.ticks] == \
        [(h["yaw"], h["pitch"]) for _, _, h in local.heads]
    assert all(joints[t]["stamp"] == poses[t]["stamp"] for t in joints)  # joints go out with their frame
