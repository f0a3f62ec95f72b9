"""Checks of a campaign before a fit: joints within the robot's limits, enough poses for the unknowns.

Data that can be used but look wrong give a :class:`DataWarning` (the readers use it too, for
joint and position units); data that cannot be used raise :class:`armcal.errors.DataError`.
Light on purpose (numpy; scipy imported where a check needs it): the identification imports it.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from armcal.data.measurements import Measurements
from armcal.errors import DataError

__all__ = ["DataWarning", "EQUATION_MARGIN", "REPEAT_TOL_RAD", "check_enough_poses", "check_joint_limits", "check_repeated_poses"]

REPEAT_TOL_RAD = 1e-4
""":func:`check_repeated_poses` counts two rows as one pose where every joint agrees to this
(rad, 0.006°): a repeated command read back from the encoders differs by less."""

EQUATION_MARGIN = 2
""":func:`check_enough_poses` asks for this many equations per unknown."""


class DataWarning(UserWarning):
    """Data that can be used but look wrong (units, joint limits)."""


def check_joint_limits(meas: Measurements, robot) -> int:
    """Warn (:class:`DataWarning`) about rows with joints outside ``robot.limits()`` (rad).

    Returns:
        The number of rows with at least one joint outside its limits.
    """
    lim = np.asarray(robot.limits(), dtype=np.float64)
    q = np.asarray(meas.q, dtype=np.float64)
    tol = 1e-9
    out = (q < lim[:, 0] - tol) | (q > lim[:, 1] + tol)
    rows = out.any(axis=1)
    count = int(rows.sum())
    if count:
        per = ", ".join(f"joint {j + 1} ({int(out[:, j].sum())} rows)" for j in range(out.shape[1]) if out[:, j].any())
        first = meas.file_row(int(np.flatnonzero(rows)[0]))
        warnings.warn(
            f"{meas.source}: {count} of {len(q)} rows have joints outside the limits of robot {getattr(robot, 'name', '?')!r}: {per}; "
            f"first at row {first}; check the joint units or the robot file",
            DataWarning,
            stacklevel=2,
        )
    return count


def check_repeated_poses(meas: Measurements) -> int:
    """Warn (:class:`DataWarning`) where rows repeat the joints of another row (a pose measured
    more than once): a fit's validation split and K-fold folds are drawn by row, so a pose's
    repeats can fall on both sides of them and the held-out checks run optimistic.

    Returns:
        The number of rows that repeat an earlier row's joints.
    """
    q = np.asarray(meas.q, dtype=np.float64)
    if len(q) < 2:
        return 0
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(q).query_pairs(REPEAT_TOL_RAD, p=np.inf, output_type="ndarray")
    if not len(pairs):
        return 0
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(q), len(q)))
    n_poses, label = connected_components(graph, directed=False)
    counts = np.bincount(label)
    repeats = int(len(q) - n_poses)
    if repeats:
        warnings.warn(
            f"{meas.source}: {repeats} of {len(q)} rows repeat the joints of another row ({int((counts > 1).sum())} poses measured more than once); "
            "the validation split, the K-fold checks and the 95 % radii treat each row as a pose of its own, so they run optimistic: "
            "keep one reading a pose (or their mean), or score the model on a file of other poses (--test)",
            DataWarning,
            stacklevel=2,
        )
    return repeats


def check_enough_poses(meas: Measurements, n_unknowns: int, what: str = "the identification") -> None:
    """Raise :class:`DataError` when the campaign has too few equations for ``n_unknowns``.

    Each pose gives 3 equations (position only) or 6 (with orientation). armcal asks for
    :data:`EQUATION_MARGIN` (= 2) equations per unknown, so that the fit is overdetermined
    enough for the noise to average out and for the residual to mean something:
    ``poses ≥ ceil(2 · n_unknowns / equations_per_pose)``.
    """
    per = 6 if meas.has_orientation else 3
    n = len(meas)
    need = max(1, math.ceil(EQUATION_MARGIN * int(n_unknowns) / per))
    if n < need:
        raise DataError(
            f"{n} poses give {n * per} equations but {what} has {int(n_unknowns)} unknowns; measure at least {need} poses "
            f"({per} equations a pose, armcal asks for {EQUATION_MARGIN} equations per unknown)"
        )
