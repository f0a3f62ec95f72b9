"""The stages of a compensation, in the order :func:`armcal.compensate.api.run` calls them; each
reads the frozen :class:`~armcal.compensate.request.Request` and changes the
:class:`~armcal.compensate.request.Progress` through its methods.

1. :func:`refuse_out_of_reach` — rows beyond the arm's reach bound;
2. :func:`start_from_ik` — the skeleton's IK in the requested configuration, nearest to home, for
   rows without start joints (or its nearest approach, where it has no solution);
3. :func:`first_solve` — the model's solve from the starts, then the refusal rules;
4. :func:`retry_from_ik` — stalled rows again from the skeleton's IK nearest to their first
   start, on the model's own Jacobian;
5. :func:`retry_other_configurations` — rows without start joints still refused, in every other
   configuration their request allows;
6. :func:`continue_solves` — rows that stalled next to a singularity, from where they stopped,
   for ten times the iterations;
7. :meth:`Progress.give_back <armcal.compensate.request.Progress.give_back>` — rows started from
   an approach that the model did not serve either keep the skeleton's refusal.

Each stage is a module-level function: a test replaces one with ``monkeypatch.setattr(
"armcal.compensate.stages.NAME", ...)``, and the pipeline calls it through this module.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from armcal.compensate.arm import dh_table, joint_limits, near_singular, norm, robot_tables, wrap_into_limits
from armcal.compensate.jobs import Jobs, first_of_groups
from armcal.compensate.model_solve import solve_rows
from armcal.compensate.request import Progress, Request, Verdicts, Withheld
from armcal.compensate.rules import apply_rules, refusal_rules
from armcal.compensate.settings import Status
from armcal.model.configuration import configuration_flags

__all__ = ["refuse_out_of_reach", "start_from_ik", "first_solve", "retry_from_ik", "retry_other_configurations", "continue_solves"]

_RETRIED = (Status.NOT_CONVERGED.value, Status.UNREACHABLE.value, Status.BRANCH_CHANGE.value)
_OTHER_TRIED = (*_RETRIED, Status.JOINT_LIMITS.value)
_CONTINUE_FACTOR = 10  # a continuation's iteration budget: this many times the first solve's


def refuse_out_of_reach(request: Request, progress: Progress) -> np.ndarray:
    """(N,) rows whose desired position lies beyond the arm's reach bound
    (:func:`~armcal.compensate.arm.reach_bound`), refused as unreachable."""
    dist = norm(request.P_des)
    bound = robot_tables(request.robot)[3] + norm(request.tools[:, :3, 3])
    far = dist > bound
    for i in np.flatnonzero(far):
        progress.verdicts.refuse(i, Status.UNREACHABLE, f"target {dist[i]:.1f} mm from the robot base, beyond the arm's reach ({bound[i]:.1f} mm)")
    return far


def start_from_ik(request: Request, progress: Progress, far: np.ndarray) -> None:
    """Fill in the start joints where they are missing (or not finite), but for the rows ``far``,
    with the geometric IK of the skeleton in the requested configuration nearest to home — or,
    where the skeleton has no solution but came within ``unreachable_mm`` of the pose inside the
    limits, its nearest approach (the model's solve decides); refuse the rows it cannot start.
    Records the rows it filled in (``progress.filled``) and the skeleton's refusal of each row
    started from an approach (``progress.withheld``), given back by :meth:`Progress.give_back`
    where the model's solve does not serve it either."""
    q_start = progress.q_start
    rows = np.flatnonzero(~far & ~np.isfinite(q_start).all(axis=1))
    if not rows.size:
        return
    ik = request.ik.solve(request.T_des[rows], request.tools[rows], request.requested[rows], request.home)
    if ik.found.all():  # the common call: the skeleton solved every row
        q_start[rows] = ik.q
        progress.filled[rows] = True
        return
    starts, ok, approach = ik.starts()
    q_start[rows[ok]] = starts
    progress.filled[rows[ok]] = True
    for j in np.flatnonzero(~ok):
        progress.verdicts.refuse(rows[j], Status(ik.status[j]), str(ik.text[j]))
    j = np.flatnonzero(ok)[approach]  # the rows started from an approach
    progress.withheld = Withheld(rows[j], ik.status[j], ik.text[j])


def first_solve(request: Request, progress: Progress, rows: np.ndarray) -> None:
    """The model's solve of the rows ``rows`` from their starts (``progress.solved``), each joint
    moved by turns of 2π nearest its start, then the refusal rules."""
    progress.solved = sol = solve_rows(request, progress.q_start, rows, request.settings)
    if not rows.size:
        return
    sol.q[rows] = wrap_into_limits(sol.q[rows], joint_limits(request.robot), progress.q_start[rows], request.robot.prismatic)  # a turn of 2π is the same joint position
    apply_rules(refusal_rules(request, progress.q_start, sol, rows, request.settings, progress.approach()), rows, progress.verdicts)


def retry_from_ik(request: Request, progress: Progress, rows: np.ndarray) -> None:
    """Second chance for solved rows refused as not converged or stalled (and, for rows whose start
    came from the geometric IK, moved too far): start again from the skeleton's geometric IK in
    the requested configuration nearest to the first start, with the model's own Jacobian. Every
    rule is checked again — moves and flips from the given start joints where the row has some —
    and a row that passes is served; the others keep their first refusal. Rows with given start
    joints of a robot without configuration flags are not retried (nothing would keep them on the
    start's branch)."""
    q_start, given, family = progress.q_start, request.given, request.family
    st = progress.verdicts.status[rows]
    stuck = (st == _RETRIED[0]) | (st == _RETRIED[1])  # given start joints: a move too far from them stays refused
    r = rows[np.where(given[rows], stuck & (family is not None), stuck | (st == _RETRIED[2]))]
    if not r.size:
        return
    q_ik, has, approach = request.ik.solve(request.T_des[r], request.tools[r], request.requested[r], q_start[r], search=False).starts()
    r = r[has]
    if not r.size:
        return
    start2 = q_start.copy()
    start2[r] = q_ik
    near_start = np.zeros(len(q_start), dtype=bool)
    near_start[r[approach]] = True
    s2 = replace(request.settings, jacobian="model")
    sol2 = solve_rows(request, start2, r, s2)
    sol2.q[r] = wrap_into_limits(sol2.q[r], joint_limits(request.robot), start2[r], request.robot.prismatic)
    v2 = Verdicts(len(q_start))
    judge = np.where(given[:, None], q_start, start2)  # moves and flips counted from the given start joints where there are some
    apply_rules(refusal_rules(request, judge, sol2, r, s2, near_start & ~given), r, v2)
    won = r[v2.status[r] == Status.OK.value]
    progress.adopt(won, sol2, won, start=judge[won])


def retry_other_configurations(request: Request, progress: Progress, rows: np.ndarray) -> None:
    """Last chance for solved rows without start joints that are still refused (stalled, not
    converged, off their branch or out of the limits) where the request leaves a choice: the
    nearest-to-home configuration is where the skeleton's IK started them, but next to a
    singularity or a joint limit the model may reach the pose only in another one (the
    skeleton's configurations lie micrometres apart there, the model's corrections are not the
    same on both sides). Every other full configuration the request allows is started from the
    skeleton's IK in it (or its nearest approach), all at once, with the first solve's settings;
    every rule is checked against that configuration, and the passing solution nearest to home is
    served. The others keep their first refusal."""
    family = request.family
    if family is None:
        return
    st = progress.verdicts.status[rows]
    refused = st != Status.OK.value
    if not refused.any():  # the common call: every row served
        return
    r = rows[refused & ~request.given[rows] & np.isin(st, _OTHER_TRIED)]
    if not r.size:
        return
    jobs = Jobs.of(request.requested[r], family)
    other = ~(jobs.config == configuration_flags(progress.q_start[r], request.robot, family)[jobs.rows]).all(axis=1)
    jr, configs = jobs.rows[other], jobs.config[other]
    if not jr.size:
        return
    src = r[jr]  # the row of each candidate
    ik = request.ik.solve(request.T_des[src], request.tools[src], configs, request.home, search=False)
    start, has, approach = ik.starts()
    src, configs = src[has], configs[has]
    if not src.size:
        return
    sub = request.subset(src, requested=configs)  # one row per candidate, its configuration requested
    m = np.arange(len(src))
    sol2 = solve_rows(sub, start, m, request.settings)
    sol2.q = wrap_into_limits(sol2.q, joint_limits(request.robot), start, request.robot.prismatic)
    v2 = Verdicts(len(src))
    apply_rules(refusal_rules(sub, start, sol2, m, request.settings, approach), m, v2)
    ok = np.flatnonzero(v2.status == Status.OK.value)
    if not ok.size:
        return
    ok = ok[first_of_groups(src[ok], norm(sol2.q[ok] - request.home))]  # each row's passing solution nearest to home
    progress.adopt(src[ok], sol2, ok, start=start[ok])


def continue_solves(request: Request, progress: Progress, rows: np.ndarray) -> None:
    """Last chance for rows still refused as stalled or not converged within ``unreachable_mm`` /
    ``unreachable_deg`` of their pose, where they stopped next to a singularity (the skeleton's
    Jacobian σ_min / σ_max below 2e-3; elsewhere ``max_iterations`` is the budget): there the
    damped steps crawl (a pose 1 mm from the shoulder's axis needs q1 to turn by ~0.1 rad per
    0.1 mm across it), and the first solve's iterations run out while it still gains. The solve
    goes on from where it stopped, on the model's own Jacobian, for ``_CONTINUE_FACTOR`` × the
    iterations; every rule is checked again from the row's start joints (moves, ``det J`` flips,
    the configuration), and a row that passes is served. A row the model now reaches but another
    rule refuses (a joint moved past ``max_joint_change_deg``: the pose lies across the
    singularity from the start) is refused for that rule, with the continued solve's joints and
    residual. The others keep their first refusal."""
    s, sol, q_start = request.settings, progress.solved, progress.q_start
    st = progress.verdicts.status[rows]
    stuck = (st == Status.NOT_CONVERGED.value) | (st == Status.UNREACHABLE.value)
    if not stuck.any():  # the common call: nothing stalled
        return
    r = rows[stuck]
    e_deg = np.where(np.isnan(sol.e_deg[r]), 0.0, sol.e_deg[r])
    r = r[np.isfinite(sol.q[r]).all(axis=1) & (sol.e_mm[r] <= s.unreachable_mm) & (e_deg <= s.unreachable_deg)]
    if not r.size:
        return
    robot = request.robot
    r = r[near_singular(sol.q[r], dh_table(robot), robot.convention, prismatic=robot.prismatic, held=request.held)]  # elsewhere the iterations the settings give are the budget
    if not r.size:
        return
    start2 = q_start.copy()
    start2[r] = sol.q[r]
    s2 = replace(s, jacobian="model", max_iterations=_CONTINUE_FACTOR * int(s.max_iterations))
    sol2 = solve_rows(request, start2, r, s2)
    sol2.q[r] = wrap_into_limits(sol2.q[r], joint_limits(robot), q_start[r], robot.prismatic)
    sol2.iterations[r] += sol.iterations[r]
    v2 = Verdicts(len(q_start))
    apply_rules(refusal_rules(request, q_start, sol2, r, s2, progress.approach()), r, v2)
    won = r[v2.status[r] == Status.OK.value]
    progress.adopt(won, sol2, won)
    told = r[sol2.converged[r] & (v2.status[r] != Status.OK.value)]  # the model reaches the pose, but another rule refuses it:
    progress.adopt(told, sol2, told, verdicts=v2)  # that rule's refusal says more than the stall's
