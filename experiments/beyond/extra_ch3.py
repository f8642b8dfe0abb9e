"""Issue 10 item 2, the thesis's chapter 3 nets not in docs/chapter3.md's run: mRNN 5/10/20,
ESN 50/200 and mESN 50/100/200 (one reservoir per output, thesis 2.3), seed 0, the thesis's
settings (experiments/ch3/lfd.train_arch), on the approach demonstrations made in-process (the
defined controller from the 9 positions, 5 runs each: the same episodes `robograft demos`
records over the bus, tests/test_stack.py holding bus and in-process runs together), split as
chapter 3 (test: approach-3#1, -3#3, -5#1, -6#1, -7#4). Each net then drives the Pioneer from
the 9 positions once (approach.json, evaluation index 100) in-process: how many reach the band.

    python -m experiments.beyond.extra_ch3 [--out docs/chapter3-extra.json]

Results are written after every net.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

ARCHS = ("mrnn-5", "mesn-100", "mrnn-10", "mrnn-20", "esn-50", "mesn-50", "esn-200", "mesn-200")
TEST_IDS = ("approach-3#1", "approach-3#3", "approach-5#1", "approach-6#1", "approach-7#4")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="docs/chapter3-extra.json")
    p.add_argument("--work", default="recordings/extra_ch3")
    p.add_argument("--archs", default=",".join(ARCHS))
    a = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch
    torch.set_num_threads(1)
    from experiments.common.figures import approach_demos
    from experiments.ch3.lfd import A4, APPROACH_EVAL_INDEX, _plan, evaluate, label, save, train_arch
    out, work = Path(a.out), Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    R = json.loads(out.read_text()) if out.exists() else {"nets": {}}
    t0 = time.monotonic()
    demos = approach_demos(5)
    test = [d for d in demos if d["demo"] in TEST_IDS]
    train = [d for d in demos if d["demo"] not in TEST_IDS]
    R["demos"] = {"train": len(train), "test": len(test), "train_pairs": sum(len(d["X"]) for d in train),
                  "test_pairs": sum(len(d["X"]) for d in test), "made_s": round(time.monotonic() - t0, 1)}
    for arch in a.archs.split(","):
        if arch in R["nets"]:
            continue
        t = time.monotonic()
        fam = arch.split("-")[0].lstrip("m") if arch.startswith(("mrnn", "mesn")) else arch.split("-")[0]
        r = train_arch(arch, train, test, A4, seed=0, epochs=1000 if fam == "esn" else 100)
        stem = save(r["policy"], work / f"approach-{arch}", {"behaviour": "approach"})
        runs = evaluate(stem, "approach", _plan("approach", [APPROACH_EVAL_INDEX]))
        R["nets"][arch] = {"label": label(arch), "test_mse": r["test_mse"], "train_mse": r["train_mse"],
                           "best_epoch": r.get("best_epoch"), "best_epochs": r["policy"].meta.get("best_epochs"),
                           "lr": r.get("lr"), "train_s": round(r["train_s"], 1),
                           "reached_band": sum(x.outcome == "success" for x in runs), "runs": len(runs),
                           "mean_time_s": (sum(x.time_s for x in runs if x.outcome == "success")
                                           / max(1, sum(x.outcome == "success" for x in runs))),
                           "wall_s": round(time.monotonic() - t, 1)}
        out.write_text(json.dumps(R, indent=1) + "\n")
        print(arch, R["nets"][arch], flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
