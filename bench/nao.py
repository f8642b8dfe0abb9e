"""How fast the Nao simulation runs in-process on one core, and what the time goes to.

A step is one control tick (0.1 s of sim time): the walk engine and head over 6 physics
sub-steps, and one camera frame rendered from the head. The robot walks a fixed script
(forward, strafe, turn, standing) so that every part of the gait is exercised. Measured
settings: the Nao's camera as shipped (320x240 with its slight barrel distortion), the
same without distortion (no remap), 160x120 without distortion, and the body alone (no
rendering). With `detect=True` the Nao's detector runs on every frame as well, as in the
Gymnasium env. `cv2.setNumThreads(1)` and the process pinned to one CPU make it one core.

    from bench.nao import bench_nao; bench_nao()
    python -m bench.nao
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import cv2

SCRIPT = [({"forward": 1.0}, 20), ({"strafe": 1.0}, 10), ({"turn": 0.6, "forward": 0.5}, 10), ({}, 10)]


def _episode(camera_cfg):
    from sim.episode import Episode, JudgeConfig
    from sim.nao import Nao
    from sim.scenario import Scenario
    from sim.world import WorldConfig
    ep = Episode(Nao(), camera_cfg, WorldConfig(start_jitter=(0.0, 0.0)), JudgeConfig(stop_s=1e9, lost_s=1e9))
    ep.reset(Scenario("bench", (-1.8, 0.0, 0.0), (1.6, 0.0, math.pi), (0.2, -0.4), 0, 3599.0))
    return ep


def _run(camera_cfg, steps: int, render: bool, detect: bool) -> dict:
    from services.detector import Detector
    ep = _episode(camera_cfg)
    det = Detector("nao") if detect else None
    plan = [c for c, n in SCRIPT for _ in range(n)]
    t_sim = t_render = t_detect = 0.0
    n = 0
    t0 = time.perf_counter()
    while n < steps:
        if ep.outcome is not None:
            ep = _episode(camera_cfg)
        a = time.perf_counter()
        if render:
            img = ep.render()
            b = time.perf_counter()
            t_render += b - a
            if det is not None:
                det.step(img, ep.t, ep.robot.joints())
                t_detect += time.perf_counter() - b
        a = time.perf_counter()
        ep.step(plan[n % len(plan)])
        t_sim += time.perf_counter() - a
        n += 1
    wall = time.perf_counter() - t0
    return {"steps": n, "steps_per_s": round(n / wall, 1), "us_per_step": round(wall / n * 1e6, 1),
            "us_render": round(t_render / n * 1e6, 1), "us_detect": round(t_detect / n * 1e6, 1),
            "us_sim": round(t_sim / n * 1e6, 1)}


def _render_breakdown(camera_cfg, frames: int = 100, rounds: int = 5) -> dict:
    """Where a frame's time goes: rasterising, lens remap, noise, found by switching each
    off; the variants take turns and the fastest round of each counts, so that another
    process on the machine shifts them all alike."""
    from sim.camera import Camera
    ep = _episode(camera_cfg)
    for _ in range(12):
        ep.step({"forward": 1.0})
    pose = ep.robot.camera_pose()
    flat = dataclasses.replace(camera_cfg, k1=0.0, k2=0.0)
    variants = {"full": (Camera(camera_cfg), True), "no_lens": (Camera(flat), True), "bare": (Camera(flat), False)}
    best = {k: float("inf") for k in variants}
    for cam, noise in variants.values():
        cam.render(pose, ep.world.background, ep.world.objects, noise)  # builds the noise bank
    for _ in range(rounds):
        for k, (cam, noise) in variants.items():
            t = time.perf_counter()
            for _ in range(frames):
                cam.render(pose, ep.world.background, ep.world.objects, noise)
            best[k] = min(best[k], (time.perf_counter() - t) / frames * 1e6)
    return {"us_frame": round(best["full"], 1), "us_lens_remap": round(best["full"] - best["no_lens"], 1),
            "us_noise": round(best["no_lens"] - best["bare"], 1), "us_rasterise": round(best["bare"], 1)}


def bench_nao(steps: int = 1000, detect: bool = False, cpu: int | None = None, rounds: int = 3) -> dict:
    """Steps per second of the Nao simulation with rendering, in-process on one core.

    Each setting runs `rounds` times, the settings taking turns, and its fastest round
    counts (as timeit does): another process on this shared machine slows some rounds,
    never speeds one up. Every round starts from a new episode (a new camera), so the
    cost of making one is in the figure."""
    from sim.nao import NAO_CAMERA
    threads = cv2.getNumThreads()
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    cv2.setNumThreads(1)
    if affinity is not None:
        os.sched_setaffinity(0, {cpu if cpu is not None else min(affinity)})
    try:
        settings = {
            "nao_camera_320x240": (NAO_CAMERA, True),
            "320x240_no_distortion": (dataclasses.replace(NAO_CAMERA, k1=0.0, k2=0.0), True),
            "160x120_no_distortion": (dataclasses.replace(NAO_CAMERA, width=160, height=120, k1=0.0, k2=0.0), True),
            "no_rendering": (NAO_CAMERA, False),
        }
        out = {"name": "nao_sim", "unit": "steps/s", "step": "one 0.1 s tick: 6 physics sub-steps + one frame",
               "target_steps_per_s": 1000, "detect": detect, "cores": 1}
        for _ in range(rounds):
            for name, (cfg, render) in settings.items():
                r = _run(cfg, steps, render, detect and render)
                if name not in out or r["steps_per_s"] > out[name]["steps_per_s"]:
                    out[name] = r
        out["rounds"] = rounds
        out["render_breakdown_320x240"] = _render_breakdown(NAO_CAMERA)
        out["render_breakdown_160x120"] = _render_breakdown(dataclasses.replace(NAO_CAMERA, width=160, height=120))
        out["steps_per_s"] = out["nao_camera_320x240"]["steps_per_s"]
        out["meets_target"] = out["steps_per_s"] >= 1000
        return out
    finally:
        cv2.setNumThreads(threads)
        if affinity is not None:
            os.sched_setaffinity(0, affinity)


if __name__ == "__main__":
    print(json.dumps(bench_nao(), indent=1))
    print(json.dumps(bench_nao(detect=True), indent=1))
