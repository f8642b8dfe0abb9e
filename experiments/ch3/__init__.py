"""Thesis chapter 3, learning from demonstration: demos (the defined controller drives, over the
bus, to MCAP), lfd (training, evaluation, docs/chapter3.md; its training kit in lfd_kit)."""
