"""The bench's one summary of a sample of timings: p50, p99, mean and n, in microseconds."""
from __future__ import annotations

import numpy as np


def summary_us(us, digits: int = 2) -> dict:
    """{"p50_us", "p99_us", "mean_us", "n"} of timings given in microseconds (NaN when empty)."""
    a = np.asarray(us, dtype=np.float64)
    if a.size == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "mean_us": float("nan"), "n": 0}
    return {"p50_us": round(float(np.percentile(a, 50)), digits), "p99_us": round(float(np.percentile(a, 99)), digits),
            "mean_us": round(float(a.mean()), digits), "n": int(a.size)}


def stats_us(ns) -> dict:
    """{"p50", "p99", "n", "mean", "max"} in microseconds of timings given in nanoseconds."""
    a = np.asarray(ns, dtype=np.float64) / 1e3
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "n": 0, "mean": float("nan"), "max": float("nan")}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": int(a.size),
            "mean": float(a.mean()), "max": float(a.max())}
