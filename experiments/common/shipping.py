"""How a chosen model is shipped: copied under its shipped name with what chose it
(`selected_on`) in its .json, the weights untouched; and whether two model files hold the same
nets. `robograft select` and the studies that ship a model they chose use it alike."""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path


def file_hash(stem: str) -> str:
    p = Path(stem).with_suffix(".pt")
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16] if p.exists() else stem


def same_weights(a: str | Path, b: str | Path) -> bool:
    """Whether two model files hold the same nets (weights, fields, normalisation), whatever their
    files' bytes (a re-save writes other metadata)."""
    from learning.policy import load_policy
    import numpy as np
    if not (Path(a).with_suffix(".pt").exists() and Path(b).with_suffix(".pt").exists()):
        return False
    pa, pb = load_policy(a), load_policy(b)

    def flat(p):
        parts = getattr(p, "parts", None) or [p]
        out = []
        for q in parts:
            out += [np.asarray(v, float).ravel() for _, v in sorted(q.state.items())]
            n = q.norm
            out += [np.asarray(getattr(n, k), float).ravel() for k in ("x_mean", "x_std", "y_mean", "y_std")]
        return out, list(p.input_fields), list(p.output_fields)
    (xa, ia, oa), (xb, ib, ob) = flat(pa), flat(pb)
    return ia == ib and oa == ob and len(xa) == len(xb) and all(
        u.shape == v.shape and np.array_equal(u, v) for u, v in zip(xa, xb))


def ship(src: str, dst: Path, selected_on: dict) -> None:
    """Copy a model to `dst` with `selected_on` in its .json (the weights untouched)."""
    src_p = Path(src)
    if src_p.resolve() != dst.resolve():
        shutil.copyfile(src_p.with_suffix(".pt"), dst.with_suffix(".pt"))
    meta = json.loads(src_p.with_suffix(".json").read_text())
    meta["selected_on"] = selected_on
    meta["selected_from"] = src_p.name
    dst.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
