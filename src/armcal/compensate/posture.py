"""The posture of a redundant arm: among the joint vectors that reach a pose, the one nearest to a
reference posture (the start joints, or home), inside the joint limits, with held joints kept.

An arm with more joints than its task needs (seven for a pose, four or more for a position) reaches
a pose along a whole self-motion manifold; a solve that only drives the pose error to zero stops
anywhere on it. :func:`nearest_solutions` takes rows that already meet their pose and moves each
along its manifold to the point nearest to ``q_ref``, the solution of

    min ‖S (q − q_ref)‖²  subject to  pose(q) = target,  held joints fixed,  q inside its limits

(``S`` weighs a revolute joint by 1/rad and a prismatic one by 1/m, see :func:`joint_scale`).
Each round is a feasible-path step of sequential quadratic programming: the posture pull
``d = q_ref − q`` projected onto the null space of the (weighted) task Jacobian,
``z = d − J⁺ J d`` (``J⁺ = Jᵀ (J Jᵀ)⁻¹``; ``z = 0`` exactly where ``q`` is the nearest point, the
first-order condition of the problem), the step ``z`` with its largest joint change capped at
``c`` (0.05 rad at first), then up to ``_RESTORE`` minimum-norm Newton steps ``J⁺ e`` back onto
the pose (the Jacobian of the round: chord steps). A trial is kept where it meets the pose
within the tolerances again and lies nearer to ``q_ref``; ``c`` then doubles (up to 0.5 rad),
else it is divided by four. The limits are an active set: a joint at its limit that the pull
drives past it is held there for the round (its column of ``J`` zeroed, the pull projected
again), and free again once the pull turns back inside; a joint the step pushes past its limit
stops at it for the restoration. So a row never leaves the limits it started inside. A row stops when its projected pull is below
``_TOL`` rad, ``c`` below ``_MOVE_MIN`` rad or after ``max_rounds`` rounds; rows that do not meet
their pose are left as they are.

Held joints (``free`` False) have their Jacobian columns zeroed everywhere, so every step of
theirs is exactly 0.0 and they keep their start values bit for bit
(:func:`held_jacobian` for :func:`armcal.geometry.ik.solve_poses`' callbacks).

Units: mm, rad (mm for a prismatic joint); float64.
"""

from __future__ import annotations

import numpy as np

from armcal.geometry.ik import pose_residual

__all__ = ["NearestSolutions", "nearest_solutions", "held_jacobian", "joint_scale", "is_redundant"]

_TOL = 1e-8  # rad: a projected pull below this is the nearest point (rounding of the restored poses leaves ~1e-9)
_MOVE = 0.05, 0.5  # rad: the first and the largest joint change of a posture step (0.05 rad costs ~1 mm of pose error on a metre-sized arm, which the restoration removes in two or three steps)
_RESTORE = 4  # minimum-norm Newton steps back onto the pose after a posture step
_MOVE_MIN = 1e-8  # rad: a row whose step has shrunk below this is at its nearest point for this solver
_DAMP = 1e-12  # relative damping of J Jᵀ in the projections (keeps them defined at a singularity; the restoration corrects the rest)
_LIMIT_TOL = 1e-9  # rad: inside the limits within this (arm.LIMIT_TOL)


def is_redundant(n_joints: int, n_held: int, orientation: bool) -> bool:
    """Whether an arm of ``n_joints`` joints (``n_held`` of them held) has joints to spare for
    its task (6 equations with orientation, else 3) and takes the posture rule. A six-joint arm
    with none held keeps its path of before (a pose has no freedom left; position-only targets
    keep the minimum-norm steps from the start), bit for bit."""
    if n_joints == 6 and n_held == 0:
        return False
    return n_joints - n_held > (6 if orientation else 3)


def joint_scale(robot) -> np.ndarray:
    """(n,) the posture metric's weight of each joint of ``robot``: 1 for a revolute joint (rad),
    1e-3 for a prismatic one (mm: a metre of travel counts as a radian of turn)."""
    return np.array([1e-3 if j.prismatic else 1.0 for j in robot.joints], dtype=np.float64)


def held_jacobian(jacobian, free: np.ndarray):
    """``jacobian(q, idx)`` with the columns of the held joints zeroed: ``free`` (N, n) bool, the
    rows' joints that may move (indexed by ``idx``). ``jacobian`` may be None (returned as is)."""
    if jacobian is None:
        return None

    def masked(q, idx):
        J = jacobian(q, idx)
        J = J.detach().numpy() if hasattr(J, "detach") else np.asarray(J, dtype=np.float64)
        return J * free[idx][:, None, :]

    return masked


class NearestSolutions:
    """Result of :func:`nearest_solutions` (N rows, NumPy): ``q`` (N, n) the joints, ``e_p``
    (N, 3) mm and ``e_r`` (N, 3) rad or None their residuals, ``met`` (N,) the rows that meet their
    pose, ``rounds`` (N,) posture rounds tried, ``pull`` (N,) the projected pull left (rad;
    NaN for rows not moved)."""

    def __init__(self, q, e_p, e_r, met, rounds, pull):
        self.q, self.e_p, self.e_r, self.met, self.rounds, self.pull = q, e_p, e_r, met, rounds, pull


def _weighted(J: np.ndarray, e_p: np.ndarray, e_r: np.ndarray | None, weight: float) -> tuple[np.ndarray, np.ndarray]:
    """The task's rows: position only (3, n), or position and orientation × ``weight`` (6, n)."""
    if e_r is None:
        return J[:, :3], e_p
    Jw = J.copy()
    Jw[:, 3:] *= weight
    return Jw, np.concatenate([e_p, weight * e_r], axis=1)


def _pinv_apply(J: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(rows, n) ``Jᵀ (J Jᵀ + δ I)⁻¹ v`` for (rows, m, n) J and (rows, m) v (δ relative, _DAMP)."""
    m = J.shape[1]
    A = J @ np.swapaxes(J, 1, 2)
    A += (_DAMP * np.trace(A, axis1=1, axis2=2) / m + 1e-300)[:, None, None] * np.eye(m)
    return (np.swapaxes(J, 1, 2) @ np.linalg.solve(A, v[..., None]))[..., 0]


def _pull(Jw: np.ndarray, q: np.ndarray, q_ref: np.ndarray, fa: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(rows, n) the posture pull ``q_ref − q`` of the joints ``fa`` projected onto the null
    space of the task Jacobian ``Jw`` (rows, m, n) restricted to them, in the metric ``s``."""
    Js = Jw * fa[:, None, :] / s  # the task Jacobian in the scaled joints S q
    d = (q_ref - q) * fa * s
    return (d - _pinv_apply(Js, np.einsum("rmn,rn->rm", Js, d))) * fa / s


def nearest_solutions(forward, jacobian, q, q_ref, P_des, R_des, *, weight: float, tol_mm: float, tol_rad: float,
                      free=None, limits=None, scale=None, max_rounds: int = 40) -> NearestSolutions:
    """Move each row that meets its pose to the joints nearest to ``q_ref`` that meet it too (the
    module docstring).

    Args:
        forward: ``forward(q, idx) → T (rows, 4, 4)`` at joints (rows, n) of the rows ``idx``.
        jacobian: ``jacobian(q, idx) → J (rows, 6, n)`` (the layout of
            :func:`armcal.geometry.ik.geometric_jacobian`).
        q: (N, n) joints (rad; mm for a prismatic joint); q_ref: (N, n) the reference posture.
        P_des: (N, 3) mm; R_des: (N, 3, 3) or None (position only).
        weight: mm per rad of orientation error; tol_mm, tol_rad: the pose tolerances.
        free: (N, n) bool, the joints that may move (None: all).
        limits: (n, 2) joint limits, or None.
        scale: (n,) the posture metric's weights (:func:`joint_scale`; None: ones).
        max_rounds: most posture rounds per row.
    Returns:
        :class:`NearestSolutions`.
    """
    q = np.array(q, dtype=np.float64)
    n_rows, n = q.shape
    q_ref = np.asarray(q_ref, dtype=np.float64)
    free = np.ones((n_rows, n), dtype=bool) if free is None else np.array(free, dtype=bool)
    s = np.ones(n) if scale is None else np.asarray(scale, dtype=np.float64)
    rows = np.arange(n_rows)

    def residual(qq, idx):
        T = forward(qq, idx)
        T = T.detach().numpy() if hasattr(T, "detach") else np.asarray(T, dtype=np.float64)
        return pose_residual(P_des[idx], None if R_des is None else R_des[idx], T)

    def met_of(e_p, e_r):
        ok = np.sqrt(np.sum(e_p * e_p, axis=1)) <= tol_mm
        if e_r is not None:
            ok &= np.sqrt(np.sum(e_r * e_r, axis=1)) <= tol_rad
        return ok

    e_p, e_r = residual(q, rows)
    e_p, e_r = np.array(e_p), None if e_r is None else np.array(e_r)
    met = met_of(e_p, e_r)
    reach = np.full(n_rows, _MOVE[0])
    rounds = np.zeros(n_rows, dtype=np.int64)
    pull = np.full(n_rows, np.nan)
    active = rows[met & np.isfinite(q).all(axis=1)]
    for _ in range(int(max_rounds)):
        if not active.size:
            break
        qa, user = q[active], free[active]
        J = np.asarray(jacobian(qa, active), dtype=np.float64)
        Jw, _ = _weighted(J, e_p[active], None if e_r is None else e_r[active], weight)
        fa = user.copy()
        z = _pull(Jw, qa, q_ref[active], fa, s)
        if limits is not None:  # a joint at its limit that the pull drives past it is held there this round (the active set; released when the pull turns)
            for _k in range(2):
                blocked = fa & (((qa <= limits[:, 0] + _LIMIT_TOL) & (z < 0)) | ((qa >= limits[:, 1] - _LIMIT_TOL) & (z > 0)))
                if not blocked.any():
                    break
                fa &= ~blocked
                z = _pull(Jw, qa, q_ref[active], fa, s)
        J = J * fa[:, None, :]
        big = np.max(np.abs(z), axis=1)
        pull[active] = big
        rounds[active] += 1
        go = big >= _TOL
        if limits is not None:  # a row with a joint outside its limits goes on until it is inside
            go |= (((qa < limits[:, 0] - _LIMIT_TOL) | (qa > limits[:, 1] + _LIMIT_TOL)) & user).any(axis=1)
        go &= reach[active] >= _MOVE_MIN
        active, qa, fa, user, J, z, big = active[go], qa[go], fa[go], user[go], J[go], z[go], big[go]
        if not active.size:
            break
        q_t = qa + z * np.minimum(1.0, reach[active] / np.maximum(big, 1e-300))[:, None]
        f_t = fa.copy()
        if limits is not None:  # a joint the step pushes past its limit stops at it, held for the restoration
            lo, hi = limits[:, 0], limits[:, 1]
            out = ((q_t < lo - _LIMIT_TOL) | (q_t > hi + _LIMIT_TOL)) & user
            if out.any():
                q_t = np.where(out, np.clip(q_t, lo, hi), q_t)
                f_t &= ~out
        Jt = J * f_t[:, None, :]
        ep_t, er_t = residual(q_t, active)
        ok_t = met_of(ep_t, er_t)
        for _k in range(_RESTORE):
            todo = np.flatnonzero(~ok_t & np.isfinite(q_t).all(axis=1))
            if not todo.size:
                break
            Jr, ew = _weighted(Jt[todo], ep_t[todo], None if er_t is None else er_t[todo], weight)
            q_t[todo] += _pinv_apply(Jr, ew) * f_t[todo]
            ep2, er2 = residual(q_t[todo], active[todo])
            ep_t[todo] = ep2
            if er_t is not None:
                er_t[todo] = er2
            ok_t[todo] = met_of(ep2, er2)
        nearer = np.sum(((q_t - q_ref[active]) * s) ** 2, axis=1) < np.sum(((qa - q_ref[active]) * s) ** 2, axis=1)
        if limits is not None:  # inside the limits (held joints aside); a row that starts outside them takes a way in, nearer or not
            inside = lambda x: ((x >= limits[:, 0] - _LIMIT_TOL) & (x <= limits[:, 1] + _LIMIT_TOL) | ~user).all(axis=1)  # noqa: E731
            ok_t &= inside(q_t)
            nearer |= ~inside(qa)
        acc = ok_t & nearer
        take = active[acc]
        q[take], e_p[take] = q_t[acc], ep_t[acc]
        if e_r is not None:
            e_r[take] = er_t[acc]
        reach[take] = np.minimum(2.0 * reach[take], _MOVE[1])
        reach[active[~acc]] /= 4.0
    return NearestSolutions(q, e_p, e_r, met_of(e_p, e_r), rounds, pull)
