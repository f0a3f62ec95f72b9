"""What compensation asks of the arm itself, at a joint vector or a pose: its reach, its joint
limits (and turns of 2π into them), how near a singularity it is and on which side (the sign of
``det J``); the DH table, limits and reach of each robot object built once.

Units: mm, rad.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from armcal.geometry.ik import skeleton_jacobian, skeleton_jacobian_numpy
from armcal.geometry.kinematics import FEW_ROWS

__all__ = ["reach_bound", "configuration_sign", "near_singular", "wrap_into_limits", "robot_tables", "dh_table", "joint_limits", "norm"]

LIMIT_TOL = 1e-9  # rad
TURNS = 2.0 * math.pi * np.arange(-2, 3)  # the turns wrap_into_limits tries (rad)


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
    return arm + norm(t)


def configuration_sign(q, dh, convention: str, prismatic=None) -> np.ndarray:
    """(N,) sign (+1 / −1, 0 at a singularity) of ``det J`` of the chain's 6×6 geometric Jacobian.

    The determinant does not depend on the tool point, and it changes sign exactly where the arm
    passes a shoulder, elbow or wrist singularity: two joint vectors with different signs are on
    different configuration branches. A chain of other than six joints has no such branches (a
    seven-axis arm moves between them through its null space): there the sign is that of
    ``det(J·Jᵀ)`` — +1, or 0 where the Jacobian loses rank — so no rule sees a branch change.
    """
    J = skeleton_jacobian_array(np.asarray(q, dtype=np.float64), dh, convention, prismatic=prismatic)
    if J.shape[-1] != 6:
        return np.sign(np.linalg.det(J @ np.swapaxes(J, -1, -2)))
    return np.sign(np.linalg.det(J))


def skeleton_jacobian_array(q: np.ndarray, dh, convention: str, tool=None, prismatic=None) -> np.ndarray:
    """(N, 6, n) :func:`~armcal.geometry.ik.skeleton_jacobian` as an array: the NumPy twin for up
    to FEW_ROWS rows (torch's per-operation overhead), torch's batched pass for more.
    ``prismatic``: None (every joint revolute) or n bools (q in mm there)."""
    if len(q) <= FEW_ROWS:
        return skeleton_jacobian_numpy(q, dh, convention, tool, prismatic=prismatic)[1]
    dh = torch.as_tensor(dh) if not isinstance(dh, torch.Tensor) else dh
    return skeleton_jacobian(torch.as_tensor(q), dh, convention, None if tool is None else torch.as_tensor(tool), prismatic=prismatic)[1].numpy()


def near_singular(q: np.ndarray, dh, convention: str, ratio: float = 2e-3, prismatic=None, held: np.ndarray | None = None) -> np.ndarray:
    """(N,) the 6×6 Jacobian (orientation rows × 1000 mm/rad) has σ_min / σ_max below ``ratio``;
    with ``held`` (n,) bool, the Jacobian of the other joints (the held joints' columns zeroed:
    a seven-axis arm holding one joint is singular where its other six are)."""
    ok = np.isfinite(q).all(axis=1)
    out = np.zeros(len(q), dtype=bool)
    if ok.any():
        J = skeleton_jacobian_array(q[ok], dh, convention, prismatic=prismatic)
        J[:, 3:] *= 1000.0
        if held is not None:
            J[:, :, held] = 0.0
        s = np.linalg.svd(J, compute_uv=False)
        out[ok] = s[:, -1] < ratio * s[:, 0]
    return out


_TABLES: dict = {}  # id(robot) → (robot, its DH table, its limits, its reach bound): a Robot is frozen, so none ever changes


def robot_tables(robot) -> tuple:
    """``(robot, robot.dh_table() (n, 5), robot.limits() (n, 2) rad, the arm's reach bound without a tool (mm))``, built once per robot object."""
    hit = _TABLES.get(id(robot))
    if hit is None or hit[0] is not robot:  # the robot is held, so its id is not reused while cached
        if len(_TABLES) >= 16:
            _TABLES.pop(next(iter(_TABLES)))
        lim = robot.limits()
        lim.flags.writeable = False
        dh = robot.dh_table()
        reach = reach_bound(dh)
        if robot.prismatic is not None:  # a slide reaches as far as its stroke's farther end
            reach += float(np.abs(lim[np.asarray(robot.prismatic)]).max(axis=1).sum())
        hit = _TABLES[id(robot)] = (robot, dh, lim, reach)
    return hit


def dh_table(robot) -> torch.Tensor:
    """``robot.dh_table()`` (n, 5), built once per robot object; shared: do not modify it in place."""
    return robot_tables(robot)[1]


def joint_limits(robot) -> np.ndarray:
    """``robot.limits()`` (n, 2) rad, built once per robot object; read-only."""
    return robot_tables(robot)[2]


def norm(x: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis: the same sums as ``np.linalg.norm(x, axis=-1)``, without
    its Python-level checks."""
    x = np.asarray(x, dtype=np.float64)
    return np.sqrt(np.add.reduce(x * x, axis=-1))


def wrap_into_limits(q: np.ndarray, lim: np.ndarray, ref: np.ndarray, prismatic=None) -> np.ndarray:
    """Move each joint by multiples of 2π (−2…2 turns) into its limits where possible, nearest to
    ``ref`` (the fewest turns first on a tie); a joint with no turn inside its limits stays, and
    so does a prismatic one (``prismatic``: None or n bools)."""
    if prismatic is not None:
        lin = np.asarray(prismatic, dtype=bool)
        out = wrap_into_limits(q, lim, np.where(lin, q, ref))
        out[..., lin] = np.asarray(q)[..., lin]
        return out
    d = q - ref
    if ((q >= lim[:, 0] - LIMIT_TOL) & (q <= lim[:, 1] + LIMIT_TOL) & (d < math.pi) & (d > -math.pi)).all():
        return q + TURNS[2]  # the common case: every joint inside and within half a turn of ref, which every other turn is farther from
    cand = q[..., None] + TURNS  # (..., 6, 5)
    inside = (cand >= lim[:, :1] - LIMIT_TOL) & (cand <= lim[:, 1:] + LIMIT_TOL)
    dist = np.where(inside, np.abs(cand - np.asarray(ref)[..., None]), np.inf)
    k = np.argmin(dist, axis=-1)
    return np.where(inside.any(axis=-1), q + TURNS[k], q)  # q + TURNS[k] is cand's entry k, bit for bit


def limit_text(q: np.ndarray, lim: np.ndarray, prismatic=None) -> str:
    """Which joints of ``q`` (n,) rad lie outside the limits ``lim`` (n, 2) rad, as text in deg
    (mm for a prismatic joint, ``prismatic`` None or n bools)."""
    parts = []
    for k in range(len(q)):
        if prismatic is not None and prismatic[k]:
            if not lim[k, 0] - LIMIT_TOL <= q[k] <= lim[k, 1] + LIMIT_TOL:
                parts.append(f"joint {k + 1} at {q[k]:.2f} mm {'<' if q[k] < lim[k, 0] else '>'} {lim[k, 0 if q[k] < lim[k, 0] else 1]:.2f} mm")
            continue
        d = math.degrees(q[k])
        if q[k] < lim[k, 0] - LIMIT_TOL:
            parts.append(f"joint {k + 1} at {d:.2f} deg < {math.degrees(lim[k, 0]):.2f} deg")
        elif q[k] > lim[k, 1] + LIMIT_TOL:
            parts.append(f"joint {k + 1} at {d:.2f} deg > {math.degrees(lim[k, 1]):.2f} deg")
    return "; ".join(parts) + " (joint limits)"


def miss_text(mm: float, deg: float) -> str:
    """A remaining error as text: ``"x mm, y deg"`` (no deg for position only, NaN)."""
    return f"{mm:.3g} mm" + ("" if np.isnan(deg) else f", {deg:.3g} deg")
