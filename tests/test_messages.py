"""What commands print says the truth and points only at things that exist (issue 22):
migrate's shipped mapper, `ps -v` on a recorder, the `scenarios` listing, a run's recording
size, `runs` columns, `--secure`'s files, Ctrl-C's one line."""
from __future__ import annotations

from pathlib import Path


def test_migrate_says_where_its_mapper_went_and_when_validation_told_nothing_apart():
    from experiments.migrate import shipped_line
    quick = shipped_line(True, Path("recordings/quick/models"), {"effect-2": {"mean_rate": 0.0}, "modelled": {"mean_rate": 0.0}})
    assert "models/mapper-best" not in quick.replace("recordings/quick/models/mapper-best", "")
    assert "copied to recordings/quick/models/mapper-best" in quick and "--mapper recordings/quick/models/mapper-best" in quick
    assert "0 % on validation, so that choice is a tie" in quick
    full = shipped_line(True, Path("models"), {"effect-2": {"mean_rate": 0.4}, "modelled": {"mean_rate": 0.3}})
    assert full == "it is copied to models/mapper-best"
    assert "no learned mapper ships" in shipped_line(False, Path("models"), {"modelled": {"mean_rate": 0.3}})
