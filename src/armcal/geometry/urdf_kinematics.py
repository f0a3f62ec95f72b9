"""The URDF parameterisation of a serial chain: joint origins and axes (float64, batched, autograd-ready).

A URDF chain is a ``(n_joints, 13)`` table whose columns are :data:`URDF_COLUMNS`:

* ``x, y, z`` (mm) and ``roll, pitch, yaw`` (rad): joint i's origin in its parent's frame,
  ``O_i = Trans(x, y, z)·Rz(yaw)·Ry(pitch)·Rx(roll)`` (URDF's fixed-axis rpy);
* ``offset``: the joint's zero offset (rad; mm for a prismatic joint), ``θ_i = q_i + offset_i``;
* ``ax, ay, az``: the unit axis in the joint's child frame (URDF's ``<axis>``);
* ``px, py, pz`` (mm): a point on that axis in the child frame — zero for a URDF joint, other
  than zero only where a fixed frame after the last joint (a flange, ``tool0``) was folded into
  the last row (:func:`fold_tail`).

Link i is ``O_i·M_i(θ_i)``: revolute, ``M = Trans(p)·Rot(axis, θ)·Trans(−p)``; prismatic,
``M = Trans(axis·θ)``. A revolute ``M`` is ``cos θ·A + sin θ·B + D`` with constant 4×4 parts
(Rodrigues' formula: ``R = cos θ·(I − aaᵀ) + sin θ·[a]× + aaᵀ``), so a link is
``cos θ·(O·A) + sin θ·(O·B) + O·D`` — the form the DH fast paths already use
(:func:`urdf_link_parts`). Only columns 0–6 are parameters; the axis and point are fixed.

:func:`armcal.geometry.kinematics.forward_kinematics` and its twins take this table with
``convention="urdf"``; the functions here are the pieces they call (all TorchScript-able where
the scripted forward pass reaches them).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "URDF_COLUMNS",
    "URDF_PARAMETERS",
    "origin_matrices",
    "axis_parts",
    "urdf_link_parts",
    "urdf_chain_frames",
    "urdf_axis_frames",
    "urdf_links_numpy",
    "urdf_forward_kinematics_naive",
    "fold_tail",
]

URDF_COLUMNS = ("x", "y", "z", "roll", "pitch", "yaw", "offset", "ax", "ay", "az", "px", "py", "pz")
URDF_PARAMETERS = 7  # columns 0..6 (origin xyz, rpy, offset) are the identification's; the axis and point are fixed
OFFSET = 6


def origin_matrices(table: torch.Tensor) -> torch.Tensor:
    """(n, 4, 4) joint origins ``Trans(xyz)·Rz(yaw)·Ry(pitch)·Rx(roll)`` (mm) of a URDF table
    (n, 13); differentiable in the table."""
    x, y, z = table[:, 0], table[:, 1], table[:, 2]
    cr, sr = torch.cos(table[:, 3]), torch.sin(table[:, 3])
    cp, sp = torch.cos(table[:, 4]), torch.sin(table[:, 4])
    cy, sy = torch.cos(table[:, 5]), torch.sin(table[:, 5])
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, x],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, y],
        [-sp, cp * sr, cp * cr, z],
        [zero, zero, zero, one],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def axis_parts(table: torch.Tensor) -> torch.Tensor:
    """(3, n, 4, 4) ``(A, B, D)`` with ``Trans(p)·Rot(a, θ)·Trans(−p) = cos θ·A + sin θ·B + D``
    for each row's axis ``a`` and point ``p`` (columns 7–12)."""
    a, p = table[:, 7:10], table[:, 10:13]
    n = table.shape[0]
    P = a.unsqueeze(-1) * a.unsqueeze(-2)  # aaᵀ
    eye = torch.eye(3, dtype=table.dtype, device=table.device).expand(n, 3, 3)
    Q = eye - P
    zero = torch.zeros_like(a[:, 0])
    K = torch.stack(
        [torch.stack([zero, -a[:, 2], a[:, 1]], -1), torch.stack([a[:, 2], zero, -a[:, 0]], -1), torch.stack([-a[:, 1], a[:, 0], zero], -1)], -2
    )
    out = torch.zeros(3, n, 4, 4, dtype=table.dtype, device=table.device)
    pc = p.unsqueeze(-1)
    out[0, :, :3, :3], out[0, :, :3, 3] = Q, -(Q @ pc).squeeze(-1)
    out[1, :, :3, :3], out[1, :, :3, 3] = K, -(K @ pc).squeeze(-1)
    out[2, :, :3, :3], out[2, :, :3, 3] = P, p - (P @ pc).squeeze(-1)
    out[2, :, 3, 3] = 1.0
    return out


def urdf_link_parts(table: torch.Tensor, origins: torch.Tensor) -> torch.Tensor:
    """(3, n, 4, 4) ``(O·A, O·B, O·D)``: link i = ``cos θ_i·A_i + sin θ_i·B_i + D_i`` with θ_i =
    q_i + offset_i (revolute rows), ``origins`` = :func:`origin_matrices` of the table."""
    return origins.unsqueeze(0) @ axis_parts(table)


def urdf_chain_frames(q: torch.Tensor, table: torch.Tensor, origins: torch.Tensor, prismatic: list[bool] | None = None) -> list[torch.Tensor]:
    """The cumulative link frames ``T_base_i`` (i = 1…n, each (..., 4, 4) mm) of a URDF chain at
    joints q (..., n) (rad; mm for a prismatic joint); ``origins`` = :func:`origin_matrices`."""
    parts = urdf_link_parts(table, origins)
    theta = q + table[:, 6]
    c, s = torch.cos(theta), torch.sin(theta)
    T = torch.eye(4, dtype=q.dtype, device=q.device).expand(list(q.shape[:-1]) + [4, 4])
    frames: list[torch.Tensor] = []
    for i in range(table.shape[0]):
        if prismatic is not None and prismatic[i]:  # O·Trans(a·θ): the origin moved along the axis
            A = T @ origins[i]
            slide = (A[..., :3, :3] @ table[i, 7:10]) * theta[..., i].unsqueeze(-1)
            top = torch.cat([A[..., :3, :3], (A[..., :3, 3] + slide).unsqueeze(-1)], dim=-1)
            T = torch.cat([top, A[..., 3:, :]], dim=-2)
        else:
            ci, si = c[..., i].unsqueeze(-1).unsqueeze(-1), s[..., i].unsqueeze(-1).unsqueeze(-1)
            T = T @ (ci * parts[0, i] + si * parts[1, i] + parts[2, i])
        frames.append(T)
    return frames


def urdf_axis_frames(links: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """(..., n, 4, 4) frames whose z axis is joint i's axis and whose origin lies on it, from the
    cumulative link frames ``links`` (..., n, 4, 4): the child frame of joint i turns about its
    own axis, so ``links[i]·[R(z → a_i), p_i]`` holds it at every q."""
    a, p = table[:, 7:10], table[:, 10:13]
    helper = torch.zeros_like(a)
    use_y = a[:, 0].abs() > 0.9
    helper[:, 0] = torch.where(use_y, torch.zeros_like(a[:, 0]), torch.ones_like(a[:, 0]))
    helper[:, 1] = torch.where(use_y, torch.ones_like(a[:, 0]), torch.zeros_like(a[:, 0]))
    x = torch.linalg.cross(helper, a)
    x = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    y = torch.linalg.cross(a, x)
    G = torch.zeros(table.shape[0], 4, 4, dtype=table.dtype, device=table.device)
    G[:, :3, 0], G[:, :3, 1], G[:, :3, 2], G[:, :3, 3], G[:, 3, 3] = x, y, a, p, 1.0
    return links @ G


def urdf_links_numpy(q: np.ndarray, table: np.ndarray, prismatic: list[bool] | None) -> np.ndarray:
    """(N, n, 4, 4) the links ``O_i·M_i(θ_i)`` of a URDF chain at joints q (N, n), NumPy float64."""
    t = torch.as_tensor(np.asarray(table, dtype=np.float64))
    O = origin_matrices(t)
    parts = urdf_link_parts(t, O).numpy()
    theta = q + t[:, 6].numpy()
    L = np.cos(theta)[..., None, None] * parts[0] + np.sin(theta)[..., None, None] * parts[1] + parts[2]
    if prismatic is not None:
        On = O.numpy()
        for i, lin in enumerate(prismatic):
            if lin:
                M = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
                M[:, :3, 3] = theta[:, i, None] * t[i, 7:10].numpy()
                L[:, i] = On[i] @ M
    return L


def urdf_forward_kinematics_naive(q, table, prismatic=None) -> np.ndarray:
    """Reference twin of the URDF chain: one pose at a time, elementary matrices (URDF's own
    reading: ``Trans(xyz)·Rz(y)·Ry(p)·Rx(r)``, then Rodrigues about the axis through the point).

    Args:
        q: (N, n) or (n,) joint values (rad; mm for a prismatic joint).
        table: (n, 13) as in :data:`URDF_COLUMNS`.
    Returns:
        (N, 4, 4) or (4, 4) ``T_base_tip`` (mm).
    """
    q = np.asarray(q, dtype=np.float64)
    table = np.asarray(table, dtype=np.float64)
    single = q.ndim == 1
    out = []
    for row in q[None] if single else q:
        T = np.eye(4)
        for i, (qi, r) in enumerate(zip(row, table)):
            O = np.eye(4)
            O[:3, 3] = r[:3]
            O[:3, :3] = _rot(2, r[5]) @ _rot(1, r[4]) @ _rot(0, r[3])
            a, p, th = r[7:10], r[10:13], qi + r[6]
            M = np.eye(4)
            if prismatic is not None and prismatic[i]:
                M[:3, 3] = a * th
            else:
                K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
                R = np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)
                M[:3, :3], M[:3, 3] = R, p - R @ p
            T = T @ O @ M
        out.append(T)
    res = np.stack(out)
    return res[0] if single else res


def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.eye(3)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def fold_tail(origin: np.ndarray, axis: np.ndarray, tail: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fold a fixed frame ``tail`` (4, 4, mm) that follows the last joint into that joint:
    ``O·Rot(a, θ)·F = (O·F)·Rot(Rᵀa, θ)`` about the line through ``−Rᵀt`` (``F = [R, t]``), and
    ``O·Trans(a·θ)·F = (O·F)·Trans(Rᵀa·θ)``. Returns ``(O·F, Rᵀa, −Rᵀt)`` — the new origin, the axis
    and a point on it in the tip frame."""
    R, t = tail[:3, :3], tail[:3, 3]
    return origin @ tail, R.T @ axis, -R.T @ t
