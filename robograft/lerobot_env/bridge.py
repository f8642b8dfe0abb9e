"""The lerobot side of `robograft export lerobot` / `import lerobot`: run by the lerobot venv's
Python (`make lerobot-venv`), never imported by robograft. It knows lerobot, numpy and the
standard library only, and talks to robograft/lerobot_io.py through a work directory:

  python bridge.py write WORK OUT [--stream]
                                    WORK/spec.json + WORK/episode-NNNN.npz -> LeRobotDataset v3 at OUT
                                    (--stream: the episodes named one JSON line each on stdin, not in
                                    spec.json, each added as it comes)
  python bridge.py read DATASET WORK [--frames]
                                    a LeRobotDataset at DATASET -> WORK/spec.json + WORK/episode-NNNN.npz
                                    (--frames: with the camera frames, decoded by the dataset, RGB uint8)

Both go through lerobot's own LeRobotDataset: `create` (with its streaming video encoder),
`add_frame`, `save_episode`, `finalize` to write (Parquet frames, the camera as AV1 video by
default, meta/info.json with the features), and
`LeRobotDataset(repo_id, root)` to read (frames decoded by lerobot's video decoding).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

CAMERA = "observation.images.camera"


def write(work: Path, out: Path, stream: bool = False) -> dict:
    """WORK/spec.json's dataset at OUT. Its episodes: spec["episodes"], or with `stream` one JSON
    line per episode on stdin, each file read (and removed) as its line arrives, till stdin ends."""
    t_import = time.monotonic()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    spec = json.loads((work / "spec.json").read_text())
    features = {k: {**v, "shape": tuple(v["shape"])} for k, v in spec["features"].items()}
    t0 = time.monotonic()
    # Streaming encoding: each frame goes to lerobot's encoder thread as it is added, and the
    # video's statistics are computed there; without it every frame is written as a PNG, waited
    # for, and read back for the statistics and the encoder (most of an export's time: 49.6 s
    # against 16.9 s for the same 1,132 frames here). Its queue is unbounded (maxsize 0): a full
    # queue makes lerobot drop the frame, which a live camera wants and an export must not.
    ds = LeRobotDataset.create(spec["repo_id"], fps=spec["fps"], features=features, root=out,
                               robot_type=spec["robot_type"], use_videos=True, vcodec=spec.get("vcodec", "libsvtav1"),
                               streaming_encoding=True, encoder_queue_maxsize=0)
    episodes = (json.loads(line) for line in sys.stdin if line.strip()) if stream else iter(spec["episodes"])
    n_eps = frames = 0
    for ep in episodes:
        with np.load(work / ep["file"]) as z:  # each z[name] reads the whole array again: once each
            state, action, images = z["state"], z["action"], z["frames"]
        if stream:
            (work / ep["file"]).unlink()
        for i in range(len(state)):
            ds.add_frame({"observation.state": state[i], "action": action[i], CAMERA: images[i], "task": ep["task"]})
        ds.save_episode()
        n_eps += 1
        frames += len(state)
    ds.finalize()
    return {"episodes": n_eps, "frames": frames, "vcodec": ds.vcodec, "import_s": round(t0 - t_import, 3),
            "seconds": round(time.monotonic() - t0, 3)}


def read(root: Path, work: Path, frames: bool = False) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    meta = LeRobotDatasetMetadata(root.name, root=root)
    ds = LeRobotDataset(root.name, root=root, video_backend="video_reader")
    cols = ds.hf_dataset.with_format("numpy")
    ep_index = np.asarray(cols["episode_index"])
    frame_index = np.asarray(cols["frame_index"])
    state = np.stack(cols["observation.state"]).astype(np.float32)
    action = np.stack(cols["action"]).astype(np.float32)
    tasks = {int(i): t for t, i in zip(meta.tasks.index, meta.tasks["task_index"])}
    task_index = np.asarray(cols["task_index"])
    work.mkdir(parents=True, exist_ok=True)
    episodes = []
    for e in sorted(set(ep_index.tolist())):
        rows = np.flatnonzero(ep_index == e)
        rows = rows[np.argsort(frame_index[rows])]
        f = f"episode-{e:04d}.npz"
        extra = {}
        if frames and CAMERA in meta.features:
            extra["frames"] = np.stack([(ds[int(r)][CAMERA].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                                        for r in rows])
        np.savez(work / f, state=state[rows], action=action[rows], frame_index=frame_index[rows], **extra)
        episodes.append({"episode": int(e), "file": f, "frames": len(rows), "task": tasks.get(int(task_index[rows[0]]))})
    spec = {"repo_id": meta.repo_id, "fps": meta.fps, "robot_type": meta.robot_type,
            "features": {k: {kk: (list(vv) if isinstance(vv, tuple) else vv) for kk, vv in v.items()}
                         for k, v in meta.features.items()},
            "episodes": episodes, "frames": len(ds), "lerobot_version": _version()}
    (work / "spec.json").write_text(json.dumps(spec, indent=1))
    return {"episodes": len(episodes), "frames": len(ds)}


def _version() -> str:
    from importlib.metadata import version
    return version("lerobot")


def main(argv: list[str]) -> int:
    flags = {a for a in argv if a.startswith("--")}
    argv = [a for a in argv if not a.startswith("--")]
    if len(argv) != 3 or argv[0] not in ("write", "read") or flags - {"--frames", "--stream"}:
        print(__doc__, file=sys.stderr)
        return 2
    a, b = Path(argv[1]), Path(argv[2])
    out = write(a, b, "--stream" in flags) if argv[0] == "write" else read(a, b, "--frames" in flags)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
