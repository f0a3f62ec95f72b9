"""The refusal rules of a compensation: which solved rows are served and why the others are not.

Each rule is a :class:`Rule` (status, the rows it hits, the reason text of a row);
:func:`refusal_rules` builds them in the order they are checked, :func:`apply_rules` refuses each
row by the first rule that hits it.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np
import torch

from armcal.compensate.arm import LIMIT_TOL, configuration_sign, dh_table, joint_limits, limit_text, miss_text, near_singular
from armcal.compensate.request import Request, Solved, Verdicts
from armcal.compensate.settings import CompensationSettings, Status
from armcal.geometry.ik import jacobian_from_links_numpy
from armcal.geometry.kinematics import FEW_ROWS, forward_kinematics_numpy
from armcal.geometry.rotations import rotation_error
from armcal.model.configuration import configuration_flags, configuration_names, flags_from_frames, matches_configuration

__all__ = ["Rule", "refusal_rules", "apply_rules"]


class Rule(NamedTuple):
    """One refusal check over the solved rows: the status it gives, the rows it hits, and the
    reason text of row j (an index into the solved rows)."""

    status: Status
    hit: np.ndarray
    explain: Callable[[int], str]


def refusal_rules(request: Request, q_start: np.ndarray, sol: Solved, r: np.ndarray, s: CompensationSettings, approach: np.ndarray | None = None) -> list[Rule]:
    """The refusal rules of the solved rows ``r`` of ``request``, in the order they are checked
    (the module docstring of :mod:`armcal.compensate`), with moves and flips counted from
    ``q_start`` (N, 6) rad and the tolerances of ``s``. ``approach`` (N,) marks rows started
    from the skeleton's nearest approach to a pose it does not reach
    (:class:`~armcal.compensate.configured_ik.IKStarts`): that start lies on the edge of the
    skeleton's workspace, a singularity, where the sign of ``det J`` is float noise — no branch
    to keep — so those rows skip the flip test (the move limit and the requested configuration
    still hold)."""
    cal, tgt, requested, family = request.cal, request.target, request.requested, request.family
    robot = request.robot
    dh, conv, lim = dh_table(robot), robot.convention, joint_limits(robot)
    q, e_mm, e_deg, conv_r = sol.q[r], sol.e_mm[r], sol.e_deg[r], sol.converged[r]
    moved = np.degrees(np.abs(np.remainder(q - q_start[r] + math.pi, 2 * math.pi) - math.pi))  # turns of 2π are no move
    lin = np.zeros(q.shape[1], dtype=bool) if robot.prismatic is None else np.asarray(robot.prismatic)
    if lin.any():  # a slide's move in mm, held to the same number
        moved[:, lin] = np.abs(q - q_start[r])[:, lin]
    signs, landed = signs_and_flags(np.concatenate([q_start[r], q]), robot, dh, conv, family)  # start and solution in one pass
    flipped = signs[: r.size] != signs[r.size :]
    if approach is not None:
        flipped &= ~approach[r]
    outside = ((q < lim[:, 0] - LIMIT_TOL) | (q > lim[:, 1] + LIMIT_TOL)).any(axis=1)
    e_deg0 = np.where(np.isnan(e_deg), 0.0, e_deg)  # position-only rows: no orientation error (nan_to_num's comparisons, without its checks)
    far_off = (e_mm > s.unreachable_mm) | (e_deg0 > s.unreachable_deg)
    singular = np.zeros(r.size, dtype=bool)
    if (~conv_r).any():
        singular[~conv_r] = near_singular(q[~conv_r], dh, conv, prismatic=robot.prismatic, held=request.held)
    close = (e_mm <= 10 * s.tol_mm) & (e_deg0 <= 10 * s.tol_deg)
    singular &= ~close  # within 10× the tolerance a stall is numerical, not geometric
    jitter = np.full((r.size, 2), np.nan)
    stuck = np.flatnonzero(~conv_r & ~far_off & ~singular)
    if stuck.size:
        jitter[stuck] = model_jitter(cal, q[stuck], tgt[r[stuck]])

    def stalled(j):
        text = f"the model gets no closer than {miss_text(e_mm[j], e_deg[j])} to this pose from the start joints"
        return text + (" (the arm is at or next to a singularity there)" if singular[j] else "")

    def not_met(j):
        text = f"residual {miss_text(e_mm[j], e_deg[j])} after {sol.iterations[r[j]]} iterations (tolerance {s.tol_mm:g} mm, {s.tol_deg:g} deg)"
        jm, jd = jitter[j]
        if jm > 0.1 * s.tol_mm or (not np.isnan(e_deg[j]) and jd > 0.1 * s.tol_deg):
            text += (f"; the model's own prediction jitters by {jm:.2g} mm, {jd:.2g} deg under 1e-12 rad joint changes"
                     " (numerical noise of the model), so it cannot be met more closely: loosen the tolerance or fix the model")
        return text

    if family is None:
        landed = np.zeros((r.size, 3), dtype=np.int8)
        other = np.zeros(r.size, dtype=bool)
    else:
        landed = configuration_flags(np.nan_to_num(q), robot, family) if landed is None else landed[r.size :]
        other = ~matches_configuration(landed, requested[r])
        fin = np.isfinite(q).all(axis=1)
        sol.keep_flags(r[fin], landed[fin])

    def config_changed(j):
        want = configuration_names(requested[r[j]], family)
        return f"the solved joints are in configuration {configuration_names(landed[j], family) or '(singular)'}, not the requested {want}"

    def joint_moved(j):
        jj = int(np.argmax(moved[j]))
        unit = "mm" if lin[jj] else "deg"
        return f"joint {jj + 1} moved {moved[j, jj]:.1f} {unit} from its start (more than {s.max_joint_change_deg:g} {unit})"

    return [
        Rule(Status.UNREACHABLE, ~conv_r & (far_off | singular), stalled),
        Rule(Status.NOT_CONVERGED, ~conv_r, not_met),
        Rule(Status.BRANCH_CHANGE, moved.max(axis=1) > s.max_joint_change_deg, joint_moved),
        Rule(Status.BRANCH_CHANGE, flipped, lambda j: "the arm configuration flips between start and solution (det J changes sign: a shoulder, elbow or wrist singularity lies between them)"),
        Rule(Status.CONFIGURATION_CHANGE, other, config_changed),
        Rule(Status.JOINT_LIMITS, outside, lambda j: limit_text(q[j], lim, robot.prismatic)),
        *uncertain_rule(cal, q, tgt[r], s),
    ]


def signs_and_flags(qq: np.ndarray, robot, dh, conv: str, family) -> tuple[np.ndarray, np.ndarray | None]:
    """(:func:`configuration_sign` of the joints ``qq`` (M, 6) rad, their configuration flags or
    None): for a few finite rows from one pass of link frames (the Jacobian's and the flags'),
    else the sign alone (the flags then come from :func:`configuration_flags`)."""
    if len(qq) > FEW_ROWS or family is None or not np.isfinite(qq).all():
        return configuration_sign(qq, dh, conv, robot.prismatic), None
    T, frames = forward_kinematics_numpy(qq, dh, conv, return_links=True)
    signs = np.sign(np.linalg.det(jacobian_from_links_numpy(frames, T[:, :3, 3], conv)))
    return signs, flags_from_frames(qq, frames[:, 4, :3, 3], frames[:, 0, :3, 0], family)


def uncertain_rule(cal, q: np.ndarray, tgt: np.ndarray, s: CompensationSettings) -> list[Rule]:
    """The ``uncertain`` rule (rows whose 95 % position radius is above ``max_r95_mm``), or none
    when there is no limit; a model without an uncertainty model raises its NoUncertaintyError."""
    if s.max_r95_mm is None:
        return []
    r95 = np.full(len(q), np.nan)
    fin = np.isfinite(q).all(axis=1)
    if fin.any():
        r95[fin] = cal.pose_uncertainty(q[fin], target=tgt[fin], orientation=False)["pos_r95_mm"]
    return [Rule(Status.UNCERTAIN, r95 > s.max_r95_mm, lambda j: f"95 % position uncertainty {r95[j]:.3g} mm is above the limit of {s.max_r95_mm:g} mm (max_r95_mm)")]


def apply_rules(rules: list[Rule], r: np.ndarray, verdicts: Verdicts) -> None:
    """Refuse each solved row ``r[j]`` by the first rule that hits it."""
    hits = np.array([rule.hit for rule in rules], dtype=bool).reshape(len(rules), r.size)  # (rules, rows)
    hit = hits.any(axis=0)
    if not hit.any():  # the common case: every row passes
        return
    first = hits.argmax(axis=0)  # the first rule that hits each row
    for j in np.flatnonzero(hit):
        rule = rules[first[j]]
        verdicts.refuse(r[j], rule.status, rule.explain(j))


def model_jitter(cal, q: np.ndarray, labels: np.ndarray, step: float = 1e-12, k: int = 4) -> np.ndarray:
    """(N, 2) spread (mm, deg) of the model's prediction when every joint moves by 0…k·``step``
    rad: a smooth model moves by ~1e-9 mm there, a numerically noisy one by far more."""
    qt = torch.as_tensor(q)
    with torch.no_grad():
        T = torch.stack([cal.forward_base(qt + i * step, labels) for i in range(k + 1)])  # (k+1, N, 4, 4)
    P = T[..., :3, 3]
    dp = torch.linalg.vector_norm(P - P[0], dim=-1).amax(0)
    dr = torch.linalg.vector_norm(rotation_error(T[..., :3, :3], T[0, :, :3, :3]), dim=-1).amax(0)
    return torch.stack([dp, torch.rad2deg(dr)], dim=-1).numpy()
