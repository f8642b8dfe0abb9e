"""LeRobot datasets in and out (robograft/lerobot_io.py): a recording exported to a
LeRobotDataset v3 loads in lerobot's own LeRobotDataset with its episodes, actions, states and
frames those of the recording, and imported back it gives `robograft lfd` the same pairs.

lerobot runs in its own venv (`make lerobot-venv`, which .ci/run makes): without it these
tests skip, saying so."""
import json

import cv2
import numpy as np
import pytest

from robograft import lerobot_io as L
from tests.conftest import write_scenarios
from tests.test_standard_channels import record_nao

pytestmark = pytest.mark.skipif(not L.DEFAULT_PYTHON.exists(),
                                reason=f"no lerobot venv at {L.DEFAULT_PYTHON}: `make lerobot-venv` makes it")
def _cli(*argv) -> dict:
    """`robograft ARGV...` as a user runs it; its JSON report."""
    import contextlib
    import io

    from robograft.cli import main
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(list(argv)) == 0
    return json.loads(out.getvalue())


MAX_FRAME_ERROR = 12.0  # mean absolute difference in grey levels of an AV1 frame (CRF 30) to its source JPEG


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Two short Nao episodes recorded in-process, exported through lerobot, read back through it."""
    from sim.bodies import load_body
    tmp = tmp_path_factory.mktemp("lerobot")
    scen = write_scenarios(tmp / "two.json", ["approach-2", "approach-5"])  # in the set's order
    d = json.loads(scen.read_text())
    for s, secs in zip(d["scenarios"], (2.0, 1.5)):
        s["timeout_s"] = secs  # 20 and 15 ticks
    scen.write_text(json.dumps(d))
    mcap = tmp / "nao.mcap"
    record_nao(mcap, scen, "none")
    body = load_body("nao")
    recorded = L.read_episodes(mcap, "nao", body, "decision")
    res = _cli("export", "lerobot", str(mcap), "--out", str(tmp / "ds"))
    spec, eps = L.read_lerobot(tmp / "ds", frames=True)
    return {"tmp": tmp, "mcap": mcap, "recorded": recorded, "res": res, "spec": spec, "eps": eps, "body": body}


def test_the_export_declares_the_bodys_features_fps_and_robot_type(exported):
    info = json.loads((exported["tmp"] / "ds" / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["robot_type"] == "nao"
    feats = info["features"]
    assert feats["observation.state"]["names"] == L.obs_names(exported["body"])
    assert feats["observation.state"]["names"][:3] == ["target.x", "target.y", "target.size"]
    assert feats["action"]["names"] == ["forward", "turn"]
    assert feats[L.CAMERA]["dtype"] == "video" and feats[L.CAMERA]["shape"] == [240, 320, 3]
    assert info["total_episodes"] == 2 and info["total_frames"] == sum(len(e["ticks"]) for e in exported["recorded"])
    assert exported["res"]["episodes"] == 2 and exported["spec"]["lerobot_version"] == "0.4.4"


def test_lerobot_loads_the_recordings_episodes_actions_and_states(exported):
    rec, eps = exported["recorded"], exported["eps"]
    assert [len(e["ticks"]) for e in rec] == [len(e["state"]) for e in eps] == [20, 15]
    assert [e["task"] for e in eps] == ["approach-2", "approach-5"]
    for r, e in zip(rec, eps):
        assert list(e["frame_index"]) == list(range(len(r["ticks"])))  # the episode's boundaries
        assert np.array_equal(e["state"], r["state"]) and np.array_equal(e["action"], r["action"])
    # and what the MCAP holds, independently of the exporter's reading
    from services.recorder import read_messages
    dec = {(d["episode"], d["tick"]): d for _, d, _ in read_messages(exported["mcap"], topics=["rg/nao/decision"])}
    for i, r in enumerate(rec):
        want = np.float32([[dec[(i, t)]["forward"], dec[(i, t)]["turn"]] for t in r["ticks"]])
        assert np.array_equal(eps[i]["action"], want)


def test_lerobot_decodes_every_frame_as_the_recorded_one(exported):
    """0 mismatched frames: each frame lerobot decodes is closest to the recorded frame of its
    own tick (not a neighbour's) and within the codec's error of it."""
    from services.recorder import read_messages
    frames = {}
    for _, d, _ in read_messages(exported["mcap"], topics=["rg/nao/camera"]):
        img = np.frombuffer(d["data"], np.uint8).reshape(d["height"], d["width"], 3)
        frames.setdefault((d["episode"], d["tick"]), cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    mismatched, worst = [], 0.0
    for i, (r, e) in enumerate(zip(exported["recorded"], exported["eps"])):
        src = np.stack([frames[(i, t)] for t in r["ticks"]]).astype(np.float32)
        got = e["frames"].astype(np.float32)
        assert got.shape == src.shape
        for j in range(len(got)):
            err = np.abs(src - got[j]).mean(axis=(1, 2, 3))
            worst = max(worst, float(err[j]))
            if err[j] > MAX_FRAME_ERROR or err[j] > err.min() + 0.5:
                mismatched.append((i, j, float(err[j]), int(err.argmin())))
    assert mismatched == [], mismatched
    assert worst > 0  # decoded from the video, not handed over


def test_export_import_gives_lfd_the_same_pairs(exported):
    from learning.datasets import read_episodes, to_demos
    out = exported["tmp"] / "imported.mcap"
    res = _cli("import", "lerobot", str(exported["tmp"] / "ds"), "--out", str(out))
    assert res["action"] == "decision" and res["episodes"] == 2
    fields = L.obs_names(exported["body"])
    a = to_demos(read_episodes(exported["mcap"], "nao"), fields)
    b = to_demos(read_episodes(out, "nao"), fields)
    assert [len(d["X"]) for d in b] == [len(d["X"]) for d in a] == [20, 15]
    for x, y in zip(a, b):  # LeRobot keeps float32: the pairs are the recording's, to float32
        assert np.array_equal(np.float32(x["X"]), np.float32(y["X"]))
        assert np.array_equal(np.float32(x["Y"]), np.float32(y["Y"]))
    assert [d["scenario"] for d in b] == ["approach-2", "approach-5"]


def test_a_dataset_that_does_not_fit_the_body_is_refused_naming_the_fields(exported):
    with pytest.raises(L.LeRobotError, match=r"observation.state names .* do not fit body pioneer"):
        L.import_lerobot(exported["tmp"] / "ds", exported["tmp"] / "x.mcap", body_name="pioneer")
    with pytest.raises(L.LeRobotError, match="exists"):
        L.export_lerobot([exported["mcap"]], exported["tmp"] / "ds")
    with pytest.raises(L.LeRobotError, match="no meta/info.json"):
        L.import_lerobot(exported["tmp"], exported["tmp"] / "x.mcap")


def test_export_refuses_a_codec_lerobot_has_no_software_encoder_for(exported):
    with pytest.raises(L.LeRobotError, match=r"--vcodec 'vp9': one of libsvtav1, h264, hevc"):
        L.export_lerobot([exported["mcap"]], exported["tmp"] / "vp9", vcodec="vp9")
    assert not (exported["tmp"] / "vp9").exists()
    assert exported["res"]["vcodec"] == "libsvtav1"  # lerobot's default, what the export ran with


def test_the_bridge_refuses_what_it_does_not_know_and_a_stream_naming_a_missing_episode(exported, tmp_path):
    """The export's lerobot side: an unknown flag is its usage and exit 2; an episode line naming
    no file stops it with lerobot's error, which the export raises with the log's end."""
    import subprocess
    py = str(L.lerobot_python())
    r = subprocess.run([py, str(L.BRIDGE), "write", str(tmp_path), str(tmp_path / "out"), "--fast"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "bridge.py write WORK OUT [--stream]" in r.stderr
    spec = {"repo_id": "robograft/t", "fps": 10, "robot_type": "nao", "vcodec": "libsvtav1",
            "features": L.features(exported["body"], "decision")}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    r = subprocess.run([py, str(L.BRIDGE), "write", str(tmp_path), str(tmp_path / "out"), "--stream"],
                       input=json.dumps({"file": "episode-0000.npz", "task": "t"}) + "\n",
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "episode-0000.npz" in r.stderr
