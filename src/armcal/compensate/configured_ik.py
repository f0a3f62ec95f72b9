"""The skeleton's inverse kinematics in a requested arm configuration, nearest to a home pose: the
starts of the calibrated model's solve where a target has no start joints.

:class:`ConfiguredIK` is built once per compensation call with the skeleton, its configuration
family, whether orientation counts and the settings; :meth:`ConfiguredIK.solve` takes only the
poses, tools, requested flags and home, and returns the typed :class:`IKStarts`. It keeps, per
model, the seed table of random in-limit joints (:class:`SeedTable`) and the closed-form
structure of the skeleton (:func:`analytic_arm`, the place to patch to force the numerical path).

Units: mm, rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from armcal.compensate.arm import LIMIT_TOL, dh_table, joint_limits, norm, reach_bound, wrap_into_limits
from armcal.compensate.jobs import Jobs, first_of_groups
from armcal.compensate.posture import held_jacobian, joint_scale, nearest_solutions
from armcal.compensate.settings import CompensationSettings, Status, is_count
from armcal.compensate.skeleton_ik import IKAttempts, pose_features, random_joints, skeleton_callbacks, solve_ik_pairs
from armcal.geometry.analytic_ik import N_SOLUTIONS, AnalyticArm, analytic_ik, fit_structure
from armcal.geometry.kinematics import forward_kinematics
from armcal.model.configuration import configuration_flags

__all__ = ["ConfiguredIK", "IKStarts", "SeedTable", "seed_table", "analytic_arm"]

_BATCH_SEEDS_CONFIGURED = 4096  # the same for the configured IK: its numerical jobs are the few rows next to an edge or a singularity, whose seeds all at once cost less than one round each
_IK_START_TOL_MM, _IK_START_TOL_DEG = 1e-3, 1e-3  # the geometric IK only starts the model's solve: 1 µm is plenty, and near a singularity its 100 steps may not reach 1e-6
_CONFIG_TABLE = 16384  # random joints of the configured IK's seed table: ~2,000 of each of the 8 configurations
_CLAMP_ROUNDS = 3  # clamp, re-solve: a free joint the re-solve pushes past its own limit is clamped in the next round
_POSTURE_ROUNDS = 100  # posture rounds of the skeleton's solution toward home (a seed's solution may lie a radian or more along the manifold from it)


class SeedTable:
    """The configured IK's seed table of one skeleton: _CONFIG_TABLE seeded random in-limit joints
    (rad), their configuration flags, flange-pose features and, per full configuration, the rows
    of that configuration with their k-d tree (built on first use). Constant per model, so kept
    (:func:`seed_table`)."""

    def __init__(self, robot, family, orientation: bool, seed: int):
        from scipy.spatial import cKDTree

        self._tree = cKDTree
        self.q = random_joints(robot, _CONFIG_TABLE, seed)
        self.flags = configuration_flags(self.q, robot, family) if family is not None else np.zeros((len(self.q), 3), dtype=np.int8)  # no named flags: one pool
        F = forward_kinematics(torch.as_tensor(self.q), robot.dh_table(), robot.convention, prismatic=robot.prismatic).numpy()
        self.length = max(float(reach_bound(robot.dh_table())) / 3.0, 1.0)
        self.features = pose_features(F, orientation, self.length)
        self._pools: dict = {}

    def pool(self, config: np.ndarray):
        """(rows of the table in the full configuration ``config`` (3,) — every row when none is —,
        their k-d tree)."""
        key = tuple(int(v) for v in config)
        if key not in self._pools:
            pool = np.flatnonzero(np.all(self.flags == np.asarray(config), axis=1))
            if not pool.size:
                pool = np.arange(len(self.q))
            self._pools[key] = (pool, self._tree(self.features[pool]))
        return self._pools[key]


_SEED_TABLES: dict = {}  # key → SeedTable; a few models per process at most
_SEED_TABLES_MAX = 8


def seed_table(robot, family, orientation: bool, seed: int) -> SeedTable:
    """The :class:`SeedTable` of this skeleton (DH table, convention, limits), configuration
    family, orientation mode and seed: built once, then reused."""
    dh = robot.dh_table().numpy()
    key = (dh.tobytes(), dh.shape, robot.convention, np.asarray(robot.limits(), dtype=np.float64).tobytes(), family, bool(orientation), int(seed))
    table = _SEED_TABLES.get(key)
    if table is None:
        if len(_SEED_TABLES) >= _SEED_TABLES_MAX:
            _SEED_TABLES.pop(next(iter(_SEED_TABLES)))
        table = _SEED_TABLES[key] = SeedTable(robot, family, orientation, seed)
    return table


_ANALYTIC_ARMS: dict = {}  # id(robot) → (robot, its AnalyticArm or None); a few models per process at most


def analytic_arm(robot) -> AnalyticArm | None:
    """The closed-form structure of this skeleton (:func:`armcal.geometry.analytic_ik.fit_structure`),
    fitted once per robot object (a Robot is frozen); None where none fits. Patch this function
    (``armcal.compensate.configured_ik.analytic_arm``) to send every arm down the numerical path."""
    hit = _ANALYTIC_ARMS.get(id(robot))
    if hit is not None and hit[0] is robot:
        return hit[1]
    if len(_ANALYTIC_ARMS) >= _SEED_TABLES_MAX:
        _ANALYTIC_ARMS.pop(next(iter(_ANALYTIC_ARMS)))
    arm = fit_structure(dh_table(robot).numpy(), robot.convention)
    _ANALYTIC_ARMS[id(robot)] = (robot, arm)  # the robot is held, so its id is not reused while cached
    return arm


@dataclass(frozen=True)
class IKStarts:
    """What :meth:`ConfiguredIK.solve` found for N poses.

    Attributes:
        q: (N, 6) joints (rad) in the requested configuration nearest to home; NaN where none.
        status: (N,) for rows without joints, the refusal status value (``joint_limits`` when a
            solution of the configuration exists only outside the limits, else ``unreachable``);
            ``ok`` elsewhere.
        text: (N,) the reason fragment of each refused row ("" elsewhere).
        near: (N, 6) the in-limit attempt that came nearest the pose, where it came within
            ``unreachable_mm`` (NaN elsewhere, and on rows with a solution). Next to a
            singularity the skeleton's workspace ends within micrometres of the pose, and the
            model's corrections can carry a pose the model reaches just past it: the skeleton then
            has no solution, but its nearest approach starts the model's solve.
    """

    q: np.ndarray
    status: np.ndarray
    text: np.ndarray
    near: np.ndarray

    @property
    def found(self) -> np.ndarray:
        """(N,) rows with a solution."""
        return np.isfinite(self.q[:, 0])

    def starts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(starts, has, approach)``: the solution, else the nearest approach, of the rows that
        have either (``has`` (N,)), and which of those starts are approaches."""
        found = self.found
        has = found | np.isfinite(self.near[:, 0])
        return np.where(found[:, None], self.q, self.near)[has], has, ~found[has]


class ConfiguredIK:
    """The skeleton's geometric IK in a requested configuration, nearest to a home pose.

    A skeleton that fits a closed-form structure (the spherical-wrist and UR arms) with named
    configuration flags is solved in closed form and polished on the skeleton
    (:meth:`_analytic_jobs`); the jobs that leaves open (no solution of the configuration found),
    position-only rows and every other arm take the numerical path from the seed table
    (:meth:`_numerical_jobs`); position-only rows whose solutions all lie outside the limits are
    clamped into them and solved again (:meth:`_clamped_jobs`).

    An arm with joints to spare for the task (``posture``) searches from home first, as
    position-only rows do, and its solution then moves along its self-motion manifold to the one
    nearest to home (:meth:`_nearest_to_home`). Held joints stay at home's value in every seed
    and every solve (no closed form for them).

    Args:
        robot: the model's skeleton; family: its configuration family (None: any solution).
        orientation: whether the orientation of the poses counts.
        settings: the compensation's settings (``ik_seeds``, ``seed``, ``orientation_weight``,
            ``unreachable_mm``).
        held: (n,) bool, the joints held at home's value (None: none).
        posture: the arm has joints to spare: the solution nearest to home on its manifold.
    """

    def __init__(self, robot, family, orientation: bool, settings: CompensationSettings, *, held=None, posture: bool = False):
        self.robot = robot
        self.family = family
        self.orientation = bool(orientation)
        self.settings = settings
        self.held = held
        self.posture = bool(posture)

    def solve(self, T_des, tools, requested, home, *, search: bool = True) -> IKStarts:
        """Joints of the skeleton for each desired pose in the requested configuration, nearest
        to ``home`` (each joint moved by turns of 2π into its limits, nearest to home).

        Args:
            T_des: (N, 4, 4) desired ``T_base_target`` (mm; rotations ignored without orientation).
            tools: (N, 4, 4) ``T_flange_target`` (mm); requested: (N, 3) flags (0 = free);
                home: (6,) or (N, 6) rad.
            search: False skips the numerical search after the closed form (a second chance, for
                rows whose first IK has run it already); arms without a closed form search anyway.
        """
        robot, family, orientation, s = self.robot, self.family, self.orientation, self.settings
        n = len(T_des)
        nj = robot.n_joints
        home = np.broadcast_to(np.asarray(home, dtype=np.float64), (n, nj))
        if family is None:  # no named flags: the nearest in-limit solution of the plain geometric IK
            requested = np.zeros((n, 3), dtype=np.int8)
        Tn = np.asarray(T_des, dtype=np.float64).copy()
        if not orientation:
            Tn[:, :3, :3] = np.eye(3)
        T_flange = Tn @ np.linalg.inv(tools)
        if not orientation:
            T_flange[:, :3, 3] = Tn[:, :3, 3]
        jobs = Jobs.of(requested, family, nj)
        T_t, tool_t = Tn[jobs.rows], tools[jobs.rows]
        arm = analytic_arm(robot) if orientation and family is not None and self.held is None else None
        todo = np.flatnonzero(~jobs.done(family)) if arm is None else self._analytic_jobs(arm, T_flange, T_t, tool_t, jobs, home)
        S = self._numerical_jobs(T_flange, T_t, tool_t, jobs, todo, home) if todo.size and (search or arm is None) else 0
        if not orientation:
            self._clamped_jobs(T_t, tool_t, jobs, home)
        q = np.full((n, nj), np.nan)
        got = np.flatnonzero(np.isfinite(jobs.found[:, 0]))
        got = got[first_of_groups(jobs.rows[got], norm(jobs.found[got] - home[jobs.rows[got]]))]
        q[jobs.rows[got]] = jobs.found[got]  # each row's solution nearest to home
        if self.posture and got.size:
            fin = np.flatnonzero(np.isfinite(q[:, 0]))
            q[fin] = self._nearest_to_home(Tn[fin], tools[fin], q[fin], home[fin])
        status = np.full(n, Status.OK.value, dtype=object)
        text = np.full(n, "", dtype=object)
        near = np.full((n, nj), np.nan)
        for i in np.flatnonzero(~np.isfinite(q[:, 0])):
            mine = jobs.rows == i
            j = np.flatnonzero(mine)[np.argmin(jobs.near_mm[mine])]
            if jobs.near_mm[j] <= s.unreachable_mm:
                near[i] = jobs.near[j]
            if jobs.outside[mine].any():
                status[i], text[i] = Status.JOINT_LIMITS.value, "the pose's joint solution in the requested configuration lies outside the joint limits"
            elif jobs.beyond[mine].all():
                status[i] = Status.UNREACHABLE.value
                text[i] = "the pose is out of the skeleton's reach in the requested configuration (its closed-form IK has no solution there)"
            else:
                status[i] = Status.UNREACHABLE.value
                text[i] = f"the geometric IK found no joints in the requested configuration from {S} seeds (closest {jobs.closest[mine].min():.3g} mm)"
        return IKStarts(q, status, text, near)

    # ------------------------------------------------------------------------------------------
    def _ik_pairs(self, T_t, tool_t, starts, jf, kf, orientation: bool) -> IKAttempts:
        """:func:`~armcal.compensate.skeleton_ik.solve_ik_pairs` at the tolerances of a start of the model's solve."""
        frozen = None if self.held is None else np.broadcast_to(self.held, (len(jf), self.held.size))
        return solve_ik_pairs(self.robot, T_t, tool_t, starts, jf, kf, orientation=orientation, max_iterations=100,
                              tol_mm=_IK_START_TOL_MM, tol_deg=_IK_START_TOL_DEG, orientation_weight=float(self.settings.orientation_weight), frozen=frozen)

    def _nearest_to_home(self, T, tools, q, home) -> np.ndarray:
        """(rows, n) the skeleton's solutions ``q`` moved along their self-motion manifolds to the
        ones nearest to ``home`` (rows, n) inside the limits (:func:`~armcal.compensate.posture.nearest_solutions`,
        at the tolerances of a start of the model's solve); held joints stay."""
        forward, jacobian = skeleton_callbacks(self.robot, tools)
        free = None
        if self.held is not None:
            free = np.broadcast_to(~self.held, q.shape)
            jacobian = held_jacobian(jacobian, free)
        near = nearest_solutions(forward, jacobian, q, home, T[:, :3, 3], T[:, :3, :3] if self.orientation else None,
                                 weight=float(self.settings.orientation_weight), tol_mm=_IK_START_TOL_MM, tol_rad=math.radians(_IK_START_TOL_DEG),
                                 free=free, limits=joint_limits(self.robot), scale=joint_scale(self.robot), max_rounds=_POSTURE_ROUNDS)
        return near.q

    def _job_seeds(self, T_flange, rows, configs, home) -> np.ndarray:
        """(J, S, 6) the seeds of the jobs ``(rows, configs)``: the ``ik_seeds`` table poses nearest
        to the row's desired flange pose among the table's joints *of that configuration*; for
        position-only rows the home pose first (the position solve then moves the arm least from it)."""
        robot, family, orientation, s = self.robot, self.family, self.orientation, self.settings
        n_seeds = int(s.ik_seeds) if is_count(s.ik_seeds) else None
        home_w = wrap_into_limits(home[rows], joint_limits(robot), home[rows], robot.prismatic)
        if n_seeds is None:  # the given (S, 6) seeds for every job
            given = np.asarray(s.ik_seeds, dtype=np.float64)
            starts = np.broadcast_to(given[None], (len(rows), *given.shape)).copy()
        else:
            table = seed_table(robot, family, orientation, s.seed)
            feat = pose_features(T_flange, orientation, table.length)
            starts = np.zeros((len(rows), n_seeds, robot.n_joints))
            for c in np.unique(configs, axis=0):
                sel = np.flatnonzero(np.all(configs == c, axis=1))
                pool, tree = table.pool(c)
                k = min(n_seeds, pool.size)
                _, idx = tree.query(feat[rows[sel]], k=k)
                idx = np.asarray(idx).reshape(sel.size, k)
                starts[sel] = table.q[pool[idx[:, np.arange(n_seeds) % k]]]
        if not orientation or self.posture:
            starts = np.concatenate([home_w[:, None, :], starts], axis=1)
        if self.held is not None:  # held joints start, and stay, at home's value
            starts[:, :, self.held] = home_w[:, None, self.held]
        return starts

    def _analytic_jobs(self, arm: AnalyticArm, T_flange, T_t, tool_t, jobs: Jobs, home: np.ndarray) -> np.ndarray:
        """Solve the jobs in closed form; returns the jobs left for the numerical search.

        The eight solutions of the skeleton's nearest ideal structure for every row, each moved by
        turns of 2π into the limits nearest to home, are the candidates of the jobs whose
        configuration their flags match. The candidate nearest to home of each row is polished first
        by damped least squares on the skeleton itself (no step where the skeleton is the ideal
        structure: the closed form already meets the tolerance); where it does not land inside the
        limits, or lands farther from home than another candidate starts, those are polished too. A
        polished solution counts for the configuration it lands in. A configuration with no
        closed-form solution has none.

        Rows where the ideal structure is only just out of reach (the wrist point within
        ``AnalyticArm.edge_mm`` outside its workspace: the skeleton's may be a little wider) are
        polished the same way, nearest candidate first: the candidates of configurations the
        skeleton does not reach there would crawl for many damped steps. Rows where no candidate
        lands inside the limits send their open jobs to the numerical search (next to the workspace edge and the singularities the ideal structure's
        solutions can lie far from the skeleton's), but for the configurations the closed form has
        no solution of, clear of the workspace edge and the singularities: those are out of the
        skeleton's reach (``unreachable``).
        """
        robot, family = self.robot, self.family
        lim = joint_limits(robot)
        q8, ok8, edge = analytic_ik(arm, T_flange, edge_mm=arm.edge_mm, return_edge=True)  # (n, 8, 6) rad
        n, J = len(T_flange), len(jobs.rows)
        hard = edge.any(axis=1)
        ref = np.repeat(home, N_SOLUTIONS, axis=0)
        qw = wrap_into_limits(np.nan_to_num(q8).reshape(-1, 6), lim, ref).reshape(q8.shape)
        inside = ((qw >= lim[:, 0] - LIMIT_TOL) & (qw <= lim[:, 1] + LIMIT_TOL)).all(axis=-1)
        flags = configuration_flags(qw, robot, family)  # (n, 8, 3)
        match = ok8[jobs.rows] & (flags[jobs.rows] == jobs.config[:, None, :]).all(axis=-1)  # (J, 8)
        singular = (ok8[..., None] & (flags == 0)).any(axis=(1, 2))  # a candidate on a singularity matches no configuration
        has = match.any(axis=1)
        branch = np.argmax(match, axis=1)  # the job's candidate (one branch per configuration)
        starts = qw[jobs.rows]  # (J, 8, 6)
        dist = np.where(has & inside[jobs.rows, branch], norm(starts[np.arange(J), branch] - home[jobs.rows]), np.inf)
        first = np.full(n, -1)
        cand = np.flatnonzero(np.isfinite(dist))
        cand = cand[first_of_groups(jobs.rows[cand], dist[cand])]  # the nearest candidate of each row
        first[jobs.rows[cand]] = cand
        polished = np.zeros(J, dtype=bool)
        solved = np.zeros(n, dtype=bool)
        for k in range(2):
            if k == 0:  # the nearest candidate of each row
                todo = first[first >= 0].astype(np.int64)  # one job a row, rows in order: sorted and unique already
            else:  # the other candidates of rows whose first did not land inside the limits, or landed
                # farther from home than they start (next to a singularity the polish can move far)
                best = np.full(n, np.inf)
                got = np.flatnonzero(np.isfinite(jobs.found[:, 0]))
                np.minimum.at(best, jobs.rows[got], norm(jobs.found[got] - home[jobs.rows[got]]))
                todo = np.flatnonzero(has & ~polished & (dist < best[jobs.rows]))
            if todo.size:
                jobs.take(self._ik_pairs(T_t, tool_t, starts, todo, branch[todo], True), np.arange(J), robot, family, home, landed=True)
                polished[todo] = True
            solved[jobs.rows[np.isfinite(jobs.found[:, 0])]] = True
        jobs.beyond[:] = ~has & ~(hard | singular)[jobs.rows]  # no solution of the configuration, clear of the edges: out of reach
        return np.flatnonzero(~solved[jobs.rows] & ~jobs.done(family) & ~jobs.beyond)

    def _numerical_jobs(self, T_flange, T_t, tool_t, jobs: Jobs, todo: np.ndarray, home) -> int:
        """Solve the jobs ``todo`` numerically from their seeds (:meth:`_job_seeds`): one seed at a
        time while many jobs are left, then all remaining seeds of the few left at once; a job stops
        at its first solution in its configuration (or, with named flags, one outside the limits).
        Returns the number of seeds per job."""
        family = self.family
        starts = self._job_seeds(T_flange, jobs.rows[todo], jobs.config[todo], home)
        T_s, tool_s = T_t[todo], tool_t[todo]
        S = starts.shape[1]
        left, k = np.arange(todo.size), 0  # indices into todo
        while left.size and k < S:
            ks = list(range(k, S)) if left.size * (S - k) <= _BATCH_SEEDS_CONFIGURED else [k]
            k += len(ks)
            jf, kf = np.repeat(left, len(ks)), np.tile(np.asarray(ks), left.size)
            jobs.take(self._ik_pairs(T_s, tool_s, starts, jf, kf, self.orientation), todo, self.robot, family, home)
            left = left[~jobs.done(family)[todo[left]]]
        return S

    def _clamped_jobs(self, T_t, tool_t, jobs: Jobs, home: np.ndarray) -> None:
        """Position-only rows whose solutions all lie outside the joint limits: three equations, six
        joints, so other solutions lie inside where the position needs a joint next to its limit (the
        damped least-squares search knows no limits, and its solutions land just past it). Each such
        solution is clamped into the limits and the position solved again with the clamped joints held
        there; a joint the re-solve pushes past its own limit is clamped in the next round."""
        robot, family = self.robot, self.family
        lim = joint_limits(robot)
        for _ in range(_CLAMP_ROUNDS):
            solved = np.zeros(int(jobs.rows.max()) + 1 if jobs.rows.size else 0, dtype=bool)
            solved[jobs.rows[np.isfinite(jobs.found[:, 0])]] = True
            todo = np.flatnonzero(np.isfinite(jobs.over[:, 0]) & ~solved[jobs.rows])
            if not todo.size:
                return
            over = jobs.over[todo]
            start = np.clip(over, lim[:, 0], lim[:, 1])
            jobs.over[todo] = np.nan
            a = solve_ik_pairs(robot, T_t[todo], tool_t[todo], start[:, None, :], np.arange(todo.size), np.zeros(todo.size, dtype=np.int64),
                                orientation=False, max_iterations=100, tol_mm=_IK_START_TOL_MM, tol_deg=_IK_START_TOL_DEG,
                                orientation_weight=float(self.settings.orientation_weight), frozen=start != over if self.held is None else (start != over) | self.held)
            jobs.take(a, todo, robot, family, home)
