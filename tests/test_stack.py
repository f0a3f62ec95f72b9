"""The residual stack (networks + GP and skeleton + GP, weighted on honest errors): the analytic
shared-kernel likelihood against GPyTorch's, the Matérn kernel against GPyTorch's, the weight
that follows whichever member is better, the stacked pose and its radius, the Calibrator's use
of it (applied, saved, loaded, exported to TorchScript)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from armcal.calibrator import Calibrator, load
from armcal.errors import ArmcalError
from armcal.learning.gp import ResidualGP, _gpytorch_model, _exact_settings, _kernel, shared_nll
from armcal.learning.stack import ResidualStack
from armcal.simulate import simulate

pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")

ROBOT = "staubli_tx2_90l"
FAST = {"max_exact": 120, "max_iter": 40, "cv_folds": 3}


def _gpytorch_nll(X, Y, theta, kernel):
    import gpytorch

    model, Xb, Yb = _gpytorch_model(X, Y, True, kernel)
    F = X.shape[1]
    model.covar_module.base_kernel.lengthscale = torch.as_tensor(np.exp(theta[:F]))[None, None]
    model.covar_module.outputscale = torch.tensor(math.exp(theta[F]))
    model.likelihood.noise = torch.tensor([math.exp(theta[F + 1])])
    model.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
    with _exact_settings():
        return -float(mll(model(Xb), Yb).sum().detach()) / Y.shape[1]  # GPyTorch: per pose, per output summed


@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
def test_shared_nll_is_gpytorchs_likelihood_with_an_exact_gradient(kernel):
    rng = np.random.default_rng(0)
    X, Y = rng.uniform(-1, 1, (80, 4)), rng.normal(size=(80, 3))
    Y = (Y - Y.mean(0)) / Y.std(0)
    theta = np.r_[np.log([0.5, 1.0, 2.0, 0.7]), 0.3, math.log(0.2)]
    value, grad = shared_nll(theta, torch.as_tensor(X), torch.as_tensor(Y), kernel)
    assert value == pytest.approx(_gpytorch_nll(X, Y, theta, kernel), rel=1e-6)
    eps = 1e-6
    fd = [(shared_nll(theta + e, torch.as_tensor(X), torch.as_tensor(Y), kernel)[0] - shared_nll(theta - e, torch.as_tensor(X), torch.as_tensor(Y), kernel)[0]) / (2 * eps) for e in np.eye(len(theta)) * eps]
    np.testing.assert_allclose(grad, fd, atol=1e-7)


def test_matern_kernel_is_gpytorchs():
    import gpytorch

    rng = np.random.default_rng(1)
    A, B = torch.as_tensor(rng.normal(size=(7, 3))), torch.as_tensor(rng.normal(size=(5, 3)))
    ls = np.array([0.4, 1.3, 2.0])
    k = gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=3).double()
    k.lengthscale = torch.as_tensor(ls)[None]
    ref = k(A, B).to_dense().detach()
    np.testing.assert_allclose(_kernel(A, B, torch.as_tensor(np.log(ls)), torch.tensor(0.0), "matern52").numpy(), ref.numpy(), rtol=1e-10, atol=1e-12)


def test_analytic_solver_finds_gpytorchs_optimum_and_starts_pick_the_best_likelihood():
    rng = np.random.default_rng(2)
    q = rng.uniform(-2, 2, (150, 6))
    dP = np.stack([0.3 * np.sin(q[:, 0] + q[:, 1]), 0.2 * np.cos(2 * q[:, 2]), 0.1 * np.sin(q[:, 3])], 1) + 0.02 * rng.standard_normal((150, 3))
    a = ResidualGP(seed=0, solver="analytic", cv_folds=0).fit(q, dP)
    g = ResidualGP(seed=0, solver="gpytorch", cv_folds=0).fit(q, dP)
    assert a.position_.nll_ == pytest.approx(g.position_.nll_, rel=2e-3)
    multi = ResidualGP(seed=0, solver="analytic", cv_folds=0, starts=(0.3, 1.0, 3.0)).fit(q, dP)
    assert multi.position_.nll_ <= a.position_.nll_ + 1e-9
    with pytest.raises(ArmcalError, match="shared kernels only"):
        ResidualGP(solver="analytic", kernels="independent").fit(q, dP)


def _members(n=300, seed=0, good_networks=True):
    """Synthetic residuals: the networks member leaves a small smooth error (or a large one)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2, 2, (n, 6))
    f = np.stack([0.4 * np.sin(q[:, 0] + q[:, 1]), 0.3 * np.cos(2 * q[:, 2]), 0.2 * np.sin(q[:, 3])], 1)
    noise = 0.02 * rng.standard_normal((n, 3))
    skel = f + noise
    net = (0.05 if good_networks else 3.0) * f + noise
    return q, net, skel


@pytest.mark.parametrize("good", [True, False])
def test_weight_follows_the_member_with_the_smaller_honest_error(good):
    q, net, skel = _members(good_networks=good)
    honest = np.arange(200, 300)
    st = ResidualStack(seed=0, gp=FAST).fit(q, (net, None), (skel, None), honest)
    assert (st.weight_["position"] >= 0.5) if good else (st.weight_["position"] <= 0.5)
    assert set(st.r95_scale_) == {"position"} and st.n_scale_ == 100
    # the stacked pose: skeleton + w (networks + their GP) + (1 − w) (skeleton's GP)
    qt = torch.as_tensor(q[:5])
    P_t = torch.zeros(5, 3, dtype=torch.float64)
    P_n = torch.as_tensor(skel[:5] - net[:5])  # the networks' correction of a skeleton at 0
    R = torch.eye(3, dtype=torch.float64).expand(5, 3, 3)
    P, _ = st.module()(qt, P_t, R, P_n, R)
    w = st.weight_["position"]
    ga, gb = st.model_gp_.predict(q[:5])[0], st.skeleton_gp_.predict(q[:5])[0]
    np.testing.assert_allclose(P.numpy(), w * (P_n.numpy() + ga) + (1 - w) * gb, atol=1e-12)
    r, rot = st.radius95(q[:5])
    assert rot is None and np.all(r > 0)


def test_skeleton_only_stack_and_its_state_round_trip():
    q, _, skel = _members()
    st = ResidualStack(seed=0, gp=FAST).fit(q, None, (skel, skel * 1e-3))
    assert st.model_gp_ is None and st.weight_ == {"position": 0.0, "orientation": 0.0}
    back = ResidualStack.from_dict(st.to_dict(), st.to_arrays())
    for a, b in zip(st.radius95(q[:7]), back.radius95(q[:7])):
        np.testing.assert_allclose(a, b, rtol=1e-9)
    with pytest.raises(ArmcalError, match="honest"):
        ResidualStack(gp=FAST).fit(q, (skel, None), (skel, None), None)


@pytest.fixture(scope="module")
def split():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meas, _ = simulate(ROBOT, "realistic", 500, seed=4)
    return meas.split((0.7, 0.3), seed=0)


@pytest.fixture(scope="module")
def stacked(split):
    train, _ = split
    params = {"max_epochs": 30, "hidden_pos": [32], "hidden_rot": [32], "batch_size": 64}
    return Calibrator(ROBOT, params=params, identification={"joint_errors": "none"}, keep_better=False, residual_gp=True, gp=FAST).fit(train)


def test_calibrator_applies_the_stack_and_saves_it(stacked, split, tmp_path):
    train, test = split
    cal = stacked
    assert cal.stack_ is not None and cal.uncertainty_ is cal.stack_ and cal.uncertainty_info_["mean_applied"]
    assert cal.uncertainty_info_["n_scale"] == cal.validation_["n"]
    plain = Calibrator(ROBOT, params=cal.params, identification={"joint_errors": "none"}, keep_better=False, gp=FAST).fit(train)
    assert plain.stack_ is None
    P, _ = cal.predict(test.q, test.session, test.target)
    P0, _ = plain.predict(test.q, test.session, test.target)
    assert not np.allclose(P, P0)  # the stack changes the prediction ...
    u = cal.pose_uncertainty(test.q, test.session, test.target)
    assert np.all(u["pos_r95_mm"] > 0) and np.all(u["rot_r95_deg"] > 0)
    cal.save(tmp_path / "m")
    back = load(tmp_path / "m")
    np.testing.assert_allclose(back.predict(test.q, test.session, test.target)[0], P, atol=1e-9)  # ... and it is saved
    np.testing.assert_allclose(back.pose_uncertainty(test.q, test.session, test.target)["pos_r95_mm"], u["pos_r95_mm"], rtol=1e-9)
    from armcal.export import export_torchscript

    f = export_torchscript(back, tmp_path / "m.pt")  # the stack's GP means are exported with it
    T = torch.jit.load(str(f))(torch.as_tensor(test.q)).numpy()
    Pb, _ = back.predict_base(test.q, test.target)
    np.testing.assert_allclose(T[:, :3, 3], Pb, atol=1e-9)


def test_stack_jacobian_is_differentiable(stacked, split):
    _, test = split
    q = torch.as_tensor(test.q[:3]).requires_grad_(True)
    tools = stacked.geometric_.tool_matrices(test.target[:3] if test.target is not None else None, 3)
    T = stacked.forward_module()(q, tools)
    T[..., :3, 3].sum().backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


def test_few_pose_numpy_pass_is_the_torch_pass(stacked, split):
    """Up to FEW_POSES poses predict runs the stack in NumPy (StackMeans.forward_numpy, the
    output GPs' NumPy predictions): the same poses, radii and uncertainty as the torch pass."""
    from armcal.learning.forward import FEW_POSES

    _, test = split
    q, sess, tgt = test.q[:5], test.session[:5], None if test.target is None else test.target[:5]
    many = np.concatenate([test.q[:5], test.q[: FEW_POSES + 1]])  # more than FEW_POSES: the torch pass
    P, R = stacked.predict(q, sess, tgt)
    Pm, Rm = stacked.predict(many, np.concatenate([sess, test.session[: FEW_POSES + 1]]), None if tgt is None else np.concatenate([tgt, test.target[: FEW_POSES + 1]]))
    np.testing.assert_allclose(P, Pm[:5], atol=1e-8)  # the networks run in float32 in both passes
    np.testing.assert_allclose(R, Rm[:5], atol=1e-10)
    u, um = stacked.stack_.radius95(q), stacked.stack_.radius95(many)
    for a, b in zip(u, um):
        np.testing.assert_allclose(a, b[:5], rtol=1e-9)
    full, pos = stacked.pose_uncertainty(q), stacked.pose_uncertainty(q, orientation=False)
    np.testing.assert_allclose(pos["pos_r95_mm"], full["pos_r95_mm"], rtol=1e-12)
    assert pos["rot_r95_deg"] is None and full["rot_r95_deg"] is not None


def test_gp_mean_in_place_and_differentiable_paths_agree(stacked, split):
    """Without autograd the GP means run in NumPy's blocks (in Python) or fill one kernel buffer
    in place (a scripted module); with it, the plain differentiable expression: the same means
    to rounding."""
    _, test = split
    q = torch.as_tensor(test.q[:300])
    x = torch.cat([torch.sin(q), torch.cos(q)], dim=-1)
    means = stacked.stack_.module()
    for part in (means.a_pos, means.b_pos, means.a_rot, means.b_rot):
        scripted = torch.jit.script(part)
        with torch.no_grad():
            fast, in_place = part(x), scripted(x)
        slow = part(x.clone().requires_grad_(True))
        assert slow.requires_grad
        np.testing.assert_allclose(fast.numpy(), slow.detach().numpy(), rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(in_place.numpy(), slow.detach().numpy(), rtol=1e-10, atol=1e-13)


def test_batched_prediction_on_two_threads_is_the_one_thread_one(stacked, split, monkeypatch):
    """With num_threads > 1 the chunks of a batch run in worker threads, each on one torch and
    BLAS thread: the poses and radii of one thread, bit for bit."""
    import armcal.fitting.forward as forward

    _, test = split
    monkeypatch.setattr(forward, "_GP_CHUNK", 32)  # several chunks per worker
    q = test.q
    stacked.num_threads = 1
    one = stacked.predict_base(q), stacked.pose_uncertainty(q)
    try:
        stacked.num_threads = 2
        two = stacked.predict_base(q), stacked.pose_uncertainty(q)
    finally:
        stacked.num_threads = 1
    for a, b in zip(one[0], two[0]):
        assert np.array_equal(a, b)
    for k in ("pos_r95_mm", "rot_r95_deg"):
        assert np.array_equal(one[1][k], two[1][k])


def test_skeleton_only_stack_is_judged_by_the_chain_held_out():
    """A skeleton with many parameters for its poses fits its own poses closely: its in-sample
    residuals are small, its K-fold (honest) ones are not. With nothing in them that q explains,
    the GP's correction is not applied, and the radii of new poses cover errors like the honest
    ones (judged on the in-sample residuals it was applied and its radii scaled to them). With a
    smooth error in every fold's residuals, the chain (fold skeleton, then a GP on its residuals
    of the other folds) shows the GP's gain, and the correction is applied."""
    rng = np.random.default_rng(3)
    n, k = 60, 5
    q = rng.uniform(-2.5, 2.5, size=(n, 6))
    fold = rng.permutation(n) % k
    in_sample = rng.normal(0.0, 0.005, size=(n, 3))
    noise = rng.normal(0.0, 0.03, size=(k, n, 3))  # fold skeleton k's residuals, unrelated to q
    st = ResidualStack(seed=0, gp=FAST).fit(q, None, (in_sample, None), skeleton_folds=(fold, noise, None))
    honest = noise[fold, np.arange(n)]
    assert st.applied_ == {"position": False}
    assert st.honest_["position"] == pytest.approx(np.linalg.norm(honest, axis=1).mean(), rel=1e-12)
    q_new = rng.uniform(-2.5, 2.5, size=(400, 6))  # new poses meet errors like the honest ones
    r_pos, _ = st.radius95(q_new)
    assert np.mean(np.linalg.norm(rng.normal(0.0, 0.03, size=(400, 3)), axis=1) <= r_pos) >= 0.9

    smooth = 0.2 * np.stack([np.sin(q[:, 0]), np.cos(q[:, 1]), np.sin(q[:, 0] + q[:, 1])], axis=1)
    folds = smooth + 0.1 * noise
    st = ResidualStack(seed=0, gp=FAST).fit(q, None, (smooth + in_sample, None), skeleton_folds=(fold, folds, None))
    assert st.applied_ == {"position": True}
    assert st.honest_["position"] < 0.5 * np.linalg.norm(folds[fold, np.arange(n)], axis=1).mean()
