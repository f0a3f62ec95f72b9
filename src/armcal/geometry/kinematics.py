"""Differentiable Denavit–Hartenberg forward kinematics (float64, batched, autograd-ready).

A kinematic table is a ``(n_joints, 5)`` tensor whose columns are :data:`DH_COLUMNS`:
``a`` (mm), ``alpha`` (rad), ``d`` (mm), ``theta`` (rad, joint zero offset) and ``beta``
(rad, Hayati's rotation about y for nearly parallel consecutive axes; 0 for plain DH).
The joint variable of a revolute joint enters as ``θ_i = q_i + theta_i`` (q_i in rad); that of a
prismatic joint as ``d_i = q_i + d`` (q_i in **mm**), its ``θ_i = theta_i`` fixed. Which joints
are prismatic is the ``prismatic`` argument: a sequence of n bools, or None when every joint is
revolute — None runs the all-revolute arithmetic (the same floating-point operations as before
prismatic joints existed), so six-axis results do not move by a bit.

Conventions (distinct names, never mixed):

* ``"standard"``: ``T_i = Rz(θ_i)·Tz(d_i)·Tx(a_i)·Rx(α_i)·Ry(β_i)``
* ``"modified"`` (Craig): ``T_i = Rx(α_i)·Tx(a_i)·Ry(β_i)·Rz(θ_i)·Tz(d_i)``

A third convention, ``"urdf"``, takes the table of :mod:`armcal.geometry.urdf_kinematics`
(joint origins xyz / rpy, offsets and axes, ``(n, 13)``): every function here that takes a
convention takes it too (not :func:`dh_transform`, which is one DH link).

The full chain measured by a tracker is
``T_meas_target = T_meas_base · T_base_flange(q) · T_flange_target``.
"""

from __future__ import annotations

import numpy as np
import torch

from armcal.geometry.urdf_kinematics import origin_matrices, urdf_axis_frames, urdf_chain_frames, urdf_forward_kinematics_naive, urdf_link_parts, urdf_links_numpy

__all__ = [
    "DH_COLUMNS",
    "CONVENTIONS",
    "KINEMATIC_CONVENTIONS",
    "joint_offsets",
    "dh_transform",
    "forward_kinematics",
    "forward_kinematics_naive",
    "joint_axis_frames",
    "link_constants",
    "chain_frames",
    "forward_kinematics_numpy",
    "FEW_ROWS",
    "frame_vectors_numpy",
]

DH_COLUMNS = ("a", "alpha", "d", "theta", "beta")
CONVENTIONS = ("standard", "modified")
URDF = "urdf"
KINEMATIC_CONVENTIONS = CONVENTIONS + (URDF,)  # the DH conventions and the URDF parameterisation


def _check_convention(convention: str) -> None:
    if convention not in KINEMATIC_CONVENTIONS:
        raise ValueError(f"unknown kinematic convention {convention!r}: expected one of {', '.join(KINEMATIC_CONVENTIONS)}")


def joint_offsets(dh: torch.Tensor, convention: str) -> torch.Tensor:
    """(n,) each joint's zero offset (``θ_i = q_i + offset``): DH ``theta`` (column 3), or the URDF
    table's ``offset`` (column 6)."""
    return dh[:, 6] if convention == URDF else dh[:, 3]


def _ry(beta: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(beta), torch.sin(beta)
    one, zero = torch.ones_like(beta), torch.zeros_like(beta)
    return torch.stack(
        [
            torch.stack([c, zero, s, zero], -1),
            torch.stack([zero, one, zero, zero], -1),
            torch.stack([-s, zero, c, zero], -1),
            torch.stack([zero, zero, zero, one], -1),
        ],
        -2,
    )


def dh_transform(theta, d, a, alpha, beta=None, convention: str = "standard") -> torch.Tensor:
    """Homogeneous transform of one DH link (all arguments broadcast; lengths mm, angles rad).

    Args:
        theta: total joint angle ``q + theta_offset`` (rad).
        d, a: offsets (mm).
        alpha: twist (rad).
        beta: Hayati rotation about y (rad), or None for plain DH.
        convention: ``"standard"`` or ``"modified"`` (see module docstring).
    Returns:
        (..., 4, 4) transform from link frame i-1 to link frame i.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown DH convention {convention!r}: expected one of {', '.join(CONVENTIONS)}")
    theta, d, a, alpha = torch.broadcast_tensors(*(torch.as_tensor(x, dtype=torch.float64) if not isinstance(x, torch.Tensor) else x for x in (theta, d, a, alpha)))
    ct, st = torch.cos(theta), torch.sin(theta)
    ca, sa = torch.cos(alpha), torch.sin(alpha)
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    if convention == "standard":
        rows = [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [zero, sa, ca, d],
            [zero, zero, zero, one],
        ]
        T = torch.stack([torch.stack(r, -1) for r in rows], -2)
        if beta is not None:
            T = T @ _ry(torch.as_tensor(beta, dtype=T.dtype).expand_as(theta))
        return T
    # modified: Rx(α)·Tx(a)·Ry(β)·Rz(θ)·Tz(d)
    if beta is None:
        rows = [
            [ct, -st, zero, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [zero, zero, zero, one],
        ]
        return torch.stack([torch.stack(r, -1) for r in rows], -2)
    rx_tx = torch.stack(
        [
            torch.stack([one, zero, zero, a], -1),
            torch.stack([zero, ca, -sa, zero], -1),
            torch.stack([zero, sa, ca, zero], -1),
            torch.stack([zero, zero, zero, one], -1),
        ],
        -2,
    )
    rz_tz = torch.stack(
        [
            torch.stack([ct, -st, zero, zero], -1),
            torch.stack([st, ct, zero, zero], -1),
            torch.stack([zero, zero, one, d], -1),
            torch.stack([zero, zero, zero, one], -1),
        ],
        -2,
    )
    return rx_tx @ _ry(torch.as_tensor(beta, dtype=rx_tx.dtype).expand_as(theta)) @ rz_tz


def forward_kinematics(
    q: torch.Tensor,
    dh: torch.Tensor,
    convention: str = "standard",
    base: torch.Tensor | None = None,
    tool: torch.Tensor | None = None,
    return_links: bool = False,
    prismatic=None,
):
    """Pose of the tool (or flange) for joint values ``q``, batched and differentiable.

    Args:
        q: (..., n) joint values: **rad** for a revolute joint, **mm** for a prismatic one.
        dh: (n, 5) kinematic table, columns :data:`DH_COLUMNS` (mm / rad).
        convention: ``"standard"`` or ``"modified"``.
        base: optional (..., 4, 4) ``T_meas_base`` (mm); identity when None.
        tool: optional (..., 4, 4) ``T_flange_target`` (mm); identity when None.
        return_links: also return the (..., n, 4, 4) cumulative link frames (base frame).
        prismatic: None (every joint revolute) or n bools, True where joint i is prismatic.
    Returns:
        (..., 4, 4) ``T_meas_target`` in mm (and the link frames if asked for).
    """
    _check_convention(convention)
    q = torch.as_tensor(q) if not isinstance(q, torch.Tensor) else q
    if q.shape[-1] != dh.shape[0]:
        raise ValueError(f"joint vector has {q.shape[-1]} values but the robot has {dh.shape[0]} joints")
    dtype = torch.promote_types(q.dtype, dh.dtype)
    q, dh = q.to(dtype), dh.to(dtype)
    frames = chain_frames(q, dh, link_constants(dh, convention), convention, _linear_mask(prismatic, dh.shape[0]))
    T = frames[-1]
    if tool is not None:
        T = T @ tool.to(T.dtype)
    if base is not None:
        b = base.to(T.dtype)
        T = b @ T
        if return_links:
            frames = [b @ F for F in frames]
    if return_links:
        return T, torch.stack(frames, dim=-3)
    return T


def link_constants(dh: torch.Tensor, convention: str) -> torch.Tensor:
    """(n, 4, 4) the part of each DH link that does not depend on q (lengths mm, angles rad).

    Standard: link i is ``Rz(θ_i)·C_i`` with ``C_i = Tz(d)·Tx(a)·Rx(α)·Ry(β)``; modified:
    ``C_i·Rz(θ_i)·Tz(d_i)`` with ``C_i = Rx(α)·Tx(a)·Ry(β)``; URDF: ``C_i·M_i(θ_i)`` with ``C_i``
    the joint origin. :func:`chain_frames` takes them, so a module that runs the chain many times
    computes them once.
    """
    _check_convention(convention)
    if convention == URDF:
        return origin_matrices(dh)
    zero = torch.zeros_like(dh[:, 0])
    if convention == "standard":
        return dh_transform(zero, dh[:, 2], dh[:, 0], dh[:, 1], dh[:, 4], "standard")
    return dh_transform(zero, zero, dh[:, 0], dh[:, 1], dh[:, 4], "modified")


def _linear_mask(prismatic, n: int) -> list[bool] | None:
    """``prismatic`` as a list of n bools, or None where no joint is prismatic."""
    if prismatic is None:
        return None
    flags = [bool(v) for v in (prismatic.tolist() if isinstance(prismatic, (torch.Tensor, np.ndarray)) else prismatic)]
    if len(flags) != n:
        raise ValueError(f"prismatic: expected one flag per joint ({n}), found {len(flags)}")
    return flags if any(flags) else None


def chain_frames(q: torch.Tensor, dh: torch.Tensor, links: torch.Tensor, convention: str, prismatic: list[bool] | None = None) -> list[torch.Tensor]:
    """The cumulative link frames ``T_base_i`` (i = 1…n), each (..., 4, 4) mm, for joints q (..., n)
    (rad; mm for a prismatic joint).

    The chain behind :func:`forward_kinematics`, written for TorchScript (scripted modules call it
    as it is). ``dh`` (n, 5) and ``links`` (n, 4, 4) = :func:`link_constants` ``(dh, convention)``
    must share q's dtype. The q-dependent part of a link only mixes two columns, so the chain costs
    one 4×4 product per joint. ``prismatic``: None (all revolute: this arithmetic, unchanged) or n
    bools; a prismatic joint's fixed ``θ_i`` turns the same two columns, and its ``q_i`` slides
    along the z axis the link's ``d`` lies on (standard: before ``C_i``; modified: added to ``d``).
    """
    if convention == "urdf":
        return urdf_chain_frames(q, dh, links, prismatic)
    if prismatic is not None:
        return _chain_frames_mixed(q, dh, links, convention, prismatic)
    theta = q + dh[:, 3]
    c, s = torch.cos(theta), torch.sin(theta)
    T = torch.eye(4, dtype=q.dtype, device=q.device).expand(list(q.shape[:-1]) + [4, 4])
    frames: list[torch.Tensor] = []
    for i in range(dh.shape[0]):
        ci, si = c[..., i].unsqueeze(-1), s[..., i].unsqueeze(-1)
        if convention == "standard":
            c0, c1 = T[..., :, 0], T[..., :, 1]
            T = torch.stack([ci * c0 + si * c1, ci * c1 - si * c0, T[..., :, 2], T[..., :, 3]], dim=-1) @ links[i]
        else:
            A = T @ links[i]
            a0, a1, a2 = A[..., :, 0], A[..., :, 1], A[..., :, 2]
            T = torch.stack([ci * a0 + si * a1, ci * a1 - si * a0, a2, dh[i, 2] * a2 + A[..., :, 3]], dim=-1)
        frames.append(T)
    return frames


def _chain_frames_mixed(q: torch.Tensor, dh: torch.Tensor, links: torch.Tensor, convention: str, prismatic: list[bool]) -> list[torch.Tensor]:
    """:func:`chain_frames` of a chain with prismatic joints (``prismatic``: n bools)."""
    T = torch.eye(4, dtype=q.dtype, device=q.device).expand(list(q.shape[:-1]) + [4, 4])
    frames: list[torch.Tensor] = []
    for i in range(dh.shape[0]):
        if prismatic[i]:
            theta = dh[i, 3].expand(q.shape[:-1])
            slide = q[..., i].unsqueeze(-1)
        else:
            theta = q[..., i] + dh[i, 3]
            slide = torch.zeros_like(q[..., i]).unsqueeze(-1)
        ci, si = torch.cos(theta).unsqueeze(-1), torch.sin(theta).unsqueeze(-1)
        if convention == "standard":  # Rz(θ)·Tz(q)·C_i: Tz(q) moves the origin along z, which Rz keeps
            c0, c1 = T[..., :, 0], T[..., :, 1]
            T = torch.stack([ci * c0 + si * c1, ci * c1 - si * c0, T[..., :, 2], T[..., :, 3] + slide * T[..., :, 2]], dim=-1) @ links[i]
        else:
            A = T @ links[i]
            a0, a1, a2 = A[..., :, 0], A[..., :, 1], A[..., :, 2]
            T = torch.stack([ci * a0 + si * a1, ci * a1 - si * a0, a2, (dh[i, 2] + slide) * a2 + A[..., :, 3]], dim=-1)
        frames.append(T)
    return frames


def joint_axis_frames(links: torch.Tensor, convention: str, dh: torch.Tensor | None = None) -> torch.Tensor:
    """The frames about whose z axis each joint turns, from the cumulative link frames.

    Standard DH: joint i turns about z of frame i−1 (the base frame for joint 1); modified DH
    (Craig): about z of frame i. Each frame's origin lies on its joint's axis.

    Args:
        links: (..., n, 4, 4) cumulative link frames ``T_base_i`` (i = 1…n), as returned by
            :func:`forward_kinematics` with ``return_links=True`` (mm).
        convention: ``"standard"``, ``"modified"`` or ``"urdf"``.
        dh: the (n, 13) URDF table (its axes and points), needed for ``"urdf"`` only: joint i
            turns about its own axis in its child frame i.
    Returns:
        (..., n, 4, 4): column 2 of the rotation is joint i's axis, column 3 a point on it (mm).
    """
    if not torch.jit.is_scripting():
        _check_convention(convention)
    if convention == "urdf":
        if dh is None:
            raise ValueError("joint_axis_frames of a URDF chain needs its table (dh)")
        return urdf_axis_frames(links, dh)
    if convention == "modified":
        return links
    eye = torch.eye(4, dtype=links.dtype, device=links.device).expand(list(links.shape[:-3]) + [1, 4, 4])
    return torch.cat([eye, links[..., :-1, :, :]], dim=-3)


FEW_ROWS = 256  # up to this many poses the NumPy twins run faster than torch (per-operation overhead: one pose ~8× faster); from ~1,000 torch's batched products win (10,000 poses: torch ~3× faster)
_PARTS: dict = {}  # (DH table bytes, convention) → link parts; a few skeletons per process
_PARTS_MAX = 16


def _link_parts_numpy(dh, convention: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(theta (n,), parts, parts transposed)``: the joint zero offsets and (3, n, 4, 4) ``(A, B, D)`` with link i = ``cos θ_i·A_i + sin θ_i·B_i + D_i`` (θ_i = q_i +
    ``theta_i``): the q-dependent factor ``Rz(θ)`` (modified: ``Rz(θ)·Tz(d)``) split into its cos,
    sin and constant parts (only 0, ±1 and d: exact) and multiplied into :func:`link_constants`.
    Kept per DH table and convention (the table's bytes are the key)."""
    table = np.ascontiguousarray(dh.detach().cpu().numpy() if isinstance(dh, torch.Tensor) else dh, dtype=np.float64)
    key = (table.tobytes(), table.shape, convention)
    parts = _PARTS.get(key)
    if parts is None and convention == URDF:
        t = torch.as_tensor(table)
        parts = urdf_link_parts(t, origin_matrices(t)).numpy()
        if len(_PARTS) >= _PARTS_MAX:
            _PARTS.pop(next(iter(_PARTS)))
        _PARTS[key] = parts = (table[:, 6].copy(), parts, np.ascontiguousarray(np.swapaxes(parts, -1, -2)))
    if parts is None:
        links = link_constants(torch.as_tensor(table), convention).numpy()
        n = len(table)
        cos_part, sin_part, const = np.zeros((n, 4, 4)), np.zeros((n, 4, 4)), np.zeros((n, 4, 4))
        cos_part[:, 0, 0] = cos_part[:, 1, 1] = 1.0
        sin_part[:, 0, 1], sin_part[:, 1, 0] = -1.0, 1.0
        const[:, 2, 2] = const[:, 3, 3] = 1.0
        if convention == "standard":  # Rz(θ)·C
            parts = np.stack([cos_part @ links, sin_part @ links, const @ links])
        else:  # C·Rz(θ)·Tz(d)
            const[:, 2, 3] = table[:, 2]
            parts = np.stack([links @ cos_part, links @ sin_part, links @ const])
        if len(_PARTS) >= _PARTS_MAX:
            _PARTS.pop(next(iter(_PARTS)))
        _PARTS[key] = parts = (table[:, 3].copy(), parts, np.ascontiguousarray(np.swapaxes(parts, -1, -2)))
    return parts


def _mixed_links_numpy(q: np.ndarray, dh, convention: str, prismatic: list[bool]) -> np.ndarray:
    """(N, n, 4, 4) the links of a chain with prismatic joints at joints q (N, n) (rad / mm)."""
    table = np.asarray(dh.detach().cpu().numpy() if isinstance(dh, torch.Tensor) else dh, dtype=np.float64)
    if convention == URDF:
        return urdf_links_numpy(q, table, prismatic)
    links = link_constants(torch.as_tensor(table), convention).numpy()
    n = len(table)
    L = np.empty(q.shape[:1] + (n, 4, 4))
    for i in range(n):
        theta = np.full(len(q), table[i, 3]) if prismatic[i] else q[:, i] + table[i, 3]
        slide = q[:, i] if prismatic[i] else np.zeros(len(q))
        c, s = np.cos(theta), np.sin(theta)
        Rz = np.zeros((len(q), 4, 4))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = c, -s, s, c
        Rz[:, 2, 2] = Rz[:, 3, 3] = 1.0
        if convention == "standard":
            Rz[:, 2, 3] = slide
            L[:, i] = Rz @ links[i]
        else:
            Rz[:, 2, 3] = table[i, 2] + slide
            L[:, i] = links[i] @ Rz
    return L


def forward_kinematics_numpy(q, dh, convention: str = "standard", tool=None, return_links: bool = False, prismatic=None):
    """NumPy float64 twin of :func:`forward_kinematics` (no base, no autograd) for a few poses,
    where torch's per-operation overhead is most of the cost: all links in three broadcast
    operations, then one 4×4 product per joint. Agrees with it to float rounding (~1e-13 mm).

    Args:
        q: (..., n) joint angles (rad), array-like.
        dh: (n, 5) kinematic table (tensor or array), columns :data:`DH_COLUMNS` (mm / rad).
        convention: ``"standard"`` or ``"modified"``.
        tool: optional (..., 4, 4) or (4, 4) ``T_flange_target`` (mm).
        return_links: also return the (..., n, 4, 4) cumulative link frames ``T_base_i``.
        prismatic: None (every joint revolute) or n bools (q_i in mm where True).
    Returns:
        (..., 4, 4) ``T_base_target`` in mm (and the link frames if asked for), NumPy arrays.
    """
    _check_convention(convention)
    theta0, (A, B, D), _ = _link_parts_numpy(dh, convention)
    q = np.asarray(q, dtype=np.float64)
    n = len(theta0)
    if q.shape[-1] != n:
        raise ValueError(f"joint vector has {q.shape[-1]} values but the robot has {n} joints")
    lead = q.shape[:-1]
    mask = _linear_mask(prismatic, n)
    if mask is None:
        theta = q.reshape(-1, n) + theta0
        L = np.cos(theta)[..., None, None] * A + np.sin(theta)[..., None, None] * B + D  # (N, n, 4, 4)
    else:
        L = _mixed_links_numpy(q.reshape(-1, n), dh, convention, mask)
    if return_links:
        frames = np.empty_like(L)
        frames[:, 0] = L[:, 0]
        for i in range(1, n):
            np.matmul(frames[:, i - 1], L[:, i], out=frames[:, i])
        T = frames[:, -1]
    else:
        T = L[:, 0]
        for i in range(1, n):
            T = T @ L[:, i]
    T = T.reshape(lead + (4, 4))
    if tool is not None:
        T = T @ np.asarray(tool, dtype=np.float64)
    if return_links:
        return T, frames.reshape(lead + (n, 4, 4))
    return T


def frame_vectors_numpy(q, dh, convention: str, k: int, u, prismatic=None) -> np.ndarray:
    """``T_base_k(q) · u``: homogeneous vectors ``u`` (m, 4) given in DH frame ``k`` (1…n), in the
    base frame (mm), for joints q (..., n) rad — e.g. ``u = (0, 0, 0, 1)`` the frame's origin,
    ``(1, 0, 0, 0)`` its x axis. NumPy float64, any batch size: the chain runs right to left as
    matrix–vector products, each link ``cos θ·A + sin θ·B + D`` applied as three (N·m, 4)×(4, 4)
    products, a fraction of the work of the full frames of :func:`forward_kinematics`.

    ``prismatic``: None (every joint revolute) or n bools (q_i in mm where True).

    Returns:
        (..., m, 4) the vectors in the base frame.
    """
    _check_convention(convention)
    theta0, _, (At, Bt, Dt) = _link_parts_numpy(dh, convention)  # the parts transposed: V · Aᵀ
    q = np.asarray(q, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    n = len(theta0)
    if q.shape[-1] != n or not 1 <= k <= n:
        raise ValueError(f"joint vector has {q.shape[-1]} values but the robot has {n} joints (frame {k} asked for)")
    lead = q.shape[:-1]
    if _linear_mask(prismatic, n) is not None:
        _, frames = forward_kinematics_numpy(q, dh, convention, return_links=True, prismatic=prismatic)
        return np.einsum("...ij,mj->...mi", frames[..., k - 1, :, :], u)
    m = len(u)
    theta = np.repeat(q.reshape(-1, n)[:, :k] + theta0[:k], m, axis=0)  # (N·m, k)
    c, s = np.cos(theta), np.sin(theta)
    V = np.tile(u, (len(theta) // m, 1))  # (N·m, 4): plain 2-D products below
    for i in range(k - 1, -1, -1):
        V = c[:, i, None] * (V @ At[i]) + s[:, i, None] * (V @ Bt[i]) + V @ Dt[i]
    return V.reshape(lead + u.shape)


def axis_rotation(axis: int, angle: float) -> np.ndarray:
    """4×4 float64 rotation by ``angle`` rad about the x (0), y (1) or z (2) axis."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.eye(4)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def axis_translation(axis: int, dist: float) -> np.ndarray:
    """4×4 float64 translation by ``dist`` (mm) along the x (0), y (1) or z (2) axis."""
    T = np.eye(4)
    T[axis, 3] = dist
    return T


def forward_kinematics_naive(q, dh, convention="standard", base=None, tool=None, prismatic=None) -> np.ndarray:
    """Reference twin of :func:`forward_kinematics`: one pose at a time, elementary matrices, numpy.

    Args:
        q: (N, n) or (n,) joint values (rad; mm for a prismatic joint).
        dh: (n, 5) table as in :data:`DH_COLUMNS`.
        prismatic: None or n bools: joint i slides d (``d + q_i``) instead of turning θ.
    Returns:
        (N, 4, 4) or (4, 4) poses (mm).
    """
    _check_convention(convention)
    if convention == URDF:
        T = urdf_forward_kinematics_naive(q, dh, prismatic)
        T = T if base is None else np.asarray(base, dtype=np.float64) @ T
        return T if tool is None else T @ np.asarray(tool, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    dh = np.asarray(dh, dtype=np.float64)
    single = q.ndim == 1
    qs = q[None] if single else q
    out = []
    for row in qs:
        T = np.eye(4) if base is None else np.asarray(base, dtype=np.float64).copy()
        for i, (qi, (a, alpha, d, theta, beta)) in enumerate(zip(row, dh)):
            if prismatic is not None and prismatic[i]:
                qi, d = 0.0, d + qi
            if convention == "standard":
                L = axis_rotation(2, qi + theta) @ axis_translation(2, d) @ axis_translation(0, a) @ axis_rotation(0, alpha) @ axis_rotation(1, beta)
            else:
                L = axis_rotation(0, alpha) @ axis_translation(0, a) @ axis_rotation(1, beta) @ axis_rotation(2, qi + theta) @ axis_translation(2, d)
            T = T @ L
        if tool is not None:
            T = T @ np.asarray(tool, dtype=np.float64)
        out.append(T)
    res = np.stack(out)
    return res[0] if single else res
