"""ISO 9283 pose accuracy and pose repeatability (clauses 7.2 and 7.3) of a table of attained poses.

For each commanded pose, visited in ``n`` cycles (attained positions ``(x_j, y_j, z_j)``,
orientations ``(a_j, b_j, c_j)``, j = 1…n; commanded ``(x_c, y_c, z_c)``, ``(a_c, b_c, c_c)``):

* barycentre ``x̄ = Σ x_j / n`` (likewise ȳ, z̄); **AP_x** = x̄ − x_c, AP_y, AP_z, and
  **AP_P** = √(AP_x² + AP_y² + AP_z²) (mm);
* ``l_j = ‖(x_j, y_j, z_j) − (x̄, ȳ, z̄)‖``, ``l̄ = Σ l_j / n``, ``S_l = √(Σ (l_j − l̄)² / (n − 1))``,
  **RP_l** = l̄ + 3 S_l (mm);
* **AP_a** = ā − a_c (likewise b, c) and **RP_a** = 3 S_a with ``S_a`` the sample standard
  deviation (n − 1) of the a_j (deg).

Orientation convention: ``a, b, c`` are roll, pitch, yaw about the **fixed** x, y, z axes of the
frame the poses are written in, ``R = Rz(c)·Ry(b)·Rx(a)`` (scipy's extrinsic ``"xyz"``), in degrees,
as :func:`armcal.geometry.rotations.matrix_to_rpy` returns them (b in [−90°, 90°]; a, c in
(−180°, 180°]). Angles wrap: each attained angle is taken as the commanded one plus the
difference wrapped into [−180°, 180°), so a pose commanded at a = 180° whose cycles read ±179.99°
averages correctly. Near b = ±90° (gimbal lock) a and c are ill-defined, as in the standard.
Quaternions in files are **w, x, y, z**.

Input table (:func:`read_cycles`, :func:`check_cycles`): one row per attained pose; columns
``pose`` (any names, e.g. P1…P5), ``cycle``, ``x_cmd, y_cmd, z_cmd`` and ``x, y, z`` (mm),
optionally ``qw_cmd, qx_cmd, qy_cmd, qz_cmd`` with ``qw, qx, qy, qz``, ``session`` (the tracker
placement, for ``frames``) and ``command`` (e.g. ``nominal`` / ``compensated``: each value is
reported on its own). Commanded and attained poses must be in one frame, or the attained ones in
the tracker frame and ``frames`` (a :class:`~armcal.model.geometric.GeometricModel`, e.g.
``armcal.calibrator.load(DIR).geometric_``) maps them into the robot base frame first.

The cube test's program (the poses, joints and cycles) is :mod:`armcal.iso9283.program`; its play
on a virtual arm :mod:`armcal.iso9283.virtual`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from armcal.errors import DataError
from armcal.geometry.rotations import matrix_to_rpy, quat_to_matrix

__all__ = [
    "POSITION_COLUMNS",
    "COMMAND_COLUMNS",
    "PoseCharacteristics",
    "rpy_deg",
    "pose_characteristics",
    "read_cycles",
    "check_cycles",
    "iso9283_report",
    "report_to_dict",
    "format_report",
]

POSITION_COLUMNS = ("x", "y", "z")
COMMAND_COLUMNS = ("x_cmd", "y_cmd", "z_cmd")
QUAT_COLUMNS = ("qw", "qx", "qy", "qz")
QUAT_CMD_COLUMNS = ("qw_cmd", "qx_cmd", "qy_cmd", "qz_cmd")
QUAT_TOL = 1e-3  # |‖q‖ − 1| accepted: quaternions written with 4 decimals still pass


# ----------------------------------------------------------------------------------------------
# The characteristics of one pose


@dataclass(frozen=True)
class PoseCharacteristics:
    """ISO 9283 pose accuracy (AP) and repeatability (RP) of one commanded pose.

    Attributes: AP_P, AP_x, AP_y, AP_z, RP_l in mm; AP_a, AP_b, AP_c, RP_a, RP_b, RP_c in deg
    (None without orientation); n the number of cycles.
    """

    AP_P: float
    AP_x: float
    AP_y: float
    AP_z: float
    AP_a: float | None
    AP_b: float | None
    AP_c: float | None
    RP_l: float
    RP_a: float | None
    RP_b: float | None
    RP_c: float | None
    n: int

    def to_dict(self) -> dict:
        return asdict(self)


def rpy_deg(R) -> np.ndarray:
    """(..., 3) fixed-axis roll a, pitch b, yaw c (deg) with ``R = Rz(c)·Ry(b)·Rx(a)`` of
    rotations (..., 3, 3)."""
    return np.degrees(matrix_to_rpy(torch.as_tensor(np.asarray(R, dtype=np.float64))).numpy())


def _wrap_deg(x: np.ndarray) -> np.ndarray:
    """Angles (deg) wrapped into [−180, 180)."""
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def pose_characteristics(P_cmd, P, R_cmd=None, R=None) -> PoseCharacteristics:
    """AP and RP of one commanded pose from its ``n`` attained poses (ISO 9283 §7.2, §7.3).

    Args:
        P_cmd: (3,) commanded position (mm).
        P: (n, 3) attained positions (mm), n ≥ 2, in the frame of ``P_cmd``.
        R_cmd: (3, 3) commanded rotation, or None (position only).
        R: (n, 3, 3) attained rotations (with ``R_cmd``).
    Returns:
        :class:`PoseCharacteristics` (angles in deg, see the module docstring for a, b, c).
    """
    P = np.asarray(P, dtype=np.float64)
    P_cmd = np.asarray(P_cmd, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P_cmd.shape != (3,):
        raise DataError(f"expected a (3,) commanded and (n, 3) attained positions in mm, found {P_cmd.shape} and {P.shape}")
    n = len(P)
    if n < 2:
        raise DataError(f"a pose needs at least 2 cycles for its repeatability, found {n}")
    ap = P.mean(axis=0) - P_cmd
    l = np.linalg.norm(P - P.mean(axis=0), axis=1)
    rp_l = float(l.mean() + 3.0 * l.std(ddof=1))
    ang: list = [None] * 6
    if R_cmd is not None and R is not None:
        d = _wrap_deg(rpy_deg(R) - rpy_deg(R_cmd))  # (n, 3): a_j − a_c, unwrapped round a_c
        ang = [*(float(v) for v in d.mean(axis=0)), *(float(v) for v in 3.0 * d.std(axis=0, ddof=1))]
    return PoseCharacteristics(
        AP_P=float(np.linalg.norm(ap)), AP_x=float(ap[0]), AP_y=float(ap[1]), AP_z=float(ap[2]),
        AP_a=ang[0], AP_b=ang[1], AP_c=ang[2], RP_l=rp_l, RP_a=ang[3], RP_b=ang[4], RP_c=ang[5], n=n,
    )


# ----------------------------------------------------------------------------------------------
# Reading and checking the cycles


def read_cycles(path) -> pd.DataFrame:
    """The table of a cycles file (``.csv`` / ``.txt`` or ``.parquet`` / ``.pq``), checked with
    :func:`check_cycles`; DataError naming the file when it cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found (expected a CSV or Parquet table of ISO 9283 cycles)")
    suffix = path.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        elif suffix in (".csv", ".txt"):
            df = pd.read_csv(path, skipinitialspace=True, dtype={"pose": str, "command": str, "session": str})
        else:
            raise DataError(f"{path}: unsupported file type {path.suffix!r}; expected .csv, .txt, .parquet or .pq")
    except DataError:
        raise
    except Exception as exc:  # pandas / pyarrow raise several types for damaged files
        raise DataError(f"{path}: cannot read the table ({type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''})") from None
    df.columns = [str(c).strip() for c in df.columns]
    check_cycles(df, str(path))
    return df


def _numbers(df: pd.DataFrame, cols, source: str) -> np.ndarray:
    try:
        a = df[list(cols)].apply(pd.to_numeric, errors="raise").to_numpy(dtype=np.float64)
    except (ValueError, TypeError):
        raise DataError(f"{source}: columns {', '.join(cols)} must be numbers") from None
    bad = ~np.all(np.isfinite(a), axis=1)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DataError(f"{source}: row {r + 1}: {', '.join(cols)} has a missing or non-finite value; {int(bad.sum())} row(s) affected")
    return a


def _rotations(df: pd.DataFrame, cols, source: str) -> np.ndarray:
    q = _numbers(df, cols, source)
    norm = np.linalg.norm(q, axis=1)
    bad = np.abs(norm - 1.0) > QUAT_TOL
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DataError(f"{source}: row {r + 1}: quaternion ({', '.join(cols)}) has norm {norm[r]:.6g}; expected a unit quaternion w, x, y, z (|‖q‖ − 1| ≤ {QUAT_TOL:g}); {int(bad.sum())} row(s) affected")
    return quat_to_matrix(torch.as_tensor(q / norm[:, None])).numpy()


def check_cycles(df: pd.DataFrame, source: str = "<cycles>") -> dict:
    """Validate a cycles table and return its arrays.

    Returns:
        ``{"P": (N, 3), "P_cmd": (N, 3) mm, "R", "R_cmd": (N, 3, 3) or None, "pose", "cycle",
        "command", "session": (N,) labels or None}``.
    Raises:
        DataError: a missing column, a NaN, a non-unit quaternion, orientation given for only
        the commanded or only the attained poses, a pose of one group with fewer than 2 cycles
        or a cycle listed twice.
    """
    need = ("pose", "cycle", *COMMAND_COLUMNS, *POSITION_COLUMNS)
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise DataError(f"{source}: missing column(s) {', '.join(missing)}; expected pose, cycle, x_cmd, y_cmd, z_cmd, x, y, z (mm), optionally qw_cmd…qz_cmd with qw…qz, session, command; found {', '.join(map(str, df.columns))}")
    if len(df) == 0:
        raise DataError(f"{source}: no rows; expected one attained pose a row")
    has_q = [all(c in df.columns for c in cols) for cols in (QUAT_CMD_COLUMNS, QUAT_COLUMNS)]
    if has_q[0] != has_q[1]:
        given, lacking = (QUAT_CMD_COLUMNS, QUAT_COLUMNS) if has_q[0] else (QUAT_COLUMNS, QUAT_CMD_COLUMNS)
        raise DataError(f"{source}: orientation is given by {', '.join(given)} but {', '.join(lacking)} are missing; give both or neither")
    out = {
        "P_cmd": _numbers(df, COMMAND_COLUMNS, source),
        "P": _numbers(df, POSITION_COLUMNS, source),
        "R_cmd": _rotations(df, QUAT_CMD_COLUMNS, source) if has_q[0] else None,
        "R": _rotations(df, QUAT_COLUMNS, source) if has_q[0] else None,
    }
    for col in ("pose", "cycle", "command", "session"):
        if col in df.columns and df[col].isna().any():
            raise DataError(f"{source}: row {int(np.flatnonzero(df[col].isna().to_numpy())[0]) + 1}: column {col!r} is empty")
        out[col] = df[col].astype(str).to_numpy(dtype=object) if col in df.columns else None
    command = out["command"] if out["command"] is not None else np.full(len(df), "", dtype=object)
    keys = pd.DataFrame({"command": command, "pose": out["pose"], "cycle": out["cycle"]})
    dup = keys.duplicated()
    if dup.any():
        r = int(np.flatnonzero(dup.to_numpy())[0])
        raise DataError(f"{source}: row {r + 1}: pose {out['pose'][r]} cycle {out['cycle'][r]} is listed twice")
    counts = keys.groupby(["command", "pose"], sort=False).size()
    few = counts[counts < 2]
    if len(few):
        (cmd, pose), k = few.index[0], int(few.iloc[0])
        where = f" ({cmd} commands)" if cmd else ""
        raise DataError(f"{source}: pose {pose}{where} has {k} cycle; ISO 9283 needs at least 2 cycles of each pose (30 in the standard)")
    return out


# ----------------------------------------------------------------------------------------------
# The report


def iso9283_report(df: pd.DataFrame, frames=None, source: str = "<cycles>") -> dict:
    """AP and RP of every pose of a cycles table (see the module docstring for the columns).

    Args:
        df: the cycles table.
        frames: None (commanded and attained poses in one frame), or an object with
            ``to_base(P, R, session)`` (a :class:`~armcal.model.geometric.GeometricModel`) that
            maps the attained poses from the tracker frame into the robot base frame, in which
            the commanded poses are.
        source: named in error messages.
    Returns:
        ``{command: {pose: PoseCharacteristics}}`` in the order of first appearance; the one
        command is ``""`` without a ``command`` column. Each pose's commanded pose is the one of
        its first row.
    """
    c = check_cycles(df, source)
    P, R = c["P"], c["R"]
    if frames is not None:
        P, R = frames.to_base(P, R, c["session"])
    command = c["command"] if c["command"] is not None else np.full(len(P), "", dtype=object)
    out: dict = {}
    for cmd in dict.fromkeys(command.tolist()):
        poses = {}
        in_cmd = command == cmd
        for pose in dict.fromkeys(c["pose"][in_cmd].tolist()):
            rows = np.flatnonzero(in_cmd & (c["pose"] == pose))
            first = rows[0]
            spread = np.abs(c["P_cmd"][rows] - c["P_cmd"][first]).max()
            if spread > 1e-6:
                raise DataError(f"{source}: pose {pose} has different commanded positions in its rows (by {spread:.3g} mm); one commanded pose per name")
            orient = R is not None
            poses[pose] = pose_characteristics(
                c["P_cmd"][first], P[rows], c["R_cmd"][first] if orient else None, R[rows] if orient else None
            )
        out[cmd] = poses
    return out


def report_to_dict(report: dict) -> dict:
    """JSON-safe form: ``{"poses": {pose: {...}}}`` for one unnamed command group, else
    ``{"commands": {command: {"poses": {pose: {...}}}}}``."""
    groups = {cmd: {"poses": {p: r.to_dict() for p, r in poses.items()}} for cmd, poses in report.items()}
    if list(groups) == [""]:
        return groups[""]
    return {"commands": groups}


_COLUMNS = ("AP_P", "AP_x", "AP_y", "AP_z", "RP_l", "AP_a", "AP_b", "AP_c", "RP_a", "RP_b", "RP_c")


def format_report(report: dict) -> str:
    """A plain-text table per command group (mm for AP_P…RP_l, deg for the angles; ``-`` where
    there is no orientation)."""
    lines = []
    for cmd, poses in report.items():
        if cmd:
            lines.append(f"{cmd} commands")
        width = max(4, *(len(p) for p in poses))
        lines.append(f"{'pose':<{width}} {'n':>4} " + " ".join(f"{c:>9}" for c in _COLUMNS) + "   (mm; angles deg)")
        for p, r in poses.items():
            vals = [getattr(r, k) for k in _COLUMNS]
            lines.append(f"{p:<{width}} {r.n:>4} " + " ".join(f"{'-':>9}" if v is None else f"{v:>9.4f}" for v in vals))
        lines.append("")
    return "\n".join(lines).rstrip("\n")
