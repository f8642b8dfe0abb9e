"""The thesis's procedures by chapter, the studies beyond it apart, and the whole on top.

  common/   what every procedure shares: evaluate (closed loop on one pool of processes), tables
            (the one table renderer and the one doc patcher), figures, shipping (a chosen model)
  ch3/      demos, lfd (+ lfd_kit, its training kit): learning from demonstration, docs/chapter3.md
  ch4/      calibrate, adapt: the input adapters, docs/chapter4.md
  ch5/      explore, migrate (+ chapter5_report): the action mappers, docs/chapter5.md (the mapper
            methods are library code, learning/mappers.py)
  beyond/   the studies past the thesis, each its own command and report
  select.py, reproduce.py   on top: every "best" chosen on validation episodes; every stage in order

A module imports its own floor and the ones below (common < ch3 < ch4 < ch5 < beyond < the top);
a chapter imports a study only where it is part of its method and its report says so
(tests/test_layout.py). Procedures may import the product (robograft/) and everything below it;
the product never imports them: the CLI finds their commands through the `robograft.commands`
entry points declared in pyproject.toml.
"""
