"""Adapters of single objects put side by side as one net (chapter 4: one adapter net per
object, the Nao's target and obstacle fields to the Pioneer's).

Library code: `robograft adapt`, `select` and `adapt-wide` build their adapters with it.
"""
from __future__ import annotations

import numpy as np


def combine(parts: dict, name: str):
    """Nets of single objects side by side as one FFNN: {object: (policy, its object name in the
    policy's fields)} -> a policy from every object's Nao fields to every object's Pioneer
    fields (block-diagonal weights, the normalisations concatenated)."""
    from learning.data import Normalization
    from learning.policy import make_policy
    W1, b1, W2, b2, fin, fout, xm, xs, ym, ys, meta = [], [], [], [], [], [], [], [], [], [], {}
    for obj, (pol, src) in parts.items():
        s = pol.state
        W1.append(s["hidden.weight"])
        b1.append(s["hidden.bias"])
        W2.append(s["out.weight"])
        b2.append(s["out.bias"])
        fin += [f"{obj}.{f.partition('.')[2]}" for f in pol.input_fields]
        fout += [f"{obj}.{f.partition('.')[2]}" for f in pol.output_fields]
        n = pol.norm
        xm.append(n.x_mean), xs.append(n.x_std), ym.append(n.y_mean), ys.append(n.y_std)
        meta[obj] = {"from": pol.meta.get("name", src), "test_mse": pol.meta.get("test_mse"),
                     "hidden": pol.arch["n_hidden"]}
    H = sum(w.shape[0] for w in W1)
    n_in, n_out = sum(w.shape[1] for w in W1), sum(w.shape[0] for w in W2)
    w1, w2 = np.zeros((H, n_in), np.float32), np.zeros((n_out, H), np.float32)
    r = c = o = 0
    for a, b in zip(W1, W2):
        w1[r:r + a.shape[0], c:c + a.shape[1]] = a
        w2[o:o + b.shape[0], r:r + a.shape[0]] = b
        r, c, o = r + a.shape[0], c + a.shape[1], o + b.shape[0]
    state = {"hidden.weight": w1, "hidden.bias": np.concatenate(b1).astype(np.float32),
             "out.weight": w2, "out.bias": np.concatenate(b2).astype(np.float32)}
    norm = Normalization(np.concatenate(xm), np.concatenate(xs), np.concatenate(ym), np.concatenate(ys),
                         next(iter(parts.values()))[0].norm.std_floor)
    return make_policy("ffnn", {"n_in": n_in, "n_hidden": H, "n_out": n_out}, state, fin, fout, norm,
                       {"name": name, "kind": "adapter", "parts": meta})
