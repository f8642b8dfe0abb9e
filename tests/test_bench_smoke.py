"""`make bench` machinery, on a tiny budget: the service relay hop measures and delivers.

No timing assertions: this machine's latencies are the bench's business, not a test's.
"""
from __future__ import annotations

import math

from bench import report
from bench.harness import BenchConfig, Ctx, Procs, make_templates
from bench.hops import experiment, open_router, variant
from bench.report import analyse


def test_service_relay_hop_delivers_every_sample(tmp_path, endpoint):
    cfg = BenchConfig(n_small=50, n_frame=20, warmup=10)
    ctx = Ctx(cfg, tmp_path, Procs())
    ctx.templates = make_templates(tmp_path)
    ctx.endpoint = endpoint
    router = open_router(ctx.endpoint)
    try:
        res = experiment(ctx, "smoke", "small", [variant("direct", "small"),
                                                        variant("service", "small", via="service")])
    finally:
        ctx.procs.stop_all()
        router.close()
    for name in ("direct", "service"):
        r = res[name]
        assert r["delivered"] == r["expected"] == cfg.warmup + cfg.n_small, r
        lat = r["lat"]
        assert lat["n"] == cfg.n_small
        assert all(math.isfinite(lat[k]) and lat[k] > 0 for k in ("p50", "p99", "mean")), lat
    # The relay is a real service: it decoded, validated and re-published every sample it got.
    assert res["service"]["relay_rejected"] == 0
    assert res["service"]["relay_published"] >= cfg.warmup + cfg.n_small
    assert res["service"]["sub"] == "rg/bench-service/obs_as/pioneer"
    ctx.results["experiments"] = {"service small client": res}
    (hop,) = analyse(ctx)["service"]
    assert math.isfinite(hop["ratio"]) and "bare_chain" not in hop  # no bare relay ran: no figure for it


def test_a_service_hop_row_is_its_median_round():
    """Three rounds of one experiment: the row is the round whose ratio is the median, and
    it carries every round's ratio in the order they ran."""

    def lat(p50):
        return {"p50": p50, "p99": p50 * 2, "mean": p50, "n": 3}

    def rnd(direct_us, chain_us):
        def v(name, us):
            return {"name": name, "payload": "small", "mode": "peer", "lat": lat(us), "delivered": 3, "expected": 3,
                    "by_i": {i: us * 1000 for i in range(3)}}  # ns, as the receiver records them
        return {"direct": v("direct", direct_us), "service": v("service", chain_us)}
    cfg = BenchConfig(skip=frozenset())
    ctx = Ctx(cfg, None, None)
    # hops: 150, 120 and 300 µs over a 100 µs direct hop -> ratios 1.5, 1.2, 3.0
    ctx.results["experiment_runs"] = {"service small peer": [rnd(100, 250), rnd(100, 220), rnd(100, 400)]}
    (row,) = analyse(ctx)["service"]
    assert row["round_ratios"] == [1.5, 1.2, 3.0]
    assert row["ratio"] == 1.5 and not row["ok"]
    assert report._rounds(row) == " (1.50, 1.20, 3.00)"
    assert report._round_spread({"service": [row]}) == " In this run the rounds of one row lie up to 1.80x apart (small, peer)."
    assert report._round_spread({"service": [dict(row, round_ratios=[1.5])]}) == ""  # one round: nothing to say


def test_the_report_describes_the_machine_it_was_measured_on(tmp_path):
    """The page's machine is the results' (cores, load), never a machine written into the code."""
    from bench.harness import machine
    m = machine()
    assert m["cores"] >= 1 and m["cpu"]
    ctx = Ctx(BenchConfig.quick_config(), tmp_path, None)
    ctx.templates = make_templates(tmp_path)
    ctx.results = {"machine": dict(m, cores=7, nice=0), "load": [{"busy_cores": 0.9, "top": []}]}
    page = tmp_path / "benchmarks.md"
    report.write_report(ctx, page)
    text = page.read_text()
    assert "| cores | 7 |" in text
    assert "up to 0.90 of its 7 cores were busy" in text and "The machine has 7 cores" in text
