"""Figures 3.3, 3.4 and 4.2 of the thesis, from the shipped models and the simulator.

  figure 3.3  the approach behaviour's movement (forward) and turning force over the target's x
              and its size on screen: the defined controller beside the learned one
              (models/approach-mffnn-10, the lowest test MSE of table 3.1)
  figure 3.4  the avoid behaviour's turning force over the obstacle's x and size: defined beside
              learned (models/avoid-ffnn-20, the lowest mean test MSE of table 3.3)
  figure 4.2  both robots' views of both objects (red notebook, green ball) at once, rendered by
              the simulator's cameras (sim/camera.py): the Pioneer's, and the Nao's with its head
              turned to each

Writes docs/figures/fig3.3-approach-forces.png, fig3.4-avoid-turn.png, fig4.2-views.png and
docs/figures.json (the numbers the reproduction table quotes: learned vs defined differences).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

APPROACH_MODEL = "models/approach-mffnn-10"
AVOID_MODEL = "models/avoid-ffnn-20"


def _obs(obj: str, x: float, size: float, y: float = 0.0) -> dict:
    seen = {"x": float(x), "y": float(y), "size": float(size), "time": 0.0, "visible": 1.0}
    none = {"x": 0.0, "y": 0.0, "size": 0.0, "time": 60.0, "visible": 0.0}
    return {"target": seen if obj == "target" else none, "obstacle": seen if obj == "obstacle" else none}


def force_grid(controller_spec: str, behaviour: str, obj: str, xs, sizes, y: float = 0.0) -> dict:
    """Decision (forward, turn) over a grid of x (columns) and size (rows), one fresh step each."""
    from services.controller import make_controller
    c = make_controller(controller_spec, behaviour)
    fwd, turn = np.zeros((len(sizes), len(xs))), np.zeros((len(sizes), len(xs)))
    for i, s in enumerate(sizes):
        for j, x in enumerate(xs):
            c.reset()
            d = c.step(_obs(obj, x, s, y))
            fwd[i, j], turn[i, j] = d["forward"], d["turn"]
    return {"forward": fwd, "turn": turn}


def _panels(path: Path, xs, sizes, grids: list, titles: list, suptitle: str) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = len(grids)
    cols = 2
    rows = math.ceil(n / cols)
    fig = plt.figure(figsize=(5.2 * cols, 4.2 * rows))
    X, S = np.meshgrid(xs, sizes)
    for k, (g, t) in enumerate(zip(grids, titles)):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        ax.plot_surface(X, S, g, cmap="viridis", linewidth=0, antialiased=True)
        ax.set_xlabel("x on screen")
        ax.set_ylabel("size on screen")
        ax.set_title(t, fontsize=10)
    fig.suptitle(suptitle)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _demo_range(spec: str) -> tuple[float, dict]:
    """The learned net's typical y (its training mean) and the x / size its demonstrations
    covered (mean +- 2 sd): outside it the net extrapolates."""
    meta = json.loads(Path(spec).with_suffix(".json").read_text())
    f, n = [k.partition(".")[2] for k in meta["input_fields"]], meta["normalization"]
    m, sd = dict(zip(f, n["x_mean"])), dict(zip(f, n["x_std"]))
    return m["y"], {k: [round(m[k] - 2 * sd[k], 4), round(m[k] + 2 * sd[k], 4)] for k in ("x", "size")}


def figure_3_3(out: Path, models: Path, n: int = 41) -> dict:
    xs, sizes = np.linspace(-1, 1, n), np.linspace(0.0, 0.6, n)
    spec = str(models / Path(APPROACH_MODEL).name)
    y, covered = _demo_range(spec)
    d = force_grid("defined", "approach", "target", xs, sizes, y)
    lr = force_grid(spec, "approach", "target", xs, sizes, y)
    _panels(out, xs, sizes, [d["forward"], lr["forward"], d["turn"], lr["turn"]],
            ["movement force, defined", f"movement force, learned ({Path(spec).name})",
             "turning force, defined", f"turning force, learned ({Path(spec).name})"],
            f"Figure 3.3: approach forces over the target's x and size (y = {y:.2f}, visible)\n"
            f"the demonstrations covered x {covered['x'][0]:+.2f}..{covered['x'][1]:+.2f}, "
            f"size {max(0.0, covered['size'][0]):.2f}..{covered['size'][1]:.2f}")
    inside = (np.abs(xs - np.mean(covered["x"]))[None, :] <= (covered["x"][1] - covered["x"][0]) / 2) & \
             ((sizes[:, None] >= covered["size"][0]) & (sizes[:, None] <= covered["size"][1]))
    return {"png": out.name, "model": Path(spec).name, "grid": [n, n], "y": y, "demonstrated": covered,
            "mean_abs_diff_demonstrated": {k: float(np.abs(d[k] - lr[k])[inside].mean()) if inside.any() else None
                                           for k in ("forward", "turn")},
            "max_abs_diff": {k: float(np.abs(d[k] - lr[k]).max()) for k in ("forward", "turn")},
            "mean_abs_diff": {k: float(np.abs(d[k] - lr[k]).mean()) for k in ("forward", "turn")}}


def figure_3_4(out: Path, models: Path, n: int = 41) -> dict:
    # the ball takes at most about 1 % of the image (models/avoid-*.json: size 0.0018 on average)
    xs, sizes = np.linspace(-1, 1, n), np.linspace(0.0, 0.012, n)
    spec = str(models / Path(AVOID_MODEL).name)
    y, covered = _demo_range(spec)
    d = force_grid("defined", "avoid", "obstacle", xs, sizes, y)
    lr = force_grid(spec, "avoid", "obstacle", xs, sizes, y)
    diff = np.abs(d["turn"] - lr["turn"])
    _panels(out, xs, sizes, [d["turn"], lr["turn"]],
            ["turning force, defined", f"turning force, learned ({Path(spec).name})"],
            f"Figure 3.4: avoid turning force over the obstacle's x and size (y = {y:.2f}, visible)")
    return {"png": out.name, "model": Path(spec).name, "grid": [n, n], "y": y, "demonstrated": covered,
            "max_abs_diff": {"turn": float(diff.max())}, "mean_abs_diff": {"turn": float(diff.mean())},
            "turn_range_defined": [float(d["turn"].min()), float(d["turn"].max())],
            "forward_max_abs": {"defined": float(np.abs(d["forward"]).max()),
                                "learned": float(np.abs(lr["forward"]).max())}}


def figure_4_2(out: Path) -> dict:
    """The Pioneer's view and the Nao's (head towards the notebook, then towards the ball), both
    objects in the scene: the notebook's stand at its place, the ball on the floor between."""
    import cv2

    from sim.episode import Episode, JudgeConfig
    from sim.robots import make_robot
    from sim.scenario import Scenario
    from sim.world import WorldConfig
    target, ball = (1.6, 0.0, math.pi), (0.85, 0.12)
    start = (0.15, 0.0, 0.0)
    scen = Scenario("figure-4.2", start, target, ball, 42, 60.0)
    views, labels = [], []
    for kind, heads in (("pioneer", [None]), ("nao", [(0.0, math.radians(-8)), (math.radians(-6), math.radians(18))])):
        bot, cam = make_robot(kind)
        ep = Episode(bot, cam, WorldConfig(start_jitter=(0.0, 0.0)), JudgeConfig(stop_s=1e9, lost_s=1e9))
        ep.reset(scen, 0)
        for h in heads:
            if h is not None:
                tgt = ep.robot.set_head(*h)
                stop = {"kind": "nao", "forward": 0.0, "strafe": 0.0, "turn": 0.0}
                for _ in range(100):
                    ep.step(stop)
                    j = ep.robot.joints()
                    if abs(j["yaw"] - tgt["yaw"]) < 1e-9 and abs(j["pitch"] - tgt["pitch"]) < 1e-9:
                        break
            img = ep.render()
            views.append(img)
            labels.append("Pioneer camera" if h is None else
                          f"Nao camera, head yaw {math.degrees(ep.robot.joints()['yaw']):+.0f} deg, "
                          f"pitch {math.degrees(ep.robot.joints()['pitch']):+.0f} deg")
    hmax = max(v.shape[0] for v in views)
    tiles = []
    for v, lab in zip(views, labels):
        scale = 240 / v.shape[0]
        v = cv2.resize(v, (int(v.shape[1] * scale), 240), interpolation=cv2.INTER_AREA)
        pad = np.full((28, v.shape[1], 3), 255, np.uint8)
        cv2.putText(pad, lab, (4, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.vstack([pad, v]))
        tiles.append(np.full((268, 6, 3), 255, np.uint8))
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.hstack(tiles[:-1]))
    return {"png": out.name, "views": labels, "native_sizes": [list(v.shape[:2]) for v in views], "max_h": hmax,
            "scene": {"start": list(start), "target": list(target), "ball": list(ball)}}


def make_all(docs: Path = Path("docs"), models: Path = Path("models"), n: int = 41) -> dict:
    figs = docs / "figures"
    out = {"3.3": figure_3_3(figs / "fig3.3-approach-forces.png", models, n),
           "3.4": figure_3_4(figs / "fig3.4-avoid-turn.png", models, n),
           "4.2": figure_4_2(figs / "fig4.2-views.png")}
    (docs / "figures.json").write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    print(json.dumps(make_all(), indent=1))
