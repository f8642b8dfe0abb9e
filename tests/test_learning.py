"""learning/: the net families learn what they should, deterministically, and survive disk.

Thresholds are MSE in raw output units. The smooth problem's targets have variance ~0.27 (mean
over the two outputs, test demonstrations); every family is held to < 0.01 (< 4% of it). Over
seeds 0-3 the nets reached 2e-4 .. 2.1e-3 (ESN-50: 2.7e-4 .. 1.2e-3), so the bound is
~5x above the worst run seen and not flaky, and far below what a net that learned nothing gets.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from learning import esn
from learning.data import Normalization, split_demos, stack
from learning.nets import MODULES
from learning.plots import plot_curves
from learning.policy import FieldMismatch, load_policy, save_policy
from learning.train import TrainConfig, train_policy

IN = ["target.x", "target.size"]
OUT = ["forward", "turn"]
SMOOTH_MSE = 0.01
FAST = {"ffnn": dict(epochs=20), "mffnn": dict(epochs=20), "rnn": dict(epochs=20),
        "esn": dict(epochs=10, hidden=50)}
FAMILIES = list(FAST)


def smooth_demos(n: int, seed: int, first: int = 0, T: int = 100) -> list[dict]:
    """Smooth input trajectories (sums of sinusoids) through y1 = 0.5 sin(2 x0) + 0.3 x1,
    y2 = tanh(x0 - x1): a memoryless function every family can represent."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None, None] * 0.1
    demos = []
    for i in range(n):
        f, ph, a = (rng.uniform(0.3, 1.5, (3, 2)), rng.uniform(0, 2 * np.pi, (3, 2)),
                    rng.uniform(0.3, 0.6, (3, 2)))
        X = (a * np.sin(t * f + ph)).sum(1)
        Y = np.stack([0.5 * np.sin(2 * X[:, 0]) + 0.3 * X[:, 1], np.tanh(X[:, 0] - X[:, 1])], 1)
        demos.append({"demo": first + i, "X": X, "Y": Y})
    return demos


def delay_demos(n: int, seed: int, delay: int, first: int = 0, T: int = 100) -> list[dict]:
    """White-noise input, target = the input ``delay`` steps ago (0 before): only a net with
    memory can beat predicting the mean, since y(t) is independent of x(t)."""
    rng = np.random.default_rng(seed)
    demos = []
    for i in range(n):
        X = rng.uniform(-1, 1, (T, 1))
        Y = np.zeros((T, 1))
        Y[delay:] = X[:-delay]
        demos.append({"demo": first + i, "X": X, "Y": Y})
    return demos


TRAIN, TEST = smooth_demos(6, seed=1), smooth_demos(2, seed=2, first=100)


def train(family: str, seed: int = 0, train_demos=TRAIN, test_demos=TEST, **kw):
    cfg = TrainConfig(family=family, seed=seed, progress=False, **{**FAST[family], **kw})
    return train_policy(train_demos, test_demos, input_fields=IN, output_fields=OUT, config=cfg)


@pytest.fixture(scope="module")
def trained():
    return {f: train(f) for f in FAMILIES}


def test_smooth_target_variance_is_what_the_thresholds_assume():
    assert 0.2 < stack(TEST)[1].var(0).mean() < 0.35


@pytest.mark.parametrize("family", FAMILIES)
def test_family_learns_a_smooth_function(trained, family):
    res = trained[family]
    p = res.policy
    assert p.meta["test_mse"] < SMOOTH_MSE, p.meta["test_mse"]
    assert p.meta["train_mse"] < SMOOTH_MSE
    # The error recorded for the kept epoch is the error the saved policy actually makes.
    washout = p.arch.get("washout", 0)
    err = np.mean([(p.run(d["X"])[washout:] - d["Y"][washout:]) ** 2 for d in TEST])
    assert err == pytest.approx(p.meta["test_mse"], rel=1e-4)


@pytest.mark.parametrize("family", ["ffnn", "mffnn", "rnn"])
def test_kept_weights_are_those_of_the_lowest_test_error_epoch(trained, family):
    res = trained[family]
    assert res.selected_on == "test"
    assert res.best_epoch == int(np.argmin(res.history["test"]))
    assert res.policy.meta["test_mse"] == min(res.history["test"])
    assert len(res.history["train"]) == len(res.history["test"]) == FAST[family]["epochs"] + 1


def test_rnn_learns_what_needs_memory_and_ffnn_cannot():
    tr, te = delay_demos(6, seed=1, delay=1), delay_demos(2, seed=2, delay=1, first=100)
    var = stack(te)[1].var()  # ~0.34: the error of the best memoryless prediction
    fields = dict(input_fields=["u"], output_fields=["u_prev"])
    rnn = train_policy(tr, te, **fields, config=TrainConfig("rnn", epochs=20, progress=False))
    ffnn = train_policy(tr, te, **fields, config=TrainConfig("ffnn", epochs=20, progress=False))
    # Reached: RNN 8e-4, FFNN 0.345.
    assert rnn.policy.meta["test_mse"] < 0.02
    assert ffnn.policy.meta["test_mse"] > 0.7 * var
    assert rnn.policy.meta["test_mse"] < 0.1 * ffnn.policy.meta["test_mse"]


def test_esn_annealing_lowers_the_training_error():
    # The thesis's noise (std 0.9 * 0.99^t on every weight) is large against a reservoir with
    # spectral radius 0.9; it improves a small reservoir reliably (seeds 0-4: best/start
    # 0.52-0.80 over 200 epochs) and rarely a large one. Seed 0 reaches 0.52.
    demos = delay_demos(6, seed=0, delay=3)
    shape = esn.ESNShape(n_in=1, n_res=5, n_out=1, washout=10)
    rng = np.random.default_rng(0)
    params = esn.init_params(shape, rng)

    def mse(pred, target):
        return float(np.mean(np.concatenate([p - t for p, t in zip(pred, target)]) ** 2))

    res = esn.anneal(params, shape, ([d["X"] for d in demos], [d["Y"] for d in demos]), mse,
                     rng, epochs=200)
    start = res.train[0]
    assert min(res.train) < 0.9 * start
    assert res.best_epoch > 0
    # The net returned is the best one, re-evaluated from its weights, not a stale number.
    again = esn.fit_readout(res.params, [d["X"] for d in demos], [d["Y"] for d in demos], 10)
    got = mse(esn.predict(again, [d["X"] for d in demos], 10), [d["Y"][10:] for d in demos])
    assert got == pytest.approx(min(res.train), rel=1e-9)
    # Worse nets are kept with p = 0.1 * 0.99^t: ~8 expected in 200 epochs (7 here).
    assert 0 < res.accepted_worse < 20


def test_esn_initial_reservoir_has_the_requested_spectral_radius():
    shape = esn.ESNShape(n_in=2, n_res=100, n_out=1, washout=5)
    p = esn.init_params(shape, np.random.default_rng(3), spectral_radius=0.8, density=0.1)
    assert np.max(np.abs(np.linalg.eigvals(p["w"]))) == pytest.approx(0.8)
    assert 0.05 < np.mean(p["w"] != 0) < 0.15


@pytest.mark.parametrize("family", FAMILIES)
def test_same_seed_gives_identical_weights(trained, family):
    rng_before = torch.get_rng_state()
    again = train(family, seed=0).policy.state
    other = train(family, seed=1).policy.state
    first = trained[family].policy.state
    assert all(np.array_equal(first[k], again[k]) for k in first)
    assert not all(np.array_equal(first[k], other[k]) for k in first)
    assert torch.equal(torch.get_rng_state(), rng_before), "training must not reseed the caller"


@pytest.mark.parametrize("family", ["ffnn", "mffnn"])
def test_online_compiled_sgd_is_torch_sgd(family):
    fast = train(family, epochs=3).policy.state
    ref = train(family, epochs=3, engine="torch").policy.state
    for k in ref:
        np.testing.assert_allclose(fast[k], ref[k], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("family", ["ffnn", "mffnn"])
def test_online_compiled_sgd_is_the_numpy_loop(family):
    """The compiled momentum kernel (learning/fastsgd.py) against the numpy loop it replaced:
    same weights and velocities after 3 epochs (float32 sums in another order: equal to
    rounding on a smooth target; random targets at this step size amplify rounding), and an
    mFFNN's off-block output weights still exactly zero."""
    from learning.train import MODULES, _OnlineSGD
    torch.manual_seed(3)
    net = MODULES[family](4, 6, 3)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 4)).astype(np.float32)
    Y = np.tanh(X @ rng.normal(size=(4, 3))).astype(np.float32)  # smooth: rounding is not amplified
    a, b = _OnlineSGD(net, 0.05, 0.8, compiled=True), _OnlineSGD(net, 0.05, 0.8, compiled=False)
    for e in range(3):
        order = rng.permutation(len(X))
        a.epoch(X, Y, order)
        b.epoch(X, Y, order)
    assert len(a.params + a.velocity) == len(b.params + b.velocity) > 0
    for p, q in zip(a.params + a.velocity, b.params + b.velocity, strict=True):
        np.testing.assert_allclose(p, q, rtol=1e-4, atol=1e-6)
    assert not np.allclose(a.params[0], _OnlineSGD(net, 0.05, 0.8).params[0])  # it trained
    if a.mask is not None:
        assert np.all(a.params[2][a.mask == 0] == 0)


def test_split_is_by_demonstration():
    demos = smooth_demos(10, seed=0, T=20)
    train_d, test_d = split_demos(demos, n_test=3, seed=7)
    tr_ids, te_ids = {d["demo"] for d in train_d}, {d["demo"] for d in test_d}
    assert len(te_ids) == 3 and not tr_ids & te_ids and tr_ids | te_ids == set(range(10))
    # Whole demonstrations: every sample of a test demo is on the test side, none in training.
    assert sum(len(d["X"]) for d in train_d) + sum(len(d["X"]) for d in test_d) == 200
    assert [d["demo"] for d in split_demos(demos, n_test=3, seed=7)[1]] == \
        [d["demo"] for d in test_d]
    train_d, test_d = split_demos(demos, test_ids=[2, 5])
    assert [d["demo"] for d in test_d] == [2, 5] and len(train_d) == 8
    with pytest.raises(ValueError, match="not in the data"):
        split_demos(demos, test_ids=[42])
    with pytest.raises(ValueError, match="occurs twice"):
        split_demos(demos + demos[:1], n_test=2)
    with pytest.raises(ValueError, match=r"demonstrations \['0'\] are in both"):
        train("ffnn", train_demos=TRAIN, test_demos=TRAIN[:1])


def test_modern_mode_validates_on_held_out_demonstrations():
    res = train("ffnn", mode="modern", epochs=40, batch_size=16, adam_lr=1e-2, patience=5)
    meta = res.policy.meta
    assert res.selected_on == "val" and meta["training"]["mode"] == "modern"
    assert len(meta["demos"]["val"]) == 1
    assert not set(meta["demos"]["val"]) & set(meta["demos"]["train"])
    assert res.best_epoch == int(np.argmin(res.history["val"]))
    assert meta["test_mse"] < SMOOTH_MSE


@pytest.mark.parametrize("family", FAMILIES)
def test_save_load_round_trip_gives_identical_outputs(trained, family, tmp_path):
    p = trained[family].policy
    pt, js = save_policy(p, tmp_path / f"m_{family}", meta_extra={"recordings": ["r1.mcap"]})
    sd = torch.load(pt, weights_only=True)
    assert set(sd) == set(p.state) and all(isinstance(v, torch.Tensor) for v in sd.values())
    meta = json.loads(js.read_text())
    assert meta["family"] == family and meta["input_fields"] == IN
    assert meta["recordings"] == ["r1.mcap"] and meta["seed"] == 0
    assert meta["test_mse"] == p.meta["test_mse"]
    q = load_policy(tmp_path / f"m_{family}", expect_inputs=IN, expect_outputs=OUT)
    assert all(np.array_equal(p.state[k], q.state[k]) for k in p.state)
    X = TEST[0]["X"]
    assert np.array_equal(p.run(X), q.run(X))
    p.reset()
    q.reset()
    assert np.array_equal([q.step(x) for x in X], [p.step(x) for x in X])


def test_mismatched_fields_are_refused_naming_them(trained, tmp_path):
    stem = tmp_path / "approach"
    save_policy(trained["ffnn"].policy, stem)
    with pytest.raises(FieldMismatch, match=r"missing \['target.size'\]") as e:
        load_policy(stem, expect_inputs=["target.x", "target.time"])
    msg = str(e.value)
    assert str(stem) in msg and "extra ['target.time']" in msg and "input fields" in msg
    with pytest.raises(ValueError, match=r"misordered: 'target.x' at 0 but 'target.size'"):
        load_policy(stem, expect_inputs=["target.size", "target.x"])
    with pytest.raises(ValueError, match=r"output fields .* missing \['turn'\]"):
        load_policy(stem, expect_outputs=["forward"])
    with pytest.raises(ValueError, match="may not set"):
        save_policy(trained["ffnn"].policy, stem, meta_extra={"input_fields": ["x"]})


def test_a_json_from_another_run_is_refused(trained, tmp_path):
    save_policy(trained["ffnn"].policy, tmp_path / "a")
    save_policy(trained["mffnn"].policy, tmp_path / "b")
    (tmp_path / "b.json").replace(tmp_path / "a.json")
    with pytest.raises(ValueError, match="sha256"):
        load_policy(tmp_path / "a")


@pytest.mark.parametrize("family", ["ffnn", "mffnn", "rnn"])
def test_numpy_inference_equals_torch_forward(trained, family):
    p = trained[family].policy
    net = MODULES[family](p.n_in, p.arch["n_hidden"], p.n_out)
    net.load_state_dict({k: torch.from_numpy(v) for k, v in p.state.items()})
    X = TEST[1]["X"]
    xn = torch.as_tensor(p.norm.x(X), dtype=torch.float32)
    with torch.no_grad():
        yn = net(xn[None])[0][0] if family == "rnn" else net(xn)
    ref = p.norm.y_inverse(yn.numpy())
    np.testing.assert_allclose(p.run(X), ref, rtol=1e-4, atol=1e-5)
    p.reset()
    np.testing.assert_allclose([p.step(x) for x in X], ref, rtol=1e-4, atol=1e-5)


def test_esn_policy_equals_the_training_time_reservoir(trained):
    p = trained["esn"].policy
    X = TEST[0]["X"]
    norm: Normalization = p.norm
    ref = norm.y_inverse(esn.predict(p.state, [norm.x(X)], washout=0)[0])
    np.testing.assert_allclose(p.run(X), ref, rtol=1e-9, atol=1e-9)


def test_step_rejects_a_wrongly_sized_input(trained):
    with pytest.raises(ValueError, match=r"takes 2 inputs \['target.x', 'target.size'\]"):
        trained["ffnn"].policy.step(np.zeros(3))


def test_training_curves_are_saved_as_png(trained, tmp_path):
    res = trained["ffnn"]
    out = plot_curves(res.history, tmp_path / "curves" / "ffnn.png", best_epoch=res.best_epoch,
                      title="FFNN-10")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_weight_files_are_read_without_torch_exactly_as_torch_reads_them(tmp_path):
    import pickle
    import zipfile

    import torch

    from learning.ptfile import PtFormatError, read_state_dict
    rng = np.random.default_rng(0)
    w = torch.from_numpy(rng.normal(size=(4, 6)))
    state = {"plain": torch.from_numpy(rng.normal(size=(3, 5)).astype(np.float32)),
             "transposed": w.t(),  # a view: strides (1, 6)
             "row": torch.from_numpy(rng.normal(size=(7, 1))).t(),  # size-1 dim, odd strides
             "scalar": torch.tensor(2.5), "ints": torch.arange(5), "empty": torch.zeros(0, 3)}
    torch.save(state, tmp_path / "m.pt")
    want = {k: v.numpy() for k, v in torch.load(tmp_path / "m.pt", weights_only=True).items()}
    got = read_state_dict(tmp_path / "m.pt")
    assert got.keys() == want.keys()
    for k in want:
        assert (got[k].dtype, got[k].shape, got[k].strides) == (want[k].dtype, want[k].shape, want[k].strides), k
        assert np.array_equal(got[k], want[k]), k
    # A pickle that would run code is refused, not executed.
    with zipfile.ZipFile(tmp_path / "evil.pt", "w") as z:
        z.writestr("evil/data.pkl", pickle.dumps({"x": print}))
    with pytest.raises(PtFormatError, match="refusing builtins.print"):
        read_state_dict(tmp_path / "evil.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a zip")
    with pytest.raises(PtFormatError, match="not a torch zip archive"):
        read_state_dict(tmp_path / "junk.pt")
