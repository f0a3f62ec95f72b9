"""The configured IK's bookkeeping: one job per (row, full configuration) pair, and what the
search found for each (the in-limit solution nearest to home, solutions outside the limits, the
nearest approach where there is none).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armcal.compensate.arm import LIMIT_TOL, joint_limits, norm, wrap_into_limits
from armcal.compensate.skeleton_ik import IKAttempts
from armcal.model.configuration import configuration_flags, flags_from_frames

__all__ = ["Jobs", "first_of_groups", "full_configurations", "ALL_CONFIGURATIONS"]


@dataclass
class Jobs:
    """IK jobs of :meth:`ConfiguredIK.solve <armcal.compensate.configured_ik.ConfiguredIK.solve>`: one (row, full configuration) pair each, and what the
    search found for each so far."""

    rows: np.ndarray  # (J,) row of each job
    config: np.ndarray  # (J, 3) the job's full configuration (±1 flags)
    found: np.ndarray  # (J, 6) the in-limit solution nearest to home (rad; NaN: none yet)
    outside: np.ndarray  # (J,) the configuration's solution exists, but not inside the limits
    closest: np.ndarray  # (J,) smallest position error of any attempt (mm)
    beyond: np.ndarray  # (J,) the closed form has no solution for the row's pose at all
    near: np.ndarray  # (J, 6) the in-limit attempt that did not converge with the smallest position error (rad; NaN: none)
    near_mm: np.ndarray  # (J,) its position error (mm; inf: none)
    over: np.ndarray  # (J, 6) a solution of the job's configuration outside the limits (rad; NaN: none), for the clamped re-solve of position-only rows
    _codes: tuple | None = field(default=None, repr=False)  # (codes, sort order, sorted codes) of the jobs, for _job_of

    @classmethod
    def of(cls, requested: np.ndarray, family: str | None, n_joints: int = 6) -> "Jobs":
        """Every (row, full configuration) job of the requested flags (N, 3) (0 = free); without
        named flags (``family`` None) one job per row, of configuration ``(0, 0, 0)``."""
        req = np.asarray(requested, dtype=np.int8).reshape(-1, 3)
        if family is None:
            rows, configs = np.arange(len(req), dtype=np.int64), np.zeros((len(req), 3), dtype=np.int8)
        elif not req.any():  # nothing requested: every configuration of every row (what the mask below gives)
            n_all = len(ALL_CONFIGURATIONS)
            rows, configs = np.repeat(np.arange(len(req), dtype=np.int64), n_all), np.repeat(ALL_CONFIGURATIONS[None], len(req), axis=0).reshape(-1, 3)  # (np.tile's Python costs more)
        else:
            fits = np.all((req[:, None, :] == 0) | (req[:, None, :] == ALL_CONFIGURATIONS), axis=-1)  # (N, 8)
            rows, k = np.nonzero(fits)  # row by row, each row's in the order of full_configurations
            rows, configs = rows.astype(np.int64), ALL_CONFIGURATIONS[k]
        j = len(rows)
        return cls(rows, configs, np.full((j, n_joints), np.nan), np.zeros(j, dtype=bool), np.full(j, np.inf), np.zeros(j, dtype=bool), np.full((j, n_joints), np.nan), np.full(j, np.inf), np.full((j, n_joints), np.nan))

    def done(self, family) -> np.ndarray:
        """(J,) jobs that need no more starts: solved, or (with named flags) known to lie outside the limits."""
        return np.isfinite(self.found[:, 0]) | (self.outside if family is not None else False)

    def take(self, a: IKAttempts, jobs: np.ndarray, robot, family, home: np.ndarray, landed: bool = False) -> None:
        """Keep the attempts ``a`` of the jobs ``jobs[a.rows]``: a converged solution in the job's
        configuration, moved by turns of 2π into the limits nearest to home, where it is nearer
        to home than the one kept; mark the jobs whose solution lies only outside the limits.
        With ``landed`` (named flags only) a solution counts for the job of its row whose
        configuration it landed in, whichever job it was started for."""
        lim = joint_limits(robot)
        jf = jobs[a.rows]
        ref = home[self.rows[jf]]
        qk = wrap_into_limits(a.q, lim, ref, robot.prismatic)
        inside = ((qk >= lim[:, 0] - LIMIT_TOL) & (qk <= lim[:, 1] + LIMIT_TOL)).all(axis=1)
        np.minimum.at(self.closest, jf, a.position_mm)
        self._keep_near(jf, qk, inside, a.position_mm, a.converged)
        if family is None:
            same = np.ones(len(jf), dtype=bool)
        else:
            if a.frames is None:
                flags = configuration_flags(qk, robot, family)
            else:  # the flags are those of q (a turn of 2π changes none), from the frames of its pass
                flags = flags_from_frames(qk, a.frames[:, 4, :3, 3], a.frames[:, 0, :3, 0], family)
            if landed:
                jf, same = self._job_of(self.rows[jf], flags)
            else:
                same = (flags == self.config[jf]).all(axis=1)
        good = a.converged & same
        take = np.flatnonzero(good & inside)
        d = norm(qk[take] - ref[take])
        nearest = first_of_groups(jf[take], d)  # the nearest attempt per job
        take, d = take[nearest], d[nearest]
        kept = norm(self.found[jf[take]] - ref[take])
        better = ~np.isfinite(kept) | (d < kept)
        self.found[jf[take[better]]] = qk[take[better]]
        beyond_limits = good & ~inside
        self.outside[jf[beyond_limits]] = True
        self.over[jf[beyond_limits]] = qk[beyond_limits]

    def _keep_near(self, jf: np.ndarray, qk: np.ndarray, inside: np.ndarray, mm: np.ndarray, converged: np.ndarray) -> None:
        """Keep, per job, the in-limit attempt that did not converge nearest the pose (the start
        of the model's solve where the skeleton has no solution: see :meth:`ConfiguredIK.solve`);
        attempts that converged are solutions (or lie outside the limits), so the common call,
        where all did, costs one reduction."""
        if converged.all():
            return
        cand = np.flatnonzero(~converged & inside & (mm < self.near_mm[jf]))
        if not cand.size:
            return
        cand = cand[first_of_groups(jf[cand], mm[cand])]
        self.near[jf[cand]], self.near_mm[jf[cand]] = qk[cand], mm[cand]

    def _job_of(self, rows: np.ndarray, flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(job of each (row, flags) pair — 0 where there is none —, whether there is one)."""
        if self._codes is None:  # the jobs never change: their codes and sort order once
            codes = _job_codes(self.rows, self.config)
            order = np.argsort(codes, kind="stable")
            self._codes = (codes, order, codes[order])
        codes, order, sorted_codes = self._codes
        want = _job_codes(rows, flags)
        job = order[np.minimum(np.searchsorted(sorted_codes, want), len(codes) - 1)]
        hit = codes[job] == want
        return np.where(hit, job, 0), hit


def _job_codes(rows: np.ndarray, flags: np.ndarray) -> np.ndarray:
    """(J,) one integer per (row, configuration flags (J, 3) of −1/0/+1) pair."""
    return rows * 27 + ((flags.astype(np.int64) + 1) * _FLAG_WEIGHTS).sum(-1)


_FLAG_WEIGHTS = np.array([9, 3, 1])


def first_of_groups(groups: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Indices of the smallest value of each group (the first one on a tie), one per group present."""
    if groups.size <= 1:
        return np.arange(groups.size, dtype=np.int64)
    if (groups == groups[0]).all() and not np.isnan(values).any():  # one group (one target's jobs): argmin is the first smallest, as the stable sort's
        return np.array([np.argmin(values)], dtype=np.int64)
    order = np.lexsort((values, groups))
    g = groups[order]
    return order[np.r_[True, g[1:] != g[:-1]]]


def full_configurations(requested: np.ndarray) -> np.ndarray:
    """(K, 3) the full configurations (±1 each flag) compatible with ``requested`` (3,) (0 = free)."""
    opts = [[int(v)] if v != 0 else [1, -1] for v in requested]
    return np.array([[a, b, c] for a in opts[0] for b in opts[1] for c in opts[2]], dtype=np.int8)


ALL_CONFIGURATIONS = full_configurations(np.zeros(3, dtype=np.int8))  # (8, 3): +1 before −1 on each flag
