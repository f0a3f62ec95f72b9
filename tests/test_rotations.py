"""Rotations and rigid frames, checked against scipy's ``Rotation`` and hand-made references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.linalg import polar
from scipy.spatial.transform import Rotation

from armcal.geometry.rotations import (
    make_pose,
    matrix_to_quat,
    matrix_to_rpy,
    pose_from_xyz_rpy,
    pose_inverse,
    pose_to_xyz_rpy,
    quat_to_matrix,
    rigid_registration,
    rotation_angle,
    rpy_to_matrix,
    se3_exp,
    skew,
    so3_exp,
    so3_log,
    special_procrustes,
    special_procrustes_naive,
    vee,
)

SHAPES = [(), (1,), (5,), (2, 3)]
DTYPES = [torch.float32, torch.float64]
# Per-dtype tolerances (absolute) for unit-scale quantities.
ATOL = {torch.float32: 2e-6, torch.float64: 1e-12}


def _rotvecs(shape, rng, min_angle=0.1, max_angle=3.0) -> np.ndarray:
    """Random rotation vectors (shape + (3,)) with angles uniform in [min_angle, max_angle] rad."""
    axis = rng.normal(size=(*shape, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(min_angle, max_angle, size=(*shape, 1))
    return axis * angle


def _unit_axis(rng) -> np.ndarray:
    a = rng.normal(size=3)
    return a / np.linalg.norm(a)


def _scipy_matrix(rotvec: np.ndarray) -> np.ndarray:
    flat = rotvec.reshape(-1, 3)
    return Rotation.from_rotvec(flat).as_matrix().reshape(*rotvec.shape[:-1], 3, 3)


# --------------------------------------------------------------------------- skew / vee


def test_skew_is_cross_product_and_vee_inverts_it():
    rng = np.random.default_rng(0)
    v, w = rng.normal(size=(2, 4, 3))
    K = skew(torch.tensor(v))
    np.testing.assert_allclose((K @ torch.tensor(w)[..., None])[..., 0].numpy(), np.cross(v, w), atol=1e-14)
    np.testing.assert_allclose(K.transpose(-1, -2).numpy(), -K.numpy(), atol=0)
    np.testing.assert_allclose(vee(K).numpy(), v, atol=1e-15)


# --------------------------------------------------------------------------- so3_exp / so3_log


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-7, 1e-5, 1e-3, 0.5, 2.0, 3.0, math.pi - 1e-3, math.pi - 1e-6])
def test_so3_exp_and_log_match_scipy(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 2**31)
    rv = np.stack([_unit_axis(rng) * angle for _ in range(4)])
    R_ref = Rotation.from_rotvec(rv).as_matrix()
    R = so3_exp(torch.tensor(rv))
    np.testing.assert_allclose(R.numpy(), R_ref, atol=1e-15, rtol=0)
    log = so3_log(torch.tensor(R_ref)).numpy()
    # Relative accuracy on the rotation vector: tiny angles must not be swamped by rounding.
    np.testing.assert_allclose(log, Rotation.from_matrix(R_ref).as_rotvec(), atol=1e-15 + 1e-9 * angle, rtol=1e-7)
    np.testing.assert_allclose(log, rv, atol=1e-15 + 1e-9 * max(angle, 1e-6), rtol=1e-7)


def test_so3_log_at_exactly_pi():
    """At π the axis sign is ambiguous: the result must be ±axis·π and map back to R."""
    rng = np.random.default_rng(1)
    axes = np.stack([_unit_axis(rng) for _ in range(6)] + [np.eye(3)[i] for i in range(3)])
    R_ref = Rotation.from_rotvec(axes * math.pi).as_matrix()
    log = so3_log(torch.tensor(R_ref))
    np.testing.assert_allclose(torch.linalg.vector_norm(log, dim=-1).numpy(), math.pi, atol=1e-12)
    cos = np.abs((log.numpy() / math.pi * axes).sum(-1))
    np.testing.assert_allclose(cos, 1.0, atol=1e-12)
    np.testing.assert_allclose(so3_exp(log).numpy(), R_ref, atol=1e-12)
    assert torch.isfinite(log).all()


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_exp_log_round_trip_shapes_and_dtypes(shape, dtype):
    rng = np.random.default_rng(2)
    rv = _rotvecs(shape, rng, 0.05, 3.1)
    t = torch.tensor(rv, dtype=dtype)
    R = so3_exp(t)
    assert R.shape == (*shape, 3, 3) and R.dtype == dtype
    np.testing.assert_allclose(R.double().numpy(), _scipy_matrix(rv), atol=ATOL[dtype] * 2)
    log = so3_log(R)
    assert log.shape == (*shape, 3) and log.dtype == dtype
    # float32 near π loses accuracy in the angle (1 - cos is tiny); 3.1 rad keeps it moderate.
    np.testing.assert_allclose(log.double().numpy(), rv, atol=1e-3 if dtype == torch.float32 else 1e-11)
    np.testing.assert_allclose(so3_exp(log).double().numpy(), R.double().numpy(), atol=ATOL[dtype] * 3)
    ang = rotation_angle(R)
    assert ang.shape == shape and ang.dtype == dtype
    np.testing.assert_allclose(ang.double().numpy(), np.linalg.norm(rv, axis=-1), atol=1e-3 if dtype == torch.float32 else 1e-11)


def test_rotation_angle_of_tiny_rotations_is_relative_accurate():
    for angle in [1e-12, 1e-9, 1e-6, 1e-4]:
        R = torch.tensor(Rotation.from_rotvec([0.0, angle, 0.0]).as_matrix())
        assert rotation_angle(R).item() == pytest.approx(angle, rel=1e-6)


def test_so3_log_gradcheck_away_from_0_and_pi():
    rng = np.random.default_rng(3)
    rv = _rotvecs((4,), rng, 0.3, 2.8)
    R = torch.tensor(_scipy_matrix(rv), requires_grad=True)
    assert torch.autograd.gradcheck(so3_log, (R,), eps=1e-6, atol=1e-7)


def test_so3_exp_gradcheck_including_small_angles():
    rng = np.random.default_rng(4)
    rv = np.concatenate([_rotvecs((3,), rng, 0.3, 3.0), _unit_axis(rng)[None] * 1e-3])
    assert torch.autograd.gradcheck(so3_exp, (torch.tensor(rv, requires_grad=True),), eps=1e-7, atol=1e-7)


def test_log_of_exp_has_identity_jacobian():
    rv = torch.tensor([0.3, -1.1, 0.7], dtype=torch.float64)
    J = torch.autograd.functional.jacobian(lambda v: so3_log(so3_exp(v)), rv)
    np.testing.assert_allclose(J.numpy(), np.eye(3), atol=1e-12)


def test_so3_exp_gradient_at_zero_is_skew_generator():
    """d/dv exp([v]^)|_0 = generators: dR/dv_k = [e_k]^ (finite, no NaN at exactly zero)."""
    J = torch.autograd.functional.jacobian(so3_exp, torch.zeros(3, dtype=torch.float64))  # (3, 3, 3)
    for k in range(3):
        np.testing.assert_allclose(J[..., k].numpy(), skew(torch.eye(3, dtype=torch.float64)[k]).numpy(), atol=1e-15)


# --------------------------------------------------------------------------- quaternions (w, x, y, z)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternions_match_scipy_scalar_first(shape, dtype):
    rng = np.random.default_rng(5)
    rv = _rotvecs(shape, rng, 0.0, 3.1)
    flat = Rotation.from_rotvec(rv.reshape(-1, 3))
    q_ref = flat.as_quat(scalar_first=True, canonical=True).reshape(*shape, 4)
    R_ref = flat.as_matrix().reshape(*shape, 3, 3)
    q = matrix_to_quat(torch.tensor(R_ref, dtype=dtype))
    assert q.shape == (*shape, 4) and q.dtype == dtype
    assert (q[..., 0] >= 0).all()
    np.testing.assert_allclose(q.double().numpy(), q_ref, atol=ATOL[dtype] * 3)
    R = quat_to_matrix(torch.tensor(q_ref, dtype=dtype))
    assert R.shape == (*shape, 3, 3) and R.dtype == dtype
    np.testing.assert_allclose(R.double().numpy(), R_ref, atol=ATOL[dtype] * 3)


def test_quaternion_sign_is_canonical_and_unnormalised_input_is_normalised():
    rng = np.random.default_rng(6)
    q_ref = Rotation.random(20, random_state=7).as_quat(scalar_first=True, canonical=True)
    scale = rng.uniform(0.1, 10.0, size=(20, 1)) * rng.choice([-1.0, 1.0], size=(20, 1))
    R = quat_to_matrix(torch.tensor(q_ref * scale))  # -q and 3q are the same rotation
    np.testing.assert_allclose(R.numpy(), Rotation.from_quat(q_ref, scalar_first=True).as_matrix(), atol=1e-14)
    q = matrix_to_quat(R).numpy()
    np.testing.assert_allclose(q, q_ref, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)


def test_quaternion_of_half_turns():
    """w = 0 exactly: every Shepperd branch but the first; the vector part is ± the axis."""
    axes = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1 / math.sqrt(2), 1 / math.sqrt(2), 0], [1 / 3, -2 / 3, 2 / 3]])
    R = Rotation.from_rotvec(axes * math.pi).as_matrix()
    q = matrix_to_quat(torch.tensor(R)).numpy()
    np.testing.assert_allclose(q[:, 0], 0.0, atol=1e-15)
    np.testing.assert_allclose(np.abs((q[:, 1:] * axes).sum(-1)), 1.0, atol=1e-14)
    np.testing.assert_allclose(quat_to_matrix(torch.tensor(q)).numpy(), R, atol=1e-14)


def test_quaternion_of_known_rotation():
    # 90° about z: q = (cos 45°, 0, 0, sin 45°).
    Rz90 = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    np.testing.assert_allclose(matrix_to_quat(Rz90).numpy(), [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-15)


# --------------------------------------------------------------------------- roll, pitch, yaw


def test_rpy_elementary_rotations_by_hand():
    c, s = math.cos(0.4), math.sin(0.4)
    Rx = [[1, 0, 0], [0, c, -s], [0, s, c]]
    Ry = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    Rz = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    for rpy, ref in [((0.4, 0, 0), Rx), ((0, 0.4, 0), Ry), ((0, 0, 0.4), Rz)]:
        np.testing.assert_allclose(rpy_to_matrix(torch.tensor(rpy, dtype=torch.float64)).numpy(), ref, atol=1e-15)
    # Order: Rz(yaw)·Ry(pitch)·Rx(roll).
    rpy = np.array([0.3, -0.2, 1.1])
    ref = Rotation.from_euler("z", rpy[2]).as_matrix() @ Rotation.from_euler("y", rpy[1]).as_matrix() @ Rotation.from_euler("x", rpy[0]).as_matrix()
    np.testing.assert_allclose(rpy_to_matrix(torch.tensor(rpy)).numpy(), ref, atol=1e-15)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_rpy_matches_scipy_extrinsic_xyz(shape, dtype):
    rng = np.random.default_rng(8)
    rpy = np.stack(
        [rng.uniform(-math.pi, math.pi, shape), rng.uniform(-1.5, 1.5, shape), rng.uniform(-math.pi, math.pi, shape)], -1
    )
    R_ref = Rotation.from_euler("xyz", rpy.reshape(-1, 3)).as_matrix().reshape(*shape, 3, 3)
    R = rpy_to_matrix(torch.tensor(rpy, dtype=dtype))
    assert R.shape == (*shape, 3, 3) and R.dtype == dtype
    np.testing.assert_allclose(R.double().numpy(), R_ref, atol=ATOL[dtype] * 2)
    back = matrix_to_rpy(torch.tensor(R_ref, dtype=dtype))
    assert back.shape == (*shape, 3) and back.dtype == dtype
    np.testing.assert_allclose(back.double().numpy(), rpy, atol=1e-5 if dtype == torch.float32 else 1e-12)
    np.testing.assert_allclose(
        back.double().numpy(), Rotation.from_matrix(R_ref.reshape(-1, 3, 3)).as_euler("xyz").reshape(*shape, 3), atol=1e-5 if dtype == torch.float32 else 1e-12
    )


def test_matrix_to_rpy_at_gimbal_lock_of_its_own_matrices():
    """Matrices built by rpy_to_matrix at pitch ±90° (e.g. a tool tilted sideways) come back."""
    for rpy in ([0.3, math.pi / 2, -0.5], [-1.0, -math.pi / 2, 2.0], [0.0, math.pi / 2, 0.0]):
        R = rpy_to_matrix(torch.tensor(rpy, dtype=torch.float64))
        back = matrix_to_rpy(R)
        assert torch.isfinite(back).all()
        assert abs(back[1].item()) == pytest.approx(math.pi / 2, abs=1e-7)
        np.testing.assert_allclose(rpy_to_matrix(back).numpy(), R.numpy(), atol=1e-12)
    # A quaternion 90° about y (w, x, y, z): entries that should be 0 are rounding noise.
    R = quat_to_matrix(torch.tensor([math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0], dtype=torch.float64))
    np.testing.assert_allclose(rpy_to_matrix(matrix_to_rpy(R)).numpy(), R.numpy(), atol=1e-12)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_matrix_to_rpy_at_gimbal_lock_reproduces_any_matrix(pitch):
    R = torch.tensor(Rotation.from_euler("xyz", [0.3, pitch, -0.5]).as_matrix())
    rpy = matrix_to_rpy(R)
    assert torch.isfinite(rpy).all()
    np.testing.assert_allclose(rpy_to_matrix(rpy).numpy(), R.numpy(), atol=1e-9)


# --------------------------------------------------------------------------- poses


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_make_pose_and_inverse(shape, dtype):
    rng = np.random.default_rng(9)
    R_np = _scipy_matrix(_rotvecs(shape, rng))
    t_np = rng.uniform(-1000, 1000, size=(*shape, 3))
    T = make_pose(torch.tensor(R_np, dtype=dtype), torch.tensor(t_np, dtype=dtype))
    assert T.shape == (*shape, 4, 4) and T.dtype == dtype
    ref = np.zeros((*shape, 4, 4))
    ref[..., :3, :3] = R_np
    ref[..., :3, 3] = t_np
    ref[..., 3, 3] = 1.0
    np.testing.assert_allclose(T.double().numpy(), ref, rtol=1e-6 if dtype == torch.float32 else 1e-15, atol=1e-7)
    Ti = pose_inverse(T)
    assert Ti.shape == T.shape and Ti.dtype == dtype
    np.testing.assert_allclose(Ti.double().numpy(), np.linalg.inv(ref), atol=1e-3 if dtype == torch.float32 else 1e-10)
    eye = np.broadcast_to(np.eye(4), ref.shape)
    np.testing.assert_allclose((Ti @ T).double().numpy(), eye, atol=1e-4 if dtype == torch.float32 else 1e-12)


def test_make_pose_broadcasts_one_rotation_over_many_translations():
    R = torch.tensor(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix())
    t = torch.arange(12, dtype=torch.float64).reshape(4, 3)
    T = make_pose(R, t)
    assert T.shape == (4, 4, 4)
    np.testing.assert_array_equal(T[:, :3, :3].numpy(), np.broadcast_to(R.numpy(), (4, 3, 3)))
    np.testing.assert_array_equal(T[:, :3, 3].numpy(), t.numpy())
    np.testing.assert_array_equal(T[:, 3].numpy(), np.broadcast_to([0, 0, 0, 1.0], (4, 4)))


def test_pose_xyz_rpy_round_trip_and_scipy():
    xyz = np.array([100.0, -20.5, 7.25])
    rpy = np.array([0.2, -0.4, 2.5])
    T = pose_from_xyz_rpy(xyz, rpy)
    np.testing.assert_allclose(T[:3, :3].numpy(), Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-15)
    np.testing.assert_array_equal(T[:3, 3].numpy(), xyz)
    xyz2, rpy2 = pose_to_xyz_rpy(T)
    np.testing.assert_array_equal(xyz2.numpy(), xyz)
    np.testing.assert_allclose(rpy2.numpy(), rpy, atol=1e-14)


def test_se3_exp_is_decoupled_retraction():
    xi = torch.tensor([1.0, 2.0, 3.0, 0.1, -0.2, 0.3], dtype=torch.float64)
    T = se3_exp(xi)
    np.testing.assert_array_equal(T[:3, 3].numpy(), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(T[:3, :3].numpy(), Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), atol=1e-15)


# --------------------------------------------------------------------------- special Procrustes


def _distinct_sv_matrices(n, rng, negative_det=False) -> np.ndarray:
    """Matrices U·diag(s)·V^T with well-separated singular values (and sign of det chosen)."""
    U = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    V = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    s = np.sort(rng.uniform(0.5, 3.0, size=(n, 3)), axis=-1)[:, ::-1] + np.array([0.6, 0.3, 0.0])
    M = U @ (s[:, :, None] * np.swapaxes(V, -1, -2))
    if negative_det:
        M = -M  # det(-M) = -det(M) for 3x3
    return M


@pytest.mark.parametrize("negative_det", [False, True])
def test_special_procrustes_matches_naive_values_and_gradients(negative_det):
    rng = np.random.default_rng(10)
    M_np = _distinct_sv_matrices(8, rng, negative_det)
    assert ((np.linalg.det(M_np) < 0) == negative_det).all()
    G = torch.tensor(rng.normal(size=(8, 3, 3)))
    M1 = torch.tensor(M_np, requires_grad=True)
    M2 = torch.tensor(M_np, requires_grad=True)
    R1, R2 = special_procrustes(M1), special_procrustes_naive(M2)
    np.testing.assert_allclose(R1.detach().numpy(), R2.detach().numpy(), atol=1e-12)
    (R1 * G).sum().backward()
    (R2 * G).sum().backward()
    np.testing.assert_allclose(M1.grad.numpy(), M2.grad.numpy(), atol=1e-10)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_special_procrustes_is_a_proper_rotation_for_either_sign_of_det(shape, dtype):
    rng = np.random.default_rng(11)
    M = rng.normal(size=(*shape, 3, 3))
    R = special_procrustes(torch.tensor(M, dtype=dtype))
    assert R.shape == (*shape, 3, 3) and R.dtype == dtype
    Rd = R.double().numpy()
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(np.linalg.det(Rd), 1.0, atol=tol)
    np.testing.assert_allclose(np.swapaxes(Rd, -1, -2) @ Rd, np.broadcast_to(np.eye(3), Rd.shape), atol=tol)


def test_special_procrustes_is_the_nearest_rotation():
    """det > 0: the orthogonal polar factor (scipy.linalg.polar). Any sign: no random rotation is closer."""
    rng = np.random.default_rng(12)
    for M in _distinct_sv_matrices(5, rng):
        U_polar, _ = polar(M)
        np.testing.assert_allclose(special_procrustes(torch.tensor(M)).numpy(), U_polar, atol=1e-12)
    candidates = Rotation.random(2000, random_state=13).as_matrix()
    for M in _distinct_sv_matrices(5, rng, negative_det=True):
        R = special_procrustes(torch.tensor(M)).numpy()
        best = np.linalg.norm(M - R)
        assert best <= np.linalg.norm(M[None] - candidates, axis=(-1, -2)).min() + 1e-12
    # A matrix that is already a rotation is returned unchanged.
    Rrand = Rotation.random(4, random_state=14).as_matrix()
    np.testing.assert_allclose(special_procrustes(torch.tensor(Rrand)).numpy(), Rrand, atol=1e-14)


def test_special_procrustes_gradcheck_float64():
    rng = np.random.default_rng(15)
    M = torch.tensor(rng.normal(size=(2, 3, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(special_procrustes, (M,), eps=1e-6, atol=1e-7)
    Mneg = torch.tensor(_distinct_sv_matrices(2, rng, negative_det=True), requires_grad=True)
    assert torch.autograd.gradcheck(special_procrustes, (Mneg,), eps=1e-6, atol=1e-7)


_REPEATED = {
    "identity": np.eye(3),
    "scaled-identity": 2.5 * np.eye(3),
    "double-singular-value": np.diag([1.0, 1.0, 1.0 + 1e-12]),
}
_NEAR_IDENTITY = {
    "near-identity-1e-9": np.eye(3) + 1e-9 * np.random.default_rng(16).normal(size=(3, 3)),
    "near-identity-1e-4": np.eye(3) + 1e-4 * np.random.default_rng(17).normal(size=(3, 3)),
}


@pytest.mark.parametrize("M", list({**_REPEATED, **_NEAR_IDENTITY}.values()), ids=list({**_REPEATED, **_NEAR_IDENTITY}))
def test_special_procrustes_gradient_is_finite_at_and_near_repeated_singular_values(M):
    """Where a residual network starts (ΔR ≈ I) the singular values repeat: the stable backward
    stays finite and agrees with central finite differences (gradcheck)."""
    Mt = torch.tensor(M, requires_grad=True)
    assert torch.autograd.gradcheck(special_procrustes, (Mt,), eps=1e-6, atol=1e-7)
    G = torch.tensor(np.random.default_rng(18).normal(size=(3, 3)))
    (special_procrustes(Mt) * G).sum().backward()
    assert torch.isfinite(Mt.grad).all()
    if np.allclose(M, M[0, 0] * np.eye(3), atol=1e-6):
        # Closed form at M = s·I: dR = skew(dM) / s, so grad = (G - G^T) / (2 s).
        s = M[0, 0]
        np.testing.assert_allclose(Mt.grad.numpy(), (G - G.T).numpy() / (2 * s), atol=1e-6)


@pytest.mark.parametrize("M", list(_REPEATED.values()), ids=list(_REPEATED))
def test_naive_procrustes_gradient_is_nan_at_repeated_singular_values(M):
    """Why the custom backward exists: autograd through torch.linalg.svd divides by σ_i² − σ_j²."""
    Mn = torch.tensor(M, requires_grad=True)
    G = torch.tensor(np.random.default_rng(18).normal(size=(3, 3)))
    (special_procrustes_naive(Mn) * G).sum().backward()
    assert not torch.isfinite(Mn.grad).all()
    Ms = torch.tensor(M, requires_grad=True)
    (special_procrustes(Ms) * G).sum().backward()
    assert torch.isfinite(Ms.grad).all()


# --------------------------------------------------------------------------- rigid registration


def test_rigid_registration_recovers_a_known_transform():
    rng = np.random.default_rng(18)
    R_true = Rotation.from_rotvec([0.4, -1.2, 2.0]).as_matrix()
    t_true = np.array([1500.0, -300.0, 820.0])
    src = rng.uniform(-600, 600, size=(40, 3))
    dst = src @ R_true.T + t_true
    T = rigid_registration(src, dst)
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_allclose(T[:3, :3], R_true, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], t_true, atol=1e-9)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    # Noisy points (10 µm, a laser tracker's order): the transform within a few µm / µrad.
    noisy = dst + rng.normal(scale=0.01, size=dst.shape)
    Tn = rigid_registration(src, noisy)
    angle = Rotation.from_matrix(Tn[:3, :3] @ R_true.T).magnitude()
    assert angle < 2e-5
    assert np.linalg.norm(Tn[:3, 3] - t_true) < 0.01
    assert np.linalg.det(Tn[:3, :3]) == pytest.approx(1.0, abs=1e-12)


def test_rigid_registration_weights_ignore_an_outlier_and_avoid_reflections():
    rng = np.random.default_rng(19)
    R_true = Rotation.from_rotvec([-0.3, 0.1, 0.9]).as_matrix()
    t_true = np.array([10.0, 20.0, -30.0])
    src = rng.uniform(-100, 100, size=(12, 3))
    dst = src @ R_true.T + t_true
    dst[0] += 500.0
    w = np.ones(12)
    w[0] = 0.0
    T = rigid_registration(src, dst, weights=w)
    np.testing.assert_allclose(T[:3, :3], R_true, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], t_true, atol=1e-9)
    # Mirror images of the points: the best proper rotation, never a reflection.
    Tm = rigid_registration(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(Tm[:3, :3]) == pytest.approx(1.0, abs=1e-12)


def test_polar_rotation_is_the_svd_layer_without_an_svd_per_matrix():
    """special_procrustes without autograd (inference) runs the scaled Newton polar iteration: the
    same rotations as its twin, the signed SVD, on near-rotations (what a residual network gives),
    ill-conditioned matrices, a negative determinant and a singular matrix (those two by the SVD)."""
    from armcal.geometry.rotations import _polar_rotation, _signed_svd

    rng = np.random.default_rng(20)
    near = np.eye(3) + 1e-3 * rng.normal(size=(50, 3, 3))
    wide = _distinct_sv_matrices(20, rng)  # singular values 0.5…3.6: far from a rotation
    negative = _distinct_sv_matrices(5, rng, negative_det=True)
    singular = np.diag([1.0, 1.0, 0.0])[None]
    for M in (near, wide, np.concatenate([near[:5], negative, singular, wide[:5]])):
        Mt = torch.tensor(M)
        U, _, Vh = _signed_svd(Mt)
        R = _polar_rotation(Mt)
        np.testing.assert_allclose(R.numpy(), (U @ Vh).numpy(), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R.numpy()), 1.0, atol=1e-12)
    with torch.no_grad():  # special_procrustes takes it without a graph, the SVD layer with one
        np.testing.assert_allclose(special_procrustes(torch.tensor(near)).numpy(), _polar_rotation(torch.tensor(near)).numpy(), atol=0)
    M = torch.tensor(near, requires_grad=True)
    U, _, Vh = _signed_svd(M.detach())
    np.testing.assert_allclose(special_procrustes(M).detach().numpy(), (U @ Vh).numpy(), atol=0)
    f32 = torch.tensor(near[:10], dtype=torch.float32)
    U, _, Vh = _signed_svd(f32)
    assert _polar_rotation(f32).dtype == torch.float32
    np.testing.assert_allclose(_polar_rotation(f32).numpy(), (U @ Vh).numpy(), atol=1e-6)
