"""Episode statistics: success rates with 95 % Wilson intervals, mean time to completion."""
from __future__ import annotations

import math
from collections import OrderedDict


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion k/n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def summarise(results: list[dict]) -> OrderedDict:
    """Per scenario and 'all': episodes, successes, rate, CI, mean time, outcome counts."""
    groups: OrderedDict = OrderedDict()
    for r in results:
        groups.setdefault(r["scenario"], []).append(r)
    groups["all"] = list(results)
    out = OrderedDict()
    for name, rs in groups.items():
        n = len(rs)
        ok = [r for r in rs if r["outcome"] == "success"]
        lo, hi = wilson(len(ok), n)
        times = [r["time_s"] for r in ok]
        counts = {o: sum(1 for r in rs if r["outcome"] == o) for o in ("success", "crash", "lost", "timeout")}
        out[name] = {"episodes": n, "successes": len(ok), "rate": len(ok) / n if n else 0.0, "ci95": [lo, hi],
                     "mean_time_s": (sum(times) / len(times)) if times else None, "outcomes": counts,
                     # Episodes in which the robot stood for a missing command, or a service was
                     # restarted: counted beside the rate, so that they are not silently in it.
                     "with_cmd_timeouts": sum(1 for r in rs if r.get("cmd_timeouts", 0) > 0),
                     "with_restarts": sum(1 for r in rs if r.get("holds", 0) > 0)}
    return out


def disturbance_note(summary: dict) -> str:
    """One line: how many episodes had a command timeout (lockstep over the bus) or a held tick
    (a service restarted), and which scenarios, so a reader can tell them from the pipeline's own."""
    a = summary["all"]
    parts = []
    for k, what in (("with_cmd_timeouts", "had a cmd_timeout (the robot stood for a missing command)"),
                    ("with_restarts", "held a tick while a service restarted")):
        n = a.get(k, 0)
        where = [name for name, s in summary.items() if name != "all" and s.get(k, 0)]
        parts.append(f"{n} of {a['episodes']} episode(s) {what}" + (f": {', '.join(where)}" if where else ""))
    return "; ".join(parts)


def format_table(summary: dict, title: str = "") -> str:
    lines = []
    if title:
        lines.append(title)
    lines.append(f"{'scenario':<16} {'episodes':>8} {'success':>8} {'rate':>6} {'95% CI':>15} {'mean t (s)':>10}  crash/lost/timeout")
    for name, s in summary.items():
        t = "-" if s["mean_time_s"] is None else f"{s['mean_time_s']:.1f}"
        o = s["outcomes"]
        ci = f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]"
        lines.append(f"{name:<16} {s['episodes']:>8} {s['successes']:>8} {s['rate']:>6.2f} {ci:>15} {t:>10}  "
                     f"{o['crash']}/{o['lost']}/{o['timeout']}")
    return "\n".join(lines)
