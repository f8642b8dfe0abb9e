"""Regenerate the shipped scenario sets: python -m sim.scenarios.generate

approach  the 9-position grid of thesis figure 3.1: 3 x 3 positions 35 cm apart, each
          facing the target (numbered 1-9 from the far left, row by row towards it).
avoid     the obstacle presented ahead from various distances and sides, the target
          behind the robot (out of view): the avoid demonstrations of 3.3.2.
combined  the obstacle between start and target (figure 3.7), from 9 starts, jittered.
combined_val / combined_report
          the combined set's starts and ball moved at random, two disjoint draws: the
          first chooses "best" models (chapters 3-5), the second is the one rates are reported on.
combined_fresh
          a third draw (100 starts), for reports only: the fair score's check on starts that
          no one has looked at (robograft fairscore --scenarios combined_fresh).
approach_val / approach_report, avoid_val / avoid_report
          the same for the approach grid and the avoid presentations (moved at random, two
          disjoint draws with their own seeds).

The demonstration sets of thesis chapter 3 (`robograft demos`, experiments/ch3/demos.py):

avoid_demo_train / avoid_demo_test
          the avoid demonstrations of 3.3.2 (table 3.3): the ball presented ahead of the
          standing robot from various distances and on both sides, one set for training and
          a disjoint one (other distances and offsets) for testing. The robot only turns.
approach_ext_train / approach_ext_test
          the extended approach demonstrations of 3.3 "Combining behaviours": the target
          taken out of the view through the left and the right side of the image. The world
          is static, so the `presenter` script (services/presenter.py) swings the robot away
          instead, i.e. the same relative motion; some episodes hold it turned away for 33 s
          so that the 30 s memory runs out, one starts facing away (the target never seen).
avoid_ext_train / avoid_ext_test
          the extended avoid demonstrations: the ball presented from various distances on
          both sides and taken out of the view, so that the 5 s decaying memory shows (see
          avoid_ext below for the two kinds of presentation); afterwards the robot backs away
          slowly so that the time since the ball was seen grows past 5 s. One episode has no
          ball at all.
"""
import json
import math
from pathlib import Path

TARGET = (1.6, 0.0, math.pi)  # stand centre; its face (x = 1.45) points to -x
FACE_X = 1.45
HERE = Path(__file__).parent


def facing(x, y, tx=FACE_X, ty=0.0):
    return round(math.atan2(ty - y, tx - x), 4)


def approach():
    out, k = [], 1
    for x in (-0.35, 0.0, 0.35):  # far row first
        for y in (0.35, 0.0, -0.35):  # left to right as the robot sees it
            out.append({"name": f"approach-{k}", "start": [x, y, facing(x, y)], "target": list(TARGET),
                        "obstacle": None, "seed": 100 + k, "timeout_s": 40.0})
            k += 1
    return out


def avoid():
    out, k = [], 1
    for d in (0.9, 1.3, 1.8):
        for side in (-0.25, -0.1, 0.1, 0.25):
            out.append({"name": f"avoid-{k}", "start": [0.0, 0.0, math.pi], "target": list(TARGET),
                        "obstacle": [round(-d, 3), side], "seed": 200 + k, "timeout_s": 15.0})
            k += 1
    return out


def combined():
    """One obstacle-target configuration (figure 3.7), the robot started from 9 places in
    front of it, 1.0-1.6 m from the ball; each episode's start is jittered (8 cm, 0.08 rad)
    so that seeded episodes sample the neighbourhood of each start (thesis 3.4.3: "30
    times each from various positions in front of the obstacle-target configuration")."""
    out, k = [], 1
    obstacle = [0.75, 0.05]
    for x in (-0.85, -0.55, -0.25):
        for y in (-0.3, 0.0, 0.3):
            out.append({"name": f"combined-{k}", "start": [x, y, facing(x, y)], "target": list(TARGET),
                        "obstacle": obstacle, "seed": 300 + k, "timeout_s": 45.0, "start_jitter": [0.08, 0.08]})
            k += 1
    return out


def combined_moved(n: int, seed: int, prefix: str, seed0: int):
    """The combined set's starts and obstacle moved at random: each of `n` scenarios takes one
    of the 9 starts, moved by up to 0.25 m (x and y) and 20 deg of heading, and the ball moved
    by up to 0.1 m. Validation (`combined_val`, selection only) and report
    (`combined_report`, reported rates only) sets come from different seeds, so no rate is
    measured on a start that chose a model."""
    import random
    rng = random.Random(seed)
    base = combined()
    out = []
    for k in range(1, n + 1):
        b = base[(k - 1) % len(base)]
        x, y, h = b["start"]
        x, y = x + rng.uniform(-0.25, 0.25), y + rng.uniform(-0.25, 0.25)
        h = facing(x, y) + math.radians(rng.uniform(-20, 20))
        ox, oy = b["obstacle"]
        out.append({"name": f"{prefix}-{k}", "start": [round(x, 3), round(y, 3), round(h, 4)],
                    "target": list(TARGET), "obstacle": [round(ox + rng.uniform(-0.1, 0.1), 3),
                                                         round(oy + rng.uniform(-0.1, 0.1), 3)],
                    "seed": seed0 + k, "timeout_s": 45.0, "start_jitter": [0.08, 0.08]})
    return out


def combined_val():
    return combined_moved(20, 11, "combined-val", 7000)


def combined_report():
    return combined_moved(40, 23, "combined-report", 8000)


def combined_fresh():
    """A second report set drawn afresh (seed 37, written once and never tuned on): 100 starts,
    so that a row's rate leans on many starts rather than on many seeds of few (the start moves
    a rate more than the seed does). Only reported, never used by a choice."""
    return combined_moved(100, 37, "combined-fresh", 9000)


def approach_moved(n: int, seed: int, prefix: str, seed0: int):
    """The 9 approach positions moved at random (up to 0.12 m in x and y, 15 deg of heading
    off facing the target): `approach_val` chooses, `approach_report` reports (disjoint draws
    and seeds, as combined_val / combined_report)."""
    import random
    rng = random.Random(seed)
    base = approach()
    out = []
    for k in range(1, n + 1):
        x, y, _ = base[(k - 1) % len(base)]["start"]
        x, y = x + rng.uniform(-0.12, 0.12), y + rng.uniform(-0.12, 0.12)
        h = facing(x, y) + math.radians(rng.uniform(-15, 15))
        out.append({"name": f"{prefix}-{k}", "start": [round(x, 3), round(y, 3), round(h, 4)],
                    "target": list(TARGET), "obstacle": None, "seed": seed0 + k, "timeout_s": 40.0})
    return out


def approach_val():
    return approach_moved(18, 31, "approach-val", 7100)


def approach_report():
    return approach_moved(40, 37, "approach-report", 8100)


def avoid_moved(n: int, seed: int, prefix: str, seed0: int):
    """The avoid presentations moved at random (ball 0.8-2.0 m ahead, up to 0.3 m aside):
    `avoid_val` chooses, `avoid_report` reports."""
    import random
    rng = random.Random(seed)
    return [{"name": f"{prefix}-{k}", "start": [0.0, 0.0, math.pi], "target": list(TARGET),
             "obstacle": [round(-rng.uniform(0.8, 2.0), 3), round(rng.uniform(-0.3, 0.3), 3)],
             "seed": seed0 + k, "timeout_s": 15.0} for k in range(1, n + 1)]


def avoid_val():
    return avoid_moved(18, 41, "avoid-val", 7200)


def avoid_report():
    return avoid_moved(40, 43, "avoid-report", 8200)


# Validation / report pairs: a test holds their starts and episode seeds disjoint.
VAL_REPORT = (("combined_val", "combined_report"), ("approach_val", "approach_report"), ("avoid_val", "avoid_report"))


def avoid_demo(distances, sides, seed0, prefix):
    out, k = [], 1
    for d in distances:
        for side in sides:
            out.append({"name": f"{prefix}-{k}", "start": [0.0, 0.0, math.pi], "target": list(TARGET),
                        "obstacle": [round(-d, 3), side], "seed": seed0 + k, "timeout_s": 15.0})
            k += 1
    return out


def avoid_demo_train():
    return avoid_demo((0.7, 0.85, 1.0, 1.2, 1.45, 1.75, 2.1), (-0.3, -0.18, -0.06, 0.06, 0.18, 0.3), 400,
                      "avoid-train")


def avoid_demo_test():
    return avoid_demo((0.78, 1.1, 1.6, 1.9), (-0.26, -0.14, -0.03, 0.03, 0.14, 0.26), 450, "avoid-test")


def _swings(first_dir, t0, w=1.2):
    """Two swings on the spot: the target leaves the view through one side, the demonstrator
    finds it again, then through the other side."""
    return [{"from": t0, "to": round(t0 + 0.8, 1), "v": 0.0, "w": first_dir * w},
            {"from": round(t0 + 2.4, 1), "to": round(t0 + 3.1, 1), "v": 0.0, "w": -first_dir * w}]


def _hold(direction, t0=1.0):
    """Swing the target out of view, keep it out (slowly turning on) for 33 s, let go."""
    return [{"from": t0, "to": round(t0 + 0.7, 1), "w": direction * 1.2},
            {"from": round(t0 + 0.7, 1), "to": 33.0, "v": 0.0, "w": direction * 0.1}]


def approach_ext(swings, holds, never, seed0, prefix):
    out, k = [], 1

    def add(x, y, heading, script, timeout):
        nonlocal k
        out.append({"name": f"{prefix}-{k}", "start": [x, y, heading], "target": list(TARGET), "obstacle": None,
                    "seed": seed0 + k, "timeout_s": timeout, "presenter": script})
        k += 1
    for (x, y), d, t0 in swings:
        add(x, y, facing(x, y), _swings(d, t0), 40.0)
    for (x, y), d in holds:
        add(x, y, facing(x, y), _hold(d), 45.0)
    for (x, y) in never:
        add(x, y, round(facing(x, y) + math.pi, 4), [], 10.0)
    return out


def approach_ext_train():
    # w < 0 turns the robot right: the target leaves the view through the left side.
    swings = [((-0.35, 0.35), -1, 0.8), ((-0.35, -0.35), 1, 1.2), ((0.0, 0.0), -1, 1.0),
              ((0.35, 0.35), 1, 0.9), ((0.35, -0.35), -1, 1.4), ((-0.35, 0.0), 1, 1.0)]
    return approach_ext(swings, [((-0.35, 0.0), -1), ((0.35, 0.0), 1)], [(0.0, 0.0)], 500, "approach-ext-train")


def approach_ext_test():
    swings = [((0.0, 0.35), 1, 1.0), ((0.0, -0.35), -1, 1.1), ((0.35, 0.0), -1, 0.9)]
    return approach_ext(swings, [((0.0, 0.0), 1)], [(0.35, 0.0)], 550, "approach-ext-test")


def avoid_ext(presentations, seed0, prefix):
    """Ball at (-d, side) ahead of the robot (at the origin, facing -x). Two kinds of
    presentation, as a person would hold the ball:

    carry  the ball brought quickly straight at the robot (the robot carried at 0.6 m/s, its
           turning held) until it is about 0.4 m away: it leaves the view through the bottom
           of the image near the middle, within a tick or two, so the last blob the detector
           holds is often still large and the remembered turn, and its 5 s decay, show;
    swing  the robot carried closer, then swung away fast in the direction the demonstrator
           already turns: the ball leaves through the side of the image, where the turn
           (1 - |x|) and so the memory are weak.

    Afterwards the demonstrator turns the robot (its memory) while the presenter backs it
    away slowly (0.04 m/s), which keeps the episode going (a robot standing still with no
    target in view ends as 'lost') until the time since the ball was seen is well past 5 s."""
    out, k = [], 1
    for d, side, kind in presentations:
        if kind == "carry":
            tc = round((d - 0.6) / 0.6 + 0.1, 1)
            script = [{"from": 0.0, "to": tc, "v": 0.6, "w": 0.0}]
        else:
            tc = round((d - 0.65) / 0.25, 1)
            # Ball on the robot's right (y > 0 here) is at image x > 0: the demonstrator turns
            # left (w > 0); the swing goes the same way, faster.
            script = [{"from": 0.0, "to": tc, "v": 0.25},
                      {"from": tc, "to": round(tc + 0.4, 1), "v": 0.0, "w": 1.8 if side > 0 else -1.8}]
            tc = round(tc + 0.4, 1)
        script.append({"from": tc, "to": 14.5, "v": -0.04})
        out.append({"name": f"{prefix}-{k}", "start": [0.0, 0.0, math.pi], "target": list(TARGET),
                    "obstacle": [round(-d, 3), side], "seed": seed0 + k, "timeout_s": 15.0, "presenter": script})
        k += 1
    out.append({"name": f"{prefix}-{k}", "start": [0.0, 0.0, math.pi], "target": list(TARGET), "obstacle": None,
                "seed": seed0 + k, "timeout_s": 8.0, "presenter": [{"from": 0.0, "to": 8.0, "v": -0.04}]})
    return out


def avoid_ext_train():
    pres = [(d, side, "carry") for d in (1.0, 1.4) for side in (-0.2, -0.1, -0.03, 0.03, 0.1, 0.2)]
    pres += [(d, side, "swing") for d in (1.1, 1.5) for side in (-0.3, 0.3)]
    return avoid_ext(pres, 600, "avoid-ext-train")


def avoid_ext_test():
    pres = [(1.2, side, "carry") for side in (-0.15, -0.06, 0.06, 0.15)]
    pres += [(1.3, side, "swing") for side in (-0.25, 0.25)]
    return avoid_ext(pres, 650, "avoid-ext-test")


SETS = (("approach", approach), ("avoid", avoid), ("combined", combined),
        ("combined_val", combined_val), ("combined_report", combined_report), ("combined_fresh", combined_fresh),
        ("approach_val", approach_val), ("approach_report", approach_report),
        ("avoid_val", avoid_val), ("avoid_report", avoid_report),
        ("avoid_demo_train", avoid_demo_train), ("avoid_demo_test", avoid_demo_test),
        ("approach_ext_train", approach_ext_train), ("approach_ext_test", approach_ext_test),
        ("avoid_ext_train", avoid_ext_train), ("avoid_ext_test", avoid_ext_test))


if __name__ == "__main__":
    for name, fn in SETS:
        (HERE / f"{name}.json").write_text(json.dumps({"scenarios": fn()}, indent=1) + "\n")
        print("wrote", HERE / f"{name}.json")
