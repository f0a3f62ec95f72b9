"""Rotations and rigid frames: the shared geometry every other module uses.

Conventions, stated once and used everywhere in armcal:

* Rotation matrices are ``(..., 3, 3)``; homogeneous poses are ``(..., 4, 4)`` with the
  translation in **millimetres**.
* Quaternions are ordered **w, x, y, z** (scalar first) and returned with ``w >= 0``.
* ``rpy`` is the fixed-axis roll-pitch-yaw of robot files: ``R = Rz(yaw) · Ry(pitch) · Rx(roll)``,
  angles in radians here (robot files store degrees; :mod:`armcal.robot` converts).
* Rotation vectors (``rotvec``) are axis · angle in radians; ``so3_log`` / ``so3_exp`` map
  between them and matrices.

Every function takes any leading batch shape, keeps the dtype and device of its input and is
differentiable with torch autograd; ``skew``, ``vee``, ``so3_exp``, ``so3_log``, ``make_pose`` and
``special_procrustes`` (forward only) also compile with ``torch.jit.script`` (the exported
TorchScript model calls them). ``so3_exp_numpy`` and ``rotation_error_numpy`` are their NumPy
float64 twins for the few-pose passes. This module imports nothing else from armcal.
"""

from __future__ import annotations


import numpy as np
import torch

__all__ = [
    "skew",
    "vee",
    "so3_exp",
    "so3_log",
    "rotation_error",
    "so3_exp_numpy",
    "rotation_error_numpy",
    "rotation_angle",
    "quat_to_matrix",
    "matrix_to_quat",
    "rpy_to_matrix",
    "matrix_to_rpy",
    "make_pose",
    "pose_inverse",
    "pose_from_xyz_rpy",
    "pose_to_xyz_rpy",
    "se3_exp",
    "special_procrustes",
    "special_procrustes_naive",
    "rigid_registration",
]

def _as_tensor(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def skew(v: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix ``[v]^`` of ``v`` (..., 3) so that ``[v]^ @ w = v × w``."""
    v = _as_tensor(v)
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [
            torch.stack([zero, -z, y], dim=-1),
            torch.stack([z, zero, -x], dim=-1),
            torch.stack([-y, x, zero], dim=-1),
        ],
        dim=-2,
    )


def vee(m: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`skew` applied to the skew part of ``m`` (..., 3, 3) → (..., 3)."""
    m = _as_tensor(m)
    return 0.5 * torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        dim=-1,
    )


def so3_exp(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of a rotation vector (axis · angle, rad), Rodrigues' formula.

    Args:
        rotvec: (..., 3) rotation vectors in radians.
    Returns:
        (..., 3, 3) rotation matrices.
    """
    rotvec = _as_tensor(rotvec)
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < 1e-12  # angle below 1e-6 rad: the series (a literal, so TorchScript can compile this)
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    k = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector (rad) of rotation matrices: the Lie-algebra ``Log`` of the paper.

    Stable near the identity (Taylor expansion) and near π (axis from the symmetric part).

    Args:
        R: (..., 3, 3) rotation matrices.
    Returns:
        (..., 3) rotation vectors, angle in [0, π].
    """
    R = _as_tensor(R)
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = ((trace - 1.0) * 0.5).clamp(-1.0, 1.0)
    w = vee(R)  # = sin(theta) * axis
    sin = torch.linalg.vector_norm(w, dim=-1)
    theta = torch.atan2(sin, cos)
    small = theta < 1e-4
    near_pi = cos < -0.99
    sin_safe = torch.where(small | near_pi, torch.ones_like(sin), sin)
    scale = torch.where(small, 1.0 + theta * theta / 6.0, theta / sin_safe)
    out = w * scale[..., None]
    if bool(near_pi.any()):
        # Axis from the symmetric part: R + R^T - (tr - 1) I = 2 (1 - cos) a a^T.
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        S = 0.5 * (R + R.transpose(-1, -2)) - cos[..., None, None] * eye
        col = torch.argmax(torch.diagonal(S, dim1=-2, dim2=-1), dim=-1)
        axis = torch.gather(S, -1, col[..., None, None].expand(list(S.shape[:-1]) + [1]))[..., 0]
        axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True).clamp_min(1e-30)
        sign = torch.sign((axis * w).sum(-1, keepdim=True))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        out = torch.where(near_pi[..., None], axis * sign * theta[..., None], out)
    return out


def so3_exp_numpy(rotvec: np.ndarray) -> np.ndarray:
    """NumPy float64 twin of :func:`so3_exp`: (..., 3) rotation vectors (rad) to (..., 3, 3)
    matrices, the same formulas (the series below 1e-6 rad)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    theta2 = np.add.reduce(rotvec * rotvec, axis=-1)[..., None, None]
    small = theta2 < 1e-12
    safe = np.where(small, 1.0, theta2)
    theta = np.sqrt(safe)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(theta) / theta)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(theta)) / safe)
    x, y, z = rotvec[..., 0], rotvec[..., 1], rotvec[..., 2]
    k = np.zeros(rotvec.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -z, y, -x
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = z, -y, x
    return np.eye(3) + a * k + b * (k @ k)


def rotation_error_numpy(R_meas: np.ndarray, R_pred: np.ndarray) -> np.ndarray:
    """NumPy float64 twin of :func:`armcal.geometry.rotations.rotation_error`,
    ``Log(R_meas · R_predᵀ)`` (..., 3) rad, the same formulas as its ``so3_log`` (Taylor series
    below 1e-4 rad, the axis from the symmetric part near π): the IK solver's residual and the few-pose passes in NumPy."""
    R = R_meas @ R_pred.swapaxes(-1, -2)
    Rf = R.reshape(R.shape[:-2] + (9,))  # row-major entries: the basic indexing below costs a fraction of np.trace's and 2-D fancy indexing's
    cos = (Rf[..., 0] + Rf[..., 4] + Rf[..., 8] - 1.0) * 0.5  # the trace summed in np.trace's order
    cos = np.minimum(np.maximum(cos, -1.0), 1.0)
    w = 0.5 * (Rf[..., _SKEW_HI] - Rf[..., _SKEW_LO])  # sin θ · axis: (R21 − R12, R02 − R20, R10 − R01) / 2
    sin = np.sqrt(np.add.reduce(w * w, axis=-1))
    theta = np.arctan2(sin, cos)
    small, near_pi = theta < 1e-4, cos < -0.99
    if not near_pi.any():  # the common case: no axis from the symmetric part
        if not small.any():  # nor a series
            return w * (theta / sin)[..., None]
        scale = np.where(small, 1.0 + theta * theta / 6.0, theta / np.where(small, 1.0, sin))
        return w * scale[..., None]
    scale = np.where(small, 1.0 + theta * theta / 6.0, theta / np.where(small | near_pi, 1.0, sin))
    out = w * scale[..., None]
    # R + Rᵀ − (tr − 1) I = 2 (1 − cos) a aᵀ: the axis is its largest column
    S = 0.5 * (R + np.swapaxes(R, -1, -2)) - cos[..., None, None] * np.eye(3)
    col = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)
    axis = np.take_along_axis(S, np.broadcast_to(col[..., None, None], S.shape[:-1] + (1,)), axis=-1)[..., 0]
    axis = axis / np.maximum(np.sqrt((axis * axis).sum(-1, keepdims=True)), 1e-30)
    sign = np.sign((axis * w).sum(-1, keepdims=True))
    return np.where(near_pi[..., None], axis * np.where(sign == 0, 1.0, sign) * theta[..., None], out)


_SKEW_I, _SKEW_J = np.array([2, 0, 1]), np.array([1, 2, 0])  # the entries (i, j) of the skew part that give the rotation vector
_SKEW_HI, _SKEW_LO = 3 * _SKEW_I + _SKEW_J, 3 * _SKEW_J + _SKEW_I  # the same entries of the flattened matrix: R21, R02, R10 and R12, R20, R01


def rotation_error(R_meas: torch.Tensor, R_pred: torch.Tensor) -> torch.Tensor:
    """The paper's orientation error ``δψ = Log(R_meas · R_predᵀ)`` (rad), a rotation vector in
    the frame both rotations are expressed in (the measuring frame). Any leading batch shape.

    Args:
        R_meas: (..., 3, 3) measured (or desired) rotation.
        R_pred: (..., 3, 3) predicted rotation.
    Returns:
        (..., 3) rotation vector (rad).
    """
    return so3_log(R_meas @ R_pred.transpose(-1, -2))


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Angle (rad) of rotation matrices, ``‖Log(R)‖``; accurate for tiny angles."""
    return torch.linalg.vector_norm(so3_log(R), dim=-1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of quaternions ordered **w, x, y, z** (normalised here)."""
    q = _as_tensor(q)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        dim=-2,
    )


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Quaternion **w, x, y, z** (with ``w >= 0``) of rotation matrices (Shepperd's method)."""
    R = _as_tensor(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    candidates = torch.stack(
        [
            torch.stack([1 + m00 + m11 + m22, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            torch.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 1, 0] + R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0]], -1),
            torch.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] + R[..., 0, 1], 1 - m00 + m11 - m22, R[..., 2, 1] + R[..., 1, 2]], -1),
            torch.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 2, 1] + R[..., 1, 2], 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )  # (..., 4, 4): row k is 4 q_k * q
    diag = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = torch.argmax(diag, dim=-1)
    row = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4))[..., 0, :]
    q = row / torch.linalg.vector_norm(row, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def _axis_rotation(angle: torch.Tensor, axis: int) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == 1:
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def rpy_to_matrix(rpy: torch.Tensor) -> torch.Tensor:
    """``Rz(yaw)·Ry(pitch)·Rx(roll)`` of fixed-axis roll, pitch, yaw (..., 3) in radians."""
    rpy = _as_tensor(rpy)
    return _axis_rotation(rpy[..., 2], 2) @ _axis_rotation(rpy[..., 1], 1) @ _axis_rotation(rpy[..., 0], 0)


def matrix_to_rpy(R: torch.Tensor) -> torch.Tensor:
    """Fixed-axis roll, pitch, yaw (rad) with ``R = Rz(yaw)·Ry(pitch)·Rx(roll)``.

    At gimbal lock (pitch = ±90°) only roll ∓ yaw is defined: yaw is set to 0 there.
    """
    R = _as_tensor(R)
    cp = torch.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    pitch = torch.atan2(-R[..., 2, 0], cp)
    locked = cp < 1e-9
    roll = torch.where(locked, torch.atan2(-R[..., 1, 2], R[..., 1, 1]), torch.atan2(R[..., 2, 1], R[..., 2, 2]))
    yaw = torch.where(locked, torch.zeros_like(cp), torch.atan2(R[..., 1, 0], R[..., 0, 0]))
    return torch.stack([roll, pitch, yaw], -1)


def make_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Homogeneous (..., 4, 4) pose from a rotation (..., 3, 3) and a translation (..., 3) in mm."""
    R, t = _as_tensor(R), _as_tensor(t)
    batch = list(torch.broadcast_shapes(R.shape[:-2], t.shape[:-1]))
    R = R.expand(batch + [3, 3])
    t = t.expand(batch + [3])
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros(batch + [1, 4], dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def pose_inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid poses (..., 4, 4)."""
    T = _as_tensor(T)
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make_pose(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def pose_from_xyz_rpy(xyz, rpy) -> torch.Tensor:
    """Pose from a translation (mm) and fixed-axis roll, pitch, yaw (rad)."""
    return make_pose(rpy_to_matrix(_as_tensor(rpy)), _as_tensor(xyz))


def pose_to_xyz_rpy(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(xyz mm, rpy rad) of a pose; the inverse of :func:`pose_from_xyz_rpy`."""
    T = _as_tensor(T)
    return T[..., :3, 3], matrix_to_rpy(T[..., :3, :3])


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Pose of a 6-vector ``[t (mm), rotvec (rad)]``: ``make_pose(so3_exp(rotvec), t)``.

    This is the (decoupled) retraction armcal uses for frame updates, not the screw exponential.
    """
    xi = _as_tensor(xi)
    return make_pose(so3_exp(xi[..., 3:]), xi[..., :3])


def _signed_svd(M: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """SVD of ``M`` (..., 3, 3) with the last singular pair's sign flipped where ``det(U·V^T) < 0``:
    ``(U', S', Vh)`` with ``U'·Vh`` the proper rotation closest to ``M`` (signed singular values ``S'``)."""
    U, S, Vh = torch.linalg.svd(M)
    det = torch.linalg.det(U @ Vh)
    sign = torch.ones_like(S)
    sign[..., -1] = torch.where(det < 0, -1.0, 1.0).to(S.dtype)
    return U * sign[..., None, :], S * sign, Vh


_POLAR_STEPS = 30  # Newton steps at most; a near-rotation (a residual network's output) needs 4–6


def _polar_rotation(M: torch.Tensor) -> torch.Tensor:
    """The proper rotation closest to each ``M`` (N, 3, 3) by the scaled Newton iteration for the
    orthogonal polar factor (Higham 1986), ``X ← (γX + X⁻ᵀ/γ)/2`` with ``γ = |det X|^(−1/3)``,
    ``X⁻ᵀ`` from the cofactors (three cross products): a few batched elementwise operations in
    place of one LAPACK SVD per matrix (~11 µs each on the shared 2-core machine, most of a
    batched prediction). For ``det M > 0`` the polar factor is the special Procrustes rotation
    ``U·Vᵀ`` (eq. 13) itself, to rounding (~1e-15); rows with ``det M ≤ 0``, or not converged
    in _POLAR_STEPS steps, take :func:`_signed_svd`. No autograd (inference only)."""
    eps = torch.finfo(M.dtype).eps
    X = M
    first = None
    done = torch.zeros(M.shape[0], dtype=torch.bool)
    for _ in range(_POLAR_STEPS):
        x0, x1, x2 = X[:, 0], X[:, 1], X[:, 2]
        cof = torch.stack([torch.linalg.cross(x1, x2), torch.linalg.cross(x2, x0), torch.linalg.cross(x0, x1)], dim=1)
        det = (x0 * cof[:, 0]).sum(-1)
        if first is None:
            first = det
        gamma = det.abs().pow(-1.0 / 3.0)[:, None, None]
        X_new = 0.5 * (gamma * X + cof / (det[:, None, None] * gamma))
        done = (X_new - X).abs().amax(dim=(-1, -2)) <= 64.0 * eps
        X = X_new
        if bool(done.all()):
            break
    positive = first > 0 if first is not None else done  # (no step taken: done is all False)
    bad = ~(done & positive & torch.isfinite(X).all(dim=-1).all(dim=-1))
    if bool(bad.any()):
        U, _, Vh = _signed_svd(M[bad])
        X = X.clone()
        X[bad] = U @ Vh
    return X


class _SpecialProcrustes(torch.autograd.Function):
    """Nearest rotation ``U·diag(1, 1, det(UV^T))·V^T`` with the stable polar-factor gradient.

    Autograd through ``torch.linalg.svd`` divides by ``σ_i² − σ_j²`` and returns NaN when
    singular values repeat, which is exactly the case near the identity where a residual
    network starts. The derivative of the orthogonal factor only involves ``σ_i + σ_j``:
    with ``P = U^T dM V`` (signed singular values ``s``), ``dR = U W V^T`` where
    ``W_kl = (P_kl − P_lk) / (s_k + s_l)``.
    """

    @staticmethod
    def forward(ctx, M):  # noqa: D401
        U, S, Vh = _signed_svd(M)
        R = U @ Vh
        ctx.save_for_backward(U, S, Vh)
        return R

    @staticmethod
    def backward(ctx, grad_R):
        U, S, Vh = ctx.saved_tensors
        V = Vh.transpose(-1, -2)
        Q = U.transpose(-1, -2) @ grad_R @ V
        denom = S[..., :, None] + S[..., None, :]
        eps = torch.finfo(S.dtype).eps ** 0.5
        denom = torch.where(denom.abs() < eps, torch.full_like(denom, eps), denom)
        X = (Q - Q.transpose(-1, -2)) / denom
        return U @ X @ Vh


def special_procrustes(M: torch.Tensor) -> torch.Tensor:
    """Differentiable SVD orthogonalisation (eq. 13): the proper rotation closest to ``M``.

    ``ΔR = U·V^T``, or ``U·diag(1, 1, −1)·V^T`` where ``det(U·V^T) = −1``, so ``det(ΔR) = +1``.
    The backward pass is stable at repeated singular values (see ``_SpecialProcrustes``). Without
    autograd (a prediction) the same rotation comes from the scaled Newton polar iteration
    (:func:`_polar_rotation`, the signed SVD its twin and its fallback): batched, several times
    faster than an SVD per matrix. Under
    ``torch.jit.script`` (which cannot compile a custom autograd Function) it runs the same forward
    without that backward: compiled modules use it for inference.

    Args:
        M: (..., 3, 3) matrices.
    Returns:
        (..., 3, 3) rotations.
    """
    M = _as_tensor(M)
    if torch.jit.is_scripting():  # compiled (an exported model): the same forward, inference only
        U, _, Vh = _signed_svd(M)
        return U @ Vh
    shape = M.shape
    if not (torch.is_grad_enabled() and M.requires_grad):  # inference: no backward needed, no SVD per matrix
        return _polar_rotation(M.reshape(-1, 3, 3)).reshape(shape)
    return _SpecialProcrustes.apply(M.reshape(-1, 3, 3)).reshape(shape)


def special_procrustes_naive(M: torch.Tensor) -> torch.Tensor:
    """Reference twin of :func:`special_procrustes`: plain autograd through ``torch.linalg.svd``.

    Only correct (and differentiable) where the singular values of ``M`` are distinct.
    """
    M = _as_tensor(M)
    U, _, Vh = torch.linalg.svd(M)
    det = torch.linalg.det(U @ Vh)
    d = torch.ones(*M.shape[:-2], 3, dtype=M.dtype, device=M.device)
    d = torch.cat([d[..., :2], torch.where(det < 0, -1.0, 1.0).to(M.dtype)[..., None]], dim=-1)
    return U @ torch.diag_embed(d) @ Vh


def rigid_registration(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform ``T`` with ``dst ≈ T · src`` (Kabsch / Umeyama, no scale).

    Args:
        src, dst: (N, 3) corresponding points (mm), N >= 3 and not collinear.
        weights: optional (N,) non-negative weights.
    Returns:
        (4, 4) float64 numpy pose.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cs = (w[:, None] * src).sum(0)
    cd = (w[:, None] * dst).sum(0)
    H = ((src - cs) * w[:, None]).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T
