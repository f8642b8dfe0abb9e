"""The fast path: detections computed from the scene's geometry (sim.geometric.geometric_blobs,
`Pipeline(render="geometric")`) instead of found in rendered pixels. It is not pixel for pixel
the exact path (which stays the default, and which the bit-identical bus tests hold), so it is
held to a stated tolerance against the exact detector, on the frames of closed-loop episodes and
on random poses, and to the same outcomes in closed loop on the shipped sets.

The tolerance (what `docs/benchmarks.md` section 10 states), per body, measured on these frames:
- whether an object is seen differs on at most VIS_SHARE of the (frame, object) pairs;
- the blob's centre: 99 % within CENTRE_P99_PX pixels (1 px is 1/160 of the observation's x),
  every blob of at least BIG_PX pixels within CENTRE_MAX_PX;
- the blob's area: every blob of at least BIG_PX pixels within AREA_BIG_MAX relative, every smaller
  one within SMALL_AREA_MAX_PX pixels.
Measured here (2026-12-22): visibility differs on at most 0.67 % of the pairs (0.17 % in closed
loop); centres 99 % within 0.87 px, large blobs within 0.93 px in closed loop and 5.1 px on random
poses (a Nao blob cut by the frame's edge); large blobs' areas within 24.7 % (the Nao), 9.9 % (the
Pioneer), 12.4 % (the omni); small ones within 44 px (the shipped Nao migration). The geometric
mask is filled edge pixels included, so its blobs are larger on average: by 0.5 % (Pioneer) to
2.6 % (Nao) on closed-loop frames.
"""
from __future__ import annotations

import numpy as np
import pytest

from robograft.pipeline import Pipeline
from services.detector import Detector
from sim import scenario
from sim.bodies import known_bodies
from sim.geometric import Blobs, geometric_blobs
from sim.world import DETECTED
from tests.test_views import _poses

VIS_SHARE = 0.01
CENTRE_P99_PX = 1.0
CENTRE_MAX_PX = 6.0
SMALL_AREA_MAX_PX = 50
AREA_BIG_MAX = 0.30
BIG_PX = 200
SETS = ("approach", "combined")


def _compare(pairs) -> dict:
    """pairs: (exact blob, geometric blob) per (frame, object) -> the measured differences."""
    vis = sum((a is None) != (b is None) for a, b in pairs)
    both = np.array([(abs(a[0] - b[0]), abs(a[1] - b[1]), abs(b[2] - a[2]) / a[2], a[2]) for a, b in pairs
                     if a is not None and b is not None])
    big = both[both[:, 3] >= BIG_PX]
    return {"pairs": len(pairs), "vis_differs": vis, "seen": len(both), "big": len(big),
            "centre_p99": float(np.percentile(both[:, :2], 99)), "centre_big_max": float(big[:, :2].max()),
            "area_big_max": float(big[:, 2].max()),
            "small_area_max_px": float(max((d[2] * d[3] for d in both if d[3] < BIG_PX), default=0.0))}


def _check(m: dict, where: str) -> None:
    assert m["seen"] > 50 and m["big"] > 10, f"{where}: too few blobs to judge ({m})"
    assert m["vis_differs"] <= VIS_SHARE * m["pairs"], f"{where}: visibility differs too often: {m}"
    assert m["centre_p99"] <= CENTRE_P99_PX, f"{where}: blob centres differ: {m}"
    assert m["centre_big_max"] <= CENTRE_MAX_PX, f"{where}: a large blob's centre differs: {m}"
    assert m["small_area_max_px"] <= SMALL_AREA_MAX_PX, f"{where}: a small blob's area differs: {m}"
    assert m["area_big_max"] <= AREA_BIG_MAX, f"{where}: a large blob's area differs: {m}"


@pytest.mark.parametrize("body", known_bodies())
def test_random_poses_give_the_exact_detections_within_the_tolerance(body):
    det = Detector(body)
    pairs = []
    for i, (ep, pose) in enumerate(_poses(body, 150)):
        cam, bg, objs = ep.camera, ep.world.background, ep.world.objects
        cam.reseed(i)
        exact = det.blobs(cam.views(pose, bg, objs, DETECTED))
        after = cam.rng.bit_generator.state
        cam.reseed(i)
        geo = geometric_blobs(cam, pose, objs, DETECTED, background=bg)
        assert cam.rng.bit_generator.state == after, "the geometric path drew other noise than the exact one"
        got = det.blobs(geo)
        pairs.extend((exact[o], got[o]) for o in DETECTED)
    _check(_compare(pairs), f"{body}, random poses")


ROWS = [  # (body, controller, adapter, mapper, sets): the defined controller on each body, the shipped migration
    ("pioneer", "defined", None, "modelled", SETS),
    ("nao", "defined", "default", "modelled", SETS),
    ("omni", "defined", "default", "modelled", SETS),
    ("nao", "models/controller-best-env", "models/adapter-wide", "models/mapper-via-wide", ("combined",)),
]


def _watch(pipe: Pipeline, pairs: list) -> None:
    """Every tick of an exact pipeline, also the geometric blobs of the same state into `pairs`
    beside the exact detector's (what the episode ran on)."""
    det, ep, step = pipe.detector, pipe.episode, pipe.detector.step

    def both(views, t, joints=None):
        obs = step(views, t, joints)
        got = det.blobs(ep.blobs(noise=False))  # noise=False: the episode's draws stay its own
        pairs.extend((det.last_blobs[o], got[o]) for o in DETECTED)
        return obs
    det.step = both


@pytest.mark.parametrize("row", ROWS, ids=lambda r: f"{r[0]}-{r[1].rsplit('/', 1)[-1]}")
def test_closed_loop_frames_and_outcomes_on_the_shipped_sets(row):
    """The same episodes, exact and geometric. Every tick of the exact run: its detections against
    the geometric ones of the same state, within the tolerance. The outcomes: the same, except
    (measured, and stated in docs/benchmarks.md) two of the Nao's 18 with the defined controller
    through the geometric adapter, where a success becomes a crash (combined-3 and combined-6)."""
    body, ctl, adapter, mapper, sets = row
    kw = {} if adapter is None else {"adapter": adapter}
    outcomes, pairs = {}, []
    for render in ("exact", "geometric"):
        pipe = Pipeline(body, ctl, "combined", mapper=mapper, render=render, **kw)
        if render == "exact":
            _watch(pipe, pairs)
        outcomes[render] = {s.name: pipe.run(s, 0).outcome for name in sets for s in scenario.load(name)}
    _check(_compare(pairs), f"{body}, {ctl}, closed loop")
    differ = {k: (v, outcomes["geometric"][k]) for k, v in outcomes["exact"].items() if outcomes["geometric"][k] != v}
    allowed = {"combined-3", "combined-6"} if (body, ctl) == ("nao", "defined") else set()
    assert set(differ) <= allowed, f"outcomes differ (exact, geometric): {differ}"


def test_a_pipeline_refuses_an_unknown_render():
    with pytest.raises(ValueError, match="render 'fast'.*exact, geometric"):
        Pipeline("pioneer", render="fast")


def test_the_detector_keeps_its_minimum_area_on_geometric_blobs():
    det = Detector("pioneer")
    m = det.profile.min_area_px
    b = Blobs(320, 240, {"target": (10.0, 10.0, m - 1, (9, 9, 2, 2)), "obstacle": (50.0, 60.0, m, (49, 59, 3, 3))})
    got = det.blobs(b)
    assert got["target"] is None and got["obstacle"] == (50.0, 60.0, m, (49, 59, 3, 3))
    obs = det.step(b, 0.0)
    assert obs["target"]["visible"] == 0 and obs["obstacle"]["visible"] == 1
    assert obs["obstacle"]["x"] == pytest.approx((50.0 - 160) / 160)


def test_the_full_frame_comes_with_the_same_noise_draw():
    pipe = Pipeline("pioneer", render="geometric")
    ep = pipe.episode
    ep.reset(scenario.load("combined")[0], 0)
    state = ep.camera.rng.bit_generator.state
    b = ep.blobs(full=True)
    ep.camera.rng.bit_generator.state = state
    assert np.array_equal(b.frame, ep.render())
