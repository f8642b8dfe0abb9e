"""Table 3.2 as the thesis timed it (its 3.3.2 step 5: "until the robot no longer moved in any
observable fashion after the stopping criterion was reached"): sim.episode.SettleConfig watches
every success on; the success judgement itself is untouched."""
import math

import pytest

from robograft.pipeline import Pipeline
from services.action_mapper import make_mapper
from services.controller import make_controller
from sim import scenario as scenario_mod
from sim.episode import SETTLE_ENDS, Episode, SettleConfig
from sim.pioneer import PIONEER_CAMERA, Pioneer

NEAR = next(s for s in scenario_mod.load("approach") if s.name == "approach-8")  # the shortest way to the band


def defined_then(after):
    """The defined approach controller's command until the success judgement, then after(cmd)."""
    ctl, mapper = make_controller("defined", "approach"), make_mapper("pioneer")

    def source(obs, ep):
        cmd = mapper.step(ctl.step(obs))
        return after(cmd) if ep.success_t is not None else cmd
    return source


def test_a_robot_that_stops_in_the_band_keeps_its_judged_time_and_comes_to_rest_after_entering():
    plain = Pipeline("pioneer", "defined", "approach").run(NEAR, 100)
    watched = Pipeline("pioneer", "defined", "approach", settle=SettleConfig(watch_s=3.0)).run(NEAR, 100)
    assert plain.outcome == watched.outcome == "success"
    assert (watched.time_s, watched.ticks) == (plain.time_s, plain.ticks)  # the judgement is the same
    assert watched.path[:plain.ticks + 1] == plain.path  # and so is the way there
    st = watched.settle
    assert st["end"] == "still" and st["success_s"] == plain.time_s and st["watched_s"] == pytest.approx(3.0)
    assert st["band_s"] <= st["first_rest_s"] <= st["still_s"] <= st["success_s"] + 3.0
    assert not st["overshot"] and st["drift_m"] < 0.005
    assert plain.settle is None and "settle" not in plain.to_dict() and watched.to_dict()["settle"] == st


def test_a_robot_that_never_stops_is_watched_to_the_cap_and_says_so():
    # 0.02 rad/s: "stopped" for the judge (below 0.05 rad/s), moving for the watch (above 0.005)
    pipe = Pipeline("pioneer", "defined", "approach", settle=SettleConfig(watch_s=2.0),
                    command_source=defined_then(lambda cmd: {**cmd, "v": 0.0, "w": 0.02}))
    r = pipe.run(NEAR, 100)
    assert r.outcome == "success" and r.settle["end"] == "capped"
    assert r.settle["still_s"] is None and r.settle["watched_s"] == pytest.approx(2.0)
    assert r.settle["turn_deg"] == pytest.approx(math.degrees(0.02 * 2.0), abs=0.5)


def test_a_robot_that_drives_on_into_the_target_ends_the_watch_with_a_crash_not_a_lost_success():
    pipe = Pipeline("pioneer", "defined", "approach", settle=SettleConfig(watch_s=10.0),
                    command_source=defined_then(lambda cmd: {**cmd, "v": 0.3, "w": 0.0}))
    r = pipe.run(NEAR, 100)
    assert r.outcome == "success" and r.crash_with is None  # the judgement stands
    assert r.settle["end"] == "crash" and r.settle["crash_with"] and r.settle["watched_s"] < 10.0
    assert set(SETTLE_ENDS) >= {r.settle["end"]}


@pytest.mark.parametrize("field, value", [("v_still", 0.0), ("w_still", -0.01), ("still_s", math.nan),
                                          ("watch_s", math.inf), ("v_still", "2 mm/s"), ("watch_s", True),
                                          ("still_s", None)])
def test_bad_watch_settings_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"SettleConfig.{field} must be a finite number > 0"):
        SettleConfig(**{field: value})


def test_a_rest_longer_than_the_watch_is_refused():
    with pytest.raises(ValueError, match=r"still_s \(5.0\) must not exceed watch_s \(2.0\)"):
        SettleConfig(still_s=5.0, watch_s=2.0)


def test_an_episode_takes_only_a_settle_config():
    with pytest.raises(TypeError, match="settle must be a SettleConfig or None, got dict"):
        Episode(Pioneer(), PIONEER_CAMERA, settle={"watch_s": 3.0})
