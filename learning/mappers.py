"""Action mappers learned from exploration (thesis 5.3.1, 5.3.2, and one beyond the thesis).

Data: the two robots' exploration transitions (experiments/ch5/explore.py), o = target (x, y,
size, visible) in the Pioneer's format (the Nao's through its chapter 4 adapter), the Pioneer's
action a decision (forward, turn), the Nao's an API command (forward, strafe, turn).

  model-based (5.3.1)  a forward model of the Nao, FFNN (o_t, c_t) -> o_t+1 with 5-200 hidden
                       units (table 5.1: 60/40 split, online SGD lr 0.01, 1,000 epochs); then
                       a converter net d -> c (2/5/7 hidden) trained by back-propagating the
                       error of the frozen model's prediction against the Pioneer's observed
                       o_t+1 through the model into the converter (figure 5.1).
  euclid (5.3.2 a)     each Nao transition (o_t, o_t+1) matched to the nearest Pioneer one,
                       Euclidean; the matches below the mean distance give (d, c) pairs;
                       FFNN 2/5/7 hidden d -> c, batch gradient descent, 1,000 epochs (table 5.2).
  product (5.3.2 b)    the observation changes matched by the mean of their componentwise
                       products; the matches above the mean are kept (table 5.3).
  effect (ours)        matches effects, not samples: a model of the observation *change* of each
                       robot (FFNN (o, a) -> o_t+1 - o_t, one per robot), then a converter d -> c
                       trained so that the Nao's predicted change under c equals the Pioneer's
                       predicted change under d, over the states the Pioneer visited, each
                       component weighted by its spread. Two models average the noise out of
                       both sides (the thesis matched noisy single samples, or predicted the
                       next observation, where the action's effect is a small change on top of
                       an identity the net must also learn).
  linear (ours)        each robot's linear effect over 1 s (least squares on action, observation),
                       c = A d the least-effort solution of B_nao A = B_pioneer in the Pioneer's units.
  reach (ours)         the same linear effects, each robot's in units of its own reach (the largest
                       change any one unit action makes on that component): a decision asks the Nao
                       for the same share of what it can do, not for the Pioneer's change, which its
                       slower walk cannot make. The components matched (x, size | x, y, size) are
                       chosen in closed loop on the validation starts.

Any target whose commands are normalised (forward, strafe, turn in [-1, 1]: the Nao, omni) is
learned the same way: `train_all` reads the command's width from the target's transitions and
names the mappers' outputs by the target's command fields (sim/bodies: Body.command_fields).

Splits are by episode, never by sample: 45 % training, 15 % validation (which epoch and which
size is kept), 40 % test (the tables' errors, never used for a choice). Which mapper is
"best" is decided in closed loop on validation starts and seeds (experiments/ch5/migrate.py).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from learning.data import Normalization

OBS_NAMES = ("x", "y", "size", "visible")
DEC = ("decision.forward", "decision.turn")
API = ("forward", "strafe", "turn")
"""the Nao's command fields (sim/bodies/nao.yaml): the default target's"""


@dataclass(frozen=True)
class MapperConfig:
    model_sizes: tuple = (5, 10, 20, 50, 100, 200)
    """hidden units of the Nao's forward model (table 5.1)"""
    model_epochs: int = 1000
    model_lr: float = 0.01
    mapper_sizes: tuple = (2, 5, 7)
    """hidden units of the converters (tables 5.2, 5.3)"""
    mapper_epochs: int = 1000
    mapper_lr: float = 0.5
    """batch gradient descent on standardised data"""
    effect_epochs: int = 300
    """Adam epochs of the change models and of the effect converter"""
    effort: float = 0.05
    """effect matching: weight of the squared command (the least-effort command among those
    with the same predicted change; the change error is in units of its spread)"""
    effect_horizon: int = 10
    """ticks over which the effect of a held action is measured (1 s: two Nao steps; one
    tick of a walking robot's view is mostly its gait)"""
    seed: int = 0
    split: tuple = (0.45, 0.15, 0.40)


QUICK = MapperConfig(model_sizes=(5, 20), model_epochs=40, mapper_epochs=100, effect_epochs=40)


# ---- splits -----------------------------------------------------------------------------------
def split_by_episode(episodes: np.ndarray, fractions=(0.45, 0.15, 0.40), seed: int = 0) -> tuple:
    """Row indices of train / validation / test, whole episodes on one side only, shuffled."""
    eps = np.unique(episodes)
    rng = np.random.default_rng(seed)
    rng.shuffle(eps)
    counts = np.array([np.sum(episodes == e) for e in eps])
    cum = np.cumsum(counts) / counts.sum()
    a, b = fractions[0], fractions[0] + fractions[1]
    sides = [eps[cum <= a], eps[(cum > a) & (cum <= b)], eps[cum > b]]
    if len(eps) >= 3:  # every side gets an episode, however uneven the counts
        for i, s in enumerate(sides):
            if len(s) == 0:
                sides[i] = eps[[0, len(eps) // 2, -1][i]:][:1]
    return tuple(np.flatnonzero(np.isin(episodes, s)) for s in sides)


# ---- stacked online SGD: several FFNNs of different sizes on the same data in one loop ----------
class StackedFFNN:
    """K one-hidden-layer tanh FFNNs (sizes h_1..h_K) trained side by side by per-sample SGD.

    Their hidden layers are laid next to each other and the output matrix is block-diagonal with
    the off-block gradient masked, so each net gets exactly the updates it would get alone (the
    samples in the same order); one Python loop over the samples serves all K nets.
    """

    def __init__(self, n_in: int, sizes: tuple, n_out: int, seed: int):
        rng = np.random.default_rng(seed)
        self.sizes, self.n_in, self.n_out = tuple(sizes), n_in, n_out
        H, K = sum(sizes), len(sizes)
        self.W1 = np.zeros((H, n_in))
        self.b1 = np.zeros(H)
        self.W2 = np.zeros((K * n_out, H))
        self.b2 = np.zeros(K * n_out)
        self.mask = np.zeros_like(self.W2)
        o = 0
        for k, h in enumerate(sizes):  # torch.nn.Linear's initialisation, per net
            a1, a2 = 1 / np.sqrt(n_in), 1 / np.sqrt(h)
            self.W1[o:o + h] = rng.uniform(-a1, a1, (h, n_in))
            self.b1[o:o + h] = rng.uniform(-a1, a1, h)
            self.W2[k * n_out:(k + 1) * n_out, o:o + h] = rng.uniform(-a2, a2, (n_out, h))
            self.b2[k * n_out:(k + 1) * n_out] = rng.uniform(-a2, a2, n_out)
            self.mask[k * n_out:(k + 1) * n_out, o:o + h] = 1
            o += h

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(N, K, n_out)"""
        Y = np.tanh(X @ self.W1.T + self.b1) @ self.W2.T + self.b2
        return Y.reshape(len(X), len(self.sizes), self.n_out)

    def epoch(self, X: np.ndarray, Y: np.ndarray, order: np.ndarray, lr: float) -> None:
        from learning.fastsgd import online_epoch
        Yt = np.tile(Y, (1, len(self.sizes))).astype(np.float64)
        lo = np.array([int(np.flatnonzero(r)[0]) for r in self.mask], np.int64)
        hi = np.array([int(np.flatnonzero(r)[-1]) + 1 for r in self.mask], np.int64)
        online_epoch(self.W1, self.b1, self.W2, self.b2, lo, hi, np.asarray(X, np.float64), Yt,
                     np.asarray(order, np.int64), float(lr))

    def state(self, k: int) -> dict:
        """The torch-named state_dict of net k (learning.nets.FFNN)."""
        o = sum(self.sizes[:k])
        h = self.sizes[k]
        r = slice(k * self.n_out, (k + 1) * self.n_out)
        return {"hidden.weight": self.W1[o:o + h].astype(np.float64), "hidden.bias": self.b1[o:o + h].astype(np.float64),
                "out.weight": self.W2[r, o:o + h].astype(np.float64), "out.bias": self.b2[r].astype(np.float64)}


def train_stacked(X, Y, sizes, sets: dict, *, epochs: int, lr: float, seed: int, progress=None) -> dict:
    """Online SGD of FFNNs of each size (stacked) on normalised data; keeps each net's epoch of
    lowest validation error. Returns {size: {"state", "val", "test", "train", "epoch"}}, history."""
    tr = sets["train"]
    net = StackedFFNN(X.shape[1], sizes, Y.shape[1], seed)
    rng = np.random.default_rng(seed + 1)
    K = len(sizes)

    def mse(idx):
        if len(idx) == 0:
            return np.full(K, np.nan)
        P = net.predict(X[idx])
        return ((P - Y[idx][:, None, :]) ** 2).mean(axis=(0, 2))

    best = {k: (np.inf, 0, net.state(k)) for k in range(K)}
    hist = {"epoch": [], **{f"{s}/{name}": [] for s in sizes for name in ("train", "val", "test")}}
    for ep in range(epochs + 1):
        if ep:
            net.epoch(X, Y, rng.permutation(tr), lr)
        errs = {name: mse(sets[name]) for name in ("train", "val", "test")}
        hist["epoch"].append(ep)
        for k, s in enumerate(sizes):
            for name in errs:
                hist[f"{s}/{name}"].append(float(errs[name][k]))
            if errs["val"][k] < best[k][0]:
                best[k] = (float(errs["val"][k]), ep, net.state(k))
        if progress:
            progress(1)
    out = {}
    for k, s in enumerate(sizes):
        i = hist["epoch"].index(best[k][1])
        out[s] = {"state": best[k][2], "epoch": best[k][1], "val": hist[f"{s}/val"][i], "test": hist[f"{s}/test"][i],
                  "train": hist[f"{s}/train"][i]}
    return out, hist


# ---- torch helpers (batch training is cheap) ----------------------------------------------------
def _torch_ffnn(n_in, h, n_out, seed):
    import torch

    from learning.nets import FFNN
    # These nets are tiny: one thread is fastest, and several oversubscribe a busy 2-core machine.
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    return FFNN(n_in, h, n_out)


def _state_np(net) -> dict:
    return {k: v.detach().double().numpy().copy() for k, v in net.state_dict().items()}


def _load_state(net, state: dict):
    import torch
    net.load_state_dict({k: torch.tensor(v, dtype=torch.float32) for k, v in state.items()})
    return net


def train_batch(X, Y, sizes, sets: dict, *, epochs: int, lr: float, seed: int) -> tuple[dict, dict]:
    """Full-batch gradient descent of an FFNN per size on normalised data (tables 5.2, 5.3);
    keeps each net's epoch of lowest validation error."""
    import torch
    Xt = {k: torch.tensor(X[v], dtype=torch.float32) for k, v in sets.items()}
    Yt = {k: torch.tensor(Y[v], dtype=torch.float32) for k, v in sets.items()}
    out, hist = {}, {"epoch": list(range(epochs + 1))}
    for s in sizes:
        net = _torch_ffnn(X.shape[1], s, Y.shape[1], seed)
        opt = torch.optim.SGD(net.parameters(), lr=lr)
        best = (np.inf, 0, _state_np(net))
        h = {name: [] for name in sets}
        for ep in range(epochs + 1):
            if ep:
                opt.zero_grad()
                loss = ((net(Xt["train"]) - Yt["train"]) ** 2).mean()
                loss.backward()
                opt.step()
            with torch.no_grad():
                for name in sets:
                    h[name].append(float(((net(Xt[name]) - Yt[name]) ** 2).mean()) if len(sets[name]) else np.nan)
            if h["val"][-1] < best[0]:
                best = (h["val"][-1], ep, _state_np(net))
        out[s] = {"state": best[2], "epoch": best[1], **{name: h[name][best[1]] for name in sets}}
        hist.update({f"{s}/{name}": h[name] for name in sets})
    return out, hist


# ---- model-free matching (5.3.2) ----------------------------------------------------------------
def _chunks(n: int, size: int = 512):
    for a in range(0, n, size):
        yield slice(a, min(n, a + size))


def match_euclid(nao, pioneer) -> tuple[np.ndarray, np.ndarray]:
    """For every Nao transition: the nearest Pioneer transition (o_t, o_t+1) and its distance."""
    A = np.hstack([nao.o, nao.o2])
    B = np.hstack([pioneer.o, pioneer.o2])
    bb = (B * B).sum(1)
    idx, dist = np.empty(len(A), int), np.empty(len(A))
    for s in _chunks(len(A)):
        d2 = (A[s] * A[s]).sum(1)[:, None] - 2 * A[s] @ B.T + bb[None, :]
        j = np.argmin(d2, axis=1)
        idx[s], dist[s] = j, np.sqrt(np.maximum(d2[np.arange(len(j)), j], 0))
    return idx, dist


def match_product(nao, pioneer) -> tuple[np.ndarray, np.ndarray]:
    """For every Nao transition: the Pioneer transition whose observation change has the largest
    mean componentwise product with its own (the thesis's "product" metric), and that product."""
    A = nao.o2 - nao.o
    B = pioneer.o2 - pioneer.o
    idx, best = np.empty(len(A), int), np.empty(len(A))
    for s in _chunks(len(A)):
        p = A[s] @ B.T / A.shape[1]
        j = np.argmax(p, axis=1)
        idx[s], best[s] = j, p[np.arange(len(j)), j]
    return idx, best


def matched_pairs(nao, pioneer, metric: str) -> dict:
    """The (decision, command) training pairs of a metric: matches below the mean distance
    (euclid) or above the mean product (product)."""
    if metric == "euclid":
        j, score = match_euclid(nao, pioneer)
        keep = score < score.mean()
    elif metric == "product":
        j, score = match_product(nao, pioneer)
        keep = score > score.mean()
    else:
        raise ValueError(f"unknown metric {metric!r}; known: euclid, product")
    return {"decision": pioneer.a[j[keep]], "command": nao.a[keep], "episode": nao.episode[keep],
            "score": score, "kept": keep, "mean": float(score.mean()), "sd": float(score.std())}


# ---- saving ------------------------------------------------------------------------------------
def save_mapper(stem: Path, state: dict, h: int, norm: Normalization, meta: dict, outputs=API) -> Path:
    """An FFNN with `h` hidden units, or (h = 0) a linear map, decision -> the target's `outputs`."""
    from learning.policy import make_policy, save_policy
    n = len(outputs)
    family, arch = ("linear", {"n_in": 2, "n_out": n}) if h == 0 else ("ffnn", {"n_in": 2, "n_hidden": h, "n_out": n})
    pol = make_policy(family, arch, state, list(DEC), list(outputs), norm, meta)
    save_policy(pol, stem)
    return stem


def _norm(X, Y, idx, floor=1e-2) -> Normalization:
    """The training rows' normalisation (learning.data.Normalization, as every net of ours)."""
    return Normalization.fit([{"X": X[idx], "Y": Y[idx]}], std_floor=floor)


def _policy(state: dict, norm: Normalization):
    """A trained FFNN's state as the run-time policy (learning.policy), to evaluate it in raw units."""
    from learning.policy import make_policy
    n_hidden, n_in = state["hidden.weight"].shape
    n_out = state["out.weight"].shape[0]
    return make_policy("ffnn", {"n_in": n_in, "n_hidden": n_hidden, "n_out": n_out}, state,
                       [f"x{i}" for i in range(n_in)], [f"y{i}" for i in range(n_out)], norm)


# ---- model-based (5.3.1) -----------------------------------------------------------------------
def forward_models(nao, cfg: MapperConfig, progress=None) -> dict:
    """Table 5.1: FFNN (o_t, c_t) -> o_t+1 of the Nao, one per size, stacked online SGD."""
    X = np.hstack([nao.o, nao.a])
    Y = nao.o2
    tr, va, te = split_by_episode(nao.episode, cfg.split, cfg.seed)
    norm = _norm(X, Y, tr)
    res, hist = train_stacked(norm.x(X), norm.y(Y), cfg.model_sizes, {"train": tr, "val": va, "test": te},
                              epochs=cfg.model_epochs, lr=cfg.model_lr, seed=cfg.seed, progress=progress)
    # Errors in raw units, as the thesis's table (its observations were not standardised).
    scale = norm.y_std ** 2
    for s, r in res.items():
        for name in ("train", "val", "test"):
            r[f"{name}_raw"] = _raw_mse(r["state"], norm, X, Y, {"train": tr, "val": va, "test": te}[name])
    chosen = min(res, key=lambda s: res[s]["val"])
    return {"norm": norm, "results": res, "history": hist, "chosen": chosen, "scale": scale.tolist(),
            "n": {"train": len(tr), "val": len(va), "test": len(te)}}


def _raw_mse(state, norm, X, Y, idx) -> float:
    if len(idx) == 0:
        return float("nan")
    return float(((_policy(state, norm).run(X[idx]) - Y[idx]) ** 2).mean())


def rollout(state, norm, o0, c, steps: int) -> np.ndarray:
    """The forward model run on its own predictions under a held command (figure 5.2)."""
    pol = _policy(state, norm)
    o, out = np.array(o0, float), [np.array(o0, float)]
    for _ in range(steps):
        o = pol.step(np.concatenate([o, c]))
        out.append(o)
    return np.array(out)


def _fit(net, opt, loss, sets: dict, epochs: int) -> tuple[dict, dict]:
    """Full-batch training of a converter on `loss(set name)`; keeps the epoch of lowest
    validation loss. Returns ({state, epoch, train, val, test}, history per set)."""
    import torch
    best, hh = (np.inf, 0, _state_np(net)), {k: [] for k in sets}
    for ep in range(epochs + 1):
        if ep:
            opt.zero_grad()
            loss("train").backward()
            opt.step()
        with torch.no_grad():
            for k in sets:
                hh[k].append(float(loss(k)) if len(sets[k]) else np.nan)
        if hh["val"][-1] < best[0]:
            best = (hh["val"][-1], ep, _state_np(net))
    return {"state": best[2], "epoch": best[1], **{k: hh[k][best[1]] for k in sets}}, hh


def converter_through_model(pioneer, fm: dict, cfg: MapperConfig, tag: str = "model") -> dict:
    """Figure 5.1: d -> c trained through the frozen Nao model against the Pioneer's o_t+1."""
    import torch
    s = fm["chosen"]
    norm = fm["norm"]
    n_o, n_c = len(norm.y_mean), len(norm.x_mean) - len(norm.y_mean)  # (o, c) -> o'
    model = _load_state(_torch_ffnn(n_o + n_c, s, n_o, 0), fm["results"][s]["state"])
    for p in model.parameters():
        p.requires_grad_(False)
    tr, va, te = split_by_episode(pioneer.episode, cfg.split, cfg.seed)
    xm = torch.tensor(norm.x_mean, dtype=torch.float32)
    xs = torch.tensor(norm.x_std, dtype=torch.float32)
    D = pioneer.a
    dnorm = Normalization(D[tr].mean(0), np.maximum(D[tr].std(0), 1e-2), np.zeros(n_c), np.ones(n_c), 1e-2)
    T = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    sets = {"train": tr, "val": va, "test": te}
    O = {k: T(pioneer.o[v]) for k, v in sets.items()}
    O2n = {k: T(norm.y(pioneer.o2[v])) for k, v in sets.items()}
    Dn = {k: T(dnorm.x(D[v])) for k, v in sets.items()}
    out, hist = {}, {"epoch": list(range(cfg.mapper_epochs + 1))}
    for h in cfg.mapper_sizes:
        conv = _torch_ffnn(2, h, n_c, cfg.seed)
        opt = torch.optim.Adam(conv.parameters(), lr=0.01)

        def loss(k):
            c = torch.clamp(conv(Dn[k]), -1, 1)  # the API's range: the model never saw more
            x = (torch.cat([O[k], c], 1) - xm) / xs
            # x, y and size: every transition kept sees the target, so `visible` is always 1
            return ((model(x) - O2n[k])[:, :3] ** 2).mean()
        out[h], hh = _fit(conv, opt, loss, sets, cfg.mapper_epochs)
        hist.update({f"{h}/{k}": hh[k] for k in sets})
    return {"results": out, "history": hist, "dnorm": dnorm,
            "chosen": min(out, key=lambda h: out[h]["val"]), "forward_model": s}


# ---- model-free (5.3.2) ------------------------------------------------------------------------
def model_free(nao, pioneer, metric: str, cfg: MapperConfig) -> dict:
    m = matched_pairs(nao, pioneer, metric)
    X, Y = m["decision"], m["command"]
    tr, va, te = split_by_episode(m["episode"], cfg.split, cfg.seed)
    norm = _norm(X, Y, tr)
    res, hist = train_batch(norm.x(X), norm.y(Y), cfg.mapper_sizes, {"train": tr, "val": va, "test": te},
                            epochs=cfg.mapper_epochs, lr=cfg.mapper_lr, seed=cfg.seed)
    for h, r in res.items():
        for name, idx in (("train", tr), ("val", va), ("test", te)):
            r[f"{name}_raw"] = _raw_mse(r["state"], norm, X, Y, idx)
    return {"match": {k: m[k] for k in ("mean", "sd")}, "kept": int(m["kept"].sum()), "of": int(len(m["kept"])),
            "score": m["score"], "norm": norm, "results": res, "history": hist,
            "chosen": min(res, key=lambda h: res[h]["val"])}


# ---- effect matching (beyond the thesis) ---------------------------------------------------------
def change_model(tr_set, cfg: MapperConfig, hidden: int = 20) -> dict:
    """FFNN (o, a) -> o_t+1 - o_t (x, y, size) of one robot, Adam on standardised data."""
    import torch
    X = np.hstack([tr_set.o, tr_set.a])
    Y = (tr_set.o2 - tr_set.o)[:, :3]
    tr, va, te = split_by_episode(tr_set.episode, cfg.split, cfg.seed)
    norm = _norm(X, Y, tr, floor=1e-4)
    Xn, Yn = norm.x(X), norm.y(Y)
    net = _torch_ffnn(X.shape[1], hidden, 3, cfg.seed)
    opt = torch.optim.Adam(net.parameters(), lr=0.01)
    T = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    best, hist = (np.inf, 0, _state_np(net)), {"train": [], "val": [], "test": []}
    for ep in range(cfg.effect_epochs + 1):
        if ep:
            opt.zero_grad()
            ((net(T(Xn[tr])) - T(Yn[tr])) ** 2).mean().backward()
            opt.step()
        with torch.no_grad():
            for k, idx in (("train", tr), ("val", va), ("test", te)):
                hist[k].append(float(((net(T(Xn[idx])) - T(Yn[idx])) ** 2).mean()) if len(idx) else np.nan)
        if hist["val"][-1] < best[0]:
            best = (hist["val"][-1], ep, _state_np(net))
    # How much of the change the model explains on the test episodes (1 = all, 0 = the mean).
    _load_state(net, best[2])
    with torch.no_grad():
        P = net(T(Xn[te])).numpy() if len(te) else np.zeros((0, 3))
    r2 = [float(1 - np.mean((P[:, i] - Yn[te][:, i]) ** 2) / max(np.var(Yn[te][:, i]), 1e-12)) for i in range(3)] if len(te) else []
    return {"net": net, "norm": norm, "epoch": best[1], "history": hist, "r2_test": r2, "hidden": hidden}


def effect_converter(pioneer, nao, cfg: MapperConfig) -> dict:
    """d -> c such that the Nao's predicted change under c is the Pioneer's under d, over the
    Pioneer's visited states and decisions (its exploration's), weighted by the Pioneer's spread."""
    import torch
    pioneer, nao = pioneer.horizon(cfg.effect_horizon), nao.horizon(cfg.effect_horizon)
    P, N = change_model(pioneer, cfg), change_model(nao, cfg)
    for m in (P, N):
        for p in m["net"].parameters():
            p.requires_grad_(False)
    tr, va, te = split_by_episode(pioneer.episode, cfg.split, cfg.seed)
    T = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    D = pioneer.a
    n_c = nao.a.shape[1]
    dnorm = Normalization(D[tr].mean(0), np.maximum(D[tr].std(0), 1e-2), np.zeros(n_c), np.ones(n_c), 1e-2)
    Pn, Nn = P["norm"], N["norm"]
    w = T(1.0 / Pn.y_std)  # each component of the change in units of its spread on the Pioneer

    def pioneer_change(o, d):
        return P["net"](T(Pn.x(np.hstack([o, d])))) * T(Pn.y_std) + T(Pn.y_mean)

    # An action's effect is the change it adds to what happens without it: standing, the Nao's
    # adapted view still drifts as its head follows the target (thesis 5.4.1, first factor).
    def pioneer_effect(o, d):
        return pioneer_change(o, d) - pioneer_change(o, np.zeros_like(d))

    sets = {"train": tr, "val": va, "test": te}
    target = {k: pioneer_effect(pioneer.o[v], D[v]) for k, v in sets.items()}
    O = {k: T(pioneer.o[v]) for k, v in sets.items()}
    Dn = {k: T(dnorm.x(D[v])) for k, v in sets.items()}
    nxm, nxs = T(Nn.x_mean), T(Nn.x_std)
    out, hist = {}, {}
    for h in cfg.mapper_sizes:
        conv = _torch_ffnn(2, h, n_c, cfg.seed)
        opt = torch.optim.Adam(conv.parameters(), lr=0.01)

        def nao_change(o, c):
            return N["net"]((torch.cat([o, c], 1) - nxm) / nxs) * T(Nn.y_std) + T(Nn.y_mean)

        def loss(k):
            c = torch.clamp(conv(Dn[k]), -1, 1)
            pred = nao_change(O[k], c) - nao_change(O[k], torch.zeros_like(c))
            # Many commands give nearly the same change (strafe and turn both move the target
            # sideways): of those, the least effort. So no change wanted is no command, and
            # the robot stands still when the controller stops it.
            return (((pred - target[k]) * w) ** 2).mean() + cfg.effort * (c ** 2).mean()
        out[h], hh = _fit(conv, opt, loss, sets, cfg.effect_epochs * 3)
        hist.update({f"{h}/{k}": hh[k] for k in sets})
    return {"results": out, "history": hist, "dnorm": dnorm, "chosen": min(out, key=lambda h: out[h]["val"]),
            "change_models": {"pioneer": {k: P[k] for k in ("epoch", "r2_test", "hidden")},
                              "nao": {k: N[k] for k in ("epoch", "r2_test", "hidden")}}}


def linear_effects(tr, h: int) -> dict:
    """Least squares of the change over `h` ticks of a held action on (action, observation, 1):
    B (3 x n_a) is what the action adds to the change (x, y, size) whatever the state; the
    observation terms take the drift that happens without any action (the Nao's head)."""
    w = tr.horizon(h)
    d = (w.o2 - w.o)[:, :3]
    X = np.hstack([w.a, w.o[:, :3], np.ones((len(w), 1))])
    coef, *_ = np.linalg.lstsq(X, d, rcond=None)
    pred = X @ coef
    r2 = [float(1 - np.mean((pred[:, i] - d[:, i]) ** 2) / max(np.var(d[:, i]), 1e-12)) for i in range(3)]
    return {"B": coef[:w.a.shape[1]].T, "n": len(w), "r2": r2, "spread": d.std(0), "windows": w}


IDENTITY_DNORM = Normalization(np.zeros(2), np.ones(2), np.zeros(3), np.ones(3), 1e-2)
"""the linear mappers' normalisation: none (decision and command in their own units)"""


def identity_dnorm(n_c: int) -> Normalization:
    """IDENTITY_DNORM for a command of `n_c` fields."""
    return Normalization(np.zeros(2), np.ones(2), np.zeros(n_c), np.ones(n_c), 1e-2)


def _effect_pair(pioneer, nao, cfg: MapperConfig) -> tuple:
    """The Pioneer's split by episode (train, validation, test) and both robots' linear effect
    models, each fitted on its own training episodes only."""
    tr_p, va_p, te_p = split_by_episode(pioneer.episode, cfg.split, cfg.seed)
    tr_n, _, _ = split_by_episode(nao.episode, cfg.split, cfg.seed)
    return ((tr_p, va_p, te_p), linear_effects(pioneer.take(tr_p), cfg.effect_horizon),
            linear_effects(nao.take(tr_n), cfg.effect_horizon))


def _change_models(P: dict, N: dict, **extra) -> dict:
    """What the report shows of both robots' linear effect models."""
    return {name: {"r2_train": M["r2"], "windows": M["n"], "B": M["B"].tolist(),
                   **{k: v[i].tolist() for k, v in extra.items()}}
            for i, (name, M) in enumerate((("pioneer", P), ("nao", N)))}


def linear_effect(pioneer, nao, cfg: MapperConfig) -> dict:
    """Linear effect matching (ours): c = A d with A the least-effort solution of
    B_nao A = B_pioneer (weighted, see below), from each robot's linear effect
    model (`linear_effects`, fitted on the training episodes only). Zero decision, zero
    command; a decision component drives the Nao's actuators in proportion to how much each
    reproduces its effect."""
    (tr_p, va_p, te_p), P, N = _effect_pair(pioneer, nao, cfg)
    # Each component in units of its spread on the Pioneer, and weighted by how much of its
    # change the Nao's own actions explain (R^2): where the Nao's view moves for other reasons
    # (y: its head pitches to follow the target), an effect there cannot be matched by acting.
    Wt = np.diag(np.sqrt(np.clip(N["r2"], 0.0, 1.0)) / np.maximum(P["spread"], 1e-6))
    BN, BP = Wt @ N["B"], Wt @ P["B"]
    G = BN.T @ BN
    lam = cfg.effort * np.trace(G) / len(G)
    A = np.linalg.solve(G + lam * np.eye(len(G)), BN.T @ BP)  # (3 x 2)

    def err(idx):  # the Nao's linear effect under A d against the Pioneer's observed change
        if len(idx) == 0:
            return float("nan")
        w = pioneer.take(idx).horizon(cfg.effect_horizon)
        obs = (w.o2 - w.o)[:, :3]
        pred = (N["B"] @ np.clip(A @ w.a.T, -1, 1)).T
        return float(np.mean(((pred - obs) @ Wt) ** 2))
    res = {"state": {"out.weight": A, "out.bias": np.zeros(len(A))}, "epoch": 0,
           "train": err(tr_p), "val": err(va_p), "test": err(te_p)}
    return {"results": {0: res}, "history": {}, "chosen": 0, "dnorm": identity_dnorm(len(A)),
            "change_models": _change_models(P, N), "A": A.tolist()}


REACH_SETS = {2: (0, 2), 3: (0, 1, 2)}
"""reach matching: the observation components matched, keyed by how many (x, size | x, y, size)"""
COMPONENTS = ("x", "y", "size")


def reach(B: np.ndarray) -> np.ndarray:
    """A robot's reach on each component of the change: the largest change one unit of any one
    of its actions makes there over the effect horizon (rows of B: x, y, size)."""
    return np.maximum(np.abs(B).max(1), 1e-9)


def reach_effect(pioneer, nao, cfg: MapperConfig) -> dict:
    """Reach matching (ours): each robot's linear effects (`linear_effects`) in units of its own
    reach, and c = A d the least-effort solution of B_nao A = B_pioneer on the matched components.

    `linear` asks the Nao for the Pioneer's change in the Pioneer's units: the Nao's walk
    cannot make it, so the least-squares answer spends its commands on the components it can
    move (strafe for y). Here a decision asks the Nao for the same share of what it can do:
    the Pioneer's full forward (all of its size reach) becomes as much of the Nao's size reach,
    whatever the two speeds. Which components are matched is a candidate (REACH_SETS), chosen
    in closed loop on the validation starts (experiments/ch5/migrate.py), like a size; the errors
    here are on all three components, in each robot's reach units, so they compare."""
    (tr_p, va_p, te_p), P, N = _effect_pair(pioneer, nao, cfg)
    RP, RN = reach(P["B"]), reach(N["B"])
    BP, BN = P["B"] / RP[:, None], N["B"] / RN[:, None]

    # Each split's windows once (the Pioneer's decisions and its observed change, reach units),
    # for every component set below.
    splits = {}
    for name, idx in (("train", tr_p), ("val", va_p), ("test", te_p)):
        if len(idx):
            w = pioneer.take(idx).horizon(cfg.effect_horizon)
            splits[name] = (w.a.T, (w.o2 - w.o)[:, :3] / RP)

    def err(A, split):  # the Nao's change under A d against the Pioneer's observed one, reach units
        if split not in splits:
            return float("nan")
        a, obs = splits[split]
        return float(np.mean(((BN @ np.clip(A @ a, -1, 1)).T - obs) ** 2))
    out = {}
    for k, comps in REACH_SETS.items():
        bn, bp = BN[list(comps)], BP[list(comps)]
        G = bn.T @ bn
        A = np.linalg.solve(G + cfg.effort * np.trace(G) / len(G) * np.eye(len(G)), bn.T @ bp)  # (3 x 2)
        out[k] = {"state": {"out.weight": A, "out.bias": np.zeros(len(A))}, "epoch": 0, "A": A.tolist(),
                  "components": [COMPONENTS[i] for i in comps],
                  **{s: err(A, s) for s in ("train", "val", "test")}}
    return {"results": out, "history": {}, "chosen": min(out, key=lambda k: out[k]["val"]), "linear_map": True,
            "dnorm": identity_dnorm(len(BN.T)), "change_models": _change_models(P, N, reach=(RP, RN))}


def describe(stem: str | Path) -> dict:
    """What a saved mapper does on a grid of decisions: its mean API command per decision."""
    from learning.policy import load_policy
    pol = load_policy(stem)
    grid = {"forward": [(f, 0.0) for f in (0.0, 0.25, 0.5, 1.0)], "turn": [(0.3, t) for t in (-1.0, -0.5, 0.5, 1.0)]}
    return {k: [[*d, *np.clip(pol.step(np.array(d)), -1, 1).round(3).tolist()] for d in v] for k, v in grid.items()}


def config_dict(cfg: MapperConfig) -> dict:
    return asdict(cfg)


# ---- all of chapter 5's mappers from one pair of explorations -----------------------------------
METHODS = ("model", "euclid", "product", "effect", "linear", "reach")


def train_all(pioneer, nao, cfg: MapperConfig, models_dir: Path, sources: dict, progress: bool = True,
              outputs=API, target: str = "nao") -> dict:
    """Train every mapper of the chapter from the source's (`pioneer`) and the target's (`nao`)
    transitions; save each size as <models_dir>/mapper-<method>-<h>, its outputs named `outputs`
    (the target's command fields); returns the results (errors, chosen sizes, what each was
    selected on) without the weights."""
    import sys

    from tqdm import tqdm
    models_dir = Path(models_dir)
    if nao.a.shape[1] != len(outputs):
        raise ValueError(f"the {target}'s transitions have {nao.a.shape[1]} action fields, its commands "
                         f"{len(outputs)} ({', '.join(outputs)})")
    out = {"config": config_dict(cfg), "data": {"pioneer": len(pioneer), "nao": len(nao), "sources": sources}}
    bar = tqdm(total=cfg.model_epochs + 1 + 4, desc="mappers", unit="step", file=sys.stderr, leave=False,
               disable=not progress, dynamic_ncols=True)
    fm = forward_models(nao, cfg, progress=bar.update)
    out["forward_model"] = {"sizes": {str(s): {k: r[k] for k in ("train_raw", "val_raw", "test_raw", "epoch")}
                                      for s, r in fm["results"].items()},
                            "chosen": fm["chosen"], "n": fm["n"], "history": fm["history"]}
    # Figure 5.2: the chosen model's predicted target size under forward / backward commands.
    o0 = np.array([0.0, -0.2, 0.1, 1.0])
    ahead = np.eye(len(outputs))[list(outputs).index("forward") if "forward" in outputs else 0]
    out["figure_5_2"] = {str(s): {"forward": rollout(r["state"], fm["norm"], o0, ahead, 40)[:, 2].tolist(),
                                  "backward": rollout(r["state"], fm["norm"], o0, 0.0 - ahead, 40)[:, 2].tolist()}
                         for s, r in fm["results"].items()}
    runs = {"model": converter_through_model(pioneer, fm, cfg)}
    bar.update(1)
    for metric in ("euclid", "product"):
        runs[metric] = model_free(nao, pioneer, metric, cfg)
        bar.update(1)
    runs["effect"] = effect_converter(pioneer, nao, cfg)
    runs["linear"] = linear_effect(pioneer, nao, cfg)
    runs["reach"] = reach_effect(pioneer, nao, cfg)
    bar.update(1)
    bar.close()
    for method, r in runs.items():
        entry = {"sizes": {}, "chosen": r["chosen"]}
        for h, res in r["results"].items():
            stem = models_dir / f"mapper-{method}-{h}"
            norm = r.get("norm") or r["dnorm"]
            hidden = 0 if r.get("linear_map") else h
            meta = {"mapper": {"method": method, "hidden": hidden, "target": target, "thesis": {"model": "5.3.1", "euclid": "5.3.2 (a)",
                                                                               "product": "5.3.2 (b)"}.get(method, "beyond"),
                               "epoch_selected_on": "validation episodes of the exploration (15 %)",
                               "errors": {k: res.get(k) for k in ("train", "val", "test", "train_raw", "val_raw", "test_raw")},
                               "exploration": sources, "config": config_dict(cfg)}}
            if "components" in res:
                meta["mapper"]["components_matched"] = res["components"]
            save_mapper(stem, res["state"], hidden, norm, meta, outputs)
            entry["sizes"][str(h)] = {"model": str(stem), "epoch": res["epoch"],
                                      **{k: res.get(k) for k in ("train", "val", "test", "train_raw", "val_raw", "test_raw",
                                                                 "components", "A")
                                         if res.get(k) is not None},
                                      "behaviour": describe(stem)}
        for k in ("kept", "of", "match"):
            if k in r:
                entry[k] = r[k]
        if "score" in r:
            entry["score_sorted"] = np.sort(r["score"]).tolist()
        if "change_models" in r:  # named "pioneer" and "nao" where they are made: here by the bodies
            entry["change_models"] = {(target if k == "nao" else k): v for k, v in r["change_models"].items()}
        if "forward_model" in r:
            entry["forward_model"] = r["forward_model"]
        entry["history"] = r["history"]
        out[method] = entry
    return out
