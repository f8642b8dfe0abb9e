"""A learned controller's input envelope (`robograft envelope`, services/learned.py): inputs
held in the range the controller's own robot fed it, a model file whose envelope is bad
refused naming what is wrong, and the command's copy the same controller on the episodes
it was measured on."""
import json
import math
import shutil

import pytest

from robograft.cli import main
from services.learned import LearnedController

SRC = "models/controller-best"


def _copy(tmp_path, envelope, name="ctl"):
    out = tmp_path / name
    shutil.copyfile(f"{SRC}.pt", out.with_suffix(".pt"))
    meta = json.loads(open(f"{SRC}.json").read())
    meta["input_envelope"] = envelope
    out.with_suffix(".json").write_text(json.dumps(meta))
    return out


def _obs(t_target, t_obstacle=0.0):
    return {"target": {"x": 0.0, "y": 0.0, "size": 0.0, "time": t_target, "visible": 0},
            "obstacle": {"x": 0.42, "y": 0.45, "size": 0.0, "time": t_obstacle, "visible": 1}}


@pytest.mark.core
def test_inputs_are_held_inside_the_envelope(tmp_path):
    plain = LearnedController(SRC)
    held = LearnedController(_copy(tmp_path, {"ranges": {"target.time": [0.0, 0.3]}}))
    # outside: the net reads the bound
    assert held.step(_obs(12.4)) == plain.step(_obs(0.3))
    assert held.step(_obs(12.4)) != plain.step(_obs(12.4))
    # inside, and on fields without a range: untouched
    assert held.step(_obs(0.2, 3.0)) == plain.step(_obs(0.2, 3.0))
    assert held.step(_obs(0.1, 30.0)) == plain.step(_obs(0.1, 30.0))


@pytest.mark.core
@pytest.mark.parametrize("env, says", [
    ({"ranges": {"target.colour": [0, 1]}}, "target.colour"),
    ({"ranges": {"target.time": [1.0, 0.0]}}, "target.time"),
    ({"ranges": {"target.time": [0.0, math.nan]}}, "target.time"),
    ({"ranges": {"target.time": [0.0, math.inf]}}, "target.time"),
    ({"ranges": {"target.time": ["0", "1"]}}, "target.time"),
    ({"ranges": {"target.time": [0.0]}}, "target.time"),
    ({"ranges": {"target.time": [True, 2]}}, "target.time"),
    ({"ranges": [["target.time", 0, 1]]}, "input_envelope"),
    ([0, 1], "input_envelope"),
])
def test_a_bad_envelope_is_refused_naming_it(tmp_path, env, says):
    with pytest.raises(ValueError, match=says.replace(".", r"\.")):
        LearnedController(_copy(tmp_path, env))


def _inputs(obs, fields):
    return {f: obs[f.partition(".")[0]][f.partition(".")[2]] for f in fields}


def test_envelope_command_measures_on_validation_and_holds_the_inputs_elsewhere(tmp_path, capsys):
    """The envelope is the range of what the controller read on the validation episodes it
    was measured on (recomputed here from those episodes' observations), and on other
    episodes, whose inputs leave that range, the copy answers what the source answers to the
    inputs held in it: different answers from the source's where an input was out."""
    from experiments.common.evaluate import Row, plan, run_row
    from robograft.pipeline import Pipeline
    from sim import scenario
    out = tmp_path / "ctl-env"
    assert main(["envelope", "--controller", SRC, "--out", str(out), "--limit", "2", "--indices", "0",
                 "--fields", "all", "--no-progress"]) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    env = meta["input_envelope"]
    assert env["measured_on"]["scenarios"] == "combined_val" and env["measured_on"]["episodes"] == 2
    assert set(env["ranges"]) == set(meta["input_fields"])
    assert meta["weights_sha256"] == json.loads(open(f"{SRC}.json").read())["weights_sha256"]
    assert meta["selected_on"] == json.loads(open(f"{SRC}.json").read())["selected_on"]
    assert "target.time" in capsys.readouterr().out
    fields = meta["input_fields"]
    # 1. What it measured on: the minimum and maximum of each input over those two episodes.
    pipe = Pipeline("pioneer", SRC, "combined")
    seen = [_inputs(obs, fields) for s in scenario.load("combined_val")[:2]
            for _, obs, _, _ in pipe.run(s, 0, record=True).steps]
    assert len(seen) == env["measured_on"]["ticks"]
    for f in fields:
        assert env["ranges"][f] == pytest.approx([min(x[f] for x in seen), max(x[f] for x in seen)], abs=1e-6), f
    # 2. Elsewhere (report episodes), the copy holds what leaves the range, and that changes answers.
    held_in = {f: tuple(r) for f, r in env["ranges"].items()}
    out_ticks = changed = 0
    for s in scenario.load("combined_report")[:2]:
        steps = pipe.run(s, 0, record=True).steps
        held, plain, plain_held = LearnedController(out), LearnedController(SRC), LearnedController(SRC)
        for tick, obs, _, _ in steps:
            x = _inputs(obs, fields)
            clamped = {o: dict(obs[o]) for o in ("target", "obstacle")}
            for f, v in x.items():
                lo, hi = held_in[f]
                clamped[f.partition(".")[0]][f.partition(".")[2]] = min(hi, max(lo, v))
            out_ticks += any(not held_in[f][0] <= v <= held_in[f][1] for f, v in x.items())
            a, b, c = held.step(obs), plain_held.step(clamped), plain.step(obs)
            assert a == b, (s.name, tick)
            changed += a != c
    assert out_ticks > 10, "the other episodes stayed inside the envelope: the test did not test"
    assert changed > 10, f"{out_ticks} ticks had an input out of the range, {changed} answers changed"
    # 3. And on the episodes it was measured on, nothing was out: the same episodes exactly.
    tasks = plan("combined_val", (0,), limit=2)
    a = run_row(Row("pioneer", SRC), tasks, jobs=1, progress=False)
    b = run_row(Row("pioneer", str(out)), tasks, jobs=1, progress=False)
    assert len(a) == len(b) == 2
    assert [(e["outcome"], e["ticks"], e["time_s"]) for e in a] == [(e["outcome"], e["ticks"], e["time_s"]) for e in b]


@pytest.mark.parametrize("argv, says", [
    (["--controller", "defined"], "learned model"),
    (["--controller", "models/no-such-model"], "learned model"),
])
def test_envelope_command_refuses_what_it_cannot_bound(tmp_path, capsys, argv, says):
    assert main(["envelope", *argv, "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert says in capsys.readouterr().err


def test_envelope_command_will_not_overwrite_its_source(tmp_path, capsys):
    src = _copy(tmp_path, None, "src")
    meta = json.loads(src.with_suffix(".json").read_text())
    meta.pop("input_envelope")
    src.with_suffix(".json").write_text(json.dumps(meta))
    before = src.with_suffix(".json").read_bytes()
    assert main(["envelope", "--controller", str(src), "--out", str(src) + ".json", "--no-progress"]) == 2
    assert "the controller itself" in capsys.readouterr().err
    assert src.with_suffix(".json").read_bytes() == before


def test_a_plain_envelope_run_will_not_replace_an_existing_model_unasked(tmp_path, capsys):
    """The shipped models/controller-best-env carries the rule `--choose` picked on validation: a
    plain run (the default --out) must not overwrite it without --overwrite."""
    src, out = _copy(tmp_path, None, "src"), _copy(tmp_path, None, "env")
    before = out.with_suffix(".json").read_bytes()
    assert main(["envelope", "--controller", str(src), "--out", str(out), "--no-progress"]) == 2
    assert f"{out} exists" in capsys.readouterr().err
    assert out.with_suffix(".json").read_bytes() == before


@pytest.mark.parametrize("flag, value", [("--quantile", "0.3"), ("--quantile", "nan"), ("--quantile", "x"),
                                         ("--indices", "a,b"), ("--indices", "-1"), ("--fields", "some")])
def test_envelope_command_option_errors_name_the_option(option_error, flag, value):
    option_error(["envelope", flag, value], flag)


def test_models_command_shows_the_envelope(tmp_path, capsys):
    _copy(tmp_path, {"ranges": {"target.time": [0.0, 0.3]},
                     "measured_on": {"robot": "pioneer", "episodes": 60, "scenarios": "combined_val"}})
    assert main(["models", "--models-dir", str(tmp_path), "ctl"]) == 0
    assert "inputs held in: target.time [0.0, 0.3] (measured on the pioneer, 60 combined_val episodes)" in capsys.readouterr().out


@pytest.mark.core
def test_report_verdicts_are_computed_from_the_numbers():
    from experiments.beyond.envelope import render_report

    def row(label, k, n=200, before=None):
        return {"label": label, "rate": k / n, "ci95": [0.0, 1.0], "episodes": n, "successes": k,
                "kinds": {"success": k, "timeout": n - k}, "passed_right": k, "passed_left": 0,
                "controller_best": before, "defined": None}
    same = {"file": "a.json", "rate": 0.34, "ci95": [0.28, 0.41], "same_episodes": True}
    other = dict(same, same_episodes=False)
    res = {"model": "models/x-env", "envelope": {"ranges": {"target.time": [0, 0.3]}, "source_model": "models/x"},
           "report_scenarios": "combined_report", "report_indices": [0], "scenario_limit": None, "episodes_a_row": 200,
           "rows": [row("Pioneer", 116), row("Nao near", 110, before=same), row("Nao above", 134, before=other),
                    row("Nao below", 20)]}
    md = render_report(res)
    assert "| Nao near | 55.0 % [0, 100] | 34.0 % [28, 41] | - | -3.0 points: within 5 |" in md
    assert "+9.0 points: above" in md and "-48.0 points: below" in md
    assert "34.0 % [28, 41] (other episodes)" in md
    assert "`target.time` held in [0, 0.3]" in md


def test_report_needs_the_enveloped_model(tmp_path, capsys):
    assert main(["envelope", "--report", str(tmp_path), "--out", str(tmp_path / "none"), "--no-progress"]) == 2
    assert "no enveloped model" in capsys.readouterr().err
    assert not (tmp_path / "envelope.json").exists()


def test_migrate_envelope_stage_replaces_only_learned_controllers(tmp_path):
    from experiments.ch5.migrate import MigrateConfig, envelope_controllers
    cfg = MigrateConfig(controllers=(SRC, "defined"), scenario_limit=1)
    new, made = envelope_controllers(cfg, tmp_path, progress=False)
    assert new.controllers == (str(tmp_path / "controller-best-env"), "defined")
    e = made[new.controllers[0]]
    assert e["source"] == SRC and e["measured_on"]["scenarios"] == "combined_val"
    assert set(e["ranges"]) == {"target.time", "obstacle.time"}
    assert LearnedController(new.controllers[0]).envelope == {f: tuple(r) for f, r in e["ranges"].items()}


def test_envelope_command_into_an_unwritable_dir_fails_cleanly(tmp_path, capsys):
    import os
    if os.geteuid() == 0:
        # root ignores directory permissions: a file where the directory should be fails alike
        blocked = tmp_path / "file"
        blocked.write_text("not a directory")
        out = blocked / "ctl-env"
    else:
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o500)
        out = d / "ctl-env"
    rc = main(["envelope", "--controller", SRC, "--out", str(out), "--limit", "1", "--indices", "0", "--no-progress"])
    assert rc != 0
    assert str(out.parent) in capsys.readouterr().err
    assert not out.with_suffix(".json").exists()


def test_the_envelope_counts_the_ticks_it_held_each_input_on_any_body():
    """What the report says the envelope did on each body (fairscore's table) is these counts:
    a tick counts for a field exactly when its input lay outside the measured range."""
    from services.learned import LearnedController
    ctl = LearnedController("models/controller-best-env")
    lo, hi = ctl.envelope["obstacle.time"]
    # every other input in the middle of its range (where it has one): only the ball's time leaves it
    mid = {f: (a + b) / 2 for f, (a, b) in ctl.envelope.items()}
    obj = lambda o: {k: mid.get(f"{o}.{k}", v) for k, v in  # noqa: E731
                     {"x": 0.1, "y": 0.0, "size": 0.001, "time": 0.0, "visible": 1}.items()}
    times = [lo, hi, hi + 0.5, 20.0, lo - 1.0 if lo > 0 else hi + 9.0]
    for t in times:
        ctl.step({"target": obj("target"), "obstacle": dict(obj("obstacle"), time=t)})
    outside = sum(t < lo or t > hi for t in times)
    assert outside == 3
    assert ctl.clamp_counts() == {"ticks": 5, **{f: 0 for f in ctl.envelope}, "obstacle.time": outside}
    ctl.reset_clamps()
    assert ctl.clamp_counts() == {"ticks": 0, **{f: 0 for f in ctl.envelope}}
    plain = LearnedController("models/controller-best")
    plain.step({"target": obj("target"), "obstacle": dict(obj("obstacle"), time=20.0)})
    assert plain.clamp_counts() == {"ticks": 1}


def _stale(t, size=0.004, x=-0.6, y=0.9):
    """An observation whose ball was last seen `t` s ago at (x, y) with `size`."""
    return {"target": {"x": 0.1, "y": -0.3, "size": 0.1, "time": 0.0, "visible": 1},
            "obstacle": {"x": x, "y": y, "size": size, "time": t, "visible": 0}}


def _net_inputs(ctl):
    """What `ctl`'s net reads on each step (the inputs after the envelope)."""
    seen, inner = [], ctl.policy.step
    ctl.policy.step = lambda x: (seen.append(list(x)), inner(x))[1]
    return seen


@pytest.mark.core
def test_forget_lets_go_of_an_object_past_its_range_however_long_it_has_been_gone(tmp_path):
    """beyond: forget: an object whose memory runs past the range reads as gone (its size 0,
    its time at the bound), the same for a ball out of view 5 s (as long as the Pioneer's ever
    is, just past it) and 27 s (the Nao's), where hold feeds the net the last size for ever."""
    rng = {"target.time": [0.0, 0.3], "obstacle.time": [0.0, 4.3]}
    forget = LearnedController(_copy(tmp_path, {"ranges": rng, "beyond": "forget"}, "f"))
    hold = LearnedController(_copy(tmp_path, {"ranges": rng, "beyond": "hold"}, "h"))
    plain = LearnedController(SRC)
    fields = forget.fields
    i_time, i_size = fields.index("obstacle.time"), fields.index("obstacle.size")
    seen = _net_inputs(forget)
    answers = [forget.step(_stale(t)) for t in (4.4, 5.0, 11.0, 27.0, 60.0)]
    assert all(a == answers[0] for a in answers)
    assert all(x[i_size] == 0.0 and x[i_time] == 4.3 for x in seen)
    assert answers[0] == plain.step(_stale(4.3, size=0.0))
    assert hold.step(_stale(27.0)) == plain.step(_stale(4.3)) != answers[0]
    # inside the range both rules are the source itself
    for t in (0.0, 2.0, 4.3):
        assert forget.step(_stale(t)) == hold.step(_stale(t)) == plain.step(_stale(t))
    # the target's memory the same way, each object on its own
    seen.clear()
    obs = _stale(2.0)
    obs["target"] = {"x": 0.4, "y": -0.2, "size": 0.2, "time": 12.0, "visible": 0}
    forget.step(obs)
    x = seen[-1]
    assert x[fields.index("target.size")] == 0.0 and x[fields.index("target.time")] == 0.3
    assert x[i_size] == 0.004 and x[i_time] == 2.0
    assert forget.clamp_counts()["target.time"] == 1


@pytest.mark.core
@pytest.mark.parametrize("beyond", ["drop", "", None, 1, True])
def test_a_bad_beyond_is_refused_naming_it(tmp_path, beyond):
    with pytest.raises(ValueError, match="beyond"):
        LearnedController(_copy(tmp_path, {"ranges": {"target.time": [0.0, 0.3]}, "beyond": beyond}))


@pytest.mark.core
def test_the_rule_is_chosen_over_the_bodies_ties_to_the_simpler():
    from experiments.beyond.envelope import RULES, decide_rule, render_rule

    def body(k, n=100):
        return {"successes": k, "episodes": n, "rate": k / n, "ci95": [0.0, 1.0],
                "kinds": {"crash: ball": n - k, "crash: notebook": 0, "crash: other": 0, "lost": 0, "timeout": 0}}
    per = {"none": (60, 20), "hold-time": (85, 25), "forget-time": (80, 60), "hold-all": (90, 50)}
    res = {"controller": "models/x", "scenarios": "combined_val", "indices": [0, 1, 2, 3, 4], "episodes_a_body": 100,
           "ranges_measured_on": {"episodes": 60, "scenarios": "combined_val", "ticks": 3515},
           "bodies": {"nao": {"adapter": "a", "mapper": "m"}, "omni": {"adapter": "geometric", "mapper": "modelled"}},
           "rules": {n: {"fields": f, "beyond": b, "per_body": {"nao": body(per[n][0]), "omni": body(per[n][1])}}
                     for n, f, b in RULES}}
    res = decide_rule(res)
    # forget-time 140 = hold-all 140 (summed): the simpler, listed first, wins; alone the nao
    # would have taken hold-all (90) and the omni forget-time (60)
    assert res["choice"]["chosen"] == "forget-time" and res["choice"]["runner_up"] == "hold-all"
    assert res["by_body"]["nao"]["chosen"] == "hold-all" and res["by_body"]["omni"]["chosen"] == "forget-time"
    assert res["rules"]["forget-time"]["successes"] == 140 and res["rules"]["forget-time"]["episodes"] == 200
    assert res["choice"]["separated"] is False
    md = render_rule(res)
    assert "| **forget-time** | time | forget | 80/100 | 60/100 | 70.0 % (140/200) |" in md
    assert "runner-up hold-all (70.0 %): the intervals overlap" in md


@pytest.mark.parametrize("body", ["pioneer", "nao", "omni"])
def test_the_shipped_envelope_does_the_same_thing_on_every_body(body):
    """The shipped controller's rule is one rule of the observation alone: on every body the net
    reads each input inside the range measured on the source, and an input past it exactly as
    the rule makes it (held at the bound; a forgotten object's size 0), never a range or a
    treatment of the body's own. A body-relative range (a slower body's times scaled, a wider
    range for a body that loses sight longer) fails here on that body."""
    from robograft.pipeline import Pipeline
    from sim import scenario
    shipped = "models/controller-best-env"
    pipe = Pipeline(body, shipped, "combined", adapter=None if body == "pioneer" else "geometric")
    ctl = pipe.controller
    assert ctl.envelope, f"{shipped} has no envelope: this test is of one"
    fields = ctl.fields
    raw, fed = [], _net_inputs(ctl)
    inner = ctl.step
    ctl.step = lambda obs: (raw.append(_inputs(obs, fields)), inner(obs))[1]
    pipe.run(scenario.load("combined_val")[0], 0)
    assert len(raw) == len(fed) > 20
    past = 0
    for r, x in zip(raw, fed):
        want = dict(r)
        for f, (lo, hi) in ctl.envelope.items():
            obj = f.partition(".")[0]
            if ctl.beyond == "forget" and f.endswith(".time") and r[f] > hi and f"{obj}.size" in want:
                want[f"{obj}.size"] = 0.0
            past += not lo <= r[f] <= hi
        for f, (lo, hi) in ctl.envelope.items():
            want[f] = min(hi, max(lo, want[f]))
        assert x == pytest.approx([want[f] for f in fields], abs=1e-12)
        assert all(lo <= x[fields.index(f)] <= hi for f, (lo, hi) in ctl.envelope.items())
    if body == "nao":  # the Nao loses sight of the ball for longer than the Pioneer ever does
        assert past > 10, "no input left the range on the nao: the test did not test"
