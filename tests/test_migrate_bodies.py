"""`robograft migrate --to BODY`: chapter 5's procedure onto any declared body with normalised
commands, each part read from the target's declaration. The core pieces here, without the bus
(exploration stacks and positions, the mappers' outputs, the learned mapper by command fields,
the rows, where models go, what is refused); the quick run end to end in
tests/test_migrate_omni.py."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from experiments.ch5 import explore, migrate
from learning import mappers as mapper
from experiments.common.evaluate import Row
from experiments.ch5.explore import Transitions
from services.action_mapper import LearnedMapper, NaoLearnedMapper, SpeedMatchedMapper, make_mapper
from sim.bodies import BODY_DIR, load_body


def test_exploration_reads_the_source_and_the_target_from_their_declarations():
    omni, nao = load_body("omni"), load_body("nao")
    assert explore.actions("pioneer") == ("forward", "turn")  # the source explores its decisions
    assert explore.actions("omni") == omni.command_fields == ("forward", "strafe", "turn")
    assert explore.actions("nao") == nao.command_fields
    assert explore.in_decisions("pioneer") and not explore.in_decisions("omni")
    # a target without a pair count of its own collects the thesis's target's
    cfg = explore.ExploreConfig()
    assert explore.pairs_wanted(cfg, "omni") == cfg.pairs["nao"] == 5770
    assert explore.pairs_wanted(cfg, "pioneer") == 6203
    with pytest.raises(ValueError, match="no pair count for robot 'pioneer'"):
        explore.pairs_wanted(explore.ExploreConfig(pairs={"nao": 10}), "pioneer")
    with pytest.raises(ValueError, match="no exploration for robot 'dog'"):
        explore.actions("dog")
    # each position is a camera distance: the start is the face minus it minus the body's camera offset
    for robot in ("pioneer", "nao", "omni"):
        sc = explore.scenarios(robot, cfg, {0: 10, 3: 10}, {0: 1, 3: 1}, 0)["scenarios"]
        fwd = load_body(robot).config.camera_forward
        assert [s["start"][0] for s in sc] == [round(explore.FACE_X - d - fwd, 4) for d in (0.3, 1.8)], robot
        assert {s["seed"] % 10 for s in sc} == {0 if robot == "pioneer" else 1}
    assert load_body("omni").config.camera_forward != load_body("nao").config.camera_forward


def test_a_body_without_a_hand_written_stack_explores_through_one_derived_from_it(tmp_path):
    from robograft.launcher import load_stack
    assert explore.stack_of("nao", tmp_path) == "explore-nao"  # the thesis's robots keep their stacks
    path = explore.stack_of("omni", tmp_path)
    spec = load_stack(path)  # the launcher's own checks
    names = [s["name"] for s in spec["services"]]
    assert spec["robot"] == "omni"
    assert names == ["recorder", "detector", "adapter", "explorer", "simulator"]  # no head: no gaze
    by = {s["name"]: s for s in spec["services"]}
    for n in ("detector", "adapter", "explorer", "simulator"):
        assert by[n]["args"][by[n]["args"].index("--kind") + 1] == "omni", n
    assert by["adapter"]["args"][:2] == ["--model", "{adapter}"]
    assert by["explorer"]["args"][by["explorer"]["args"].index("--input") + 1] == "obs_as/pioneer"
    sim = by["simulator"]["args"]
    assert "--await" not in sim and sim[sim.index("--require") + 1] == "recorder,detector,adapter,explorer"
    # derived for a body with a head, the gaze runs and the simulator waits for it, as stacks/explore-nao.yaml
    nao = {s["name"]: s for s in explore.explore_stack("nao")["services"]}
    hand = {s["name"] for s in load_stack("explore-nao")["services"]}
    assert set(nao) == hand and "head_cmd" in nao["simulator"]["args"]
    # the source, derived, explores its decisions through its own conversion
    src = [s["name"] for s in explore.explore_stack("pioneer")["services"]]
    assert src == [s["name"] for s in load_stack("explore-pioneer")["services"]]
    # a body file anywhere is told to every service by its path
    body = tmp_path / "wheels.yaml"
    body.write_text((BODY_DIR / "omni.yaml").read_text().replace("name: omni", "name: wheels"))
    spec = explore.explore_stack(str(body))
    assert spec["robot"] == "wheels"
    assert all(s["args"][s["args"].index("--kind") + 1] == str(body.resolve())
               for s in spec["services"] if "--kind" in s["args"])


def _episodes(n_a: int, gain: np.ndarray, n_ep: int, seed: int, robot: str) -> Transitions:
    """Exploration-like transitions: each episode holds random actions 20 ticks each; the target's
    (x, y, size) moves by gain @ a each tick, plus noise."""
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("o", "a", "o2", "position", "episode", "held", "tick")}
    for ep in range(n_ep):
        o = np.array([rng.uniform(-0.3, 0.3), -0.2, 0.1, 1.0])
        for blk in range(4):
            a = rng.normal(0, 0.6, n_a)
            for k in range(20):
                o2 = o.copy()
                o2[:3] += gain @ a * 0.01 + rng.normal(0, 1e-4, 3)
                for name, v in (("o", o), ("a", a), ("o2", o2), ("position", ep % 4), ("episode", ep),
                                ("held", k), ("tick", 20 * blk + k)):
                    rows[name].append(v)
                o = o2
    return Transitions(robot, np.array(rows["o"]), np.array(rows["a"]), np.array(rows["o2"]),
                       np.array(rows["position"]), np.array(rows["episode"]), np.array(rows["held"]),
                       np.array(rows["tick"]))


@pytest.fixture(scope="module")
def omni_mappers(tmp_path_factory):
    """Every method of the chapter trained (tiny budgets) from synthetic Pioneer and omni transitions."""
    P = _episodes(2, np.array([[0.0, -1.0], [0.0, 0.0], [1.0, 0.0]]), 12, 1, "pioneer")
    N = _episodes(3, np.array([[0.0, -0.6, -1.5], [0.0, 0.1, 0.0], [1.3, 0.0, 0.0]]), 12, 2, "omni")
    cfg = mapper.MapperConfig(model_sizes=(3,), model_epochs=3, mapper_sizes=(2,), mapper_epochs=5, effect_epochs=3)
    d = tmp_path_factory.mktemp("omni-mappers")
    out = mapper.train_all(P, N, cfg, d, {"pioneer": "p", "omni": "o"}, progress=False,
                           outputs=load_body("omni").command_fields, target="omni")
    return out, d, (P, N, cfg)


def test_train_all_names_the_mappers_by_the_target_and_its_command_fields(omni_mappers):
    out, d, (P, N, cfg) = omni_mappers
    assert set(mapper.METHODS) <= set(out)
    for method in mapper.METHODS:
        for h, v in out[method]["sizes"].items():
            meta = json.loads(Path(v["model"]).with_suffix(".json").read_text())
            assert Path(v["model"]).parent == d
            assert meta["output_fields"] == ["forward", "strafe", "turn"] and meta["mapper"]["target"] == "omni", method
            core = make_mapper("omni", v["model"])  # every candidate drives the omni
            assert isinstance(core, LearnedMapper) and core.body == "omni"
            cmd = core.step({"forward": 0.5, "turn": -0.3})
            assert cmd["kind"] == "nao" and set(cmd) == {"kind", "forward", "strafe", "turn"}
            assert all(-1 <= cmd[k] <= 1 for k in ("forward", "strafe", "turn"))
    # the change models are named by the bodies
    for method in ("effect", "linear", "reach"):
        assert list(out[method]["change_models"]) == ["pioneer", "omni"], method
    # a target whose transitions do not match its command fields is refused, naming both
    with pytest.raises(ValueError, match="the omni's transitions have 3 action fields, its commands 2"):
        mapper.train_all(P, N, cfg, d / "x", {}, progress=False, outputs=("v", "w"), target="omni")


def test_a_learned_mapper_is_taken_by_the_body_s_command_fields_and_refused_elsewhere(omni_mappers, tmp_path):
    from learning.policy import FieldMismatch
    out, d, _ = omni_mappers
    stem = out["effect"]["sizes"]["2"]["model"]
    # a body file with omni's API, by its path and another name: what decides is its command fields
    body = tmp_path / "wheels.yaml"
    body.write_text((BODY_DIR / "omni.yaml").read_text().replace("name: omni", "name: wheels"))
    with pytest.raises(ValueError, match="was learned for the omni .*this body is the wheels"):
        make_mapper(str(body), stem)  # same fields, but learned for another body
    meta = json.loads(Path(stem).with_suffix(".json").read_text())
    del meta["mapper"]["target"]  # a mapper that does not say its body goes by its fields alone
    (tmp_path / "anon.pt").write_bytes(Path(stem).with_suffix(".pt").read_bytes())
    (tmp_path / "anon.json").write_text(json.dumps(meta))
    m = make_mapper(str(body), tmp_path / "anon")
    assert isinstance(m, LearnedMapper) and m.fields == ["forward", "strafe", "turn"] and m.body == "wheels"
    assert m.step({"forward": 0.2, "turn": 0.1}) == make_mapper("omni", stem).step({"forward": 0.2, "turn": 0.1})
    with pytest.raises(ValueError, match="learned for the omni .*this body is the nao"):
        NaoLearnedMapper(stem)
    with pytest.raises(ValueError, match="fixed original conversion: it takes no model"):
        make_mapper("pioneer", stem)
    with pytest.raises(ValueError, match="learned action mapper drives normalised commands.*v, w"):
        LearnedMapper(stem, "pioneer")
    # outputs other than the body's fields, in its order, are refused naming them
    from tests.test_mapper_service import ffnn
    from learning.policy import save_policy
    save_policy(ffnn(["decision.forward", "decision.turn"], ["forward", "turn"]), tmp_path / "two")
    with pytest.raises(FieldMismatch, match="forward.*turn"):
        make_mapper("omni", tmp_path / "two")
    # no model: the modelled, speed-matched mapper, as before
    assert isinstance(make_mapper("omni"), SpeedMatchedMapper) and isinstance(make_mapper("omni", "modelled"),
                                                                              SpeedMatchedMapper)


def test_the_action_mapper_service_takes_a_model_on_a_body_with_normalised_commands_only():
    from services.action_mapper import _takes_model
    assert _takes_model("omni") and _takes_model("nao") and not _takes_model("pioneer")
    assert not _takes_model("dog")


def test_table_rows_are_named_after_the_target_and_its_models_go_under_its_folder():
    cands = {"effect": "models/omni/mapper-effect-7", "linear": "models/omni/mapper-linear-0"}
    cfg = migrate.MigrateConfig(controllers=("defined",))
    rows = migrate.report_rows(cfg, "geometric", cands["effect"], cands, "omni")
    names = [n for n, _ in rows]
    # through the geometric adapter the baseline is the modelled-mapper row, once
    assert names == ["pioneer_defined", "omni_defined_best", "omni_defined_modelled_mapper", "omni_defined_linear"]
    assert [r for _, r in rows][1:] == [Row("omni", "defined", "geometric", cands["effect"]),
                                        Row("omni", "defined", "geometric", "modelled"),
                                        Row("omni", "defined", "geometric", cands["linear"])]
    # the Nao's rows keep their names by default
    assert [n for n, _ in migrate.report_rows(cfg, "geometric", cands["effect"], cands)][1] == "nao_defined_best"
    assert migrate.target_models(Path("models"), load_body("nao")) == Path("models")
    assert migrate.target_models(Path("models"), load_body("omni")) == Path("models/omni")
    assert migrate.shipped_line(False, Path("models"), {}, "omni").endswith("(models/omni/mapper-best removed if it was there)")
    said = migrate.shipped_line(True, Path("recordings/quick/models"), {"effect-2": {"mean_rate": 0.5}}, "omni")
    # up and eval read models/ only: a quick run's mapper is named for --mapper, a full run's is the default
    assert said.startswith("it is copied to recordings/quick/models/omni/mapper-best (not models/") and \
        "--mapper recordings/quick/models/omni/mapper-best" in said
    said = migrate.shipped_line(True, Path("models"), {"effect-2": {"mean_rate": 0.5}}, "omni")
    assert said.startswith("it is copied to models/omni/mapper-best (`up omni` and `eval --robot omni` run it by default")
    assert migrate.target_adapter(None, load_body("omni")) == "geometric"
    assert migrate.target_adapter(None, load_body("nao")) == "models/adapter-best"
    assert migrate.target_adapter("identity", load_body("omni")) == "identity"


def _migrate_args(*argv):
    p = argparse.ArgumentParser()
    migrate.add_parser(p.add_subparsers())
    return p.parse_args(["migrate", *argv])


@pytest.mark.parametrize("argv, says", [
    (["--from", "nao", "--to", "omni"], r"--from nao: the nao has no controller of its own to migrate\. .* reads the "
                                         r"pioneer's observation \(x, y, size, time, visible per object\) .* the nao "
                                         r"observes in the nao format and drives forward, strafe, turn\. .* "
                                         r"`migrate --to BODY --via nao`"),
    (["--from", "dog"], "--from dog: .*dog"),
    (["--to", "omni", "--via", "omni"], "--via omni: the chain goes through a third body, not the target"),
    (["--to", "omni", "--via", "pioneer"], "--via pioneer: the pioneer is where the controllers come from"),
    (["--to", "nao", "--via", "dog"], "dog"),
    (["--to", "omni", "--via", "nao", "--wide", "--adapter", "geometric"],
     "--adapter, --wide, --models-dir, --recordings do\\(es\\) not apply with --via: .* runs the nao's own adapters and mappers"),
    (["--to", "omni", "--episodes-per-start", "2"], "--episodes-per-start sets the report episodes of a chained "
                                                    "migration: it goes with --via"),
    (["--to", "pioneer"], "--to pioneer: the pioneer is the controllers' own body"),
    (["--to", "dog"], "no exploration for robot 'dog'"),
    (["--to", "omni", "--adapter", "models/adapter-best"], "a learned adapter maps a body with a head.*omni has none"),
])
def test_migrate_refuses_what_it_cannot_migrate_naming_it(argv, says, capsys, tmp_path):
    args = _migrate_args(*argv, "--controller", "defined", "--quick", "--out-dir", str(tmp_path / "d"),
                         "--models-dir", str(tmp_path / "m"), "--recordings", str(tmp_path / "r"))
    assert args.fn(args) == 2
    import re
    assert re.search(says, capsys.readouterr().err)
    assert not any(tmp_path.iterdir()), "refused before anything is written"


def test_a_differential_body_file_is_refused_as_a_target(tmp_path):
    body = tmp_path / "cart.yaml"
    body.write_text((BODY_DIR / "pioneer.yaml").read_text().replace("name: pioneer", "name: cart"))
    with pytest.raises(ValueError, match="the cart's commands are v, w; migration learns mappers onto normalised"):
        migrate.target_body(str(body))
    assert migrate.target_body("omni").name == "omni"
