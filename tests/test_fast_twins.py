"""The NumPy fast paths of the compensation (few rows, no torch overhead) agree with their torch
(or loop) twins: forward kinematics, the skeleton Jacobian, frame vectors, the rotation log of
the solver's residual, the damped step, configuration flags and the 2π wrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from armcal.compensate.arm import wrap_into_limits
from armcal.geometry.ik import dls_step, skeleton_jacobian, skeleton_jacobian_numpy
from armcal.geometry.kinematics import forward_kinematics, forward_kinematics_numpy, frame_vectors_numpy
from armcal.geometry.rotations import rotation_error, rotation_error_numpy, so3_exp
from armcal.model.configuration import configuration_flags
from armcal.model.robot import load_robot

SHAPES = [(), (1,), (7,), (2, 3)]


def _table(name: str) -> torch.Tensor:
    dh = load_robot(name).dh_table().clone()
    dh[:, 4] += 0.01  # a Hayati beta on every link
    dh[:, 1] += 0.003
    return dh


@pytest.mark.parametrize("name", ["staubli_tx2_90l", "ur10"])
@pytest.mark.parametrize("convention", ["standard", "modified"])
@pytest.mark.parametrize("shape", SHAPES)
def test_forward_kinematics_numpy_matches_torch(name, convention, shape):
    dh = _table(name)
    q = np.random.default_rng(1).uniform(-3, 3, shape + (6,))
    tool = np.eye(4)
    tool[:3, 3] = [1.0, -2.0, 120.0]
    T, L = forward_kinematics(torch.as_tensor(q), dh, convention, tool=torch.as_tensor(tool), return_links=True)
    Tn, Ln = forward_kinematics_numpy(q, dh, convention, tool=tool, return_links=True)
    assert Tn.shape == tuple(T.shape) and Ln.shape == tuple(L.shape)
    np.testing.assert_allclose(Tn, T.numpy(), atol=1e-9)
    np.testing.assert_allclose(Ln, L.numpy(), atol=1e-9)
    np.testing.assert_allclose(forward_kinematics_numpy(q, dh, convention), forward_kinematics(torch.as_tensor(q), dh, convention).numpy(), atol=1e-9)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_frame_vectors_numpy_are_the_link_frames(convention):
    dh = _table("staubli_tx2_90l")
    q = np.random.default_rng(2).uniform(-3, 3, (2, 3, 6))
    _, L = forward_kinematics(torch.as_tensor(q), dh, convention, return_links=True)
    for k in range(1, 7):
        V = frame_vectors_numpy(q, dh, convention, k, np.eye(4))  # the columns of T_base_k
        np.testing.assert_allclose(V, np.swapaxes(L[..., k - 1, :, :].numpy(), -1, -2), atol=1e-9)
    with pytest.raises(ValueError):
        frame_vectors_numpy(q, dh, convention, 7, np.eye(4))


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_skeleton_jacobian_numpy_matches_torch(convention):
    dh = _table("ur10")
    q = np.random.default_rng(3).uniform(-3, 3, (5, 6))
    tool = np.tile(np.eye(4), (5, 1, 1))
    tool[:, :3, 3] = [3.0, 1.0, 80.0]
    T, J = skeleton_jacobian(torch.as_tensor(q), dh, convention, torch.as_tensor(tool))
    Tn, Jn = skeleton_jacobian_numpy(q, dh, convention, tool)
    np.testing.assert_allclose(Tn, T.numpy(), atol=1e-9)
    np.testing.assert_allclose(Jn, J.numpy(), atol=1e-9)


def test_rotation_error_numpy_matches_torch_near_zero_and_pi():
    rng = np.random.default_rng(4)
    axis = rng.normal(size=(120, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.concatenate([rng.uniform(0, math.pi, 60), np.full(20, 1e-6), np.full(20, math.pi - 1e-7), np.full(10, math.pi), np.zeros(10)])
    R_pred = so3_exp(torch.as_tensor(rng.normal(size=(120, 3)))).numpy()
    R_meas = so3_exp(torch.as_tensor(axis * angle[:, None])).numpy() @ R_pred
    expected = rotation_error(torch.as_tensor(R_meas), torch.as_tensor(R_pred)).numpy()
    np.testing.assert_allclose(rotation_error_numpy(R_meas, R_pred), expected, atol=1e-9)


def test_dls_step_numpy_matches_torch():
    rng = np.random.default_rng(5)
    J, e, lam = rng.normal(size=(4, 6, 6)), rng.normal(size=(4, 6)), rng.uniform(0, 1, 4)
    out = dls_step(J, e, lam)
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, dls_step(torch.as_tensor(J), torch.as_tensor(e), torch.as_tensor(lam)).numpy(), atol=1e-12)


@pytest.mark.parametrize("name,family", [("staubli_tx2_90l", "staubli"), ("ur10", "ur")])
@pytest.mark.parametrize("n", [1, 300])  # the link-frame path for a few poses, the vector chains for many
def test_configuration_flags_match_the_torch_frames(name, family, n):
    robot = load_robot(name)
    q = np.random.default_rng(6).uniform(-3, 3, (n, 6))
    _, L = forward_kinematics(torch.as_tensor(q), robot.dh_table(), robot.convention, return_links=True)
    p_w, x1 = L[:, 4, :3, 3].numpy(), L[:, 0, :3, 0].numpy()
    shoulder = np.sign((p_w * x1).sum(-1))
    wrap = lambda x: x - 2 * math.pi * np.ceil((x - math.pi) / (2 * math.pi))  # noqa: E731
    if family == "staubli":
        expected = np.stack([shoulder, np.sign(wrap(q[:, 2])), np.sign(wrap(q[:, 4]))], axis=-1)
    else:
        expected = np.stack([shoulder, -np.sign(np.sin(q[:, 2])) * shoulder, np.sign(np.sin(q[:, 4]))], axis=-1)
    flags = configuration_flags(q, robot, family)
    assert flags.dtype == np.int8 and flags.shape == (n, 3)
    np.testing.assert_array_equal(flags, expected.astype(np.int8))
    np.testing.assert_array_equal(configuration_flags(q.reshape(1, n, 6), robot, family), flags[None])


def _wrap_loop(q, lim, ref):
    """The loop twin of wrap_into_limits: turns −2…2 in order, the first nearest kept."""
    out, best = q.copy(), np.full(q.shape, np.inf)
    for k in range(-2, 3):
        cand = q + 2.0 * math.pi * k
        inside = (cand >= lim[:, 0] - 1e-9) & (cand <= lim[:, 1] + 1e-9)
        dist = np.where(inside, np.abs(cand - ref), np.inf)
        take = dist < best
        out, best = np.where(take, cand, out), np.where(take, dist, best)
    return out


@pytest.mark.parametrize("shape", [(1,), (50,), (5, 8)])
def test_wrap_into_limits_matches_its_loop_twin(shape):
    rng = np.random.default_rng(7)
    lim = np.radians([[-180, 180], [-130, 147], [-145, 145], [-270, 270], [-115, 140], [-270, 270]])
    q, ref = rng.uniform(-9, 9, shape + (6,)), rng.uniform(-3, 3, shape + (6,))
    q[..., 0].flat[::3] = np.nan
    np.testing.assert_array_equal(wrap_into_limits(q, lim, ref), _wrap_loop(q, lim, ref))
    np.testing.assert_array_equal(wrap_into_limits(q, lim, ref[(0,) * len(shape)]), _wrap_loop(q, lim, ref[(0,) * len(shape)]))


def test_so3_exp_numpy_matches_torch_near_zero_and_beyond():
    from armcal.geometry.rotations import so3_exp_numpy

    rng = np.random.default_rng(2)
    v = np.concatenate([rng.normal(size=(20, 3)), 1e-7 * rng.normal(size=(5, 3)), np.zeros((1, 3)), [[np.pi - 1e-9, 0.0, 0.0]]])
    np.testing.assert_allclose(so3_exp_numpy(v), so3_exp(torch.as_tensor(v)).numpy(), atol=1e-14)
    assert so3_exp_numpy(v[0]).shape == (3, 3) and so3_exp_numpy(v.reshape(3, 9, 3)).shape == (3, 9, 3, 3)


@pytest.mark.parametrize("name", ["staubli_tx2_90l", "ur10"])
def test_polished_attempts_carry_the_frames_of_their_solutions(name):
    """The skeleton polish hands on the link frames of its last pass where that pass was at the
    solutions: the flags read from them are those configuration_flags computes."""
    from armcal.compensate.skeleton_ik import solve_ik_pairs
    from armcal.model.configuration import configuration_family, flags_from_frames

    robot = load_robot(name)
    family = configuration_family(robot)
    rng = np.random.default_rng(8)
    q_true = rng.uniform(-2.5, 2.5, (3, 6))
    T = forward_kinematics(torch.as_tensor(q_true), robot.dh_table(), robot.convention)
    starts = (q_true + rng.normal(0.0, 0.01, q_true.shape))[:, None, :]  # one start a row, close by
    a = solve_ik_pairs(robot, T.numpy(), torch.eye(4, dtype=torch.float64).expand(3, 4, 4), starts, np.arange(3), np.zeros(3, dtype=np.int64),
                        orientation=True, max_iterations=50, tol_mm=1e-6, tol_deg=1e-6, orientation_weight=1000.0)
    assert a.converged.all() and a.frames is not None
    _, L = forward_kinematics(torch.as_tensor(a.q), robot.dh_table(), robot.convention, return_links=True)
    np.testing.assert_allclose(a.frames[:, :, :3, 3], L[..., :3, 3].numpy(), atol=1e-6)  # the frames of the solutions (2π turns aside)
    np.testing.assert_array_equal(flags_from_frames(a.q, a.frames[:, 4, :3, 3], a.frames[:, 0, :3, 0], family), configuration_flags(a.q, robot, family))
