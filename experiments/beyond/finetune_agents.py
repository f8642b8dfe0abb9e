"""Fine-tuning's agents (experiments/beyond/finetune.py trains them): the migrated pipeline it
starts from, as a torch policy over its trainable parts (PipelineAgent), the from-scratch network
(ScratchAgent), the env they act in and the shaping potential."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bus_schema import OBS_FIELDS
from services.adapter import BUILTIN as BUILTIN_ADAPTERS

OBJECTS = ("target", "obstacle")
P_FIELDS = [f"{o}.{f}" for o in OBJECTS for f in OBS_FIELDS["pioneer"]]
PARTS = ("adapter", "controller", "mapper")


@dataclass
class Start:
    body: object
    adapter: str
    controller: str
    mapper: str
    chosen_by: str


def starting_pipeline(to: str, controller: str) -> Start:
    """What the migrated target runs with `controller`: defaults.json's validated pair, else the
    expert-modelled parts (geometric adapter, modelled mapper)."""
    from robograft.bodystack import body_defaults
    from sim.bodies import SOURCE, load_body
    body = load_body(to)
    if body.name == SOURCE:
        raise ValueError(f"finetune --to {to}: the {SOURCE} is the source body; fine-tuning moves a migrated "
                         "pipeline on a target body (nao, omni, or a body file)")
    if controller == "defined":
        raise ValueError("finetune --controller defined: the defined controller has no weights to train; "
                         "give its learned copy (e.g. models/controller-best-env)")
    d = body_defaults(body.name, controller)
    if d is not None:
        return Start(body, d["adapter"], controller, d["mapper"], f"models/{body.name}/defaults.json ({d['for']})")
    return Start(body, "geometric", controller, "modelled", "no validated choice: the expert-modelled parts")


def modelled_as_linear(body):
    """The body's modelled mapper as a linear part (decision -> command): its slopes measured on
    decisions small enough that nothing clips, so a trained mapper can start from it."""
    from learning.data import Normalization
    from learning.policy import make_policy
    from services.action_mapper import make_mapper
    m = make_mapper(body, "modelled")
    fields = list(body.command_fields)
    eps = 1e-3

    def cmd(f, t):
        c = m.step({"forward": f, "turn": t})
        return np.array([c[k] for k in fields], np.float64)
    b = cmd(0.0, 0.0)
    w = np.stack([(cmd(eps, 0.0) - b) / eps, (cmd(0.0, eps) - b) / eps], axis=1)
    norm = Normalization(np.zeros(2), np.ones(2), np.zeros(len(fields)), np.ones(len(fields)), 0.01)
    return make_policy("linear", {"n_in": 2, "n_out": len(fields)}, {"out.weight": w, "out.bias": b},
                       ["decision.forward", "decision.turn"], fields, norm,
                       {"mapper": {"method": "modelled, as a linear part", "target": body.name}})


class PipelineAgent:
    """The migrated pipeline as a policy whose layers are its parts.

    A tick's features: the adapted (Pioneer-format) observation the numpy adapter core made, and,
    where the adapter learns, the adapter net's inputs and which adapted fields came from the net
    this tick (an object the Pioneer's hold rule shows as held is a constant of the history, not of
    the weights). Re-evaluated on them, the layers give the rollout's own actions to rounding.
    """

    kind = "pipeline"

    def __init__(self, start: Start, train=("controller",), init_std: float = 0.2):
        import torch

        from learning.layers import PartLayer
        from learning.policy import load_policy
        from services.action_mapper import LearnedMapper
        from services.learned import parse_envelope, resolve_model
        self.start, self.body = start, start.body
        bad = [p for p in train if p not in PARTS]
        if bad:
            raise ValueError(f"--train {','.join(train)}: {bad} not parts of the pipeline; choose from {', '.join(PARTS)}")
        self.train = tuple(train)
        ctl = load_policy(resolve_model(start.controller), expect_outputs=["forward", "turn"])
        env = parse_envelope(ctl.meta.get("input_envelope"), list(ctl.input_fields), start.controller)
        self.controller = PartLayer(ctl, P_FIELDS, env)
        self.adapter = None
        if start.adapter not in BUILTIN_ADAPTERS:
            if "," in start.adapter:
                raise ValueError(f"adapter {start.adapter!r}: fine-tuning takes one adapter model, not a list")
            pol = load_policy(resolve_model(start.adapter))
            self.adapter = PartLayer(pol, pol.input_fields)
            self._adapter_out = [P_FIELDS.index(f) if f in P_FIELDS else -1 for f in self.adapter.output_fields]
        elif "adapter" in self.train:
            raise ValueError(f"--train adapter: the {self.body.name}'s adapter is the {start.adapter} one, derived "
                             "from the two declarations; it has no weights (train controller and/or mapper)")
        if start.mapper == "modelled":
            self.mapper = PartLayer(modelled_as_linear(self.body), ["decision.forward", "decision.turn"])
        else:
            LearnedMapper(start.mapper, self.body)  # refuses a mapper of another body, naming it
            self.mapper = PartLayer(load_policy(resolve_model(start.mapper)), ["decision.forward", "decision.turn"])
        self.command_fields = list(self.body.command_fields)
        self.log_std = torch.nn.Parameter(torch.full((len(self.command_fields),), math.log(init_std), dtype=torch.float64))
        self.adapter_spec = start.adapter
        self.sync()

    def layers(self) -> dict:
        return {"adapter": self.adapter, "controller": self.controller, "mapper": self.mapper}

    def parameters(self) -> list:
        out = [self.log_std]
        for name, layer in self.layers().items():
            if layer is None:
                continue
            for p in layer.parameters():
                p.requires_grad_(name in self.train)
                if name in self.train:
                    out.append(p)
        return out

    def state_dict(self) -> dict:
        return {"log_std": self.log_std.detach().clone(),
                **{n: l.state_dict() for n, l in self.layers().items() if l is not None}}

    def load_state_dict(self, sd: dict) -> None:
        import torch
        with torch.no_grad():
            self.log_std.copy_(sd["log_std"])
        for n, l in self.layers().items():
            if l is not None:
                l.load_state_dict(sd[n])
        self.sync()

    def sync(self) -> None:
        """The numpy cores from the layers' current weights: rollouts run them (a torch call per
        tick costs more than the nets), updates run the layers. The adapter's hold state is its
        core's, per episode."""
        from services.adapter import Adapter, LearnedAdapter
        if self.adapter is None:
            self.core = Adapter(self.adapter_spec, body=self.body).core
        else:
            self.core = LearnedAdapter([self.adapter.to_policy(dtype=np.float64)])
        c = self.controller
        self._ctl = c.to_policy(dtype=np.float64)
        self._ctl_idx = np.array([P_FIELDS.index(f) for f in self._ctl.input_fields])
        self._ctl_lo, self._ctl_hi = c.lo.numpy()[self._ctl_idx], c.hi.numpy()[self._ctl_idx]
        self._map = self.mapper.to_policy(dtype=np.float64)
        self.std = np.exp(self.log_std.detach().numpy())

    def act(self, f: dict) -> np.ndarray:
        """The Gaussian's mean for one tick's features, in numpy (the layers' forward, to rounding)."""
        x = np.clip(f["p"][self._ctl_idx], self._ctl_lo, self._ctl_hi)
        return self._map.step(self._ctl.step(x))

    def reset(self) -> None:
        self.core.reset()

    def features(self, vec, obs: dict) -> dict:
        adapted = self.core.step(obs)
        f = {"p": np.array([adapted[o][k] for o in OBJECTS for k in OBS_FIELDS["pioneer"]], np.float64),
             "native": np.asarray(vec, np.float64)}
        if self.adapter is not None and "adapter" in self.train:
            f["ax"] = np.array([obs[o][k] for o, _, k in (fl.partition(".") for fl in self.adapter.input_fields)],
                               np.float64)
            f["amask"] = np.array([i >= 0 and P_FIELDS[i].split(".")[1] in ("x", "y", "size")
                                   and adapted[P_FIELDS[i].split(".")[0]]["visible"] == 1 for i in self._adapter_out])
        f["adapted"] = adapted
        return f

    def decision_input(self, batch: dict):
        import torch
        p = batch["p"]
        if "ax" in batch:
            y = self.adapter(batch["ax"])
            lo = torch.tensor([-1.0 if P_FIELDS[i].endswith((".x", ".y")) else 0.0 for i in self._adapter_out],
                              dtype=torch.float64)
            y = torch.maximum(torch.minimum(y, torch.ones_like(lo)), lo)
            cols = [j for j, i in enumerate(self._adapter_out) if i >= 0]
            idx = torch.tensor([self._adapter_out[j] for j in cols])
            m = batch["amask"][:, cols]
            p = p.clone()
            p[:, idx] = torch.where(m, y[:, cols], p[:, idx])
        return p

    def mean(self, batch: dict):
        return self.mapper(self.controller(self.decision_input(batch)))

    def save(self, stem_dir: Path, selected_on: dict, note: str) -> dict:
        """The trained parts as normal parts under stem_dir (adapter, controller, mapper): the ones
        that did not move are named as they were, not copied."""
        from learning.policy import save_policy
        stem_dir.mkdir(parents=True, exist_ok=True)
        out = {"adapter": self.start.adapter, "controller": self.start.controller, "mapper": self.start.mapper}
        for name in self.train:
            layer = self.layers()[name]
            pol = layer.to_policy()
            extra = {"selected_on": selected_on, "note": note, "selected_from": str(getattr(self.start, name))}
            if name == "mapper":
                info = dict(pol.meta.get("mapper") or {})
                info.update(target=self.body.name, finetuned_from=self.start.mapper)
                extra["mapper"] = info
            save_policy(pol, stem_dir / name, extra)
            out[name] = str(stem_dir / name)
        return out


class ScratchAgent:
    """The baseline: a 64-64 tanh net from the body's observation vector (scaled into [-1, 1] by the
    env's bounds) to its API command, initialised at random, the output layer small (CleanRL)."""

    kind = "scratch"

    def __init__(self, env, init_std: float = 0.2, seed: int = 0):
        import torch
        from torch import nn
        torch.manual_seed(seed)
        n_in, n_out = env.observation_space.shape[0], env.action_space.shape[0]
        self.net = nn.Sequential(nn.Linear(n_in, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, n_out)).double()
        with torch.no_grad():
            self.net[-1].weight.mul_(0.01)
            self.net[-1].bias.zero_()
        self.log_std = nn.Parameter(torch.full((n_out,), math.log(init_std), dtype=torch.float64))
        self.lo = torch.tensor(env.observation_space.low, dtype=torch.float64)
        self.hi = torch.tensor(env.observation_space.high, dtype=torch.float64)
        self.train = ("policy",)
        self.sync()

    def parameters(self):
        return [self.log_std, *self.net.parameters()]

    def state_dict(self):
        return {"log_std": self.log_std.detach().clone(), "net": self.net.state_dict()}

    def load_state_dict(self, sd):
        import torch
        with torch.no_grad():
            self.log_std.copy_(sd["log_std"])
        self.net.load_state_dict(sd["net"])
        self.sync()

    def sync(self):
        self._w = [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
                   for m in self.net if hasattr(m, "weight")]
        self._lo, self._hi = self.lo.numpy(), self.hi.numpy()
        self.std = np.exp(self.log_std.detach().numpy())

    def act(self, f: dict) -> np.ndarray:
        x = 2 * (f["native"] - self._lo) / (self._hi - self._lo) - 1
        for k, (w, b) in enumerate(self._w):
            x = x @ w + b
            if k < len(self._w) - 1:
                x = np.tanh(x)
        return x

    def reset(self):
        pass

    def features(self, vec, obs):
        return {"native": np.asarray(vec, np.float64)}

    def mean(self, batch):
        x = 2 * (batch["native"] - self.lo) / (self.hi - self.lo) - 1
        return self.net(x)


def _batch(feats: list[dict]) -> dict:
    import torch
    out = {}
    for k in feats[0]:
        if k == "adapted":
            continue
        a = np.stack([f[k] for f in feats])
        out[k] = torch.from_numpy(a) if a.dtype != bool else torch.from_numpy(a)
    return out


def make_env(body):
    from robograft.envs import NavEnv
    return NavEnv(robot=body)


def potential(ep) -> float:
    return -ep.distance_to_target()
