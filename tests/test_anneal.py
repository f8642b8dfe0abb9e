"""Issue 10 item 2: the ESN's annealing search is shown (every move's error, taken or not), and
the mESN is one reservoir per output (thesis 2.3), not the ESN's reservoir twice."""
from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.core


def _seqs(rng, n=4, t=40, n_in=3, n_out=2):
    X = [rng.normal(size=(t, n_in)) for _ in range(n)]
    Y = [np.tanh(x[:, :n_out] * 0.5) for x in X]
    return X, Y


def test_anneal_records_every_move():
    from learning import esn
    rng = np.random.default_rng(0)
    shape = esn.ESNShape(3, 20, 2, 5)
    train, sel = _seqs(rng), _seqs(rng, n=2)

    def mse(p, y):
        return float(np.mean(np.concatenate([(a - b) ** 2 for a, b in zip(p, y)])))
    r = esn.anneal(esn.init_params(shape, rng), shape, train, mse, rng, epochs=12, select=sel)
    assert len(r.candidates) == len(r.candidates_select) == len(r.accepted) == 12
    assert len(r.train) == 13
    worse = 0
    for t, (c, took) in enumerate(zip(r.candidates, r.accepted)):
        # the current net after epoch t is the candidate if taken, else the one before
        assert r.train[t + 1] == (c if took else r.train[t])
        worse += took and not c < r.train[t]
    assert worse == r.accepted_worse


def test_mesn_parts_have_their_own_reservoirs():
    from experiments.ch3.lfd_kit import _train_arch, per_output_seed
    from learning.train import TrainConfig
    rng = np.random.default_rng(1)
    X, Y = _seqs(rng, n=3, n_in=4)
    demos = [{"demo": f"d{i}", "X": x, "Y": y} for i, (x, y) in enumerate(zip(X, Y))]
    cfg = TrainConfig(family="esn", hidden=12, epochs=2, seed=3, progress=False)
    r = _train_arch(cfg, True, demos[:2], demos[2:], ["target.x", "target.y", "target.size", "target.visible"], [])
    a, b = r["policy"].parts
    assert len({3, per_output_seed(3, 0), per_output_seed(3, 1)}) == 3
    assert not np.allclose(np.asarray(a.state["w"]), np.asarray(b.state["w"]))
