"""The ISO 9283 cube test as a program for a real arm: the cube, its five poses in one arm
configuration, and the joint commands and base-frame poses of every cycle.

**The test (ISO 9283:1998 §6.2, §7.2.1).** A cube in the working space, edges parallel to the
robot base frame; the measuring plane is its diagonal plane through the vertical edges at
``(−h, −h)`` and ``(+h, +h)`` (h = edge / 2, relative to the centre), a rectangle whose diagonal
is ``edge·√3``. P1 is the cube's centre, P2–P5 lie on the plane's diagonals at 10 % of the
diagonal from its corners (:func:`cube_poses`). The target has one orientation at every pose;
each cycle visits P1 → P2 → P3 → P4 → P5 in that order (one approach direction), 30 cycles.

**One configuration throughout.** Every pose is reached in the same arm configuration: the same
closed-form inverse-kinematics branch (:func:`armcal.geometry.analytic_ik.analytic_ik`:
shoulder × elbow × wrist) at every pose, so the same configuration flags
(:mod:`armcal.model.configuration`) where the arm has a family, and the same sign of ``det J``;
each joint takes the turn (±2π) inside its limits nearest P1's joints (P1's nearest the robot's
home), so no joint spins between poses. The joint-space path of every move of a cycle
(P1→P2…P5→P1, sampled at ``path_steps`` points) keeps those flags and that sign, stays inside
the limits with the margin, and away from singularities.

**Away from singularities** means ``σ_min / σ_max ≥ min_singular_ratio`` of the flange's 6×6
geometric Jacobian with its orientation rows × 1000 mm/rad (the measure
:func:`armcal.compensate.arm.near_singular` uses, there with 0.002 as "at a singularity"; 0.05
by default here keeps the wrist ≳ 10° from flat on these arms and the elbow from stretched).

**The search (the largest cube).** Centres on a grid: four directions round axis 1 (0°, 90°,
180°, 270° about the base z), horizontal distances 0.15 … 0.85 of the reach bound
(:func:`armcal.compensate.reach_bound`, tool included) in 12 steps, heights ``d1 ± 0.7`` of it in
12 steps (``d1``: the shoulder height of the DH table). For every centre and every one of the
eight branches, the largest edge whose five poses pass the pose rules (the branch exists at all
five, inside the limits less ``margin_deg``, ``σ`` ratio, the same flags) is found by bisection
(14 halvings from the edge that the reach bound allows; feasibility taken as monotone in the
edge, which the final check does not rely on). The best centre is refined on a grid of half the
step round it. Candidates are then taken largest edge first — the centre rounded to 1 mm, the
edge down to 1 mm — until one passes every rule, the paths included. A given ``edge_mm`` and
``centre_mm`` are checked as they are. The result is the largest cube on that grid (a finer grid
finds a few per cent more at most), not a proof of the global maximum.

Units: mm, rad inside; the program table in deg and mm, quaternions **w, x, y, z**.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np
import pandas as pd
import torch

from armcal.compensate.arm import LIMIT_TOL, reach_bound, wrap_into_limits
from armcal.compensate.configured_ik import analytic_arm
from armcal.errors import ArmcalError, DataError
from armcal.geometry.analytic_ik import analytic_ik
from armcal.geometry.ik import skeleton_jacobian_numpy
from armcal.geometry.kinematics import forward_kinematics_numpy
from armcal.geometry.rotations import matrix_to_quat, rpy_to_matrix
from armcal.model.configuration import configuration_family, configuration_flags, configuration_names, matches_configuration, parse_configuration

__all__ = ["PLANE_CORNER_FRACTION", "PROGRAM_COLUMNS", "CubeSettings", "CubeProgram", "cube_poses", "cube_program", "program_table", "check_program"]

PLANE_CORNER_FRACTION = 0.1  # P2–P5 lie 10 % of the plane's diagonal from its corners (§6.2)
JOINT_COLUMNS = ("q1", "q2", "q3", "q4", "q5", "q6")
PROGRAM_COLUMNS = ("command", "pose", "cycle", *JOINT_COLUMNS, "x_cmd", "y_cmd", "z_cmd", "qw_cmd", "qx_cmd", "qy_cmd", "qz_cmd")
_DIRECTIONS = 4  # directions round axis 1 the search tries
_STEPS = 8  # horizontal distances and heights per direction
_RADII = (0.25, 0.85)  # horizontal distance of the centre from axis 1 / reach bound
_HEIGHTS = 0.6  # centre height d1 ± this × reach bound
_HALVINGS = 11  # bisection steps of the edge: 2^-11 of the largest edge tried, ~1 mm
_CANDIDATES = 32  # most centres checked with their paths before giving up
CLEARANCE_OF_REACH = 0.2  # default clearance of the cube from axis 1 / reach bound: 250 mm for the TX2-90L


def cube_poses(centre_mm, edge_mm: float) -> tuple[list[str], np.ndarray]:
    """The five test positions of ISO 9283 §6.2 in a cube (mm).

    The measuring plane is the cube's diagonal plane through its vertical edges at
    ``(−h, −h)`` and ``(+h, +h)`` (h = edge / 2, relative to the centre): a rectangle of
    edge × edge·√2 whose diagonal is edge·√3. P1 is the centre; P2–P5 lie on the plane's
    diagonals at 10 % of that diagonal from the corners (``centre + 0.8 · (corner − centre)``),
    going round the plane: P2 near ``(−h, −h, +h)``, P3 ``(+h, +h, +h)``, P4 ``(+h, +h, −h)``,
    P5 ``(−h, −h, −h)``.

    Args:
        centre_mm: (..., 3) cube centres; edge_mm: edges (...) broadcast against them.
    Returns:
        ``(names, P)``: ``["P1", …, "P5"]`` and (..., 5, 3) positions (mm).
    """
    c = np.asarray(centre_mm, dtype=np.float64)
    h = 0.5 * np.asarray(edge_mm, dtype=np.float64)[..., None, None]
    corners = np.array([[-1.0, -1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, -1.0], [-1.0, -1.0, -1.0]])
    k = 1.0 - 2.0 * PLANE_CORNER_FRACTION  # corner→centre is half the diagonal
    rest = c[..., None, :] + k * h * corners  # (..., 4, 3)
    P = np.concatenate([np.broadcast_to(c[..., None, :], rest.shape[:-2] + (1, 3)), rest], axis=-2)
    return [f"P{i}" for i in range(1, 6)], P


@dataclass(frozen=True)
class CubeSettings:
    """How the cube test is chosen; validated on construction, :meth:`from_dict` rejects unknown keys.

    Attributes:
        cycles: cycles of P1…P5 (30 in the standard).
        edge_mm, centre_mm: the cube's edge (mm) and centre (x, y, z mm, robot base frame);
            None: searched (module docstring). Both or neither.
        rpy_deg: the target's fixed-axis roll, pitch, yaw (deg) at every pose; None:
            ``Rx(180°)·R_tool`` (the flange's z axis pointing down, −z of the base).
        configuration: configuration flags the cube must be reached in (e.g. ``"righty"`` or
            ``"elbow_up,wrist_down"``; any subset), None: any.
        margin_deg: every joint stays this far inside its limits (deg).
        min_singular_ratio: ``σ_min / σ_max`` of the scaled Jacobian at every pose and on every path.
        path_steps: samples of each move's joint path checked.
        min_z_mm: no cube corner below this height (mm, base frame: a table or floor); None: no floor.
        clearance_mm: the cube keeps this horizontal distance from axis 1 (the robot's own base
            column and the shoulder singularity round it); None: 0.2 × the reach bound.
    """

    cycles: int = 30
    edge_mm: float | None = None
    centre_mm: tuple[float, float, float] | None = None
    rpy_deg: tuple[float, float, float] | None = None
    configuration: str | None = None
    margin_deg: float = 5.0  # room for the controller's own path and a compensated command's change
    min_singular_ratio: float = 0.05  # 25× compensate's 0.002 "at a singularity"
    path_steps: int = 8
    min_z_mm: float | None = None
    clearance_mm: float | None = None

    def __post_init__(self):
        if isinstance(self.cycles, bool) or not isinstance(self.cycles, (int, np.integer)) or self.cycles < 2:
            raise ArmcalError(f"cycles must be an integer of at least 2 (30 in ISO 9283), found {self.cycles!r}")
        if (self.edge_mm is None) != (self.centre_mm is None):
            raise ArmcalError("give the cube's edge and centre together (or neither: the largest cube is searched)")
        if self.edge_mm is not None and not (_finite(self.edge_mm) and self.edge_mm > 0):
            raise ArmcalError(f"edge_mm must be a positive number of mm, found {self.edge_mm!r}")
        for name in ("centre_mm", "rpy_deg"):
            v = getattr(self, name)
            if v is not None and (len(v) != 3 or not all(_finite(x) for x in v)):
                raise ArmcalError(f"{name} must be three numbers, found {v!r}")
        if not (_finite(self.margin_deg) and 0 <= self.margin_deg < 90):
            raise ArmcalError(f"margin_deg must be an angle in [0, 90) deg, found {self.margin_deg!r}")
        if not (_finite(self.min_singular_ratio) and 0 <= self.min_singular_ratio < 1):
            raise ArmcalError(f"min_singular_ratio must be in [0, 1), found {self.min_singular_ratio!r}")
        if isinstance(self.path_steps, bool) or not isinstance(self.path_steps, int) or self.path_steps < 2:
            raise ArmcalError(f"path_steps must be an integer of at least 2, found {self.path_steps!r}")
        if self.min_z_mm is not None and not _finite(self.min_z_mm):
            raise ArmcalError(f"min_z_mm must be a number of mm, found {self.min_z_mm!r}")
        if self.clearance_mm is not None and not (_finite(self.clearance_mm) and self.clearance_mm >= 0):
            raise ArmcalError(f"clearance_mm must be a number of mm >= 0, found {self.clearance_mm!r}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "CubeSettings":
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise ArmcalError(f"unknown cube-test setting(s) {', '.join(map(str, bad))}; valid: {', '.join(sorted(names))}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


def _finite(v) -> bool:
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True, eq=False)
class CubeProgram:
    """The cube test chosen for one arm and tool.

    Attributes:
        robot: the nominal robot's name; family: its configuration family or None.
        names: ``["P1", …, "P5"]``; P: (5, 3) commanded target positions (mm, robot base frame);
        R: (3, 3) the commanded target orientation at every pose; q: (5, 6) joint commands (rad)
        of the nominal kinematics; tool: (4, 4) ``T_flange_target`` (mm) they reach.
        centre_mm: (3,); edge_mm: the cube.
        branch: the closed-form IK branch (0–7); flags: (3,) its configuration flags; configuration:
            their names ("" without a family).
        singular_ratio: the smallest σ ratio on the poses and paths; limit_margin_deg: the
            smallest distance of a joint from its limits there (deg).
        searched: the number of (centre, branch) pairs the search weighed (0 for a given cube).
        settings: the :class:`CubeSettings`.
    """

    robot: str
    family: str | None
    names: list
    P: np.ndarray
    R: np.ndarray
    q: np.ndarray
    tool: np.ndarray
    centre_mm: np.ndarray
    edge_mm: float
    branch: int
    flags: np.ndarray
    configuration: str
    singular_ratio: float
    limit_margin_deg: float
    searched: int
    settings: CubeSettings

    def summary(self) -> dict:
        """JSON-safe description (mm, deg)."""
        return {
            "robot": self.robot, "edge_mm": self.edge_mm, "centre_mm": self.centre_mm.tolist(), "configuration": self.configuration, "branch": self.branch,
            "poses": {n: {"xyz_mm": p.tolist(), "joints_deg": np.degrees(q).tolist()} for n, p, q in zip(self.names, self.P, self.q)},
            "quaternion_wxyz": matrix_to_quat(torch.as_tensor(self.R)).numpy().tolist(), "singular_ratio": self.singular_ratio,
            "limit_margin_deg": self.limit_margin_deg, "cycles": self.settings.cycles, "searched": self.searched,
        }


# ----------------------------------------------------------------------------------------------
# The rules of one pose set


class _Arm:
    """What the rules ask of the arm: closed form, limits, home, family, requested flags, tool."""

    def __init__(self, robot, tool: np.ndarray, settings: CubeSettings):
        self.robot, self.settings = robot, settings
        self.closed = analytic_arm(robot)
        if self.closed is None:
            raise ArmcalError(f"robot {robot.name!r}: the cube search needs a closed-form arm (a spherical wrist or the UR layout) to "
                              "hold one configuration; give the cube (edge and centre) and its joints from your controller instead")
        self.dh = robot.dh_table().numpy()
        self.lim = robot.limits()
        m = math.radians(settings.margin_deg)
        self.inner = np.stack([self.lim[:, 0] + m, self.lim[:, 1] - m], axis=1)
        self.home = robot.home_joints()
        self.family = configuration_family(robot)
        self.requested = parse_configuration(settings.configuration, self.family)
        self.tool = np.asarray(tool, dtype=np.float64)
        self.tool_inv = np.linalg.inv(self.tool)
        self.reach = float(reach_bound(self.dh, self.tool))
        self.clearance = CLEARANCE_OF_REACH * self.reach if settings.clearance_mm is None else float(settings.clearance_mm)
        if settings.rpy_deg is None:
            self.R = np.diag([1.0, -1.0, -1.0]) @ self.tool[:3, :3]  # Rx(180°): the flange points down
        else:
            self.R = rpy_to_matrix(torch.as_tensor(np.radians(settings.rpy_deg), dtype=torch.float64)).numpy()

    def ratio(self, q: np.ndarray) -> np.ndarray:
        """(...,) σ_min / σ_max of the flange Jacobian (orientation rows × 1000 mm/rad) at q (..., 6)."""
        shape = q.shape[:-1]
        flat = q.reshape(-1, q.shape[-1])
        J = skeleton_jacobian_numpy(flat, self.dh, self.robot.convention)[1]  # NumPy: 20× torch's pass on 10⁴ rows here
        J[:, 3:] *= 1000.0
        s = np.linalg.svd(J, compute_uv=False)
        return (s[:, -1] / s[:, 0]).reshape(shape)

    def joints(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(q (..., 5, 8, 6), ok (..., 5, 8))``: every branch's joints of the five positions P
        (..., 5, 3) at the commanded orientation, P1's turns nearest home, the others' nearest
        P1's; ok: the branch exists at all five, inside the limits less the margin, with the same
        flags, σ ratio kept, no corner under the floor."""
        T = np.broadcast_to(np.eye(4), P.shape[:-1] + (4, 4)).copy()
        T[..., :3, :3], T[..., :3, 3] = self.R, P
        q, ok = analytic_ik(self.closed, T @ self.tool_inv)  # (..., 5, 8, 6)
        q = np.where(ok[..., None], q, 0.0)
        q1 = wrap_into_limits(q[..., :1, :, :], self.lim, self.home * (1.0 - 1e-9))  # a tie of two turns: the smaller angle
        q = np.concatenate([q1, wrap_into_limits(q[..., 1:, :, :], self.lim, q1)], axis=-3)
        ok = ok & ((q >= self.inner[:, 0] - LIMIT_TOL) & (q <= self.inner[:, 1] + LIMIT_TOL)).all(-1)
        if ok.any():  # the Jacobians of the rows still in the running only: most of the search's cost
            ratio = np.zeros(ok.shape)
            ratio[ok] = self.ratio(q[ok])
            ok = ok & (ratio >= self.settings.min_singular_ratio)
        if self.family is not None:
            f = configuration_flags(q, self.robot, self.family)  # (..., 5, 8, 3)
            ok = ok & (f == f[..., :1, :, :]).all(-1) & (f != 0).all(-1) & matches_configuration(f, self.requested)
        return q, ok.all(axis=-2)

    def path(self, q: np.ndarray, branch_flags) -> tuple[bool, float, float]:
        """``(ok, smallest σ ratio, smallest limit margin deg)`` of the joint-space moves of one
        cycle through q (5, 6), back to P1: flags, det J sign, limits and σ ratio all along."""
        a = q[[0, 1, 2, 3, 4]]
        b = q[[1, 2, 3, 4, 0]]
        t = np.linspace(0.0, 1.0, self.settings.path_steps)[:, None, None]
        path = (a[None] + t * (b - a)[None]).reshape(-1, q.shape[1])
        ratio = self.ratio(path)
        J = skeleton_jacobian_numpy(path, self.dh, self.robot.convention)[1]
        sign = np.sign(np.linalg.det(J))
        margin = np.minimum(path - self.lim[:, 0], self.lim[:, 1] - path).min()
        ok = bool((ratio >= self.settings.min_singular_ratio).all() and (sign == sign[0]).all() and margin >= math.radians(self.settings.margin_deg) - LIMIT_TOL)
        if self.family is not None:
            ok = ok and bool((configuration_flags(path, self.robot, self.family) == branch_flags).all())
        return ok, float(ratio.min()), math.degrees(float(margin))


# ----------------------------------------------------------------------------------------------
# The search


def _centres(arm: _Arm, around: np.ndarray | None = None, step: tuple[float, float] | None = None) -> np.ndarray:
    """(C, 3) candidate centres: the grid of the module docstring, or one of half ``step`` round ``around``."""
    d1 = float(arm.dh[0, 2])
    if around is None:
        rho = np.linspace(*_RADII, _STEPS) * arm.reach
        z = d1 + np.linspace(-_HEIGHTS, _HEIGHTS, _STEPS) * arm.reach
        phi = 2.0 * math.pi * np.arange(_DIRECTIONS) / _DIRECTIONS
        P, R, Z = np.meshgrid(phi, rho, z, indexing="ij")
        return np.stack([R * np.cos(P), R * np.sin(P), Z], axis=-1).reshape(-1, 3)
    rho0, z0 = math.hypot(around[0], around[1]), around[2]
    phi0 = math.atan2(around[1], around[0])
    r = rho0 + np.linspace(-0.5, 0.5, 5) * step[0]
    z = z0 + np.linspace(-0.5, 0.5, 5) * step[1]
    R, Z = np.meshgrid(r, z, indexing="ij")
    return np.stack([R * math.cos(phi0), R * math.sin(phi0), Z], axis=-1).reshape(-1, 3)


def _edge_bound(arm: _Arm, centres: np.ndarray) -> np.ndarray:
    """(C,) the largest edge (mm) each centre allows before any IK: the far corner within the
    reach bound, the square's clearance from axis 1, no corner under the floor."""
    hi = 2.0 * (arm.reach - np.linalg.norm(centres, axis=1)) / math.sqrt(3.0)
    # the horizontal square [c ± h]² keeps the clearance from the axis: its nearest point to the axis
    # is (max(|cx| − h, 0), max(|cy| − h, 0)); for the grid's centres on an axis, h ≤ ρ − clearance
    hi = np.minimum(hi, 2.0 * (np.abs(centres[:, :2]).max(axis=1) - arm.clearance))
    if arm.settings.min_z_mm is not None:
        hi = np.minimum(hi, 2.0 * (centres[:, 2] - arm.settings.min_z_mm))
    return np.maximum(hi, 0.0)


def _clear(arm: _Arm, centre: np.ndarray, edge: float) -> bool:
    """The cube keeps the clearance from axis 1 and stays above the floor."""
    h = 0.5 * edge
    near = np.maximum(np.abs(centre[:2]) - h, 0.0)
    floor = arm.settings.min_z_mm is None or centre[2] - h >= arm.settings.min_z_mm - 1e-9
    return bool(np.hypot(*near) >= arm.clearance - 1e-9 and floor)


def _largest_edges(arm: _Arm, centres: np.ndarray) -> np.ndarray:
    """(C,) the largest edge (mm) of each centre whose poses pass the pose rules in some branch
    (0 where none), by bisection below :func:`_edge_bound`."""
    lo, hi = np.zeros(len(centres)), _edge_bound(arm, centres)
    for _ in range(_HALVINGS):
        mid = 0.5 * (lo + hi)
        _, P = cube_poses(centres, mid)  # (C, 5, 3)
        good = arm.joints(P)[1].any(axis=-1)
        lo, hi = np.where(good, mid, lo), np.where(good, hi, mid)
    _, P = cube_poses(centres, lo)
    return np.where(arm.joints(P)[1].any(axis=-1), lo, 0.0)


def _check(arm: _Arm, centre: np.ndarray, edge: float, branches) -> tuple | None:
    """The first branch of ``branches`` whose cube (centre, edge) passes every rule, paths
    included: ``(branch, q (5, 6), P (5, 3), ratio, margin)``; None if none does."""
    names, P = cube_poses(centre, edge)
    if not _clear(arm, centre, edge):
        return None
    q, ok = arm.joints(P)
    for b in branches:
        if not ok[b]:
            continue
        flags = configuration_flags(q[0, b], arm.robot, arm.family) if arm.family is not None else None
        good, ratio, margin = arm.path(q[:, b], flags)
        if good:
            return b, q[:, b], P, ratio, margin
    return None


def _home_first(arm: _Arm) -> list[int]:
    """The eight branches, the one of the robot's home joints first where home has one (a
    controller's programs usually run there), then in the closed form's order."""
    order = list(range(8))
    if arm.family is None:
        return order
    T = np.asarray(forward_kinematics_numpy(arm.home[None], arm.dh, arm.robot.convention))[0]
    q, ok = analytic_ik(arm.closed, T[None])
    if not ok[0].any():
        return order
    home_flags = configuration_flags(arm.home, arm.robot, arm.family)
    same = [b for b in order if ok[0, b] and (configuration_flags(q[0, b], arm.robot, arm.family) == home_flags).all()]
    return same + [b for b in order if b not in same]


def cube_program(robot, *, tool=None, settings: CubeSettings | dict | None = None) -> CubeProgram:
    """The ISO 9283 cube test of ``robot`` (module docstring): the largest cube its nominal
    kinematics reach in one configuration, or the given one checked.

    Args:
        robot: the nominal :class:`~armcal.model.robot.Robot` (a controller's kinematics).
        tool: (4, 4) ``T_flange_target`` (mm) of the measured target; default the robot file's tool.
        settings: :class:`CubeSettings` or a dict of them.
    Returns:
        :class:`CubeProgram`.
    Raises:
        ArmcalError: no cube passes the rules (the message names the rules to relax), or a
        given cube fails one.
    """
    s = settings if isinstance(settings, CubeSettings) else CubeSettings.from_dict(settings)
    arm = _Arm(robot, robot.tool_matrix() if tool is None else tool, s)
    found, searched = None, 0
    if s.edge_mm is not None:
        found = _check(arm, np.asarray(s.centre_mm, dtype=np.float64), float(s.edge_mm), range(8))
        if found is None:
            raise ArmcalError(f"the cube of edge {s.edge_mm:g} mm at {list(s.centre_mm)} mm is not reached in one configuration within the joint limits "
                              f"(less {s.margin_deg:g} deg) and away from singularities (σ ratio ≥ {s.min_singular_ratio:g}): choose a smaller cube or another centre, "
                              "or leave both out to search for the largest")
        centre, edge = np.asarray(s.centre_mm, dtype=np.float64), float(s.edge_mm)
    else:
        centres = _centres(arm)
        edges = _largest_edges(arm, centres)
        searched = edges.size
        best = int(np.argmax(edges))
        step = ((_RADII[1] - _RADII[0]) / (_STEPS - 1) * arm.reach, 2.0 * _HEIGHTS / (_STEPS - 1) * arm.reach)
        if edges[best] > 0:
            fine = _centres(arm, centres[best], step)
            fine_edges = _largest_edges(arm, fine)
            searched += fine_edges.size
            centres, edges = np.concatenate([fine, centres]), np.concatenate([fine_edges, edges])
        for c in np.argsort(-edges, kind="stable")[:_CANDIDATES]:
            if edges[c] <= 0:
                break
            centre, edge = np.round(centres[c]), float(math.floor(edges[c]))
            found = _check(arm, centre, edge, _home_first(arm))
            if found is not None:
                break
        if found is None:
            raise ArmcalError(f"robot {robot.name!r}: no cube is reached in one configuration"
                              + (f" ({s.configuration})" if s.configuration else "")
                              + f" within the joint limits less {s.margin_deg:g} deg, away from singularities (σ ratio ≥ {s.min_singular_ratio:g})"
                              + ("" if s.min_z_mm is None else f" and above z = {s.min_z_mm:g} mm")
                              + " at the commanded orientation: relax those, or give another orientation")
    b, q, P, ratio, margin = found
    flags = configuration_flags(q[0], robot, arm.family) if arm.family is not None else np.zeros(3, dtype=np.int8)
    return CubeProgram(
        robot=robot.name, family=arm.family, names=[f"P{i}" for i in range(1, 6)], P=P, R=arm.R, q=q, tool=arm.tool, centre_mm=np.asarray(centre, dtype=np.float64),
        edge_mm=float(edge), branch=int(b), flags=np.asarray(flags), configuration=str(configuration_names(flags, arm.family)) if arm.family else "",
        singular_ratio=ratio, limit_margin_deg=margin, searched=int(searched), settings=s,
    )


# ----------------------------------------------------------------------------------------------
# The program table


def program_table(program: CubeProgram, compensated_q: np.ndarray | None = None) -> pd.DataFrame:
    """The program's rows: every cycle visiting P1…P5, ``command`` ``nominal`` (the nominal
    joints) and, with ``compensated_q`` (5, 6) rad, the same cycles again as ``compensated``.

    Columns (:data:`PROGRAM_COLUMNS`): ``command, pose, cycle`` (1…cycles), ``q1…q6`` (deg), the
    commanded target pose in the robot base frame ``x_cmd, y_cmd, z_cmd`` (mm) and ``qw_cmd…qz_cmd``
    (w, x, y, z), the same for both commands.
    """
    cycles = program.settings.cycles
    quat = matrix_to_quat(torch.as_tensor(program.R)).numpy()
    parts = []
    for command, q in (("nominal", program.q), ("compensated", compensated_q)):
        if q is None:
            continue
        k = len(program.names)
        cols = {"command": np.full(k * cycles, command, dtype=object), "pose": np.tile(np.asarray(program.names, dtype=object), cycles),
                "cycle": np.repeat(np.arange(1, cycles + 1), k)}
        cols |= {c: np.tile(np.degrees(q[:, j]), cycles) for j, c in enumerate(JOINT_COLUMNS)}
        cols |= {c: np.tile(program.P[:, i], cycles) for i, c in enumerate(("x_cmd", "y_cmd", "z_cmd"))}
        cols |= {c: np.full(k * cycles, quat[i]) for i, c in enumerate(("qw_cmd", "qx_cmd", "qy_cmd", "qz_cmd"))}
        parts.append(pd.DataFrame(cols))
    return pd.concat(parts, ignore_index=True)


def check_program(df: pd.DataFrame, source: str = "<program>") -> pd.DataFrame:
    """A program table (:func:`program_table`, e.g. read back from its file) checked: every column
    present, numbers finite, unit quaternions, no (command, pose, cycle) twice, one commanded
    pose and one joint vector per (command, pose). Returns it with ``command`` filled
    (``nominal``) where absent; DataError naming the row (1-based data row) otherwise."""
    need = [c for c in PROGRAM_COLUMNS if c != "command"]
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise DataError(f"{source}: missing column(s) {', '.join(missing)}; an ISO 9283 program has {', '.join(PROGRAM_COLUMNS)} (armcal iso9283 program writes it)")
    df = df.copy()
    if "command" not in df.columns:
        df["command"] = "nominal"
    for c in ("command", "pose"):
        empty = df[c].isna().to_numpy()
        if empty.any():
            raise DataError(f"{source}: row {int(np.flatnonzero(empty)[0]) + 1}: column {c!r} is empty")
        df[c] = df[c].astype(str)
    num = [c for c in PROGRAM_COLUMNS if c not in ("command", "pose")]
    vals = df[num].apply(pd.to_numeric, errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(vals).all(axis=1)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        col = num[int(np.flatnonzero(~np.isfinite(vals[r]))[0])]
        raise DataError(f"{source}: row {r + 1}: {col} is {df[col].iloc[r]!r}; expected a number ({int(bad.sum())} row(s) affected)")
    df[num] = vals
    norm = np.linalg.norm(vals[:, -4:], axis=1)
    off = np.abs(norm - 1.0) > 1e-3
    if off.any():
        r = int(np.flatnonzero(off)[0])
        raise DataError(f"{source}: row {r + 1}: qw_cmd…qz_cmd has norm {norm[r]:.6g}; expected a unit quaternion w, x, y, z")
    dup = df.duplicated(["command", "pose", "cycle"]).to_numpy()
    if dup.any():
        r = int(np.flatnonzero(dup)[0])
        raise DataError(f"{source}: row {r + 1}: {df['command'].iloc[r]} pose {df['pose'].iloc[r]} cycle {int(df['cycle'].iloc[r])} is listed twice")
    for (cmd, pose), g in df.groupby(["command", "pose"], sort=False):
        v = g[num[1:]].to_numpy()
        if np.abs(v - v[0]).max() > 1e-6:
            r = int(g.index[int(np.flatnonzero(np.abs(v - v[0]).max(axis=1) > 1e-6)[0])])
            raise DataError(f"{source}: row {r + 1}: {cmd} pose {pose} has other joints or another commanded pose than its first row; one per pose")
    return df
