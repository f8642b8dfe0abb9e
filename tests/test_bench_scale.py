"""bench.scale's parts that need no stack: how it reads `up`'s episode lines, its section from a
run's results, and its refusals."""
from __future__ import annotations

import pytest

from bench import scale


def test_the_episode_lines_of_up_are_read_with_their_time():
    m = scale.EPISODE_LINE.match("approach-1     #0  success  5.5 s")
    assert m and m.group(1) == "success" and float(m.group(2)) == 5.5
    assert scale.EPISODE_LINE.match("combined-3 #12 crash 11.0 s").group(1) == "crash"
    assert scale.EPISODE_LINE.match("scenario         episodes  success   rate") is None


def _row(body, render, us):
    return {"body": body, "render": render, "ticks_per_s": 1e6 / us, "passes": [1], "us_per_tick": us,
            "stages_us_per_tick": {"render": us / 2, "detect": us / 4, "physics": us / 4}}


def test_the_section_says_what_was_measured():
    res = {"when": "2026-12-22 15:00",
           "ticks": [_row("pioneer", "exact", 1000.0), _row("pioneer", "geometric", 400.0)],
           "hop": {"n": 300, "hop_us_median": 100.0, "hop_us_p90": 150.0},
           "lockstep": [{"body": "pioneer", "hops": 4,
                         "peer": {"ticks_per_s": 250.0, "vs_inprocess": 0.25, "over_budget": 2.86},
                         "client": {"ticks_per_s": 200.0, "vs_inprocess": 0.2, "over_budget": None}}],
           "rss": [{"body": "pioneer", "total_rss_mb": 800.0, "total_pss_mb": 500.0,
                    "mem_mb": {"services.simulator": (270.0, 180.0), "launcher": (157.0, 100.0)}}],
           "imports": {"python": 10.0, "numpy": 30.0, "torch": 236.0},
           "service_imports": {"services.controller": [], "services.detector": ["numpy", "cv2"]},
           "pool": {"local": {"wall_s": 20.0, "init_s": 0.0, "sweep_s": 19.0, "episodes": 36},
                    "ray": {"wall_s": 55.0, "init_s": 18.0, "sweep_s": 33.0, "episodes": 36}, "same_episodes": True}}
    md = scale.render(res)
    assert md.startswith(scale.BEGIN) and md.rstrip().endswith(scale.END)
    assert "| pioneer | geometric | 2500 |" in md and "| pioneer | exact | 1000 |" in md
    assert "| pioneer | 4 | peer | 250 | 0.25 | 2.86 |" in md and "| pioneer | 4 | client | 200 | 0.20 | - |" in md
    assert "| pioneer | 800 | 500 | simulator 180 (270), launcher 100 (157) |" in md
    assert "numpy +20, torch +206" in md and "`services.controller` none" in md
    assert "Same episodes: yes" in md and "| ray | 55.0 | 18.0 | 33.0 |" in md
    assert "not measured in this run" in md  # no migrate asked for


def test_bad_arguments_are_refused(capsys):
    with pytest.raises(SystemExit):
        scale.main(["--skip", "lockstep,bogus"])
    assert "--skip bogus" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        scale.main(["--passes", "0"])
    assert "--passes and --pool-episodes must be >= 1" in capsys.readouterr().err
