"""The GP residual model: shapes and units, seeding, the 95 % radius (exact quantile, coverage,
growth away from the data), the CV shortcut against refitting, GPyTorch's marginal likelihood
against scikit-learn's, the large-set subset path against the all-poses one, and state round-trips."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from scipy.stats import chi, norm

from armcal.errors import ArmcalError, DataError
from armcal.learning.gp import ResidualGP, _OutputGP, fit_hyperparameters, gaussian_norm_quantile, gaussian_norm_quantiles, gaussian_norm_cdf, joint_features

NOISE_MM = 0.03


def _residual(q):
    """A smooth position residual (mm) of the joints, like an unmodelled compliance."""
    return np.stack([0.3 * np.sin(q[:, 0] + q[:, 1]), 0.2 * np.cos(2 * q[:, 2]), 0.1 * np.sin(q[:, 3]) * np.cos(q[:, 1])], axis=1)


def _data(n, seed, low=-2.0, high=2.0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(low, high, (n, 6))
    return q, _residual(q) + NOISE_MM * rng.standard_normal((n, 3))


@pytest.fixture(scope="module")
def fitted():
    q, dP = _data(150, 0)
    return ResidualGP(seed=0).fit(q, dP, dP * 1e-3), q, dP


def test_norm_quantile_matches_known_distributions():
    assert gaussian_norm_quantile([1.0, 1.0, 1.0]) == pytest.approx(chi(3).ppf(0.95), rel=1e-9)
    assert gaussian_norm_quantile([4.0, 4.0, 4.0], 0.5) == pytest.approx(2.0 * chi(3).ppf(0.5), rel=1e-9)
    assert gaussian_norm_quantile([1.0, 0.0, 0.0]) == pytest.approx(norm.ppf(0.975), rel=1e-6)
    assert gaussian_norm_quantile([1.0, 1.0, 0.0]) == pytest.approx(chi(2).ppf(0.95), rel=1e-6)
    z = np.random.default_rng(0).standard_normal((400_000, 3)) * np.sqrt([4.0, 1.0, 0.25])
    assert gaussian_norm_quantile([4.0, 1.0, 0.25]) == pytest.approx(np.quantile(np.linalg.norm(z, axis=1), 0.95), rel=3e-3)
    assert gaussian_norm_quantile([1.0, 1.0, 1.0]) > 1.96 * 1.4  # a 3-D radius, not 1.96 σ
    with pytest.raises(ArmcalError):
        gaussian_norm_quantile([1.0, -1.0, 1.0])
    lam = np.random.default_rng(1).uniform(0.0, 3.0, (20, 3))
    r = gaussian_norm_quantiles(lam, 0.9)
    np.testing.assert_allclose([gaussian_norm_cdf(ri, li) for ri, li in zip(r, lam)], 0.9, atol=1e-10)


def test_shapes_and_units(fitted):
    gp, _, _ = fitted
    qt, _ = _data(7, 1)
    dP, dpsi, sP, spsi = gp.predict(qt, return_std=True)
    assert dP.shape == dpsi.shape == sP.shape == spsi.shape == (7, 3)
    assert dP.dtype == np.float64
    np.testing.assert_allclose(dpsi, dP * 1e-3, rtol=1e-3, atol=1e-7)  # a scaled target: the same GP (to the optimiser's tolerance), scaled
    rP, rR = gp.radius95(qt)
    assert rP.shape == rR.shape == (7,)
    np.testing.assert_allclose(rR, np.degrees(rP * 1e-3), rtol=2e-2)  # rad targets, deg radii
    assert np.all(rP > 0)
    only_pos = ResidualGP(seed=0, cv_folds=0).fit(*_data(60, 2))
    assert only_pos.predict(qt)[1] is None and only_pos.radius95(qt)[1] is None


def test_same_seed_same_model_and_state_round_trip(fitted, tmp_path):
    gp, q, dP = fitted
    again = ResidualGP(seed=0).fit(q, dP, dP * 1e-3)
    qt, _ = _data(20, 3)
    np.testing.assert_array_equal(gp.predict(qt)[0], again.predict(qt)[0])
    np.testing.assert_array_equal(gp.radius95(qt)[0], again.radius95(qt)[0])
    np.savez(tmp_path / "gp.npz", **gp.to_arrays())
    with np.load(tmp_path / "gp.npz") as z:
        loaded = ResidualGP.from_dict(json.loads(json.dumps(gp.to_dict())), dict(z))
    np.testing.assert_allclose(loaded.predict(qt)[1], gp.predict(qt)[1], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(loaded.radius95(qt)[0], gp.radius95(qt)[0], rtol=1e-12)


def test_coverage_near_95_percent_on_held_out_data(fitted):
    gp, _, _ = fitted
    qt, dPt = _data(600, 4)
    e = np.linalg.norm(dPt - gp.predict(qt)[0], axis=1)
    assert 0.90 <= float((e <= gp.radius95(qt)[0]).mean()) <= 0.99
    assert 0.5 <= gp.r95_scale_["position"] <= 2.0  # the CV factor corrects, it does not replace


def test_radius_grows_out_of_region():
    rng = np.random.default_rng(5)
    q = rng.uniform(-2.0, 2.0, (500, 6))
    dP = _residual(q) + NOISE_MM * rng.standard_normal((500, 3))
    inside, outside = q[:, 0] < 0, q[:, 0] > 0.5
    gp = ResidualGP(seed=0).fit(q[inside][:200], dP[inside][:200])
    r_in, r_out = gp.radius95(q[inside][200:])[0], gp.radius95(q[outside])[0]
    assert np.median(r_out) >= 2.0 * np.median(r_in)


def test_exact_posterior_matches_scikit_learn():
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    q, dP = _data(80, 6)
    X, Xt = joint_features(q), joint_features(_data(10, 7)[0])
    ls = np.linspace(0.8, 3.0, 12)
    kernel = ConstantKernel(0.7, "fixed") * RBF(ls, "fixed") + WhiteKernel(0.05, "fixed")
    sk = GaussianProcessRegressor(kernel, normalize_y=True, optimizer=None).fit(X, dP)
    mean_sk, std_sk = sk.predict(Xt, return_std=True)
    ours = _OutputGP(X, dP, np.log(ls), np.log(0.7), np.log(0.05))
    mean, var = ours.predict(Xt)
    np.testing.assert_allclose(mean, mean_sk, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(np.sqrt(var), std_sk, rtol=1e-5)  # noise included, as sklearn's WhiteKernel


def test_gpytorch_marginal_likelihood_reaches_scikit_learns_optimum():
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    q, dP = _data(100, 13)
    X, y = joint_features(q), dP[:, 0]
    log_ls, log_sf2, log_sn2 = fit_hyperparameters(X, ((y - y.mean()) / y.std())[:, None])
    kernel = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.ones(12), (1e-2, 1e3)) + WhiteKernel(0.1, (1e-6, 1.0))
    with warnings.catch_warnings():  # ARD switching a feature off sits at the length-scale bound
        warnings.simplefilter("ignore")
        sk = GaussianProcessRegressor(kernel, normalize_y=True, random_state=0).fit(X, y)
    ours = sk.log_marginal_likelihood(np.concatenate([log_sf2, log_ls[0], log_sn2]))
    assert ours >= sk.log_marginal_likelihood_value_ - 1e-2


def test_cv_shortcut_matches_refitting_without_each_fold():
    q, dP = _data(60, 14)
    X = joint_features(q)
    part = _OutputGP(X, dP, np.log(np.linspace(0.8, 2.0, 12)), np.log(0.9), np.log(0.03))
    folds = np.arange(60) % 4
    mean, var = part.cv_predict(folds)
    Yn = (dP - part.y_mean) / part.y_std
    for f in range(4):  # naive twin: the posterior of the other folds, the same target scaling
        tr, te = folds != f, folds == f
        naive = _OutputGP(X[tr], Yn[tr], part.log_ls, part.log_sf2, part.log_sn2)
        naive.y_mean, naive.y_std = np.zeros(3), np.ones(3)
        naive._build()
        m, v = naive.predict(X[te])
        np.testing.assert_allclose(mean[te], m * part.y_std + part.y_mean, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(var[te], v * part.y_std**2, rtol=1e-7)


def test_subset_hyperparameters_for_large_sets():
    q, dP = _data(150, 8)
    qt, dPt = _data(200, 10)
    full = ResidualGP(seed=0, cv_folds=0).fit(q, dP)
    sub = ResidualGP(seed=0, cv_folds=0, max_exact=100).fit(q, dP)
    assert full.n_hyper_ == 150 and sub.n_hyper_ == 100 and sub.position_.X.shape[0] == 150  # the posterior keeps every pose
    e_full = np.linalg.norm(dPt - full.predict(qt)[0], axis=1)
    e_sub = np.linalg.norm(dPt - sub.predict(qt)[0], axis=1)
    assert e_sub.mean() <= 1.15 * e_full.mean()


def test_refining_subset_hyperparameters_on_every_pose_raises_their_likelihood():
    """refine_iter: the hyper-parameters chosen on a subset, refined on all poses, have a marginal
    likelihood on all poses at least as good as the subset's own (the refinement starts there);
    the posterior keeps every pose, and the setting round-trips through the saved state."""
    from armcal.learning.gp import shared_nll

    import torch

    q, dP = _data(160, 12)
    kw = dict(seed=0, cv_folds=0, solver="analytic", max_exact=60)
    sub = ResidualGP(**kw).fit(q, dP)
    ref = ResidualGP(**kw, refine_iter=10).fit(q, dP)
    assert sub.n_hyper_ == ref.n_hyper_ == 60 and ref.position_.X.shape[0] == 160
    X = torch.as_tensor(joint_features(q, "sincos"))
    Yn = torch.as_tensor((dP - dP.mean(0)) / dP.std(0))
    theta = lambda gp: np.r_[gp.position_.log_ls[0], gp.position_.log_sf2[0], gp.position_.log_sn2[0]]  # noqa: E731
    assert not np.allclose(theta(sub), theta(ref))
    assert shared_nll(theta(ref), X, Yn, "rbf")[0] <= shared_nll(theta(sub), X, Yn, "rbf")[0]
    assert ResidualGP.from_dict(ref.to_dict(), ref.to_arrays()).refine_iter == 10
    with pytest.raises(ArmcalError, match="refine_iter"):
        ResidualGP(refine_iter=5).fit(q, dP)  # the gpytorch solver has no refinement
    with pytest.raises(ArmcalError, match="refine_iter"):
        ResidualGP(solver="analytic", refine_iter=-1).fit(q, dP)


def test_bad_input_is_refused():
    q, dP = _data(30, 11)
    with pytest.raises(DataError):
        ResidualGP().fit(q, dP[:, :2])
    with pytest.raises(ArmcalError):
        ResidualGP(features="fourier").fit(q, dP)
    with pytest.raises(ArmcalError):
        ResidualGP(kernels="tied").fit(q, dP)
    with pytest.raises(ArmcalError):
        ResidualGP().predict(q)


def test_torch_mean_matches_numpy_and_has_gradients(fitted):
    import torch

    gp, _, _ = fitted
    qt = torch.as_tensor(_data(5, 12)[0], dtype=torch.float64).requires_grad_(True)
    dP, dpsi = gp.predict_torch(qt)
    np.testing.assert_allclose(dP.detach().numpy(), gp.predict(qt.detach().numpy())[0], rtol=1e-10, atol=1e-12)
    dP.sum().backward()
    assert torch.isfinite(qt.grad).all() and qt.grad.abs().sum() > 0


def test_few_row_predictions_in_numpy_match_torch(fitted):
    """Up to FEW_ROWS rows an output GP predicts in NumPy: the torch path's mean and variance."""
    from armcal.learning.gp import FEW_ROWS

    gp, _, _ = fitted
    q = _data(FEW_ROWS + 4, 13)[0]
    mean, _, std, _ = gp.predict(q, return_std=True)  # more than FEW_ROWS: the blocked NumPy path
    for rows in (slice(0, 1), slice(0, FEW_ROWS)):
        m1, _, s1, _ = gp.predict(q[rows], return_std=True)
        np.testing.assert_allclose(m1, mean[rows], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(s1, std[rows], rtol=1e-10)
    r_pos, r_rot = gp.radius95(q[:3], orientation=False)
    np.testing.assert_allclose(r_pos, gp.radius95(q[:3])[0], rtol=1e-12)
    assert r_rot is None
    assert gp.predict(q[:3])[0].shape == (3, 3)  # the means alone: no variance solve
    np.testing.assert_allclose(gp.predict(q)[0], mean, rtol=1e-12, atol=1e-15)  # more than FEW_ROWS rows, means alone


def test_norm_quantiles_of_a_few_rows_and_of_many_agree():
    """A few rows are solved one by one, many by their distinct shapes (from Satterthwaite's
    start either way): the same radii, each at the exact quantile of its CDF."""
    rng = np.random.default_rng(5)
    v = np.concatenate([rng.random((40, 3)) ** 3, np.array([[1.0, 0.0, 0.0], [1.0, 1e-12, 0.0], [2.0, 2.0, 2.0]])])
    many = gaussian_norm_quantiles(v)
    few = np.concatenate([gaussian_norm_quantiles(v[i : i + 4]) for i in range(0, len(v), 4)])
    np.testing.assert_allclose(few, many, rtol=1e-12)
    np.testing.assert_allclose([gaussian_norm_cdf(r, lam) for r, lam in zip(many, v)], 0.95, atol=1e-12)


@pytest.mark.parametrize("kernel", ["matern52", "rbf"])
@pytest.mark.parametrize("threads", [1, 2])
def test_blocked_kernel_product_matches_scikit_learns_kernel(kernel, threads):
    """kernel_times_numpy (one GEMM per block, the kernel in place, rows split among threads)
    against scikit-learn's kernel matrix times the same weights, on a row count that is no
    multiple of the block, and on a few rows."""
    from sklearn.gaussian_process.kernels import RBF, Matern

    from armcal.learning.gp import kernel_gemm_factors, kernel_times_numpy

    rng = np.random.default_rng(4)
    ls = np.exp(rng.uniform(-1.0, 1.0, 12))
    X, Xs, alpha = rng.normal(size=(300, 12)), rng.normal(size=(1000, 12)), rng.normal(size=(300, 3))
    sk = (Matern(length_scale=ls, nu=2.5) if kernel == "matern52" else RBF(length_scale=ls))(Xs, X) @ alpha
    W = kernel_gemm_factors(X / ls, kernel)
    got = kernel_times_numpy(Xs / ls, W, alpha, kernel, threads=threads, block=64)
    np.testing.assert_allclose(got, sk, rtol=0, atol=1e-12 * np.abs(sk).max())
    np.testing.assert_allclose(kernel_times_numpy(Xs[:3] / ls, W, alpha, kernel, threads=threads), sk[:3], rtol=0, atol=1e-12 * np.abs(sk).max())
    np.testing.assert_allclose(kernel_times_numpy(Xs[:0] / ls, W, alpha, kernel, threads=threads), np.zeros((0, 3)))


@pytest.mark.parametrize("kernels", ["shared", "independent"])
def test_blocked_predictions_match_the_whole_cross_kernel_in_torch(kernels, monkeypatch):
    """The batched prediction (blocks of rows on one or two threads, the kernel in place, LAPACK's
    triangular solve) against its naive twin, the whole cross-kernel and solve in torch."""
    import armcal.learning.gp as gp_module

    q, dP = _data(120, 3)
    gp = ResidualGP(seed=0, kernels=kernels, kernel="matern52", max_iter=5, cv_folds=0).fit(q, dP)
    X = joint_features(_data(300, 14)[0])
    m0, v0 = gp.position_._predict_torch(X, True)
    monkeypatch.setattr(gp_module, "_PREDICT_BLOCK", 64)  # several blocks, the last one partial
    for threads in (1, 2):
        m, v = gp.position_._predict_blocks(X, True, threads)
        np.testing.assert_allclose(m, m0, rtol=0, atol=1e-12 * np.abs(m0).max())
        np.testing.assert_allclose(v, v0, rtol=1e-10)
        assert gp.position_._predict_blocks(X, False, threads)[1] is None
