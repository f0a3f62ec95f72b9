"""DH forward kinematics: batched vs naive twin, elementary-matrix chains, published poses, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from armcal.geometry.kinematics import CONVENTIONS, DH_COLUMNS, dh_transform, forward_kinematics, forward_kinematics_naive
from armcal.model.robot import load_robot

from helpers import rx as _rx, ry as _ry, rz as _rz, tx as _tx, tz as _tz

SHAPES = [(), (1,), (7,), (2, 3)]


# ----------------------------------------------------------------- independent numpy references


def _chain(q, dh, convention):
    """Hand-multiplied chain of elementary matrices (written here, not taken from armcal)."""
    T = np.eye(4)
    for qi, (a, alpha, d, theta, beta) in zip(q, np.asarray(dh, dtype=np.float64)):
        th = qi + theta
        if convention == "standard":
            T = T @ _rz(th) @ _tz(d) @ _tx(a) @ _rx(alpha) @ _ry(beta)
        else:
            T = T @ _rx(alpha) @ _tx(a) @ _ry(beta) @ _rz(th) @ _tz(d)
    return T


def _random_table(rng, beta=True) -> torch.Tensor:
    dh = np.column_stack(
        [
            rng.uniform(-600, 600, 6),  # a mm
            rng.uniform(-math.pi, math.pi, 6),  # alpha rad
            rng.uniform(-600, 600, 6),  # d mm
            rng.uniform(-math.pi, math.pi, 6),  # theta offset rad
            rng.uniform(-0.1, 0.1, 6) if beta else np.zeros(6),  # beta rad
        ]
    )
    return torch.tensor(dh)


def _random_pose(rng) -> np.ndarray:
    rv = rng.normal(size=3)
    T = _rz(rv[0]) @ _ry(rv[1]) @ _rx(rv[2])
    T[:3, 3] = rng.uniform(-2000, 2000, 3)
    return T


def _ur_table(name) -> torch.Tensor:
    return load_robot(name).dh_table()


# ----------------------------------------------------------------- batched vs naive vs hand chain


@pytest.mark.parametrize("convention", CONVENTIONS)
@pytest.mark.parametrize("with_beta", [False, True])
@pytest.mark.parametrize("shape", SHAPES)
def test_forward_kinematics_matches_naive_and_hand_chain(convention, with_beta, shape):
    rng = np.random.default_rng([CONVENTIONS.index(convention), int(with_beta), len(shape)])
    dh = _random_table(rng, beta=with_beta)
    q = rng.uniform(-math.pi, math.pi, size=(*shape, 6))
    T = forward_kinematics(torch.tensor(q), dh, convention)
    assert T.shape == (*shape, 4, 4) and T.dtype == torch.float64
    flat_q = q.reshape(-1, 6)
    naive = forward_kinematics_naive(flat_q, dh.numpy(), convention).reshape(*shape, 4, 4)
    hand = np.stack([_chain(row, dh.numpy(), convention) for row in flat_q]).reshape(*shape, 4, 4)
    np.testing.assert_allclose(T.numpy(), naive, atol=1e-9, rtol=0)
    np.testing.assert_allclose(T.numpy(), hand, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(T[..., 3, :].numpy(), np.broadcast_to([0, 0, 0, 1.0], (*shape, 4)))


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_forward_kinematics_with_base_and_tool(convention):
    rng = np.random.default_rng(1)
    dh = _random_table(rng)
    base, tool = _random_pose(rng), _random_pose(rng)
    q = rng.uniform(-math.pi, math.pi, size=(5, 6))
    T = forward_kinematics(torch.tensor(q), dh, convention, base=torch.tensor(base), tool=torch.tensor(tool))
    naive = forward_kinematics_naive(q, dh.numpy(), convention, base=base, tool=tool)
    hand = np.stack([base @ _chain(row, dh.numpy(), convention) @ tool for row in q])
    np.testing.assert_allclose(T.numpy(), naive, atol=1e-8, rtol=0)
    np.testing.assert_allclose(T.numpy(), hand, atol=1e-8, rtol=0)
    # One base per pose (a batch of sessions) broadcasts like the joints.
    bases = np.stack([_random_pose(rng) for _ in range(5)])
    Tb = forward_kinematics(torch.tensor(q), dh, convention, base=torch.tensor(bases), tool=torch.tensor(tool))
    np.testing.assert_allclose(Tb.numpy(), np.stack([b @ _chain(r, dh.numpy(), convention) @ tool for b, r in zip(bases, q)]), atol=1e-8)


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_return_links_are_the_partial_chains(convention):
    rng = np.random.default_rng(2)
    dh = _random_table(rng)
    base, tool = _random_pose(rng), _random_pose(rng)
    q = rng.uniform(-math.pi, math.pi, size=(3, 6))
    T, links = forward_kinematics(torch.tensor(q), dh, convention, base=torch.tensor(base), tool=torch.tensor(tool), return_links=True)
    assert links.shape == (3, 6, 4, 4)
    for k in range(6):
        ref = np.stack([base @ _chain(row[: k + 1], dh.numpy()[: k + 1], convention) for row in q])
        np.testing.assert_allclose(links[:, k].numpy(), ref, atol=1e-8)
    np.testing.assert_allclose((links[:, -1] @ torch.tensor(tool)).numpy(), T.numpy(), atol=1e-8)


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_dh_transform_single_link_by_hand(convention):
    theta, d, a, alpha, beta = 0.7, 120.0, -45.0, -1.2, 0.03
    T = dh_transform(theta, d, a, alpha, beta, convention).numpy()
    if convention == "standard":
        ref = _rz(theta) @ _tz(d) @ _tx(a) @ _rx(alpha) @ _ry(beta)
    else:
        ref = _rx(alpha) @ _tx(a) @ _ry(beta) @ _rz(theta) @ _tz(d)
    np.testing.assert_allclose(T, ref, atol=1e-12)
    T0 = dh_transform(theta, d, a, alpha, None, convention).numpy()
    np.testing.assert_allclose(T0, dh_transform(theta, d, a, alpha, 0.0, convention).numpy(), atol=1e-15)


def test_modified_table_reproduces_the_standard_chain():
    """Independent cross-check of the two conventions: Tx(a)·Rx(α) = Rx(α)·Tx(a), so a standard
    chain equals a modified chain whose row i carries (a, α) of standard row i-1, followed by the
    tool Tx(a_6)·Rx(α_6)."""
    std = _ur_table("ur5e")
    mod = torch.zeros_like(std)
    mod[:, 2:4] = std[:, 2:4]  # d, theta stay with their joint
    mod[1:, 0:2] = std[:-1, 0:2]  # a, alpha move one row down
    a6, alpha6 = std[-1, 0].item(), std[-1, 1].item()
    tool = torch.tensor(_tx(a6) @ _rx(alpha6))
    rng = np.random.default_rng(3)
    q = torch.tensor(rng.uniform(-math.pi, math.pi, size=(10, 6)))
    np.testing.assert_allclose(
        forward_kinematics(q, mod, "modified", tool=tool).numpy(), forward_kinematics(q, std, "standard").numpy(), atol=1e-9
    )


# ----------------------------------------------------------------- dtype and input checks


def test_float32_joints_are_promoted_to_float64():
    rng = np.random.default_rng(4)
    dh = _random_table(rng)
    q32 = torch.tensor(rng.uniform(-3, 3, size=(4, 6)), dtype=torch.float32)
    T = forward_kinematics(q32, dh)
    assert T.dtype == torch.float64
    np.testing.assert_allclose(T.numpy(), forward_kinematics(q32.double(), dh).numpy(), atol=0, rtol=0)


def test_numpy_joints_are_accepted():
    dh = _ur_table("ur5e")
    q = np.zeros(6)
    np.testing.assert_allclose(forward_kinematics(q, dh).numpy(), forward_kinematics(torch.zeros(6, dtype=torch.float64), dh).numpy())


@pytest.mark.parametrize("fn", ["batched", "naive", "link"])
def test_unknown_convention_raises_value_error(fn):
    dh = _ur_table("ur5e")
    with pytest.raises(ValueError, match="convention"):
        if fn == "batched":
            forward_kinematics(torch.zeros(6, dtype=torch.float64), dh, "craig")
        elif fn == "naive":
            forward_kinematics_naive(np.zeros(6), dh.numpy(), "craig")
        else:
            dh_transform(0.0, 0.0, 0.0, 0.0, convention="Standard")


@pytest.mark.parametrize("n", [5, 7])
def test_wrong_joint_count_raises(n):
    with pytest.raises(ValueError, match="6 joints"):
        forward_kinematics(torch.zeros(n, dtype=torch.float64), _ur_table("ur5e"))


def test_dh_columns_order():
    assert DH_COLUMNS == ("a", "alpha", "d", "theta", "beta")


# ----------------------------------------------------------------- gradients vs central differences


def _central_jacobian(f, x: np.ndarray, h: float) -> np.ndarray:
    """d f / d x by central differences; f maps an array like x to an array."""
    f0 = f(x)
    J = np.zeros(f0.shape + x.shape)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        J[(...,) + idx] = (f(xp) - f(xm)) / (2 * h)
    return J


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_gradient_wrt_joints_matches_central_differences(convention):
    rng = np.random.default_rng(5)
    dh = _random_table(rng)
    tool = _random_pose(rng)
    q0 = rng.uniform(-math.pi, math.pi, size=6)
    J = torch.autograd.functional.jacobian(lambda q: forward_kinematics(q, dh, convention, tool=torch.tensor(tool))[:3, :], torch.tensor(q0))
    J_fd = _central_jacobian(lambda q: (_chain(q, dh.numpy(), convention) @ tool)[:3, :], q0, 1e-6)
    np.testing.assert_allclose(J.numpy(), J_fd, atol=1e-5, rtol=1e-7)


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_gradient_wrt_dh_table_matches_central_differences(convention):
    rng = np.random.default_rng(6)
    dh0 = _random_table(rng).numpy()
    q = rng.uniform(-math.pi, math.pi, size=(2, 6))
    qt = torch.tensor(q)
    dh = torch.tensor(dh0, requires_grad=True)
    T = forward_kinematics(qt, dh, convention)
    weights = torch.tensor(rng.normal(size=(2, 3, 4)))
    loss = (T[..., :3, :] * weights).sum()
    (grad,) = torch.autograd.grad(loss, dh)

    def loss_np(table):
        return np.array(sum(float(((_chain(row, table, convention)[:3, :]) * w).sum()) for row, w in zip(q, weights.numpy())))

    grad_fd = _central_jacobian(loss_np, dh0, 1e-6)
    np.testing.assert_allclose(grad.numpy(), grad_fd, atol=1e-4, rtol=1e-7)
    # Every column matters: a, alpha, d, theta, beta all get a non-zero gradient.
    assert (grad.abs().sum(0) > 0).all()


def test_gradcheck_float64_through_joints_and_table():
    rng = np.random.default_rng(7)
    dh = _random_table(rng).requires_grad_(True)
    q = torch.tensor(rng.uniform(-3, 3, size=(2, 6)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda q, dh: forward_kinematics(q, dh, "modified"), (q, dh), eps=1e-6, atol=1e-5)


# ----------------------------------------------------------------- published / hand-worked poses


def test_ur5e_zero_pose_published_flange_position():
    """UR5e at q = 0: x = a2 + a3, y = -(d4 + d6), z = d1 - d5 (Universal Robots DH page)."""
    T = forward_kinematics(torch.zeros(6, dtype=torch.float64), _ur_table("ur5e")).numpy()
    np.testing.assert_allclose(T[:3, 3], [-817.2, -232.9, 62.8], atol=1e-9)
    # Flange axes at q = 0 (hand-worked): x6 = x0, y6 = z0, z6 = -y0.
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_ur5e_upright_pose_by_hand():
    """q2 = -90°: the upper arm and forearm point straight up (a2, a3 < 0 along x2 = -z0).
    Flange at (-d5, -(d4 + d6), d1 - a2 - a3) with axes x6 = -z0, y6 = x0, z6 = -y0."""
    q = torch.tensor([0.0, -math.pi / 2, 0, 0, 0, 0], dtype=torch.float64)
    T = forward_kinematics(q, _ur_table("ur5e")).numpy()
    np.testing.assert_allclose(T[:3, 3], [-99.7, -232.9, 162.5 + 425.0 + 392.2], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], [[0, 1, 0], [0, 0, -1], [-1, 0, 0]], atol=1e-12)


def test_ur5e_base_rotation_rotates_the_zero_pose():
    q = torch.tensor([math.pi / 2, 0, 0, 0, 0, 0], dtype=torch.float64)
    T = forward_kinematics(q, _ur_table("ur5e")).numpy()
    np.testing.assert_allclose(T[:3, 3], [232.9, -817.2, 62.8], atol=1e-9)


def test_ur10_zero_pose():
    T = forward_kinematics(torch.zeros(6, dtype=torch.float64), _ur_table("ur10")).numpy()
    np.testing.assert_allclose(T[:3, 3], [-612.0 - 572.3, -(163.941 + 92.2), 127.3 - 115.7], atol=1e-9)


@pytest.mark.parametrize(
    "q_deg, position, R",
    [
        # Worked by hand from Table 1 (standard DH): the frames turn
        # x1 = x0, y1 = -z0, z1 = y0 (α1 = -90°); joint-2 offset -90° points x2 along z0 so the
        # 500 mm link goes up; the 50 mm d3 steps along y0; frame 3 ends aligned with the base;
        # d4 = 550 and d6 = 100 go up along z0.
        ([0, 0, 0, 0, 0, 0], [50.0, 50.0, 1150.0], np.eye(3)),
        # q5 = 90°: the wrist tips the 100 mm flange to +x0, flange frame = Ry(90°).
        ([0, 0, 0, 0, 90, 0], [150.0, 50.0, 1050.0], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
        # q1 = 90° rotates the zero pose about z0.
        ([90, 0, 0, 0, 0, 0], [-50.0, 50.0, 1150.0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]]),
    ],
)
def test_staubli_tx2_90l_poses_from_table_1(q_deg, position, R):
    dh = load_robot("staubli_tx2_90l").dh_table()
    T = forward_kinematics(torch.tensor(np.radians(q_deg)), dh, "standard").numpy()
    np.testing.assert_allclose(T[:3, 3], position, atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)


def test_staubli_tx2_90l_table_typed_in_independently():
    """The table as printed in the paper, typed here in degrees, gives the same poses as the built-in."""
    a = [50, 500, 0, 0, 0, 0]
    alpha = [-90, 0, 90, -90, 90, 0]
    d = [0, 0, 50, 550, 0, 100]
    theta = [0, -90, 90, 0, 0, 0]
    dh = torch.tensor(np.column_stack([a, np.radians(alpha), d, np.radians(theta), np.zeros(6)]))
    rng = np.random.default_rng(8)
    q = rng.uniform(-2, 2, size=(6, 6))
    np.testing.assert_allclose(
        forward_kinematics(torch.tensor(q), dh).numpy(), np.stack([_chain(r, dh.numpy(), "standard") for r in q]), atol=1e-9
    )
    builtin = load_robot("staubli_tx2_90l").dh_table()
    np.testing.assert_allclose(forward_kinematics(torch.tensor(q), builtin).numpy(), forward_kinematics(torch.tensor(q), dh).numpy(), atol=1e-9)
