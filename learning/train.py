"""Training the net families on demonstrations, with the thesis's settings (3.3.2).

Two modes:

``thesis`` (default)
    SGD, learning rate 0.05, momentum 0.8, 100 epochs (FFNN/RNN; the thesis used 500 for the
    avoid behaviour) or 1000 annealing epochs for the ESN (temperature 0.9, decay 0.99). The
    weights kept are those of the epoch with the lowest *test* error ("network instances in an
    epoch with the lowest testing errors were saved"). Note what that means: the test set
    chooses the model, so the reported test error is optimistically biased.

``modern``
    Adam and early stopping on a validation split carved out of the training demonstrations
    (by demonstration, seeded); the validation error chooses the epoch, the test set is only
    reported.

Update granularity. pybrain's BackpropTrainer, which the thesis used, is online: one weight
update per sample, in shuffled order, with the per-sample error 0.5 * sum over outputs of
(target - output)^2. Thesis mode does the same (``batch_size`` None -> 1), with the same loss
scale, so lr 0.05 / momentum 0.8 mean the same step sizes as there. Online updates through
torch autograd cost ~0.2 ms each (2.5 min for the thesis's 6891 samples x 100 epochs), so for
FFNN/mFFNN they run in a compiled loop with the same arithmetic (:class:`_OnlineSGD`, about a second for
the same run). Modern mode defaults to mini-batches of 32, the usual companion of Adam.

RNN: back-propagation through time over each demonstration, the hidden state reset to zero at
its start. pybrain makes one update per whole sequence with the gradient summed over its time
steps; at lr 0.05 / momentum 0.8 that step is ~T times an online step, and on 180-step
sequences it diverged within 3 epochs. Here a demonstration is cut into windows of
``bptt_len`` steps: the state is carried from window to window (the net still runs through the
whole sequence in order), the gradient is truncated at window boundaries, and there is one update
per window with the error averaged over its steps. Memory reaching further back than
``bptt_len`` steps is not learned; the thesis's controllers need a few steps at most (2.3.2).

All errors reported (history, ``train_mse``/``test_mse``) are MSE in raw output units, averaged
over samples and outputs; the nets themselves learn normalised targets. For the ESN the first
``washout`` samples of every demonstration are excluded, as in its readout fit.

Randomness: torch initialisation under ``torch.manual_seed(seed)`` inside a forked RNG (the
caller's global torch RNG is left as it was), shuffling and everything ESN from
``numpy.random.default_rng(seed)``. Same seed, same data -> identical weights.
"""
from __future__ import annotations

import copy
import dataclasses
from typing import Any, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from learning import esn as esn_mod
from learning.data import Demo, Normalization, check_demos, split_demos
from learning.nets import MODULES, ElmanRNN, MultiFFNN
from learning.policy import Policy, make_policy

DEFAULT_EPOCHS = {"ffnn": 100, "mffnn": 100, "rnn": 100, "esn": 1000}
DEFAULT_SIZE = {"ffnn": 10, "mffnn": 10, "rnn": 10, "esn": 100}


@dataclasses.dataclass
class TrainConfig:
    family: str = "ffnn"
    """ffnn | mffnn (one FFNN per output) | rnn (Elman) | esn"""
    hidden: int | None = None
    """hidden units (per sub-net for mffnn) or reservoir size for esn; None: 10, esn 100"""
    epochs: int | None = None
    """None: the thesis's 100 (ffnn, mffnn, rnn) or 1000 (esn)"""
    seed: int = 0
    mode: str = "thesis"
    """thesis: SGD, keep the lowest-test-error epoch; modern: Adam + early stopping on validation"""
    lr: float = 0.05
    momentum: float = 0.8
    lr_decay: float = 1.0
    """thesis mode: the learning rate is multiplied by this after every epoch (pybrain's
    lrdecay; chapter 4's adapters use 0.99)"""
    batch_size: int | None = None
    """samples per update for ffnn/mffnn; None: 1 (online, as pybrain) in thesis mode, 32 in
    modern mode"""
    bptt_len: int = 20
    """rnn: time steps per truncated-BPTT window (one update per window)"""
    adam_lr: float = 1e-3
    patience: int = 20
    """modern: stop after this many epochs without a lower validation error"""
    val_demos: int | None = None
    """modern: demonstrations held out for validation; None: 20% of the training ones (>= 1)"""
    val_ids: tuple | None = None
    """modern: the ids of the training demonstrations to hold out for validation (instead of
    val_demos drawn at random; e.g. so many of each of two sources)"""
    std_floor: float = 1e-2
    """lower bound on the normalisation std, raw units"""
    progress: bool = True
    """show a tqdm bar over epochs"""
    engine: str = "auto"
    """auto: online SGD of ffnn/mffnn (thesis mode, batch_size 1) runs in numpy, the rest in
    torch; torch: always torch autograd (~12x slower online; for checking the numpy loop)"""
    # ESN (thesis 2.3.3)
    spectral_radius: float = 0.9
    density: float = 0.1
    input_scale: float = 1.0
    washout: int = 10
    temperature: float = 0.9
    decay: float = 0.99
    p_accept: float = 0.1
    esn_patience: int | None = None
    """stop annealing after this many epochs without a lower training error; None: all epochs"""
    keep_sparsity: bool = False
    """perturb only the initially non-zero recurrent weights (not the thesis)"""

    def resolved(self) -> "TrainConfig":
        if self.family not in DEFAULT_EPOCHS:
            raise ValueError(f"unknown family {self.family!r}; known: {sorted(DEFAULT_EPOCHS)}")
        if self.mode not in ("thesis", "modern"):
            raise ValueError(f"mode {self.mode!r} is neither 'thesis' nor 'modern'")
        if self.engine not in ("auto", "torch"):
            raise ValueError(f"engine {self.engine!r} is neither 'auto' nor 'torch'")
        return dataclasses.replace(
            self, hidden=self.hidden or DEFAULT_SIZE[self.family],
            batch_size=self.batch_size or (1 if self.mode == "thesis" else 32),
            epochs=DEFAULT_EPOCHS[self.family] if self.epochs is None else self.epochs)


@dataclasses.dataclass
class TrainResult:
    policy: Policy
    history: dict[str, list]
    """epoch (0 = before training), train, test (empty without test demos), val (modern)"""
    best_epoch: int
    selected_on: str
    """which error chose best_epoch: test, val or train (no test demos in thesis mode)"""


def _json_id(i: Any) -> Any:
    return i if isinstance(i, (int, str)) else str(i)


def train_policy(train: Sequence[Demo], test: Sequence[Demo], *, input_fields: Sequence[str],
                 output_fields: Sequence[str], config: TrainConfig | None = None,
                 recordings: Sequence[str] | None = None) -> TrainResult:
    """Train one net on the ``train`` demonstrations and return it as a Policy.

    ``test`` may be empty (no test curve; thesis mode then selects on the training error).
    ``recordings`` (paths or ids of the recordings the demonstrations came from) only goes into
    the policy's metadata.
    """
    cfg = (config or TrainConfig()).resolved()
    both = {d["demo"] for d in train} & {d["demo"] for d in test}
    if both:
        raise ValueError(f"demonstrations {sorted(map(str, both))} are in both the training and "
                         "the test set")
    n_in, n_out = check_demos(list(train) + list(test))
    if (len(input_fields), len(output_fields)) != (n_in, n_out):
        raise ValueError(f"the demonstrations have {n_in} inputs / {n_out} outputs but "
                         f"{len(input_fields)} input fields {list(input_fields)} / "
                         f"{len(output_fields)} output fields {list(output_fields)}")
    val: list[Demo] = []
    train = list(train)
    if cfg.mode == "modern":
        n_val = cfg.val_demos or max(1, round(0.2 * len(train)))
        if len(train) <= n_val:
            raise ValueError(f"modern mode needs more than {n_val} training demonstrations to "
                             f"hold out {n_val} for validation; got {len(train)}")
        if cfg.val_ids is not None:
            train, val = split_demos(train, test_ids=cfg.val_ids)
        else:
            train, val = split_demos(train, n_test=n_val, seed=cfg.seed)
    norm = Normalization.fit(train, cfg.std_floor)
    sets = {"train": norm.normalized(train), "test": norm.normalized(test),
            "val": norm.normalized(val)}
    select = "val" if cfg.mode == "modern" else ("test" if test else "train")
    rng = np.random.default_rng(cfg.seed)
    y_var_w = norm.y_std ** 2

    def raw_mse(pred: Sequence[np.ndarray], target: Sequence[np.ndarray]) -> float:
        err = np.concatenate([np.asarray(p) - t for p, t in zip(pred, target)])
        return float(np.mean(err ** 2 * y_var_w)) if len(err) else float("nan")

    if cfg.family == "esn":
        state, arch, history, best = _train_esn(cfg, n_in, n_out, sets, select, raw_mse, rng)
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            state, arch, history, best = _train_torch(cfg, n_in, n_out, sets, select, raw_mse,
                                                      rng)
    meta = {
        "training": {**dataclasses.asdict(cfg), "selected_on": select, "best_epoch": best,
                     "epochs_run": history["epoch"][-1]},
        "seed": cfg.seed,
        "demos": {k: [_json_id(d["demo"]) for d in v]
                  for k, v in (("train", train), ("test", test), ("val", val))},
        "recordings": list(recordings) if recordings is not None else None,
        "train_mse": history["train"][best],
        "test_mse": history["test"][best] if test else None,
        "history": history,
    }
    if val:
        meta["val_mse"] = history["val"][best]
    policy = make_policy(cfg.family, arch, state, input_fields, output_fields, norm, meta)
    return TrainResult(policy, history, best, select)


def _new_history() -> dict[str, list]:
    return {"epoch": [], "train": [], "test": [], "val": []}


def _record(history: dict[str, list], epoch: int, errors: dict[str, float]) -> None:
    history["epoch"].append(epoch)
    for k, v in errors.items():
        history[k].append(v)


def _bar(cfg: TrainConfig):
    return tqdm(total=cfg.epochs, desc=f"{cfg.family}-{cfg.hidden}", disable=not cfg.progress,
                leave=False, unit="epoch")


def _train_torch(cfg, n_in, n_out, sets, select, raw_mse, rng):
    net = MODULES[cfg.family](n_in, cfg.hidden, n_out)
    online = (cfg.engine == "auto" and cfg.mode == "thesis" and cfg.batch_size == 1
              and cfg.family in ("ffnn", "mffnn"))
    if online:
        sgd = _OnlineSGD(net, cfg.lr, cfg.momentum)
    elif cfg.mode == "modern":
        opt = torch.optim.Adam(net.parameters(), lr=cfg.adam_lr)
    else:
        opt = torch.optim.SGD(net.parameters(), lr=cfg.lr, momentum=cfg.momentum)
    tensors = {k: [(torch.as_tensor(d["X"], dtype=torch.float32),
                    torch.as_tensor(d["Y"], dtype=torch.float32)) for d in v]
               for k, v in sets.items()}

    def evaluate() -> dict[str, float]:
        out = {}
        with torch.no_grad():
            for k, seqs in tensors.items():
                if not seqs:
                    continue
                if isinstance(net, ElmanRNN):
                    pred = [net(x[None])[0][0].numpy() for x, _ in seqs]
                else:
                    pred = [net(x).numpy() for x, _ in seqs]
                out[k] = raw_mse(pred, [y.numpy() for _, y in seqs])
        return out

    history = _new_history()
    _record(history, 0, evaluate())
    best, best_err = 0, history[select][0]
    best_state = copy.deepcopy(net.state_dict())
    X_all = torch.cat([x for x, _ in tensors["train"]])
    Y_all = torch.cat([y for _, y in tensors["train"]])
    with _bar(cfg) as bar:
        for epoch in range(1, cfg.epochs + 1):
            if online:
                sgd.epoch(X_all.numpy(), Y_all.numpy(), rng.permutation(len(X_all)))
                sgd.write_back(net)
            elif isinstance(net, ElmanRNN):
                _rnn_epoch(net, opt, tensors["train"], cfg.bptt_len, rng)
            else:
                _ffnn_epoch(net, opt, X_all, Y_all, cfg.batch_size, rng)
            if cfg.lr_decay != 1.0 and cfg.mode == "thesis":
                if online:
                    sgd.lr = np.float32(sgd.lr * cfg.lr_decay)
                else:
                    for g in opt.param_groups:
                        g["lr"] *= cfg.lr_decay
            errs = evaluate()
            if not all(np.isfinite(list(errs.values()))):
                raise FloatingPointError(f"{cfg.family}-{cfg.hidden} diverged at epoch {epoch} "
                                         f"(errors {errs}); lower lr or bptt_len")
            _record(history, epoch, errs)
            if errs[select] < best_err:
                best, best_err = epoch, errs[select]
                best_state = copy.deepcopy(net.state_dict())
            bar.set_postfix({k: f"{v:.4g}" for k, v in errs.items()}, refresh=False)
            bar.update()
            if cfg.mode == "modern" and epoch - best >= cfg.patience:
                break
    state = {k: v.detach().numpy().copy() for k, v in best_state.items()}
    return state, {"n_in": n_in, "n_hidden": cfg.hidden, "n_out": n_out}, history, best


class _OnlineSGD:
    """Per-sample SGD with momentum for FFNN/mFFNN, in numpy.

    The same arithmetic as ``torch.optim.SGD(lr, momentum)`` on :func:`_loss` with batches of
    one (v = momentum * v + grad; w -= lr * v), in float32 like the torch path. Compiled
    (learning/fastsgd.py, numba) an update takes about a microsecond, against ~17 us in the numpy
    loop kept below as the reference and ~210 us through autograd: the adapters' 1,000 epochs of
    9,139 samples take seconds, not minutes. Tests hold the compiled kernel to the numpy loop and
    both to torch.

    An mFFNN is trained as one FFNN with its hidden layers side by side and a block-diagonal
    output matrix whose off-block gradient is masked to zero, which is exactly the sub-nets
    trained independently.
    """

    def __init__(self, net, lr: float, momentum: float, compiled: bool = True):
        self.compiled = compiled
        sd = {k: v.detach().numpy().copy() for k, v in net.state_dict().items()}
        if isinstance(net, MultiFFNN):
            k_out, h = len(net.nets), net.nets[0].hidden.out_features
            self.W1 = np.vstack([sd[f"nets.{k}.hidden.weight"] for k in range(k_out)])
            self.b1 = np.concatenate([sd[f"nets.{k}.hidden.bias"] for k in range(k_out)])
            self.mask = np.zeros((k_out, k_out * h), np.float32)
            for k in range(k_out):
                self.mask[k, k * h:(k + 1) * h] = 1
            self.W2 = np.zeros_like(self.mask)
            for k in range(k_out):
                self.W2[k, k * h:(k + 1) * h] = sd[f"nets.{k}.out.weight"][0]
            self.b2 = np.concatenate([sd[f"nets.{k}.out.bias"] for k in range(k_out)])
        else:
            self.W1, self.b1 = sd["hidden.weight"], sd["hidden.bias"]
            self.W2, self.b2 = sd["out.weight"], sd["out.bias"]
            self.mask = None
        self.params = [self.W1, self.b1, self.W2, self.b2]
        self.velocity = [np.zeros_like(p) for p in self.params]
        self.lr, self.momentum = np.float32(lr), np.float32(momentum)

    def epoch(self, X: np.ndarray, Y: np.ndarray, order: np.ndarray) -> None:
        """One epoch; compiled (learning/fastsgd.py, ~1 us an update) unless `compiled` is off,
        then the numpy loop below (the reference a test holds the compiled one to)."""
        if self.compiled:
            from learning.fastsgd import online_epoch_momentum
            H = self.W1.shape[0]
            n_out = self.W2.shape[0]
            if self.mask is None:
                lo, hi = np.zeros(n_out, np.int64), np.full(n_out, H, np.int64)
            else:
                lo = np.argmax(self.mask > 0, axis=1).astype(np.int64)
                hi = lo + (self.mask > 0).sum(1).astype(np.int64)
            online_epoch_momentum(*self.params, *self.velocity, lo, hi,
                                  np.ascontiguousarray(X, np.float32), np.ascontiguousarray(Y, np.float32),
                                  np.asarray(order, np.int64), np.float32(self.lr), np.float32(self.momentum))
            return
        W1, b1, W2, b2 = self.params
        lr, mu, mask = self.lr, self.momentum, self.mask
        for i in order:
            x = X[i]
            h = np.tanh(W1 @ x + b1)
            e = W2 @ h + b2 - Y[i]
            dh = (W2.T @ e) * (1 - h * h)
            gW2 = np.outer(e, h)
            if mask is not None:
                gW2 *= mask
            for p, v, g in zip(self.params, self.velocity, (np.outer(dh, x), dh, gW2, e)):
                v *= mu
                v += g
                p -= lr * v

    def write_back(self, net) -> None:
        """Copy the weights into the torch module (evaluation and the saved state use it)."""
        with torch.no_grad():
            if isinstance(net, MultiFFNN):
                h = net.nets[0].hidden.out_features
                for k, sub in enumerate(net.nets):
                    sub.hidden.weight.copy_(torch.from_numpy(self.W1[k * h:(k + 1) * h]))
                    sub.hidden.bias.copy_(torch.from_numpy(self.b1[k * h:(k + 1) * h]))
                    sub.out.weight.copy_(torch.from_numpy(self.W2[k:k + 1, k * h:(k + 1) * h]))
                    sub.out.bias.copy_(torch.from_numpy(self.b2[k:k + 1]))
            else:
                net.hidden.weight.copy_(torch.from_numpy(self.W1))
                net.hidden.bias.copy_(torch.from_numpy(self.b1))
                net.out.weight.copy_(torch.from_numpy(self.W2))
                net.out.bias.copy_(torch.from_numpy(self.b2))


def _loss(pred: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    # pybrain's per-sample error 0.5 * sum over outputs, averaged over the samples of an update.
    return 0.5 * ((pred - y) ** 2).sum(-1).mean()


def _ffnn_epoch(net, opt, X, Y, batch_size, rng) -> None:
    perm = torch.from_numpy(rng.permutation(len(X)))
    Xp, Yp = X[perm], Y[perm]
    for s in range(0, len(X), batch_size):
        opt.zero_grad(set_to_none=True)
        _loss(net(Xp[s:s + batch_size]), Yp[s:s + batch_size]).backward()
        opt.step()


def _rnn_epoch(net, opt, seqs, bptt_len, rng) -> None:
    for i in rng.permutation(len(seqs)):
        x, y = seqs[i]
        h = None
        for s in range(0, len(x), bptt_len):
            opt.zero_grad(set_to_none=True)
            pred, h = net(x[None, s:s + bptt_len], h)
            _loss(pred[0], y[s:s + bptt_len]).backward()
            opt.step()
            h = h.detach()


def _train_esn(cfg, n_in, n_out, sets, select, raw_mse, rng):
    shape = esn_mod.ESNShape(n_in, cfg.hidden, n_out, cfg.washout)
    params = esn_mod.init_params(shape, rng, spectral_radius=cfg.spectral_radius,
                                 density=cfg.density, input_scale=cfg.input_scale)
    xy = {k: ([d["X"] for d in v], [d["Y"] for d in v]) for k, v in sets.items() if v}
    select_set = None if select == "train" else xy[select]
    # Sets that do not drive the search (the test set in modern mode) are only for the curves.
    report = [k for k in ("test", "val") if k in xy and k != select]
    history = _new_history()
    last: dict[str, float] = {}
    bar = _bar(cfg)

    def on_epoch(t, current, changed, e_train, e_sel):
        errs = {"train": e_train}
        if e_sel is not None:
            errs[select] = e_sel
        for k in report:
            if changed or k not in last:
                pred = esn_mod.predict(current, xy[k][0], cfg.washout)
                last[k] = raw_mse(pred, [y[cfg.washout:] for y in xy[k][1]])
            errs[k] = last[k]
        _record(history, t, errs)
        if t:
            bar.update()
        bar.set_postfix({k: f"{v:.4g}" for k, v in errs.items()}, refresh=False)

    with bar:
        res = esn_mod.anneal(params, shape, xy["train"], raw_mse, rng, epochs=cfg.epochs,
                             temperature=cfg.temperature, decay=cfg.decay,
                             p_accept=cfg.p_accept, select=select_set,
                             patience=cfg.esn_patience, keep_sparsity=cfg.keep_sparsity,
                             on_epoch=on_epoch)
    arch = {"n_in": n_in, "n_res": cfg.hidden, "n_out": n_out, "washout": cfg.washout}
    return res.params, arch, history, res.best_epoch
