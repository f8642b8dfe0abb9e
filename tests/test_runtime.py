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


# ---- a service's errors: the latest ERRORS, every service alike ------------------------------
def own_error_keeping(source: str) -> list[int]:
    """Lines of `source` that add to or measure a service's `.errors` other than through
    Service.note_error (whose body is the one place that may)."""
    import ast
    tree = ast.parse(source)
    skip = {id(n) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and f.name == "note_error"
            for n in ast.walk(f)}
    out = []
    for n in ast.walk(tree):
        if id(n) in skip:
            continue
        grows = (isinstance(n, ast.Attribute) and n.attr in ("append", "appendleft", "extend", "insert")
                 and isinstance(n.value, ast.Attribute) and n.value.attr == "errors")
        counts = (isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "len" and n.args
                  and isinstance(n.args[0], ast.Attribute) and n.args[0].attr == "errors")
        if grows or counts:
            out.append(n.lineno)
    return out


def test_every_service_keeps_its_errors_through_the_one_helper():
    from pathlib import Path
    services = Path(__file__).resolve().parent.parent / "services"
    wrong = {p.name: lines for p in sorted(services.glob("*.py")) if (lines := own_error_keeping(p.read_text()))}
    assert not wrong, f"keep errors with svc.note_error (the latest Service.ERRORS), not by hand: {wrong}"
    # the check sees what it looks for: the action mapper's old cap, which kept the first 50
    assert own_error_keeping("if len(svc.errors) < 50:\n    svc.errors.append(msg)\n") == [1, 2]


@pytest.mark.bus
def test_a_service_keeps_its_latest_errors_and_shows_the_last_ten(endpoint):
    import argparse

    import zenoh

    from services import runtime
    router = zenoh.open(runtime.zenoh_config("router", listen=[endpoint]))
    try:
        args = runtime.add_common_args(argparse.ArgumentParser()).parse_args(
            ["--robot", "probe7", "--instance", "x", "--connect", endpoint, "--heartbeat", "0"])
        svc = runtime.Service("probe", args)
        try:
            n = runtime.Service.ERRORS
            assert n == 50
            for i in range(n + 20):
                svc.note_error(f"error {i}")
            assert list(svc.errors) == [f"error {i}" for i in range(20, n + 20)]
            assert svc.status()["errors"] == [f"error {i}" for i in range(n + 10, n + 20)]
        finally:
            svc.close()
    finally:
        router.close()
