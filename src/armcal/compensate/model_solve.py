"""The calibrated model's own solve: its forward pass and Jacobians as the callbacks of
:func:`armcal.geometry.ik.solve_poses`, the rows solved chunk by chunk, and the model's 95 %
position radius at the solution.

Jacobian (``jacobian=``): ``"model"`` is the model's own 6×6 Jacobian, by central differences of
its prediction (:func:`armcal.geometry.ik.central_difference_jacobian`, step 1e-4 rad: all twelve
steps of a row in one :meth:`Calibrator.predict_base` call; within ~4e-9 of the largest entry of
autograd's through the skeleton and the residual networks, which costs six reverse passes over the batch:
docs/performance-notes.md); ``"skeleton"`` is the analytic geometric Jacobian of the model's DH skeleton (at
``q + δq(q)`` where the model has a joint-error model, whose own slope is left out), a
quasi-Newton approximation whose error is the networks' (and joint-error model's) own slope, some
1e-3 of the skeleton's, so each step still gains about three digits for one forward pass instead
of about thirteen; ``"auto"`` (default) uses the skeleton Jacobian and switches a row to the
model's (kept while its steps succeed, recomputed after a failed one) as soon as a step fails or
leaves more than 70 % of its error while that error is still above ten times the tolerance. The
solution is the root of the *full* model's residual whichever Jacobian is used.

Held joints (``hold_joints``) have their Jacobian columns zeroed, so they never move. An arm with
joints to spare (``request.posture``) then moves each solution that meets its pose along its
self-motion manifold to the one nearest to the row's posture reference
(:func:`armcal.compensate.posture.nearest_solutions`, on the model's own forward pass and the
primary Jacobian: the skeleton's for ``"auto"``, whose null space is the model's to ~1e-3), so the
solve does not drift along the null space from where the start put it.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from armcal.calibrator import NoUncertaintyError
from armcal.compensate.arm import dh_table, joint_limits, norm, skeleton_jacobian_array
from armcal.compensate.posture import held_jacobian, joint_scale, nearest_solutions
from armcal.compensate.request import Request, Solved
from armcal.compensate.settings import CompensationSettings
from armcal.geometry.ik import central_difference_jacobian, model_jacobian, solve_poses
from armcal.geometry.kinematics import FEW_ROWS

__all__ = ["model_functions", "solve_rows", "pos_r95"]


def model_functions(cal, labels: np.ndarray, tools_np: np.ndarray, jacobian: str):
    """``(forward, jacobian, exact)`` of :func:`armcal.geometry.ik.solve_poses` for a chunk of rows
    with target ``labels`` and tools (rows, 4, 4) mm."""
    geo = cal.geometric_
    dh, conv = dh_table(geo.robot), geo.robot.convention
    one_tool = bool(len(labels)) and (len(geo.tools) == 1 or bool((labels == next(iter(geo.tools))).all()))  # every row the model's first target: predict_base's default

    def forward(q, idx):  # solve_poses' forward passes need no autograd: predict_base, the same numbers as forward_base
        lab = labels[idx]
        if not np.isfinite(q).all():  # non-finite joints: NaN poses, as forward_base gives (the NumPy pass's SVD would raise)
            return cal.forward_base(torch.from_numpy(q), lab)
        P, R = cal.predict_base(q, None if one_tool else lab)  # None: no labels to resolve
        T = np.zeros((len(P), 4, 4))
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, P, 1.0
        return T

    def skeleton(q, idx):
        qe = geo.effective_q_numpy(q) if len(q) <= FEW_ROWS else geo.effective_q(torch.from_numpy(q)).detach().numpy()
        return skeleton_jacobian_array(qe, dh, conv, tools_np[idx], prismatic=geo.robot.prismatic)

    def model(q, idx):  # central differences of predict_base: one call for all 2n steps
        lab = labels[idx]
        if not np.isfinite(q).all():
            return model_jacobian(lambda x: cal.forward_base(x, lab), torch.from_numpy(q))[1]
        steps = None if one_tool else np.repeat(lab, 2 * q.shape[1])
        return central_difference_jacobian(lambda x: cal.predict_base(x, steps), q)

    primary, fallback = {"model": (model, None), "skeleton": (skeleton, None), "auto": (skeleton, model)}[jacobian]
    return forward, primary, fallback


def solve_rows(request: Request, starts: np.ndarray, rows_all: np.ndarray, s: CompensationSettings) -> Solved:
    """The model's solve of the rows ``rows_all`` of ``request`` from ``starts`` (N, 6) rad, with
    the settings ``s`` (the request's, or a retry's), ``chunk_size`` rows at a time; every other
    row keeps its start."""
    cal, P_des, R_des, tgt, tools = request.cal, request.P_des, request.R_des, request.target, request.tools
    out = Solved.unsolved(starts)
    chunk = int(s.chunk_size)
    for c0 in range(0, rows_all.size, chunk):
        rows = rows_all[c0 : c0 + chunk]
        forward, primary, fallback = model_functions(cal, tgt[rows], tools[rows], s.jacobian)
        free = None
        if request.held is not None:
            free = np.broadcast_to(~request.held, (rows.size, request.held.size))
            primary, fallback = held_jacobian(primary, free), held_jacobian(fallback, free)
        R_rows = None if R_des is None else R_des[rows]
        sol = solve_poses(
            forward, primary, fallback, starts[rows], P_des[rows], R_rows,
            weight=float(s.orientation_weight), tol_mm=float(s.tol_mm), tol_rad=math.radians(s.tol_deg),
            max_iterations=int(s.max_iterations), max_step=0.2,
        )
        if request.posture is not None:
            near = nearest_solutions(forward, primary, sol.q, request.posture[rows], P_des[rows], R_rows, weight=float(s.orientation_weight),
                                     tol_mm=float(s.tol_mm), tol_rad=math.radians(s.tol_deg), free=free,
                                     limits=joint_limits(request.robot), scale=joint_scale(request.robot))
            sol.q, sol.e_p, sol.e_r = near.q, near.e_p, near.e_r
        out.q[rows] = sol.q
        out.e_mm[rows] = norm(sol.e_p)
        if sol.e_r is not None:
            out.e_deg[rows] = np.degrees(norm(sol.e_r))
        out.iterations[rows] = sol.iterations
        out.converged[rows] = sol.converged
        out.exact[rows] = True if s.jacobian == "model" else sol.exact_rows
    return out


def pos_r95(cal, q: np.ndarray, tgt: np.ndarray, ok: np.ndarray) -> np.ndarray | None:
    """(N,) the model's 95 % position uncertainty radius (mm) at the compensated joints ``q`` of
    the rows ``ok`` (NaN elsewhere), where the calibrator offers one
    (``cal.pose_uncertainty(q, target=..., orientation=False)`` with a ``pos_r95_mm`` entry); None
    otherwise (the column is then left out)."""
    method = getattr(cal, "pose_uncertainty", None)
    if not callable(method):
        return None
    out = np.full(len(q), np.nan)
    try:
        u = method(q[ok], target=tgt[ok], orientation=False)  # the position radius only: half the cost
    except NoUncertaintyError:  # a model directory written before armcal stored an uncertainty model
        return None
    if ok.any():
        out[ok] = np.asarray(u["pos_r95_mm"] if not hasattr(u, "pos_r95_mm") else u.pos_r95_mm, dtype=np.float64)
    return out
