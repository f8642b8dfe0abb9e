"""The benchmarks of `make bench` and their report (docs/benchmarks.md).

bench/run.py is the runner and the report: zenoh hops, codec costs, dora, the stack in
lockstep and realtime; bench/nao.py, bench/policy.py and bench/swap.py are the hooks it
calls. Benchmarks may import anything of ours; nothing imports them but tests.
"""
