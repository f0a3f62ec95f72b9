"""SVR / BP / Elman baselines: pose-error plumbing, learning a smooth error field, grid search,
seeds, and the batched trainer against its naive twins (torch.optim.Adam, nn.Linear, nn.RNN)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from armcal.experiments import baselines as B
from armcal.experiments.baselines import BASELINES, BPBaseline, ElmanBaseline, SVRBaseline, apply_correction, pose_error_targets
from armcal.errors import ArmcalError, DataError

SVR_GRID = {"C": [1.0, 10.0], "gamma": [0.3], "epsilon": [0.05]}
NET_GRID = {"lr": [1e-2, 3e-2], "weight_decay": [0.0]}
NET_KW = dict(cv=3, grid=NET_GRID, batch_size=32, max_epochs=120, patience=15)
SVR_KW = dict(cv=3, grid=SVR_GRID)


def smooth_field(q: np.ndarray) -> np.ndarray:
    """A smooth six-dimensional pose error: δp ~ 0.3 mm, δψ ~ 1e-3 rad."""
    s, c = np.sin(q), np.cos(q)
    pos = 0.3 * np.stack(
        [s[:, 0] * c[:, 1] + 0.5 * s[:, 2], c[:, 0] * s[:, 1] - 0.3 * s[:, 3] * c[:, 2], s[:, 1] + 0.4 * c[:, 2] * s[:, 4]], 1
    )
    rot = 1e-3 * np.stack([s[:, 3] + 0.5 * c[:, 1], c[:, 4] * s[:, 0], s[:, 5] - 0.4 * s[:, 2]], 1)
    return np.concatenate([pos, rot], 1)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.5, 1.5, (300, 6))
    y = smooth_field(q)
    return q[:200], y[:200], q[200:], y[200:]


def _kw(name):
    return SVR_KW if name == "svr" else NET_KW


@pytest.fixture(scope="module")
def fitted(data):
    q, y, _, _ = data
    return {name: cls(**_kw(name)).fit(q, y) for name, cls in BASELINES.items()}


# --------------------------------------------------------------------------- pose error <-> pose


def test_apply_correction_matches_scipy_and_inverts_targets():
    rng = np.random.default_rng(1)
    R_t = Rotation.random(7, random_state=2).as_matrix()
    P_t = rng.normal(0, 500, (7, 3))
    y = np.concatenate([rng.normal(0, 0.5, (7, 3)), rng.normal(0, 0.01, (7, 3))], 1)
    P, R = apply_correction(P_t, R_t, y)
    np.testing.assert_allclose(P, P_t + y[:, :3], atol=1e-12)
    np.testing.assert_allclose(R, Rotation.from_rotvec(y[:, 3:]).as_matrix() @ R_t, atol=1e-12)
    # the targets of the corrected pose are y again
    np.testing.assert_allclose(pose_error_targets(P, R, P_t, R_t), y, atol=1e-10)


def test_apply_correction_position_only_and_batch_shapes():
    rng = np.random.default_rng(3)
    R_t = Rotation.random(6, random_state=4).as_matrix().reshape(2, 3, 3, 3)
    P_t = rng.normal(size=(2, 3, 3))
    y3 = rng.normal(size=(2, 3, 3))
    P, R = apply_correction(P_t, R_t, y3)
    assert P.shape == (2, 3, 3) and np.array_equal(R, R_t)
    P, R = apply_correction(P_t[0], None, y3[0])
    assert R is None and np.allclose(P, P_t[0] + y3[0])
    y6 = np.concatenate([y3, 0.01 * y3], -1)
    _, R = apply_correction(P_t, R_t, y6)
    assert R.shape == (2, 3, 3, 3)
    with pytest.raises(DataError):
        apply_correction(P_t[0], None, y6[0])
    with pytest.raises(DataError):
        apply_correction(P_t, R_t, y6[..., :4])
    assert pose_error_targets(P_t, None, P_t + 1.0, None).shape == (2, 3, 3)


# --------------------------------------------------------------------------- learning


@pytest.mark.parametrize("name", list(BASELINES))
def test_baseline_reduces_held_out_error(fitted, data, name):
    _, y, q_te, y_te = data
    scale = y.std(0)
    raw = np.sqrt(np.mean((y_te / scale) ** 2, 0))
    err = np.sqrt(np.mean(((fitted[name].predict(q_te) - y_te) / scale) ** 2, 0))
    assert fitted[name].predict(q_te).shape == (100, 6)
    assert np.all(err < 0.5 * raw), (name, err, raw)
    # in physical units too: mean position error well below the raw one
    ep = np.linalg.norm(fitted[name].predict(q_te)[:, :3] - y_te[:, :3], axis=1).mean()
    assert ep < 0.4 * np.linalg.norm(y_te[:, :3], axis=1).mean()


@pytest.mark.parametrize("name", list(BASELINES))
def test_grid_search_picks_the_best_grid_point(fitted, name):
    m = fitted[name]
    res = m.cv_results_
    assert res["n_splits"] == 3 and len(res["mean_test_mse"]) == len(res["params"]) == 2
    assert np.all(np.isfinite(res["mean_test_mse"])) and np.array(res["per_output_mean_test_mse"]).shape == (2, 6)
    assert m.fit_seconds_ > 0
    if name == "svr":
        assert len(m.best_params_) == 6
        per_out = np.array(res["per_output_mean_test_mse"])
        for j, bp in enumerate(m.best_params_):
            assert bp in res["params"]
            assert res["params"].index(bp) == int(np.argmin(per_out[:, j]))
    else:
        assert m.best_params_ in res["params"]
        assert res["params"].index(m.best_params_) == int(np.argmin(res["mean_test_mse"]))
        assert 0 <= m.best_epoch_ < NET_KW["max_epochs"]


def test_svr_matches_plain_sklearn_on_standardised_data(fitted, data):
    from sklearn.svm import SVR

    q, y, q_te, _ = data
    m = fitted["svr"]
    xs = (q - q.mean(0)) / q.std(0)
    ys = (y - y.mean(0)) / y.std(0)
    xt = (q_te - q.mean(0)) / q.std(0)
    ref = np.stack([SVR(kernel="rbf", tol=1e-2, **bp).fit(xs, ys[:, j]).predict(xt) for j, bp in enumerate(m.best_params_)], 1)
    np.testing.assert_allclose(m.predict(q_te), ref * y.std(0) + y.mean(0), rtol=1e-9, atol=1e-12)


def test_svr_cv_scores_match_a_manual_kfold(data):
    from sklearn.model_selection import KFold
    from sklearn.svm import SVR

    q, y, _, _ = data
    q, y = q[:90], y[:90, :3]
    m = SVRBaseline(cv=3, grid={"C": [2.0], "gamma": [0.5], "epsilon": [0.1]}, seed=5).fit(q, y)
    xs = (q - q.mean(0)) / q.std(0)
    ys = (y - y.mean(0)) / y.std(0)
    per_fold = []
    for tr, te in KFold(3, shuffle=True, random_state=5).split(xs):
        per_fold.append(np.mean([np.mean((SVR(C=2.0, gamma=0.5, epsilon=0.1, tol=1e-2).fit(xs[tr], ys[tr, j]).predict(xs[te]) - ys[te, j]) ** 2) for j in range(3)]))
    assert m.cv_results_["mean_test_mse"][0] == pytest.approx(np.mean(per_fold), rel=1e-9)
    assert m.cv_results_["std_test_mse"][0] == pytest.approx(np.std(per_fold), rel=1e-9)


@pytest.mark.parametrize("cls", [BPBaseline, ElmanBaseline])
def test_networks_are_repeatable_and_seeded(data, cls):
    q, y, q_te, _ = data
    kw = dict(cv=2, grid={"lr": [2e-2]}, batch_size=50, max_epochs=8, patience=5)
    a = cls(seed=3, **kw).fit(q[:80], y[:80]).predict(q_te)
    b = cls(seed=3, **kw).fit(q[:80], y[:80]).predict(q_te)
    c = cls(seed=4, **kw).fit(q[:80], y[:80]).predict(q_te)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_svr_is_repeatable(data):
    q, y, q_te, _ = data
    kw = dict(cv=2, grid={"C": [1.0, 3.0]}, seed=1)
    assert np.array_equal(SVRBaseline(**kw).fit(q[:60], y[:60]).predict(q_te), SVRBaseline(**kw).fit(q[:60], y[:60]).predict(q_te))


@pytest.mark.parametrize("name", list(BASELINES))
def test_three_outputs(data, name):
    q, y, q_te, y_te = data
    kw = dict(_kw(name))
    kw["grid"] = {k: v[:1] for k, v in kw["grid"].items()}
    m = BASELINES[name](**kw).fit(q, y[:, :3])
    pred = m.predict(q_te)
    assert m.n_outputs_ == 3 and pred.shape == (100, 3)
    assert np.linalg.norm(pred - y_te[:, :3], axis=1).mean() < 0.5 * np.linalg.norm(y_te[:, :3], axis=1).mean()


def test_constant_output_column_is_learned_exactly(data):
    q, y, q_te, _ = data
    y = y[:60, :3].copy()
    y[:, 2] = 0.25
    m = BPBaseline(cv=2, grid={"lr": [1e-2]}, batch_size=30, max_epochs=3).fit(q[:60], y)
    np.testing.assert_array_equal(m.predict(q_te)[:, 2], 0.25)
    assert m.y_scale_[2] == 0.0 and np.all(m.y_scale_[:2] > 0)


def test_fit_restores_torch_threads(data):
    q, y, _, _ = data
    before = torch.get_num_threads()
    BPBaseline(cv=2, grid={"lr": [1e-2]}, max_epochs=2).fit(q[:40], y[:40])
    assert torch.get_num_threads() == before


# --------------------------------------------------------------------------- naive twins


@pytest.mark.parametrize("name", ["bp", "elman"])
def test_to_module_matches_predict(fitted, data, name):
    _, _, q_te, _ = data
    m = fitted[name]
    with torch.no_grad():
        out = m.to_module()(torch.as_tensor(q_te)).numpy()
    np.testing.assert_allclose(out, m.predict(q_te), rtol=1e-4, atol=1e-6 * np.abs(m.predict(q_te)).max())


def test_elman_forward_matches_torch_rnn():
    gen = torch.Generator().manual_seed(0)
    w = B._init_elman(3, 2, 5, 4, 6, gen)
    x = torch.randn(7, 6, 2, generator=gen)
    out = B._elman_forward(w, x)  # (3, 7, 6)
    for m in range(3):
        net = B._ElmanModule(2, 5, 4, 6)
        with torch.no_grad():
            net.rnn.weight_ih_l0.copy_(w["W_ih"][m].T)
            net.rnn.weight_hh_l0.copy_(w["W_hh"][m].T)
            net.rnn.bias_ih_l0.copy_(w["b_ih"][m, 0])
            net.rnn.bias_hh_l0.copy_(w["b_hh"][m, 0])
            net.dense.weight.copy_(w["head_W0"][m].T)
            net.dense.bias.copy_(w["head_b0"][m, 0])
            net.out.weight.copy_(w["head_W1"][m].T)
            net.out.bias.copy_(w["head_b1"][m, 0])
            torch.testing.assert_close(out[m], net(x), rtol=1e-5, atol=1e-6)
    # per-model inputs (M, B, T, 2) give the same as shared ones
    torch.testing.assert_close(B._elman_forward(w, x.expand(3, *x.shape)), out)


def test_mlp_forward_matches_nn_sequential():
    gen = torch.Generator().manual_seed(1)
    w = B._init_mlp(2, [6, 8, 8, 3], gen)
    x = torch.randn(5, 6, generator=gen)
    out = B._mlp_forward(w, x, "relu")
    for m in range(2):
        lins = [torch.nn.Linear(a, b) for a, b in [(6, 8), (8, 8), (8, 3)]]
        with torch.no_grad():
            for i, lin in enumerate(lins):
                lin.weight.copy_(w[f"W{i}"][m].T)
                lin.bias.copy_(w[f"b{i}"][m, 0])
        net = torch.nn.Sequential(lins[0], torch.nn.ReLU(), lins[1], torch.nn.ReLU(), lins[2])
        torch.testing.assert_close(out[m], net(x), rtol=1e-5, atol=1e-6)


def test_vectorised_adam_matches_torch_adam():
    gen = torch.Generator().manual_seed(2)
    p0 = torch.randn(3, 10, generator=gen, dtype=torch.float64)
    lrs, wds = [1e-2, 3e-3, 1e-1], [0.0, 1e-2, 1e-3]
    ref = [p0[m].clone().requires_grad_(True) for m in range(3)]
    opts = [torch.optim.Adam([ref[m]], lr=lrs[m], weight_decay=wds[m]) for m in range(3)]
    p = p0.clone()
    ea, eas = torch.zeros_like(p), torch.zeros_like(p)
    target = torch.randn(3, 10, generator=gen, dtype=torch.float64)
    for step in range(1, 31):
        for m in range(3):
            opts[m].zero_grad()
            ((ref[m] - target[m]) ** 4).sum().backward()
            opts[m].step()
        g = 4 * (p - target) ** 3
        B._adam_step(p, g, ea, eas, step, lr=torch.tensor(lrs, dtype=p.dtype)[:, None], weight_decay=torch.tensor(wds, dtype=p.dtype)[:, None])
    torch.testing.assert_close(p, torch.stack([r.detach() for r in ref]), rtol=1e-10, atol=1e-12)


def test_batched_training_equals_one_model_at_a_time():
    gen = torch.Generator().manual_seed(3)
    n, m = 60, 3
    x = torch.randn(n, 6, generator=gen)
    y = torch.sin(x[:, :2]) * 0.5
    w0 = B._init_mlp(m, [6, 7, 2], gen)
    train = (torch.rand(m, n, generator=gen) < 0.7).float()
    val = 1.0 - train
    lr, wd = torch.tensor([1e-2, 3e-2, 5e-3]), torch.tensor([0.0, 1e-3, 0.0])
    fwd = lambda w, xb: B._mlp_forward(w, xb, "tanh")  # noqa: E731
    kw = dict(max_epochs=15, patience=4, batch_size=16)
    best, val_mse, epochs = B._train_ensemble(fwd, w0, lr, wd, x, y, train, val, gen=torch.Generator().manual_seed(9), **kw)
    for i in range(m):
        wi = {k: v[i : i + 1] for k, v in w0.items()}
        b1, v1, e1 = B._train_ensemble(fwd, wi, lr[i : i + 1], wd[i : i + 1], x, y, train[i : i + 1], val[i : i + 1], gen=torch.Generator().manual_seed(9), **kw)
        assert e1[0] == epochs[i]
        assert v1[0] == pytest.approx(val_mse[i], rel=1e-4)
        for k in best:
            torch.testing.assert_close(b1[k][0], best[k][i], rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------------- bad input


def test_bad_input_raises_clear_errors(data):
    q, y, _, _ = data
    with pytest.raises(DataError, match=r"\(N, 6\)"):
        BPBaseline().fit(q[:, :5], y)
    with pytest.raises(DataError, match="3"):
        SVRBaseline().fit(q, y[:, :4])
    with pytest.raises(DataError, match="rows"):
        SVRBaseline().fit(q, y[:-1])
    bad = y.copy()
    bad[0, 0] = np.nan
    with pytest.raises(DataError, match="NaN"):
        ElmanBaseline().fit(q, bad)
    with pytest.raises(DataError, match="too few"):
        SVRBaseline(cv=5).fit(q[:8], y[:8])
    with pytest.raises(ArmcalError, match="cv"):
        SVRBaseline(cv=1).fit(q, y)
    with pytest.raises(ArmcalError, match="unknown grid keys"):
        BPBaseline(grid={"learning_rate": [1e-3]}).fit(q, y)
    with pytest.raises(ArmcalError, match="lr"):
        BPBaseline(grid={"lr": [-1.0]}).fit(q, y)
    with pytest.raises(ArmcalError, match="activation"):
        BPBaseline(activation="sigmoid").fit(q, y)
    with pytest.raises(ArmcalError, match="not fitted"):
        ElmanBaseline().predict(q)
    with pytest.raises(ArmcalError, match="not fitted"):
        BPBaseline().to_module()


def test_init_does_no_work_and_keeps_arguments():
    m = ElmanBaseline(cv=4, grid={"lr": [1e-3]}, seed=7, max_epochs=9)
    assert (m.cv, m.grid, m.seed, m.max_epochs) == (4, {"lr": [1e-3]}, 7, 9)
    assert not hasattr(m, "fit_seconds_")
    assert set(BASELINES) == {"svr", "bp", "elman"}


def test_gp_baseline_fits_the_smooth_field_and_position_only(data):
    from armcal.experiments.baselines import GPBaseline

    q, y, qt, yt = data
    m = GPBaseline(seed=0, max_iter=30, cv_folds=0).fit(q, y)
    pred = m.predict(qt)
    assert pred.shape == (100, 6) and pred.dtype == np.float64
    rel = np.sqrt(((pred - yt) ** 2).mean(0)) / yt.std(0)
    assert np.all(rel < 0.2)  # a noise-free smooth field: the GP explains most of it
    assert set(m.best_params_) == {"position", "orientation", "hyper_poses", "refine_iter"} and m.best_params_["hyper_poses"] == len(q) and m.fit_seconds_ > 0
    assert GPBaseline(seed=0, max_iter=10, cv_folds=0).fit(q, y[:, :3]).predict(qt).shape == (100, 3)
    with pytest.raises(ArmcalError, match="not fitted"):
        GPBaseline().predict(qt)


def test_gp_baseline_refined_search_fits_a_subset_and_refines_on_every_pose(data):
    """GP_METHOD (the default) fits the hyper-parameters on a subset and refines them on every
    pose; GP_EXACT fits them on every pose (up to MAX_EXACT). Both condition on every pose."""
    from armcal.experiments.baselines import GPBaseline
    from armcal.learning.gp import GP_EXACT, GP_METHOD

    q, y, qt, yt = data
    assert GP_METHOD["refine_iter"] > 0 and GP_EXACT["refine_iter"] == 0
    small = {"max_exact": 60, "max_iter": 20, "cv_folds": 0}
    sub = GPBaseline(seed=0, **(GP_METHOD | small)).fit(q, y[:, :3])
    exact = GPBaseline(seed=0, **(GP_EXACT | {"max_iter": 20, "cv_folds": 0})).fit(q, y[:, :3])
    assert sub.best_params_["hyper_poses"] == 60 and exact.best_params_["hyper_poses"] == len(q)
    assert sub.gp_.position_.X.shape[0] == exact.gp_.position_.X.shape[0] == len(q)
    e_sub = np.linalg.norm(sub.predict(qt) - yt[:, :3], axis=1).mean()
    e_exact = np.linalg.norm(exact.predict(qt) - yt[:, :3], axis=1).mean()
    assert e_sub <= 1.2 * e_exact


def test_refinement_reopens_the_length_scales_a_subset_switched_off():
    """A length scale at its upper bound has a vanishing likelihood gradient: the refinement on
    every pose starts it at the largest start instead; the others are kept."""
    import math

    from armcal.learning.gp import BOUNDS, _reopened

    top = math.log(BOUNDS["length_scale"][1])
    theta = np.array([0.1, top, -1.0, top - 1e-9, 0.5, -2.0])  # four length scales, log s², log σ²
    out = _reopened(theta, 4, 3.0)
    np.testing.assert_array_equal(out, [0.1, math.log(3.0), -1.0, math.log(3.0), 0.5, -2.0])
    assert theta[1] == top  # not changed in place
