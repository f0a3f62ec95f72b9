"""The joint encoding the residual networks read (paper eq. 10–11).

For joint angles ``q = [θ1, …, θn]`` (rad) the encoding is

* ``q_sc = [sin θ1, cos θ1, …, sin θn, cos θn]`` (2n values, eq. 10), then
* ``q_comb = [q_sc[i] · q_sc[j] for i ≤ j]`` — every pairwise product including the
  self-products, upper triangle taken row by row: ``(0,0), (0,1), …, (0,2n−1), (1,1), …``
  (``2n(2n+1)/2`` values), and
* ``q_enc = [q_sc, q_comb]`` (eq. 11).

For a six-axis arm that is 12 + 78 = 90 features; seven revolute joints give 14 + 105 = 119.

A prismatic joint (its variable a length in **mm**) enters as an angle: its value scaled over the
stroke, ``u = (q − c) / h`` with ``c`` the middle of the stroke and ``h`` half its length (so ``u``
runs from −1 to 1; :func:`stroke_scaling` makes ``(c, h)`` from a robot's limits), mapped onto a
half turn, ``φ = (π/2)·u`` (:func:`stroke_angles`), then encoded as any joint: ``sin φ`` rises
monotonically over the stroke and ``cos φ`` bows across it. Every learner of armcal reads joints
as angles (the networks' encoding, the GP's ``[sin q, cos q]``, the trained region's arcs), so
this one mapping serves them all (:func:`learning_joints`); the count stays ``2n`` first-order
values (119 features for seven joints, a track among them).
"""

from __future__ import annotations

import numpy as np
import torch

from armcal.errors import DataError

__all__ = ["encoded_size", "encode_joints", "encode_joints_naive", "stroke_scaling", "stroke_angles", "stroke_angles_numpy", "learning_joints"]


def encoded_size(n_joints: int = 6) -> int:
    """Number of features :func:`encode_joints` makes from ``n_joints`` joints, revolute or
    prismatic (6 → 90, 7 → 119)."""
    m = 2 * n_joints
    return m + m * (m + 1) // 2


def stroke_scaling(limits, prismatic) -> torch.Tensor | None:
    """(n, 2) float64 ``(c, h)`` per joint — the middle and half the length of a prismatic
    joint's stroke (mm), NaN for a revolute joint — from the (n, 2) joint limits (rad / mm) and
    the n prismatic flags; None when ``prismatic`` is None (every joint revolute)."""
    if prismatic is None or not any(prismatic):
        return None
    lim = np.asarray(limits, dtype=np.float64)
    out = np.full((len(lim), 2), np.nan)
    for i, lin in enumerate(prismatic):
        if lin:
            out[i] = (0.5 * (lim[i, 0] + lim[i, 1]), 0.5 * (lim[i, 1] - lim[i, 0]))
    return torch.as_tensor(out)


def stroke_angles(q: torch.Tensor, stroke: torch.Tensor) -> torch.Tensor:
    """q (..., n) with each prismatic joint's value (mm) mapped onto the half turn
    ``φ = (π/2)·(q − c)/h`` (rad; −π/2 … π/2 over the stroke), the revolute joints' angles (rad)
    as they are; ``stroke`` the (n, 2) ``(c, h)`` of :func:`stroke_scaling` (NaN rows: revolute).
    Differentiable (no NaN reaches a gradient) and TorchScript-able."""
    lin = ~torch.isnan(stroke[:, 1])
    c = torch.where(lin, stroke[:, 0], torch.zeros_like(stroke[:, 0])).to(q.dtype)
    h = torch.where(lin, stroke[:, 1], torch.ones_like(stroke[:, 1])).to(q.dtype)
    return torch.where(lin, (q - c) / h * (0.5 * 3.141592653589793), q)


def stroke_angles_numpy(q: np.ndarray, stroke) -> np.ndarray:
    """:func:`stroke_angles` in NumPy float64 (a new array; ``stroke`` an (n, 2) array or tensor)."""
    s = np.asarray(stroke, dtype=np.float64)
    lin = ~np.isnan(s[:, 1])
    out = np.array(q, dtype=np.float64)
    out[..., lin] = (out[..., lin] - s[lin, 0]) / s[lin, 1] * (0.5 * np.pi)
    return out


def learning_joints(robot, q: np.ndarray) -> np.ndarray:
    """The joints the learners (networks, GPs, trained region) read for joints q (N, n) of
    ``robot`` (anything with ``limits()`` and ``prismatic``): q itself (the same array) where every
    joint is revolute, else :func:`stroke_angles_numpy` of it."""
    stroke = None if robot is None else stroke_scaling(robot.limits(), robot.prismatic)
    return q if stroke is None else stroke_angles_numpy(q, stroke)


def _as_joint_tensor(q) -> torch.Tensor:
    if not isinstance(q, torch.Tensor):
        q = torch.as_tensor(np.asarray(q, dtype=np.float64))
    if q.ndim == 0 or q.shape[-1] < 1:
        raise DataError(f"joint angles: expected shape (..., n_joints) in rad, found shape {tuple(q.shape)}")
    if not q.is_floating_point():
        q = q.to(torch.float64)
    return q


def encode_joints(q, stroke: torch.Tensor | None = None) -> torch.Tensor:
    """Encode joint angles into sin/cos features and their pairwise products (eq. 10–11).

    Args:
        q: (..., n) joint values: **rad**, or **mm** for a prismatic joint (tensor or array;
            n = 6 for the paper's arms).
        stroke: None (every joint revolute) or the (n, 2) ``(c, h)`` of :func:`stroke_scaling`
            (mm; NaN rows for revolute joints).
    Returns:
        (..., m + m(m+1)/2) features with m = 2n — (..., 90) for six joints — in the dtype and on the device of ``q`` (float64 for non-float
        input). Compiles with ``torch.jit.script``.
    """
    if not torch.jit.is_scripting():  # scripted callers (the exported model) pass a float tensor
        q = _as_joint_tensor(q)
    if stroke is not None:
        q = stroke_angles(q, stroke)
    sc = torch.stack([torch.sin(q), torch.cos(q)], dim=-1).flatten(-2)  # (..., 2n) = s1, c1, s2, c2, ...
    ij = torch.triu_indices(sc.shape[-1], sc.shape[-1], device=sc.device)
    return torch.cat([sc, sc.index_select(-1, ij[0]) * sc.index_select(-1, ij[1])], dim=-1)


def encode_joints_naive(q, stroke=None) -> np.ndarray:
    """Reference twin of :func:`encode_joints`: one pose at a time, explicit loops, numpy float64.

    Args:
        q: (N, n) or (n,) joint values in rad (mm for a prismatic joint).
        stroke: None or the (n, 2) ``(c, h)`` of :func:`stroke_scaling`.
    Returns:
        (N, F) or (F,) features.
    """
    q = np.asarray(q, dtype=np.float64)
    single = q.ndim == 1
    rows = []
    for angles in (q[None] if single else q):
        sc = []
        for i, theta in enumerate(angles):
            if stroke is not None and not np.isnan(float(stroke[i][1])):
                theta = np.pi / 2 * (theta - float(stroke[i][0])) / float(stroke[i][1])
            sc.append(np.sin(theta))
            sc.append(np.cos(theta))
        comb = []
        for i in range(len(sc)):
            for j in range(i, len(sc)):
                comb.append(sc[i] * sc[j])
        rows.append(sc + comb)
    out = np.array(rows, dtype=np.float64)
    return out[0] if single else out
