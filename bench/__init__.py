"""The benchmarks of `make bench` and their report (docs/benchmarks.md).

bench/run.py is the runner (`python -m bench`): it calls, in order, bench/hops.py (zenoh and
service hops, codec costs, dora's hop), bench/stacks.py (the stack in realtime and lockstep, the
in-process pipeline, the hooks), and bench/report.py (the analysis and docs/benchmarks.md, from
the results alone); bench/harness.py is what they share (configuration, processes, the machine
as measured, the stack observer). bench/nao.py, policy.py, swap.py, mapper.py, recording.py,
load.py, supervise.py and startup.py are the hooks; mutations.py the mutation check; ticks.py
ticks/s per body. Benchmarks may import anything of ours; nothing imports them but tests.
"""
