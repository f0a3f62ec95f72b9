"""The hybrid forward pass's fast paths (learning/forward.py) against their references: the
few-pose chain against chain_frames, the NumPy twin against the torch pass, the fade shortcut
against fade_weight, and the NumPy pass's arrays against later changes of the module."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from armcal.geometry.kinematics import chain_frames, forward_kinematics_naive, link_constants
from armcal.learning.forward import FEW_POSES, HybridForward, JointRegion, _chain_numpy, chain_end, fade_weight, link_parts
from armcal.learning.networks import ResidualNetworks
from armcal.model.robot import Joint, Robot, load_robot


def _robot(convention: str) -> Robot:
    if convention == "standard":
        return load_robot("staubli_tx2_90l")
    rows = [(0.0, 0.0, 400.0, 5.0, 0.0), (150.0, -90.0, 0.0, -90.0, 0.0), (600.0, 0.0, 0.0, 3.0, 0.4), (120.0, -90.0, 640.0, 0.0, 0.0), (0.0, 90.0, 0.0, -2.0, 0.0), (0.0, -90.0, 0.0, 180.0, 0.0)]
    return Robot("test_modified", tuple(Joint(a=a, alpha=al, d=d, theta=th, beta=be, min=-170.0, max=170.0) for a, al, d, th, be in rows), convention="modified")


def _model(convention: str = "standard") -> tuple[HybridForward, ResidualNetworks]:
    torch.manual_seed(0)
    nets = ResidualNetworks().eval()
    with torch.no_grad():  # visible corrections
        for branch in (nets.position, nets.orientation):
            branch.net[-1].weight.mul_(10.0)
    nets.set_scalers(torch.linspace(-0.2, 0.2, 90, dtype=torch.float64), torch.linspace(0.5, 1.5, 90, dtype=torch.float64), [0.1, -0.2, 0.3], [0.5, 0.4, 0.3])
    region = JointRegion(np.zeros(6), np.full(6, 1.2))
    return HybridForward(_robot(convention), None, nets, {"position": "network", "orientation": "network"}, region), nets


@pytest.mark.parametrize("convention", ["standard", "modified"])
@pytest.mark.parametrize("n", [1, 7, 40])
def test_chain_end_and_its_numpy_twin_equal_chain_frames(convention, n):
    robot = _robot(convention)
    dh = robot.dh_table().to(torch.float64)
    links = link_constants(dh, convention)
    q = torch.as_tensor(np.random.default_rng(n).uniform(-3.0, 3.0, (n, 6)))
    ref = chain_frames(q, dh, links, convention)[-1]
    parts = link_parts(dh, links, convention)
    T = chain_end(q, dh[:, 3], parts)
    assert T.shape == (n, 4, 4) and T.dtype == torch.float64
    assert (T - ref)[:, :3, 3].abs().max() < 1e-9 and (T - ref)[:, :3, :3].abs().max() < 1e-12
    Tn = _chain_numpy(q.numpy(), dh[:, 3].numpy(), parts.numpy())
    assert np.abs(Tn - T.numpy())[:, :3, 3].max() < 1e-9 and np.abs(Tn - T.numpy())[:, :3, :3].max() < 1e-12
    # and a reference nobody here optimised: elementary matrices, one pose at a time
    np.testing.assert_allclose(T.numpy(), forward_kinematics_naive(q.numpy(), dh.numpy(), convention), atol=1e-9)


def test_chain_end_is_differentiable():
    dh = load_robot("staubli_tx2_90l").dh_table().to(torch.float64)
    parts = link_parts(dh, link_constants(dh, "standard"), "standard")
    q = torch.as_tensor(np.random.default_rng(0).uniform(-1.0, 1.0, (2, 6))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: chain_end(x, dh[:, 3], parts), (q,), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_few_and_many_poses_take_different_chains_to_the_same_pose(convention):
    model, _ = _model(convention)
    q = torch.as_tensor(np.random.default_rng(2).uniform(-1.0, 1.0, (FEW_POSES + 5, 6)))
    tool = torch.eye(4, dtype=torch.float64)
    with torch.inference_mode():
        P_many, R_many = model.skeleton_pose(q, tool)
        few = [model.skeleton_pose(q[i : i + 1], tool) for i in range(len(q))]
        T_many = model(q, tool)
        T_few = torch.cat([model(q[i : i + 1], tool) for i in range(len(q))])
    assert (P_many - torch.cat([p for p, _ in few])).abs().max() < 1e-9
    assert (R_many - torch.cat([r for _, r in few])).abs().max() < 1e-12
    assert (T_many - T_few).abs().max() < 1e-6  # the float32 networks round differently on other batch shapes


def test_fade_shortcut_matches_fade_weight():
    model, _ = _model()
    q = torch.as_tensor(np.random.default_rng(3).uniform(-1.0, 1.0, (5, 6)))
    assert model.fade(q) is None  # all inside: no weights computed
    q[2, 1] = 1.25  # inside the fade band
    w = model.fade(q)
    torch.testing.assert_close(w, fade_weight(q, model.center, model.half_width, math.radians(10.0)), atol=0, rtol=0)
    assert w[2] < 1.0 and bool((w[[0, 1, 3, 4]] == 1.0).all())


def test_numpy_pass_follows_in_place_updates_and_copies():
    model, nets = _model()
    rng = np.random.default_rng(4)
    q = rng.uniform(-1.0, 1.0, (3, 6))
    tool = np.eye(4)
    first = model.forward_numpy(q, tool)
    nets.set_scalers(nets.x_mean, nets.x_std, [1.0, 2.0, 3.0], nets.p_std)  # in place, after the first call
    with torch.no_grad():
        nets.orientation.net[0].weight.mul_(1.5)
    moved = model.forward_numpy(q, tool)
    with torch.inference_mode():
        ref = model(torch.as_tensor(q), torch.as_tensor(tool)).numpy()
    assert np.abs(moved - first)[:, :3, 3].max() > 0.5
    assert np.abs(moved - ref)[:, :3, 3].max() < 1e-9 and np.abs(moved - ref)[:, :3, :3].max() < 1e-12
    twin = copy.deepcopy(model)
    with torch.no_grad():
        twin.networks.position.net[-1].bias.add_(1.0)  # the copy's own tensors
    with torch.inference_mode():
        ref_twin = twin(torch.as_tensor(q), torch.as_tensor(tool)).numpy()
    assert np.abs(twin.forward_numpy(q, tool) - ref_twin)[:, :3, 3].max() < 1e-9
    assert np.abs(model.forward_numpy(q, tool) - moved).max() == 0.0  # the original is untouched


def test_pose_numpy_takes_one_frame_or_one_per_row():
    model, _ = _model()
    rng = np.random.default_rng(5)
    q = rng.uniform(-1.0, 1.0, (4, 6))
    base = np.eye(4)
    base[:3, 3] = [10.0, -20.0, 30.0]
    P1, R1 = model.pose_numpy(q, np.eye(4), base)
    P2, R2 = model.pose_numpy(q, np.broadcast_to(np.eye(4), (4, 4, 4)), np.broadcast_to(base, (4, 4, 4)))
    assert P1.flags.c_contiguous and R1.flags.c_contiguous and P1.shape == (4, 3) and R1.shape == (4, 3, 3)
    np.testing.assert_allclose(P1, P2, atol=1e-12)
    np.testing.assert_allclose(R1, R2, atol=1e-15)
    P0, _ = model.pose_numpy(q, np.eye(4))
    np.testing.assert_allclose(P1 - P0, np.broadcast_to([10.0, -20.0, 30.0], (4, 3)), atol=1e-9)


def test_numpy_twin_with_dropout_layers_in_eval_mode():
    torch.manual_seed(1)
    nets = ResidualNetworks(hidden_pos=[32, 16], hidden_rot=[32, 16], dropout_pos=0.3, dropout_rot=0.2).eval()
    with torch.no_grad():
        nets.position.net[-1].weight.mul_(10.0)
    model = HybridForward(_robot("standard"), None, nets, {"position": "network", "orientation": "network"}, None)
    q = np.random.default_rng(6).uniform(-2.0, 2.0, (5, 6))
    with torch.inference_mode():
        ref = model(torch.as_tensor(q), torch.eye(4, dtype=torch.float64)).numpy()
    T = model.forward_numpy(q, np.eye(4))
    assert np.abs(T - ref)[:, :3, 3].max() < 1e-9 and np.abs(T - ref)[:, :3, :3].max() < 1e-12
    nets.train()
    assert model.forward_numpy(q, np.eye(4)) is None  # dropout active: the torch pass


@pytest.mark.parametrize("convention", ["standard", "modified"])
@pytest.mark.parametrize("kind", ["harmonics", "gravity", "all"])
def test_joint_error_numpy_twin_matches_torch(convention, kind):
    from armcal.model.joint_errors import JointErrorModel

    robot = _robot(convention)
    joints = JointErrorModel.for_kind(kind, robot)
    rng = np.random.default_rng(7)
    joints.coefficients = rng.normal(0.0, 1e-3, joints.coefficients.shape)
    q = rng.uniform(-3.0, 3.0, (5, 6))
    ref = joints.delta_q(torch.as_tensor(q)).numpy()
    assert np.abs(ref).max() > 1e-4  # visible joint errors
    np.testing.assert_allclose(joints.delta_q_numpy(q), ref, rtol=0, atol=1e-15)
    module = joints.module()
    np.testing.assert_allclose(module.forward_numpy(q), module(torch.as_tensor(q)).numpy(), rtol=0, atol=1e-15)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_numpy_pass_of_a_model_with_joint_errors_matches_torch(convention):
    from armcal.model.joint_errors import JointErrorModel

    _, nets = _model(convention)
    robot = _robot(convention)
    joints = JointErrorModel.for_kind("all", robot)
    joints.coefficients = np.random.default_rng(8).normal(0.0, 1e-3, joints.coefficients.shape)
    model = HybridForward(robot, joints, nets, {"position": "network", "orientation": "network"}, JointRegion(np.zeros(6), np.full(6, 1.2)))
    q = np.random.default_rng(9).uniform(-1.0, 1.0, (3, 6))
    tool = np.eye(4)
    tool[:3, 3] = [0.0, 5.0, 100.0]
    T = model.forward_numpy(q, tool)
    assert T is not None  # the joint-error model no longer sends a few poses down the torch pass
    with torch.inference_mode():
        ref = model(torch.as_tensor(q), torch.as_tensor(tool)).numpy()
        plain = HybridForward(robot, None, nets, {"position": "network", "orientation": "network"}, JointRegion(np.zeros(6), np.full(6, 1.2)))(torch.as_tensor(q), torch.as_tensor(tool)).numpy()
    assert np.abs(ref - plain)[:, :3, 3].max() > 0.1  # the joint errors move the pose
    assert np.abs(T - ref)[:, :3, 3].max() < 1e-9 and np.abs(T - ref)[:, :3, :3].max() < 1e-12


def test_a_calibrated_model_with_joint_errors_predicts_a_few_poses_as_a_batch():
    """Calibrator.predict of a model with joint errors: a few poses (the NumPy pass) land where the
    same poses do inside a batch (the torch pass)."""
    from armcal.calibrator import Calibrator
    from armcal.simulate import sample_joints, simulate

    robot = load_robot("staubli_tx2_90l")
    meas, _ = simulate(robot, "realistic", 200, seed=3)
    cal = Calibrator(robot, method="lm", identification={"joint_errors": "all"}).fit(meas)
    assert cal.geometric_.joints is not None and np.abs(cal.geometric_.joints.coefficients).max() > 0
    q = sample_joints(robot, FEW_POSES + 4, np.random.default_rng(10))
    P_few, R_few = cal.predict(q[:3])
    P_all, R_all = cal.predict(q)
    np.testing.assert_allclose(P_few, P_all[:3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(R_few, R_all[:3], rtol=0, atol=1e-12)


def _joint_error_features_loop(q, dh, convention, harmonics, gravity, g, orders, lever_mm):
    """The loop twin of joint_error_features: one column per feature, in feature order."""
    from armcal.geometry.kinematics import joint_axis_frames

    cols, n = [], dh.shape[0]
    if harmonics:
        for j in range(n):
            for k in orders:
                cols += [torch.sin(k * q[:, j]), torch.cos(k * q[:, j])]
    if gravity:
        links = torch.stack(chain_frames(q, dh, link_constants(dh, convention), convention), dim=1)
        frames = torch.cat([torch.eye(4, dtype=q.dtype).expand(q.shape[0], 1, 4, 4), links], dim=1)
        points = [frames[:, p, :3, 3] for p in range(n + 1)] + [frames[:, n, :3, 3] + lever_mm * frames[:, n, :3, 2]]
        axes = joint_axis_frames(links, convention)
        for j in range(n):
            for p in range(j + 1, n + 2):
                tau = (torch.linalg.cross(axes[:, j, :3, 2], points[p] - axes[:, j, :3, 3]) * 1e-3) @ g
                cols.append(torch.where(tau.abs() < 1e-12, torch.zeros_like(tau), tau))
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize("convention", ["standard", "modified"])
@pytest.mark.parametrize("kinds", [(True, False), (False, True), (True, True)])
def test_joint_error_features_match_their_loop_twin_in_values_gradients_and_torchscript(convention, kinds):
    from armcal.model.joint_errors import HARMONICS, TOOL_LEVER_MM, joint_error_features

    dh = _robot(convention).dh_table().to(torch.float64)
    g = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    q = torch.tensor(np.random.default_rng(11).uniform(-3.0, 3.0, (4, 6)), requires_grad=True)
    args = (dh, convention, *kinds, g, list(HARMONICS), TOOL_LEVER_MM)
    fast = joint_error_features(q, dh, link_constants(dh, convention), convention, harmonics=kinds[0], gravity=kinds[1], gravity_dir=g, orders=list(HARMONICS), tool_lever_mm=TOOL_LEVER_MM)
    slow = _joint_error_features_loop(q, *args)
    assert fast.shape == slow.shape
    np.testing.assert_allclose(fast.detach().numpy(), slow.detach().numpy(), rtol=0, atol=1e-15)
    w = torch.tensor(np.random.default_rng(12).normal(size=fast.shape[1]))
    (g_fast,) = torch.autograd.grad((fast * w).sum(), q)
    (g_slow,) = torch.autograd.grad((slow * w).sum(), q)
    np.testing.assert_allclose(g_fast.numpy(), g_slow.numpy(), rtol=0, atol=1e-13)
    scripted = torch.jit.script(joint_error_features)
    np.testing.assert_allclose(scripted(q.detach(), dh, link_constants(dh, convention), convention, harmonics=kinds[0], gravity=kinds[1], gravity_dir=g,
                                    orders=list(HARMONICS), tool_lever_mm=TOOL_LEVER_MM).numpy(),
                               slow.detach().numpy(), rtol=0, atol=1e-15)
