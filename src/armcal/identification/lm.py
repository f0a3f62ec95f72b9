"""The Levenberg–Marquardt loop of the identification, with a typed record of each run.

Each iteration solves the paper's eq. 7, ``(H + λ·diag(H))·ΔΦ = −Jᵀ·r`` with ``H = JᵀJ`` on
unit-scaled Jacobian columns, over the free parameters only; λ is divided by 10 after an accepted
step and multiplied by 10 after a rejected one.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

__all__ = ["LMRun", "Status", "levenberg_marquardt"]

_LAMBDA_START = 1e-3
_LAMBDA_MIN = 1e-10
_LAMBDA_MAX = 1e12  # no step found below this damping: the estimate cannot be improved
_COST_ZERO = 1e-18  # a cost (mm²) below this is an exact fit, not a stall
SETTLED_STEPS = 10
SETTLED_REL = 1e-6
"""A run that reaches ``max_iterations`` while its last SETTLED_STEPS steps together lowered the
cost by less than SETTLED_REL of it has settled: it crawls along a direction the data barely
see (on 1,650 position-only Series C poses the joint-error harmonics: 100 steps, each lowering
the cost by ~1e-9 of it, the cost at 179.6221 mm² to seven digits for the last 40), and the
estimate is the minimum to far below any measurement's precision."""


class Status(str, enum.Enum):
    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    STALLED = "stalled"  # no step reduced the cost; the estimate is the best found
    SETTLED = "settled"  # the iteration limit, with the cost settled (SETTLED_REL): the estimate is the minimum to measurement precision


class _Problem(Protocol):
    params: list

    def jacobian(self): ...
    def apply(self, delta: np.ndarray): ...
    def cost(self, model=None) -> float: ...
    def set_state(self, model) -> None: ...


@dataclass
class LMRun:
    """What one call of :func:`levenberg_marquardt` did.

    Attributes:
        status: why it stopped.
        iterations: Jacobian evaluations.
        initial_cost: ``½‖r‖²`` at the start (mm²).
        costs: the cost after each accepted step (mm²).
    """

    status: Status
    iterations: int
    initial_cost: float
    costs: list[float] = field(default_factory=list)


def levenberg_marquardt(problem: _Problem, free: list[int], *, max_iterations: int, ftol: float, xtol: float) -> LMRun:
    """Minimise ``½‖r‖²`` of ``problem`` over the parameters ``free``; the problem is left at the
    best state found.

    Args:
        problem: a :class:`~armcal.identification.problem.Problem` (``jacobian``, ``apply``,
            ``cost``, ``set_state``).
        free: indices of the parameters to move; the others stay at their values.
        max_iterations: most Jacobian evaluations.
        ftol: stop when an accepted step lowers the cost by less than this fraction.
        xtol: stop when the largest scaled step is below this (relative to the column norms).
    """
    lam = _LAMBDA_START
    run = LMRun(Status.MAX_ITERATIONS, 0, float("nan"))
    for it in range(1, max_iterations + 1):
        run.iterations = it
        r, J = problem.jacobian()
        r, J = r.numpy(), J.numpy()[:, free]
        cost = 0.5 * float(r @ r)
        if it == 1:
            run.initial_cost = cost
        norms = np.linalg.norm(J, axis=0)
        norms[norms == 0] = 1.0
        Js = J / norms
        H = Js.T @ Js
        g = Js.T @ r
        dH = np.diag(H).copy()
        accepted = False
        while lam < _LAMBDA_MAX:
            try:
                step_s = -np.linalg.solve(H + lam * np.diag(dH), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            step = np.zeros(len(problem.params))
            step[free] = step_s / norms
            trial = problem.apply(step)
            new_cost = problem.cost(trial)
            if np.isfinite(new_cost) and new_cost < cost:
                problem.set_state(trial)
                run.costs.append(new_cost)
                lam = max(lam / 10.0, _LAMBDA_MIN)
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            run.status = Status.CONVERGED if cost <= _COST_ZERO else Status.STALLED
            break
        small_step = float(np.max(np.abs(step_s))) <= xtol * (1.0 + float(np.max(np.abs(norms))))
        if (cost - new_cost) <= ftol * max(cost, 1e-300) or small_step:
            run.status = Status.CONVERGED
            break
    c = run.costs
    if run.status is Status.MAX_ITERATIONS and len(c) > SETTLED_STEPS and c[-SETTLED_STEPS - 1] - c[-1] <= SETTLED_REL * c[-1]:
        run.status = Status.SETTLED
    return run
