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


def figure_3_3(out: Path, models: Path, n: int = 41, model: str = APPROACH_MODEL) -> dict:
    xs, sizes = np.linspace(-1, 1, n), np.linspace(0.0, 0.6, n)
    spec = str(models / Path(model).name)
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


def figure_3_4(out: Path, models: Path, n: int = 41, model: str = AVOID_MODEL) -> dict:
    # the ball takes at most about 1 % of the image (models/avoid-*.json: size 0.0018 on average)
    xs, sizes = np.linspace(-1, 1, n), np.linspace(0.0, 0.012, n)
    spec = str(models / Path(model).name)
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


def approach_demos(runs: int = 5) -> list[dict]:
    """The approach demonstrations of chapter 3 in-process: the defined controller from the 9
    positions, `runs` episodes each (indices 0..runs-1, as `robograft demos`), one demonstration
    an episode: X = target x, y, size, visible; Y = forward, turn."""
    from robograft.pipeline import Pipeline
    from sim import scenario as scenario_mod
    pipe = Pipeline("pioneer", "defined", "approach")
    out = []
    for s in scenario_mod.load("approach"):
        for i in range(runs):
            r = pipe.run(s, i, record=True)
            X = [[o["target"][f] for f in ("x", "y", "size", "visible")] for _, o, _, _ in r.steps]
            Y = [[d["forward"], d["turn"]] for _, _, d, _ in r.steps]
            out.append({"demo": f"{s.name}#{i}", "X": np.array(X, float), "Y": np.array(Y, float)})
    return out


def figure_anneal(out: Path, epochs: int = 1000, hidden: int = 100, seed: int = 0, runs: int = 5) -> dict:
    """The ESN's annealing search (thesis 2.3.3, 3.3.2) shown: every epoch's perturbed reservoir,
    accepted or rejected on its training error, its test error beside, and the current net's
    errors. Demonstrations in-process (the same as the bus ones, `robograft demos`), split by
    demonstration (every 9th to test), inputs standardised on the training ones."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from learning import esn as esn_mod
    from learning.train import TrainConfig
    demos = approach_demos(runs)
    test = demos[4::9]
    train = [d for d in demos if d not in test]
    Xall = np.concatenate([d["X"] for d in train])
    mu, sd = Xall.mean(0), np.maximum(Xall.std(0), 0.01)
    norm = lambda ds: ([(d["X"] - mu) / sd for d in ds], [d["Y"] for d in ds])  # noqa: E731
    cfg = TrainConfig(family="esn", hidden=hidden, epochs=epochs, seed=seed)
    shape = esn_mod.ESNShape(4, hidden, 2, cfg.washout)
    rng = np.random.default_rng(seed)
    params = esn_mod.init_params(shape, rng, spectral_radius=cfg.spectral_radius, density=cfg.density,
                                 input_scale=cfg.input_scale)

    def mse(pred, tgt):
        return float(np.mean(np.concatenate([(a - b) ** 2 for a, b in zip(pred, tgt)])))
    res = esn_mod.anneal(params, shape, norm(train), mse, rng, epochs=epochs, temperature=cfg.temperature,
                         decay=cfg.decay, p_accept=cfg.p_accept, select=norm(test))
    t = np.arange(1, len(res.candidates) + 1)
    acc = np.array(res.accepted)
    better = np.array([c < e for c, e in zip(res.candidates, res.train[:-1])])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4), sharex=True)
    ax = axes[0]
    ax.scatter(t[~acc], np.array(res.candidates)[~acc], s=4, c="0.7", label="rejected move (train error)")
    ax.scatter(t[acc & better], np.array(res.candidates)[acc & better], s=9, c="tab:green", label="accepted: better")
    ax.scatter(t[acc & ~better], np.array(res.candidates)[acc & ~better], s=16, c="tab:red", marker="x",
               label="accepted: worse (p = 0.1 * 0.99^t)")
    ax.plot(np.arange(len(res.train)), res.train, c="tab:blue", lw=1.2, label="current net, train")
    ax.set_yscale("log")
    ax.set_xlabel("annealing epoch")
    ax.set_ylabel("MSE")
    ax.set_title(f"ESN-{hidden}h: moves on the training error")
    ax.legend(fontsize=7)
    ax = axes[1]
    cs = np.array([np.nan if c is None else c for c in res.candidates_select])
    ax.scatter(t[~acc], cs[~acc], s=4, c="0.7", label="rejected move (test error)")
    ax.scatter(t[acc], cs[acc], s=9, c="tab:green", label="accepted move (test error)")
    ax.plot(np.arange(len(res.select)), res.select, c="tab:red", lw=1.2, label="current net, test")
    ax.axhline(res.select[0], c="k", ls=":", lw=1, label=f"starting reservoir, test {res.select[0]:.4f}")
    ax.set_yscale("log")
    ax.set_xlabel("annealing epoch")
    ax.set_title(f"the same nets on the test demonstrations (kept: epoch {res.best_epoch})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    n_acc = int(acc.sum())
    return {"png": out.name, "epochs": epochs, "hidden": hidden, "seed": seed, "train_demos": len(train),
            "test_demos": len(test), "accepted": n_acc, "accepted_worse": int(res.accepted_worse),
            "rejected": int(len(acc) - n_acc), "train_start": res.train[0], "train_end": res.train[-1],
            "train_min": float(min(res.train)), "test_start": res.select[0], "test_end": res.select[-1],
            "test_min_of_candidates": float(np.nanmin(cs)) if len(cs) else None, "kept_epoch": res.best_epoch,
            "accepted_better_also_better_on_test": int(sum(
                1 for k in range(len(acc)) if acc[k] and better[k] and cs[k] < res.select[k]))}


def make_all(docs: Path = Path("docs"), models: Path = Path("models"), n: int = 41, anneal: int = 1000,
             approach: str = APPROACH_MODEL, avoid: str = AVOID_MODEL) -> dict:
    """Every figure; `anneal`: the ESN's annealing epochs (0: no annealing figure); `approach`,
    `avoid`: the learned models of figures 3.3 and 3.4, by name in `models` (a quick lfd run
    trains neither mFFNN-10h nor FFNN-20h: `robograft reproduce --quick` gives its -best)."""
    figs = docs / "figures"
    out = {"3.3": figure_3_3(figs / "fig3.3-approach-forces.png", models, n, approach),
           "3.4": figure_3_4(figs / "fig3.4-avoid-turn.png", models, n, avoid),
           "4.2": figure_4_2(figs / "fig4.2-views.png")}
    if anneal:
        out["anneal"] = figure_anneal(figs / "fig3.8e-anneal.png", epochs=anneal)
    (docs / "figures.json").write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    print(json.dumps(make_all(), indent=1))
