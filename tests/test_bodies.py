"""Bodies as data (sim/bodies/): the declarations, their validation, and that every part reads them."""
from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim.bodies import BODY_DIR, RANGES, BodyError, known_bodies, load_body, parse_body

SHIPPED = ("nao", "omni", "pioneer")


def raw(name: str) -> dict:
    return yaml.safe_load((BODY_DIR / f"{name}.yaml").read_text())


def test_the_shipped_bodies_are_declared():
    assert tuple(known_bodies()) == SHIPPED


def test_the_thesis_bodies_declare_what_the_simulator_ran_before():
    # The files became the source; these are the values the code held (sim/pioneer.py, sim/nao.py),
    # written out here once so that an edit of a file that changes a body is noticed.
    from sim.camera import CameraConfig
    p, n = load_body("pioneer"), load_body("nao")
    assert (p.config.radius, p.config.max_v, p.config.max_w, p.config.camera_height, p.config.camera_tilt_deg) == \
        (0.22, 0.75, 2.0, 0.7, 22.0)
    assert p.camera == CameraConfig(width=320, height=240, hfov_deg=70.0, k1=-0.18, k2=0.02,
                                    colour_matrix=((0.95, 0.03, 0.0), (0.02, 0.97, 0.03), (0.0, 0.05, 1.05)),
                                    colour_offset=(-4.0, 2.0, 8.0), noise_std=6.0)
    assert (n.config.radius, n.config.step_hz, n.config.max_forward, n.config.drift, n.config.head_speed_fraction) == \
        (0.13, 2.0, 0.1, True, 0.2)
    assert n.camera.hfov_deg == 60.9 and n.camera.vfov_deg == 47.6 and n.head and not p.head
    assert p.obs_format == "pioneer" and n.obs_format == "nao" and p.cmd_format == "pioneer" and n.cmd_format == "nao"


@pytest.mark.parametrize("name", SHIPPED)
def test_every_declared_body_runs_an_episode_in_process(name):
    from robograft.pipeline import Pipeline
    from sim.scenario import load
    pipe = Pipeline(name, "defined", "approach")
    r = pipe.run(load("approach")[0], 0, record=True)
    assert r.outcome in ("success", "crash", "lost", "timeout") and r.ticks > 5
    assert [k for k in r.steps[0][3] if k != "kind"] == list(load_body(name).command_fields)
    # the detector speaks the body's observation format
    assert r.steps[0][1]["kind"] == load_body(name).obs_format


def test_the_third_body_is_different_in_kind():
    o, p, n = load_body("omni"), load_body("pioneer"), load_body("nao")
    assert o.model == "holonomic" and not o.head and o.command_fields == ("forward", "strafe", "turn")
    assert len({o.config.radius, p.config.radius, n.config.radius}) == 3
    assert o.camera.hfov_deg not in (p.camera.hfov_deg, n.camera.hfov_deg)
    assert o.config.camera_tilt_deg < 0 < p.config.camera_tilt_deg  # tilted up, the Pioneer's down


def test_the_holonomic_body_strafes():
    from sim.episode import Episode
    from sim.robots import make_robot
    from sim.scenario import parse
    s = parse({"scenarios": [{"name": "open", "start": [0, 0, 0], "target": [2.2, 0, 3.14159], "seed": 1,
                              "timeout_s": 10}]})[0]
    ep = Episode(*make_robot("omni"))
    ep.reset(s, 0)
    p0 = ep.robot.pose()
    for _ in range(10):
        applied = ep.step({"forward": 0.0, "strafe": 1.0, "turn": 0.0})
    p1 = ep.robot.pose()
    assert applied == {"forward": 0.0, "strafe": 1.0, "turn": 0.0}
    dy, dx = p1["y"] - p0["y"], p1["x"] - p0["x"]
    # 1 s at up to 0.3 m/s, accelerating at 0.8 m/s^2: well over 0.15 m to the left, hardly forward
    assert dy > 0.15 and abs(dx) < 0.03 and abs(p1["heading"] - p0["heading"]) < 0.05


def test_the_third_body_sees_the_notebook_with_its_own_detector_profile():
    from sim.episode import Episode
    from sim.robots import make_robot
    from sim.scenario import load
    from services.detector import Detector
    ep = Episode(*make_robot("omni"))
    ep.reset(load("approach")[0], 0)
    obs = Detector("omni").step(ep.render(), 0.0)
    assert obs["target"]["visible"] == 1 and obs["target"]["size"] > 0.005
    # the Nao's boxes are tuned on another colour response: through them this camera sees a
    # speckle of the notebook (its noisiest red pixels wrap past hue 170), not the notebook
    from services.detector import PROFILES
    other = Detector("pioneer", PROFILES["nao"]).step(ep.render(), 0.0)
    assert other["target"]["size"] < 0.1 * obs["target"]["size"]


def test_a_body_file_anywhere_on_disk_loads_by_path(tmp_path):
    d = raw("omni")
    d["name"] = "mybot"
    d["locomotion"]["radius"] = 0.1
    f = tmp_path / "mybot.yaml"
    f.write_text(yaml.safe_dump(d))
    b = load_body(str(f))
    assert b.name == "mybot" and b.config.radius == 0.1 and b.source == str(f)
    from robograft.pipeline import Pipeline
    from sim.scenario import load
    assert Pipeline(str(f), "defined", "approach").run(load("approach")[0], 0).ticks > 0


def test_a_missing_body_names_the_declared_ones():
    with pytest.raises(BodyError, match="declared bodies: nao, omni, pioneer"):
        load_body("roomba")


def test_with_footprint_changes_the_radius_and_nothing_else():
    p, n = load_body("pioneer"), load_body("nao")
    q = p.with_footprint(n)
    assert q.config.radius == n.config.radius != p.config.radius
    assert dataclasses.replace(q.config, radius=p.config.radius) == p.config
    assert (q.camera, q.api, q.detector, q.name, q.model) == (p.camera, p.api, p.detector, p.name, p.model)


def _paths(d, prefix=()):
    """Every (path, value) of a mapping's leaves and inner mappings."""
    for k, v in d.items():
        yield prefix + (k,), v
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))


def _mappings(name):
    d = raw(name)
    out = [()]
    out += [p for p, v in _paths(d) if isinstance(v, dict)]
    out += [("api", i) for i in range(len(d["api"]))]
    return out


def _at(d, path):
    for k in path:
        d = d[k]
    return d


@pytest.mark.parametrize("name", SHIPPED)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), key=st.text(st.characters(min_codepoint=97, max_codepoint=122), min_size=1, max_size=12))
def test_an_unknown_key_anywhere_is_refused_naming_the_file_and_the_key(name, data, key):
    d = raw(name)
    where = data.draw(st.sampled_from(_mappings(name)))
    m = _at(d, where)
    if key in m:
        return
    m[key] = 1.0
    with pytest.raises(BodyError) as e:
        parse_body(d, f"sim/bodies/{name}.yaml")
    assert f"sim/bodies/{name}.yaml" in str(e.value) and repr(key) in str(e.value) and "known keys" in str(e.value)


def test_a_typo_lists_the_closest_key_first():
    d = raw("pioneer")
    d["locomotion"]["radious"] = d["locomotion"].pop("radius")
    with pytest.raises(BodyError, match=r"unknown key 'radious' \(did you mean 'radius'\?\); known keys: radius, "):
        parse_body(d, "pioneer.yaml")


NUMERIC = [(name, path) for name in SHIPPED for path, v in _paths(raw(name))
           if isinstance(v, (int, float)) and not isinstance(v, bool) and path[0] in ("locomotion", "camera")]


@pytest.mark.parametrize("name,path", NUMERIC, ids=[f"{n}:{'.'.join(map(str, p))}" for n, p in NUMERIC])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -1e9, 1e9, "fast", True, None])
def test_an_absurd_value_is_refused_naming_the_field_and_the_range(name, path, bad):
    d = raw(name)
    _at(d, path[:-1])[path[-1]] = bad
    if path[-1] == "vfov_deg" and bad is None:  # null is a value of its own: square pixels
        assert parse_body(d, f"{name}.yaml").camera.vfov_deg is None
        return
    with pytest.raises(BodyError) as e:
        parse_body(d, f"{name}.yaml")
    msg = str(e.value)
    assert msg.startswith(f"{name}.yaml: ") and path[-1] in msg, msg
    if path[0] == "locomotion" and path[-1] in RANGES and not isinstance(bad, (str, bool)) and bad is not None:
        lo, hi = RANGES[path[-1]]
        assert f"[{lo}, {hi}]" in msg


@pytest.mark.parametrize("mutate,says", [
    (lambda d: d.pop("camera"), "missing camera"),
    (lambda d: d["locomotion"].pop("radius"), "missing radius"),
    (lambda d: d["locomotion"].update(model="tracked"), "'tracked' is not a locomotion model"),
    (lambda d: d.update(name="Pioneer 2"), "lowercase identifier"),
    (lambda d: d.update(head={"yaw_limits_deg": [-1, 1]}), "has no head model"),
    (lambda d: d["api"].reverse(), "v, w, in that order"),
    (lambda d: d["api"][0].update(max=2.0), "must be [-0.75, 0.75]"),
    (lambda d: d["api"][1].update(unit="deg/s"), "'rad/s'"),
    (lambda d: d["detector"].update(target=[[[10, 0, 0], [5, 255, 255]]]), "above the high one"),
    (lambda d: d["detector"].update(obstacle=[[[0, 0, 0], [200, 255, 255]]]), "outside the allowed range [0, 179]"),
    (lambda d: d["camera"].update(width=1920, height=1080, noise_bank=0), "noise_bank"),
    (lambda d: d["camera"]["mount"].update(tilt_deg=90), "camera.mount.tilt_deg: 90"),
])
def test_a_bad_declaration_says_what_is_wrong(mutate, says):
    d = copy.deepcopy(raw("pioneer"))
    mutate(d)
    with pytest.raises(BodyError) as e:
        parse_body(d, "pioneer.yaml")
    assert says in str(e.value), str(e.value)


def test_a_head_out_of_range_is_named_as_the_file_writes_it():
    d = raw("nao")
    d["head"]["pitch_limits_deg"] = [30, -30]
    with pytest.raises(BodyError, match=r"nao.yaml: head.pitch_limits_deg: \[30.0, -30.0\] is not \[low, high\]"):
        parse_body(d, "nao.yaml")


@pytest.mark.parametrize("text", ["", "- a\n- b\n", "name: [unclosed", "\x00\x01"])
def test_a_file_that_is_no_declaration_is_refused(tmp_path, text):
    f = tmp_path / "junk.yaml"
    f.write_text(text)
    with pytest.raises(BodyError, match="junk.yaml"):
        load_body(str(f))


def test_nothing_outside_the_declarations_builds_a_body_by_its_name():
    # make_robot and the detector's profiles read sim/bodies/: no table of bodies elsewhere
    src = (Path(__file__).parent.parent / "sim" / "robots.py").read_text()
    assert "pioneer" not in src and "nao" not in src
    det = (Path(__file__).parent.parent / "services" / "detector.py").read_text()
    assert "DetectorProfile(\"pioneer\"" not in det and "DetectorProfile(\"nao\"" not in det


@pytest.mark.bus
@pytest.mark.parametrize("from_file", [False, True], ids=["omni", "a-body-file-elsewhere"])
def test_a_stack_derived_from_a_body_runs_over_the_bus_as_it_does_in_process(tmp_path, from_file):
    """`robograft up omni` (no stacks/omni.yaml) and `up path/to/body.yaml`: the derived stack's
    services, in lockstep, give the in-process episode pose for pose."""
    import msgpack
    from mcap.reader import make_reader

    from robograft.launcher import Stack, load_stack
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    from tests.conftest import free_port, write_scenarios
    ref = "omni"
    if from_file:
        d = raw("omni")
        d.update(name="crate", description="omni's declaration with a wider footprint, kept outside the repository")
        d["locomotion"]["radius"] = 0.24
        ref = str(tmp_path / "crate.yaml")
        Path(ref).write_text(yaml.safe_dump(d))
    spec = load_stack(ref)
    assert [s["name"] for s in spec["services"]] == ["recorder", "detector", "adapter", "controller", "action_mapper",
                                                     "simulator"]
    scen = write_scenarios(tmp_path / "one.json", ["combined-3"], source="combined")
    st = Stack(ref, endpoint=f"tcp/127.0.0.1:{free_port()}", rerun="off", run_dir=tmp_path / "run", quiet=True,
               params={"scenarios": str(scen), "episodes": 1, "mode": "lockstep", "behaviour": "combined",
                       "policy": "defined"})
    try:
        st.start()
        results = st.run_episodes(timeout=120)
    finally:
        st.stop()
    name = "crate" if from_file else "omni"
    assert st.robot == name
    local = Pipeline(ref, "defined", "combined").run(scenario_mod.load(str(scen))[0], 0)
    assert [(r["outcome"], r["ticks"]) for r in results] == [(local.outcome, local.ticks)]
    poses = {}
    with open(st.run_dir / f"{name}.mcap", "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=[f"rg/{name}/pose"]):
            p = msgpack.unpackb(m.data)
            poses[p["tick"]] = (p["x"], p["y"])
    assert [poses[t] for t in sorted(poses)] == [tuple(p) for p in local.path]


def test_a_name_that_is_neither_stack_nor_body_lists_both():
    from robograft.launcher import StackError, load_stack
    with pytest.raises(StackError, match=r"stacks: explore-nao, .*; bodies, whose stacks are derived: nao, omni, pioneer"):
        load_stack("roomba")


def test_a_legged_body_of_ones_own_gets_a_gaze_with_its_own_optics_and_joints(tmp_path):
    from robograft.launcher import load_stack
    from robograft.pipeline import Pipeline
    d = raw("nao")
    d["name"] = "biped"
    d["camera"].update(hfov_deg=80.0, vfov_deg=None)
    d["head"]["yaw_limits_deg"] = [-90.0, 90.0]
    f = tmp_path / "biped.yaml"
    f.write_text(yaml.safe_dump(d))
    gaze = Pipeline(str(f), "defined", "approach").gaze.cfg
    assert gaze.hfov_deg == 80.0 and gaze.yaw_limits_deg == (-90.0, 90.0)
    assert gaze.vfov_deg == pytest.approx(2 * math.degrees(math.atan(math.tan(math.radians(40.0)) * 240 / 320)))
    spec = load_stack(str(f))
    by = {s["name"]: s for s in spec["services"]}
    assert by["gaze"]["args"] == ["--kind", str(f.resolve())]
    assert "--await" in by["simulator"]["args"] and "head_cmd" in by["simulator"]["args"]
    assert spec["robot"] == "biped"


def test_the_nao_gaze_from_its_declaration_is_the_one_it_had():
    from services.gaze import GazeConfig, head_optics
    assert GazeConfig(**head_optics(load_body("nao"))) == GazeConfig()
