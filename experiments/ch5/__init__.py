"""Thesis chapter 5, the action mapper: explore (random exploration of both robots, over the bus),
migrate (the whole migration in one command, docs/chapter5.md, written by chapter5_report). The
mapper methods themselves are library code: learning/mappers.py."""
