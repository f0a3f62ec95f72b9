"""The joint encoding the residual networks read (paper eq. 10–11).

For joint angles ``q = [θ1, …, θn]`` (rad) the encoding is

* ``q_sc = [sin θ1, cos θ1, …, sin θn, cos θn]`` (2n values, eq. 10), then
* ``q_comb = [q_sc[i] · q_sc[j] for i ≤ j]`` — every pairwise product including the
  self-products, upper triangle taken row by row: ``(0,0), (0,1), …, (0,2n−1), (1,1), …``
  (``2n(2n+1)/2`` values), and
* ``q_enc = [q_sc, q_comb]`` (eq. 11).

For a six-axis arm that is 12 + 78 = 90 features.
"""

from __future__ import annotations

import numpy as np
import torch

from armcal.errors import DataError

__all__ = ["encoded_size", "encode_joints", "encode_joints_naive"]


def encoded_size(n_joints: int = 6) -> int:
    """Number of features :func:`encode_joints` makes from ``n_joints`` angles (6 → 90)."""
    m = 2 * n_joints
    return m + m * (m + 1) // 2


def _as_joint_tensor(q) -> torch.Tensor:
    if not isinstance(q, torch.Tensor):
        q = torch.as_tensor(np.asarray(q, dtype=np.float64))
    if q.ndim == 0 or q.shape[-1] < 1:
        raise DataError(f"joint angles: expected shape (..., n_joints) in rad, found shape {tuple(q.shape)}")
    if not q.is_floating_point():
        q = q.to(torch.float64)
    return q


def encode_joints(q) -> torch.Tensor:
    """Encode joint angles into sin/cos features and their pairwise products (eq. 10–11).

    Args:
        q: (..., n) joint angles in **rad** (tensor or array; n = 6 for the paper's arms).
    Returns:
        (..., 2n + 2n(2n+1)/2) features — (..., 90) for six joints — in the dtype and on the
        device of ``q`` (float64 for non-float input). Compiles with ``torch.jit.script``.
    """
    if not torch.jit.is_scripting():  # scripted callers (the exported model) pass a float tensor
        q = _as_joint_tensor(q)
    sc = torch.stack([torch.sin(q), torch.cos(q)], dim=-1).flatten(-2)  # (..., 2n) = s1, c1, s2, c2, ...
    ij = torch.triu_indices(sc.shape[-1], sc.shape[-1], device=sc.device)
    return torch.cat([sc, sc.index_select(-1, ij[0]) * sc.index_select(-1, ij[1])], dim=-1)


def encode_joints_naive(q) -> np.ndarray:
    """Reference twin of :func:`encode_joints`: one pose at a time, explicit loops, numpy float64.

    Args:
        q: (N, n) or (n,) joint angles in rad.
    Returns:
        (N, F) or (F,) features.
    """
    q = np.asarray(q, dtype=np.float64)
    single = q.ndim == 1
    rows = []
    for angles in (q[None] if single else q):
        sc = []
        for theta in angles:
            sc.append(np.sin(theta))
            sc.append(np.cos(theta))
        comb = []
        for i in range(len(sc)):
            for j in range(i, len(sc)):
                comb.append(sc[i] * sc[j])
        rows.append(sc + comb)
    out = np.array(rows, dtype=np.float64)
    return out[0] if single else out
