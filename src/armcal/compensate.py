"""Compensated joint commands: the joints that make the *real* arm reach a desired pose.

A calibrated model (:class:`armcal.calibrator.Calibrator`) predicts where the measured target
really is for joints q. Compensation inverts it: for each desired pose it finds q with
``model(q) = desired``, batched over all rows, in float64.

* :func:`compensate_poses` — desired poses of the measured target in the **tracker frame** (the
  frame of the calibration data; :class:`armcal.data.Targets`), mapped into the robot base frame
  with the session's base ``T_meas_base``. Position-only rows (no orientation) fix the position
  and take the smallest joint change from the start (minimum-norm steps).
* :func:`compensate_program` — a joint program written for the controller's *nominal* model.
  Its intent is ``T_int(q) = FK_nominal(q) · T_flange_target``, the nominal DH chain in the
  model's base frame (frame 0 of the identified chain) with the model's identified tool of the
  target: the frames are the ones the model itself uses, so the only difference between intent
  and prediction is the kinematic and non-geometric error the calibration found. The solve starts
  from the program's own joints.
* :func:`nominal_ik` — numerical inverse kinematics of a geometric (DH) model: the robot file's
  nominal one, or a calibrated model's skeleton. It gives the start where a target has no joints.

Solver (one pure step function per piece, :func:`dls_step`, :func:`geometric_jacobian`): damped
least squares / Levenberg–Marquardt on the residual ``e = [P* − P(q) (mm); w · Log(R*·R(q)ᵀ) (rad)]``
(``w`` = ``orientation_weight`` mm/rad), step ``Δq = Jᵀ(J Jᵀ + λ I)⁻¹ e`` (the minimum-norm step,
which for the 3×6 position-only rows keeps the rest of the arm where it was), per-row adaptive
``λ`` relative to the mean diagonal of ``J Jᵀ`` (accepted step: ``λ/10``; rejected: ``λ·10``; a row
stops when λ passes 1e4 or after 5 steps in a row that gain less than 1 %) and a cap on the
largest joint step. Rows that
meet the tolerances leave the batch; the rest go on, so one hard row never holds up the others.

Jacobian (``jacobian=``): ``"model"`` is the model's own 6×6 Jacobian by autograd through the
skeleton and the residual networks (:meth:`Calibrator.forward_base`: six reverse passes over
the batch; the SVD layer of the orientation branch has a backward but no forward-mode rule);
``"skeleton"`` is the analytic geometric Jacobian of the model's DH skeleton (at ``q + δq(q)`` where the
model has a joint-error model, whose own slope is left out), a quasi-Newton
approximation whose error is the networks' (and joint-error model's) own slope, some 1e-3 of the
skeleton's, so each step still gains about three digits while costing one forward pass instead
of about thirteen; ``"auto"`` (default) uses the skeleton Jacobian and switches a row to the
model's Jacobian (kept while its steps succeed, recomputed after a failed one) as soon as a step fails or leaves more than 70 % of its error while that error is
still above ten times the tolerance. The solution
is the root of the *full* model's residual whichever Jacobian is used.

Statuses (:data:`STATUSES`), checked in this order; every refused row says why in ``reason``:

* ``unreachable`` — the desired position is farther from the base than the arm's reach bound
  (sum of the link lengths ``√(a² + d²)`` plus the tool offset); or, with no start joints, the
  geometric IK found no solution from any seed; or the solve stalled at more than
  ``unreachable_mm`` / ``unreachable_deg`` from the target.
* ``not_converged`` — closer than that, but not within ``tol_mm`` / ``tol_deg`` after
  ``max_iterations``.
* ``branch_change`` — the solution left the start configuration: a joint moved more than
  ``max_joint_change_deg`` (default 20°) from its start, or the sign of ``det J`` of the skeleton's
  geometric Jacobian changed between start and solution. ``det J`` is the product of the
  shoulder, elbow and wrist singular factors, so its sign flips exactly when a singularity lies
  between the two — the configuration flags (lefty/righty, elbow up/down, wrist flip) a
  controller refuses to change in a Cartesian move.
* ``joint_limits`` — a joint of the solution lies outside the robot's limits (no 2π wrapping: the
  solution stays continuous with the start).
* ``ok`` — within tolerance.

Units: mm, rad inside; residuals reported in mm and degrees. Quaternions, where they cross an
interface (files), are w, x, y, z.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from armcal.errors import ArmcalError, DataError
from armcal.geometry.kinematics import forward_kinematics
from armcal.geometry.rotations import so3_log

__all__ = [
    "STATUSES",
    "JACOBIANS",
    "CompensationResult",
    "IKResult",
    "compensate_poses",
    "compensate_program",
    "nominal_ik",
    "intended_poses",
    "write_compensation",
    "geometric_jacobian",
    "skeleton_jacobian",
    "model_jacobian",
    "dls_step",
    "pose_residual",
    "reach_bound",
    "configuration_sign",
]

STATUSES = ("ok", "unreachable", "joint_limits", "branch_change", "not_converged")
JACOBIANS = ("auto", "model", "skeleton")

_LIMIT_TOL = 1e-9  # rad
_LAMBDA0 = 1e-8  # initial damping, relative to the mean diagonal of J Jᵀ
_LAMBDA_MIN = 1e-14
_LAMBDA_STALL = 1e4  # a row whose (relative) damping climbs past this has stalled
_BATCH_SEEDS = 1024  # rows × starts below which the remaining IK starts run as one batch
_PATIENCE = 5  # steps in a row without a 1 % gain after which a row counts as stalled
_SLOW = 0.5  # cost ratio (error ratio 0.7) above which an accepted step counts as slow


# ----------------------------------------------------------------------------------------------
# Pure pieces


def pose_residual(P_des: torch.Tensor, R_des: torch.Tensor | None, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Residual of poses ``T`` (..., 4, 4) against desired ones.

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
    return e_p, so3_log(R_des @ T[..., :3, :3].transpose(-1, -2))


def geometric_jacobian(links: torch.Tensor, p: torch.Tensor, convention: str) -> torch.Tensor:
    """Geometric Jacobian of a revolute DH chain at the point ``p``, in the base frame.

    Args:
        links: (N, n, 4, 4) cumulative link frames ``T_base_i`` (i = 1…n), as returned by
            :func:`armcal.kinematics.forward_kinematics` with ``return_links=True``.
        p: (N, 3) the point whose velocity the rows 0–2 give (mm), e.g. the target origin.
        convention: ``"standard"`` (joint i turns about z of frame i−1) or ``"modified"``
            (about z of frame i).
    Returns:
        (N, 6, n): rows ``[v (mm/rad); ω (rad/rad)]``, ``v_i = z_i × (p − o_i)``, ``ω_i = z_i``.
    """
    if convention == "standard":
        eye = torch.eye(4, dtype=links.dtype).expand(links.shape[0], 1, 4, 4)
        frames = torch.cat([eye, links[:, :-1]], dim=1)
    elif convention == "modified":
        frames = links
    else:
        raise ValueError(f"unknown DH convention {convention!r}: expected standard or modified")
    z = frames[..., :3, 2]  # (N, n, 3)
    o = frames[..., :3, 3]
    v = torch.linalg.cross(z, p[:, None, :] - o, dim=-1)
    return torch.cat([v, z], dim=-1).transpose(-1, -2)


def skeleton_jacobian(q: torch.Tensor, dh: torch.Tensor, convention: str, tool: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose and geometric Jacobian of a DH chain with a tool.

    Args:
        q: (N, n) joint angles (rad).
        dh: (n, 5) kinematic table (mm / rad), columns a, alpha, d, theta, beta.
        convention: ``"standard"`` or ``"modified"``.
        tool: (N, 4, 4) or (4, 4) ``T_flange_target`` (mm), or None.
    Returns:
        ``(T (N, 4, 4) T_base_target, J (N, 6, n))`` — see :func:`geometric_jacobian`.
    """
    T, links = forward_kinematics(q, dh, convention, tool=tool, return_links=True)
    return T, geometric_jacobian(links, T[:, :3, 3], convention)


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


def dls_step(J: torch.Tensor, e: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """Damped least-squares step ``Δq = Jᵀ (J Jᵀ + λ I)⁻¹ e`` (minimum norm for wide J).

    Args:
        J: (N, m, n) Jacobians (m = 6 pose rows or 3 position rows).
        e: (N, m) residuals, same units as the rows of J.
        lam: (N,) damping λ ≥ 0 (units of J Jᵀ).
    Returns:
        (N, n) joint steps (rad).
    """
    m = J.shape[-2]
    A = J @ J.transpose(-1, -2) + lam[:, None, None] * torch.eye(m, dtype=J.dtype)
    y = torch.linalg.solve(A, e[..., None])
    return (J.transpose(-1, -2) @ y)[..., 0]


def reach_bound(dh, tool=None) -> float | np.ndarray:
    """An upper bound of the distance (mm) from the robot base origin to the target origin:
    ``Σ √(a_i² + d_i²) + ‖t_tool‖``. Poses farther away cannot be reached.

    Args:
        dh: (n, 5) kinematic table (mm / rad).
        tool: (..., 4, 4) ``T_flange_target`` or None.
    """
    dh = np.asarray(dh.numpy() if isinstance(dh, torch.Tensor) else dh, dtype=np.float64)
    arm = float(np.sum(np.hypot(dh[:, 0], dh[:, 2])))
    if tool is None:
        return arm
    t = np.asarray(tool.numpy() if isinstance(tool, torch.Tensor) else tool, dtype=np.float64)[..., :3, 3]
    return arm + np.linalg.norm(t, axis=-1)


def configuration_sign(q, dh, convention: str) -> np.ndarray:
    """(N,) sign (+1 / −1, 0 at a singularity) of ``det J`` of the chain's 6×6 geometric Jacobian.

    The determinant does not depend on the tool point, and it changes sign exactly where the arm
    passes a shoulder, elbow or wrist singularity: two joint vectors with different signs are on
    different configuration branches.
    """
    q = torch.as_tensor(np.asarray(q, dtype=np.float64))
    dh = torch.as_tensor(dh) if not isinstance(dh, torch.Tensor) else dh
    _, J = skeleton_jacobian(q, dh, convention)
    return torch.sign(torch.linalg.det(J)).numpy()


def _wrap_into_limits(q: np.ndarray, lim: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Move each joint by multiples of 2π into its limits where possible, nearest to ``ref``."""
    out = q.copy()
    best = np.full(q.shape, np.inf)
    for k in range(-2, 3):
        cand = q + 2.0 * math.pi * k
        inside = (cand >= lim[:, 0] - _LIMIT_TOL) & (cand <= lim[:, 1] + _LIMIT_TOL)
        dist = np.where(inside, np.abs(cand - ref), np.inf)
        take = dist < best
        out = np.where(take, cand, out)
        best = np.where(take, dist, best)
    return out


# ----------------------------------------------------------------------------------------------
# The batched solver


@dataclass
class _Solution:
    q: torch.Tensor
    e_p: torch.Tensor
    e_r: torch.Tensor | None
    iterations: torch.Tensor
    converged: torch.Tensor
    exact_rows: torch.Tensor  # rows that used the model's Jacobian


def _solve(forward, jacobian, exact, q0, P_des, R_des, *, weight, tol_mm, tol_rad, max_iterations, max_step) -> _Solution:
    """Batched LM on ``e(q) = [P* − P; w·Log(R*·Rᵀ)]``.

    ``forward(q, idx) → T`` evaluates rows ``idx``; ``jacobian(q, idx) → J (rows, 6, 6)`` is the
    Jacobian used by default and ``exact(q, idx)`` (or None) the one a row switches to when a
    step fails or contracts slowly.
    """
    n = q0.shape[0]
    q = q0.clone()
    rows = torch.arange(n)
    with torch.no_grad():
        T = forward(q, rows)
    e_p, e_r = pose_residual(P_des, R_des, T)

    def cost_of(ep, er):
        c = (ep * ep).sum(-1)
        return c if er is None else c + weight * weight * (er * er).sum(-1)

    cost = cost_of(e_p, e_r)
    lam = torch.full((n,), _LAMBDA0, dtype=q.dtype)
    iters = torch.zeros(n, dtype=torch.int64)
    use_exact = torch.zeros(n, dtype=torch.bool)
    stalled = torch.zeros(n, dtype=torch.bool)
    no_gain = torch.zeros(n, dtype=torch.int64)
    J_cache = torch.zeros(n if exact is not None else 0, 6, q.shape[1], dtype=q.dtype)
    cache_ok = torch.zeros(n, dtype=torch.bool)

    def met(ep, er):
        ok = torch.linalg.vector_norm(ep, dim=-1) <= tol_mm
        if er is not None:
            ok &= torch.linalg.vector_norm(er, dim=-1) <= tol_rad
        return ok

    m = 3 if R_des is None else 6
    for _ in range(max_iterations):
        active = torch.nonzero(~met(e_p, e_r) & ~stalled)[:, 0]
        if active.numel() == 0:
            break
        qa = q[active]
        J = torch.empty(active.numel(), 6, q.shape[1], dtype=q.dtype)
        ex = use_exact[active]
        if exact is not None and bool(ex.any()):
            # the model's Jacobian is kept while its steps succeed (Newton–chord) and recomputed
            # after a failed step: autograd through the whole model costs ~ten forward passes
            redo = ex & ~cache_ok[active]
            if bool(redo.any()):
                J_cache[active[redo]] = exact(qa[redo], active[redo])
                cache_ok[active[redo]] = True
            J[ex] = J_cache[active[ex]]
        if bool((~ex).any()):
            J[~ex] = jacobian(qa[~ex], active[~ex])
        J = J[:, :m].clone()
        e = e_p[active]
        if R_des is not None:
            J[:, 3:] *= weight
            e = torch.cat([e, weight * e_r[active]], dim=-1)
        scale = (J * J).sum(dim=(-1, -2)) / m  # mean diagonal of J Jᵀ: λ is relative to it
        dq = dls_step(J, e, lam[active] * scale)
        biggest = dq.abs().amax(-1, keepdim=True)
        dq = dq * torch.clamp(max_step / biggest.clamp_min(1e-300), max=1.0)
        q_new = qa + dq
        with torch.no_grad():
            T_new = forward(q_new, active)
        ep_new, er_new = pose_residual(P_des[active], None if R_des is None else R_des[active], T_new)
        c_new = cost_of(ep_new, er_new)
        c_old = cost[active]
        better = c_new < c_old
        iters[active] += 1
        acc = active[better]
        q[acc] = q_new[better]
        e_p[acc] = ep_new[better]
        if e_r is not None:
            e_r[acc] = er_new[better]
        cost[acc] = c_new[better]
        lam[acc] = torch.clamp(lam[acc] / 10.0, min=_LAMBDA_MIN)
        rej = active[~better]
        lam[rej] = lam[rej] * 10.0
        cache_ok[rej] = False
        if exact is not None:
            # a step that fails or leaves most of the error, while the error is still well above
            # the tolerance (near it, float noise of the model, not the Jacobian, limits the gain)
            slow = (~better | (c_new > _SLOW * c_old)) & ~met(e_p[active] / 10.0, None if e_r is None else e_r[active] / 10.0)
            use_exact[active[slow]] = True
        # a row whose cost has not dropped by 1 % in _PATIENCE steps in a row has stalled
        gain = better & (c_new < 0.99 * c_old)
        no_gain[active[~gain]] += 1
        no_gain[active[gain]] = 0
        stalled |= (lam > _LAMBDA_STALL) | (no_gain >= _PATIENCE)
    return _Solution(q, e_p, e_r, iters, met(e_p, e_r), use_exact)


# ----------------------------------------------------------------------------------------------
# Inverse kinematics of a geometric model


@dataclass
class IKResult:
    """Result of :func:`nominal_ik` (N rows).

    Attributes:
        q: (N, 6) joint angles (rad); the best attempt where no solution was found.
        converged: (N,) the pose was met within the tolerances.
        within_limits: (N,) q lies inside the robot's joint limits.
        position_mm: (N,) remaining position error (mm).
        orientation_deg: (N,) remaining orientation error (deg; NaN for position only).
        seed: (N,) index of the seed that gave the solution (−1 where none did; 0 for ``q0``).
    """

    q: np.ndarray
    converged: np.ndarray
    within_limits: np.ndarray
    position_mm: np.ndarray
    orientation_deg: np.ndarray
    seed: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(N,) converged and within the joint limits."""
        return self.converged & self.within_limits


def _random_joints(robot, n: int, seed: int) -> np.ndarray:
    """(n, 6) joints uniform in the robot's limits ∩ ±180° (rad), seeded."""
    lim = robot.limits()
    lo = np.maximum(lim[:, 0], -math.pi)
    hi = np.minimum(lim[:, 1], math.pi)
    rng = np.random.default_rng([int(seed), 7])
    return lo + (hi - lo) * rng.random((int(n), robot.n_joints))


def _pose_features(T: np.ndarray, orientation: bool, length_mm: float) -> np.ndarray:
    """Points of pose space for nearest-neighbour seeding: position (mm) and, with orientation,
    the rotation matrix entries scaled by ``length_mm`` (chordal distance × length)."""
    f = [T[:, :3, 3]]
    if orientation:
        f.append(length_mm * T[:, :3, :3].reshape(len(T), 9))
    return np.concatenate(f, axis=1)


def _nearest_seeds(robot, T_flange: np.ndarray, k: int, *, orientation: bool, table_size: int, seed: int) -> np.ndarray:
    """(N, k, 6) start joints: the joints of the k table poses nearest to each desired flange pose.

    The table is ``table_size`` random joint vectors inside the limits and their flange poses.
    """
    from scipy.spatial import cKDTree

    q_tab = _random_joints(robot, table_size, seed)
    F = forward_kinematics(torch.as_tensor(q_tab), robot.dh_table(), robot.convention).numpy()
    length = max(float(reach_bound(robot.dh_table())) / 3.0, 1.0)
    tree = cKDTree(_pose_features(F, orientation, length))
    k = min(int(k), table_size)
    _, idx = tree.query(_pose_features(T_flange, orientation, length), k=k)
    idx = np.asarray(idx).reshape(len(T_flange), k)
    return q_tab[idx]


def nominal_ik(
    robot,
    T_base_target,
    q0=None,
    *,
    tool=None,
    orientation: bool = True,
    seeds=32,
    seed: int = 0,
    table_size: int = 4096,
    max_iterations: int = 100,
    tol_mm: float = 1e-6,
    tol_deg: float = 1e-6,
    orientation_weight: float = 1000.0,
) -> IKResult:
    """Numerical inverse kinematics of a geometric (DH) model, batched.

    Damped least squares with the analytic geometric Jacobian, float64, all rows at once. With
    ``q0`` it starts from there only, which keeps the configuration branch of ``q0``. Without, the
    starts are the joints of the ``seeds`` poses nearest to the desired flange pose in a seeded
    table of ``table_size`` random in-limit configurations (position in mm plus the rotation
    entries × a third of the reach); round r tries the r-th nearest for the rows still unsolved,
    and a row keeps its first solution inside the joint limits (each solution first moved by
    multiples of 2π into the limits where possible). An (S, 6) array of ``seeds`` is tried in
    the same way, the same seeds for every row.

    Args:
        robot: a :class:`armcal.robot.Robot` (its DH table, beta included, and its limits).
        T_base_target: (N, 4, 4) desired target poses in the robot base frame (mm); with
            ``orientation=False`` only their translations count.
        q0: (N, 6) or (6,) start joints (rad), or None.
        tool: (4, 4) or (N, 4, 4) ``T_flange_target`` (mm); None: the robot's own tool.
        orientation: False solves for the position only (3 equations, minimum-norm steps).
        seeds: starts tried per row (nearest table poses), or an (S, 6) array of joints (rad).
        seed: seeds the table.
        table_size: configurations in the seed table.
        max_iterations: LM iterations per start.
        tol_mm, tol_deg: tolerances on the position (mm) and orientation (deg) error.
        orientation_weight: mm per rad of orientation error in the LM cost.
    Returns:
        :class:`IKResult`.
    """
    T_des = torch.as_tensor(np.asarray(T_base_target, dtype=np.float64))
    if T_des.ndim != 3 or T_des.shape[1:] != (4, 4):
        raise DataError(f"IK targets: expected (N, 4, 4) poses in mm, found shape {tuple(T_des.shape)}")
    n = T_des.shape[0]
    nj = robot.n_joints
    dh = robot.dh_table()
    tool_t = torch.as_tensor(np.asarray(robot.tool_matrix() if tool is None else tool, dtype=np.float64))
    if tool_t.ndim == 2:
        tool_t = tool_t.expand(n, 4, 4)
    if tool_t.shape != (n, 4, 4):
        raise DataError(f"IK tool: expected (4, 4) or ({n}, 4, 4), found shape {tuple(tool_t.shape)}")
    lim = robot.limits()
    P_des = T_des[:, :3, 3]
    R_des = T_des[:, :3, :3] if orientation else None

    if q0 is not None:
        q0 = np.asarray(q0, dtype=np.float64)
        if q0.shape not in ((nj,), (n, nj)):
            raise DataError(f"IK start q0: expected ({nj},) or ({n}, {nj}) joint angles in rad, found shape {q0.shape}")
        starts = np.broadcast_to(q0, (n, nj))[:, None, :]
    elif isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ArmcalError(f"IK seeds: expected at least 1, found {seeds}")
        T_np = T_des.numpy()
        if not orientation:
            T_np = T_np.copy()
            T_np[:, :3, :3] = np.eye(3)
        F = T_np @ np.linalg.inv(tool_t.numpy())  # desired flange pose
        if not orientation:  # the flange sits somewhere on a sphere round the target: seed on the target point
            F[:, :3, 3] = T_np[:, :3, 3]
        starts = _nearest_seeds(robot, F, int(seeds), orientation=orientation, table_size=int(table_size), seed=seed)
    else:
        s = np.asarray(seeds, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != nj:
            raise DataError(f"IK seeds: expected an int or an (S, {nj}) array of joint angles in rad, found shape {s.shape}")
        starts = np.broadcast_to(s[None], (n, *s.shape))

    q_best = np.full((n, nj), np.nan)
    conv = np.zeros(n, dtype=bool)
    inside = np.zeros(n, dtype=bool)
    err_p = np.full(n, np.inf)
    err_r = np.full(n, np.nan)
    which = np.full(n, -1, dtype=np.int64)
    todo = np.arange(n)
    # one start at a time while many rows are left; then all remaining starts of the few left at once
    n_starts = starts.shape[1]
    k = 0
    while todo.size and k < n_starts:
        ks = list(range(k, n_starts)) if todo.size * (n_starts - k) <= _BATCH_SEEDS else [k]
        k += len(ks)
        rows_f = np.repeat(todo, len(ks))
        k_f = np.tile(np.asarray(ks), todo.size)
        idx = torch.as_tensor(rows_f)
        start = np.ascontiguousarray(starts[rows_f, k_f])
        sol = _solve(
            lambda q, i: forward_kinematics(q, dh, robot.convention, tool=tool_t[idx[i]]),
            lambda q, i: skeleton_jacobian(q, dh, robot.convention, tool_t[idx[i]])[1],
            None,
            torch.as_tensor(start),
            P_des[idx],
            None if R_des is None else R_des[idx],
            weight=orientation_weight,
            tol_mm=tol_mm,
            tol_rad=math.radians(tol_deg),
            max_iterations=max_iterations,
            max_step=0.5,
        )
        qk = _wrap_into_limits(sol.q.numpy(), lim, start)
        ck = sol.converged.numpy()
        ik = np.all((qk >= lim[:, 0] - _LIMIT_TOL) & (qk <= lim[:, 1] + _LIMIT_TOL), axis=1)
        pk = torch.linalg.vector_norm(sol.e_p, dim=-1).numpy()
        rk = np.full(len(rows_f), np.nan) if sol.e_r is None else np.degrees(torch.linalg.vector_norm(sol.e_r, dim=-1).numpy())
        # per row, the best attempt: solved (earliest start) > converged outside the limits > smallest error
        score = np.where(ck & ik, 0, np.where(ck, 1, 2)).astype(np.float64)
        key = np.lexsort((np.where(score == 0, k_f, 0), pk, score, rows_f))  # sorted by row, then score, ...
        first = key[np.r_[True, rows_f[key][1:] != rows_f[key][:-1]]]
        for j in first:
            i = rows_f[j]
            old = 0 if (conv[i] and inside[i]) else (1 if conv[i] else 2)
            if score[j] < old or (score[j] == old and pk[j] < err_p[i]):
                q_best[i], conv[i], inside[i], err_p[i], err_r[i], which[i] = qk[j], ck[j], ik[j], pk[j], rk[j], k_f[j]
        todo = todo[~(conv[todo] & inside[todo])]
    which[~(conv & inside)] = -1
    return IKResult(q_best, conv, inside, err_p, err_r, which)


# ----------------------------------------------------------------------------------------------
# Compensation


@dataclass
class CompensationResult:
    """Compensated joints, one row per desired pose.

    Attributes:
        q: (N, 6) joints (rad) at which the model predicts the desired pose; for refused rows the
            last iterate (NaN where there was no start at all).
        q_start: (N, 6) the start joints (given, program, or geometric IK; NaN where none).
        status: (N,) one of :data:`STATUSES`.
        reason: (N,) why a row was refused ("" for ``ok``).
        residual_mm: (N,) predicted position residual ``‖P* − P(q)‖`` (mm).
        residual_deg: (N,) predicted orientation residual (deg; NaN for position-only rows).
        iterations: (N,) LM iterations.
        desired_base: (N, 4, 4) desired ``T_base_target`` (mm); for position-only rows the
            rotation part is NaN.
        session, target: (N,) labels of each row.
        seconds: wall time of the solve.
        info: solver settings and counters (e.g. rows that used the model's Jacobian).
    """

    q: np.ndarray
    q_start: np.ndarray
    status: np.ndarray
    reason: np.ndarray
    residual_mm: np.ndarray
    residual_deg: np.ndarray
    iterations: np.ndarray
    desired_base: np.ndarray
    session: np.ndarray
    target: np.ndarray
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.status)

    @property
    def ok(self) -> np.ndarray:
        """(N,) rows whose compensated joints met the target."""
        return self.status == "ok"

    def counts(self) -> dict[str, int]:
        """Rows per status (every status of :data:`STATUSES`, zeros included)."""
        return {s: int(np.sum(self.status == s)) for s in STATUSES}

    def summary(self) -> dict:
        """``{"n", "ok", "refused": {status: count}, "worst_mm", "worst_deg", "seconds"}``; the
        worst residuals are over the ``ok`` rows (NaN when there are none)."""
        ok = self.ok
        c = self.counts()
        rd = self.residual_deg[ok]
        rd = rd[np.isfinite(rd)]
        return {
            "n": len(self),
            "ok": c["ok"],
            "refused": {k: v for k, v in c.items() if k != "ok" and v},
            "worst_mm": float(np.max(self.residual_mm[ok])) if ok.any() else float("nan"),
            "worst_deg": float(np.max(rd)) if rd.size else float("nan"),
            "seconds": float(self.seconds),
        }

    def summary_line(self) -> str:
        """One line: how many met, refused by reason, worst residual."""
        s = self.summary()
        refused = ", ".join(f"{k} {v}" for k, v in s["refused"].items()) or "none"
        worst = f"{s['worst_mm']:.3g} mm" + ("" if math.isnan(s["worst_deg"]) else f", {s['worst_deg']:.3g} deg")
        return f"compensated {s['ok']} of {s['n']} targets; refused: {refused}; worst residual {worst if s['ok'] else '-'}; {s['seconds']:.3f} s"


def _calibrator(cal):
    from armcal.calibrator import Calibrator, load

    if isinstance(cal, Calibrator):
        cal._fitted()
        c = cal
    else:
        c = load(cal)
    if c.method == "dnn":
        raise ArmcalError("a dnn model has no physical skeleton (no base or tool frame) to express a target in; compensate with a hybrid, coupled, lm or frames model")
    return c


@contextlib.contextmanager
def _eval_mode(cal):
    net = getattr(cal, "networks_", None)
    was = net is not None and net.training
    if was:
        net.eval()
    try:
        yield
    finally:
        if was:
            net.train(True)


def _check_settings(max_iterations, tol_mm, tol_deg, max_joint_change_deg, jacobian, chunk_size, orientation_weight):
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
        raise ArmcalError(f"max_iterations: expected a positive integer, found {max_iterations!r}")
    for name, v in (("tol_mm", tol_mm), ("tol_deg", tol_deg), ("max_joint_change_deg", max_joint_change_deg), ("orientation_weight", orientation_weight)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or not math.isfinite(v):
            raise ArmcalError(f"{name}: expected a positive number, found {v!r}")
    if jacobian not in JACOBIANS:
        raise ArmcalError(f"jacobian: expected one of {', '.join(JACOBIANS)}, found {jacobian!r}")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ArmcalError(f"chunk_size: expected a positive integer, found {chunk_size!r}")


def _tool_stack(geo, labels: np.ndarray) -> torch.Tensor:
    names = list(geo.tools)
    stack = torch.as_tensor(np.stack([np.asarray(geo.tools[k], dtype=np.float64) for k in names]))
    index = {k: i for i, k in enumerate(names)}
    return stack[torch.as_tensor(np.array([index[x] for x in labels], dtype=np.int64))]


def _effective_q(geo, q: torch.Tensor) -> torch.Tensor:
    f = getattr(geo, "effective_q", None)
    return q if f is None else f(q)


def _compensate(cal, P_des, R_des, q_start, sess, tgt, *, max_iterations, tol_mm, tol_deg, max_joint_change_deg, jacobian, chunk_size,
                orientation_weight, unreachable_mm, unreachable_deg, ik_seeds, seed, t0) -> CompensationResult:
    """The shared back end: desired poses in the base frame (P_des (N, 3), R_des (N, 3, 3) or
    None), start joints (N, 6) or None (→ geometric IK of the skeleton)."""
    _check_settings(max_iterations, tol_mm, tol_deg, max_joint_change_deg, jacobian, chunk_size, orientation_weight)
    geo = cal.geometric_
    robot = geo.robot
    dh = robot.dh_table()
    conv = robot.convention
    lim = robot.limits()
    n = len(P_des)
    tools = _tool_stack(geo, tgt)
    status = np.full(n, "ok", dtype=object)
    reason = np.full(n, "", dtype=object)

    # 1. reach
    dist = np.linalg.norm(P_des, axis=1)
    bound = reach_bound(dh, tools)
    far = dist > bound
    for i in np.flatnonzero(far):
        status[i], reason[i] = "unreachable", f"target {dist[i]:.1f} mm from the robot base, beyond the arm's reach ({bound[i]:.1f} mm)"

    # 2. starts
    T_des = np.full((n, 4, 4), np.nan)
    T_des[:, :3, 3] = P_des
    T_des[:, 3] = [0.0, 0.0, 0.0, 1.0]
    if R_des is not None:
        T_des[:, :3, :3] = R_des
    # rows without (finite) start joints start from the geometric IK of the skeleton
    q_start = np.full((n, 6), np.nan) if q_start is None else np.array(q_start, dtype=np.float64)
    rows = np.flatnonzero(~far & ~np.all(np.isfinite(q_start), axis=1))
    if rows.size:
        Tik = T_des[rows].copy()
        if R_des is None:
            Tik[:, :3, :3] = np.eye(3)
        ik = nominal_ik(robot, Tik, tool=tools[rows].numpy(), orientation=R_des is not None, seeds=ik_seeds, seed=seed)
        q_start[rows[ik.ok]] = ik.q[ik.ok]
        failed = np.flatnonzero(~ik.ok)
        near = _near_singular(ik.q[failed], dh, conv) if failed.size else np.zeros(0, dtype=bool)
        for f, j in enumerate(failed):
            i = rows[j]
            if ik.converged[j]:
                status[i], reason[i] = "joint_limits", "every joint solution the geometric IK found leaves the joint limits: " + _limit_text(ik.q[j], lim)
            else:
                miss = f"{ik.position_mm[j]:.3g} mm" + ("" if np.isnan(ik.orientation_deg[j]) else f", {ik.orientation_deg[j]:.3g} deg")
                hint = "; the pose lies at or next to a singularity" if near[f] else ""
                status[i], reason[i] = "unreachable", f"the geometric IK found no joints for this pose from {_n_seeds(ik_seeds)} seeds (closest {miss}){hint}"

    # 3. solve the rows that have a start
    q_sol = q_start.copy()
    e_mm = np.full(n, np.nan)
    e_deg = np.full(n, np.nan)
    iters = np.zeros(n, dtype=np.int64)
    converged = np.zeros(n, dtype=bool)
    n_exact = 0
    solve_rows = np.flatnonzero(status == "ok")
    Pt = torch.as_tensor(P_des)
    Rt = None if R_des is None else torch.as_tensor(R_des)
    weight = float(orientation_weight)
    with _eval_mode(cal):
        for c0 in range(0, solve_rows.size, int(chunk_size)):
            rows = solve_rows[c0 : c0 + int(chunk_size)]
            labels = tgt[rows]
            tool_c = tools[torch.as_tensor(rows)]

            def fwd(q, idx, labels=labels):
                return cal.forward_base(q, labels[idx.numpy()])

            def jac_skeleton(q, idx, tool_c=tool_c):
                return skeleton_jacobian(_effective_q(geo, q), dh, conv, tool_c[idx])[1]

            def jac_model(q, idx, labels=labels):
                lab = labels[idx.numpy()]
                return model_jacobian(lambda x: cal.forward_base(x, lab), q)[1]

            if jacobian == "model":
                primary, fallback = jac_model, None
            elif jacobian == "skeleton":
                primary, fallback = jac_skeleton, None
            else:
                primary, fallback = jac_skeleton, jac_model
            sol = _solve(
                fwd, primary, fallback, torch.as_tensor(q_start[rows]), Pt[rows], None if Rt is None else Rt[rows],
                weight=weight, tol_mm=float(tol_mm), tol_rad=math.radians(tol_deg), max_iterations=int(max_iterations), max_step=0.2,
            )
            q_sol[rows] = sol.q.numpy()
            e_mm[rows] = torch.linalg.vector_norm(sol.e_p, dim=-1).numpy()
            if sol.e_r is not None:
                e_deg[rows] = np.degrees(torch.linalg.vector_norm(sol.e_r, dim=-1).numpy())
            iters[rows] = sol.iterations.numpy()
            converged[rows] = sol.converged.numpy()
            n_exact += int(sol.exact_rows.sum())

    # 4. classify the solved rows (first matching rule wins, see the module docstring)
    r = solve_rows
    if r.size:
        moved = np.degrees(np.abs(q_sol[r] - q_start[r]))
        flipped = configuration_sign(q_start[r], dh, conv) != configuration_sign(q_sol[r], dh, conv)
        outside = np.any((q_sol[r] < lim[:, 0] - _LIMIT_TOL) | (q_sol[r] > lim[:, 1] + _LIMIT_TOL), axis=1)
        far_off = (e_mm[r] > unreachable_mm) | (np.nan_to_num(e_deg[r]) > unreachable_deg)
        singular = np.zeros(r.size, dtype=bool)
        if (~converged[r]).any():
            singular[~converged[r]] = _near_singular(q_sol[r][~converged[r]], dh, conv)
        conv_r = converged[r]
        close = (e_mm[r] <= 10 * tol_mm) & (np.nan_to_num(e_deg[r]) <= 10 * tol_deg)
        singular &= ~close  # within 10× the tolerance a stall is numerical, not geometric
        jitter = np.full((r.size, 2), np.nan)
        stuck = np.flatnonzero(~conv_r & ~far_off & ~singular)
        if stuck.size:
            with _eval_mode(cal):
                jitter[stuck] = _model_jitter(cal, q_sol[r[stuck]], tgt[r[stuck]])
        rules = [
            ("unreachable", ~conv_r & (far_off | singular)),
            ("not_converged", ~conv_r),
            ("branch_change", moved.max(axis=1) > max_joint_change_deg),
            ("branch_change", flipped),
            ("joint_limits", outside),
        ]
        taken = np.zeros(r.size, dtype=bool)
        for k, (name, hit) in enumerate(rules):
            for j in np.flatnonzero(hit & ~taken):
                i = r[j]
                miss = f"{e_mm[i]:.3g} mm" + ("" if np.isnan(e_deg[i]) else f", {e_deg[i]:.3g} deg")
                if k == 0:
                    text = f"the model gets no closer than {miss} to this pose from the start joints"
                    if singular[j]:
                        text += " (the arm is at or next to a singularity there)"
                elif k == 1:
                    text = f"residual {miss} after {iters[i]} iterations (tolerance {tol_mm:g} mm, {tol_deg:g} deg)"
                    jm, jd = jitter[j]
                    if jm > 0.1 * tol_mm or (not np.isnan(e_deg[i]) and jd > 0.1 * tol_deg):
                        text += (f"; the model's own prediction jitters by {jm:.2g} mm, {jd:.2g} deg under 1e-12 rad joint changes"
                                 " (numerical noise of the model), so it cannot be met more closely: loosen the tolerance or fix the model")
                elif k == 2:
                    jj = int(np.argmax(moved[j]))
                    text = f"joint {jj + 1} moved {moved[j, jj]:.1f} deg from its start (more than {max_joint_change_deg:g} deg)"
                elif k == 3:
                    text = "the arm configuration flips between start and solution (det J changes sign: a shoulder, elbow or wrist singularity lies between them)"
                else:
                    text = _limit_text(q_sol[i], lim)
                status[i], reason[i] = name, text
            taken |= hit
    return CompensationResult(
        q=q_sol,
        q_start=q_start,
        status=status,
        reason=reason,
        residual_mm=e_mm,
        residual_deg=e_deg,
        iterations=iters,
        desired_base=T_des,
        session=np.asarray(sess, dtype=object),
        target=np.asarray(tgt, dtype=object),
        seconds=time.perf_counter() - t0,
        info={"jacobian": jacobian, "rows_with_model_jacobian": n_exact, "tol_mm": tol_mm, "tol_deg": tol_deg, "max_joint_change_deg": max_joint_change_deg},
    )


def _model_jitter(cal, q: np.ndarray, labels: np.ndarray, step: float = 1e-12, k: int = 4) -> np.ndarray:
    """(N, 2) spread (mm, deg) of the model's prediction when every joint moves by 0…k·``step``
    rad: a smooth model moves by ~1e-9 mm there, a numerically noisy one by far more."""
    qt = torch.as_tensor(q)
    with torch.no_grad():
        T = torch.stack([cal.forward_base(qt + i * step, labels) for i in range(k + 1)])  # (k+1, N, 4, 4)
    P = T[..., :3, 3]
    dp = torch.linalg.vector_norm(P - P[0], dim=-1).amax(0)
    dr = torch.linalg.vector_norm(so3_log(T[..., :3, :3] @ T[0, :, :3, :3].transpose(-1, -2)), dim=-1).amax(0)
    return torch.stack([dp, torch.rad2deg(dr)], dim=-1).numpy()


def _near_singular(q: np.ndarray, dh, convention: str, ratio: float = 2e-3) -> np.ndarray:
    """(N,) the 6×6 Jacobian (orientation rows × 1000 mm/rad) has σ_min / σ_max below ``ratio``."""
    ok = np.all(np.isfinite(q), axis=1)
    out = np.zeros(len(q), dtype=bool)
    if ok.any():
        _, J = skeleton_jacobian(torch.as_tensor(q[ok]), dh, convention)
        J[:, 3:] *= 1000.0
        s = torch.linalg.svdvals(J).numpy()
        out[ok] = s[:, -1] < ratio * s[:, 0]
    return out


def _n_seeds(seeds) -> int:
    return int(seeds) if isinstance(seeds, (int, np.integer)) else len(seeds)


def _limit_text(q: np.ndarray, lim: np.ndarray) -> str:
    parts = []
    for k in range(len(q)):
        d = math.degrees(q[k])
        if q[k] < lim[k, 0] - _LIMIT_TOL:
            parts.append(f"joint {k + 1} at {d:.2f} deg < {math.degrees(lim[k, 0]):.2f} deg")
        elif q[k] > lim[k, 1] + _LIMIT_TOL:
            parts.append(f"joint {k + 1} at {d:.2f} deg > {math.degrees(lim[k, 1]):.2f} deg")
    return "; ".join(parts) + " (joint limits)"


def _labels(value, default, n: int, what: str) -> np.ndarray:
    if value is None:
        value = default
    if value is None:
        from armcal.data.measurements import DEFAULT_SESSION

        value = DEFAULT_SESSION
    arr = np.asarray(value).astype(str).astype(object)
    if arr.ndim == 0:
        return np.full(n, str(arr), dtype=object)
    if arr.shape != (n,):
        raise DataError(f"{what} labels: expected one label or {n}, found shape {arr.shape}")
    return arr


def compensate_poses(
    cal,
    targets,
    *,
    session=None,
    max_iterations: int = 20,
    tol_mm: float = 1e-4,
    tol_deg: float = 1e-5,
    max_joint_change_deg: float = 20.0,
    jacobian: str = "auto",
    orientation_weight: float = 1000.0,
    chunk_size: int = 16384,
    unreachable_mm: float = 1.0,
    unreachable_deg: float = 1.0,
    ik_seeds=32,
    seed: int = 0,
) -> CompensationResult:
    """Joints at which the calibrated model predicts each desired pose of the measured target.

    Args:
        cal: a fitted :class:`armcal.calibrator.Calibrator` or a model directory.
        targets: :class:`armcal.data.Targets`: desired positions (mm) and optional rotations in
            the tracker frame of the calibration data, optional start joints ``q`` (rad; they fix
            the configuration branch; rows without them, or with NaN, start from the geometric
            IK of the model's skeleton), ``session`` and ``target`` labels.
        session: one session label for every row (overrides ``targets.session``); its base
            frame maps the targets into the robot base frame.
        max_iterations: LM iterations per row.
        tol_mm, tol_deg: a row is met when the predicted residual is below both.
        max_joint_change_deg: a solution that moved any joint farther from its start is refused
            as ``branch_change``.
        jacobian: ``"auto"``, ``"model"`` or ``"skeleton"`` (see the module docstring).
        orientation_weight: mm per rad of orientation error in the LM cost.
        chunk_size: rows solved at once (bounds memory on large batches).
        unreachable_mm, unreachable_deg: a stalled row farther than this is ``unreachable``,
            closer ``not_converged``.
        ik_seeds, seed: seeds of the geometric IK for rows without start joints.
    Returns:
        :class:`CompensationResult`.
    """
    t0 = time.perf_counter()
    cal = _calibrator(cal)
    P = np.asarray(targets.position, dtype=np.float64)
    n = len(P)
    if P.ndim != 2 or P.shape[1] != 3:
        raise DataError(f"targets: expected (N, 3) positions in mm, found shape {P.shape}")
    R = None if targets.rotation is None else np.asarray(targets.rotation, dtype=np.float64)
    if R is not None and R.shape != (n, 3, 3):
        raise DataError(f"targets: expected ({n}, 3, 3) rotations, found shape {R.shape}")
    q = None if targets.q is None else np.asarray(targets.q, dtype=np.float64)
    if q is not None and q.shape != (n, 6):
        raise DataError(f"targets: expected ({n}, 6) start joints in rad, found shape {q.shape}")
    geo = cal.geometric_
    labels = _labels(session, targets.session, n, "session")
    if session is None and len(geo.bases) > 1 and set(labels.tolist()) - set(geo.bases):
        raise ArmcalError(
            f"the model has several tracker sessions ({', '.join(geo.bases)}) and the targets name none of them: "
            "say which frame the targets are in (a session column, session=, or armcal compensate --session S)"
        )
    sess = geo.resolve_sessions(labels, n)
    tgt = geo.resolve_targets(_labels(None, targets.target, n, "target"), n)
    B = geo.base_matrices(sess, n).numpy()
    Rb = B[:, :3, :3].transpose(0, 2, 1)
    P_base = np.einsum("nij,nj->ni", Rb, P - B[:, :3, 3])
    R_base = None if R is None else Rb @ R
    return _compensate(
        cal, P_base, R_base, q, sess, tgt, max_iterations=max_iterations, tol_mm=tol_mm, tol_deg=tol_deg,
        max_joint_change_deg=max_joint_change_deg, jacobian=jacobian, chunk_size=chunk_size, orientation_weight=orientation_weight,
        unreachable_mm=unreachable_mm, unreachable_deg=unreachable_deg, ik_seeds=ik_seeds, seed=seed, t0=t0,
    )


def _nominal_robot(cal, nominal_robot):
    from armcal.model.robot import builtin_robots, load_robot

    if nominal_robot is not None:
        return load_robot(nominal_robot)
    name = cal.geometric_.robot.name
    if name in builtin_robots():
        return load_robot(name)
    if not hasattr(cal, "identification_report_"):  # fitted in this process: cal.robot is the nominal
        return load_robot(cal.robot)
    raise ArmcalError(f"the model's nominal robot {name!r} is not a built-in robot: pass the nominal robot file (nominal_robot=, armcal compensate --robot FILE)")


def intended_poses(cal, q_program, *, nominal_robot=None, target=None) -> np.ndarray:
    """(N, 4, 4) ``T_base_target`` the nominal controller intends for ``q_program`` (N, 6) rad:
    the nominal DH chain in the model's base frame with the model's identified tool of ``target``."""
    cal = _calibrator(cal)
    nominal = _nominal_robot(cal, nominal_robot)
    q = np.asarray(q_program, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != nominal.n_joints:
        raise DataError(f"joint program: expected an (N, {nominal.n_joints}) array of joint angles in rad, found shape {q.shape}")
    tgt = cal.geometric_.resolve_targets(_labels(target, next(iter(cal.geometric_.tools)), len(q), "target"), len(q))
    tools = _tool_stack(cal.geometric_, tgt)
    return forward_kinematics(torch.as_tensor(q), nominal.dh_table(), nominal.convention, tool=tools).numpy()


def compensate_program(cal, q_program, *, nominal_robot=None, target=None, session=None, **options) -> CompensationResult:
    """Joints that make the real arm reach what the nominal controller intends for a program.

    The intent of each row is :func:`intended_poses` — the nominal kinematics of the robot file in
    the model's base frame with the model's identified tool — so the correction is exactly the
    kinematic and non-geometric error the calibration identified (frames are not "corrected":
    the base and tool are the ones the model uses). The solve starts from the program's joints.

    Args:
        cal: a fitted :class:`~armcal.calibrator.Calibrator` or a model directory.
        q_program: (N, 6) program joints (rad) as the controller would run them.
        nominal_robot: the controller's robot (Robot, built-in name or file); default the
            built-in robot the model was calibrated from.
        target: the tool (one label or one per row; default the model's first target).
        session: labels written with the result (the base frame plays no part in the intent).
        **options: solver settings of :func:`compensate_poses`.
    Returns:
        :class:`CompensationResult` (``desired_base`` holds the intent).
    """
    t0 = time.perf_counter()
    cal = _calibrator(cal)
    geo = cal.geometric_
    T = intended_poses(cal, q_program, nominal_robot=nominal_robot, target=target)
    n = len(T)
    q = np.asarray(q_program, dtype=np.float64)
    if not np.all(np.isfinite(q)):
        raise DataError("joint program: found non-finite joint angles; remove or fix those rows")
    tgt = geo.resolve_targets(_labels(target, next(iter(geo.tools)), n, "target"), n)
    sess = geo.resolve_sessions(_labels(session, next(iter(geo.bases)), n, "session"), n)
    opts = {k: v for k, v in options.items() if k not in ("ik_seeds", "seed")}
    defaults = dict(max_iterations=20, tol_mm=1e-4, tol_deg=1e-5, max_joint_change_deg=20.0, jacobian="auto", orientation_weight=1000.0,
                    chunk_size=16384, unreachable_mm=1.0, unreachable_deg=1.0)
    unknown = sorted(set(opts) - set(defaults))
    if unknown:
        raise ArmcalError(f"unknown compensation option(s) {', '.join(unknown)}; valid: {', '.join(defaults)}")
    defaults.update(opts)
    return _compensate(cal, T[:, :3, 3].copy(), T[:, :3, :3].copy(), q, sess, tgt, ik_seeds=1, seed=0, t0=t0, **defaults)


def write_compensation(result: CompensationResult, path, extra=None) -> None:
    """Write the compensated joints atomically (CSV or Parquet by extension).

    Columns: the ``extra`` columns first (e.g. the input's ids), then ``q1…q6`` in **degrees**
    (empty / NaN for refused rows, so a refused row can never be played by mistake), ``status``,
    ``reason``, ``residual_mm``, ``residual_deg`` (predicted, NaN for position-only rows),
    ``session`` and ``target``.
    """
    import pandas as pd

    from armcal.data.tables import write_table

    q = np.degrees(result.q)
    q = np.where((result.status == "ok")[:, None], q, np.nan)
    cols = {f"q{i + 1}": q[:, i] for i in range(6)}
    cols.update(
        {
            "status": np.asarray(result.status, dtype=object),
            "reason": np.asarray(result.reason, dtype=object),
            "residual_mm": result.residual_mm,
            "residual_deg": result.residual_deg,
            "session": np.asarray(result.session, dtype=object),
            "target": np.asarray(result.target, dtype=object),
        }
    )
    df = pd.DataFrame(cols)
    if extra is not None and len(extra.columns):
        if len(extra) != len(df):
            raise DataError(f"extra columns have {len(extra)} rows but there are {len(df)} compensated rows")
        keep = extra[[c for c in extra.columns if c not in cols]].reset_index(drop=True)
        df = pd.concat([keep, df], axis=1)
    write_table(df, path)
