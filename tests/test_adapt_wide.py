"""`robograft adapt-wide`: which calibration positions early stopping may hold out, and the
command's refusals (the training and closed-loop choice are the recorded run in
docs/migrations/adapter-wide.json)."""
import pytest

from experiments.beyond.adapt_wide import EMPTY, NEAR_ROW, held_out
from robograft.cli import main

TRAIN = list(range(1, 14))


@pytest.mark.core
@pytest.mark.parametrize("seed", range(6))
def test_held_out_positions_are_far_rows_only_and_fixed_by_the_seed(seed):
    h = held_out(TRAIN, seed)
    assert len(h) == 2 and len(set(h)) == 2
    assert not set(h) & set(NEAR_ROW) and EMPTY not in h
    assert h == held_out(TRAIN, seed)


@pytest.mark.core
def test_held_out_refuses_a_grid_without_enough_far_positions():
    with pytest.raises(ValueError, match="far training positions"):
        held_out([10, 11, 12, 13, 1], 0)


def test_missing_calibration_is_refused(tmp_path, capsys):
    assert main(["adapt-wide", "--calibration", str(tmp_path / "none.mcap"), "--no-progress"]) == 2
    assert "no calibration" in capsys.readouterr().err


def test_unknown_controller_is_refused(tmp_path, capsys):
    cal = tmp_path / "c.mcap"
    cal.write_bytes(b"")
    assert main(["adapt-wide", "--calibration", str(cal), "--controllers", "defined,models/nope", "--no-progress"]) == 2
    assert "models/nope" in capsys.readouterr().err


@pytest.mark.parametrize("flag, value", [("--hidden", "0"), ("--hidden", "x"), ("--hidden", "2000"),
                                         ("--seeds", "-1"), ("--seeds", "a,b"), ("--limit", "0")])
def test_option_errors_name_the_option(option_error, flag, value):
    option_error(["adapt-wide", flag, value], flag)
