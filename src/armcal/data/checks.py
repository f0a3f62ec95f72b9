"""Checks of a campaign before a fit: joints within the robot's limits, enough poses for the unknowns.

Data that can be used but look wrong give a :class:`DataWarning` (the readers use it too, for
joint and position units); data that cannot be used raise :class:`armcal.errors.DataError`.
Light on purpose (numpy only): the identification imports it.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from armcal.data.measurements import Measurements
from armcal.errors import DataError

__all__ = ["DataWarning", "EQUATION_MARGIN", "check_enough_poses", "check_joint_limits"]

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
