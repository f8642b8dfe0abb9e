"""A chained migration (thesis 4.5: Pioneer -> Nao -> omni; experiments/ch5/chain.py): the outer links
(services.adapter.ViaAdapter, services.action_mapper.ViaMapper) agree with the bodies' geometry and
speeds, always give valid samples (fuzzed), the chained rows run and are scored beside the direct
ones, and what cannot be chained is refused naming why. Also: a learned mapper of a body without
a head runs through `robograft up` (it was refused), and is refused where it does not fit."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_schema import encode, header, key
from experiments.ch5 import chain
from experiments.common.evaluate import ChainRow, Row
from services.action_mapper import ViaMapper
from services.adapter import Adapter, GeometricAdapter, ViaAdapter
from sim.bodies import load_body

OMNI_MAPPER = "models/omni/mapper-euclid-7"  # learned by `migrate --to omni` (docs/migrations/omni)


def _omni_observations(n_scenarios: int = 3) -> list[dict]:
    """The omni's own observations over a few combined episodes (defined controller, in-process)."""
    from robograft.pipeline import Pipeline
    from sim import scenario
    pipe = Pipeline("omni", "defined", "combined")
    out = []
    for s in scenario.load("combined")[:n_scenarios]:
        out += [obs for _, obs, _, _ in pipe.run(s, 0, record=True).steps]
    return out


@pytest.fixture(scope="module")
def omni_obs():
    return _omni_observations()


def test_the_nao_view_puts_each_object_where_the_omni_saw_it(omni_obs):
    """Where the Nao's geometric adapter locates an object in the chained (Nao-format) observation
    is where the omni's located it: the ball (ranged by its height) to the micrometre; the notebook
    (ranged by its blob's area, as if facing the camera) along the same ray, its distance off by at
    most the area model's own factor for the omni's off-axis view, sqrt(1 + xn^2 + yn^2)."""
    from services.adapter import _undistort
    via = ViaAdapter("omni", "nao")
    nao = GeometricAdapter(body=load_body("nao"))
    seen = {"target": 0, "obstacle": 0}
    for obs in omni_obs:
        out = via.step(obs)
        for obj in ("target", "obstacle"):
            o = obs[obj]
            if not o["visible"]:
                continue
            P, t, _, _ = via.locate.object_point(obj, o)
            back = nao.object_point(obj, out[obj])
            assert back is not None, (obj, o, out[obj])
            P2 = np.array(back[0])
            if obj == "obstacle":
                assert np.allclose(P2, P, rtol=0, atol=1e-6), (o, P, P2)
            else:
                cam = via.locate.nao_cam
                xn, yn, _ = _undistort(cam, o["x"] * (cam.width / 2) / cam.fx, o["y"] * (cam.height / 2) / cam.fy)
                eye = np.array(nao.nao_camera_pose(out[obj]["yaw"], out[obj]["pitch"])[:3])  # the Nao's camera
                d, d2 = np.array(P) - eye, P2 - eye
                assert np.allclose(d / np.linalg.norm(d), d2 / np.linalg.norm(d2), atol=1e-6)  # the same ray
                factor = math.sqrt(1 + xn * xn + yn * yn)
                assert 1 / factor - 1e-6 <= np.linalg.norm(d2) / np.linalg.norm(d) <= factor + 1e-6
            seen[obj] += 1
    assert seen["target"] > 50 and seen["obstacle"] > 20, seen


def test_through_the_nao_the_ball_reaches_the_pioneers_view_as_the_direct_adapter_puts_it(omni_obs):
    """omni -> the Nao's view -> the Nao's geometric adapter gives the Pioneer's view of the ball that
    the direct omni -> Pioneer geometric adapter gives: the two links undo each other's geometry."""
    via = ViaAdapter("omni", "nao")
    nao_to_pioneer = Adapter("geometric", body=load_body("nao"))
    direct = Adapter("geometric", body=load_body("omni"))
    compared = 0
    for obs in omni_obs:
        chained, straight = nao_to_pioneer.step(via.step(obs)), direct.step(obs)
        if obs["obstacle"]["visible"] and straight["obstacle"]["visible"]:
            compared += 1
            for f in ("x", "y", "size"):
                assert chained["obstacle"][f] == pytest.approx(straight["obstacle"][f], rel=1e-5, abs=1e-7), f
    assert compared > 20


def test_the_nao_view_turns_its_head_to_each_object_within_its_limits(omni_obs):
    via = ViaAdapter("omni", "nao")
    nao = load_body("nao").config
    centred = 0
    for obs in omni_obs:
        out = via.step(obs)
        assert out["kind"] == "nao"
        for obj in ("target", "obstacle"):
            o = out[obj]
            assert math.radians(nao.yaw_limits_deg[0]) <= o["yaw"] <= math.radians(nao.yaw_limits_deg[1])
            assert math.radians(nao.pitch_limits_deg[0]) <= o["pitch"] <= math.radians(nao.pitch_limits_deg[1])
            assert o["time"] == obs[obj]["time"]  # the same clock: seconds since the omni saw it
            if obs[obj]["visible"]:
                assert o["visible"] == 1, (obj, obs[obj], o)  # a head turned to it keeps it in view
                if abs(o["yaw"]) < math.radians(nao.yaw_limits_deg[1]) - 1e-6 and \
                        math.radians(nao.pitch_limits_deg[0]) + 1e-6 < o["pitch"] < math.radians(nao.pitch_limits_deg[1]) - 1e-6:
                    assert abs(o["x"]) < 0.05 and abs(o["y"]) < 0.05, (obj, o)  # centred where the joints allow
                    centred += 1
            elif obs[obj]["size"] <= 0:
                assert (o["x"], o["y"], o["size"], o["visible"]) == (0.0, 0.0, 0.0, 0)  # never seen: nothing
    assert centred > 100


def test_the_chained_mapper_drives_the_target_at_the_via_bodys_speeds():
    m = ViaMapper("nao", "omni")
    nao, omni = load_body("nao").config, load_body("omni").config
    for f, s, t in [(1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, -1.0), (0.5, -0.5, 0.25)]:
        out = m.step({"kind": "nao", "forward": f, "strafe": s, "turn": t})
        assert out["kind"] == "nao"
        fwd = f * (nao.max_forward if f >= 0 else nao.max_backward)
        assert out["forward"] * omni.max_forward == pytest.approx(fwd)  # m/s the Nao would walk
        assert out["strafe"] * omni.max_strafe == pytest.approx(s * nao.max_strafe)
        assert out["turn"] * omni.max_turn == pytest.approx(t * nao.max_turn)
    # a faster via body than the target is clipped to the target's range
    fast = ViaMapper("omni", "nao").step({"kind": "nao", "forward": 1.0, "strafe": -1.0, "turn": 1.0})
    assert (fast["forward"], fast["strafe"], fast["turn"]) == (1.0, -1.0, 1.0)


finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
anything = st.one_of(finite, st.floats(-1e9, 1e9), st.sampled_from([0.0, -0.0, 1.0, -1.0, 1e-30]))


def _object(x, y, size, t, visible):
    return {"x": x, "y": y, "size": size, "time": t, "visible": visible}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 1), st.floats(0, 60), st.sampled_from([0, 1])),
       st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 1), st.floats(0, 60), st.sampled_from([0, 1])))
def test_fuzz_the_chained_adapter_always_gives_a_valid_observation_of_the_via_body(target, obstacle):
    """Any valid omni observation (edges, zeros, huge blobs at the border) becomes a Nao
    observation the wire contract accepts, and then a valid Pioneer one."""
    obs = {"kind": "pioneer", "target": _object(*target), "obstacle": _object(*obstacle)}
    out = _VIA.step(obs)
    k = key("omni", "obs")
    encode(k, {**header(0, 0.0, 0, 0, "test/test"), **out}, check=True)
    encode(key("omni", "obs_as", "pioneer"), {**header(0, 0.0, 0, 0, "test/test"), **_NAO_GEO.step(out)}, check=True)
    for obj in ("target", "obstacle"):
        assert all(math.isfinite(v) for v in out[obj].values())


_VIA = ViaAdapter("omni", "nao")
_NAO_GEO = Adapter("geometric", body=load_body("nao"))


@settings(max_examples=300, deadline=None)
@given(anything, anything, anything)
def test_fuzz_the_chained_mapper_always_gives_a_valid_command(f, s, t):
    out = _VIA_MAPPER.step({"kind": "nao", "forward": f, "strafe": s, "turn": t})
    encode(key("omni", "cmd"), {**header(0, 0.0, 0, 0, "test/test"), **out}, check=True)
    assert all(-1.0 <= out[a] <= 1.0 for a in ("forward", "strafe", "turn"))


_VIA_MAPPER = ViaMapper("nao", "omni")


@pytest.mark.parametrize("target, via, says", [
    ("omni", "omni", "third body, not the target"),
    ("omni", "pioneer", "where the controllers come from"),
    ("pioneer", "nao", "the pioneer's are v, w"),
    ("omni", "dog", "dog"),
])
def test_what_cannot_be_chained_is_refused_naming_why(target, via, says):
    with pytest.raises(ValueError, match=says):
        chain.chain_bodies(target, via)


def test_a_chained_row_names_its_via_body_and_the_pipeline_refuses_a_chain_through_itself():
    with pytest.raises(ValueError, match="names the body it goes through"):
        ChainRow("omni", "defined", "geometric", "modelled")
    row = ChainRow("omni", "defined", "geometric", "modelled", via="nao")
    assert row.label().startswith("Omni via the nao, defined")
    assert "via" not in Row("omni").__dataclass_fields__  # a direct row's fields (and the caches keyed by them) stay
    from robograft.pipeline import Pipeline
    with pytest.raises(ValueError, match="the omni is the robot itself"):
        Pipeline("omni", via="omni")
    with pytest.raises(ValueError, match="needs its adapter"):
        Pipeline("omni", adapter=None, via="nao")


def test_migrate_via_measures_chained_and_direct_rows_on_the_same_episodes_and_writes_the_page(tmp_path, capsys):
    import argparse

    from experiments.ch5 import migrate
    p = argparse.ArgumentParser()
    migrate.add_parser(p.add_subparsers())
    args = p.parse_args(["migrate", "--quick", "--to", "omni", "--via", "nao", "--controller", "defined", "--also",
                         "defined", "--jobs", "1", "--no-progress", "--out-dir", str(tmp_path)])
    assert args.fn(args) == 0
    assert "report: " + str(tmp_path / "omni-via-nao.md") in capsys.readouterr().out
    res = json.loads((tmp_path / "omni-via-nao.json").read_text())
    rows = res["controllers"]["defined"]
    assert list(res["controllers"]) == ["defined"]
    shipped = Path("models/omni/mapper-best.json").exists()  # migrate --to omni's learned mapper, if it won
    assert list(rows) == ["source", chain.MATCHED, "direct, modelled parts"] + \
        (["direct, learned mapper"] if shipped else []) + ["chained, modelled parts", "chained, validated parts"]
    assert [x.startswith("direct, learned mapper: there is no models/omni/mapper-best") for x in
            res.get("skipped", [])] == ([] if shipped else [True])
    assert all(r["episodes"] == 4 for r in rows.values())  # --quick: the first 4 report starts, 1 episode each
    assert rows["chained, modelled parts"]["spec"]["via"] == "nao"
    # the Nao's validated parts are what `robograft defaults --to nao` chose for this controller
    from robograft.bodystack import body_defaults
    chosen = body_defaults("nao", "defined")
    assert (rows["chained, validated parts"]["spec"]["adapter"], rows["chained, validated parts"]["spec"]["mapper"]) == \
        (chosen["adapter"], chosen["mapper"])
    for name, r in rows.items():
        if name not in ("source", chain.MATCHED):
            assert r["retention"]["source_successes"] == rows[chain.MATCHED]["successes"]
    page = (tmp_path / "omni-via-nao.md").read_text()
    assert page.splitlines()[2].startswith("Generated by `robograft migrate --to omni --via nao --controller defined "
                                           "--episodes-per-start 1 --quick`")
    assert "- chained, modelled parts:" in page and "| direct, modelled parts: Omni, defined" in page
    # the chain's row is the pipeline with the via body's parts: its episodes are the pipeline's
    from robograft.pipeline import Pipeline
    from sim import scenario
    s = scenario.load("combined_report")[0]
    local = Pipeline("omni", "defined", "combined", adapter="geometric", mapper="modelled", via="nao").run(s, 0)
    from experiments.common.evaluate import plan, run_row
    got = run_row(ChainRow("omni", "defined", "geometric", "modelled", via="nao"), plan("combined_report", (0,), 1),
                  jobs=1, progress=False)
    assert [(e["outcome"], e["ticks"]) for e in got] == [(local.outcome, local.ticks)]


def test_compare_says_how_far_apart_the_rows_are_and_whether_their_intervals_separate():
    rows = {"direct, modelled parts": {"rate": 0.85, "ci95": [0.79, 0.89]},
            "chained, modelled parts": {"rate": 0.40, "ci95": [0.33, 0.47]},
            "chained, validated parts": {"rate": 0.83, "ci95": [0.77, 0.88]}}
    said = chain.compare(rows)
    assert said == ["chained, modelled parts: 45.0 points below direct, modelled parts (the 95 % intervals separate).",
                    "chained, validated parts: 2.0 points below direct, modelled parts (the 95 % intervals overlap)."]


# ---- a learned mapper on a body without a head, through the CLI ---------------------------------

def _args(stack="omni", **kw):
    from robograft.runspec import RunSpec
    return RunSpec(stack=stack, **kw)


def test_up_and_eval_take_a_learned_mapper_of_the_omni_and_refuse_one_that_does_not_fit(capsys, tmp_path):
    import shutil

    from robograft import cli
    omni = load_body("omni")
    assert cli._misfit_flags(_args(mapper=OMNI_MAPPER), omni, "up") is None
    assert cli._body_parts(_args(mapper=OMNI_MAPPER), omni, []) == ("geometric", OMNI_MAPPER)
    # a mapper learned for another body (same fields, other speeds): refused before anything starts
    shutil.copyfile(Path(OMNI_MAPPER).with_suffix(".pt"), tmp_path / "other.pt")
    meta = json.loads(Path(OMNI_MAPPER).with_suffix(".json").read_text())
    meta["mapper"]["target"] = "nao"
    (tmp_path / "other.json").write_text(json.dumps(meta))
    assert cli._misfit_flags(_args(mapper=str(tmp_path / "other")), omni, "up") == 2
    err = capsys.readouterr().err
    assert f"--mapper {tmp_path / 'other'}" in err and "was learned for the nao" in err and "this body is the omni" in err
    # the Pioneer's conversion takes none, a differential body's neither
    assert cli._misfit_flags(_args("pioneer", mapper=OMNI_MAPPER), load_body("pioneer"), "up") == 2
    assert cli._misfit_flags(_args(mapper="models/omni/mapper-nope"), omni, "eval") == 2
    assert "--mapper models/omni/mapper-nope" in capsys.readouterr().err


def test_the_omni_runs_models_omni_mapper_best_by_default_when_migrate_shipped_one(tmp_path, monkeypatch, capsys):
    import shutil

    from robograft import cli
    omni = load_body("omni")
    monkeypatch.setattr(cli, "MODELS", tmp_path)
    assert cli._body_parts(_args(), omni, []) == ("geometric", "modelled")  # none shipped: the modelled one
    (tmp_path / "omni").mkdir()
    for suf in (".pt", ".json"):
        shutil.copyfile(Path(OMNI_MAPPER).with_suffix(suf), tmp_path / "omni" / f"mapper-best{suf}")
    capsys.readouterr()
    assert cli._body_parts(_args(), omni, []) == ("geometric", str(tmp_path / "omni" / "mapper-best"))
    assert f"omni: action mapper {tmp_path / 'omni' / 'mapper-best'} (learned" in capsys.readouterr().err
    assert cli._body_parts(_args(mapper="modelled"), omni, []) == ("geometric", "modelled")


@pytest.mark.bus
def test_up_omni_with_a_learned_mapper_runs_it_over_the_bus_as_in_process(tmp_path, monkeypatch, capsys):
    """`robograft up omni --mapper models/omni/...`: the action mapper service drives the omni with
    the learned net, command for command the in-process pipeline's."""
    import msgpack
    from mcap.reader import make_reader

    from robograft import runs
    from robograft.cli import main
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    from tests.conftest import free_port, write_scenarios
    monkeypatch.setenv(runs.RUNTIME_ENV, str(tmp_path / "runtime"))
    scen = write_scenarios(tmp_path / "one.json", ["combined-3"], source="combined")
    rc = main(["up", "omni", "--mapper", OMNI_MAPPER, "--scenarios", str(scen), "--episodes", "1", "--rerun", "off",
               "--listen", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(tmp_path / "run"), "--run-timeout", "180"])
    out = capsys.readouterr().out
    assert rc == 0, out
    local = Pipeline("omni", "defined", "combined", adapter="geometric", mapper=OMNI_MAPPER).run(
        scenario_mod.load(str(scen))[0], 0, record=True)
    assert f"combined-3     #0  {local.outcome}" in out
    cmds = {}
    with open(tmp_path / "run" / "omni.mcap", "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["rg/omni/cmd"]):
            d = msgpack.unpackb(m.data)
            cmds.setdefault(d["tick"], (d["forward"], d["strafe"], d["turn"]))
    want = {t: (c["forward"], c["strafe"], c["turn"]) for t, _, _, c in local.steps}
    assert {t: cmds.get(t) for t in want} == want
    assert set(cmds) - set(want) <= {max(want) + 1}  # the bus may answer the episode's last frame too
    assert any(abs(s) > 1e-6 for _, s, _ in want.values())  # the learned net strafes; the modelled mapper never does
