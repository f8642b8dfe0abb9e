"""robograft finetune (issue 23): the migrated pipeline's parts as torch layers, the env-side
evaluation held to the in-process pipeline, `finetune --to nao --quick` end to end, its parts loaded
as any part and run over the bus as in-process, and the refusals."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import free_port, write_scenarios

torch = pytest.importorskip("torch")

CONTROLLER = "models/controller-best-env"


def start(body="nao"):
    from experiments.beyond.finetune_agents import starting_pipeline
    return starting_pipeline(body, CONTROLLER)


def test_a_part_as_a_layer_gives_the_parts_outputs_and_saves_back_as_the_same_part(tmp_path):
    from learning.layers import NetLayer, PartLayer, moved
    from learning.policy import load_policy, save_policy
    from services.learned import parse_envelope
    rng = np.random.default_rng(0)
    s = start()
    for stem in (s.adapter, s.mapper):
        p = load_policy(stem)
        layer = NetLayer(p)
        X = rng.normal(0, 1, (64, p.n_in))
        with torch.no_grad():
            y = layer(torch.from_numpy(X)).numpy()
        np.testing.assert_allclose(y, p.run(X), rtol=0, atol=1e-9)
    ctl = load_policy(CONTROLLER)
    env = parse_envelope(ctl.meta["input_envelope"], list(ctl.input_fields), CONTROLLER)
    layer = PartLayer(ctl, ctl.input_fields, env)
    X = rng.normal(0, 3, (32, ctl.n_in))
    X[:, ctl.input_fields.index("obstacle.time")] = 20.0  # beyond the envelope: held at its edge
    with torch.no_grad():
        y = layer(torch.from_numpy(X)).numpy()
    held = np.clip(X, [env.get(f, (-np.inf,))[0] for f in ctl.input_fields],
                   [env.get(f, (0, np.inf))[1] for f in ctl.input_fields])
    np.testing.assert_allclose(y, np.array([ctl.step(x) for x in held]), rtol=0, atol=1e-5)
    with torch.no_grad():
        layer.nets[1].net.out.bias.add_(0.5)
    save_policy(layer.to_policy(), tmp_path / "c")
    back = load_policy(tmp_path / "c")
    assert back.family == "sum" and back.input_fields == ctl.input_fields and back.meta["input_envelope"]
    assert [q.norm.to_json() for q in back.parts] == [q.norm.to_json() for q in ctl.parts]
    np.testing.assert_allclose(back.run(held) - ctl.run(held), np.tile([0.5, 0.5], (len(held), 1)) *
                               ctl.parts[1].norm.y_std, atol=1e-5)
    m = moved(ctl, back)
    assert m["per_weight"]["parts.1.out.bias"] > 0 and m["per_weight"]["parts.0.nets.0.out.bias"] == 0


@pytest.mark.parametrize("body", ["nao", "omni"])
def test_the_agents_episodes_in_the_env_are_the_pipelines_episodes(body):
    """The fine-tuning's evaluation runs the pipeline's layers in the body's env: the same episode,
    tick for tick, as robograft.pipeline runs with the same parts (the choices on validation are
    choices of what the services would run)."""
    from experiments.beyond.finetune import run_episodes
    from experiments.beyond.finetune_agents import PipelineAgent, make_env
    from robograft.pipeline import Pipeline
    from sim import scenario
    s = start(body)
    sc = scenario.load("combined_val")[3]
    agent = PipelineAgent(s, train=("controller",))
    env = make_env(s.body)
    got = run_episodes(agent, env, [(sc, 1)])[0]
    local = Pipeline(body, s.controller, "combined", adapter=s.adapter, mapper=s.mapper).run(sc, 1)
    assert (got["outcome"], got["ticks"]) == (local.outcome, local.ticks)
    # torch's float64 products round in other last bits than numpy's: the same path to 1e-9 m
    assert len(env.episode.path) == len(local.path)
    np.testing.assert_allclose(np.array(env.episode.path), np.array(local.path), rtol=0, atol=1e-9)


def test_a_trained_adapter_is_re_evaluated_to_the_rollouts_adapted_observation():
    """With --train adapter, the PPO update recomputes the adapted observation through the adapter
    layer; at the rollout's weights it is the numpy core's, held objects included."""
    from experiments.beyond.finetune_agents import PipelineAgent, _batch, make_env
    from sim import scenario
    agent = PipelineAgent(start(), train=("adapter", "controller", "mapper"))
    env = make_env(agent.body)
    vec, info = env.reset(options={"scenario": scenario.load("combined_val")[0], "index": 0})
    agent.reset()
    feats, held = [], 0
    for _ in range(120):
        f = agent.features(vec, info["obs"])
        held += int(f["amask"].sum() < f["amask"].size)
        feats.append(f)
        with torch.no_grad():
            a = agent.mean(_batch([f]))[0].numpy()
        vec, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    b = _batch(feats)
    with torch.no_grad():
        p = agent.decision_input(b).numpy()
    np.testing.assert_allclose(p, b["p"].numpy(), rtol=0, atol=1e-9)
    assert held > 0  # some ticks had an object the hold rule kept: those columns are the history's
    y = agent.mean(b).sum()
    y.backward()
    assert any(q.grad is not None and float(q.grad.abs().sum()) > 0 for q in agent.adapter.parameters())


def test_refusals_name_what_is_wrong():
    from experiments.beyond.finetune_agents import PipelineAgent, starting_pipeline
    with pytest.raises(ValueError, match="pioneer is the source body"):
        starting_pipeline("pioneer", CONTROLLER)
    with pytest.raises(ValueError, match="defined controller has no weights"):
        starting_pipeline("nao", "defined")
    omni = start("omni")  # what defaults --to omni chose: a built-in adapter, derived from the declarations
    with pytest.raises(ValueError, match=rf"--train adapter: the omni's adapter is the {omni.adapter} one"):
        PipelineAgent(omni, train=("adapter",))
    with pytest.raises(ValueError, match=r"\['gripper'\] not parts of the pipeline"):
        PipelineAgent(start(), train=("controller", "gripper"))
    from robograft.cli import main
    with pytest.raises(SystemExit, match=r"--train mapper,wheels: \['wheels'\] not parts"):
        main(["finetune", "--to", "nao", "--train", "mapper,wheels"])
    with pytest.raises(SystemExit, match=r"--methods dagger,sgd: \['sgd'\] not among"):
        main(["finetune", "--to", "nao", "--methods", "dagger,sgd"])


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """`robograft finetune --to nao --quick`: every method, into a directory of the test's own."""
    from robograft.cli import main
    d = tmp_path_factory.mktemp("finetune")
    assert main(["finetune", "--to", "nao", "--quick", "--train", "controller,mapper", "--models-dir", str(d / "models"),
                 "--recordings", str(d / "rec"), "--out-dir", str(d / "docs")]) == 0
    return d, json.loads((d / "docs" / "finetune-nao.json").read_text())


def test_finetune_quick_writes_parts_that_load_as_parts_with_what_chose_them(quick_run):
    from learning.policy import load_policy
    from services.action_mapper import make_mapper
    from services.controller import make_controller
    d, res = quick_run
    assert set(res["methods"]) == {"dagger", "ppo", "scratch"}
    assert (d / "docs" / "figures" / "finetune-nao.png").stat().st_size > 1000
    for m in ("dagger", "ppo"):
        e = res["methods"][m]
        assert e["parts"]["adapter"] == res["start"]["adapter"]  # not trained: named, not copied
        ctl = e["parts"]["controller"]
        assert Path(ctl).parent == d / "models" / "nao" / "finetune" / m
        make_controller(ctl)  # loads as the controller service loads it
        sel = load_policy(ctl).meta["selected_on"]
        assert sel["scenarios"] == "combined_val" and sel["chosen"] in sel["candidates"] and len(sel["episode_seeds"]) == 1
        assert "combined_report" in sel["never_used_for"]
        assert e["moved"]["controller"]["trained"] and e["moved"]["adapter"]["trained"] is False
        assert e["moved"]["adapter"]["relative"] == 0.0
        assert e["curve"][0]["env_steps"] == 0 and list(d.glob(f"rec/nao/{m}/*.pt"))
    make_mapper("nao", res["methods"]["ppo"]["parts"]["mapper"])
    assert res["methods"]["ppo"]["env_steps"] == res["methods"]["scratch"]["env_steps"] == 256
    # validated mid-budget too, and training went on after it (a validation episode on the training env ended
    # the episode under way once)
    assert [c["env_steps"] for c in res["methods"]["ppo"]["curve"]] == [0, 128, 256]
    assert Path(res["methods"]["scratch"]["policy"]).exists()
    from robograft.cli import main
    assert main(["finetune", "--render", "--out-dir", str(d / "docs")]) == 0
    page = (d / "docs" / "finetune.md").read_text()
    assert "## Nao" in page and "| DAgger fine-tune | frozen |" in page and (d / "docs" / "figures" / "finetune.png").exists()


@pytest.mark.bus
def test_a_fine_tuned_controller_over_the_bus_equals_in_process(quick_run, tmp_path, capsys):
    """Through `robograft up nao --controller <fine-tuned part>`, lockstep, one episode: pose for pose."""
    from learning.layers import moved
    from learning.policy import load_policy
    from robograft.cli import main
    from robograft.pipeline import Pipeline
    from services.recorder import read_messages
    from sim import scenario as scenario_mod
    d, res = quick_run
    parts = res["methods"]["dagger"]["parts"]
    tuned = load_policy(parts["controller"])
    assert moved(load_policy(CONTROLLER), tuned)["relative"] > 0  # a part that did move
    scen = write_scenarios(tmp_path / "s.json", ["combined-3"], source="combined")
    run = tmp_path / "run"
    assert main(["up", "nao", "--controller", parts["controller"], "--adapter", parts["adapter"], "--mapper",
                 parts["mapper"], "--scenarios", str(scen), "--rerun", "off", "--run-dir", str(run),
                 "--listen", f"tcp/127.0.0.1:{free_port()}"]) == 0
    capsys.readouterr()
    poses, decisions = {}, {}
    for k, m, _ in read_messages(run / "nao.mcap"):
        if k == "rg/nao/pose":
            poses[m["tick"]] = (m["x"], m["y"])
        elif k == "rg/nao/decision":
            decisions[m["tick"]] = m
    local = Pipeline("nao", parts["controller"], "combined", adapter=parts["adapter"], mapper=parts["mapper"]).run(
        scenario_mod.load(scen)[0], 0, record=True)
    assert [poses[t] for t in sorted(poses)] == [tuple(p) for p in local.path]
    for tick, _, dec, _ in local.steps:
        assert {k: decisions[tick][k] for k in dec} == dec


def test_the_rollouts_numpy_actions_are_the_layers_actions():
    """Rollouts act through numpy cores, PPO's update through the layers: at the rollout's weights
    both give the same mean, so the update's first probability ratio is 1 (not a hidden off-policy step)."""
    from experiments.beyond.finetune_agents import PipelineAgent, ScratchAgent, _batch, make_env
    from sim import scenario
    for body in ("nao", "omni"):
        env = make_env(body)
        agents = [PipelineAgent(start(body), train=("controller", "mapper")), ScratchAgent(env, seed=3)]
        for agent in agents:
            vec, info = env.reset(options={"scenario": scenario.load("combined_val")[2], "index": 0})
            agent.reset()
            feats = []
            for _ in range(40):
                f = agent.features(vec, info["obs"])
                feats.append(f)
                vec, *_, info = env.step(agent.act(f))
            with torch.no_grad():
                mu = agent.mean(_batch(feats)).numpy()
            np.testing.assert_allclose(mu, np.stack([agent.act(f) for f in feats]), rtol=0, atol=1e-9)
            assert np.ptp(mu, axis=0).max() > 1e-6  # the episode's commands vary: not a constant compared
