"""Per-step inference time of the learned controllers, as the controller service runs them.

Every family is timed through ``services.learned.LearnedController.step`` on a real observation
dict (the detector's output for the first frame of `approach-5`): the model is saved to disk and
loaded back exactly as ``--policy models/NAME`` loads it, and a step includes reading the input
fields out of the observation and building the decision dict. Weights are the families' random
initialisations: inference time does not depend on the values. One thread, interpreter warm.

    from bench.policy import bench_policy; bench_policy()
    python -m bench.policy
"""
from __future__ import annotations

import json
import os
import tempfile
import time

import numpy as np

from bench.stats import summary_us

A5 = ["target.x", "target.y", "target.size", "target.time", "target.visible"]
O5 = ["obstacle.x", "obstacle.y", "obstacle.size", "obstacle.time", "obstacle.visible"]
OUT = ["forward", "turn"]
TARGET_US = 50.0
NETS = (("ffnn", 5), ("ffnn", 10), ("ffnn", 20), ("mffnn", 10), ("rnn", 10), ("esn", 100))


def _random_policy(family: str, size: int, inputs: list[str], seed: int = 0):
    import torch

    from learning import esn
    from learning.data import Normalization
    from learning.nets import MODULES
    from learning.policy import make_policy
    n_in, n_out = len(inputs), len(OUT)
    norm = Normalization(np.zeros(n_in), np.ones(n_in), np.zeros(n_out), np.ones(n_out), 0.01)
    if family == "esn":
        shape = esn.ESNShape(n_in, size, n_out, 10)
        state = esn.init_params(shape, np.random.default_rng(seed))
        state["w_out"] = np.random.default_rng(seed + 1).normal(0, 0.1, state["w_out"].shape)
        arch = {"n_in": n_in, "n_res": size, "n_out": n_out, "washout": 10}
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = MODULES[family](n_in, size, n_out)
        state = {k: v.detach().numpy().copy() for k, v in net.state_dict().items()}
        arch = {"n_in": n_in, "n_hidden": size, "n_out": n_out}
    return make_policy(family, arch, state, inputs, OUT, norm, {"bench": True})


def real_observation() -> dict:
    """The detector's observation of the first frame of approach-5 (a full obs sample body)."""
    from services.detector import Detector
    from sim import scenario
    from sim.episode import Episode
    from sim.robots import make_robot
    bot, cam = make_robot("pioneer")
    ep = Episode(bot, cam)
    ep.reset(next(s for s in scenario.load("approach") if s.name == "approach-5"), 0)
    return Detector("pioneer").step(ep.render(), ep.t)


def _time(fn, obs: dict, n: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn(obs)
    ts = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(obs)
        ts[i] = clock() - t0
    us = ts / 1e3
    return summary_us(us)


def bench_policy(n: int = 20000, warmup: int = 2000) -> dict:
    """{name: {p50_us, p99_us, mean_us}} per family, plus the summed combined controller; the
    FFNNs are held to ``target_us`` (50 us per step)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from learning.policy import make_composite, save_policy
    from services.learned import LearnedController
    obs = real_observation()
    out: dict = {"target_us": TARGET_US, "steps": n, "via": "services.learned.LearnedController.step",
                 "observation": {k: obs[k] for k in ("target", "obstacle")}}
    with tempfile.TemporaryDirectory() as d:
        policies = {f"{'FFNN' if f == 'ffnn' else 'mFFNN' if f == 'mffnn' else f.upper()}-{h}": _random_policy(f, h, A5)
                    for f, h in NETS}
        policies["combined (FFNN-10 + FFNN-10, sum)"] = make_composite(
            "sum", [_random_policy("ffnn", 10, A5), _random_policy("ffnn", 10, O5, seed=1)], A5 + O5, OUT)
        for name, pol in policies.items():
            stem = os.path.join(d, name.split()[0].replace("(", ""))
            save_policy(pol, stem)
            ctl = LearnedController(stem)
            ctl.reset()
            r = _time(ctl.step, obs, n, warmup)
            raw = _time(lambda o, p=ctl.policy, x=np.zeros(len(ctl.fields)): p.step(x), obs, n // 4, warmup // 4)
            r["policy_step_p50_us"] = raw["p50_us"]
            out[name] = r
    ffnn = [v["p50_us"] for k, v in out.items() if k.startswith(("FFNN", "mFFNN"))]
    out["ffnn_p50_within_target"] = bool(max(ffnn) <= TARGET_US)
    return out


if __name__ == "__main__":
    print(json.dumps(bench_policy(), indent=1))
