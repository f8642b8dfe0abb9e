"""The lerobot side of `robograft export lerobot` / `import lerobot`: run by the lerobot venv's
Python (`make lerobot-venv`), never imported by robograft. It knows lerobot, numpy and the
standard library only, and talks to robograft/lerobot_io.py through a work directory:

  python bridge.py write WORK OUT   WORK/spec.json + WORK/episode-NNNN.npz -> LeRobotDataset v3 at OUT
  python bridge.py read DATASET WORK [--frames]
                                    a LeRobotDataset at DATASET -> WORK/spec.json + WORK/episode-NNNN.npz
                                    (--frames: with the camera frames, decoded by the dataset, RGB uint8)

Both go through lerobot's own LeRobotDataset: `create`, `add_frame`, `save_episode`, `finalize`
to write (Parquet frames, the camera as AV1 video, meta/info.json with the features), and
`LeRobotDataset(repo_id, root)` to read (frames decoded by lerobot's video decoding).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

CAMERA = "observation.images.camera"


def write(work: Path, out: Path) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    spec = json.loads((work / "spec.json").read_text())
    features = {k: {**v, "shape": tuple(v["shape"])} for k, v in spec["features"].items()}
    t0 = time.monotonic()
    ds = LeRobotDataset.create(spec["repo_id"], fps=spec["fps"], features=features, root=out,
                               robot_type=spec["robot_type"], use_videos=True,
                               image_writer_threads=2)  # the frames go to PNG files before the video: off the loop
    frames = 0
    for ep in spec["episodes"]:
        with np.load(work / ep["file"]) as z:  # each z[name] reads the whole array again: once each
            state, action, images = z["state"], z["action"], z["frames"]
        for i in range(len(state)):
            ds.add_frame({"observation.state": state[i], "action": action[i], CAMERA: images[i], "task": ep["task"]})
        ds.save_episode()
        frames += len(state)
    ds.finalize()
    return {"episodes": len(spec["episodes"]), "frames": frames, "seconds": round(time.monotonic() - t0, 3)}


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
    frames = "--frames" in argv
    argv = [a for a in argv if a != "--frames"]
    if len(argv) != 3 or argv[0] not in ("write", "read"):
        print(__doc__, file=sys.stderr)
        return 2
    a, b = Path(argv[1]), Path(argv[2])
    out = write(a, b) if argv[0] == "write" else read(a, b, frames)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
