"""Compensated joint commands: the joints that make the *real* arm reach a desired pose.

A calibrated model (:class:`armcal.calibrator.Calibrator`) predicts where the measured target
really is for joints q. Compensation inverts it: for each desired pose it finds q with
``model(q) = desired``, batched over all rows, in float64.

* :func:`compensate_poses` — desired poses of the measured target in the **tracker frame** (the
  frame of the calibration data; :class:`armcal.data.Targets`), mapped into the robot base frame
  with the session's base ``T_meas_base`` (:meth:`GeometricModel.to_base`). Position-only rows (no
  orientation) fix the position and take the smallest joint change from the start (minimum-norm
  steps).
* :func:`compensate_program` — a joint program written for the controller's *nominal* model.
  Its intent is ``T_int(q) = FK_nominal(q) · T_flange_target``, the nominal DH chain in the
  model's base frame (frame 0 of the identified chain) with the model's identified tool of the
  target: the frames are the ones the model itself uses, so the only difference between intent
  and prediction is the kinematic and non-geometric error the calibration found. The solve starts
  from the program's own joints.
* :func:`nominal_ik` — numerical inverse kinematics of a geometric (DH) model: the robot file's
  nominal one, or a calibrated model's skeleton.
* The start where a target has no joints is the skeleton's geometric IK in the requested
  configuration nearest to home: in closed form where the skeleton fits a spherical-wrist or UR
  structure (:mod:`armcal.geometry.analytic_ik`, all eight solutions, polished on the skeleton by
  a few damped least-squares steps), else — and next to the workspace edge or a singularity,
  where the closed form of the nearest ideal structure is unsure — numerically from seeds.
  Where the skeleton does not reach a pose the model does (next to a singularity its workspace
  ends within the model's corrections of the model's), the skeleton's nearest approach starts
  the solve; where the configuration is left free and the model cannot serve the pose in the
  nearest one, the others are tried; a solve that stalls next to a singularity goes on from
  where it stopped, for ten times the iterations, before it is refused (docs/configurations.md).

Solver settings are a :class:`CompensationSettings`; the solver itself — damped least squares /
Levenberg–Marquardt on ``e = [P* − P(q) (mm); w · Log(R*·R(q)ᵀ) (rad)]`` (``w`` =
``orientation_weight`` mm/rad), batched, per-row adaptive damping — is
:func:`armcal.geometry.ik.solve_poses`.

Jacobian (``jacobian=``): ``"model"`` is the model's own 6×6 Jacobian, by central differences
of its prediction (:func:`armcal.geometry.ik.central_difference_jacobian`, step 1e-4 rad: all
twelve steps of a row in one :meth:`Calibrator.predict_base` call; within ~4e-9 of the largest
entry of autograd's through the skeleton and the residual networks, which cost six reverse
passes over the batch: 5–8× as much for one row, as much for a thousand);
``"skeleton"`` is the analytic geometric Jacobian of the model's DH skeleton (at ``q + δq(q)`` where the
model has a joint-error model, whose own slope is left out), a quasi-Newton
approximation whose error is the networks' (and joint-error model's) own slope, some 1e-3 of the
skeleton's, so each step still gains about three digits while costing one forward pass instead
of about thirteen; ``"auto"`` (default) uses the skeleton Jacobian and switches a row to the
model's Jacobian (kept while its steps succeed, recomputed after a failed one) as soon as a step fails or leaves more than 70 % of its error while that error is
still above ten times the tolerance. The solution
is the root of the *full* model's residual whichever Jacobian is used.

Statuses (:class:`Status`, values :data:`STATUSES`), checked in this order; every refused row says
why in ``reason``:

* ``unreachable`` — the desired position is farther from the base than the arm's reach bound
  (sum of the link lengths ``√(a² + d²)`` plus the tool offset); or, with no start joints, the
  geometric IK found no solution in the requested configuration (the closed form has none, or
  none from any seed) and its nearest approach, where it came within ``unreachable_mm``, did not
  lead the model's solve there either; or the solve stalled at more than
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
* ``uncertain`` — with ``max_r95_mm`` set, the model's 95 % position uncertainty radius at the
  solution (``Calibrator.pose_uncertainty``) is above it.
* ``ok`` — within tolerance.

Units: mm, rad inside; residuals reported in mm and degrees. Quaternions, where they cross an
interface (files), are w, x, y, z.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from dataclasses import asdict, dataclass, field, fields, replace
from enum import Enum
from typing import Callable, NamedTuple

import numpy as np
import pandas as pd
import torch

from armcal.calibrator import Calibrator, NoUncertaintyError, load
from armcal.data.checks import DataWarning
from armcal.data.measurements import DEFAULT_SESSION, DEFAULT_TARGET
from armcal.data.tables import write_table
from armcal.errors import ArmcalError, DataError
from armcal._threads import limit_threads
from armcal.geometry.analytic_ik import N_SOLUTIONS, AnalyticArm, analytic_ik, fit_structure
from armcal.geometry.ik import (
    central_difference_jacobian,
    geometric_jacobian,
    jacobian_from_links_numpy,
    model_jacobian,
    skeleton_jacobian,
    skeleton_jacobian_numpy,
    solve_poses,
)
from armcal.geometry.kinematics import FEW_ROWS, chain_frames, forward_kinematics, forward_kinematics_numpy, link_constants
from armcal.geometry.rotations import rotation_error
from armcal.model.robot import Frame
from armcal.model.configuration import configuration_family, configuration_flags, configuration_names, flags_from_frames, matches_configuration, parse_configuration

__all__ = [
    "Status",
    "STATUSES",
    "JACOBIANS",
    "CompensationSettings",
    "CompensationResult",
    "IKResult",
    "FRAMES",
    "compensate_poses",
    "work_object_matrix",
    "compensate_program",
    "nominal_ik",
    "intended_poses",
    "write_compensation",
    "reach_bound",
    "configuration_sign",
]


class Status(str, Enum):
    """Outcome of one compensated row; the values are the ``status`` strings of the output file."""

    OK = "ok"
    UNREACHABLE = "unreachable"
    JOINT_LIMITS = "joint_limits"
    BRANCH_CHANGE = "branch_change"
    NOT_CONVERGED = "not_converged"
    CONFIGURATION_CHANGE = "configuration_change"
    UNCERTAIN = "uncertain"


STATUSES = tuple(s.value for s in Status)
JACOBIANS = ("auto", "model", "skeleton")

_LIMIT_TOL = 1e-9  # rad
_TURNS = 2.0 * math.pi * np.arange(-2, 3)  # the turns _wrap_into_limits tries (rad)
_BATCH_SEEDS = 1024  # rows × starts below which the remaining IK starts run as one batch
_BATCH_SEEDS_CONFIGURED = 4096  # the same for the configured IK: its numerical jobs are the few rows next to an edge or a singularity, whose seeds all at once cost less than one round each
_IK_START_TOL_MM, _IK_START_TOL_DEG = 1e-3, 1e-3  # the geometric IK only starts the model's solve: 1 µm is plenty, and near a singularity its 100 steps may not reach 1e-6
_CONFIG_TABLE = 16384  # random joints of the configured IK's seed table: ~2,000 of each of the 8 configurations


# ----------------------------------------------------------------------------------------------
# Settings


def _is_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


def _is_count(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, np.integer))


@dataclass(frozen=True)
class CompensationSettings:
    """Settings of :func:`compensate_poses` and :func:`compensate_program`; :meth:`from_dict`
    rejects unknown keys and construction rejects bad values.

    Attributes:
        max_iterations: LM iterations per row.
        tol_mm, tol_deg: a row is met when the predicted residual is below both (mm, deg).
        max_joint_change_deg: a solution that moved any joint farther than this from its start
            is refused as ``branch_change`` (deg).
        jacobian: ``"auto"``, ``"model"`` or ``"skeleton"`` (see the module docstring).
        orientation_weight: mm per rad of orientation error in the LM cost.
        chunk_size: rows solved at once (bounds memory on large batches).
        unreachable_mm, unreachable_deg: a stalled row farther than this is ``unreachable``,
            closer ``not_converged``.
        ik_seeds: starts of the numerical geometric IK for rows without start joints (arms
            without a closed form, position-only rows, poses next to an edge or a singularity):
            a count of nearest table poses, or (S, 6) joint vectors (rad), see :func:`nominal_ik`.
        seed: seeds the IK's table of random configurations.
        max_r95_mm: a solved row whose 95 % position uncertainty radius (``pos_r95_mm``, mm) is
            above this is refused as ``uncertain``; None (default): no limit.
        uncertainty: write the model's 95 % position radius ``pos_r95_mm`` beside each served row
            (default True, where the model has an uncertainty model); False leaves the column
            out: a real-time caller saves the GP's variance, O(n²) in its n training poses per
            target (~7 ms a target at 2,000 poses on the shared 2-core machine).
    """

    max_iterations: int = 20  # the model's own Jacobian meets the tolerances in ≤ 4 steps, the skeleton's gains ~3 digits a step
    tol_mm: float = 1e-4  # 0.1 µm: far below any arm's repeatability, above the float noise of a smooth model
    tol_deg: float = 1e-5  # the same 0.1 µm at ~0.6 m of lever
    max_joint_change_deg: float = 20.0  # a compensation moves joints by hundredths of a degree; 20° is another solution
    jacobian: str = "auto"
    orientation_weight: float = 1000.0  # 1 rad weighs as 1 m: the reach of a metre-sized arm
    chunk_size: int = 16384  # rows per solve: the model's Jacobian predicts twelve poses per row (~200,000 at most)
    unreachable_mm: float = 1.0  # a stall a millimetre away is not numerical: the pose is out of reach
    unreachable_deg: float = 1.0
    ik_seeds: int | tuple = 32
    seed: int = 0
    max_r95_mm: float | None = None
    uncertainty: bool = True

    def __post_init__(self):
        if not isinstance(self.uncertainty, bool):
            raise ArmcalError(f"uncertainty: expected true or false, found {self.uncertainty!r}")
        if self.max_r95_mm is not None and not self.uncertainty:
            raise ArmcalError("max_r95_mm refuses rows by their pos_r95_mm, which uncertainty=False leaves out: drop one of the two")
        if self.max_r95_mm is not None and (not _is_number(self.max_r95_mm) or not self.max_r95_mm > 0 or not math.isfinite(self.max_r95_mm)):
            raise ArmcalError(f"max_r95_mm: expected a positive number of mm or None, found {self.max_r95_mm!r}")
        for name in ("max_iterations", "chunk_size"):
            v = getattr(self, name)
            if not _is_count(v) or v < 1:
                raise ArmcalError(f"{name}: expected a positive integer, found {v!r}")
        for name in ("tol_mm", "tol_deg", "max_joint_change_deg", "orientation_weight", "unreachable_mm", "unreachable_deg"):
            v = getattr(self, name)
            if not _is_number(v) or not v > 0 or not math.isfinite(v):
                raise ArmcalError(f"{name}: expected a positive number, found {v!r}")
        if self.jacobian not in JACOBIANS:
            raise ArmcalError(f"jacobian: expected one of {', '.join(JACOBIANS)}, found {self.jacobian!r}")
        if not _is_count(self.seed) or self.seed < 0:
            raise ArmcalError(f"seed: expected a non-negative integer, found {self.seed!r}")
        if _is_count(self.ik_seeds):
            if self.ik_seeds < 1:
                raise ArmcalError(f"ik_seeds: expected at least 1, found {self.ik_seeds!r}")
            return
        s = np.asarray(self.ik_seeds, dtype=np.float64) if not isinstance(self.ik_seeds, (str, bool)) else np.zeros(0)
        if s.ndim != 2 or len(s) < 1:
            raise ArmcalError(f"ik_seeds: expected a count or an (S, 6) array of joint angles in rad, found {self.ik_seeds!r}")
        object.__setattr__(self, "ik_seeds", tuple(tuple(float(x) for x in row) for row in s))

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """Names of all settings."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_dict(cls, d: dict, base: "CompensationSettings | None" = None) -> "CompensationSettings":
        """Settings from a dict (e.g. keyword arguments or JSON), starting from ``base`` (the
        defaults when None).

        Raises:
            ArmcalError: for unknown keys (the message names them and the valid keys) or bad values.
        """
        if not isinstance(d, dict):
            raise ArmcalError(f"compensation settings: expected a mapping of setting → value, found {type(d).__name__}")
        unknown = sorted(set(d) - set(cls.keys()))
        if unknown:
            raise ArmcalError(f"unknown compensation setting(s) {', '.join(map(str, unknown))}; valid settings are {', '.join(cls.keys())}")
        return replace(base if base is not None else cls(), **d)

    def to_dict(self) -> dict:
        """JSON-safe dict; ``CompensationSettings.from_dict(s.to_dict()) == s``."""
        d = asdict(self)
        if isinstance(self.ik_seeds, tuple):
            d["ik_seeds"] = [list(row) for row in self.ik_seeds]
        return d


_DEFAULTS = CompensationSettings()


def _settings(settings, options: dict) -> CompensationSettings:
    """``settings`` (a :class:`CompensationSettings`, a dict or None) overridden by keyword ``options``."""
    if settings is None:
        base = _DEFAULTS  # frozen and validated once
    elif isinstance(settings, CompensationSettings):
        base = settings
    elif isinstance(settings, dict):
        base = CompensationSettings.from_dict(settings)
    else:
        raise ArmcalError(f"settings: expected CompensationSettings or a dict, found {type(settings).__name__}")
    return CompensationSettings.from_dict(options, base) if options else base


# ----------------------------------------------------------------------------------------------
# Geometric checks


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
    return arm + _norm(t)


def configuration_sign(q, dh, convention: str) -> np.ndarray:
    """(N,) sign (+1 / −1, 0 at a singularity) of ``det J`` of the chain's 6×6 geometric Jacobian.

    The determinant does not depend on the tool point, and it changes sign exactly where the arm
    passes a shoulder, elbow or wrist singularity: two joint vectors with different signs are on
    different configuration branches.
    """
    return np.sign(np.linalg.det(_skeleton_jacobian(np.asarray(q, dtype=np.float64), dh, convention)))


def _skeleton_jacobian(q: np.ndarray, dh, convention: str, tool=None) -> np.ndarray:
    """(N, 6, n) :func:`~armcal.geometry.ik.skeleton_jacobian` as an array: the NumPy twin for up
    to FEW_ROWS rows (torch's per-operation overhead), torch's batched pass for more."""
    if len(q) <= FEW_ROWS:
        return skeleton_jacobian_numpy(q, dh, convention, tool)[1]
    dh = torch.as_tensor(dh) if not isinstance(dh, torch.Tensor) else dh
    return skeleton_jacobian(torch.as_tensor(q), dh, convention, None if tool is None else torch.as_tensor(tool))[1].numpy()


def _near_singular(q: np.ndarray, dh, convention: str, ratio: float = 2e-3) -> np.ndarray:
    """(N,) the 6×6 Jacobian (orientation rows × 1000 mm/rad) has σ_min / σ_max below ``ratio``."""
    ok = np.isfinite(q).all(axis=1)
    out = np.zeros(len(q), dtype=bool)
    if ok.any():
        J = _skeleton_jacobian(q[ok], dh, convention)
        J[:, 3:] *= 1000.0
        s = np.linalg.svd(J, compute_uv=False)
        out[ok] = s[:, -1] < ratio * s[:, 0]
    return out


_TABLES: dict = {}  # id(robot) → (robot, its DH table, its limits, its reach bound): a Robot is frozen, so none ever changes


def _robot_tables(robot) -> tuple:
    """``(robot, robot.dh_table() (n, 5), robot.limits() (n, 2) rad, the arm's reach bound without a tool (mm))``, built once per robot object."""
    hit = _TABLES.get(id(robot))
    if hit is None or hit[0] is not robot:  # the robot is held, so its id is not reused while cached
        if len(_TABLES) >= 16:
            _TABLES.pop(next(iter(_TABLES)))
        lim = robot.limits()
        lim.flags.writeable = False
        dh = robot.dh_table()
        hit = _TABLES[id(robot)] = (robot, dh, lim, reach_bound(dh))
    return hit


def _dh_table(robot) -> torch.Tensor:
    """``robot.dh_table()`` (n, 5), built once per robot object (~25 µs a call otherwise, several
    calls a target); shared: do not modify it in place."""
    return _robot_tables(robot)[1]


def _limits(robot) -> np.ndarray:
    """``robot.limits()`` (n, 2) rad, once per robot object (several calls a target); read-only."""
    return _robot_tables(robot)[2]


def _norm(x: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis, the same sums as ``np.linalg.norm(x, axis=-1)`` without
    its Python checks (~5 µs a call, a dozen calls a target)."""
    x = np.asarray(x, dtype=np.float64)
    return np.sqrt(np.add.reduce(x * x, axis=-1))


def _wrap_into_limits(q: np.ndarray, lim: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Move each joint by multiples of 2π (−2…2 turns) into its limits where possible, nearest to
    ``ref`` (the fewest turns first on a tie); a joint with no turn inside its limits stays."""
    d = q - ref
    if ((q >= lim[:, 0] - _LIMIT_TOL) & (q <= lim[:, 1] + _LIMIT_TOL) & (d < math.pi) & (d > -math.pi)).all():
        return q + _TURNS[2]  # the common case: every joint inside and within half a turn of ref, which every other turn is farther from
    cand = q[..., None] + _TURNS  # (..., 6, 5)
    inside = (cand >= lim[:, :1] - _LIMIT_TOL) & (cand <= lim[:, 1:] + _LIMIT_TOL)
    dist = np.where(inside, np.abs(cand - np.asarray(ref)[..., None]), np.inf)
    k = np.argmin(dist, axis=-1)
    return np.where(inside.any(axis=-1), q + _TURNS[k], q)  # q + _TURNS[k] is cand's entry k, bit for bit


def _limit_text(q: np.ndarray, lim: np.ndarray) -> str:
    parts = []
    for k in range(len(q)):
        d = math.degrees(q[k])
        if q[k] < lim[k, 0] - _LIMIT_TOL:
            parts.append(f"joint {k + 1} at {d:.2f} deg < {math.degrees(lim[k, 0]):.2f} deg")
        elif q[k] > lim[k, 1] + _LIMIT_TOL:
            parts.append(f"joint {k + 1} at {d:.2f} deg > {math.degrees(lim[k, 1]):.2f} deg")
    return "; ".join(parts) + " (joint limits)"


def _miss_text(mm: float, deg: float) -> str:
    """A remaining error as text: ``"x mm, y deg"`` (no deg for position only, NaN)."""
    return f"{mm:.3g} mm" + ("" if np.isnan(deg) else f", {deg:.3g} deg")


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
    lim = _limits(robot)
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
class _IKAttempts:
    """One batched solve of (row, start) pairs: flat arrays over the pairs."""

    rows: np.ndarray  # row of each pair
    start: np.ndarray  # index of the start of each pair
    q: np.ndarray  # solutions moved into the limits where possible (rad)
    converged: np.ndarray
    inside: np.ndarray  # within the joint limits
    position_mm: np.ndarray
    orientation_deg: np.ndarray
    frames: np.ndarray | None = None  # (pairs, n, 4, 4) link frames of the solve's last pass where it was at q (turns of 2π aside): their flags need no chain of their own


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal`` of two arrays, without its Python-level conversions (several calls a target)."""
    return a.shape == b.shape and bool((a == b).all())


def _solve_ik_pairs(robot, T_des, tool_t, starts, rows_f, k_f, *, orientation, max_iterations, tol_mm, tol_deg, orientation_weight, frozen=None) -> _IKAttempts:
    """Solve row ``rows_f[j]`` from its start ``k_f[j]`` for every pair j, all at once;
    ``frozen`` (pairs, n) bool holds those joints of a pair where they start (their Jacobian
    columns zeroed: the damped step is the minimum-norm one of the other joints)."""
    dh, conv, lim = _dh_table(robot), robot.convention, _limits(robot)
    links = link_constants(dh, conv) if len(rows_f) > FEW_ROWS else None  # the q-independent part of each link, once per solve
    tool_all = tool_t.numpy() if isinstance(tool_t, torch.Tensor) else np.asarray(tool_t, dtype=np.float64)  # (rows, 4, 4), a tensor or an array
    tools_np, T_np = tool_all[rows_f], np.asarray(T_des)[rows_f]
    start = np.ascontiguousarray(starts[rows_f, k_f])

    last = {}  # the NumPy pass's latest (q, rows, T, link frames): the Jacobian at an accepted step reuses them

    def forward(q, i):  # forward_kinematics with a tool, the link constants kept; NumPy for a few rows
        if len(i) <= FEW_ROWS:
            T, frames = forward_kinematics_numpy(q, dh, conv, tools_np[i], return_links=True)
            last.update(q=q.copy(), i=i.copy(), T=T, frames=frames)
            return T
        return chain_frames(torch.from_numpy(q), dh, links, conv)[-1] @ torch.from_numpy(tools_np[i])

    def jacobian(q, i):  # skeleton_jacobian with the link constants kept; NumPy for a few rows
        if len(i) <= FEW_ROWS:
            if last and _same(last["i"], i) and _same(last["q"], q):  # the pose just evaluated: one chain fewer
                return jacobian_from_links_numpy(last["frames"], last["T"][:, :3, 3], conv)
            return skeleton_jacobian_numpy(q, dh, conv, tools_np[i])[1]
        frames = chain_frames(torch.from_numpy(q), dh, links, conv)
        T = frames[-1] @ torch.from_numpy(tools_np[i])
        return geometric_jacobian(torch.stack(frames, dim=-3), T[:, :3, 3], conv)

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
    qk = _wrap_into_limits(q_sol, lim, start)
    inside = ((qk >= lim[:, 0] - _LIMIT_TOL) & (qk <= lim[:, 1] + _LIMIT_TOL)).all(axis=1)
    pk = _norm(sol.e_p)
    rk = np.full(len(rows_f), np.nan) if sol.e_r is None else np.degrees(_norm(sol.e_r))
    at_q = bool(last) and len(last["i"]) == len(rows_f) and _same(last["q"], q_sol)  # the last pass was every pair, at its solution
    return _IKAttempts(rows_f, k_f, qk, sol.converged, inside, pk, rk, last["frames"] if at_q else None)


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

    def keep(self, a: _IKAttempts) -> None:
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
        best.keep(_solve_ik_pairs(robot, T_des, tool_t, starts, rows_f, k_f, orientation=orientation, max_iterations=max_iterations,
                                  tol_mm=tol_mm, tol_deg=tol_deg, orientation_weight=orientation_weight))
        todo = todo[~best.solved[todo]]
    return best.result()


# ----------------------------------------------------------------------------------------------
# Compensation result


@dataclass
class CompensationResult:
    """Compensated joints, one row per desired pose.

    Attributes:
        q: (N, 6) joints (rad) at which the model predicts the desired pose; for refused rows the
            last iterate (NaN where there was no start at all).
        q_start: (N, 6) the start joints (given, program, or geometric IK — where the skeleton
            does not reach the pose, its nearest approach; NaN where none).
        status: (N,) one of :data:`STATUSES` (the values of :class:`Status`).
        reason: (N,) why a row was refused ("" for ``ok``).
        residual_mm: (N,) the solver's position residual ``‖P* − P(q)‖`` (mm) by the model's own
            prediction: how well the equations were solved (~1e-9), not the arm's accuracy
            (output column ``solver_residual_mm``; the accuracy is ``pos_r95_mm``).
        residual_deg: (N,) the solver's orientation residual (deg; NaN for position-only rows;
            column ``solver_residual_deg``).
        iterations: (N,) LM iterations.
        desired_base: (N, 4, 4) desired ``T_base_target`` (mm); for position-only rows the
            rotation part is NaN.
        session, target: (N,) labels of each row.
        configuration: (N,) the arm configuration of ``q`` (e.g. ``"righty,epositive,wpositive"``,
            :mod:`armcal.model.configuration`; ``""`` where the robot has no family or no joints).
        orientation_source: (N,) where the orientation came from: ``"target"`` (given);
            for position-only rows, whose minimum-norm steps keep the start's orientation but for
            what the position correction needs, ``"start"`` (their start joints) or
            ``"nominal_ik"`` (no start joints: the geometric IK's position solution in the
            requested configuration, solved from the home pose first, nearest to home).
        pos_r95_mm: (N,) the model's 95 % position uncertainty radius at ``q`` (mm) where the
            calibrator offers one (``pose_uncertainty``), else None.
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
    configuration: np.ndarray | None = None
    orientation_source: np.ndarray | None = None
    pos_r95_mm: np.ndarray | None = None
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.status)

    @property
    def ok(self) -> np.ndarray:
        """(N,) rows whose compensated joints met the target."""
        return self.status == Status.OK.value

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

    def to_frame(self, extra: pd.DataFrame | None = None) -> pd.DataFrame:
        """The result as a table, the layout of :func:`write_compensation`.

        Columns: the ``extra`` columns first (e.g. the input's ids; those named like a result
        column are left out), then ``q1…q6`` in **degrees** (NaN for refused rows, so a refused
        row can never be played by mistake), ``status``, ``reason``, ``solver_residual_mm``,
        ``solver_residual_deg`` (how well the model's equations were solved, NaN for
        position-only rows — not an accuracy), ``pos_r95_mm`` (only where the model gives one),
        ``configuration``, ``orientation_source``, ``session`` and ``target``.
        """
        q = np.degrees(self.q)
        q = np.where(self.ok[:, None], q, np.nan)
        cols = {f"q{i + 1}": q[:, i] for i in range(q.shape[1])}
        cols.update(
            {
                "status": np.asarray(self.status, dtype=object),
                "reason": np.asarray(self.reason, dtype=object),
                "solver_residual_mm": self.residual_mm,
                "solver_residual_deg": self.residual_deg,
            }
        )
        if self.pos_r95_mm is not None:
            cols["pos_r95_mm"] = np.where(self.ok, self.pos_r95_mm, np.nan)
        n = len(self)
        cols.update(
            {
                "configuration": np.asarray(self.configuration if self.configuration is not None else [""] * n, dtype=object),
                "orientation_source": np.asarray(self.orientation_source if self.orientation_source is not None else [""] * n, dtype=object),
                "session": np.asarray(self.session, dtype=object),
                "target": np.asarray(self.target, dtype=object),
            }
        )
        df = pd.DataFrame(cols)
        if extra is None or not len(extra.columns):
            return df
        if len(extra) != len(df):
            raise DataError(f"extra columns have {len(extra)} rows but there are {len(df)} compensated rows")
        keep = extra[[c for c in extra.columns if c not in cols]].reset_index(drop=True)
        return pd.concat([keep, df], axis=1)


# ----------------------------------------------------------------------------------------------
# Compensation


def _calibrator(cal) -> Calibrator:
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


def _row_labels(value, default, n: int, what: str) -> np.ndarray:
    """(n,) object array of text labels from one label or one per row (``value``, else
    ``default``, else armcal's default label for ``what``, "session" or "target")."""
    if value is None:
        value = default
    if value is None:
        value = DEFAULT_SESSION if what == "session" else DEFAULT_TARGET
    arr = np.asarray(value).astype(str).astype(object)
    if arr.ndim == 0:
        return np.full(n, str(arr), dtype=object)
    if arr.shape != (n,):
        raise DataError(f"{what} labels: expected one label or {n}, found shape {arr.shape}")
    return arr


class _Verdicts:
    """Status and reason of every row; rows start ``ok`` and are refused once."""

    def __init__(self, n: int):
        self.status = np.full(n, Status.OK.value, dtype=object)
        self.reason = np.full(n, "", dtype=object)

    def refuse(self, i: int, status: Status, reason: str) -> None:
        self.status[i], self.reason[i] = status.value, reason

    def pending(self) -> np.ndarray:
        """Indices of the rows not refused (yet)."""
        return np.flatnonzero(self.status == Status.OK.value)


def _refuse_out_of_reach(P_des: np.ndarray, robot, tools: np.ndarray, verdicts: _Verdicts) -> np.ndarray:
    """(N,) rows whose desired position lies beyond the arm's reach bound (:func:`reach_bound`), refused as unreachable."""
    dist = _norm(P_des)
    bound = _robot_tables(robot)[3] + _norm(tools[:, :3, 3])
    far = dist > bound
    for i in np.flatnonzero(far):
        verdicts.refuse(i, Status.UNREACHABLE, f"target {dist[i]:.1f} mm from the robot base, beyond the arm's reach ({bound[i]:.1f} mm)")
    return far


def _desired_poses(P_des: np.ndarray, R_des: np.ndarray | None) -> np.ndarray:
    """(N, 4, 4) desired ``T_base_target`` (mm); the rotation part NaN for position-only rows."""
    T_des = np.full((len(P_des), 4, 4), np.nan)
    T_des[:, :3, 3] = P_des
    T_des[:, 3] = [0.0, 0.0, 0.0, 1.0]
    if R_des is not None:
        T_des[:, :3, :3] = R_des
    return T_des


class _SeedTable:
    """The configured IK's seed table of one skeleton: _CONFIG_TABLE seeded random in-limit joints
    (rad), their configuration flags, flange-pose features and, per full configuration, the rows
    of that configuration with their k-d tree (built on first use). Constant per model, so kept
    (:func:`_seed_table`): rebuilding it cost ~0.1 s per call, most of the time of one target."""

    def __init__(self, robot, family, orientation: bool, seed: int):
        from scipy.spatial import cKDTree

        self._tree = cKDTree
        self.q = _random_joints(robot, _CONFIG_TABLE, seed)
        self.flags = configuration_flags(self.q, robot, family) if family is not None else np.zeros((len(self.q), 3), dtype=np.int8)  # no named flags: one pool
        F = forward_kinematics(torch.as_tensor(self.q), robot.dh_table(), robot.convention).numpy()
        self.length = max(float(reach_bound(robot.dh_table())) / 3.0, 1.0)
        self.features = _pose_features(F, orientation, self.length)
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


_SEED_TABLES: dict = {}  # key → _SeedTable; a few models per process at most
_SEED_TABLES_MAX = 8


def _seed_table(robot, family, orientation: bool, seed: int) -> _SeedTable:
    """The :class:`_SeedTable` of this skeleton (DH table, convention, limits), configuration
    family, orientation mode and seed: built once, then reused."""
    dh = robot.dh_table().numpy()
    key = (dh.tobytes(), dh.shape, robot.convention, np.asarray(robot.limits(), dtype=np.float64).tobytes(), family, bool(orientation), int(seed))
    table = _SEED_TABLES.get(key)
    if table is None:
        if len(_SEED_TABLES) >= _SEED_TABLES_MAX:
            _SEED_TABLES.pop(next(iter(_SEED_TABLES)))
        table = _SEED_TABLES[key] = _SeedTable(robot, family, orientation, seed)
    return table


@dataclass
class _Jobs:
    """IK jobs of :func:`_configured_ik`: one (row, full configuration) pair each, and what the
    search found for each so far."""

    rows: np.ndarray  # (J,) row of each job
    config: np.ndarray  # (J, 3) the job's full configuration (±1 flags)
    found: np.ndarray  # (J, 6) the in-limit solution nearest to home (rad; NaN: none yet)
    outside: np.ndarray  # (J,) the configuration's solution exists, but not inside the limits
    closest: np.ndarray  # (J,) smallest position error of any attempt (mm)
    beyond: np.ndarray  # (J,) the closed form has no solution for the row's pose at all
    near: np.ndarray  # (J, 6) the in-limit attempt that did not converge with the smallest position error (rad; NaN: none)
    near_mm: np.ndarray  # (J,) its position error (mm; inf: none)
    over: np.ndarray  # (J, 6) a solution of the job's configuration outside the limits (rad; NaN: none), for _clamped_jobs
    _codes: tuple | None = field(default=None, repr=False)  # (codes, sort order, sorted codes) of the jobs, for _job_of

    @classmethod
    def of(cls, requested: np.ndarray, family: str | None) -> "_Jobs":
        """Every (row, full configuration) job of the requested flags (N, 3) (0 = free); without
        named flags (``family`` None) one job per row, of configuration ``(0, 0, 0)``."""
        req = np.asarray(requested, dtype=np.int8).reshape(-1, 3)
        if family is None:
            rows, configs = np.arange(len(req), dtype=np.int64), np.zeros((len(req), 3), dtype=np.int8)
        elif not req.any():  # nothing requested: every configuration of every row (what the mask below gives)
            n_all = len(_ALL_CONFIGURATIONS)
            rows, configs = np.repeat(np.arange(len(req), dtype=np.int64), n_all), np.repeat(_ALL_CONFIGURATIONS[None], len(req), axis=0).reshape(-1, 3)  # (np.tile's Python costs more)
        else:
            fits = np.all((req[:, None, :] == 0) | (req[:, None, :] == _ALL_CONFIGURATIONS), axis=-1)  # (N, 8)
            rows, k = np.nonzero(fits)  # row by row, each row's in the order of _full_configurations
            rows, configs = rows.astype(np.int64), _ALL_CONFIGURATIONS[k]
        j = len(rows)
        return cls(rows, configs, np.full((j, 6), np.nan), np.zeros(j, dtype=bool), np.full(j, np.inf), np.zeros(j, dtype=bool), np.full((j, 6), np.nan), np.full(j, np.inf), np.full((j, 6), np.nan))

    def done(self, family) -> np.ndarray:
        """(J,) jobs that need no more starts: solved, or (with named flags) known to lie outside the limits."""
        return np.isfinite(self.found[:, 0]) | (self.outside if family is not None else False)

    def take(self, a: _IKAttempts, jobs: np.ndarray, robot, family, home: np.ndarray, landed: bool = False) -> None:
        """Keep the attempts ``a`` of the jobs ``jobs[a.rows]``: a converged solution in the job's
        configuration, moved by turns of 2π into the limits nearest to home, where it is nearer
        to home than the one kept; mark the jobs whose solution lies only outside the limits.
        With ``landed`` (named flags only) a solution counts for the job of its row whose
        configuration it landed in, whichever job it was started for."""
        lim = _limits(robot)
        jf = jobs[a.rows]
        ref = home[self.rows[jf]]
        qk = _wrap_into_limits(a.q, lim, ref)
        inside = ((qk >= lim[:, 0] - _LIMIT_TOL) & (qk <= lim[:, 1] + _LIMIT_TOL)).all(axis=1)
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
        d = _norm(qk[take] - ref[take])
        nearest = _first_of_groups(jf[take], d)  # the nearest attempt per job
        take, d = take[nearest], d[nearest]
        kept = _norm(self.found[jf[take]] - ref[take])
        better = ~np.isfinite(kept) | (d < kept)
        self.found[jf[take[better]]] = qk[take[better]]
        beyond_limits = good & ~inside
        self.outside[jf[beyond_limits]] = True
        self.over[jf[beyond_limits]] = qk[beyond_limits]

    def _keep_near(self, jf: np.ndarray, qk: np.ndarray, inside: np.ndarray, mm: np.ndarray, converged: np.ndarray) -> None:
        """Keep, per job, the in-limit attempt that did not converge nearest the pose (the start
        of the model's solve where the skeleton has no solution: see :func:`_configured_ik`);
        attempts that converged are solutions (or lie outside the limits), so the common call,
        where all did, costs one reduction."""
        if converged.all():
            return
        cand = np.flatnonzero(~converged & inside & (mm < self.near_mm[jf]))
        if not cand.size:
            return
        cand = cand[_first_of_groups(jf[cand], mm[cand])]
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


def _first_of_groups(groups: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Indices of the smallest value of each group (the first one on a tie), one per group present."""
    if groups.size <= 1:
        return np.arange(groups.size, dtype=np.int64)
    if (groups == groups[0]).all() and not np.isnan(values).any():  # one group (one target's jobs): argmin is the first smallest, as the stable sort's
        return np.array([np.argmin(values)], dtype=np.int64)
    order = np.lexsort((values, groups))
    g = groups[order]
    return order[np.r_[True, g[1:] != g[:-1]]]


def _full_configurations(requested: np.ndarray) -> np.ndarray:
    """(K, 3) the full configurations (±1 each flag) compatible with ``requested`` (3,) (0 = free)."""
    opts = [[int(v)] if v != 0 else [1, -1] for v in requested]
    return np.array([[a, b, c] for a in opts[0] for b in opts[1] for c in opts[2]], dtype=np.int8)


_ALL_CONFIGURATIONS = _full_configurations(np.zeros(3, dtype=np.int8))  # (8, 3): +1 before −1 on each flag


def _job_seeds(robot, family, T_flange, rows, configs, home, orientation: bool, s: CompensationSettings) -> np.ndarray:
    """(J, S, 6) the seeds of the jobs ``(rows, configs)``: the ``ik_seeds`` table poses nearest
    to the row's desired flange pose among the table's joints *of that configuration*; for
    position-only rows the home pose first (the position solve then moves the arm least from it)."""
    n_seeds = int(s.ik_seeds) if _is_count(s.ik_seeds) else None
    home_w = _wrap_into_limits(home[rows], _limits(robot), home[rows])
    if n_seeds is None:  # the given (S, 6) seeds for every job
        given = np.asarray(s.ik_seeds, dtype=np.float64)
        starts = np.broadcast_to(given[None], (len(rows), *given.shape)).copy()
    else:
        table = _seed_table(robot, family, orientation, s.seed)
        feat = _pose_features(T_flange, orientation, table.length)
        starts = np.zeros((len(rows), n_seeds, 6))
        for c in np.unique(configs, axis=0):
            sel = np.flatnonzero(np.all(configs == c, axis=1))
            pool, tree = table.pool(c)
            k = min(n_seeds, pool.size)
            _, idx = tree.query(feat[rows[sel]], k=k)
            idx = np.asarray(idx).reshape(sel.size, k)
            starts[sel] = table.q[pool[idx[:, np.arange(n_seeds) % k]]]
    if not orientation:
        starts = np.concatenate([home_w[:, None, :], starts], axis=1)
    return starts


_ANALYTIC_ARMS: dict = {}  # id(robot) → (robot, its AnalyticArm or None); a few models per process at most


def _analytic_arm(robot) -> AnalyticArm | None:
    """The closed-form structure of this skeleton (:func:`armcal.geometry.analytic_ik.fit_structure`,
    ~0.2 ms), fitted once per robot object (a Robot is frozen)."""
    hit = _ANALYTIC_ARMS.get(id(robot))
    if hit is not None and hit[0] is robot:
        return hit[1]
    if len(_ANALYTIC_ARMS) >= _SEED_TABLES_MAX:
        _ANALYTIC_ARMS.pop(next(iter(_ANALYTIC_ARMS)))
    arm = fit_structure(_dh_table(robot).numpy(), robot.convention)
    _ANALYTIC_ARMS[id(robot)] = (robot, arm)  # the robot is held, so its id is not reused while cached
    return arm


def _ik_pairs(robot, T_t, tool_t, starts, jf, kf, orientation: bool, s: CompensationSettings) -> _IKAttempts:
    """:func:`_solve_ik_pairs` at the tolerances of a start of the model's solve."""
    return _solve_ik_pairs(robot, T_t, tool_t, starts, jf, kf, orientation=orientation, max_iterations=100,
                           tol_mm=_IK_START_TOL_MM, tol_deg=_IK_START_TOL_DEG, orientation_weight=float(s.orientation_weight))


def _analytic_jobs(arm: AnalyticArm, robot, family, T_flange, T_t, tool_t, jobs: _Jobs, home: np.ndarray, s: CompensationSettings) -> np.ndarray:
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
    polished the same way, nearest candidate first: polishing all their candidates at once (as
    armcal did before) gave the same joints on 18,000 targets crowded at the workspace edge and
    the wrist singularity (TX2-90L and UR10 models, with and without requested configurations;
    three rows moved by < 0.05°, no status changed), but the candidates of configurations the
    skeleton does not reach there crawled for up to 80 damped steps: half the polish's time in a
    2,000-target batch (167 → 84 ms). Rows where no candidate lands inside the limits send their open jobs to
    the numerical search (next to the workspace edge and the singularities the ideal structure's
    solutions can lie far from the skeleton's), but for the configurations the closed form has
    no solution of, clear of the workspace edge and the singularities: those are out of the
    skeleton's reach (``unreachable``).
    """
    lim = _limits(robot)
    q8, ok8, edge = analytic_ik(arm, T_flange, edge_mm=arm.edge_mm, return_edge=True)  # (n, 8, 6) rad
    n, J = len(T_flange), len(jobs.rows)
    hard = edge.any(axis=1)
    ref = np.repeat(home, N_SOLUTIONS, axis=0)
    qw = _wrap_into_limits(np.nan_to_num(q8).reshape(-1, 6), lim, ref).reshape(q8.shape)
    inside = ((qw >= lim[:, 0] - _LIMIT_TOL) & (qw <= lim[:, 1] + _LIMIT_TOL)).all(axis=-1)
    flags = configuration_flags(qw, robot, family)  # (n, 8, 3)
    match = ok8[jobs.rows] & (flags[jobs.rows] == jobs.config[:, None, :]).all(axis=-1)  # (J, 8)
    singular = (ok8[..., None] & (flags == 0)).any(axis=(1, 2))  # a candidate on a singularity matches no configuration
    has = match.any(axis=1)
    branch = np.argmax(match, axis=1)  # the job's candidate (one branch per configuration)
    starts = qw[jobs.rows]  # (J, 8, 6)
    dist = np.where(has & inside[jobs.rows, branch], _norm(starts[np.arange(J), branch] - home[jobs.rows]), np.inf)
    first = np.full(n, -1)
    cand = np.flatnonzero(np.isfinite(dist))
    cand = cand[_first_of_groups(jobs.rows[cand], dist[cand])]  # the nearest candidate of each row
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
            np.minimum.at(best, jobs.rows[got], _norm(jobs.found[got] - home[jobs.rows[got]]))
            todo = np.flatnonzero(has & ~polished & (dist < best[jobs.rows]))
        if todo.size:
            jobs.take(_ik_pairs(robot, T_t, tool_t, starts, todo, branch[todo], True, s), np.arange(J), robot, family, home, landed=True)
            polished[todo] = True
        solved[jobs.rows[np.isfinite(jobs.found[:, 0])]] = True
    jobs.beyond[:] = ~has & ~(hard | singular)[jobs.rows]  # no solution of the configuration, clear of the edges: out of reach
    return np.flatnonzero(~solved[jobs.rows] & ~jobs.done(family) & ~jobs.beyond)


def _numerical_jobs(robot, family, T_flange, T_t, tool_t, jobs: _Jobs, todo: np.ndarray, home, orientation: bool, s: CompensationSettings) -> int:
    """Solve the jobs ``todo`` numerically from their seeds (:func:`_job_seeds`): one seed at a
    time while many jobs are left, then all remaining seeds of the few left at once; a job stops
    at its first solution in its configuration (or, with named flags, one outside the limits).
    Returns the number of seeds per job."""
    starts = _job_seeds(robot, family, T_flange, jobs.rows[todo], jobs.config[todo], home, orientation, s)
    T_s, tool_s = T_t[todo], tool_t[todo]
    S = starts.shape[1]
    left, k = np.arange(todo.size), 0  # indices into todo
    while left.size and k < S:
        ks = list(range(k, S)) if left.size * (S - k) <= _BATCH_SEEDS_CONFIGURED else [k]
        k += len(ks)
        jf, kf = np.repeat(left, len(ks)), np.tile(np.asarray(ks), left.size)
        jobs.take(_ik_pairs(robot, T_s, tool_s, starts, jf, kf, orientation, s), todo, robot, family, home)
        left = left[~jobs.done(family)[todo[left]]]
    return S


_CLAMP_ROUNDS = 3  # clamp, re-solve: a free joint the re-solve pushes past its own limit is clamped in the next round


def _clamped_jobs(robot, family, T_t, tool_t, jobs: _Jobs, home: np.ndarray, s: CompensationSettings) -> None:
    """Position-only rows whose solutions all lie outside the joint limits: three equations, six
    joints, so other solutions lie inside where the position needs a joint next to its limit (the
    damped least-squares search knows no limits, and its solutions land just past it). Each such
    solution is clamped into the limits and the position solved again with the clamped joints held
    there; a joint the re-solve pushes past its own limit is clamped in the next round."""
    lim = _limits(robot)
    for _ in range(_CLAMP_ROUNDS):
        solved = np.zeros(int(jobs.rows.max()) + 1 if jobs.rows.size else 0, dtype=bool)
        solved[jobs.rows[np.isfinite(jobs.found[:, 0])]] = True
        todo = np.flatnonzero(np.isfinite(jobs.over[:, 0]) & ~solved[jobs.rows])
        if not todo.size:
            return
        over = jobs.over[todo]
        start = np.clip(over, lim[:, 0], lim[:, 1])
        jobs.over[todo] = np.nan
        a = _solve_ik_pairs(robot, T_t[todo], tool_t[todo], start[:, None, :], np.arange(todo.size), np.zeros(todo.size, dtype=np.int64),
                            orientation=False, max_iterations=100, tol_mm=_IK_START_TOL_MM, tol_deg=_IK_START_TOL_DEG,
                            orientation_weight=float(s.orientation_weight), frozen=start != over)
        jobs.take(a, todo, robot, family, home)


def _configured_ik(robot, family, T_des, orientation: bool, tools, requested, home, s: CompensationSettings, *, search: bool = True):
    """Joints of the geometric (skeleton) model for each desired pose in the requested
    configuration, nearest to ``home`` (each joint moved by turns of 2π into its limits, nearest
    to home).

    A skeleton that fits a closed-form structure (:func:`armcal.geometry.analytic_ik.fit_structure`:
    the spherical-wrist and UR arms) with named configuration flags is solved in closed form and
    polished on the skeleton (:func:`_analytic_jobs`); the jobs that leaves open (no solution of
    the configuration found), position-only rows and every other arm take the numerical path
    (:func:`_numerical_jobs`).

    Args:
        robot: the model's skeleton; family: its configuration family (None: any solution).
        T_des: (N, 4, 4) desired ``T_base_target`` (mm; rotations ignored when not ``orientation``).
        tools: (N, 4, 4) ``T_flange_target`` (mm); requested: (N, 3) flags (0 = free); home (6,) rad.
        search: False skips the numerical search after the closed form (a second chance, for
            rows whose first IK has run it already: its seeds cost ~0.1 s for a few rows next
            to an edge); arms without a closed form search anyway.
    Returns:
        ``(q, status, text, near)``: (N, 6) joints (NaN where none) and, for rows without, the
        refusal status (``joint_limits`` when a solution of the configuration exists only outside
        the limits, else ``unreachable``), a reason fragment and ``near`` (N, 6): the in-limit
        attempt that came nearest the pose, where it came within ``s.unreachable_mm`` (NaN
        elsewhere, and on rows with a solution). Next to a singularity — the arm stretched, the
        wrist centre on the shoulder's cylinder — the skeleton's workspace ends within micrometres
        of the pose, and the model's corrections can carry a pose the model reaches just past it:
        the skeleton then has no solution, but its nearest approach starts the model's solve.
    """
    n = len(T_des)
    home = np.broadcast_to(np.asarray(home, dtype=np.float64), (n, 6))
    if family is None:  # no named flags: the nearest in-limit solution of the plain geometric IK
        requested = np.zeros((n, 3), dtype=np.int8)
    Tn = np.asarray(T_des, dtype=np.float64).copy()
    if not orientation:
        Tn[:, :3, :3] = np.eye(3)
    T_flange = Tn @ np.linalg.inv(tools)
    if not orientation:
        T_flange[:, :3, 3] = Tn[:, :3, 3]
    jobs = _Jobs.of(requested, family)
    T_t, tool_t = Tn[jobs.rows], tools[jobs.rows]
    arm = _analytic_arm(robot) if orientation and family is not None else None
    todo = np.flatnonzero(~jobs.done(family)) if arm is None else _analytic_jobs(arm, robot, family, T_flange, T_t, tool_t, jobs, home, s)
    S = _numerical_jobs(robot, family, T_flange, T_t, tool_t, jobs, todo, home, orientation, s) if todo.size and (search or arm is None) else 0
    if not orientation:
        _clamped_jobs(robot, family, T_t, tool_t, jobs, home, s)
    q = np.full((n, 6), np.nan)
    got = np.flatnonzero(np.isfinite(jobs.found[:, 0]))
    got = got[_first_of_groups(jobs.rows[got], _norm(jobs.found[got] - home[jobs.rows[got]]))]
    q[jobs.rows[got]] = jobs.found[got]  # each row's solution nearest to home
    status = np.full(n, Status.OK.value, dtype=object)
    text = np.full(n, "", dtype=object)
    near = np.full((n, 6), np.nan)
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
    return q, status, text, near


def _start_from_ik(robot, family, T_des, orientation: bool, tools, q_start, requested, home, far, s: CompensationSettings, verdicts: _Verdicts) -> tuple[np.ndarray, "_Withheld"]:
    """Fill in ``q_start`` (N, 6) where it is missing (or not finite) with the geometric IK of the
    skeleton in the requested configuration nearest to home — or, where the skeleton has no
    solution but came within ``unreachable_mm`` of the pose inside the limits, its nearest
    approach (:func:`_configured_ik`: the model's solve decides); refuse the rows it cannot start.
    Returns the (N,) rows it filled in and the skeleton's refusal of each row started from an
    approach (:class:`_Withheld`), for :func:`_compensate_on` to give back where the model's solve
    does not serve it either."""
    rows = np.flatnonzero(~far & ~np.isfinite(q_start).all(axis=1))
    filled = np.zeros(len(q_start), dtype=bool)
    if not rows.size:
        return filled, _Withheld.none()
    q, status, text, near = _configured_ik(robot, family, T_des[rows], orientation, tools[rows], requested[rows], home, s)
    found = np.isfinite(q[:, 0])
    if found.all():  # the common call: the skeleton solved every row
        q_start[rows] = q
        filled[rows] = True
        return filled, _Withheld.none()
    starts, ok, approach = _ik_or_approach(q, near)
    q_start[rows[ok]] = starts
    filled[rows[ok]] = True
    for j in np.flatnonzero(~ok):
        verdicts.refuse(rows[j], Status(status[j]), str(text[j]))
    j = np.flatnonzero(ok)[approach]  # the rows started from an approach
    return filled, _Withheld(rows[j], status[j], text[j])


@dataclass
class _Withheld:
    """Refusals of the skeleton's IK withheld while the model's solve tries the rows from the
    skeleton's nearest approach: (rows, status values, reason texts)."""

    rows: np.ndarray
    status: np.ndarray
    text: np.ndarray

    @classmethod
    def none(cls) -> "_Withheld":
        return cls(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=object), np.zeros(0, dtype=object))

    def mask(self, n: int) -> np.ndarray | None:
        """(n,) the rows started from an approach (None: none)."""
        if not self.rows.size:
            return None
        out = np.zeros(n, dtype=bool)
        out[self.rows] = True
        return out

    def give_back(self, verdicts: _Verdicts, q_start: np.ndarray, sol: "_Solved") -> np.ndarray:
        """Rows the model did not serve either keep the skeleton's refusal, and no joints, as
        before the approach; returns those rows."""
        if not self.rows.size:
            return self.rows
        refused = verdicts.status[self.rows] != Status.OK.value
        lost = self.rows[refused]
        for i, st, text in zip(lost, self.status[refused], self.text[refused]):
            verdicts.refuse(i, Status(st), str(text))
        q_start[lost] = sol.q[lost] = np.nan
        sol.e_mm[lost] = sol.e_deg[lost] = np.nan
        sol.iterations[lost], sol.converged[lost] = 0, False
        if sol.has_landed is not None:
            sol.has_landed[lost] = False
        return lost


@dataclass
class _Solved:
    """The solve of every row (N rows; rows not solved keep their start and NaN residuals)."""

    q: np.ndarray
    e_mm: np.ndarray
    e_deg: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    exact: np.ndarray  # (N,) the row's solve used the model's Jacobian
    landed: np.ndarray | None = None  # (N, 3) configuration flags of q where the refusal rules found them
    has_landed: np.ndarray | None = None  # (N,) rows whose ``landed`` holds the flags of their q

    def keep_flags(self, rows: np.ndarray, flags: np.ndarray) -> None:
        """Remember the configuration flags (len(rows), 3) of ``q[rows]``."""
        if self.landed is None:
            self.landed, self.has_landed = np.zeros((len(self.q), 3), dtype=np.int8), np.zeros(len(self.q), dtype=bool)
        self.landed[rows], self.has_landed[rows] = flags, True

    def flags(self, rows: np.ndarray, robot, family) -> np.ndarray:
        """(len(rows), 3) configuration flags of ``q[rows]``: those the refusal rules found, the
        rest computed (one FK pass fewer per solve)."""
        known = np.zeros(len(rows), dtype=bool) if self.has_landed is None else self.has_landed[rows]
        out = np.zeros((len(rows), 3), dtype=np.int8)
        if known.any():
            out[known] = self.landed[rows[known]]
        if not known.all():
            out[~known] = configuration_flags(self.q[rows[~known]], robot, family)
        return out


def _model_functions(cal, labels: np.ndarray, tools_np: np.ndarray, jacobian: str):
    """``(forward, jacobian, exact)`` of :func:`armcal.geometry.ik.solve_poses` for a chunk of rows
    with target ``labels`` and tools (rows, 4, 4) mm."""
    geo = cal.geometric_
    dh, conv = _dh_table(geo.robot), geo.robot.convention
    one_tool = bool(len(labels)) and (len(geo.tools) == 1 or bool((labels == next(iter(geo.tools))).all()))  # every row the model's first target: predict_base's default

    def forward(q, idx):  # solve_poses' forward passes need no autograd: predict_base, the same numbers as forward_base
        lab = labels[idx]
        if not np.isfinite(q).all():  # non-finite joints: NaN poses, as forward_base gives (the NumPy pass's SVD would raise)
            return cal.forward_base(torch.from_numpy(q), lab)
        P, R = cal.predict_base(q, None if one_tool else lab)  # None: no labels to resolve (~10 µs a call)
        T = np.zeros((len(P), 4, 4))
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, P, 1.0
        return T

    def skeleton(q, idx):
        qe = geo.effective_q_numpy(q) if len(q) <= FEW_ROWS else geo.effective_q(torch.from_numpy(q)).detach().numpy()
        return _skeleton_jacobian(qe, dh, conv, tools_np[idx])

    def model(q, idx):  # central differences of predict_base: one call for all 2n steps (autograd: 5-8x slower for one row)
        lab = labels[idx]
        if not np.isfinite(q).all():
            return model_jacobian(lambda x: cal.forward_base(x, lab), torch.from_numpy(q))[1]
        steps = None if one_tool else np.repeat(lab, 2 * q.shape[1])
        return central_difference_jacobian(lambda x: cal.predict_base(x, steps), q)

    primary, fallback = {"model": (model, None), "skeleton": (skeleton, None), "auto": (skeleton, model)}[jacobian]
    return forward, primary, fallback


def _solve_rows(cal, P_des, R_des, q_start, tgt, tools, rows_all: np.ndarray, s: CompensationSettings) -> _Solved:
    """Solve the rows ``rows_all`` from their starts, ``chunk_size`` rows at a time."""
    n = len(P_des)
    out = _Solved(q_start.copy(), np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))
    chunk = int(s.chunk_size)
    with _eval_mode(cal):
        for c0 in range(0, rows_all.size, chunk):
            rows = rows_all[c0 : c0 + chunk]
            forward, primary, fallback = _model_functions(cal, tgt[rows], tools[rows], s.jacobian)
            sol = solve_poses(
                forward, primary, fallback, q_start[rows], P_des[rows], None if R_des is None else R_des[rows],
                weight=float(s.orientation_weight), tol_mm=float(s.tol_mm), tol_rad=math.radians(s.tol_deg),
                max_iterations=int(s.max_iterations), max_step=0.2,
            )
            out.q[rows] = sol.q
            out.e_mm[rows] = _norm(sol.e_p)
            if sol.e_r is not None:
                out.e_deg[rows] = np.degrees(_norm(sol.e_r))
            out.iterations[rows] = sol.iterations
            out.converged[rows] = sol.converged
            out.exact[rows] = True if s.jacobian == "model" else sol.exact_rows
    return out


def _model_jitter(cal, q: np.ndarray, labels: np.ndarray, step: float = 1e-12, k: int = 4) -> np.ndarray:
    """(N, 2) spread (mm, deg) of the model's prediction when every joint moves by 0…k·``step``
    rad: a smooth model moves by ~1e-9 mm there, a numerically noisy one by far more."""
    qt = torch.as_tensor(q)
    with torch.no_grad():
        T = torch.stack([cal.forward_base(qt + i * step, labels) for i in range(k + 1)])  # (k+1, N, 4, 4)
    P = T[..., :3, 3]
    dp = torch.linalg.vector_norm(P - P[0], dim=-1).amax(0)
    dr = torch.linalg.vector_norm(rotation_error(T[..., :3, :3], T[0, :, :3, :3]), dim=-1).amax(0)
    return torch.stack([dp, torch.rad2deg(dr)], dim=-1).numpy()


class _Rule(NamedTuple):
    """One refusal check over the solved rows: the status it gives, the rows it hits, and the
    reason text of row j (an index into the solved rows). (A named tuple: seven are built per
    call, and a frozen dataclass's fields cost a Python call each.)"""

    status: Status
    hit: np.ndarray
    explain: Callable[[int], str]


def _refusal_rules(cal, q_start: np.ndarray, tgt: np.ndarray, sol: _Solved, r: np.ndarray, s: CompensationSettings, requested: np.ndarray, family,
                   approach: np.ndarray | None = None) -> list[_Rule]:
    """The refusal rules of the solved rows ``r``, in the order they are checked (module docstring).
    ``approach`` (N,) marks rows started from the skeleton's nearest approach to a pose it does
    not reach (:func:`_configured_ik`): that start lies on the edge of the skeleton's workspace,
    a singularity, where the sign of ``det J`` is float noise — no branch to keep — so those
    rows skip the flip test (the move limit and the requested configuration still hold)."""
    robot = cal.geometric_.robot
    dh, conv, lim = _dh_table(robot), robot.convention, _limits(robot)
    q, e_mm, e_deg, conv_r = sol.q[r], sol.e_mm[r], sol.e_deg[r], sol.converged[r]
    moved = np.degrees(np.abs(np.remainder(q - q_start[r] + math.pi, 2 * math.pi) - math.pi))  # turns of 2π are no move
    signs, landed = _signs_and_flags(np.concatenate([q_start[r], q]), robot, dh, conv, family)  # start and solution in one pass
    flipped = signs[: r.size] != signs[r.size :]
    if approach is not None:
        flipped &= ~approach[r]
    outside = ((q < lim[:, 0] - _LIMIT_TOL) | (q > lim[:, 1] + _LIMIT_TOL)).any(axis=1)
    e_deg0 = np.where(np.isnan(e_deg), 0.0, e_deg)  # position-only rows: no orientation error (nan_to_num's comparisons, without its checks)
    far_off = (e_mm > s.unreachable_mm) | (e_deg0 > s.unreachable_deg)
    singular = np.zeros(r.size, dtype=bool)
    if (~conv_r).any():
        singular[~conv_r] = _near_singular(q[~conv_r], dh, conv)
    close = (e_mm <= 10 * s.tol_mm) & (e_deg0 <= 10 * s.tol_deg)
    singular &= ~close  # within 10× the tolerance a stall is numerical, not geometric
    jitter = np.full((r.size, 2), np.nan)
    stuck = np.flatnonzero(~conv_r & ~far_off & ~singular)
    if stuck.size:
        with _eval_mode(cal):
            jitter[stuck] = _model_jitter(cal, q[stuck], tgt[r[stuck]])

    def stalled(j):
        text = f"the model gets no closer than {_miss_text(e_mm[j], e_deg[j])} to this pose from the start joints"
        return text + (" (the arm is at or next to a singularity there)" if singular[j] else "")

    def not_met(j):
        text = f"residual {_miss_text(e_mm[j], e_deg[j])} after {sol.iterations[r[j]]} iterations (tolerance {s.tol_mm:g} mm, {s.tol_deg:g} deg)"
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
        return f"joint {jj + 1} moved {moved[j, jj]:.1f} deg from its start (more than {s.max_joint_change_deg:g} deg)"

    return [
        _Rule(Status.UNREACHABLE, ~conv_r & (far_off | singular), stalled),
        _Rule(Status.NOT_CONVERGED, ~conv_r, not_met),
        _Rule(Status.BRANCH_CHANGE, moved.max(axis=1) > s.max_joint_change_deg, joint_moved),
        _Rule(Status.BRANCH_CHANGE, flipped, lambda j: "the arm configuration flips between start and solution (det J changes sign: a shoulder, elbow or wrist singularity lies between them)"),
        _Rule(Status.CONFIGURATION_CHANGE, other, config_changed),
        _Rule(Status.JOINT_LIMITS, outside, lambda j: _limit_text(q[j], lim)),
        *_uncertain_rule(cal, q, tgt[r], s),
    ]


def _signs_and_flags(qq: np.ndarray, robot, dh, conv: str, family) -> tuple[np.ndarray, np.ndarray | None]:
    """(:func:`configuration_sign` of the joints ``qq`` (M, 6) rad, their configuration flags or
    None): for a few finite rows from one pass of link frames (the Jacobian's and the flags'),
    else the sign alone (the flags then come from :func:`configuration_flags`)."""
    if len(qq) > FEW_ROWS or family is None or not np.isfinite(qq).all():
        return configuration_sign(qq, dh, conv), None
    T, frames = forward_kinematics_numpy(qq, dh, conv, return_links=True)
    signs = np.sign(np.linalg.det(jacobian_from_links_numpy(frames, T[:, :3, 3], conv)))
    return signs, flags_from_frames(qq, frames[:, 4, :3, 3], frames[:, 0, :3, 0], family)


def _uncertain_rule(cal, q: np.ndarray, tgt: np.ndarray, s: CompensationSettings) -> list[_Rule]:
    """The ``uncertain`` rule (rows whose 95 % position radius is above ``max_r95_mm``), or none
    when there is no limit; a model without an uncertainty model raises its NoUncertaintyError."""
    if s.max_r95_mm is None:
        return []
    r95 = np.full(len(q), np.nan)
    fin = np.isfinite(q).all(axis=1)
    if fin.any():
        r95[fin] = cal.pose_uncertainty(q[fin], target=tgt[fin], orientation=False)["pos_r95_mm"]
    return [_Rule(Status.UNCERTAIN, r95 > s.max_r95_mm, lambda j: f"95 % position uncertainty {r95[j]:.3g} mm is above the limit of {s.max_r95_mm:g} mm (max_r95_mm)")]


def _apply_rules(rules: list[_Rule], r: np.ndarray, verdicts: _Verdicts) -> None:
    """Refuse each solved row ``r[j]`` by the first rule that hits it."""
    hits = np.array([rule.hit for rule in rules], dtype=bool).reshape(len(rules), r.size)  # (rules, rows)
    hit = hits.any(axis=0)
    if not hit.any():  # the common case: every row passes
        return
    first = hits.argmax(axis=0)  # the first rule that hits each row
    for j in np.flatnonzero(hit):
        rule = rules[first[j]]
        verdicts.refuse(r[j], rule.status, rule.explain(j))


def _home(cal, home) -> np.ndarray:
    """(6,) home pose (rad): ``home`` if given, else the model's robot file's, else the nominal
    robot's, else zeros."""
    if home is not None:
        h = np.asarray(home, dtype=np.float64)
        if h.shape != (6,) or not np.all(np.isfinite(h)):
            raise DataError(f"home: expected six finite joint angles in rad, found {h.tolist() if h.size <= 12 else h.shape}")
        return h
    if cal.geometric_.robot.home is not None:
        return cal.geometric_.robot.home_joints()
    with contextlib.suppress(ArmcalError):
        return cal.nominal_robot().home_joints()
    return np.zeros(6)


def _requested_flags(configuration, family, n: int) -> np.ndarray:
    """(n, 3) int8 requested flags (0 = free) from one configuration text or one per row."""
    if configuration is None:
        return np.zeros((n, 3), dtype=np.int8)
    arr = np.asarray(configuration, dtype=object)
    if arr.ndim == 0:
        return np.broadcast_to(parse_configuration(arr.item(), family), (n, 3)).copy()
    if arr.shape != (n,):
        raise DataError(f"configuration: expected one configuration or {n}, found shape {arr.shape}")
    cache: dict = {}
    return np.stack([cache.setdefault(t, parse_configuration(t, family)) for t in arr.tolist()]) if n else np.zeros((0, 3), dtype=np.int8)


def _pos_r95(cal, q: np.ndarray, tgt: np.ndarray, ok: np.ndarray) -> np.ndarray | None:
    """(N,) the model's 95 % position uncertainty radius (mm) at the compensated joints, where the
    calibrator offers one (``cal.pose_uncertainty(q, target=..., orientation=False)`` with a ``pos_r95_mm`` entry);
    None otherwise (the column is then left out)."""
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


_RETRIED = (Status.NOT_CONVERGED.value, Status.UNREACHABLE.value, Status.BRANCH_CHANGE.value)


def _retry_from_ik(cal, family, T_des, P_des, R_des, q_start, given, req, tgt, tools, sol: _Solved, rows: np.ndarray, verdicts: _Verdicts, s: CompensationSettings) -> None:
    """Second chance for solved rows refused as not converged or stalled (and, for rows whose start
    came from the geometric IK, moved too far): start again from the skeleton's geometric IK in
    the requested configuration nearest to the first start, with the model's own Jacobian. Every rule is checked again — moves and flips from the given start
    joints where the row has some — and a row that passes is served; the others keep their first
    refusal. Rows with given start joints of a robot without configuration flags are not retried
    (nothing would keep them on the start's branch)."""
    st = verdicts.status[rows]
    stuck = (st == _RETRIED[0]) | (st == _RETRIED[1])  # given start joints: a move too far from them stays refused
    r = rows[np.where(given[rows], stuck & (family is not None), stuck | (st == _RETRIED[2]))]
    if not r.size:
        return
    robot = cal.geometric_.robot
    q_ik, _, _, near = _configured_ik(robot, family, T_des[r], R_des is not None, tools[r], req[r], q_start[r], s, search=False)
    q_ik, has, approach = _ik_or_approach(q_ik, near)
    r = r[has]
    if not r.size:
        return
    start2 = q_start.copy()
    start2[r] = q_ik
    near_start = np.zeros(len(q_start), dtype=bool)
    near_start[r[approach]] = True
    s2 = replace(s, jacobian="model")
    sol2 = _solve_rows(cal, P_des, R_des, start2, tgt, tools, r, s2)
    sol2.q[r] = _wrap_into_limits(sol2.q[r], _limits(robot), start2[r])
    v2 = _Verdicts(len(q_start))
    judge = np.where(given[:, None], q_start, start2)  # moves and flips counted from the given start joints where there are some
    _apply_rules(_refusal_rules(cal, judge, tgt, sol2, r, s2, req, family, near_start & ~given), r, v2)
    won = r[v2.status[r] == Status.OK.value]
    _adopt(sol, won, sol2, won)
    q_start[won] = judge[won]
    verdicts.status[won], verdicts.reason[won] = Status.OK.value, ""


def _ik_or_approach(q: np.ndarray, near: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The starts of :func:`_configured_ik`'s joints ``q`` and approaches ``near`` (N, 6):
    ``(starts, has, approach)``, the skeleton's solution or else its nearest approach for the rows
    that have either (``has`` (N,)), and which of those are approaches."""
    found = np.isfinite(q[:, 0])
    has = found | np.isfinite(near[:, 0])
    return np.where(found[:, None], q, near)[has], has, ~found[has]


def _adopt(sol: _Solved, rows: np.ndarray, other: _Solved, idx: np.ndarray) -> None:
    """Take the solves ``other[idx]`` of a retry for the rows ``rows`` of ``sol``."""
    for name in ("q", "e_mm", "e_deg", "iterations", "converged", "exact"):
        getattr(sol, name)[rows] = getattr(other, name)[idx]
    if sol.has_landed is not None:
        sol.has_landed[rows] = False  # their q changed
    if other.has_landed is not None:
        fresh = other.has_landed[idx]
        sol.keep_flags(rows[fresh], other.landed[idx[fresh]])


_OTHER_TRIED = (*_RETRIED, Status.JOINT_LIMITS.value)


def _retry_other_configurations(cal, family, T_des, P_des, R_des, q_start, given, req, tgt, tools, sol: _Solved, rows: np.ndarray, verdicts: _Verdicts, home: np.ndarray, s: CompensationSettings) -> None:
    """Last chance for solved rows without start joints that are still refused (stalled, not
    converged, off their branch or out of the limits) where the request leaves a choice: the
    nearest-to-home configuration is where the skeleton's IK started them, but next to a
    singularity or a joint limit the model may reach the pose only in another one (the
    skeleton's configurations lie micrometres apart there, the model's corrections are not the
    same on both sides). Every other full configuration the request allows is started from the
    skeleton's IK in it (or its nearest approach), all at once, with the first solve's settings; every
    rule is checked against that configuration, and the passing solution nearest to home is
    served. The others keep their first refusal."""
    if family is None:
        return
    st = verdicts.status[rows]
    refused = st != Status.OK.value
    if not refused.any():  # the common call: every row served
        return
    r = rows[refused & ~given[rows] & np.isin(st, _OTHER_TRIED)]
    if not r.size:
        return
    robot = cal.geometric_.robot
    jobs = _Jobs.of(req[r], family)
    other = ~(jobs.config == configuration_flags(q_start[r], robot, family)[jobs.rows]).all(axis=1)
    jr, configs = jobs.rows[other], jobs.config[other]
    if not jr.size:
        return
    src = r[jr]  # the row of each candidate
    q_ik, _, _, near = _configured_ik(robot, family, T_des[src], R_des is not None, tools[src], configs, home, s, search=False)
    start, has, approach = _ik_or_approach(q_ik, near)
    src, configs = src[has], configs[has]
    if not src.size:
        return
    m = np.arange(len(src))
    sol2 = _solve_rows(cal, P_des[src], None if R_des is None else R_des[src], start, tgt[src], tools[src], m, s)
    sol2.q = _wrap_into_limits(sol2.q, _limits(robot), start)
    v2 = _Verdicts(len(src))
    _apply_rules(_refusal_rules(cal, start, tgt[src], sol2, m, s, configs, family, approach), m, v2)
    ok = np.flatnonzero(v2.status == Status.OK.value)
    if not ok.size:
        return
    ok = ok[_first_of_groups(src[ok], _norm(sol2.q[ok] - home))]  # each row's passing solution nearest to home
    _adopt(sol, src[ok], sol2, ok)
    q_start[src[ok]] = start[ok]
    verdicts.status[src[ok]], verdicts.reason[src[ok]] = Status.OK.value, ""


_CONTINUE_FACTOR = 10  # a continuation's iteration budget: this many times the first solve's


def _continue_solves(cal, family, P_des, R_des, q_start, req, tgt, tools, sol: _Solved, rows: np.ndarray, verdicts: _Verdicts, s: CompensationSettings,
                     approach: np.ndarray) -> None:
    """Last chance for rows still refused as stalled or not converged within ``unreachable_mm`` /
    ``unreachable_deg`` of their pose, where they stopped next to a singularity (the skeleton's
    Jacobian σ_min / σ_max below 2e-3; elsewhere ``max_iterations`` is the budget): there the
    damped steps crawl (a pose 1 mm from the shoulder's axis needs q1 to turn by ~0.1 rad per
    0.1 mm across it), and the first solve's iterations run out while it still gains. The solve goes on from where it stopped, on
    the model's own Jacobian, for ``_CONTINUE_FACTOR`` × the iterations; every rule is checked again
    from the row's start joints (moves, ``det J`` flips, the configuration), and a row that passes is
    served (``approach`` (N,): rows started from the skeleton's nearest approach, as for
    :func:`_refusal_rules`). A row the model now reaches but another rule refuses (a joint moved
    past ``max_joint_change_deg``: the pose lies across the singularity from the start) is refused
    for that rule, with the continued solve's joints and residual. The others keep their first
    refusal.

    On 40 joint programs of a KUKA-like arm with the wrist centre 1 mm from axis 1 (lm model):
    17 served by the first solve, 34 with the continuation, 4 more refused for a joint moved
    more than 20°, 2 still stalled; the continuation took ~20 ms a row."""
    st = verdicts.status[rows]
    stuck = (st == Status.NOT_CONVERGED.value) | (st == Status.UNREACHABLE.value)
    if not stuck.any():  # the common call: nothing stalled
        return
    r = rows[stuck]
    e_deg = np.where(np.isnan(sol.e_deg[r]), 0.0, sol.e_deg[r])
    r = r[np.isfinite(sol.q[r]).all(axis=1) & (sol.e_mm[r] <= s.unreachable_mm) & (e_deg <= s.unreachable_deg)]
    if not r.size:
        return
    robot = cal.geometric_.robot
    r = r[_near_singular(sol.q[r], _dh_table(robot), robot.convention)]  # elsewhere the iterations the settings give are the budget
    if not r.size:
        return
    start2 = q_start.copy()
    start2[r] = sol.q[r]
    s2 = replace(s, jacobian="model", max_iterations=_CONTINUE_FACTOR * int(s.max_iterations))
    sol2 = _solve_rows(cal, P_des, R_des, start2, tgt, tools, r, s2)
    sol2.q[r] = _wrap_into_limits(sol2.q[r], _limits(robot), q_start[r])
    sol2.iterations[r] += sol.iterations[r]
    v2 = _Verdicts(len(q_start))
    _apply_rules(_refusal_rules(cal, q_start, tgt, sol2, r, s2, req, family, approach), r, v2)
    won = r[v2.status[r] == Status.OK.value]
    _adopt(sol, won, sol2, won)
    verdicts.status[won], verdicts.reason[won] = Status.OK.value, ""
    told = r[sol2.converged[r] & (v2.status[r] != Status.OK.value)]  # the model reaches the pose, but another rule refuses it:
    _adopt(sol, told, sol2, told)  # that rule's refusal says more than the stall's
    verdicts.status[told], verdicts.reason[told] = v2.status[told], v2.reason[told]


_THREADS = 1  # torch threads of a compensation: its ops are small; two threads ran it ~7x slower on the loaded 2-core machine


def _compensate(cal, P_des, *args, **kwargs) -> CompensationResult:
    """:func:`_compensate_on` on _THREADS torch threads and, for more than FEW_ROWS targets, as
    many BLAS threads: NumPy's batched (N·m, 4)×(4, 4) products ran ~15× slower on two OpenBLAS
    threads of the loaded 2-core machine (setting that limit costs ~0.4 ms: not for a few
    targets, whose products are too small for BLAS to split). A caller on another torch thread
    count pays one switch of torch's pool each way (~1 ms on the loaded machine); on two threads
    one target ran ~10× slower still."""
    with limit_threads(_THREADS, blas=len(P_des) > FEW_ROWS), _model_threads(cal, _THREADS):
        return _compensate_on(cal, P_des, *args, **kwargs)


@contextlib.contextmanager
def _model_threads(cal, n: int):
    """The calibrator's own calls (``predict_base``, ``pose_uncertainty``) on ``n`` threads too for
    the block: each of them pins torch to ``cal.num_threads``, and switching the pool between 1 and
    2 threads on every call of the solve made one target ~10× slower (``cal.num_threads`` 2)."""
    old = getattr(cal, "num_threads", None)
    if old is None or old == n:  # None: the calibrator leaves torch's threads alone
        yield
        return
    cal.num_threads = n
    try:
        yield
    finally:
        cal.num_threads = old


def _compensate_on(cal, P_des, R_des, q_start, sess, tgt, s: CompensationSettings, t0: float, *, requested=None, home=None) -> CompensationResult:
    """The shared back end: desired poses in the base frame (P_des (N, 3) mm, R_des (N, 3, 3) or
    None), start joints (N, 6) rad or None (→ geometric IK of the skeleton in the requested
    configuration nearest to home), requested flags (N, 3) (0 = free; rows with start joints and
    no request keep the start's configuration)."""
    geo = cal.geometric_
    robot = geo.robot
    family = configuration_family(robot)
    n = len(P_des)
    tools = geo.tool_matrices_numpy(tgt, n)
    verdicts = _Verdicts(n)
    far = _refuse_out_of_reach(P_des, robot, tools, verdicts)
    T_des = _desired_poses(P_des, R_des)
    q_start = np.full((n, 6), np.nan) if q_start is None else np.array(q_start, dtype=np.float64)
    given = np.isfinite(q_start).all(axis=1)
    req = np.zeros((n, 3), dtype=np.int8) if requested is None else np.array(requested, dtype=np.int8)
    if family is not None and given.any():
        start_flags = configuration_flags(q_start[given], robot, family)
        req[given] = np.where(req[given] == 0, start_flags, req[given])
    home_q = _home(cal, home)
    filled, withheld = _start_from_ik(robot, family, T_des, R_des is not None, tools, q_start, req, home_q, far, s, verdicts)
    source = np.full(n, "target" if R_des is not None else "none", dtype=object)
    if R_des is None:  # position only: minimum-norm steps from the start keep its orientation but for what the position needs
        source[given] = "start"
        source[filled] = "nominal_ik"
    solve_rows = verdicts.pending()
    sol = _solve_rows(cal, P_des, R_des, q_start, tgt, tools, solve_rows, s)
    if solve_rows.size:
        sol.q[solve_rows] = _wrap_into_limits(sol.q[solve_rows], _limits(robot), q_start[solve_rows])  # a turn of 2π is the same joint position
        _apply_rules(_refusal_rules(cal, q_start, tgt, sol, solve_rows, s, req, family, withheld.mask(n)), solve_rows, verdicts)
        _retry_from_ik(cal, family, T_des, P_des, R_des, q_start, given, req, tgt, tools, sol, solve_rows, verdicts, s)
        _retry_other_configurations(cal, family, T_des, P_des, R_des, q_start, given, req, tgt, tools, sol, solve_rows, verdicts, home_q, s)
        _continue_solves(cal, family, P_des, R_des, q_start, req, tgt, tools, sol, solve_rows, verdicts, s, withheld.mask(n))
        source[withheld.give_back(verdicts, q_start, sol)] = "target" if R_des is not None else "none"
    shown = np.isfinite(sol.q).all(axis=1)
    config = np.full(n, "", dtype=object)
    if family is not None and shown.any():
        config[shown] = configuration_names(sol.flags(np.flatnonzero(shown), robot, family), family)
    ok = verdicts.status == Status.OK.value
    return CompensationResult(
        q=sol.q,
        q_start=q_start,
        status=verdicts.status,
        reason=verdicts.reason,
        residual_mm=sol.e_mm,
        residual_deg=sol.e_deg,
        iterations=sol.iterations,
        desired_base=T_des,
        session=np.asarray(sess, dtype=object),
        target=np.asarray(tgt, dtype=object),
        configuration=config,
        orientation_source=source,
        pos_r95_mm=_pos_r95(cal, sol.q, tgt, ok) if s.uncertainty else None,
        seconds=time.perf_counter() - t0,
        info={"jacobian": s.jacobian, "rows_with_model_jacobian": int(np.count_nonzero(sol.exact)), "tol_mm": s.tol_mm, "tol_deg": s.tol_deg,
              "max_joint_change_deg": s.max_joint_change_deg, "configuration_family": family, "rows_beyond_reach": int(np.count_nonzero(far))},
    )


def _target_arrays(targets) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Positions (N, 3) mm, rotations (N, 3, 3) or None and start joints (N, 6) rad or None of
    :class:`armcal.data.Targets`, checked."""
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
    return P, R, q


FRAMES = ("base", "tracker", "work")


def work_object_matrix(spec) -> np.ndarray:
    """(4, 4) ``T_base_work`` (mm) of a work object: a (4, 4) pose, six numbers
    ``x, y, z, rx, ry, rz`` (mm, deg; fixed-axis roll-pitch-yaw as the ``[tool]`` / ``[base]``
    frames of a robot file), their text ``"x,y,z,rx,ry,rz"``, or a TOML file with ``xyz`` and
    ``rpy`` (top level or in a ``[work_object]`` table)."""
    import tomllib
    from pathlib import Path

    if isinstance(spec, (str, Path)) and Path(str(spec)).suffix == ".toml":
        path = Path(str(spec))
        try:
            doc = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise DataError(f"{path}: cannot read the work-object file ({exc})") from None
        doc = doc.get("work_object", doc)
        if set(doc) != {"xyz", "rpy"}:
            raise DataError(f"{path}: expected xyz = [x, y, z] (mm) and rpy = [rx, ry, rz] (deg), found keys {', '.join(sorted(doc)) or 'none'}")
        spec = list(doc["xyz"]) + list(doc["rpy"])
    if isinstance(spec, str):
        try:
            spec = [float(v) for v in spec.replace(";", ",").split(",")]
        except ValueError:
            raise DataError(f"work object: expected x,y,z,rx,ry,rz (mm, deg) or a .toml file, found {spec!r}") from None
    arr = np.asarray(spec, dtype=np.float64)
    if arr.shape == (4, 4):
        return arr
    if arr.shape != (6,) or not np.all(np.isfinite(arr)):
        raise DataError(f"work object: expected six numbers x,y,z,rx,ry,rz (mm, deg) or a (4, 4) pose, found shape {arr.shape}")
    return Frame(tuple(arr[:3]), tuple(arr[3:])).matrix()


def _frame_poses(cal, P, R, labels, session, frame: str, work_object) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Positions (N, 3) mm and rotations of the targets mapped into the base frame, and the session
    label of every row, for targets given in ``frame``."""
    geo, n = cal.geometric_, len(P)
    if frame not in FRAMES:
        raise ArmcalError(f"frame: expected one of {', '.join(FRAMES)}, found {frame!r}")
    if (work_object is not None) != (frame == "work"):
        raise ArmcalError("a work object (work_object=, --work-object) goes with frame 'work', and frame 'work' needs one")
    if frame == "base":
        return P, R, labels
    if frame == "work":
        W = work_object_matrix(work_object)
        return P @ W[:3, :3].T + W[:3, 3], None if R is None else W[:3, :3] @ R, labels
    if session is None and len(geo.bases) > 1 and set(labels.tolist()) - set(geo.bases):
        raise ArmcalError(
            f"the model has several tracker sessions ({', '.join(geo.bases)}) and the targets name none of them: "
            "say which frame the targets are in (a session column, session=, or armcal compensate --session S)"
        )
    sess = geo.resolve_sessions(labels, n)
    P_base, R_base = geo.to_base(P, R, sess)
    return P_base, R_base, sess


def compensate_poses(cal, targets, *, session=None, frame="tracker", work_object=None, configuration=None, home=None, settings=None, **options) -> CompensationResult:
    """Joints at which the calibrated model predicts each desired pose of the measured target.

    Args:
        cal: a fitted :class:`armcal.calibrator.Calibrator` or a model directory.
        targets: :class:`armcal.data.Targets`: desired positions (mm) and optional rotations in
            ``frame``, optional start joints ``q`` (rad; they fix the configuration; rows without
            them, or with NaN, start from the geometric IK of the model's skeleton in the requested
            configuration nearest to ``home``), ``session``, ``target`` and ``configuration`` labels.
        session: one session label for every row (overrides ``targets.session``); with the
            tracker frame its base frame maps the targets into the robot base frame.
        frame: the frame the targets are in: ``"tracker"`` (default here, the frame of the
            calibration data and of :meth:`Calibrator.predict`), ``"base"`` (the robot base frame
            of the model, frame 0 of its chain: what a robot program uses; the default of
            ``armcal compensate``) or ``"work"`` (a work object given by ``work_object``).
        work_object: with ``frame="work"``, ``T_base_work``: see :func:`work_object_matrix`.
        configuration: the arm configuration wanted (one text or one per row, e.g.
            ``"righty,epositive,wpositive"``, a subset leaves flags free; overrides
            ``targets.configuration``); see :mod:`armcal.model.configuration`. Rows with start
            joints and none requested keep the start's. A solution in another configuration is
            refused (``configuration_change``).
        home: (6,) joints (rad) the IK solution is chosen nearest to; default the robot file's
            ``home`` (zeros without one).
        settings: a :class:`CompensationSettings` (or a dict of them); default the defaults.
        **options: single settings by name (``max_iterations=``, ``tol_mm=``, ``tol_deg=``,
            ``max_joint_change_deg=``, ``jacobian=``, ``orientation_weight=``, ``chunk_size=``,
            ``unreachable_mm=``, ``unreachable_deg=``, ``ik_seeds=``, ``seed=``), overriding
            ``settings``; see :class:`CompensationSettings`. Unknown names raise ArmcalError.
    Returns:
        :class:`CompensationResult`.
    """
    t0 = time.perf_counter()
    s = _settings(settings, options)
    cal = _calibrator(cal)
    P, R, q = _target_arrays(targets)
    n = len(P)
    geo = cal.geometric_
    if R is not None and getattr(cal, "orientation_", True) is False:
        warnings.warn(DataWarning(
            f"the {n} targets carry orientations, but the model is position-only (its tool orientation was never identified): "
            "their orientations are reached through the robot file's tool rotation, not a calibrated one; "
            "targets without orientation columns keep each start's orientation instead"), stacklevel=2)
    labels = _row_labels(session, targets.session, n, "session")
    P_base, R_base, sess = _frame_poses(cal, P, R, labels, session, frame, work_object)
    tgt = geo.resolve_targets(_row_labels(None, targets.target, n, "target"), n)
    wanted = configuration if configuration is not None else getattr(targets, "configuration", None)
    requested = _requested_flags(wanted, configuration_family(geo.robot), n)
    return _compensate(cal, P_base, R_base, q, sess, tgt, s, t0, requested=requested, home=home)


def _nominal_robot(cal, nominal_robot):
    """The controller's nominal robot (see :meth:`Calibrator.nominal_robot`)."""
    return cal.nominal_robot(nominal_robot)


def intended_poses(cal, q_program, *, nominal_robot=None, target=None) -> np.ndarray:
    """(N, 4, 4) ``T_base_target`` the nominal controller intends for ``q_program`` (N, 6) rad:
    the nominal DH chain in the model's base frame with the model's identified tool of ``target``."""
    cal = _calibrator(cal)
    nominal = _nominal_robot(cal, nominal_robot)
    q = np.asarray(q_program, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != nominal.n_joints:
        raise DataError(f"joint program: expected an (N, {nominal.n_joints}) array of joint angles in rad, found shape {q.shape}")
    tgt = cal.geometric_.resolve_targets(_row_labels(target, next(iter(cal.geometric_.tools)), len(q), "target"), len(q))
    tools = cal.geometric_.tool_matrices(tgt, len(q))
    return forward_kinematics(torch.as_tensor(q), nominal.dh_table(), nominal.convention, tool=tools).numpy()


def compensate_program(cal, q_program, *, nominal_robot=None, target=None, session=None, configuration=None, settings=None, **options) -> CompensationResult:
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
        configuration: the configuration to keep (one text or one per row); default each program
            row's own (a row whose program joints are in another is refused).
        settings, **options: solver settings as for :func:`compensate_poses` (``ik_seeds`` and
            ``seed`` play no part: every row starts from its program joints).
    Returns:
        :class:`CompensationResult` (``desired_base`` holds the intent).
    """
    t0 = time.perf_counter()
    s = _settings(settings, options)
    cal = _calibrator(cal)
    geo = cal.geometric_
    T = intended_poses(cal, q_program, nominal_robot=nominal_robot, target=target)
    n = len(T)
    q = np.asarray(q_program, dtype=np.float64)
    if not np.all(np.isfinite(q)):
        raise DataError("joint program: found non-finite joint angles; remove or fix those rows")
    tgt = geo.resolve_targets(_row_labels(target, next(iter(geo.tools)), n, "target"), n)
    sess = geo.resolve_sessions(_row_labels(session, next(iter(geo.bases)), n, "session"), n)
    requested = _requested_flags(configuration, configuration_family(geo.robot), n)
    return _compensate(cal, T[:, :3, 3].copy(), T[:, :3, :3].copy(), q, sess, tgt, s, t0, requested=requested)


def write_compensation(result: CompensationResult, path, extra=None) -> None:
    """Write the compensated joints atomically (CSV or Parquet by extension): the table of
    :meth:`CompensationResult.to_frame` (``extra`` columns first, ``q1…q6`` in degrees, empty
    for refused rows, then status, reason, residuals, session and target)."""
    write_table(result.to_frame(extra), path)
