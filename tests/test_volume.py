"""Table 3.1 at the thesis's volume (issue 10, experiments/beyond/volume.py): the part that decides how
many runs per position the approach grid needs to hold the thesis's 8,254 pairs, its split at
chapter 3's test fraction, and the section written from the results."""
from __future__ import annotations

import math

import pytest

from experiments.beyond import volume
from experiments.beyond.volume import POSITIONS, THESIS_PAIRS, n_test_for, runs_needed


def record_until(per_run, target=THESIS_PAIRS, first=volume.PILOT_RUNS):
    """record -> count -> decide, as volume.record repeats it, with run i of every position giving
    per_run(i) pairs."""
    runs, steps = first, []
    while True:
        pairs = [[per_run(i) for i in range(runs)] for _ in range(POSITIONS)]
        steps.append((runs, sum(map(sum, pairs))))
        nxt = runs_needed(pairs, target)
        if nxt == runs:
            return runs, steps
        assert len(steps) < 20, f"no end: {steps}"
        runs = nxt


def grid(per_position_runs):
    return [list(per_position_runs) for _ in range(POSITIONS)]


def test_chapter_3s_grid_takes_21_runs():
    # chapter 3's 45 demonstrations held 1,983 pairs: at that rate 8,254 take 21 runs a position
    pairs = grid([44] * 5)
    pairs[0][:3] = [45, 45, 45]
    assert sum(map(sum, pairs)) == 1983
    n = runs_needed(pairs)
    assert n == 21 and n * POSITIONS * 1983 / 45 >= THESIS_PAIRS
    assert (n - 1) * POSITIONS * 1983 / 45 < THESIS_PAIRS


@pytest.mark.parametrize("per_run", [lambda i: 44, lambda i: 30 + i % 7, lambda i: 60 - i, lambda i: 50 if i < 5 else 20,
                                     lambda i: 183, lambda i: 200, lambda i: 1000])
def test_the_recorded_runs_reach_the_target_and_not_one_run_less(per_run):
    runs, steps = record_until(per_run)
    assert steps[-1][1] >= THESIS_PAIRS
    assert runs == 1 or sum(per_run(i) for _ in range(POSITIONS) for i in range(runs - 1)) < THESIS_PAIRS


def test_a_reached_target_keeps_the_fewest_runs_that_reach_it():
    assert runs_needed(grid([200] * 5)) == 5          # 9,000 pairs; 4 runs: 7,200
    assert runs_needed(grid([300] * 5)) == 4          # 4 runs: 10,800; 3: 8,100
    assert runs_needed(grid([10]), target=90) == 1


def test_positions_are_counted_apart():
    # one long position does not stand in for the others: every position gets the same runs
    pairs = grid([44] * 5)
    pairs[0] = [400] * 5
    n = runs_needed(pairs)
    total = 5 * 400 + 8 * 5 * 44
    assert n == math.ceil(THESIS_PAIRS / (POSITIONS * total / 45))


def test_test_fraction_is_chapter_3s():
    assert n_test_for(45) == 5 and n_test_for(189) == 21 and n_test_for(9) == 1 and n_test_for(3) == 1


@pytest.mark.parametrize("kw, match", [
    ({"pairs": []}, "no run recorded"),
    ({"pairs": grid([44] * 5)[:8] + [[]]}, "no run recorded"),
    ({"pairs": grid([44] * 5), "target": 0}, "target=0"),
    ({"pairs": grid([44] * 5), "target": -5}, "target=-5"),
    ({"pairs": grid([44] * 5), "target": 8254.0}, "positive integer"),
    ({"pairs": grid([44] * 5), "target": True}, "positive integer"),
    ({"pairs": grid([44] * 5)[:8] + [[44] * 4]}, r"same runs; got \[5, 5, 5, 5, 5, 5, 5, 5, 4\]"),
    ({"pairs": grid([44] * 4 + [0])}, r"got \[0"),
    ({"pairs": grid([44] * 4 + [-3])}, r"got \[-3"),
    ({"pairs": grid([44] * 4 + [math.nan])}, "positive integers"),
    ({"pairs": grid([44] * 4 + [4.5])}, "positive integers"),
    ({"pairs": grid([1] * 5)}, "at most 100"),
])
def test_bad_values_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        runs_needed(**kw)


def test_runs_stay_below_the_evaluation_episodes():
    from experiments.ch3.lfd import APPROACH_EVAL_INDEX
    # 100 runs are episodes 0-99: allowed; one more would reuse evaluation episode 100
    assert runs_needed(grid([10]), target=9000) == APPROACH_EVAL_INDEX
    with pytest.raises(ValueError, match="evaluation episodes"):
        runs_needed(grid([10]), target=9001)


def test_pairs_are_grouped_by_position_in_episode_order():
    demos = [{"scenario": f"approach-{p}", "index": i, "X": [0] * (10 * p + i)} for p in (1, 2) for i in (1, 0)]
    assert volume.by_position(demos) == [[10, 11], [20, 21]]


def test_section_is_computed_from_the_results():
    def s(m, n=3):
        return {"test_mse": m, "sd": 0.0001 if n > 1 else None, "per_seed": [m] * n, "seeds": list(range(n)),
                "lr": [0.05], "best_epochs": [90] * n, "train_mse": m / 2, "train_s": 1.0}
    from experiments.ch3.lfd import THESIS
    nets = {a: {"label": a.upper(), "thesis": THESIS["3.1"].get(a), "shipped": [0.0011, 0.0001],
                "volume": s(0.0008 + 0.0001 * k, 3 if a in volume.FEEDFORWARD else 1),
                "control": s(0.0011, 3 if a in volume.FEEDFORWARD else 1)} for k, a in enumerate(volume.NETS)}
    ds = {"runs_per_position": 21, "demonstrations": 189, "pairs": 8360, "train_demos": 168, "test_demos": 21,
          "train_pairs": 7430, "test_pairs": 930}
    R = {"command": "robograft lfd --thesis-volume", "when": "now", "wall_s": 600, "jobs": 2, "train_task_s": 900,
         "thesis": {"demonstrations": 45, "pairs": 8254, "train_pairs": 6891, "test_pairs": 1363},
         "attempts": [{"runs": 5, "pairs": 1983}, {"runs": 21, "pairs": 8360}],
         "datasets": {"volume": ds, "control": {**ds, "runs_per_position": 5, "demonstrations": 45, "pairs": 1983}},
         "split": {"test_fraction": "5/45"}, "nets": nets}
    text = "\n".join(volume.section(R))
    assert "21 runs x 9 positions = 189 demonstrations, 8,360 pairs" in text
    assert "| FFNN-5 | 0.0033 | 0.0011 ± 0.0001 | 0.0011 ± 0.0001 (3) | 0.0008 ± 0.0001 (3) |" in text
    assert "| RNN-5 | 0.0233 | 0.0011 ± 0.0001 | 0.0011 (1) | 0.0014 (1) |" in text
    # five recurrent nets, two sets, two seeds short, 1 s each: (900 + 20) s
    assert "RNN-5, RNN-10, RNN-20, ESN-100, MESN-100 at 1 seed, the others at 3: every net at 3 would have taken " \
           "about 15 min" in text
    assert "the lowest is FFNN-5 at 0.0008; the thesis's lowest, FFNN-5 0.0033, is 4.1x that" in text
