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


def test_the_scenarios_listing_says_what_each_set_exercises(capsys):
    from robograft.cli import main
    assert main(["scenarios"]) == 0
    rows = {line.split()[0]: line.split()[2] for line in capsys.readouterr().out.splitlines()[1:] if line[:1].isalpha()
            and not line.startswith("n:")}
    assert (rows["approach"], rows["avoid"], rows["combined"], rows["combined_val"]) == \
        ("approach", "avoid", "combined", "combined")


def test_one_scenario_by_its_name_is_what_every_scenario_flag_takes():
    """`drive --scenario combined-2` and `--scenarios combined-2` take the same name."""
    from robograft.drive import _scenario
    from robograft.errors import check_scenarios
    from services.presenter import scripts
    from sim.scenario import load
    one = load("combined-2")
    assert [s.name for s in one] == ["combined-2"] and one[0] == [s for s in load("combined") if s.name == "combined-2"][0]
    assert check_scenarios("combined-2") == 1
    assert _scenario("combined-2", None).obstacle == one[0].obstacle
    demo = load("avoid_demo_train")[3].name
    assert scripts(demo, 2) == scripts("avoid_demo_train", 1)[3:4] * 2
