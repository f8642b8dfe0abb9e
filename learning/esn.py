"""Echo state networks and the annealing search of thesis 2.3.3, in numpy (as in the thesis).

Reservoir (eq. 2.11, without the output feedback W^back)::

    r(t) = tanh(w_in @ [1, u(t)] + w @ r(t-1)),   r(-1) = 0 at the start of every demonstration
    y(t) = w_out @ [r(t), u(t), 1]                  (eq. 2.12, linear f_out)

Deviations from the equations, on purpose:

* no W^back / outputs(t-1): feeding the net's own output back needs teacher forcing during
  training and makes the controller's errors recirculate at run time; the brief asks for a
  readout on [reservoir state, input, bias] only.
* a constant 1 is fed to the reservoir (column 0 of ``w_in``). Eq. 2.11 has no bias, which makes
  the reservoir an odd function of its input; controller outputs such as "forward speed from
  target size" are not odd. The bias weights are input weights, so annealing perturbs them too.

The readout is the least-squares solution ``w_out = (M^+ T)^T`` (eq. 2.13) over the states of all
training demonstrations after the washout, computed with ``np.linalg.lstsq`` (the same
minimum-norm solution as the pseudo-inverse, without forming it).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

Params = dict[str, np.ndarray]


@dataclasses.dataclass(frozen=True)
class ESNShape:
    n_in: int
    n_res: int
    n_out: int
    washout: int


def init_params(shape: ESNShape, rng: np.random.Generator, *, spectral_radius: float = 0.9,
                density: float = 0.1, input_scale: float = 1.0) -> Params:
    """Random input weights, sparse recurrent weights scaled to ``spectral_radius`` (< 1 for the
    echo state property: the influence of the initial state dies out), zero readout."""
    if not 0 < spectral_radius < 1:
        raise ValueError(f"spectral_radius={spectral_radius} must be in (0, 1)")
    if not 0 < density <= 1:
        raise ValueError(f"density={density} must be in (0, 1]")
    n_in, n_res = shape.n_in, shape.n_res
    w_in = rng.uniform(-input_scale, input_scale, (n_res, n_in + 1))
    w = rng.uniform(-1.0, 1.0, (n_res, n_res)) * (rng.random((n_res, n_res)) < density)
    radius = np.max(np.abs(np.linalg.eigvals(w))) if w.any() else 0.0
    if radius > 0:
        w *= spectral_radius / radius
    return {"w_in": w_in, "w": w, "w_out": np.zeros((shape.n_out, n_res + n_in + 1))}


def reservoir_states(params: Params, inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Reservoir states (T_i, n_res) for each input sequence, each started from zero.

    The sequences are run side by side (zero-padded to the longest), so a whole training set
    costs one small matrix product per time step instead of one per sample.
    """
    w_in, w = params["w_in"], params["w"]
    lengths = [len(u) for u in inputs]
    n_res, t_max = w.shape[0], max(lengths)
    U = np.zeros((len(inputs), t_max, w_in.shape[1] - 1))
    for i, u in enumerate(inputs):
        U[i, :len(u)] = u
    drive = U @ w_in[:, 1:].T + w_in[:, 0]
    R = np.empty((len(inputs), t_max, n_res))
    r = np.zeros((len(inputs), n_res))
    w_t = w.T
    for t in range(t_max):
        r = np.tanh(drive[:, t] + r @ w_t)
        R[:, t] = r
    return [R[i, :n] for i, n in enumerate(lengths)]


def _design(params: Params, inputs: Sequence[np.ndarray], washout: int) -> list[np.ndarray]:
    """Readout features [r(t), u(t), 1] per sequence, washout samples dropped."""
    return [np.hstack([r[washout:], u[washout:], np.ones((max(len(u) - washout, 0), 1))])
            for r, u in zip(reservoir_states(params, inputs), inputs)]


def fit_readout(params: Params, inputs: Sequence[np.ndarray], targets: Sequence[np.ndarray],
                washout: int) -> Params:
    """Params with ``w_out`` fitted by least squares; the input dict is not modified."""
    M = np.vstack(_design(params, inputs, washout))
    T = np.vstack([y[washout:] for y in targets])
    if len(M) == 0:
        raise ValueError(f"no sample is left after a washout of {washout} in every demonstration")
    w_out = np.linalg.lstsq(M, T, rcond=None)[0].T
    return {**params, "w_out": w_out}


def predict(params: Params, inputs: Sequence[np.ndarray], washout: int) -> list[np.ndarray]:
    """Outputs for each sequence from a zero state, after the washout."""
    return [f @ params["w_out"].T for f in _design(params, inputs, washout)]


ErrorFn = Callable[[Sequence[np.ndarray], Sequence[np.ndarray]], float]


@dataclasses.dataclass
class AnnealResult:
    params: Params
    """The selected net: lowest ``select`` error seen, the starting net included."""
    best_epoch: int
    train: list[float]
    """Training error of the current net; entry 0 is the starting net, entry t after epoch t."""
    select: list[float] | None
    """Error on the selection set (test or validation demonstrations), same indexing."""
    accepted: list[bool]
    """Whether the perturbed net of each epoch became the current net."""
    accepted_worse: int
    candidates: list[float] = dataclasses.field(default_factory=list)
    """Training error of each epoch's perturbed net (entry t-1 for epoch t), taken or not."""
    candidates_select: list[float | None] = dataclasses.field(default_factory=list)
    """The same nets' error on the selection set (None without one)."""


Sequences = tuple[Sequence[np.ndarray], Sequence[np.ndarray]]
"""(inputs, targets): one array per demonstration each."""


def anneal(params: Params, shape: ESNShape, train: Sequences, error: ErrorFn,
           rng: np.random.Generator, *, epochs: int, temperature: float = 0.9,
           decay: float = 0.99, p_accept: float = 0.1, select: Sequences | None = None,
           patience: int | None = None, keep_sparsity: bool = False,
           on_epoch: Callable[[int, Params, bool, float, float | None], None] | None = None
           ) -> AnnealResult:
    """The reservoir search of thesis 2.3.3, step by step as the thesis lists it.

    With ``s_t = decay**t`` (t = epoch, from 0), each epoch:

    1. add Gaussian noise of std ``temperature * s_t`` to every input weight (bias column
       included) and every recurrent weight of the current net;
    2. refit the readout by least squares and compute the training error;
    3. the perturbed net becomes the current net if its training error is lower, and otherwise
       still with probability ``p_accept * s_t``.

    Where the thesis and the brief differ, this follows the thesis:

    * 2.3.3 writes the noise as sigma = 0.99^t (sigma = 1 at t = 0) and the acceptance
      probability as p = 0.1 * sigma, which "starts at 10%"; 3.3.2 gives "a starting temperature
      of 0.9 (gaussian noise multiplier)". So the noise std is 0.9 * 0.99^t and p = 0.1 * 0.99^t.
      The brief's "p = 0.1 * sigma with sigma starting at 0.9" would start p at 9% instead.
    * "connectivity is allowed to emerge out of the training method" (2.3.3): the noise goes on
      every entry of ``w``, zeros included, and the spectral radius is not restored afterwards.
      ``keep_sparsity=True`` perturbs only the initially non-zero entries instead (not the
      thesis). Early perturbations (std ~0.9 per entry) push the radius far above 1 and saturate
      the reservoir. On toy problems (delayed input, smooth maps; 200-1000 epochs) the search
      improved 5-unit reservoirs by 20-50% but almost never beat a 20- or 50-unit starting
      reservoir: an accepted worse net is saturated, the later, smaller noise does not bring
      it back, and the starting net is what gets returned.
    * "repeat ... until the error no longer decreases or the maximum number of training epochs
      has been reached": ``patience=k`` stops after k epochs without a new lowest training error;
      ``None`` runs all ``epochs`` (the thesis ran 1000).

    The net returned is the one with the lowest error on ``select`` (thesis 3.3.2: the network
    with the lowest testing error is kept), or on the training set when ``select`` is None.
    Because a worse net may be accepted, this is not necessarily the final current net.

    ``error(predictions, targets)`` compares lists of per-sequence arrays (washout removed).
    ``on_epoch(t, current_params, changed, train_error, select_error)`` is called for the
    starting net (t = 0) and after every epoch, e.g. to draw curves of other data sets.
    """
    inputs, targets = train
    mask = params["w"] != 0 if keep_sparsity else None

    def evaluate(p: Params) -> tuple[Params, float, float | None]:
        p = fit_readout(p, inputs, targets, shape.washout)
        e_train = error(predict(p, inputs, shape.washout), [y[shape.washout:] for y in targets])
        e_sel = None
        if select is not None:
            e_sel = error(predict(p, select[0], shape.washout),
                          [y[shape.washout:] for y in select[1]])
        return p, e_train, e_sel

    current, e_cur, s_cur = evaluate(params)
    best, best_epoch = current, 0
    best_sel = s_cur if select is not None else e_cur
    best_train = e_cur
    hist_train, hist_sel, accepted = [e_cur], ([s_cur] if select is not None else None), []
    cands, cands_sel = [], []
    n_worse, since_improved = 0, 0
    if on_epoch:
        on_epoch(0, current, True, e_cur, s_cur)
    for t in range(epochs):
        s = decay ** t
        std = temperature * s
        noise_w = rng.normal(0.0, std, current["w"].shape)
        if mask is not None:
            noise_w *= mask
        cand = {**current, "w_in": current["w_in"] + rng.normal(0.0, std, current["w_in"].shape),
                "w": current["w"] + noise_w}
        cand, e_cand, s_cand = evaluate(cand)
        cands.append(e_cand)
        cands_sel.append(s_cand)
        take = e_cand < e_cur
        if not take and rng.random() < p_accept * s:
            take = True
            n_worse += 1
        accepted.append(take)
        if take:
            current, e_cur, s_cur = cand, e_cand, s_cand
        hist_train.append(e_cur)
        if hist_sel is not None:
            hist_sel.append(s_cur)
        score = s_cur if select is not None else e_cur
        if take and score < best_sel:
            best, best_sel, best_epoch = current, score, t + 1
        if on_epoch:
            on_epoch(t + 1, current, take, e_cur, s_cur)
        if e_cur < best_train:
            best_train, since_improved = e_cur, 0
        else:
            since_improved += 1
        if patience is not None and since_improved >= patience:
            break
    return AnnealResult(best, best_epoch, hist_train, hist_sel, accepted, n_worse, cands, cands_sel)
