"""What commands print says the truth and points only at things that exist (issue 22):
migrate's shipped mapper, the `scenarios` listing, one scenario by its name, a run's recording
size, `runs` columns, `--secure`'s files. (Elsewhere: `ps -v` on a recorder in
test_recorder_faults.py and test_cli.py, Ctrl-C's one line in test_cli.py, the Nao's mapper
advice in test_mapper_service.py, replay on a .rrd in test_replay.py.)"""
from __future__ import annotations

import re
from pathlib import Path

import pytest


def test_migrate_says_where_its_mapper_went_and_when_validation_told_nothing_apart():
    from experiments.ch5.migrate import shipped_line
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


def _run(root: Path, name: str, mcap: int) -> Path:
    d = root / name
    (d / "logs").mkdir(parents=True)
    (d / "pioneer.mcap").write_bytes(bytes(mcap))
    return d


def test_a_run_says_what_it_recorded_and_runs_keeps_its_columns(tmp_path, capsys):
    from robograft.cli import main
    from robograft.runs import size_note
    rec = tmp_path / "recordings"
    _run(rec, "pioneer-1", 3000)
    long = _run(rec, "nao-20261222-120000-a-very-long-run-name-made-by-hand", 2_000_000)
    (rec / "explore").mkdir()
    (rec / "explore" / "x.mcap").write_bytes(bytes(500))
    assert size_note(long, rec) == (f"recorded: 2.0 MB in {long}; {rec}/ holds 2.0 MB "
                                    "(`robograft runs --clean` removes its 2 finished run(s), 2.0 MB)")
    assert size_note(long) == f"recorded: 2.0 MB in {long}"  # not under recordings/: its directory is not walked
    assert main(["runs", "--recordings", str(rec)]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(str(rec)) or ln.startswith("recording")]
    assert len(lines) == 4
    kind_at = {ln.index(" run ") if " run " in ln else ln.index(" data ") if " data " in ln else ln.index(" kind ")
               for ln in lines}
    assert len(kind_at) == 1, lines  # the kind column starts at one place on every line


@pytest.mark.bus
def test_a_secure_run_says_where_its_credentials_went_and_what_it_recorded(endpoint, tmp_path, capsys):
    """Over the bus, one scenario named on its own (the simulator loads it by name as well)."""
    from robograft.cli import main
    run = tmp_path / "recordings" / "secure-run"
    assert main(["up", "pioneer", "--secure", "--scenarios", "approach-5", "--rerun", "off", "--listen", endpoint,
                 "--run-dir", str(run)]) == 0
    out, err = capsys.readouterr()
    assert f"secure: the run's credentials are in {run}/access/ (mode 0600); an observer reads the bus with " \
           f"{run}/access/observer.json5" in err
    assert (run / "access" / "observer.json5").exists()
    assert re.search(r"^approach-5 +1 +1 ", out, re.M)  # the one scenario, not its set
    assert re.search(rf"^recorded: [\d.]+ [kM]B in {re.escape(str(run))}$", out, re.M)
