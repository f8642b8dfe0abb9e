"""The thesis's procedures, one module per procedure, in the order of the chapters.

  chapter 3  demos.py      demonstrations over the bus (the defined controller drives, to MCAP)
             lfd.py        learning from demonstration: training, evaluation, docs/chapter3.md
  chapter 4  calibrate.py  the calibration positions and sweeps of both robots, to MCAP
             adapt.py      the learned input adapters and docs/chapter4.md
  chapter 5  explore.py    random exploration of both robots, over the bus, to MCAP
             mapper.py     the action mappers learned from exploration
             migrate.py    the whole migration in one command and docs/chapter5.md

Procedures may import the product (robograft/) and everything below it; the product never
imports them: the CLI finds their commands through the `robograft.commands` entry points
declared in pyproject.toml.
"""
