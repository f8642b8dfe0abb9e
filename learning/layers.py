"""The migrated pipeline's learned parts as torch layers, and back to saved parts.

Fine-tuning (experiments/beyond/finetune.py) trains the parts in place: a saved net (ffnn, mffnn, linear,
or a ``sum`` composite of them) becomes a :class:`NetLayer` that takes and returns raw units with
the part's own normalisation held fixed, so that after training :meth:`NetLayer.to_policy` gives a
part of the same family, sizes, fields and normalisation as the one it started from: a normal
model file that the services load as any other.

Layers compute in float64, as :mod:`learning.policy` does at run time, so that a layer and the
part it was made from give the same outputs to rounding.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from learning.nets import FFNN, MultiFFNN
from learning.policy import CompositePolicy, Policy, make_composite, make_policy

TRAINABLE = ("ffnn", "mffnn", "linear")


class _Linear(nn.Module):
    """The ``linear`` family's one layer, under the parameter names its saved state uses."""

    def __init__(self, n_in: int, n_out: int):
        super().__init__()
        self.out = nn.Linear(n_in, n_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(x)


def _net(family: str, arch: dict) -> nn.Module:
    if family == "ffnn":
        return FFNN(arch["n_in"], arch["n_hidden"], arch["n_out"])
    if family == "mffnn":
        return MultiFFNN(arch["n_in"], arch["n_hidden"], arch["n_out"])
    if family == "linear":
        return _Linear(arch["n_in"], arch["n_out"])
    raise ValueError(f"a {family} net cannot be fine-tuned as a layer; trainable families: {', '.join(TRAINABLE)}")


class NetLayer(nn.Module):
    """One saved feedforward net as a differentiable layer: raw inputs (..., n_in) -> raw outputs."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.template = policy
        self.net = _net(policy.family, policy.arch).double()
        self.net.load_state_dict({k: torch.from_numpy(np.array(v, np.float64)) for k, v in policy.state.items()})
        n = policy.norm
        for name in ("x_mean", "x_std", "y_mean", "y_std"):
            self.register_buffer(name, torch.from_numpy(np.array(getattr(n, name), np.float64)))
        self.input_fields, self.output_fields = list(policy.input_fields), list(policy.output_fields)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.x_mean) / self.x_std) * self.y_std + self.y_mean

    def to_policy(self, meta: dict | None = None, dtype=None) -> Policy:
        """A part of the template's family, sizes, fields and normalisation with this layer's weights
        (in the template's dtype unless `dtype` says otherwise: float64 for exact rollouts)."""
        t = self.template
        state = {}
        for k, v in self.net.state_dict().items():
            want = dtype or np.asarray(t.state[k]).dtype
            state[k] = v.detach().cpu().numpy().astype(want)
        return make_policy(t.family, t.arch, state, t.input_fields, t.output_fields, t.norm,
                           {**t.meta, **(meta or {})})


class PartLayer(nn.Module):
    """A part (one net, or a ``sum``/``concat`` composite of nets) as a layer over named fields.

    ``fields``: the names of the columns of the input this layer is given; each net reads its own.
    ``envelope``: {field: (lo, hi)}, inputs held inside before the nets, as services.learned does.
    """

    def __init__(self, policy, fields: Sequence[str], envelope: dict | None = None):
        super().__init__()
        self.template = policy
        self.composite = policy.family if isinstance(policy, CompositePolicy) else None
        parts = policy.parts if self.composite else [policy]
        self.nets = nn.ModuleList(NetLayer(p) for p in parts)
        fields = list(fields)
        self.input_fields = fields
        missing = [f for f in policy.input_fields if f not in fields]
        if missing:
            raise ValueError(f"part reads {missing}, which its input {fields} lacks")
        self._idx = [torch.tensor([fields.index(f) for f in n.input_fields]) for n in self.nets]
        self.output_fields = list(policy.output_fields)
        self._out = [torch.tensor([self.output_fields.index(f) for f in n.output_fields]) for n in self.nets]
        env = envelope or {}
        lo = [env.get(f, (-np.inf, np.inf))[0] for f in fields]
        hi = [env.get(f, (-np.inf, np.inf))[1] for f in fields]
        self.register_buffer("lo", torch.tensor(lo, dtype=torch.float64))
        self.register_buffer("hi", torch.tensor(hi, dtype=torch.float64))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.maximum(torch.minimum(x, self.hi), self.lo)
        if self.composite == "sum" or self.composite is None:
            y = None
            for net, idx in zip(self.nets, self._idx):
                o = net(x[..., idx])
                y = o if y is None else y + o
            return y
        y = x.new_zeros(x.shape[:-1] + (len(self.output_fields),))
        for net, idx, out in zip(self.nets, self._idx, self._out):
            y[..., out] = net(x[..., idx])
        return y

    def part_outputs(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Each net's own output (a ``sum``'s summands), for training the nets on labels of their own."""
        x = torch.maximum(torch.minimum(x, self.hi), self.lo)
        return [net(x[..., idx]) for net, idx in zip(self.nets, self._idx)]

    def to_policy(self, meta: dict | None = None, dtype=None):
        """The part with this layer's weights: the same family (composite or not), fields and metadata."""
        t = self.template
        nets = [n.to_policy(dtype=dtype) for n in self.nets]
        if self.composite:
            return make_composite(t.family, nets, t.input_fields, t.output_fields, {**t.meta, **(meta or {})})
        p = nets[0]
        p.meta.update(meta or {})
        return p


def moved(before, after) -> dict:
    """How far a part's weights moved: per weight name the relative change ||after - before|| / ||before||,
    and over all weights. `before` and `after`: parts (Policy or CompositePolicy) of one structure."""
    def flat(p):
        if isinstance(p, CompositePolicy):
            return {f"parts.{i}.{k}": np.asarray(v, np.float64) for i, q in enumerate(p.parts) for k, v in q.state.items()}
        return {k: np.asarray(v, np.float64) for k, v in p.state.items()}
    a, b = flat(before), flat(after)
    if set(a) != set(b):
        raise ValueError(f"parts of different structure: {sorted(set(a) ^ set(b))}")
    per = {k: float(np.linalg.norm(b[k] - a[k]) / max(np.linalg.norm(a[k]), 1e-12)) for k in sorted(a)}
    num = float(np.sqrt(sum(np.sum((b[k] - a[k]) ** 2) for k in a)))
    den = float(np.sqrt(sum(np.sum(a[k] ** 2) for k in a)))
    return {"relative": num / max(den, 1e-12), "abs": num, "per_weight": per}
