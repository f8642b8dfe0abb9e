"""The shell's tick join without a bus: pairs by (episode, tick), ages by tick, stays bounded."""
import pytest

from services.runtime import JOIN_WINDOW, TickJoin, robot_kind


def sample(ep, tick, **body):
    return {"episode": ep, "tick": tick, "stamp": 0.1 * tick, **body}


def test_whichever_comes_second_completes_the_pair():
    j = TickJoin({"joints": 64, "camera": 8})
    assert j.offer("camera", sample(0, 3, img=1)) == (None, None)
    what, got = j.offer("joints", sample(0, 3, yaw=0.5))
    assert what == "pair" and got["camera"]["img"] == 1 and got["joints"]["yaw"] == 0.5
    assert all(not m for m in j.pending.values())


def test_the_next_episodes_first_joints_do_not_strand_this_ones_last_frame():
    # Ticks count through the run: episode 1's first joints overtake episode 0's last frame.
    j = TickJoin({"joints": 64, "camera": 8})
    assert j.offer("joints", sample(0, 40)) == (None, None)
    assert j.offer("joints", sample(1, 41)) == (None, None)
    assert j.offer("camera", sample(0, 40))[0] == "pair"
    assert j.offer("camera", sample(1, 41))[0] == "pair"


def test_a_resent_sample_of_an_answered_tick_gets_the_same_answer():
    j = TickJoin({"obs": 64, "joints": 64})
    j.offer("obs", sample(0, 5))
    what, got = j.offer("joints", sample(0, 5))
    j.answer(got["obs"], "head-5")
    assert j.offer("joints", sample(0, 5)) == ("again", "head-5")
    assert j.offer("obs", sample(0, 5)) == ("again", "head-5")
    assert j.offer("obs", sample(1, 5)) == (None, None)  # another episode's tick 5 is another tick


def test_entries_age_by_tick_and_stay_bounded():
    j = TickJoin({"joints": 64, "camera": 8})
    j.offer("camera", sample(0, 1))
    j.offer("joints", sample(0, 2 + JOIN_WINDOW))  # the frame of tick 1 is now out of the window
    assert (0, 1) not in j.pending["camera"] and (0, 2 + JOIN_WINDOW) in j.pending["joints"]
    for t in range(1000):  # forged frames of made-up episodes
        j.offer("camera", sample(t, 10_000))
    assert len(j.pending["camera"]) == 8
    with pytest.raises(ValueError, match="two keys or more"):
        TickJoin({"camera": 8})


class Args:
    def __init__(self, robot, kind=None):
        self.robot, self.kind = robot, kind


def test_robot_kind_is_kind_else_the_robot_name_without_digits():
    assert robot_kind(Args("nao2")) == "nao"
    assert robot_kind(Args("t1", "pioneer")) == "pioneer"
    assert robot_kind(type("A", (), {"robot": "pioneer12"})()) == "pioneer"
