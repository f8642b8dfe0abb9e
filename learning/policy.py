"""The one interface every learned net is used through at run time, and its files on disk.

    policy = load_policy("models/approach_ffnn10", expect_inputs=obs_fields)
    policy.reset()                      # at the start of every episode
    y = policy.step(x)                  # x: raw values in the order of policy.input_fields

``step`` is pure numpy. The torch per-call overhead (~17 us for a batch of one, against ~3 us for
the same two matrix products in numpy; APICHEATSHEET.md section 5) would be most of a control
tick's budget, so the trained weights are exported to numpy arrays once, with the input and
output normalisation folded into the first and last layers.

On disk a model is ``<stem>.pt``, a plain state_dict (``{name: tensor}``, the parameter names of
:mod:`learning.nets`, readable with ``torch.load(path, weights_only=True)``), and ``<stem>.json``:
family, sizes, field names, normalisation, training settings and errors.

Composite models (families ``sum`` and ``concat``) are several trained nets behind one
``step``: ``sum`` adds the parts' outputs (the thesis's combined behaviour, 3.3 "Combining
behaviours": an approach net on the target's fields plus an avoid net on the obstacle's),
``concat`` lets each part produce some of the outputs (one net per output, e.g. mESN). A
composite is saved as ONE ``<stem>.pt`` + ``<stem>.json`` pair like any net: the parts'
weights under ``parts.<i>.<name>`` in the .pt, their families, sizes, fields and
normalisations under ``parts`` in the json. It loads with :func:`load_policy` (and so
through ``services.learned.LearnedController``) like any other model.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from learning.data import Normalization
from learning.ptfile import read_state_dict
from userfile import refuse_unknown

FORMAT_VERSION = 1
FAMILIES = ("ffnn", "mffnn", "rnn", "esn", "linear")
COMPOSITES = ("sum", "concat")


class FieldMismatch(ValueError):
    """A model's field names do not match what it is wired to."""


def check_fields(model: str, kind: str, model_fields: Sequence[str], provided: Sequence[str]
                 ) -> None:
    """Raise FieldMismatch unless ``provided`` is exactly ``model_fields``, in order.

    ``kind`` is "input" or "output". The message names the missing, extra or misordered fields,
    because "shape mismatch (7,) vs (5,)" does not tell anyone which cable is in the wrong plug.
    """
    model_fields, provided = list(model_fields), list(provided)
    if model_fields == provided:
        return
    missing = [f for f in model_fields if f not in provided]
    extra = [f for f in provided if f not in model_fields]
    problems = []
    if missing:
        problems.append(f"missing {missing}")
    if extra:
        problems.append(f"extra {extra}")
    if not problems:
        if len(model_fields) != len(provided):
            problems.append("the same names, but some repeated")
        else:
            moved = [f"{m!r} at {i} but {p!r} there" for i, (m, p) in
                     enumerate(zip(model_fields, provided)) if m != p]
            problems.append("misordered: " + ", ".join(moved))
    other = "the sample provides" if kind == "input" else "it is wired to produce"
    raise FieldMismatch(f"model {model} expects {kind} fields {model_fields} but {other} "
                        f"{provided}: " + "; ".join(problems))


def _expected_keys(family: str, arch: dict[str, int]) -> set[str]:
    if family == "ffnn":
        return {"hidden.weight", "hidden.bias", "out.weight", "out.bias"}
    if family == "mffnn":
        return {f"nets.{k}.{layer}.{p}" for k in range(arch["n_out"])
                for layer in ("hidden", "out") for p in ("weight", "bias")}
    if family == "rnn":
        return {"rnn.weight_ih_l0", "rnn.weight_hh_l0", "rnn.bias_ih_l0", "rnn.bias_hh_l0",
                "out.weight", "out.bias"}
    if family == "esn":
        return {"w_in", "w", "w_out"}
    if family == "linear":
        return {"out.weight", "out.bias"}
    raise ValueError(f"unknown net family {family!r}; known: {FAMILIES}")


def _expected_shapes(family: str, arch: dict[str, int]) -> dict[str, tuple]:
    """The shape of every weight the sizes in ``arch`` imply (a crafted .pt with the right names
    but other shapes would otherwise fail deep inside a matrix product, or broadcast silently)."""
    n_in, n_out = arch["n_in"], arch["n_out"]
    if family in ("ffnn", "rnn", "mffnn"):
        h = arch["n_hidden"]
    if family == "ffnn":
        return {"hidden.weight": (h, n_in), "hidden.bias": (h,), "out.weight": (n_out, h), "out.bias": (n_out,)}
    if family == "mffnn":
        return {f"nets.{k}.{name}": shape for k in range(n_out) for name, shape in
                (("hidden.weight", (h, n_in)), ("hidden.bias", (h,)), ("out.weight", (1, h)), ("out.bias", (1,)))}
    if family == "rnn":
        return {"rnn.weight_ih_l0": (h, n_in), "rnn.weight_hh_l0": (h, h), "rnn.bias_ih_l0": (h,),
                "rnn.bias_hh_l0": (h,), "out.weight": (n_out, h), "out.bias": (n_out,)}
    if family == "esn":
        r = arch["n_res"]
        return {"w_in": (r, n_in + 1), "w": (r, r), "w_out": (n_out, r + n_in + 1)}
    if family == "linear":
        return {"out.weight": (n_out, n_in), "out.bias": (n_out,)}
    raise ValueError(f"unknown net family {family!r}; known: {FAMILIES}")


class Policy:
    """A trained net behind ``reset()`` / ``step(x)``; use :func:`make_policy` to build one.

    Attributes: ``family`` (one of FAMILIES), ``arch`` (sizes), ``input_fields``,
    ``output_fields``, ``norm`` (:class:`Normalization`), ``state`` (the trained weights as
    numpy arrays, state_dict names, saved as is) and ``meta`` (training record, saved in the
    json). ``step`` takes and returns raw units.
    """

    family: str

    def __init__(self, family: str, arch: dict[str, int], state: dict[str, np.ndarray],
                 input_fields: Sequence[str], output_fields: Sequence[str], norm: Normalization,
                 meta: dict[str, Any] | None = None):
        self.family, self.arch = family, dict(arch)
        # One memory layout whatever the source (lstsq hands back Fortran-ordered readouts,
        # torch.load C-ordered): numpy's BLAS picks its kernel by layout, and a loaded model
        # must round exactly like the one that was saved.
        self.state = {k: np.ascontiguousarray(v) for k, v in state.items()}
        self.input_fields, self.output_fields = list(input_fields), list(output_fields)
        self.norm, self.meta = norm, dict(meta or {})
        self.n_in, self.n_out = arch["n_in"], arch["n_out"]
        if (len(self.input_fields), len(self.output_fields)) != (self.n_in, self.n_out):
            raise ValueError(f"{family} has {self.n_in} inputs / {self.n_out} outputs but "
                             f"{len(self.input_fields)} input / {len(self.output_fields)} "
                             "output field names")
        keys = _expected_keys(family, arch)
        if set(self.state) != keys:
            raise ValueError(f"{family} weights: missing {sorted(keys - set(self.state))}, "
                             f"unexpected {sorted(set(self.state) - keys)}")
        shapes = _expected_shapes(family, arch)
        wrong = {k: (tuple(np.shape(self.state[k])), want) for k, want in shapes.items()
                 if tuple(np.shape(self.state[k])) != want}
        if wrong:
            raise ValueError(f"{family} weights of the wrong shape for its sizes {dict(arch)}: "
                             + ", ".join(f"{k} is {got}, expected {want}" for k, (got, want) in sorted(wrong.items())))
        bad = [k for k, v in self.state.items() if not np.all(np.isfinite(np.asarray(v, np.float64)))]
        if bad:
            raise ValueError(f"{family} weights {sorted(bad)} hold NaN or infinite values")
        if len(norm.x_mean) != self.n_in or len(norm.y_mean) != self.n_out:
            raise ValueError("normalisation sizes do not match the net's inputs/outputs")
        self._fold()
        self.reset()

    def _fold(self) -> None:
        """Precompute float64 inference matrices with the normalisation folded in."""
        raise NotImplementedError

    def _fold_in(self, w: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x_raw @ A + c == ((x_raw - mean) / std) @ w.T + b, for w of shape (k, n_in)."""
        w = np.asarray(w, np.float64)
        A = np.ascontiguousarray(w.T / self.norm.x_std[:, None])
        return A, np.asarray(b, np.float64) - (self.norm.x_mean / self.norm.x_std) @ w.T

    def _fold_out(self, w: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h @ A + c == (h @ w.T + b) * y_std + y_mean, for w of shape (n_out, k)."""
        return (np.ascontiguousarray(np.asarray(w, np.float64).T * self.norm.y_std),
                np.asarray(b, np.float64) * self.norm.y_std + self.norm.y_mean)

    def _check_x(self, x: Any) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if x.shape != (self.n_in,):
            raise ValueError(f"{self.family} policy takes {self.n_in} inputs "
                             f"{self.input_fields}, got shape {x.shape}")
        return x

    def reset(self) -> None:
        """Forget the recurrent state; call at the start of every episode."""

    def step(self, x: np.ndarray) -> np.ndarray:
        """One control tick: raw inputs (n_in,) in input_fields order -> raw outputs (n_out,)."""
        raise NotImplementedError

    def run(self, X: np.ndarray) -> np.ndarray:
        """Outputs (T, n_out) for one sequence (T, n_in), from a reset state; leaves it reset."""
        self.reset()
        out = np.array([self.step(x) for x in np.asarray(X, np.float64)])
        self.reset()
        return out.reshape(len(X), self.n_out)

    def check_fields(self, name: str, *, expect_inputs: Sequence[str] | None = None,
                     expect_outputs: Sequence[str] | None = None) -> None:
        """Raise FieldMismatch if the model is wired to the wrong fields (see check_fields)."""
        if expect_inputs is not None:
            check_fields(name, "input", self.input_fields, expect_inputs)
        if expect_outputs is not None:
            check_fields(name, "output", self.output_fields, expect_outputs)

    def __repr__(self) -> str:
        size = self.arch.get("n_hidden", self.arch.get("n_res"))
        return (f"<{type(self).__name__} {self.family}-{size} {self.input_fields} -> "
                f"{self.output_fields}>")


class FeedforwardPolicy(Policy):
    """FFNN, and mFFNN as one FFNN whose hidden layers sit side by side and whose output
    matrix is block-diagonal: each output still sees only its own hidden units, and a step
    is the same two matrix products as a single FFNN."""

    def _fold(self) -> None:
        s = self.state
        if self.family == "ffnn":
            w1, b1, w2, b2 = s["hidden.weight"], s["hidden.bias"], s["out.weight"], s["out.bias"]
        else:
            h = self.arch["n_hidden"]
            w1 = np.vstack([s[f"nets.{k}.hidden.weight"] for k in range(self.n_out)])
            b1 = np.concatenate([s[f"nets.{k}.hidden.bias"] for k in range(self.n_out)])
            w2 = np.zeros((self.n_out, h * self.n_out))
            for k in range(self.n_out):
                w2[k, k * h:(k + 1) * h] = s[f"nets.{k}.out.weight"][0]
            b2 = np.concatenate([s[f"nets.{k}.out.bias"] for k in range(self.n_out)])
        self._W1, self._b1 = self._fold_in(w1, b1)
        self._W2, self._b2 = self._fold_out(w2, b2)

    def step(self, x: np.ndarray) -> np.ndarray:
        return np.tanh(self._check_x(x) @ self._W1 + self._b1) @ self._W2 + self._b2

    def run(self, X: np.ndarray) -> np.ndarray:
        """All rows at once; equal to stepping through them up to the last bit (a matrix
        product rounds differently from a vector product)."""
        X = np.asarray(X, np.float64).reshape(-1, self.n_in)
        return np.tanh(X @ self._W1 + self._b1) @ self._W2 + self._b2


class RecurrentPolicy(Policy):
    """Elman RNN: h(t) = tanh(W_ih x(t) + W_hh h(t-1) + b), y = W_out h(t) + b_out."""

    def _fold(self) -> None:
        s = self.state
        self._Wi, self._bi = self._fold_in(s["rnn.weight_ih_l0"],
                                           s["rnn.bias_ih_l0"] + s["rnn.bias_hh_l0"])
        self._Wh = np.ascontiguousarray(np.asarray(s["rnn.weight_hh_l0"], np.float64).T)
        self._W2, self._b2 = self._fold_out(s["out.weight"], s["out.bias"])

    def reset(self) -> None:
        self._h = np.zeros(self.arch["n_hidden"])

    def step(self, x: np.ndarray) -> np.ndarray:
        self._h = np.tanh(self._check_x(x) @ self._Wi + self._bi + self._h @ self._Wh)
        return self._h @ self._W2 + self._b2


class EchoStatePolicy(Policy):
    """ESN (see learning.esn): r(t) = tanh(w_in [1, u] + w r(t-1)), y = w_out [r, u, 1].

    At run time there is no washout: the first outputs of an episode come from a reservoir that
    has not yet forgotten its zero start, which the training error (washout excluded) does not
    measure.
    """

    def _fold(self) -> None:
        s, n_res = self.state, self.arch["n_res"]
        self._Wi, self._bi = self._fold_in(s["w_in"][:, 1:], s["w_in"][:, 0])
        self._W = np.ascontiguousarray(np.asarray(s["w"], np.float64).T)
        w_out = np.asarray(s["w_out"], np.float64)
        self._Wr, _ = self._fold_out(w_out[:, :n_res], np.zeros(self.n_out))
        # The readout also sees the normalised input directly: fold both normalisations into it.
        Wx, bx = self._fold_in(w_out[:, n_res:n_res + self.n_in], w_out[:, -1])
        self._Wx, self._bo = self._fold_out(Wx.T, bx)

    def reset(self) -> None:
        self._r = np.zeros(self.arch["n_res"])

    def step(self, x: np.ndarray) -> np.ndarray:
        x = self._check_x(x)
        self._r = np.tanh(x @ self._Wi + self._bi + self._r @ self._W)
        return self._r @ self._Wr + x @ self._Wx + self._bo


class LinearPolicy(Policy):
    """y = W x + b (no hidden layer): a map fitted in closed form (e.g. chapter 5's linear
    effect matching), saved and loaded like any net."""

    def _fold(self) -> None:
        A, c = self._fold_in(self.state["out.weight"], self.state["out.bias"])
        self._W, self._b = A * self.norm.y_std, c * self.norm.y_std + self.norm.y_mean

    def step(self, x: np.ndarray) -> np.ndarray:
        return self._check_x(x) @ self._W + self._b


_CLASSES = {"linear": LinearPolicy, "ffnn": FeedforwardPolicy, "mffnn": FeedforwardPolicy, "rnn": RecurrentPolicy,
            "esn": EchoStatePolicy}


def make_policy(family: str, arch: dict[str, int], state: dict[str, np.ndarray],
                input_fields: Sequence[str], output_fields: Sequence[str], norm: Normalization,
                meta: dict[str, Any] | None = None) -> Policy:
    """The Policy subclass for ``family`` (ffnn, mffnn, rnn, esn)."""
    if family not in _CLASSES:
        raise ValueError(f"unknown net family {family!r}; known: {FAMILIES}")
    return _CLASSES[family](family, arch, state, input_fields, output_fields, norm, meta)


class CompositePolicy:
    """Several policies behind one ``reset()`` / ``step(x)`` (families ``sum`` and ``concat``).

    ``input_fields`` is the union of the parts' inputs (in the order given, or of first
    appearance); each part reads its own fields out of ``x``. ``sum``: every part has the
    same outputs, which are added. ``concat``: each output comes from exactly one part.
    """

    def __init__(self, family: str, parts: Sequence[Policy], input_fields: Sequence[str] | None = None,
                 output_fields: Sequence[str] | None = None, meta: dict[str, Any] | None = None):
        if family not in COMPOSITES:
            raise ValueError(f"unknown composite family {family!r}; known: {COMPOSITES}")
        if not parts:
            raise ValueError("a composite needs at least one part")
        if any(isinstance(p, CompositePolicy) for p in parts):
            raise ValueError("composites do not nest")
        self.family, self.parts, self.meta = family, list(parts), dict(meta or {})
        union = list(dict.fromkeys(f for p in self.parts for f in p.input_fields))
        self.input_fields = list(input_fields) if input_fields is not None else union
        missing = [f for f in union if f not in self.input_fields]
        if missing:
            raise ValueError(f"composite input fields {self.input_fields} lack the parts' {missing}")
        if family == "sum":
            outs = self.parts[0].output_fields
            for p in self.parts[1:]:
                if p.output_fields != outs:
                    raise ValueError(f"sum: every part needs the same outputs; {outs} vs {p.output_fields}")
            self.output_fields = list(output_fields) if output_fields is not None else list(outs)
            if self.output_fields != list(outs):
                raise ValueError(f"sum: outputs {self.output_fields} are not the parts' {outs}")
        else:
            produced = [f for p in self.parts for f in p.output_fields]
            if len(set(produced)) != len(produced):
                raise ValueError(f"concat: an output is produced by two parts: {produced}")
            self.output_fields = list(output_fields) if output_fields is not None else produced
            if sorted(self.output_fields) != sorted(produced):
                raise ValueError(f"concat: outputs {self.output_fields} are not the parts' {produced}")
        self.n_in, self.n_out = len(self.input_fields), len(self.output_fields)
        self.arch = {"n_in": self.n_in, "n_out": self.n_out, "parts": len(self.parts)}
        self._in_idx = [np.array([self.input_fields.index(f) for f in p.input_fields]) for p in self.parts]
        self._out_idx = [np.array([self.output_fields.index(f) for f in p.output_fields]) for p in self.parts]
        self.reset()

    def reset(self) -> None:
        for p in self.parts:
            p.reset()

    def step(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if x.shape != (self.n_in,):
            raise ValueError(f"{self.family} policy takes {self.n_in} inputs {self.input_fields}, "
                             f"got shape {x.shape}")
        if self.family == "sum":
            y = self.parts[0].step(x[self._in_idx[0]])
            for p, idx in zip(self.parts[1:], self._in_idx[1:]):
                y = y + p.step(x[idx])
            return y
        y = np.empty(self.n_out)
        for p, i_in, i_out in zip(self.parts, self._in_idx, self._out_idx):
            y[i_out] = p.step(x[i_in])
        return y

    run = Policy.run
    check_fields = Policy.check_fields

    def __repr__(self) -> str:
        return f"<CompositePolicy {self.family} of {self.parts} -> {self.output_fields}>"


def make_composite(family: str, parts: Sequence[Policy], input_fields: Sequence[str] | None = None,
                   output_fields: Sequence[str] | None = None, meta: dict[str, Any] | None = None
                   ) -> CompositePolicy:
    """``sum`` (outputs added) or ``concat`` (outputs side by side) of trained policies."""
    return CompositePolicy(family, parts, input_fields, output_fields, meta)


_PART_KEYS = ("family", "arch", "input_fields", "output_fields", "normalization")


def _paths(path_stem: str | Path) -> tuple[Path, Path, str]:
    stem = Path(path_stem)
    if stem.suffix in (".pt", ".json"):
        stem = stem.with_suffix("")
    return stem.with_suffix(".pt"), stem.with_suffix(".json"), str(stem)


_CORE_KEYS = ("format", "family", "arch", "input_fields", "output_fields", "normalization",
              "weights_sha256")
# What else a model's .json may hold: the provenance its procedure wrote (training run, data,
# selection, envelope). A key outside these is refused at save and at load (userfile), so a
# typo in a hand-edited model file is named, never silently carried along; a procedure that
# writes a new key declares it here.
PROVENANCE_KEYS = ("approach_test_mse", "avoid_test_mse", "behaviour", "best_epochs", "dagger_round", "dataset",
                   "demos", "extended", "family_of_parts", "hidden", "history", "input_envelope", "kind",
                   "mapper", "name", "note", "object", "parts", "per_object", "recordings", "relabel", "seed",
                   "selected_from", "selected_on", "stage", "test_mse", "time_passes_through", "train_mse",
                   "training", "val_mse", "variant", "visibility")
MODEL_KEYS = _CORE_KEYS + PROVENANCE_KEYS
PART_KEYS = ("family", "arch", "input_fields", "output_fields", "normalization", "meta")  # a composite's parts


def save_policy(policy: Policy, path_stem: str | Path, meta_extra: dict[str, Any] | None = None
                ) -> tuple[Path, Path]:
    """Write ``<stem>.pt`` and ``<stem>.json``; returns both paths.

    ``meta_extra`` (e.g. ``{"recordings": [...], "behaviour": "approach"}``) is merged into the
    json on top of ``policy.meta``; it may not override the keys the loader relies on.
    """
    pt, js, _ = _paths(path_stem)
    meta_extra = dict(meta_extra or {})
    clash = sorted(set(meta_extra) & set(_CORE_KEYS))
    if clash:
        raise ValueError(f"meta_extra may not set {clash}: the loader derives them from the net")
    pt.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(policy, CompositePolicy):
        state = {f"parts.{i}.{k}": v for i, p in enumerate(policy.parts) for k, v in p.state.items()}
        norm = None
        meta_extra["parts"] = [{"family": p.family, "arch": p.arch, "input_fields": p.input_fields,
                                "output_fields": p.output_fields, "normalization": p.norm.to_json(),
                                "meta": {k: v for k, v in p.meta.items() if k != "history"}}
                               for p in policy.parts]
    else:
        state, norm = policy.state, policy.norm.to_json()
    import torch  # only to write: a service that loads a model never imports it (~1.4 s)
    torch.save({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()}, pt)
    meta = {**policy.meta, **meta_extra}
    refuse_unknown(meta, MODEL_KEYS, f"model {js}: metadata")
    meta.update(format=FORMAT_VERSION, family=policy.family, arch=policy.arch,
                input_fields=policy.input_fields, output_fields=policy.output_fields,
                normalization=norm,
                # Ties the pair together: a .json next to a .pt from another training run is
                # refused at load instead of running with the wrong normalisation.
                weights_sha256=hashlib.sha256(pt.read_bytes()).hexdigest())
    js.write_text(json.dumps(meta, indent=1, default=_json_default) + "\n")
    return pt, js


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def load_policy(path_stem: str | Path, *, expect_inputs: Sequence[str] | None = None,
                expect_outputs: Sequence[str] | None = None) -> Policy:
    """Load ``<stem>.pt`` + ``<stem>.json``; a ``.pt``/``.json`` suffix on the stem is ignored.

    ``expect_inputs`` / ``expect_outputs``: the field names the caller will feed / consume, in
    order. A mismatch raises :class:`FieldMismatch` (a ValueError) naming the fields.
    """
    pt, js, name = _paths(path_stem)
    for p in (pt, js):
        if not p.exists():
            raise FileNotFoundError(f"model {name}: {p} does not exist")
    try:
        meta = json.loads(js.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"model {name}: {js} is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"model {name}: {js} holds {type(meta).__name__}, not a map of the model's fields")
    refuse_unknown(meta, MODEL_KEYS, str(js))
    if meta.get("format") != FORMAT_VERSION:
        raise ValueError(f"model {name}: format {meta.get('format')!r}, this code reads "
                         f"{FORMAT_VERSION}")
    digest = hashlib.sha256(pt.read_bytes()).hexdigest()
    if digest != meta["weights_sha256"]:
        raise ValueError(f"model {name}: {pt} is not the weight file {js} was saved with "
                         "(sha256 differs)")
    # learning.ptfile reads torch's format without torch: the arrays torch.load(...).numpy()
    # gives, byte for byte, shape and strides alike (a test holds them together).
    state = read_state_dict(pt)
    rest = {k: v for k, v in meta.items() if k not in _CORE_KEYS}
    if meta["family"] in COMPOSITES:
        parts = []
        for i, d in enumerate(rest.pop("parts")):
            refuse_unknown(d, PART_KEYS, f"{js}: parts[{i}]")
            prefix = f"parts.{i}."
            parts.append(make_policy(d["family"], d["arch"],
                                     {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)},
                                     d["input_fields"], d["output_fields"],
                                     Normalization.from_json(d["normalization"]), d.get("meta")))
        policy = make_composite(meta["family"], parts, meta["input_fields"], meta["output_fields"], rest)
        policy.check_fields(name, expect_inputs=expect_inputs, expect_outputs=expect_outputs)
        return policy
    policy = make_policy(meta["family"], meta["arch"], state, meta["input_fields"],
                         meta["output_fields"], Normalization.from_json(meta["normalization"]),
                         rest)
    policy.check_fields(name, expect_inputs=expect_inputs, expect_outputs=expect_outputs)
    return policy
