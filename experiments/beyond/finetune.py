"""Fine-tune the migrated pipeline end to end on the target body (issue 23), and learn the body from
scratch with the same RL as the baseline a user would pick instead.

    robograft finetune --to nao [--methods dagger,ppo,scratch] [--train controller] [--steps N]
                       [--report] [--quick]

The starting point is the migrated pipeline as `robograft defaults --to BODY` chose it for the
controller (models/<body>/defaults.json; the geometric adapter and the modelled mapper where the
body has no choice): adapter -> controller -> mapper. Each learned part becomes a torch layer
(learning/layers.py) with its own normalisation held fixed, so the trained part is saved as the
part it was: same family, sizes, fields; a normal model file with `selected_on`.

Methods:
  * **dagger**: the footprint-matched source expert (the Pioneer's defined controller, which on the
    Pioneer given the target's footprint is the fair score's source row) reads the observation the
    target's adapter makes and labels every tick the migrated target visits; the controller copy is
    retrained on the aggregate of all rounds (each net of the combined controller on its own
    behaviour's label: approach on the target's fields, avoid on the ball's). The adapter is not
    retrained: DAgger has no label for it (the Pioneer's own observation of the Nao's world is not a
    thing the target body can see).
  * **ppo**: PPO (CleanRL-style, in torch) whose policy is the pipeline, the parts its layers: the
    Gaussian's mean is mapper(controller(adapter(observation))); `--train` says which parts learn
    (the rest stay frozen), the log-std is learned. The critic is a small net of its own on the
    body's observation vector.
  * **scratch**: the same PPO, env, budget and seeds, with a plain 64-64 tanh policy from the
    body's observation vector to its API command: learning the body from nothing.

Reward: the env's task outcome (robograft/envs.py: +1 success, -1 crash, -0.5 lost, -0.01 a tick)
plus potential-based shaping F = gamma * phi(s') - phi(s) with phi = -(distance of the camera to
the target's face) / 1 m, and phi = 0 at the end of an episode. Shaping of that form leaves the
optimal policies of the task unchanged (Ng, Harada and Russell 1999); it only says "closer is
better" on the ticks between outcomes that are 200-400 ticks apart.

Scenarios: training episodes come from a draw of its own (`combined_train`, generated here with
seed 41 from the combined set's starts, as combined_val/report/fresh are with theirs); every choice
(the DAgger round, the PPO checkpoint) is made on `combined_val`; `--report` measures the chosen
parts on `combined_report` and `combined_fresh`, which nothing chose on.
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from experiments.beyond.finetune_agents import (PARTS, PipelineAgent, ScratchAgent, Start, _batch, make_env, potential,
                                               starting_pipeline)
from experiments.common.evaluate import OUTCOME_HEADER, outcome_row, pct
from services.adapter import BUILTIN as BUILTIN_ADAPTERS

METHODS = ("dagger", "ppo", "scratch")
TRAIN_SET = {"n": 60, "seed": 41, "prefix": "combined-train", "seed0": 10000}


@dataclass(frozen=True)
class FinetuneConfig:
    to: str = "nao"
    """the target body (a declared body's name or a body file)"""
    controller: str = "models/controller-best-env"
    """the migrated controller (its learned copy: DAgger retrains it)"""
    methods: tuple = METHODS
    train: tuple = ("controller",)
    """the parts PPO trains (adapter, controller, mapper)"""
    seed: int = 0
    dagger_iters: int = 4
    dagger_episodes: int = 30
    """training episodes the migrated target drives per DAgger round"""
    dagger_epochs: int = 40
    dagger_lr: float = 1e-3
    steps: int = 60000
    """PPO's budget of environment steps (fine-tune and scratch alike)"""
    rollout: int = 1024
    epochs: int = 4
    minibatch: int = 256
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    lr_finetune: float = 3e-5
    """a working policy moves in small steps (CleanRL's 3e-4 for a random one): at 1e-4 with all three
    parts training, the Nao's pipeline fell from 8/10 to 0/10 on validation in 10 rollouts"""
    lr_scratch: float = 3e-4
    lr_critic: float = 1e-3
    critic_warmup: int = 3
    """fine-tune: rollouts in which only the critic learns (a random critic's advantages would
    push a working policy anywhere); their steps count in the budget"""
    init_std: float = 0.1
    """fine-tune: the exploration noise's first std (normalised command units); the migrated robot
    passes the ball by a few centimetres, and a wider noise turns its successes into crashes"""
    init_std_scratch: float = 0.3
    shaping: float = 1.0
    val_starts: int | None = None
    """first N starts of combined_val (None: all 20)"""
    val_indices: tuple = (0,)
    evals: int = 6
    """evaluations on validation across PPO's budget (the curve's points)"""
    report_indices: tuple = (0, 1, 2, 3, 4)
    fresh_indices: tuple = (0, 1)
    models_dir: str = "models"
    recordings: str = "recordings/finetune"


def quick(cfg: FinetuneConfig) -> FinetuneConfig:
    """A smoke run of every stage in seconds (tests): a few episodes, one PPO rollout each."""
    return replace(cfg, dagger_iters=1, dagger_episodes=1, dagger_epochs=2, steps=256, rollout=128, minibatch=64,
                   critic_warmup=1, val_starts=1, val_indices=(0,), evals=2)


# ---- scenarios -----------------------------------------------------------------------------------
def train_scenarios():
    from sim.scenario import parse
    from sim.scenarios.generate import combined_moved
    t = TRAIN_SET
    return parse({"scenarios": combined_moved(t["n"], t["seed"], t["prefix"], t["seed0"])}, "combined_train")


def val_tasks(cfg: FinetuneConfig) -> list:
    from sim import scenario
    return [(s, i) for s in scenario.load("combined_val")[:cfg.val_starts] for i in cfg.val_indices]


# ---- evaluation on validation (in-process, the env's episodes) ------------------------------------
def run_episodes(agent, env, tasks, progress: str | None = None) -> list[dict]:
    """Deterministic episodes (the Gaussian's mean) of `agent` on (scenario, index) tasks."""
    from tqdm import tqdm
    out = []
    for sc, i in tqdm(tasks, desc=progress, disable=progress is None, file=sys.stderr, leave=False, unit="ep"):
        vec, info = env.reset(options={"scenario": sc, "index": i})
        agent.reset()
        done = False
        while not done:
            vec, _, term, trunc, info = env.step(agent.act(agent.features(vec, info["obs"])))
            done = term or trunc
        ep = env.episode
        out.append({"scenario": sc.name, "index": i, "outcome": info["outcome"], "ticks": info["tick"],
                    "time_s": ep.success_t if ep.success_t is not None else info["t"],
                    "crash_with": info.get("crash_with")})
    return out


def rate(eps: list[dict]) -> dict:
    from robograft.evaluation import wilson
    k, n = sum(e["outcome"] == "success" for e in eps), len(eps)
    lo, hi = wilson(k, n)
    return {"successes": k, "episodes": n, "rate": k / n if n else 0.0, "ci95": [round(lo, 4), round(hi, 4)]}


# ---- DAgger --------------------------------------------------------------------------------------
def expert_labels(agent: PipelineAgent, adapted: dict) -> list[np.ndarray]:
    """The footprint-matched source expert's decision on the adapted observation, split per net of
    the controller where its nets are the combined behaviour's (approach reads the target, avoid the
    ball): each net learns its own behaviour's label; otherwise one label for the whole."""
    from services.controller import ControllerConfig, approach, avoid
    cfg = ControllerConfig()
    nets = agent.controller.nets
    objs = [{f.partition(".")[0] for f in n.input_fields} for n in nets]
    if agent.controller.composite == "sum" and objs == [{"target"}, {"obstacle"}]:
        return [np.array(approach(adapted["target"], cfg)), np.array(avoid(adapted["obstacle"], cfg))]
    f1, t1 = approach(adapted["target"], cfg)
    f2, t2 = avoid(adapted["obstacle"], cfg)
    return [np.array([f1 + f2, t1 + t2])]


def dagger(cfg: FinetuneConfig, start: Start, log) -> dict:
    import torch
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    agent = PipelineAgent(start, train=("controller",), init_std=cfg.init_std)
    env = make_env(start.body)
    train = train_scenarios()
    vt = val_tasks(cfg)
    ck = Path(cfg.recordings) / start.body.name / "dagger"
    ck.mkdir(parents=True, exist_ok=True)
    X, Ys = [], None
    steps, curve, states = 0, [], []
    opt = torch.optim.Adam(agent.controller.parameters(), lr=cfg.dagger_lr)
    for it in range(cfg.dagger_iters + 1):
        v = rate(run_episodes(agent, env, vt, progress=f"dagger round {it}: validation"))
        curve.append({"round": it, "env_steps": steps, **v})
        states.append(agent.state_dict())
        torch.save(agent.state_dict(), ck / f"round-{it}.pt")
        log(f"dagger round {it}: {steps} env steps, validation {v['successes']}/{v['episodes']}")
        if it == cfg.dagger_iters:
            break
        for k in range(cfg.dagger_episodes):
            sc = train[int(rng.integers(len(train)))]
            vec, info = env.reset(options={"scenario": sc, "index": int(rng.integers(1000))})
            agent.reset()
            done = False
            while not done:
                f = agent.features(vec, info["obs"])
                labels = expert_labels(agent, f["adapted"])
                X.append(f["p"])
                Ys = [[] for _ in labels] if Ys is None else Ys
                for y, lab in zip(Ys, labels):
                    y.append(lab)
                vec, _, term, trunc, info = env.step(agent.act(f))
                steps += 1
                done = term or trunc
        Xt = torch.from_numpy(np.stack(X))
        Yt = [torch.from_numpy(np.stack(y)) for y in Ys]
        n = len(Xt)
        for _ in range(cfg.dagger_epochs):
            perm = torch.from_numpy(rng.permutation(n))
            for b in range(0, n, cfg.minibatch):
                idx = perm[b:b + cfg.minibatch]
                outs = agent.controller.part_outputs(Xt[idx]) if len(Yt) > 1 else [agent.controller(Xt[idx])]
                loss = sum(((o - y[idx]) ** 2).mean() for o, y in zip(outs, Yt))
                opt.zero_grad()
                loss.backward()
                opt.step()
        agent.sync()
        log(f"dagger round {it + 1}: aggregate {n} labelled ticks, loss {float(loss.detach()):.4f}")
    best = max(range(len(curve)), key=lambda i: (curve[i]["successes"], i))
    agent.load_state_dict(states[best])
    return {"agent": agent, "curve": curve, "chosen": best, "env_steps": steps, "labelled_ticks": len(X)}


# ---- PPO -----------------------------------------------------------------------------------------
def ppo(cfg: FinetuneConfig, agent, env, lr: float, tag: str, log) -> dict:
    """CleanRL's PPO (one env, GAE, clipped surrogate) on `agent`'s Gaussian; validation at `evals`
    points across the budget; the best checkpoint on validation is kept (ties: the latest, which has
    learned from more of the body's experience)."""
    import torch
    from torch import nn
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    n_obs = env.observation_space.shape[0]
    critic = nn.Sequential(nn.Linear(n_obs, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1)).double()
    lo = torch.tensor(env.observation_space.low, dtype=torch.float64)
    hi = torch.tensor(env.observation_space.high, dtype=torch.float64)
    value = lambda b: critic(2 * (b["native"] - lo) / (hi - lo) - 1).squeeze(-1)  # noqa: E731
    opt_a = torch.optim.Adam(agent.parameters(), lr=lr)
    opt_c = torch.optim.Adam(critic.parameters(), lr=cfg.lr_critic)
    train = train_scenarios()
    vt = val_tasks(cfg)
    ck = Path(cfg.recordings) / agent_body(agent, env) / tag
    ck.mkdir(parents=True, exist_ok=True)
    every = max(cfg.rollout, cfg.steps // max(cfg.evals, 1))
    curve, states = [], []

    val_env = make_env(env.body)  # validation episodes must not end the training episode under way

    def evaluate(steps):
        v = rate(run_episodes(agent, val_env, vt, progress=f"{tag}: validation at {steps} steps"))
        curve.append({"env_steps": steps, **v})
        states.append(agent.state_dict())
        torch.save({"agent": agent.state_dict(), "critic": critic.state_dict()}, ck / f"steps-{steps}.pt")
        log(f"{tag}: {steps} env steps, validation {v['successes']}/{v['episodes']}")

    evaluate(0)
    steps, rollouts, next_eval, episodes, outcomes = 0, 0, every, 0, {}

    def new_episode():
        sc = train[int(rng.integers(len(train)))]
        vec, info = env.reset(options={"scenario": sc, "index": int(rng.integers(1000))})
        agent.reset()
        return vec, info, potential(env.episode)

    vec, info, phi = new_episode()
    while steps < cfg.steps:
        feats, acts, logps, rews, dones, vals = [], [], [], [], [], []
        for _ in range(min(cfg.rollout, cfg.steps - steps)):
            f = agent.features(vec, info["obs"])
            mu, std = agent.act(f), agent.std
            a = mu + std * rng.standard_normal(mu.shape)
            logp = float(np.sum(-0.5 * ((a - mu) / std) ** 2 - np.log(std) - 0.5 * math.log(2 * math.pi)))
            with torch.no_grad():
                v = value({"native": torch.from_numpy(f["native"][None])})[0]
            vec, r, term, trunc, info = env.step(a)
            steps += 1
            done = term or trunc
            phi2 = 0.0 if done else potential(env.episode)
            r += cfg.shaping * (cfg.gamma * phi2 - phi)
            phi = phi2
            f.pop("adapted", None)
            feats.append(f)
            acts.append(a)
            logps.append(logp)
            rews.append(r)
            dones.append(done)
            vals.append(v)
            if done:
                episodes += 1
                outcomes[info["outcome"]] = outcomes.get(info["outcome"], 0) + 1
                vec, info, phi = new_episode()
        with torch.no_grad():  # the critic reads the body's own vector: no adapter tick is spent on it
            last_v = value({"native": torch.from_numpy(np.asarray(vec, np.float64)[None])})[0]
        T = len(rews)
        adv = torch.zeros(T, dtype=torch.float64)
        gae = 0.0
        for t in reversed(range(T)):
            nv = last_v if t == T - 1 else vals[t + 1]
            nonterm = 0.0 if dones[t] else 1.0
            delta = rews[t] + cfg.gamma * nv * nonterm - vals[t]
            gae = delta + cfg.gamma * cfg.lam * nonterm * gae
            adv[t] = gae
        V = torch.stack(vals)
        ret = adv + V
        B = _batch(feats)
        A = torch.from_numpy(np.stack(acts))
        LP = torch.tensor(logps, dtype=torch.float64)
        policy_learns = not (tag != "scratch" and rollouts < cfg.critic_warmup)
        for _ in range(cfg.epochs):
            perm = torch.from_numpy(rng.permutation(T))
            for s in range(0, T, cfg.minibatch):
                idx = perm[s:s + cfg.minibatch]
                mb = {k: v[idx] for k, v in B.items()}
                vloss = 0.5 * ((value(mb) - ret[idx]) ** 2).mean()
                opt_c.zero_grad()
                vloss.backward()
                nn.utils.clip_grad_norm_(critic.parameters(), 0.5)
                opt_c.step()
                if not policy_learns:
                    continue
                mu = agent.mean(mb)
                dist = torch.distributions.Normal(mu, agent.log_std.exp())
                ratio = (dist.log_prob(A[idx]).sum(-1) - LP[idx]).exp()
                a_n = adv[idx]
                a_n = (a_n - a_n.mean()) / (a_n.std() + 1e-8)
                ploss = torch.max(-a_n * ratio, -a_n * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
                opt_a.zero_grad()
                ploss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                opt_a.step()
        agent.sync()
        rollouts += 1
        log(f"{tag}: {steps}/{cfg.steps} steps, {episodes} episodes {outcomes}, std "
            f"{[round(float(x), 3) for x in agent.std]}")
        if steps >= next_eval or steps >= cfg.steps:
            evaluate(steps)
            next_eval += every
    best = max(range(len(curve)), key=lambda i: (curve[i]["successes"], i))
    agent.load_state_dict(states[best])
    return {"agent": agent, "curve": curve, "chosen": best, "env_steps": steps, "episodes": episodes,
            "outcomes": outcomes}


def agent_body(agent, env) -> str:
    return env.body.name


# ---- the run -------------------------------------------------------------------------------------
def selected_on(cfg: FinetuneConfig, method: str, res: dict) -> dict:
    from sim import scenario
    from sim.episode import episode_seed
    val = scenario.load("combined_val")[:cfg.val_starts]
    starts = [s.name for s in val]
    key = "round" if method == "dagger" else "env_steps"
    return {"what": f"closed-loop success on validation starts and seeds of every {method} checkpoint "
                    "(experiments/beyond/finetune.py); the best, ties to the latest",
            "scenarios": "combined_val", "starts": starts, "indices": list(cfg.val_indices),
            "episode_seeds": [episode_seed(sc, i) for sc in val for i in cfg.val_indices],
            "candidates": {f"{key} {c[key]}": {k: c[k] for k in ("successes", "episodes", "ci95")} for c in res["curve"]},
            "chosen": f"{key} {res['curve'][res['chosen']][key]}",
            "trained_on": f"combined_train (sim.scenarios.generate.combined_moved{tuple(TRAIN_SET.values())})",
            "env_steps": res["env_steps"], "seed": cfg.seed,
            "never_used_for": "any reported rate (combined_report, combined_fresh)"}


def run(cfg: FinetuneConfig, log=None) -> dict:
    import torch
    torch.set_num_threads(1)
    import cv2
    cv2.setNumThreads(1)
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    start = starting_pipeline(cfg.to, cfg.controller)
    body = start.body.name
    log(f"finetune --to {body}: start = adapter {start.adapter}, controller {start.controller}, mapper "
        f"{start.mapper} ({start.chosen_by})")
    out_models = Path(cfg.models_dir) / body / "finetune"
    res = {"config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
           "start": {"adapter": start.adapter, "controller": start.controller, "mapper": start.mapper,
                     "chosen_by": start.chosen_by}, "methods": {}}
    before = PipelineAgent(start, train=PARTS if start.adapter not in BUILTIN_ADAPTERS else
                           ("controller", "mapper"))
    for method in cfg.methods:
        t0 = time.monotonic()
        if method == "dagger":
            r = dagger(cfg, start, log)
        elif method == "ppo":
            agent = PipelineAgent(start, train=cfg.train, init_std=cfg.init_std)
            r = ppo(cfg, agent, make_env(start.body), cfg.lr_finetune, "ppo", log)
        elif method == "scratch":
            env = make_env(start.body)
            r = ppo(cfg, ScratchAgent(env, cfg.init_std_scratch, cfg.seed), env, cfg.lr_scratch, "scratch", log)
        else:
            raise ValueError(f"--methods: {method!r} is not one of {', '.join(METHODS)}")
        agent = r.pop("agent")
        sel = selected_on(cfg, method, r)
        entry = {k: v for k, v in r.items()} | {"wall_s": round(time.monotonic() - t0, 1), "selected_on": sel}
        if isinstance(agent, PipelineAgent):
            note = (f"robograft finetune --to {body}: {method} from adapter {start.adapter}, controller "
                    f"{start.controller}, mapper {start.mapper}")
            entry["parts"] = agent.save(out_models / method, sel, note)
            entry["moved"] = moved_parts(before, agent)
        else:
            import torch as _t
            d = out_models / method
            d.mkdir(parents=True, exist_ok=True)
            _t.save(agent.state_dict(), d / "policy.pt")
            entry["policy"] = str(d / "policy.pt")
        res["methods"][method] = entry
    return res


def moved_parts(before: PipelineAgent, after: PipelineAgent) -> dict:
    from learning.layers import moved
    out = {}
    for name in PARTS:
        a, b = before.layers()[name], after.layers()[name]
        if a is None:
            out[name] = None
            continue
        m = moved(a.to_policy(dtype=np.float64), b.to_policy(dtype=np.float64))
        out[name] = {"relative": round(m["relative"], 5), "trained": name in after.train}
    return out


# ---- report --------------------------------------------------------------------------------------
def report(cfg: FinetuneConfig, res: dict, jobs: int = 1, log=None) -> dict:
    """The chosen parts of each method on report starts (combined_report, combined_fresh), beside
    the migrated pipeline before fine-tuning and the footprint-matched source, with retention."""
    from experiments.common.evaluate import Row, plan, retention, row_summary, run_row
    from sim.bodies import SOURCE
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    body = res["start"]
    target = Path(cfg.to).stem
    out = {}
    for set_name, indices in (("combined_report", cfg.report_indices), ("combined_fresh", cfg.fresh_indices)):
        if not indices:
            continue
        tasks = plan(set_name, indices)
        rows = {}
        matched = run_row(Row(SOURCE, cfg.controller, footprint_of=target), tasks, jobs=jobs,
                          desc=f"{set_name}: source, target's footprint")
        rows["source, target's footprint"] = {"row": f"Pioneer with the {target}'s footprint", **row_summary(matched)}
        specs = {"before": body}
        for m, e in res["methods"].items():
            if "parts" in e:
                specs[m] = e["parts"]
        for name, p in specs.items():
            eps = run_row(Row(target, p["controller"], adapter=p["adapter"], mapper=p["mapper"]), tasks, jobs=jobs,
                          desc=f"{set_name}: {name}")
            rows[name] = {"row": name, "parts": p, **row_summary(eps), "retention": retention(matched, eps)}
            log(f"{set_name} {name}: {rows[name]['successes']}/{rows[name]['episodes']}")
        if "scratch" in res["methods"]:
            eps = scratch_episodes(cfg, res["methods"]["scratch"]["policy"], tasks)
            rows["scratch"] = {"row": "scratch", **row_summary(eps), "retention": retention(matched, eps)}
            log(f"{set_name} scratch: {rows['scratch']['successes']}/{rows['scratch']['episodes']}")
        out[set_name] = {"indices": list(indices), "episodes_a_row": len(tasks), "rows": rows}
    return out


def scratch_episodes(cfg: FinetuneConfig, policy_pt: str, tasks: list) -> list[dict]:
    import torch

    from sim.scenario import parse
    from sim.bodies import load_body
    body = load_body(cfg.to)
    env = make_env(body)
    agent = ScratchAgent(env, cfg.init_std_scratch, cfg.seed)
    agent.load_state_dict(torch.load(policy_pt, weights_only=True))
    return run_episodes(agent, env, [(parse({"scenarios": [sc]})[0], i) for sc, i in tasks],
                        progress="report: scratch")


# ---- the page ------------------------------------------------------------------------------------
def plot_curves(res_by_body: dict, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(res_by_body), figsize=(6 * len(res_by_body), 4), squeeze=False)
    for ax, (body, res) in zip(axes[0], res_by_body.items()):
        for m, e in res["methods"].items():
            xs = [c["env_steps"] for c in e["curve"]]
            ys = [100 * c["rate"] for c in e["curve"]]
            lo = [100 * c["ci95"][0] for c in e["curve"]]
            hi = [100 * c["ci95"][1] for c in e["curve"]]
            ax.plot(xs, ys, marker="o", label={"dagger": "DAgger (fine-tune)", "ppo": "PPO fine-tune",
                                               "scratch": "PPO from scratch"}[m])
            ax.fill_between(xs, lo, hi, alpha=0.15)
        ax.set_title(f"{body}: success on validation starts")
        ax.set_xlabel("environment steps on the target body")
        ax.set_ylabel("success (%)")
        ax.set_ylim(0, 100)
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def cmd_finetune(args) -> int:
    methods = tuple(m for m in args.methods.split(",") if m)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise SystemExit(f"finetune --methods {args.methods}: {bad} not among {', '.join(METHODS)}")
    train = tuple(p for p in args.train.split(",") if p)
    bad = [p for p in train if p not in PARTS]
    if bad or not train:
        raise SystemExit(f"finetune --train {args.train}: {bad or 'nothing'} not parts of the pipeline; choose from "
                         f"{', '.join(PARTS)}")
    cfg = FinetuneConfig(to=args.to, controller=args.controller, methods=methods, train=train, seed=args.seed,
                         models_dir=args.models_dir, recordings=args.recordings,
                         report_indices=tuple(range(args.episodes_per_start)),
                         fresh_indices=tuple(range(args.fresh_episodes_per_start)))
    for k in ("steps", "val_starts", "dagger_iters", "dagger_episodes", "evals"):
        if getattr(args, k) is not None:
            cfg = replace(cfg, **{k: getattr(args, k)})
    if args.quick:
        cfg = quick(cfg)
    out = Path(args.out_dir)
    if args.render:
        results = {p.stem.removeprefix("finetune-"): json.loads(p.read_text()) for p in sorted(out.glob("finetune-*.json"))}
        if not results:
            raise SystemExit(f"finetune --render: no finetune-<body>.json in {out}")
        plot_curves(results, out / "figures" / "finetune.png")
        print(write_doc(results, out / "finetune.md").read_text())
        return 0
    body = Path(args.to).stem
    stem = out / f"finetune-{body}"
    out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        # the report again, on the episodes asked for, of the parts a run chose (its json)
        res = json.loads(stem.with_suffix(".json").read_text())
        if res["config"]["to"] != args.to or res["config"]["controller"] != cfg.controller:
            raise SystemExit(f"finetune --report-only: {stem}.json is a run of --to {res['config']['to']} with "
                             f"{res['config']['controller']}, not --to {args.to} with {cfg.controller}")
        # a set asked for is measured again; a set not asked for (0 episodes a start) keeps its rows
        res["report"] = {**(res.get("report") or {}), **report(replace(cfg, seed=res["config"]["seed"]), res, jobs=args.jobs)}
        stem.with_suffix(".json").write_text(json.dumps(res, indent=1, default=str) + "\n")
        print(f"wrote the report into {stem}.json", file=sys.stderr)
        return 0
    res = run(cfg)
    # written before the report's episodes: a report cut short leaves the training's results
    stem.with_suffix(".json").write_text(json.dumps(res, indent=1, default=str) + "\n")
    png = plot_curves({body: res}, out / "figures" / f"finetune-{body}.png")
    if args.report:
        res["report"] = report(cfg, res, jobs=args.jobs)
        stem.with_suffix(".json").write_text(json.dumps(res, indent=1, default=str) + "\n")
    for m, e in res["methods"].items():
        c = e["curve"][e["chosen"]]
        print(f"{m}: chosen at {c['env_steps']} env steps, validation {c['successes']}/{c['episodes']}"
              + (f"; parts {e['parts']}" if "parts" in e else f"; policy {e['policy']}"))
    print(f"wrote {stem}.json and {png}", file=sys.stderr)
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("finetune", help="fine-tune the migrated pipeline on the target body (DAgger, PPO), and "
                                        "PPO from scratch as the baseline")
    p.add_argument("--to", default="nao", help="the target body: a declared body's name or a body file")
    p.add_argument("--controller", default=FinetuneConfig.controller, help="the migrated learned controller (models/NAME)")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, of {', '.join(METHODS)}")
    p.add_argument("--train", default="controller", help=f"the parts PPO trains, comma-separated, of {', '.join(PARTS)}")
    p.add_argument("--steps", type=int, default=None, help=f"PPO's environment steps (default {FinetuneConfig.steps})")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (torch, scenario draws, action noise)")
    p.add_argument("--val-starts", type=int, default=None, help="only the first N starts of combined_val for the "
                                                               "choices (default all 20)")
    p.add_argument("--dagger-iters", type=int, default=None, help=f"DAgger rounds (default {FinetuneConfig.dagger_iters})")
    p.add_argument("--dagger-episodes", type=int, default=None,
                   help=f"training episodes a DAgger round (default {FinetuneConfig.dagger_episodes})")
    p.add_argument("--evals", type=int, default=None, help=f"validations across PPO's budget (default {FinetuneConfig.evals})")
    p.add_argument("--episodes-per-start", type=int, default=5, help="--report: seeded episodes of each combined_report start")
    p.add_argument("--fresh-episodes-per-start", type=int, default=2,
                   help="--report: seeded episodes of each combined_fresh start (0: not measured)")
    p.add_argument("--report", action="store_true", help="also measure the chosen parts on combined_report and "
                                                         "combined_fresh (no choice used them)")
    p.add_argument("--report-only", action="store_true", help="only --report's episodes, of the parts the run in "
                                                              "--out-dir's finetune-<body>.json chose")
    p.add_argument("--quick", action="store_true", help="every stage on a few episodes (a smoke run)")
    p.add_argument("--render", action="store_true", help="only write finetune.md and figures/finetune.png again from "
                                                         "the finetune-<body>.json files of --out-dir (no episodes)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes for --report's episodes")
    p.add_argument("--models-dir", default="models", help="where models/<body>/finetune/<method>/ are written "
                                                         "(the starting pipeline is read from models/)")
    p.add_argument("--recordings", default="recordings/finetune", help="where the checkpoints go")
    p.add_argument("--out-dir", default="docs", help="where finetune-<body>.json and figures/finetune-<body>.png go")
    p.set_defaults(fn=cmd_finetune)


# ---- docs/finetune.md ------------------------------------------------------------------------------
THESIS_NAO = {"rate": 0.78, "runs": 23, "what": "thesis table 5.4: the Nao with the learned controller, learned mapper"}
LABELS = {"source, target's footprint": "Pioneer with the target's footprint (fair score's source)",
          "before": "migrated pipeline, before fine-tuning", "dagger": "DAgger fine-tune", "ppo": "PPO fine-tune",
          "scratch": "PPO from scratch"}


def _target(rate: float) -> str:
    return "met" if rate >= 0.95 else f"missed by {100 * (0.95 - rate):.1f} points"


def first_reaching(curve: list[dict], level: float):
    """The env steps of the first validation point at or above `level` (None: never)."""
    return next((c["env_steps"] for c in curve if c["rate"] >= level - 1e-12), None)


def write_doc(results: dict, path: Path) -> Path:
    """docs/finetune.md from the runs' results (finetune-<body>.json), numbers only from them."""
    w = []
    w.append("# Fine-tuning the migrated pipeline on the target body (issue 23)\n")
    w.append("Generated by `robograft finetune --render` from " + ", ".join(f"`finetune-{b}.json`" for b in results)
             + " (`robograft finetune --to BODY ... --report`, experiments/beyond/finetune.py). Every choice (the DAgger "
             "round, the PPO checkpoint) was made on `combined_val` starts; the rates below are on `combined_report` "
             "(and `combined_fresh` where measured), which no choice used. Training episodes come from "
             f"`combined_train`, a draw of its own (`combined_moved{tuple(TRAIN_SET.values())}`). In-process, the "
             "services' cores (experiments/common/evaluate.py's rows), one worker.\n")
    w.append("![success against environment steps](figures/finetune.png)\n")
    w.append("## Method\n")
    w.append("* **DAgger**: the migrated target drives training episodes; on every tick the footprint-matched source "
             "expert (the Pioneer's defined controller, the expert of the fair score's source row) reads the observation "
             "the target's own adapter made and gives its decision. The learned controller's two nets are retrained on "
             "the aggregate of every round, each on its own behaviour's part of the label (approach on the target's "
             "fields, avoid on the ball's), from the weights they had. The adapter and mapper are not retrained: DAgger "
             "has no label for them.")
    w.append("* **PPO fine-tune**: the policy's mean is mapper(controller(adapter(observation))), the parts as torch "
             "layers (learning/layers.py) with their normalisation fixed; `--train` says which learn. Where the adapter "
             "learns, an object the Pioneer's hold rule shows as held is a constant of the episode's history, not of "
             "the weights. The critic is its own 64-64 net on the body's observation vector; in the first rollouts "
             "(`critic_warmup`) only the critic learns, and those steps count in the budget.")
    w.append("* **PPO from scratch**: the same PPO, env, budget, seeds, reward and validation, with a 64-64 tanh policy "
             "from the body's observation vector to its API command.")
    w.append("* **Reward**: the env's outcome reward plus potential-based shaping on the camera's distance to the "
             "target's face (zero at an episode's end), which leaves the task's optimal policies unchanged.")
    w.append("* **Choices**: every DAgger round and PPO checkpoint is validated; the best validation success is kept, "
             "ties to the latest. The validation points are also the curves below and in the figure.\n")
    for body, res in results.items():
        cfg, st = res["config"], res["start"]
        w.append(f"\n## {body.capitalize()}\n")
        w.append(f"Start (the migrated pipeline, {st['chosen_by']}): adapter `{st['adapter']}`, controller "
                 f"`{st['controller']}`, mapper `{st['mapper']}`. Seed {cfg['seed']}; PPO trains "
                 f"`{','.join(cfg['train'])}`; budget {cfg['steps']} environment steps for PPO fine-tune and for PPO "
                 f"from scratch alike; DAgger {cfg['dagger_iters']} rounds of {cfg['dagger_episodes']} episodes. "
                 f"Validation: the first {cfg['val_starts'] or 20} starts of combined_val, episodes "
                 f"{cfg['val_indices']} ({res['methods'][next(iter(res['methods']))]['curve'][0]['episodes']} episodes "
                 "a point).\n")
        for set_name, rep in (res.get("report") or {}).items():
            w.append(f"\n### {set_name}: episodes {rep['indices']} of each start ({rep['episodes_a_row']} a row)\n")
            w.extend(OUTCOME_HEADER)
            for name, r in rep["rows"].items():
                w.append(outcome_row(LABELS.get(name, name), r))
            if body == "nao" and set_name == "combined_report":
                w.append(f"| {THESIS_NAO['what']} (quoted, not measured here) | {pct(THESIS_NAO['rate'])} "
                         f"({THESIS_NAO['runs']} runs) | - | - | - | - | - | - | - |")
            before = rep["rows"]["before"]["rate"]
            for name in ("dagger", "ppo", "scratch"):
                if name in rep["rows"]:
                    r = rep["rows"][name]
                    w.append(f"\n{LABELS[name]}: {100 * (r['rate'] - before):+.1f} points against the migrated pipeline; "
                             f"the 95 % target is {_target(r['rate'])}"
                             f", Wilson lower bound {pct(r['ci95'][0])} (target: above 90 % at 200+ episodes; "
                             f"{r['episodes']} measured).")
        n_val = res["methods"][next(iter(res["methods"]))]["curve"][0]["episodes"]
        w.append(f"\n### Success against environment steps (validation, {body})\n")
        w.append(f"A point is {n_val} validation episodes: one episode moves it by {100 / n_val:.0f} points, so a "
                 "choice between points a few episodes apart is a choice within the noise.\n")
        w.append("| method | env steps: validation success |")
        w.append("|---|---|")
        for m, e in res["methods"].items():
            pts = ", ".join(f"{c['env_steps']}: {c['successes']}/{c['episodes']}" for c in e["curve"])
            w.append(f"| {LABELS[m]} | {pts} (chosen: {e['selected_on']['chosen']}) |")
        ms = res["methods"]
        if "ppo" in ms and "scratch" in ms:
            v0 = ms["ppo"]["curve"][0]["rate"]
            level = v0 + 0.10
            ft, sc = first_reaching(ms["ppo"]["curve"], level), first_reaching(ms["scratch"]["curve"], level)
            dg = first_reaching(ms["dagger"]["curve"], level) if "dagger" in ms else None
            if level > 1.0:
                w.append(f"\nSample efficiency: the migrated pipeline validates at {pct(v0)}; +10 points is above "
                         "100 %, so no method can show the target's sample efficiency on these validation episodes.")
            else:
                w.append(f"\nSample efficiency: the migrated pipeline validates at {pct(v0)}; the bar is {pct(level)} "
                     "(+10 points). " + (f"PPO fine-tune reached it at {ft} steps" if ft is not None else
                                         f"PPO fine-tune did not reach it in {ms['ppo']['env_steps']} steps")
                     + "; " + (f"DAgger at {dg} steps" if dg is not None else "DAgger did not")
                     + "; " + (f"PPO from scratch at {sc} steps." if sc is not None else
                               f"PPO from scratch did not reach it in its {ms['scratch']['env_steps']} steps "
                               f"(best {pct(max(c['rate'] for c in ms['scratch']['curve']))}); its curve is above."))
            rep = (res.get("report") or {}).get("combined_report")
            for m, at in (("dagger", dg), ("ppo", ft)):
                if at is not None and rep and m in rep["rows"] and rep["rows"][m]["rate"] < rep["rows"]["before"]["rate"] + 0.10:
                    w.append(f" On report starts {LABELS[m]} is {100 * (rep['rows'][m]['rate'] - rep['rows']['before']['rate']):+.1f} "
                             "points against the migrated pipeline: its validation point does not carry to the report "
                             "set, so the +10-point bar is not met there.")
            if level <= 1.0 and ft is not None and sc is not None:
                w.append(f" Ratio fine-tune / scratch: {ft / sc:.2f} (target at most 0.1)." if sc else "")
        w.append(f"\n### Which parts moved ({body})\n")
        w.append("Relative change of each part's weights, ||after - before|| / ||before|| over all its weights; "
                 "\"frozen\" parts were not trained by that method.\n")
        w.append("| method | adapter | controller | mapper |")
        w.append("|---|---|---|---|")
        for m, e in ms.items():
            if "moved" not in e:
                continue
            cells = []
            for part in PARTS:
                mv = e["moved"].get(part)
                cells.append("- (no weights: geometric/modelled)" if mv is None and part == "adapter" else
                             "-" if mv is None else (f"{100 * mv['relative']:.2f} %" if mv["trained"] else "frozen"))
            w.append(f"| {LABELS[m]} | " + " | ".join(cells) + " |")
        w.append("\nWall time: " + ", ".join(f"{LABELS[m]} {e['wall_s']:.0f} s" for m, e in ms.items()) + ".")
        missing = [n for n in ("combined_report", "combined_fresh") if n not in (res.get("report") or {})]
        if missing:
            w.append(f"\nNot measured in this run: {', '.join(missing)} (`--report`, `--fresh-episodes-per-start`).")
    path.write_text("\n".join(w) + "\n")
    return path
