"""The Nao's learned action mapper per step: decision -> Nao API command.

  from bench.mapper import bench_mapper; bench_mapper()
  python -m bench.mapper

Times `NaoLearnedMapper.step` (the action_mapper service's whole per-sample work besides
decode/encode) over a few thousand decisions, for a mapper trained here on synthetic
exploration-like pairs (ffnn-10, the trainer's default size: the cost does not depend on what
it learned) and saved and loaded the way `models/mapper-*` are; the modelled baseline beside it
for scale, and the shipped learned mappers (models/mapper-via-*). Target: median <= 50 us per
step, for the slowest of them.
"""
from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.stats import summary_us

TARGET_US = 50.0
SHIPPED = ("mapper-via-wide", "mapper-via-geometric", "mapper-via-memory")


def _train(stem: Path, hidden: int = 10) -> Path:
    from learning.policy import save_policy
    from learning.train import TrainConfig, train_policy
    from services.action_mapper import MAPPER_INPUTS, NAO_API
    rng = np.random.default_rng(0)

    def demos(n, first):
        out = []
        for i in range(n):
            X = rng.uniform(-1.2, 1.2, (50, 2))
            Y = np.stack([np.tanh(1.5 * X[:, 0]), 0.2 * X[:, 1], np.clip(X[:, 1], -1, 1)], 1)
            out.append({"demo": first + i, "X": X, "Y": Y})
        return out
    res = train_policy(demos(4, 0), demos(1, 100), input_fields=MAPPER_INPUTS, output_fields=NAO_API,
                       config=TrainConfig(family="ffnn", hidden=hidden, epochs=5, progress=False))
    save_policy(res.policy, stem, {"mapper": {"method": "bench-synthetic", "selected_on": "test"}})
    return stem


def _time(core, decisions: list[dict], steps: int) -> dict:
    for d in decisions[:100]:  # warm up
        core.step(d)
    us = []
    for i in range(steps):
        d = decisions[i % len(decisions)]
        t = time.perf_counter_ns()
        core.step(d)
        us.append((time.perf_counter_ns() - t) / 1e3)
    return summary_us(us)


def bench_mapper(steps: int = 5000) -> dict:
    from services.action_mapper import NaoLearnedMapper, NaoModelledMapper
    rng = np.random.default_rng(1)
    decisions = [{"forward": float(f), "turn": float(t)} for f, t in rng.uniform(-1.5, 1.5, (512, 2))]
    with tempfile.TemporaryDirectory(prefix="bench-mapper-") as d:
        learned = NaoLearnedMapper(_train(Path(d) / "mapper-bench"))
    out = {"name": "mapper", "learned": _time(learned, decisions, steps),
           "modelled": _time(NaoModelledMapper(), decisions, steps),
           "model": f"ffnn-{learned.policy.arch['n_hidden']} trained on synthetic pairs", "target_us": TARGET_US}
    # The shipped learned mappers beside it, each as the service loads it (a linear reach map,
    # an FFNN effect converter): what a user's stack runs.
    from services.learned import model_exists
    shipped = {name: _time(NaoLearnedMapper(f"models/{name}"), decisions, steps)
               for name in SHIPPED if model_exists(f"models/{name}")}
    if shipped:
        out["shipped"] = shipped
    out["us_per_step_learned"] = max([out["learned"]["p50_us"]] + [v["p50_us"] for v in shipped.values()])
    out["meets_target"] = out["us_per_step_learned"] <= TARGET_US
    return out


if __name__ == "__main__":
    print(json.dumps(bench_mapper(), indent=1))
