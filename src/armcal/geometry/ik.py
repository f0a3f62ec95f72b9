"""Numerical inverse kinematics: pose residuals, Jacobians and a batched damped-least-squares solver.

The generic pieces behind :func:`armcal.compensate.nominal_ik` and the compensation of a
calibrated model; nothing here knows about robots files or models, only about joint vectors,
DH tables and pose functions ``q → T``.

* :func:`pose_residual` — ``e = [P* − P (mm); Log(R*·Rᵀ) (rad)]``, the paper's pose error with
  the desired pose as the measurement.
* :func:`geometric_jacobian`, :func:`skeleton_jacobian` — the analytic Jacobian of a revolute DH
  chain (:func:`skeleton_jacobian_numpy`: its NumPy twin for a few rows; :func:`jacobian_from_links_numpy`: the
  same from link frames already at hand); :func:`model_jacobian` — the same layout for any differentiable pose function, by autograd
  (its naive twin in the tests: finite differences); :func:`central_difference_jacobian` — the
  same for any pose function by central differences, all ``2n`` steps in one call.
* :func:`dls_step` — the damped least-squares step ``Δq = Jᵀ(J Jᵀ + λ I)⁻¹ e``.
* :func:`solve_poses` — batched Levenberg–Marquardt over many rows at once, returning a
  :class:`PoseSolution`.

Solver: residual ``[P* − P(q); w · Log(R*·R(q)ᵀ)]`` (``w`` mm/rad, ``weight``), step
``Δq = Jᵀ(J Jᵀ + λ I)⁻¹ e`` (the minimum-norm step, which for the 3×n position-only rows keeps the
rest of the arm where it was), per-row adaptive ``λ`` relative to the mean diagonal of ``J Jᵀ``
(accepted step: ``λ/10``; rejected: ``λ·10``; a row stops when λ passes 1e4 or after 5 steps in a
row that gain less than 1 %) and a cap on the largest joint step. Rows that meet the tolerances
leave the batch; the rest go on, so one hard row never holds up the others. The iteration runs in
NumPy (one target costs a few dozen small operations a step: microseconds each, where torch's
cost tens); the pose functions get NumPy arrays and may compute in torch (autograd) or NumPy.

Units: mm and rad; float64 throughout. Only :mod:`armcal.geometry` is used.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from armcal.geometry.kinematics import forward_kinematics, forward_kinematics_numpy, joint_axis_frames
from armcal.geometry.rotations import rotation_error, rotation_error_numpy

__all__ = [
    "pose_residual",
    "geometric_jacobian",
    "skeleton_jacobian",
    "skeleton_jacobian_numpy",
    "jacobian_from_links_numpy",
    "model_jacobian",
    "central_difference_jacobian",
    "dls_step",
    "solve_poses",
    "PoseSolution",
]

_LAMBDA0 = 1e-8  # initial damping, relative to the mean diagonal of J Jᵀ
_LAMBDA_MIN = 1e-14
_LAMBDA_STALL = 1e4  # a row whose (relative) damping climbs past this has stalled
_PATIENCE = 5  # steps in a row without a 1 % gain after which a row counts as stalled
_SLOW = 0.5  # cost ratio (error ratio 0.7) above which an accepted step counts as slow


# ----------------------------------------------------------------------------------------------
# Pure pieces


def pose_residual(P_des: torch.Tensor, R_des: torch.Tensor | None, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Residual of poses ``T`` (..., 4, 4) against desired ones (tensors, or NumPy arrays: then
    the rotation log is :func:`rotation_error_numpy`).

    Args:
        P_des: (..., 3) desired positions (mm).
        R_des: (..., 3, 3) desired rotations, or None (position only).
        T: (..., 4, 4) achieved / predicted poses (mm).
    Returns:
        ``(e_p, e_r)``: ``P_des − P`` (..., 3) mm and ``Log(R_des · Rᵀ)`` (..., 3) rad (None
        without ``R_des``) — the paper's pose error with the desired pose as the measurement.
    """
    e_p = P_des - T[..., :3, 3]
    if R_des is None:
        return e_p, None
    if isinstance(T, np.ndarray):
        return e_p, rotation_error_numpy(R_des, T[..., :3, :3])
    return e_p, rotation_error(R_des, T[..., :3, :3])


def geometric_jacobian(links: torch.Tensor, p: torch.Tensor, convention: str, prismatic=None) -> torch.Tensor:
    """Geometric Jacobian of a DH chain at the point ``p``, in the base frame.

    Args:
        links: (N, n, 4, 4) cumulative link frames ``T_base_i`` (i = 1…n), as returned by
            :func:`armcal.geometry.kinematics.forward_kinematics` with ``return_links=True``.
        p: (N, 3) the point whose velocity the rows 0–2 give (mm), e.g. the target origin.
        convention: ``"standard"`` (joint i turns about z of frame i−1) or ``"modified"``
            (about z of frame i); see :func:`armcal.geometry.kinematics.joint_axis_frames`.
        prismatic: None (every joint revolute) or n bools.
    Returns:
        (N, 6, n): rows ``[v (mm/rad); ω (rad/rad)]``, ``v_i = z_i × (p − o_i)``, ``ω_i = z_i``;
        a prismatic joint's column ``[z_i (mm/mm); 0]``.
    """
    frames = joint_axis_frames(links, convention)
    z = frames[..., :3, 2]  # (N, n, 3)
    o = frames[..., :3, 3]
    v = torch.linalg.cross(z, p[:, None, :] - o, dim=-1)
    if prismatic is not None and any(prismatic):
        lin = torch.as_tensor([bool(f) for f in prismatic], device=z.device)[:, None]
        v, z = torch.where(lin, z, v), torch.where(lin, torch.zeros_like(z), z)
    return torch.cat([v, z], dim=-1).transpose(-1, -2)


def skeleton_jacobian(q: torch.Tensor, dh: torch.Tensor, convention: str, tool: torch.Tensor | None = None, prismatic=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose and geometric Jacobian of a DH chain with a tool.

    Args:
        q: (N, n) joint angles (rad).
        dh: (n, 5) kinematic table (mm / rad), columns a, alpha, d, theta, beta.
        convention: ``"standard"`` or ``"modified"``.
        tool: (N, 4, 4) or (4, 4) ``T_flange_target`` (mm), or None.
        prismatic: None (every joint revolute) or n bools (q_i in mm where True).
    Returns:
        ``(T (N, 4, 4) T_base_target, J (N, 6, n))`` — see :func:`geometric_jacobian`.
    """
    T, links = forward_kinematics(q, dh, convention, tool=tool, return_links=True, prismatic=prismatic)
    return T, geometric_jacobian(links, T[:, :3, 3], convention, prismatic)


def skeleton_jacobian_numpy(q, dh, convention: str, tool=None, prismatic=None) -> tuple[np.ndarray, np.ndarray]:
    """NumPy float64 twin of :func:`skeleton_jacobian` for a few rows, where torch's per-operation
    overhead is most of the cost (:func:`~armcal.geometry.kinematics.forward_kinematics_numpy`);
    agrees with it to float rounding.

    Args:
        q: (N, n) joint angles (rad); dh: (n, 5) table (tensor or array, mm / rad);
        convention: ``"standard"`` or ``"modified"``; tool: (N, 4, 4) or (4, 4) ``T_flange_target`` (mm) or None.
    Returns:
        ``(T (N, 4, 4) T_base_target, J (N, 6, n))`` as NumPy arrays.
    """
    T, links = forward_kinematics_numpy(q, dh, convention, tool=tool, return_links=True, prismatic=prismatic)
    return T, jacobian_from_links_numpy(links, T[..., :3, 3], convention, prismatic)


def jacobian_from_links_numpy(links: np.ndarray, p: np.ndarray, convention: str, prismatic=None) -> np.ndarray:
    """NumPy twin of :func:`geometric_jacobian`: (..., 6, n) ``[z_i × (p − o_i); z_i]`` from the
    (..., n, 4, 4) cumulative link frames (mm) of
    :func:`~armcal.geometry.kinematics.forward_kinematics_numpy` at the point ``p`` (..., 3) mm,
    so a caller that holds the frames (the pose just evaluated) builds the Jacobian without a
    second chain. The cross product is written out (``np.cross`` costs ~10 µs a call)."""
    n = links.shape[-3]
    if convention == "modified":
        z, o = links[..., :3, 2], links[..., :3, 3]
    else:  # joint i turns about z of frame i − 1 (the base frame for joint 1)
        z = np.empty(links.shape[:-3] + (n, 3))
        o = np.empty_like(z)
        z[..., 0, :], o[..., 0, :] = (0.0, 0.0, 1.0), 0.0
        z[..., 1:, :], o[..., 1:, :] = links[..., :-1, :3, 2], links[..., :-1, :3, 3]
    r = p[..., None, :] - o
    J = np.empty(links.shape[:-3] + (6, n))
    zt, rt = np.swapaxes(z, -1, -2), np.swapaxes(r, -1, -2)  # (..., 3, n)
    J[..., 0, :] = zt[..., 1, :] * rt[..., 2, :] - zt[..., 2, :] * rt[..., 1, :]
    J[..., 1, :] = zt[..., 2, :] * rt[..., 0, :] - zt[..., 0, :] * rt[..., 2, :]
    J[..., 2, :] = zt[..., 0, :] * rt[..., 1, :] - zt[..., 1, :] * rt[..., 0, :]
    J[..., 3:, :] = zt
    if prismatic is not None and any(prismatic):  # a sliding joint moves every point along its axis and turns nothing
        lin = np.asarray([bool(f) for f in prismatic])
        J[..., :3, lin] = zt[..., lin]
        J[..., 3:, lin] = 0.0
    return J


def model_jacobian(forward, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose and 6×n Jacobian of any differentiable row-wise pose function, by autograd.

    Args:
        forward: ``q (N, n) → T (N, 4, 4)``, each row depending only on its own joints
            (e.g. :meth:`armcal.calibrator.Calibrator.forward_base`).
        q: (N, n) joint angles (rad).
    Returns:
        ``(T, J)``: J (N, 6, n) with rows ``∂P/∂q`` (mm/rad) and the angular velocity
        ``ω = vee(∂R/∂q · Rᵀ)`` (rad/rad) — the same layout as :func:`geometric_jacobian`.
    """
    q = q.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        T = forward(q)
        R0 = T[:, :3, :3].detach()
        W = T[:, :3, :3] @ R0.transpose(-1, -2)
        outs = [T[:, 0, 3], T[:, 1, 3], T[:, 2, 3], 0.5 * (W[:, 2, 1] - W[:, 1, 2]), 0.5 * (W[:, 0, 2] - W[:, 2, 0]), 0.5 * (W[:, 1, 0] - W[:, 0, 1])]
        out = torch.stack(outs, dim=1)  # (N, 6)
        seeds = torch.eye(6, dtype=q.dtype)[:, None, :].expand(6, *out.shape)
        try:  # one vmapped backward pass for the six rows
            (g,) = torch.autograd.grad(out, q, grad_outputs=seeds, is_grads_batched=True, retain_graph=True)
            J = g.permute(1, 0, 2)
        except RuntimeError:  # an op without a batching rule: six plain passes
            J = torch.stack([torch.autograd.grad(out[:, k].sum(), q, retain_graph=True)[0] for k in range(6)], dim=1)
    return T.detach(), J


def central_difference_jacobian(pose, q: np.ndarray, step: float = 1e-4) -> np.ndarray:
    """(N, 6, n) Jacobian of a row-wise pose function by central differences, in the layout of
    :func:`geometric_jacobian`: rows ``∂P/∂q`` (mm/rad) and ``ω`` with
    ``Log(R(q + h·e_k)·R(q − h·e_k)ᵀ) / 2h`` (rad/rad).

    All ``2n`` steps of every row go through ``pose`` in one call of ``2n·N`` rows: a pose
    function with a fixed cost per call (a calibrated model's NumPy pass: ~1 ms for one row's
    twelve poses) pays it once, where autograd through the model pays six reverse passes
    (:func:`model_jacobian`: 7–15 ms for one row on the loaded 2-core machine). With
    ``step = 1e-4`` rad it agreed with autograd to ~4e-9 of the largest entry on the hybrid
    models of ``benchmarks/realtime.py`` (truncation ~h², float32 network noise ~1e-8/h).

    Args:
        pose: ``pose(q (M, n) rad) → (P (M, 3) mm, R (M, 3, 3))``, NumPy arrays, each row
            depending only on its own joints.
        q: (N, n) joint angles (rad).
        step: h (rad).
    Returns:
        (N, 6, n) NumPy float64.
    """
    q = np.asarray(q, dtype=np.float64)
    N, n = q.shape
    eye = np.eye(n) * step
    P, R = pose((q[:, None, :] + np.concatenate([eye, -eye])[None]).reshape(-1, n))  # (N·2n, ...): +h then −h per joint
    P, R = np.asarray(P).reshape(N, 2, n, 3), np.asarray(R).reshape(N, 2, n, 3, 3)
    J = np.empty((N, 6, n))
    J[:, :3] = np.swapaxes(P[:, 0] - P[:, 1], 1, 2) / (2.0 * step)
    J[:, 3:] = np.swapaxes(rotation_error_numpy(R[:, 0], R[:, 1]), 1, 2) / (2.0 * step)
    return J


def dls_step(J: torch.Tensor, e: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """Damped least-squares step ``Δq = Jᵀ (J Jᵀ + λ I)⁻¹ e`` (minimum norm for wide J).

    Args:
        J: (N, m, n) Jacobians (m = 6 pose rows or 3 position rows).
        e: (N, m) residuals, same units as the rows of J.
        lam: (N,) damping λ ≥ 0 (units of J Jᵀ).
        All three tensors, or all three NumPy arrays (the result is of the same kind).
    Returns:
        (N, n) joint steps (rad).
    """
    m = J.shape[-2]
    Jt = J.swapaxes(-1, -2)
    if isinstance(J, np.ndarray):
        A = J @ Jt
        A.reshape(A.shape[:-2] + (m * m,))[..., :: m + 1] += lam[..., None]  # + λ I on the diagonal, in place: the same sums without an identity product
        return (Jt @ np.linalg.solve(A, e[..., None]))[..., 0]
    A = J @ Jt + lam[:, None, None] * torch.eye(m, dtype=J.dtype)
    return (Jt @ torch.linalg.solve(A, e[..., None]))[..., 0]


# ----------------------------------------------------------------------------------------------
# The batched solver


@dataclass
class PoseSolution:
    """Result of :func:`solve_poses` (N rows, NumPy arrays).

    Attributes:
        q: (N, n) the last accepted joints (rad).
        e_p: (N, 3) position residual ``P* − P(q)`` (mm).
        e_r: (N, 3) orientation residual ``Log(R*·R(q)ᵀ)`` (rad), None for position-only rows.
        iterations: (N,) steps tried per row.
        converged: (N,) the row met both tolerances.
        exact_rows: (N,) the row switched to the ``exact`` Jacobian.
    """

    q: np.ndarray
    e_p: np.ndarray
    e_r: np.ndarray | None
    iterations: np.ndarray
    converged: np.ndarray
    exact_rows: np.ndarray


@dataclass(frozen=True)
class _Goal:
    """What a row must meet and how its cost weighs orientation (mm/rad)."""

    weight: float
    tol_mm: float
    tol_rad: float

    def met(self, e_p: np.ndarray, e_r: np.ndarray | None) -> np.ndarray:
        ok = np.sqrt(_sumsq(e_p)) <= self.tol_mm
        if e_r is not None:
            ok &= np.sqrt(_sumsq(e_r)) <= self.tol_rad
        return ok

    def evaluate(self, e_p: np.ndarray, e_r: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``(cost, met)`` of the residuals: the cost ``‖e_p‖² + w²·‖e_r‖²`` and :meth:`met`, from one pass of sums."""
        sp = _sumsq(e_p)
        if e_r is None:
            return sp, np.sqrt(sp) <= self.tol_mm
        sr = _sumsq(e_r)
        return sp + self.weight * self.weight * sr, (np.sqrt(sp) <= self.tol_mm) & (np.sqrt(sr) <= self.tol_rad)


def _sumsq(x: np.ndarray) -> np.ndarray:
    """Σ x² over the last axis (the ufunc's reduce: ``ndarray.sum`` adds a few µs of Python per call)."""
    return np.add.reduce(x * x, axis=-1)


@dataclass
class _RowState:
    """The solver's per-row state (N rows, NumPy), updated in place."""

    q: np.ndarray
    e_p: np.ndarray
    e_r: np.ndarray | None
    cost: np.ndarray
    lam: np.ndarray  # damping relative to the mean diagonal of J Jᵀ
    iters: np.ndarray
    use_exact: np.ndarray  # the row uses the exact Jacobian
    stalled: np.ndarray
    no_gain: np.ndarray  # steps in a row without a 1 % gain
    J_cache: np.ndarray  # the exact Jacobian, kept while its steps succeed
    cache_ok: np.ndarray

    @classmethod
    def start(cls, q0, e_p, e_r, cost, with_exact: bool) -> "_RowState":
        n = q0.shape[0]
        return cls(
            q=q0.copy(),
            e_p=e_p,
            e_r=e_r,
            cost=cost,
            lam=np.full(n, _LAMBDA0),
            iters=np.zeros(n, dtype=np.int64),
            use_exact=np.zeros(n, dtype=bool),
            stalled=np.zeros(n, dtype=bool),
            no_gain=np.zeros(n, dtype=np.int64),
            J_cache=np.zeros((n if with_exact else 0, 6, q0.shape[1])),
            cache_ok=np.zeros(n, dtype=bool),
        )


def _array(x) -> np.ndarray:
    """A float64 NumPy view of a tensor (no copy) or array."""
    return x.detach().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, dtype=np.float64)


def solve_poses(forward, jacobian, exact, q0, P_des, R_des, *, weight, tol_mm, tol_rad, max_iterations, max_step) -> PoseSolution:
    """Batched Levenberg–Marquardt on ``e(q) = [P* − P; w·Log(R*·Rᵀ)]`` (see the module docstring).

    The iteration runs in NumPy float64 (a few rows cost microseconds per operation, not torch's
    tens), and so do its callbacks' arguments: a torch pose function wraps them with
    ``torch.from_numpy`` (shared memory, no copy).

    Args:
        forward: ``forward(q, idx) → T (rows, 4, 4)`` evaluates the rows ``idx`` (an int64
            array) at joints ``q`` (rows, n), a float64 array; T an array or a tensor.
        jacobian: ``jacobian(q, idx) → J (rows, 6, n)``, the Jacobian used by default.
        exact: the same signature, or None: the Jacobian a row switches to when a step fails or
            contracts slowly while its error is above ten times the tolerance.
        q0: (N, n) start joints (rad).
        P_des: (N, 3) desired positions (mm); R_des: (N, 3, 3) desired rotations or None.
        weight: mm per rad of orientation error in the cost.
        tol_mm, tol_rad: a row is met when both residual norms are below these.
        max_iterations: most steps per row.
        max_step: cap on the largest joint change of one step (rad).
    Returns:
        :class:`PoseSolution` (NumPy arrays).
    """
    goal = _Goal(weight, tol_mm, tol_rad)
    q0, P_des, R_des = np.array(_array(q0)), _array(P_des), None if R_des is None else _array(R_des)
    rows = np.arange(q0.shape[0])
    with torch.no_grad():  # the forward passes need no graph (an autograd Jacobian enables its own)
        T = _array(forward(q0, rows))
        e_p, e_r = pose_residual(P_des, R_des, T)
        cost, met = goal.evaluate(e_p, e_r)
        s = _RowState.start(q0, e_p, e_r, cost, exact is not None)
        for _ in range(max_iterations):
            active = rows[~met & ~s.stalled]
            if active.size == 0:
                break
            qa = s.q[active]
            J = _row_jacobians(s, active, qa, jacobian, exact)
            dq = _capped_step(J, s, active, weight, max_step)
            q_new = qa + dq
            T_new = _array(forward(q_new, active))
            ep_new, er_new = pose_residual(P_des[active], None if R_des is None else R_des[active], T_new)
            c_new, met_new = goal.evaluate(ep_new, er_new)
            better = _update(s, active, q_new, ep_new, er_new, c_new, goal, exact is not None)
            met[active] = met_new & better  # a rejected step leaves its row unmet, as it was (active)
    return PoseSolution(s.q, s.e_p, s.e_r, s.iters, met, s.use_exact)


def _row_jacobians(s: _RowState, active, qa, jacobian, exact) -> np.ndarray:
    """(rows, 6, n) Jacobians of the active rows: the exact one where a row uses it, else the default."""
    ex = s.use_exact[active]
    if exact is None or not ex.any():
        return _array(jacobian(qa, active))
    J = np.empty((active.size, 6, qa.shape[1]))
    # the model's Jacobian is kept while its steps succeed (Newton–chord) and recomputed after a
    # failed step: it costs ~ten forward passes (autograd through the whole model, or twelve steps)
    redo = ex & ~s.cache_ok[active]
    if redo.any():
        s.J_cache[active[redo]] = _array(exact(qa[redo], active[redo]))
        s.cache_ok[active[redo]] = True
    J[ex] = s.J_cache[active[ex]]
    if not ex.all():
        J[~ex] = _array(jacobian(qa[~ex], active[~ex]))
    return J


def _capped_step(J: np.ndarray, s: _RowState, active, weight: float, max_step: float) -> np.ndarray:
    """The damped step of the active rows on the weighted system, its largest joint change capped."""
    m = 3 if s.e_r is None else 6
    e = s.e_p[active]
    if s.e_r is None:
        J = J[:, :3]
    else:
        J = J * _row_weights(weight)  # the orientation rows × weight (a new array)
        e_w = np.empty((active.size, 6))
        e_w[:, :3] = e
        np.multiply(s.e_r[active], weight, out=e_w[:, 3:])
        e = e_w
    scale = np.add.reduce(J * J, axis=(-1, -2)) / m  # mean diagonal of J Jᵀ: λ is relative to it
    dq = dls_step(J, e, s.lam[active] * scale)
    biggest = np.maximum.reduce(np.abs(dq), axis=-1, keepdims=True)
    return dq * np.minimum(max_step / np.maximum(biggest, 1e-300), 1.0)


@lru_cache(maxsize=16)
def _row_weights(weight: float) -> np.ndarray:
    """(6, 1) the factors of the weighted system's rows: 1 for position, ``weight`` for orientation (read-only, kept per weight)."""
    out = np.array([[1.0], [1.0], [1.0], [weight], [weight], [weight]])
    out.flags.writeable = False
    return out


def _update(s: _RowState, active, q_new, ep_new, er_new, c_new, goal: _Goal, with_exact: bool) -> np.ndarray:
    """Accept the steps that lowered the cost (``c_new``: their cost), adapt λ, switch slow rows
    to the exact Jacobian and mark the rows that stalled. Returns the accepted steps (a mask over ``active``)."""
    c_old = s.cost[active]
    better = c_new < c_old
    s.iters[active] += 1
    every = bool(better.all())  # the common step: every row accepted (no masks to apply, no rejects)
    acc = active if every else active[better]
    s.q[acc] = q_new if every else q_new[better]
    s.e_p[acc] = ep_new if every else ep_new[better]
    if s.e_r is not None:
        s.e_r[acc] = er_new if every else er_new[better]
    s.cost[acc] = c_new if every else c_new[better]
    s.lam[acc] = np.maximum(s.lam[acc] / 10.0, _LAMBDA_MIN)
    if not every:
        rej = active[~better]
        s.lam[rej] = s.lam[rej] * 10.0
        s.cache_ok[rej] = False
    if with_exact:
        # a step that fails or leaves most of the error, while the error is still well above
        # the tolerance (near it, float noise of the model, not the Jacobian, limits the gain)
        poor = ~better | (c_new > _SLOW * c_old)
        if poor.any():  # (the common step: every row gained well, none switches)
            e_r = None if s.e_r is None else s.e_r[active] / 10.0
            s.use_exact[active[poor & ~goal.met(s.e_p[active] / 10.0, e_r)]] = True
    # a row whose cost has not dropped by 1 % in _PATIENCE steps in a row has stalled
    gain = better & (c_new < 0.99 * c_old)
    if every and gain.all():  # the common step: every row gained, its λ went down: none stalls
        s.no_gain[active] = 0
        return better
    s.no_gain[active[~gain]] += 1
    s.no_gain[active[gain]] = 0
    s.stalled |= (s.lam > _LAMBDA_STALL) | (s.no_gain >= _PATIENCE)
    return better
