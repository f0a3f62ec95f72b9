"""Numerical inverse kinematics of a geometric (DH) model, batched: :func:`nominal_ik` (the robot
file's nominal model, or a calibrated model's skeleton) and the batched solve of (row, start)
pairs that the configured IK (:mod:`armcal.compensate.configured_ik`) runs too.

Damped least squares with the analytic geometric Jacobian, float64, mm and rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from armcal.compensate.arm import LIMIT_TOL, dh_table, joint_limits, norm, reach_bound, wrap_into_limits
from armcal.errors import ArmcalError, DataError
from armcal.geometry.ik import geometric_jacobian, jacobian_from_links_numpy, skeleton_jacobian_numpy, solve_poses
from armcal.geometry.kinematics import FEW_ROWS, chain_frames, forward_kinematics, forward_kinematics_numpy, link_constants

__all__ = ["IKResult", "nominal_ik", "IKAttempts", "solve_ik_pairs", "skeleton_callbacks", "random_joints", "pose_features"]

_BATCH_SEEDS = 1024  # rows × starts below which the remaining IK starts run as one batch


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


def random_joints(robot, n: int, seed: int) -> np.ndarray:
    """(n, 6) joints uniform in the robot's limits ∩ ±180° (rad), seeded."""
    lim = joint_limits(robot)
    lo = np.maximum(lim[:, 0], -math.pi)
    hi = np.minimum(lim[:, 1], math.pi)
    if robot.prismatic is not None:  # a slide over its whole stroke (mm)
        lin = np.asarray(robot.prismatic)
        lo, hi = np.where(lin, lim[:, 0], lo), np.where(lin, lim[:, 1], hi)
    rng = np.random.default_rng([int(seed), 7])
    return lo + (hi - lo) * rng.random((int(n), robot.n_joints))


def pose_features(T: np.ndarray, orientation: bool, length_mm: float) -> np.ndarray:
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

    q_tab = random_joints(robot, table_size, seed)
    F = forward_kinematics(torch.as_tensor(q_tab), robot.dh_table(), robot.convention, prismatic=robot.prismatic).numpy()
    length = max(float(reach_bound(robot.dh_table())) / 3.0, 1.0)
    tree = cKDTree(pose_features(F, orientation, length))
    k = min(int(k), table_size)
    _, idx = tree.query(pose_features(T_flange, orientation, length), k=k)
    idx = np.asarray(idx).reshape(len(T_flange), k)
    return q_tab[idx]


def _ik_inputs(robot, T_base_target, tool) -> tuple[torch.Tensor, torch.Tensor]:
    """The desired poses (N, 4, 4) and the tool of every row (N, 4, 4), checked (mm)."""
    T_des = torch.as_tensor(np.asarray(T_base_target, dtype=np.float64))
    if T_des.ndim != 3 or T_des.shape[1:] != (4, 4):
        raise DataError(f"IK targets: expected (N, 4, 4) poses in mm, found shape {tuple(T_des.shape)}")
    n = T_des.shape[0]
    tool_t = torch.as_tensor(np.asarray(robot.tool_matrix() if tool is None else tool, dtype=np.float64))
    if tool_t.ndim == 2:
        tool_t = tool_t.expand(n, 4, 4)
    if tool_t.shape != (n, 4, 4):
        raise DataError(f"IK tool: expected (4, 4) or ({n}, 4, 4), found shape {tuple(tool_t.shape)}")
    return T_des, tool_t


def _ik_seed_joints(robot, T_des: torch.Tensor, tool_t: torch.Tensor, q0, seeds, *, orientation: bool, table_size: int, seed: int) -> np.ndarray:
    """(N, S, 6) start joints of every row (rad): ``q0`` alone, the S nearest table poses, or
    the given (S, 6) seeds for every row."""
    n, nj = T_des.shape[0], robot.n_joints
    if q0 is not None:
        q0 = np.asarray(q0, dtype=np.float64)
        if q0.shape not in ((nj,), (n, nj)):
            raise DataError(f"IK start q0: expected ({nj},) or ({n}, {nj}) joint angles in rad, found shape {q0.shape}")
        return np.broadcast_to(q0, (n, nj))[:, None, :]
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ArmcalError(f"IK seeds: expected at least 1, found {seeds}")
        T_np = T_des.numpy()
        if not orientation:
            T_np = T_np.copy()
            T_np[:, :3, :3] = np.eye(3)
        F = T_np @ np.linalg.inv(tool_t.numpy())  # desired flange pose
        if not orientation:  # the flange sits somewhere on a sphere round the target: seed on the target point
            F[:, :3, 3] = T_np[:, :3, 3]
        return _nearest_seeds(robot, F, int(seeds), orientation=orientation, table_size=int(table_size), seed=seed)
    s = np.asarray(seeds, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != nj:
        raise DataError(f"IK seeds: expected an int or an (S, {nj}) array of joint angles in rad, found shape {s.shape}")
    return np.broadcast_to(s[None], (n, *s.shape))


@dataclass
class IKAttempts:
    """One batched solve of (row, start) pairs: flat arrays over the pairs."""

    rows: np.ndarray  # row of each pair
    start: np.ndarray  # index of the start of each pair
    q: np.ndarray  # solutions moved into the limits where possible (rad)
    converged: np.ndarray
    inside: np.ndarray  # within the joint limits
    position_mm: np.ndarray
    orientation_deg: np.ndarray
    frames: np.ndarray | None = None  # (pairs, n, 4, 4) link frames of the solve's last pass where it was at q (turns of 2π aside): their flags need no chain of their own


def same_array(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal`` of two arrays, without its Python-level conversions (several calls a target)."""
    return a.shape == b.shape and bool((a == b).all())


def solve_ik_pairs(robot, T_des, tool_t, starts, rows_f, k_f, *, orientation, max_iterations, tol_mm, tol_deg, orientation_weight, frozen=None) -> IKAttempts:
    """Solve row ``rows_f[j]`` from its start ``k_f[j]`` for every pair j, all at once;
    ``frozen`` (pairs, n) bool holds those joints of a pair where they start (their Jacobian
    columns zeroed: the damped step is the minimum-norm one of the other joints)."""
    dh, conv, lim = dh_table(robot), robot.convention, joint_limits(robot)
    lin = robot.prismatic  # None: every joint revolute
    links = link_constants(dh, conv) if len(rows_f) > FEW_ROWS else None  # the q-independent part of each link, once per solve
    tool_all = tool_t.numpy() if isinstance(tool_t, torch.Tensor) else np.asarray(tool_t, dtype=np.float64)  # (rows, 4, 4), a tensor or an array
    tools_np, T_np = tool_all[rows_f], np.asarray(T_des)[rows_f]
    start = np.ascontiguousarray(starts[rows_f, k_f])

    last = {}  # the NumPy pass's latest (q, rows, T, link frames): the Jacobian at an accepted step reuses them

    def forward(q, i):  # forward_kinematics with a tool, the link constants kept; NumPy for a few rows
        if len(i) <= FEW_ROWS:
            T, frames = forward_kinematics_numpy(q, dh, conv, tools_np[i], return_links=True, prismatic=lin)
            last.update(q=q.copy(), i=i.copy(), T=T, frames=frames)
            return T
        return chain_frames(torch.from_numpy(q), dh, links, conv, None if lin is None else list(lin))[-1] @ torch.from_numpy(tools_np[i])

    def jacobian(q, i):  # skeleton_jacobian with the link constants kept; NumPy for a few rows
        if len(i) <= FEW_ROWS:
            if last and same_array(last["i"], i) and same_array(last["q"], q):  # the pose just evaluated: one chain fewer
                return jacobian_from_links_numpy(last["frames"], last["T"][:, :3, 3], conv, lin)
            return skeleton_jacobian_numpy(q, dh, conv, tools_np[i], prismatic=lin)[1]
        frames = chain_frames(torch.from_numpy(q), dh, links, conv, None if lin is None else list(lin))
        T = frames[-1] @ torch.from_numpy(tools_np[i])
        return geometric_jacobian(torch.stack(frames, dim=-3), T[:, :3, 3], conv, lin)

    if frozen is not None:
        free = ~np.asarray(frozen, dtype=bool)
        unfrozen = jacobian

        def jacobian(q, i):
            J = unfrozen(q, i)
            return (J.numpy() if isinstance(J, torch.Tensor) else J) * free[i][:, None, :]

    sol = solve_poses(
        forward,
        jacobian,
        None,
        start,
        T_np[:, :3, 3],
        T_np[:, :3, :3] if orientation else None,
        weight=orientation_weight,
        tol_mm=tol_mm,
        tol_rad=math.radians(tol_deg),
        max_iterations=max_iterations,
        max_step=0.5,
    )
    q_sol = sol.q
    qk = wrap_into_limits(q_sol, lim, start, lin)
    inside = ((qk >= lim[:, 0] - LIMIT_TOL) & (qk <= lim[:, 1] + LIMIT_TOL)).all(axis=1)
    pk = norm(sol.e_p)
    rk = np.full(len(rows_f), np.nan) if sol.e_r is None else np.degrees(norm(sol.e_r))
    at_q = bool(last) and len(last["i"]) == len(rows_f) and same_array(last["q"], q_sol)  # the last pass was every pair, at its solution
    return IKAttempts(rows_f, k_f, qk, sol.converged, inside, pk, rk, last["frames"] if at_q else None)


def skeleton_callbacks(robot, tools: np.ndarray):
    """``(forward, jacobian)`` of the DH chain of ``robot`` with the tools (rows, 4, 4) mm, in the
    callback form of :func:`~armcal.geometry.ik.solve_poses` (NumPy, float64)."""
    dh, conv = dh_table(robot).numpy(), robot.convention
    tools = np.asarray(tools, dtype=np.float64)

    def forward(q, i):
        return forward_kinematics_numpy(q, dh, conv, tools[i])

    def jacobian(q, i):
        return skeleton_jacobian_numpy(q, dh, conv, tools[i])[1]

    return forward, jacobian


@dataclass
class _BestIK:
    """The best attempt per row so far: solved (earliest start) > converged outside the limits >
    smallest position error."""

    q: np.ndarray
    converged: np.ndarray
    inside: np.ndarray
    position_mm: np.ndarray
    orientation_deg: np.ndarray
    which: np.ndarray

    @classmethod
    def empty(cls, n: int, nj: int) -> "_BestIK":
        return cls(np.full((n, nj), np.nan), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.full(n, np.inf), np.full(n, np.nan), np.full(n, -1, dtype=np.int64))

    @property
    def solved(self) -> np.ndarray:
        return self.converged & self.inside

    def keep(self, a: IKAttempts) -> None:
        """Take each row's best attempt of ``a`` where it beats the one kept."""
        score = np.where(a.converged & a.inside, 0, np.where(a.converged, 1, 2)).astype(np.float64)
        key = np.lexsort((np.where(score == 0, a.start, 0), a.position_mm, score, a.rows))  # sorted by row, then score, ...
        first = key[np.r_[True, a.rows[key][1:] != a.rows[key][:-1]]]
        for j in first:
            i = a.rows[j]
            old = 0 if (self.converged[i] and self.inside[i]) else (1 if self.converged[i] else 2)
            if score[j] < old or (score[j] == old and a.position_mm[j] < self.position_mm[i]):
                self.q[i], self.converged[i], self.inside[i] = a.q[j], a.converged[j], a.inside[j]
                self.position_mm[i], self.orientation_deg[i], self.which[i] = a.position_mm[j], a.orientation_deg[j], a.start[j]

    def result(self) -> IKResult:
        self.which[~self.solved] = -1
        return IKResult(self.q, self.converged, self.inside, self.position_mm, self.orientation_deg, self.which)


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
    T_des, tool_t = _ik_inputs(robot, T_base_target, tool)
    starts = _ik_seed_joints(robot, T_des, tool_t, q0, seeds, orientation=orientation, table_size=table_size, seed=seed)
    n, n_starts = starts.shape[:2]
    best = _BestIK.empty(n, robot.n_joints)
    todo = np.arange(n)
    # one start at a time while many rows are left; then all remaining starts of the few left at once
    k = 0
    while todo.size and k < n_starts:
        ks = list(range(k, n_starts)) if todo.size * (n_starts - k) <= _BATCH_SEEDS else [k]
        k += len(ks)
        rows_f = np.repeat(todo, len(ks))
        k_f = np.tile(np.asarray(ks), todo.size)
        best.keep(solve_ik_pairs(robot, T_des, tool_t, starts, rows_f, k_f, orientation=orientation, max_iterations=max_iterations,
                                  tol_mm=tol_mm, tol_deg=tol_deg, orientation_weight=orientation_weight))
        todo = todo[~best.solved[todo]]
    return best.result()
