"""Per-sample SGD of one-hidden-layer tanh FFNNs, compiled (numba).

The thesis trains with online SGD: one update per sample, 1,000 epochs (table 5.1). That is
millions of tiny updates, where a numpy loop spends its time in call overhead (~20-400 us an
update on a busy 2-core machine); compiled, the same arithmetic takes about a microsecond.
`online_epoch` is plain SGD without momentum on the per-sample loss 0.5 * sum((y - t)^2), the
gradient of the output layer masked (several nets side by side, see learning/mappers.py);
tests/test_mapper.py holds it to torch's SGD on the same samples in the same order.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, fastmath=False)
def _gradients(W1, b1, W2, b2, lo, hi, x, y, h, e, dh):  # pragma: no cover - compiled
    """The forward pass of one sample and its backward pass to the hidden layer, into h (the
    hidden activations), e (the output errors) and dh (the hidden pre-activation gradients);
    output o sees hidden units lo[o]..hi[o]-1 only."""
    H, n_in = W1.shape
    for j in range(H):
        a = b1[j]
        for k in range(n_in):
            a += W1[j, k] * x[k]
        h[j] = np.tanh(a)
    for o in range(W2.shape[0]):
        a = b2[o]
        for j in range(lo[o], hi[o]):
            a += W2[o, j] * h[j]
        e[o] = a - y[o]
    dh[:] = 0.0
    for o in range(W2.shape[0]):
        for j in range(lo[o], hi[o]):
            dh[j] += W2[o, j] * e[o]
    for j in range(H):
        dh[j] *= 1.0 - h[j] * h[j]


@njit(cache=True, fastmath=False)
def online_epoch(W1, b1, W2, b2, lo, hi, X, Y, order, lr):  # pragma: no cover - compiled
    """One epoch in `order`. Output o sees hidden units lo[o]..hi[o]-1 only (its own net's);
    the rest of W2's row o stays zero and untouched."""
    H, n_in = W1.shape
    n_out = W2.shape[0]
    h = np.empty(H, W1.dtype)
    e = np.empty(n_out, W1.dtype)
    dh = np.empty(H, W1.dtype)
    for i in order:
        _gradients(W1, b1, W2, b2, lo, hi, X[i], Y[i], h, e, dh)
        for o in range(n_out):
            for j in range(lo[o], hi[o]):
                W2[o, j] -= lr * e[o] * h[j]
            b2[o] -= lr * e[o]
        for j in range(H):
            for k in range(n_in):
                W1[j, k] -= lr * dh[j] * X[i, k]
            b1[j] -= lr * dh[j]


@njit(cache=True, fastmath=False)
def online_epoch_momentum(W1, b1, W2, b2, V1, c1, V2, c2, lo, hi, X, Y, order, lr, mu):  # pragma: no cover
    """One epoch of per-sample SGD with momentum in `order`, as torch.optim.SGD(lr, momentum)
    with batches of one: v = mu * v + grad; w -= lr * v, for every parameter, the gradients
    taken before any update. (V1, c1, V2, c2) are the velocities of (W1, b1, W2, b2), kept
    between epochs. Output o sees hidden units lo[o]..hi[o]-1 only (block-diagonal mFFNN):
    the rest of its row has zero gradient, so zero velocity, and stays as it is."""
    H, n_in = W1.shape
    n_out = W2.shape[0]
    h = np.empty(H, W1.dtype)
    e = np.empty(n_out, W1.dtype)
    dh = np.empty(H, W1.dtype)
    for i in order:
        _gradients(W1, b1, W2, b2, lo, hi, X[i], Y[i], h, e, dh)
        for j in range(H):
            for k in range(n_in):
                V1[j, k] = mu * V1[j, k] + dh[j] * X[i, k]
                W1[j, k] -= lr * V1[j, k]
            c1[j] = mu * c1[j] + dh[j]
            b1[j] -= lr * c1[j]
        for o in range(n_out):
            for j in range(lo[o], hi[o]):
                V2[o, j] = mu * V2[o, j] + e[o] * h[j]
                W2[o, j] -= lr * V2[o, j]
            c2[o] = mu * c2[o] + e[o]
            b2[o] -= lr * c2[o]
